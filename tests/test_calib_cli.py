"""`fsd calibrate` end to end on trial files written by `fsd sim record` (faster than real time)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fsd_common.calibration.artifact import load_artifact
from fsd_common.cli import main
from fsd_common.config import load_config

SESSION = Path(__file__).resolve().parents[1] / "deploy" / "sessions" / "sim.yaml"


@pytest.fixture(scope="module")
def trials(tmp_path_factory) -> dict[str, list[Path]]:
    d = tmp_path_factory.mktemp("calib-trials")
    out: dict[str, list[Path]] = {"tw": [], "hf": []}
    for seed in (1, 2):
        p = d / f"tw{seed}.mcap"
        assert main(["sim", "record", "tool-weight-sweep", "-o", str(p), "--seed", str(seed), "-c", str(SESSION),
                     "--set", "grid=5"]) == 0
        out["tw"].append(p)
    for seed in (1, 2, 3):
        p = d / f"hf{seed}.mcap"
        assert main(["sim", "record", "hand-force", "-o", str(p), "--seed", str(seed), "-c", str(SESSION),
                     "--set", "trials=2", "--set", "pushes=3"]) == 0
        out["hf"].append(p)
    return out


def test_tool_weight_then_hand_force_then_show(trials, tmp_path, capsys) -> None:
    tw = tmp_path / "cal" / "tw.fsdcal"
    assert main(["calibrate", "tool-weight", *map(str, trials["tw"]), "-o", str(tw), "-q", "--degrees", "2-6"]) == 0
    art = load_artifact(tw)
    assert art.has_tool_weight("drill") and art.has_tool_weight("wrist") and not art.has_hand_force
    # the session's rig: section (nominal CAD), not the simulator's true 0.125 m
    assert art.tip_offset_m == pytest.approx(load_config(SESSION).rig["tip_offset_m"]) != pytest.approx(0.125)
    assert tw.with_suffix(".md").exists() and tw.with_suffix(".tool-weight.png").stat().st_size > 10_000
    rep = art.reports["tool_weight"]["drill"]
    assert np.all(np.array(rep["ratio_physics_over_bernstein"]) > 3)
    assert len(art.source_trials) == 2
    capsys.readouterr()

    hf = tmp_path / "cal" / "hf.fsdcal"
    assert main(["calibrate", "hand-force", *map(str, trials["hf"]), "--tool-weight", str(tw), "-o", str(hf),
                 "--quick", "-q", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    art2 = load_artifact(hf)
    assert printed["id"] == art2.id and art2.has_hand_force
    assert art2.hand_variant == printed["report"]["selected"]["variant"]
    assert art2.meta["derived_from"] == art.id
    assert "table1" in art2.reports["hand_force"] and "tool_weight" in art2.reports
    # Table 1 over rotated held-out trials: each of the 3 held out once, mean ± sd
    rot = art2.reports["hand_force"]["table1_rotated"]
    assert rot["rotations"] == 3 and sorted(rot["heldout_trials"]) == sorted(art2.source_trials[-3:])
    lin = rot["table"]["wrist-change"]["linear"]
    assert len(lin["mean_pct"]) == 6 and len(lin["sd_pct"]) == 6 and all(v >= 0 for v in lin["sd_pct"])
    assert art2.reports["hand_force"]["drill_to_wrist"]["rotation"].startswith("from the trials' rig metadata")
    assert hf.with_suffix(".hand-force.png").exists()
    # simulated trials carry the true leakage (/sim/truth): the report scores the models against it
    truth = art2.reports["hand_force"]["truth_relative_error"]
    assert truth is not None and max(truth[3:5]) < 0.3
    # the tool-weight models it was fitted against travel with it
    np.testing.assert_array_equal(art2.tool_weight("drill", 0.1, 0.1)[0], art.tool_weight("drill", 0.1, 0.1)[0])

    assert main(["calibrate", "show", str(hf)]) == 0
    out = capsys.readouterr().out
    assert art2.id in out and "Table 1" in out and f"tip offset {art2.tip_offset_m * 1e3:.1f} mm" in out
    assert main(["calibrate", "show", str(hf), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["id"] == art2.id


def test_hand_force_with_given_heldout_trials(trials, tmp_path, capsys) -> None:
    tw = tmp_path / "tw.fsdcal"
    assert main(["calibrate", "tool-weight", str(trials["tw"][0]), "-o", str(tw), "-q", "--degrees", "2-5",
                 "--no-figures"]) == 0
    hf = tmp_path / "hf.fsdcal"
    capsys.readouterr()
    assert main(["calibrate", "hand-force", *map(str, trials["hf"][:2]), "--test", str(trials["hf"][2]),
                 "--tool-weight", str(tw), "-o", str(hf), "--quick", "-q", "--json", "--models", "linear",
                 "--no-figures"]) == 0
    rep = json.loads(capsys.readouterr().out)["report"]
    assert rep["heldout_choice"] == "given" and len(rep["heldout_trials"]) == 1 and len(rep["train_trials"]) == 2
    assert load_artifact(hf).meta["hand_force"]["model"]["kind"] == "linear"
    assert rep["grid"] == "quick"
    # the demo's reduced grid runs, and the report says which grid ran
    assert main(["calibrate", "hand-force", *map(str, trials["hf"][:2]), "--test", str(trials["hf"][2]),
                 "--tool-weight", str(tw), "-o", str(hf), "--grid", "reduced", "-q", "--json", "--models", "linear",
                 "--no-figures"]) == 0
    rep = json.loads(capsys.readouterr().out)["report"]
    assert rep["grid"] == "reduced"


def test_show_refuses_a_bad_file_with_the_reason(tmp_path, capsys) -> None:
    p = tmp_path / "bad.fsdcal"
    p.write_bytes(b"FSDCAL\n\x09\x00" + b"\0" * 40)
    assert main(["calibrate", "show", str(p)]) == 1
    assert "unsupported format version 9" in capsys.readouterr().err
    assert main(["calibrate", "show", str(tmp_path / "none.fsdcal")]) == 1


def test_refuses_inputs_it_cannot_use(trials, tmp_path, capsys) -> None:
    # a missing trial or artifact is a refused input (exit 1), a bad flag a bad argument (exit 2)
    empty = tmp_path / "x.fsdcal"
    assert main(["calibrate", "tool-weight", "/nonexistent.mcap", "-o", str(empty)]) == 1
    assert main(["calibrate", "hand-force", str(trials["hf"][0]), "--tool-weight", str(tmp_path / "no.fsdcal"),
                 "-o", str(empty)]) == 1
    assert main(["calibrate", "tool-weight", str(trials["tw"][0]), "--degrees", "x"]) == 2
    assert not empty.exists()


def test_help_lists_every_command(capsys) -> None:
    with pytest.raises(SystemExit):
        main(["calibrate", "--help"])
    out = capsys.readouterr().out
    for cmd in ("tool-weight", "hand-force", "show", "push", "registration"):
        assert cmd in out
