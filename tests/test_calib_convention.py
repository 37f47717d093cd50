"""A robot that composes roll and tilt the other way than the session claims: the tool-weight report
says the physics fit is implausible and names the convention, instead of shipping a 300x worse
model with a wrong mass; with the right convention the same trials fit at the noise floor."""

from __future__ import annotations

from pathlib import Path

import pytest

from fsd_common.calibration.artifact import load_artifact
from fsd_common.cli import main

SIM = Path(__file__).resolve().parents[1] / "deploy" / "sessions" / "sim.yaml"


def _session(tmp: Path, convention: str) -> Path:
    text = SIM.read_text().replace("  physics: {}", f"  physics: {{roll_tilt_convention: {convention}}}")
    assert f"roll_tilt_convention: {convention}" in text
    p = tmp / f"{convention}.yaml"
    p.write_text(text.replace("data_dir: ./fsd-data", f"data_dir: {tmp / 'data'}"))
    return p


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory) -> dict[str, list[Path]]:
    d = tmp_path_factory.mktemp("convention")
    out: dict[str, list[Path]] = {}
    for convention in ("roll-tilt", "tilt-roll"):  # the session's rig: section always claims roll-tilt
        cfg = _session(d, convention)
        out[convention] = []
        for seed in (1, 2):
            p = d / f"{convention}-{seed}.mcap"
            assert main(["sim", "record", "tool-weight-sweep", "-o", str(p), "--seed", str(seed), "-c", str(cfg),
                         "--set", "grid=5"]) == 0
            out[convention].append(p)
    return out


def _fit(paths, out: Path, *extra: str):
    assert main(["calibrate", "tool-weight", *map(str, paths), "-o", str(out), "-q", "--degrees", "2-5",
                 "--no-figures", "--json", *extra]) == 0
    return load_artifact(out).reports["tool_weight"]


def test_wrong_convention_is_named_and_the_right_one_fits(sweeps, tmp_path, capsys):
    right = _fit(sweeps["roll-tilt"], tmp_path / "right.fsdcal")
    capsys.readouterr()
    for sensor in ("drill", "wrist"):
        assert right[sensor]["plausibility"]["plausible"], right[sensor]["plausibility"]
    assert right["roll_tilt_convention"] == "roll-tilt"  # from the trials' rig metadata

    wrong = _fit(sweeps["tilt-roll"], tmp_path / "wrong.fsdcal")
    err = capsys.readouterr().err
    pl = wrong["drill"]["plausibility"]
    assert not pl["plausible"] and pl["likely"] == "convention", pl
    cv = pl["conventions"]
    print(f"tilt-roll robot fitted as roll-tilt: {cv['roll-tilt']['force_rmse'] * 1e3:.0f} mN RMS on the forces, "
          f"as tilt-roll {cv['tilt-roll']['force_rmse'] * 1e3:.0f} mN")
    assert cv["roll-tilt"]["force_rmse"] > 1.5 * cv["tilt-roll"]["force_rmse"]
    assert "IMPLAUSIBLE" in err and "rig.roll_tilt_convention: tilt-roll" in err
    assert any("IMPLAUSIBLE" in n for n in wrong["drill"]["physics"]["notes"])

    fixed = _fit(sweeps["tilt-roll"], tmp_path / "fixed.fsdcal", "--roll-tilt-convention", "tilt-roll")
    for sensor in ("drill", "wrist"):
        assert fixed[sensor]["plausibility"]["plausible"], fixed[sensor]["plausibility"]
    # the identified mass agrees with the right-convention fit of the same physical tool
    assert fixed["drill"]["physics"]["mass_kg"] == pytest.approx(right["drill"]["physics"]["mass_kg"], rel=0.05)
    assert fixed["drill"]["physics"]["heldout"]["rmse"][0] < 0.7 * wrong["drill"]["physics"]["heldout"]["rmse"][0]
    art = load_artifact(tmp_path / "fixed.fsdcal")
    assert art.meta["tool_weight"]["drill"]["physics"]["convention"] == "tilt-roll"
