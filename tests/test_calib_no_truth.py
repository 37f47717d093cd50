"""Nothing in the fitted path reads the simulator's truth: trial files stripped of the `sim`
metadata record and the /sim/truth stream give the same calibration, array for array."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.writer import Writer

from fsd_common.calibration.artifact import load_artifact
from fsd_common.cli import main
from fsd_common.trialfile import iter_records, read_trial

SIM = Path(__file__).resolve().parents[1] / "deploy" / "sessions" / "sim.yaml"


def _strip_truth(src: Path, dst: Path) -> Path:
    """A copy of a trial file without the simulator's truth (what a lab's file is like)."""
    with open(dst, "wb") as f:
        w = Writer(f)
        w.start("fsd", "test")
        schemas: dict[int, int] = {}
        chans: dict[int, int] = {}
        for rec in iter_records(src):
            if isinstance(rec, Schema) and rec.id not in schemas:
                schemas[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel) and rec.id not in chans and rec.topic != "/sim/truth":
                chans[rec.id] = w.register_channel(rec.topic, rec.message_encoding, schemas[rec.schema_id],
                                                   dict(rec.metadata))
            elif isinstance(rec, Message) and rec.channel_id in chans:
                w.add_message(chans[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
            elif isinstance(rec, Metadata) and rec.name != "sim":
                w.add_metadata(rec.name, dict(rec.metadata))
            elif isinstance(rec, Attachment):
                w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
        w.finish()
    t = read_trial(dst)
    assert "sim" not in t.metadata and "/sim/truth" not in t.topics and "rig" in t.metadata
    return dst


@pytest.fixture(scope="module")
def trials(tmp_path_factory) -> dict[str, dict[str, list[Path]]]:
    d = tmp_path_factory.mktemp("no-truth")
    out: dict[str, dict[str, list[Path]]] = {"with": {"tw": [], "hf": []}, "without": {"tw": [], "hf": []}}
    for kind, scenario, sets in (("tw", "tool-weight-sweep", ["grid=4"]),
                                 ("hf", "hand-force", ["trials=2", "pushes=3"])):
        for seed in (1, 2, 3) if kind == "hf" else (1, 2):
            p = d / f"{kind}{seed}.mcap"
            args = ["sim", "record", scenario, "-o", str(p), "--seed", str(seed), "-c", str(SIM)]
            for x in sets:
                args += ["--set", x]
            assert main(args) == 0
            out["with"][kind].append(p)
            out["without"][kind].append(_strip_truth(p, d / f"{kind}{seed}-lab.mcap"))
    return out


def _calibrate(paths: dict[str, list[Path]], out: Path) -> object:
    tw, hf = out / "tw.fsdcal", out / "hf.fsdcal"
    assert main(["calibrate", "tool-weight", *map(str, paths["tw"]), "-o", str(tw), "-q", "--degrees", "2-4",
                 "--no-figures"]) == 0
    assert main(["calibrate", "hand-force", *map(str, paths["hf"]), "--tool-weight", str(tw), "-o", str(hf),
                 "--quick", "--models", "linear", "-q", "--no-figures"]) == 0
    return load_artifact(hf)


def test_stripping_the_truth_changes_no_fitted_number(trials, tmp_path, capsys):
    a = _calibrate(trials["with"], tmp_path / "a")
    b = _calibrate(trials["without"], tmp_path / "b")
    capsys.readouterr()
    assert a.tip_offset_m == b.tip_offset_m
    assert set(a.arrays) == set(b.arrays) and a.arrays
    for name in a.arrays:
        np.testing.assert_array_equal(a.arrays[name], b.arrays[name], err_msg=name)
    assert a.meta["tool_weight"] == b.meta["tool_weight"] and a.meta["hand_force"] == b.meta["hand_force"]
    # the truth only feeds the report's oracle comparison, which says so
    assert a.reports["hand_force"]["truth_relative_error"] is not None
    assert b.reports["hand_force"]["truth_relative_error"] is None
