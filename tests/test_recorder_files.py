"""Trial files without Zenoh: writer/reader round trip, crash recovery, catalog, export."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from scipy.io import loadmat

from fsd_common.catalog import Catalog, CatalogError
from fsd_common.cli import main as fsd_main
from fsd_common.messages import Health, JointState, TrialEvent, WrenchSample
from fsd_common.trialfile import (
    TrialFileError,
    TrialWriter,
    part_path,
    read_trial,
    recover_part,
    resolve_trial,
)
from services.recorder.export import export_trial, read_export

T0 = 1_800_000_000_000_000_000


def wrench(i: int, t: int, fz: float = 0.0) -> WrenchSample:
    return WrenchSample(stamp=t, seq=i, rdt_seq=i, ft_seq=i, status=0, force=(1.0, -2.0, fz), torque=(0.1, 0.2, 0.3),
                        frame="drill")


def make_trial(path: Path, label: str = "egg-point", *, seconds: float = 1.0, start: int = T0,
               trial_id: str | None = None, finish: bool = True, flush_every: int = 0,
               health: bool = False) -> TrialWriter | Path:
    w = TrialWriter(path, session="lab", flush_interval_s=0)
    tid = trial_id or f"lab-20270115-{path.stem}"
    w.add_metadata("trial", {"label": label, "trial": tid, "session": "lab", "start_ns": str(start),
                             "operator": "ana", "seq": path.stem.rsplit("-", 1)[-1]})
    w.add_attachment("session.yaml", "application/yaml", b"session: lab\n")
    n = int(seconds * 1000)
    for i in range(n):
        t = start + i * 1_000_000
        w.write("/drill/measured_cf", wrench(i + 1, t, fz=i * 0.001), t)
        if i % 2 == 0:  # wrist at 500 Hz, its fz a ramp in time (exact under linear interpolation)
            w.write("/wrist/measured_cf", wrench(i // 2 + 1, t + 300_000, fz=(t + 300_000 - start) / 1e9), t)
        if i % 10 == 0:
            w.write("/robot/measured_js", JointState(stamp=t, seq=i // 10 + 1, name=("x", "roll", "tilt"),
                                                     position=(0.1, 0.01 * i, 0.2), velocity=(), enabled=True), t)
        if flush_every and i % flush_every == flush_every - 1:
            w.flush()
    if health:
        w.write("/health/netft-bridge/drill", Health(stamp=start, service="netft-bridge", name="drill", state="ok",
                                                     rate_hz=1000.0, counters={"samples": n, "lost": 0},
                                                     last_error=""), start)
    w.write("/trial/event", TrialEvent(stamp=start, session="lab", trial=tid, label=label, event="start", text=""),
            start)
    if not finish:
        return w
    end = start + n * 1_000_000
    w.add_metadata("trial_end", {"trial": tid, "stop_ns": str(end), "status": "complete", "outcome": "ok",
                                 "streams": json.dumps({"/drill/measured_cf": {"lost": 0}})})
    return w.finish()


def test_writer_reader_round_trip(tmp_path):
    path = make_trial(tmp_path / "egg-point-001.mcap")
    assert path == tmp_path / "egg-point-001.mcap" and not part_path(path).exists()
    t = read_trial(path)
    assert t.topics == ["/drill/measured_cf", "/robot/measured_js", "/trial/event", "/wrist/measured_cf"]
    assert t.counts["/drill/measured_cf"] == 1000 and t.counts["/wrist/measured_cf"] == 500
    assert t.metadata["trial"]["label"] == "egg-point" and t.label == "egg-point"
    assert t.attachments == {"session.yaml": b"session: lab\n"}
    msgs = t.messages("/drill/measured_cf")
    assert msgs[5] == wrench(6, T0 + 5_000_000, fz=0.005)
    a = t.arrays("/drill/measured_cf")
    assert a["stamp"].dtype == np.int64 and a["force"].shape == (1000, 3) and a["torque"].shape == (1000, 3)
    np.testing.assert_allclose(a["force"][:, 2], np.arange(1000) * 0.001)
    js = t.arrays("/robot/measured_js")
    assert js["position"].shape == (100, 3) and js["enabled"].all()
    assert t.messages("/robot/measured_js")[0].name == ("x", "roll", "tilt")
    assert t.events()[0].event == "start"
    with pytest.raises(FileExistsError):
        TrialWriter(path, session="lab")
    with pytest.raises(KeyError):
        t.arrays("/nope")


def test_recover_part_keeps_every_complete_chunk(tmp_path):
    w = make_trial(tmp_path / "egg-path-001.mcap", finish=False, flush_every=100)
    assert isinstance(w, TrialWriter)
    w.flush()
    part = w.part
    data = part.read_bytes()
    w.abort()
    # a .part file reads too, up to its cut, marked incomplete
    live = tmp_path / "live.mcap.part"
    live.write_bytes(data[: len(data) // 2])
    tl = read_trial(live)
    assert not tl.complete and tl.label == "egg-point"
    assert 0 < tl.counts["/drill/measured_cf"] < 1000
    assert list(tl.arrays("/drill/measured_cf")["seq"]) == list(range(1, tl.counts["/drill/measured_cf"] + 1))
    # a crash cuts the file anywhere: every cut still recovers a valid prefix
    for cut in (len(data), len(data) - 7, len(data) // 2, len(data) // 3 + 11):
        p = tmp_path / f"cut{cut}.mcap.part"
        p.write_bytes(data[:cut])
        rec = recover_part(p, extra_metadata={"recovery": {"reason": "test"}})
        assert not p.exists() and rec.path == tmp_path / f"cut{cut}.mcap"
        t = read_trial(rec.path)
        assert t.complete and t.metadata["recovery"]["reason"] == "test"
        assert t.metadata["trial"]["label"] == "egg-point"
        seq = t.arrays("/drill/measured_cf")["seq"]
        assert list(seq) == list(range(1, len(seq) + 1))  # an unbroken prefix
        if cut == len(data):
            assert len(seq) == 1000
        else:
            assert len(seq) >= 100 * ((cut * 9 // 10) // (len(data) // 10)) - 100


def _library(root: Path) -> dict[str, Path]:
    day1, day2 = root / "lab" / "2027-01-15", root / "lab" / "2027-01-16"
    day2_ns = T0 + 86_400 * 10**9
    return {
        "a": make_trial(day1 / "egg-point-001.mcap", seconds=0.2),
        "b": make_trial(day1 / "egg-point-002.mcap", seconds=0.2, start=T0 + 10**9),
        "c": make_trial(day2 / "freehand-001.mcap", "freehand", seconds=0.2, start=day2_ns,
                        trial_id="lab-20270116-freehand-001"),
    }


def test_catalog_queries_exclude_reindex(tmp_path, capsys):
    data = tmp_path / "data"
    files = _library(data)
    with Catalog(data) as cat:
        assert cat.reindex() == {"indexed": 3, "unreadable": 0, "removed": 0}
        rows = cat.list()
        assert [r["label"] for r in rows] == ["egg-point", "egg-point", "freehand"]
        assert [r["id"] for r in cat.list(label="egg-point")] == ["lab-20270115-egg-point-001",
                                                                 "lab-20270115-egg-point-002"]
        assert [r["label"] for r in cat.list(since_ns=T0 + 2 * 10**9)] == ["freehand"]
        r = cat.get("lab-20270115-egg-point-001")
        assert r["status"] == "complete" and r["operator"] == "ana" and r["counts"]["/drill/measured_cf"] == 200
        assert r["path"] == "lab/2027-01-15/egg-point-001.mcap"
        assert cat.find("freehand-001")["id"] == "lab-20270116-freehand-001"
        with pytest.raises(CatalogError, match="ambiguous"):
            cat.find("egg-point")
        with pytest.raises(CatalogError, match="reason"):
            cat.exclude("lab-20270115-egg-point-002", " ")
        cat.exclude("lab-20270115-egg-point-002", "burr slipped")
        cat.set_metrics("lab-20270115-egg-point-002", {"rmse_n": 0.12})
        # rebuild from the files: exclusions and metrics survive, a deleted file's row goes
        files["a"].unlink()
        assert cat.reindex() == {"indexed": 2, "unreadable": 0, "removed": 1}
        r = cat.get("lab-20270115-egg-point-002")
        assert r["excluded"] and r["exclude_reason"] == "burr slipped" and r["metrics"] == {"rmse_n": 0.12}
        assert [x["id"] for x in cat.list(include_excluded=False)] == ["lab-20270116-freehand-001"]
        rowid = cat.get("lab-20270116-freehand-001")["rowid"]
    # a path or a catalog id wherever a TRIAL is taken
    assert resolve_trial(files["c"], data) == files["c"]
    assert resolve_trial("lab-20270116-freehand-001", data) == files["c"]
    assert resolve_trial(str(rowid), data) == files["c"]
    with pytest.raises(Exception, match="neither a file nor a trial"):
        resolve_trial("nope-001", data)
    # the CLI
    dd = ["--data-dir", str(data)]
    assert fsd_main(["trials", "list", *dd]) == 0
    out = capsys.readouterr().out
    assert "freehand-001" in out and "excluded: burr slipped" in out
    assert fsd_main(["trials", "list", "--label", "freehand", "--json", *dd]) == 0
    assert [r["label"] for r in json.loads(capsys.readouterr().out)] == ["freehand"]
    assert fsd_main(["trials", "list", "--since", "2027-01-16", "--json", *dd]) == 0
    assert len(json.loads(capsys.readouterr().out)) == 1
    assert fsd_main(["trials", "show", "freehand-001", *dd]) == 0
    assert "lab-20270116-freehand-001" in capsys.readouterr().out
    assert fsd_main(["trials", "exclude", "freehand-001", "--reason", "test run", *dd]) == 0
    assert fsd_main(["trials", "show", "nope", *dd]) == 1
    assert fsd_main(["trials", "exclude", "nope", "--reason", "x", *dd]) == 1
    assert fsd_main(["trials", "reindex", *dd]) == 0
    assert "indexed 2" in capsys.readouterr().out
    with Catalog(data) as cat:
        assert cat.get("lab-20270116-freehand-001")["exclude_reason"] == "test run"


@pytest.mark.parametrize("fmt", ["csv", "parquet", "mat"])
def test_export_round_trip(tmp_path, fmt, capsys):
    data = tmp_path / "data"
    path = make_trial(data / "lab" / "2027-01-15" / "egg-point-001.mcap", seconds=0.5, health=True)
    t = read_trial(path)
    out = tmp_path / "out"
    if fmt == "csv":  # through the CLI, by catalog id
        with Catalog(data) as cat:
            cat.reindex()
        assert fsd_main(["export", "lab-20270115-egg-point-001", "--format", "csv", "--out", str(out),
                         "--data-dir", str(data)]) == 0
        files = [Path(x) for x in capsys.readouterr().out.split()]
    else:
        files = export_trial(t, fmt, out)
    drill = t.arrays("/drill/measured_cf")
    wrist = t.arrays("/wrist/measured_cf")
    robot = t.arrays("/robot/measured_js")
    if fmt == "mat":
        m = loadmat(files[0], squeeze_me=True, struct_as_record=False)
        d = m["drill_measured_cf"]
        np.testing.assert_array_equal(d.stamp.astype(np.int64), drill["stamp"])
        np.testing.assert_array_equal(d.acq_time.astype(np.int64), drill["acq_time"])
        np.testing.assert_allclose(d.force_z, drill["force"][:, 2])
        res = m["resampled"]
        wz = res.wrist_measured_cf__force_z
        stamp = res.acq_time.astype(np.int64)
        enabled = res.robot_measured_js__enabled
        seq = res.robot_measured_js__seq
        assert m["metadata"].trial.label == "egg-point"
        # metadata JSON strings arrive as structs, with valid names
        assert m["metadata"].trial_end.streams.drill_measured_cf.lost == 0
        assert m["units"].drill_measured_cf.force_z == "N" and m["units"].drill_measured_cf.t == "s"
        assert m["units"].robot_measured_js.position_roll == "rad"
        assert "recorder's clock" in m["columns"].drill_measured_cf.acq_time
        ident = re.compile(r"^[A-Za-z][A-Za-z0-9_]{0,62}$")
        for name in (k for k in m if not k.startswith("__")):
            assert ident.match(name), name
            for f in m[name]._fieldnames:
                assert ident.match(f), (name, f)
    else:
        names = {f.name.split(".")[-2]: f for f in files}
        assert set(names) == {"drill_measured_cf", "wrist_measured_cf", "robot_measured_js", "trial_event",
                              "health_netft_bridge_drill", "resampled", "columns" if fmt == "csv" else "resampled"}
        h = read_export(names["health_netft_bridge_drill"])
        assert json.loads(h["counters"][0]) == {"lost": 0, "samples": 500}
        d = read_export(names["drill_measured_cf"])
        assert list(d.columns[:2]) == ["t", "acq_time"]
        np.testing.assert_array_equal(d["stamp"].to_numpy(), drill["stamp"])
        np.testing.assert_array_equal(d["acq_time"].to_numpy(), drill["acq_time"])
        np.testing.assert_allclose(d["t"].to_numpy(), (drill["acq_time"] - T0) / 1e9)
        np.testing.assert_allclose(d[["force_x", "force_y", "force_z"]].to_numpy(), drill["force"])
        assert list(d["frame"].unique()) == ["drill"]
        js = read_export(names["robot_measured_js"])
        assert {"position_x", "position_roll", "position_tilt"} <= set(js.columns)
        w = read_export(names["wrist_measured_cf"])
        np.testing.assert_array_equal(w["seq"].to_numpy(), wrist["seq"])
        res = read_export(names["resampled"])
        assert len(res) == len(drill["stamp"])
        assert not [c for c in res.columns if res[c].dtype == object], "text columns are not resampled"
        wz = res["wrist_measured_cf.force_z"].to_numpy()
        stamp = res["acq_time"].to_numpy()
        enabled = res["robot_measured_js.enabled"].to_numpy()
        seq = res["robot_measured_js.seq"].to_numpy()
        if fmt == "parquet":
            import pyarrow.parquet as pq

            schema = pq.read_schema(names["drill_measured_cf"])
            assert schema.field("force_z").metadata[b"unit"] == b"N"
            assert schema.field("torque_x").metadata[b"unit"] == "N·m".encode()
            assert schema.field("t").metadata[b"unit"] == b"s"
            assert b"recorder's clock" in schema.field("acq_time").metadata[b"description"]
            about = json.loads(schema.metadata[b"fsd"])
            assert about["topic"] == "/drill/measured_cf" and about["columns"]["acq_time"]["unit"] == "ns"
        else:
            cols = read_export(names["columns"])
            row = cols[(cols.table == "drill_measured_cf") & (cols.column == "force_z")]
            assert list(row.unit) == ["N"]
    # wrist fz is its own time in s since start: interpolated at the drill stamps it equals them
    inside = (stamp >= wrist["acq_time"][0]) & (stamp <= wrist["acq_time"][-1])
    assert inside.sum() > 0.9 * len(stamp)
    np.testing.assert_allclose(wz[inside], (stamp[inside] - T0) / 1e9, atol=1e-9)
    assert np.isnan(wz[~inside]).all()
    # counters and booleans are the nearest earlier row's, never interpolated
    assert (enabled.dtype == np.bool_ if fmt != "mat" else set(np.unique(enabled)) == {1}) and enabled.all()
    prev = np.searchsorted(robot["acq_time"], stamp, side="right") - 1
    np.testing.assert_array_equal(seq, np.where(prev >= 0, robot["seq"][np.clip(prev, 0, None)], -1))


@pytest.mark.parametrize("compression", ["ZSTD", "LZ4", "NONE"])
def test_fast_message_path_is_byte_identical_to_mcap(compression):
    """_fast_adder writes into mcap's Writer internals (5x cheaper than add_message: docs/benchmarks.md);
    pyproject.toml pins mcap to the range this was checked on, and this says when a release differs."""
    import io

    from mcap.writer import CompressionType, Writer

    from fsd_common.trialfile import _fast_adder

    def write(fast: bool) -> bytes:
        buf = io.BytesIO()
        w = Writer(buf, compression=getattr(CompressionType, compression), chunk_size=3000)
        w.start("fsd", "test")
        sid = w.register_schema("s", "jsonschema", b"{}")
        chans = [w.register_channel(t, "json", sid) for t in ("/a", "/b")]
        add = _fast_adder(w, 3000) if fast else w.add_message
        assert add is not None, "mcap's Writer internals changed: the fast path is off"
        for i in range(5000):
            add(chans[i % 2], 10_000 + 7 * i - i % 5, b'{"i":%d}' % i, 5 + i, (3 * i) & 0xFFFFFFFF)
            if i % 1500 == 0:
                w.flush()
        w.finish()
        return buf.getvalue()

    assert write(True) == write(False)


@pytest.mark.parametrize("content", [b"", b"session: lab\n", b"\x89PNG\r\n\x1a\n" + bytes(64), b"\x89MCAP"])
def test_every_command_refuses_a_file_that_is_not_mcap(tmp_path, capsys, content):
    """A YAML file, a PNG, an empty file or a cut magic: exit 1 and one line naming the file, from
    every command that takes a trial, and a TrialFileError from read_trial (not an empty trial)."""
    bad = tmp_path / "errors.png"
    bad.write_bytes(content)
    out = tmp_path / "out"
    for argv in (["info", str(bad)], ["info", str(bad), "--json"], ["export", str(bad), "--out", str(out)],
                 ["export", str(bad), "--format", "mat", "--out", str(out)],
                 ["trials", "show", str(bad), "--data-dir", str(tmp_path)],
                 ["analyze", str(bad), "--data-dir", str(tmp_path), "--out", str(out), "--no-catalog"]):
        assert fsd_main(argv) == 1, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "not an MCAP file" in err[0] and str(bad) in err[0], (argv, err)
    assert not out.exists() or not any(out.iterdir())
    with pytest.raises(TrialFileError, match="not an MCAP file"):
        read_trial(bad)
    with pytest.raises(TrialFileError, match="a directory"):
        read_trial(tmp_path)


def test_info_on_an_mcap_file_fsd_did_not_write(tmp_path, capsys):
    """`fsd info` reads any MCAP file: channels, counts, rates from log times, no trial fields."""
    from mcap.writer import Writer

    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start("ros2", "someone else")
        sid = w.register_schema("std_msgs/String", "ros2msg", b"string data")
        cid = w.register_channel("/chatter", "cdr", sid)
        for i in range(101):
            w.add_message(cid, T0 + i * 10_000_000, b"\x00\x01\x00\x00", T0 + i * 10_000_000, i)
        w.finish()
    assert fsd_main(["info", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert not info["fsd_trial"] and info["messages"] == 101
    assert info["topics"]["/chatter"]["schema"] == "std_msgs/String"
    assert info["topics"]["/chatter"]["rate_hz"] == pytest.approx(100.0)
    assert info["file_span_s"] == pytest.approx(1.0)
    assert fsd_main(["info", str(path)]) == 0
    text = capsys.readouterr().out
    assert "/chatter" in text and "not an fsd trial" in text


def test_info_and_trials_show_on_a_recorded_trial(tmp_path, capsys):
    data = tmp_path / "data"
    path = make_trial(data / "lab" / "2027-01-15" / "egg-point-001.mcap", seconds=1.0)
    assert fsd_main(["info", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["label"] == "egg-point" and info["operator"] == "ana" and info["status"] == "complete"
    assert info["topics"]["/drill/measured_cf"]["rate_hz"] == pytest.approx(1000.0)
    assert info["topics"]["/wrist/measured_cf"]["rate_hz"] == pytest.approx(500.0)
    assert info["topics"]["/drill/measured_cf"]["schema"] == "fsd.WrenchSample"
    assert info["duration_s"] == pytest.approx(1.0)
    # a file outside the catalog: shown from the file, not a KeyError
    assert fsd_main(["trials", "show", str(path), "--data-dir", str(tmp_path / "elsewhere")]) == 0
    out = capsys.readouterr().out
    assert "not in the catalog" in out and "/drill/measured_cf" in out and "1000.000" in out
    with Catalog(data) as cat:
        cat.reindex()
    assert fsd_main(["trials", "show", "egg-point-001", "--data-dir", str(data)]) == 0
    out = capsys.readouterr().out
    assert "Catalog id:" in out and "lab-20270115-egg-point-001" in out
    lines = [ln for ln in out.splitlines() if ln.strip().startswith("/") and ln.split()[2][0].isdigit()]
    assert len(lines) == 3
    # aligned: every topic row has its rate column at the same place
    cols = {ln.index(ln.split()[2]) + len(ln.split()[2]) for ln in lines}
    assert len(cols) == 1, lines


def test_export_never_interpolates_across_a_dropout(tmp_path):
    """A robot bridge silent for 6 s (SIGSTOP): every drill row inside the hole has NaN robot floats,
    -1 robot integers and robot_measured_js_gap True; rows where the robot streamed do not."""
    path = tmp_path / "egg-point-001.mcap"
    w = TrialWriter(path, session="lab", flush_interval_s=0)
    w.add_metadata("trial", {"label": "egg-point", "trial": "lab-1", "session": "lab", "start_ns": str(T0)})
    hole = (T0 + 2_000_000_000, T0 + 8_000_000_000)
    for i in range(1000):  # drill at 100 Hz for 10 s
        t = T0 + i * 10_000_000
        w.write("/drill/measured_cf", wrench(i + 1, t), t)
    for i in range(2000):  # robot at 200 Hz, silent from 2 s to 8 s
        t = T0 + i * 5_000_000
        if not hole[0] < t < hole[1]:
            w.write("/robot/measured_js", JointState(stamp=t, seq=i + 1, name=("x", "roll", "tilt"),
                                                     position=(0.1 + i * 1e-4, 0.01, 0.2), velocity=(0.5, 0.0, 0.0),
                                                     enabled=True), t)
    path = w.finish()
    res = read_export(next(p for p in export_trial(read_trial(path), "parquet", tmp_path / "out")
                           if p.name.endswith(".resampled.parquet")))
    t = res["acq_time"].to_numpy()
    inside = (t > hole[0] + 5_000_000) & (t < hole[1] - 5_000_000)  # strictly between the last and first state
    assert inside.sum() >= 590
    gap = res["robot_measured_js_gap"].to_numpy()
    assert gap[inside].all()
    assert not gap[(t < hole[0]) | (t > hole[1])].any()
    for c in ("position_x", "position_roll", "velocity_x"):
        col = res[f"robot_measured_js.{c}"].to_numpy()
        assert np.isnan(col[inside]).all(), c
        assert np.isfinite(col[(t < hole[0]) | (t > hole[1])]).all(), c
    assert (res["robot_measured_js.seq"].to_numpy()[inside] == -1).all()
    assert not res["robot_measured_js.enabled"].to_numpy()[inside].any()


def test_export_of_a_file_cut_short_warns_or_refuses(tmp_path, capsys):
    """A trial file cut short: what could be read is exported with a warning (exit 0); a file cut
    before any readable message is refused (exit 1, one line naming it), never an empty export."""
    whole = make_trial(tmp_path / "egg-point-001.mcap", seconds=3.0, flush_every=200)
    data = whole.read_bytes()
    cut = tmp_path / "cut" / "egg-point-001.mcap"
    cut.parent.mkdir()
    cut.write_bytes(data[: len(data) // 2])
    assert fsd_main(["export", str(cut), "--format", "csv", "--out", str(tmp_path / "o1")]) == 0
    out = capsys.readouterr()
    assert "cut short" in out.err and "messages before the cut" in out.err
    drill = next(Path(x) for x in out.out.split() if x.endswith(".drill_measured_cf.csv"))
    n = len(read_export(drill))
    assert 0 < n < 3000
    cut.write_bytes(data[:200])
    assert fsd_main(["export", str(cut), "--format", "csv", "--out", str(tmp_path / "o2")]) == 1
    out = capsys.readouterr()
    assert str(cut) in out.err and "nothing to export" in out.err
    assert not (tmp_path / "o2").exists()


def test_every_export_column_is_named_and_has_a_unit(tmp_path):
    """Every recorded message type, exported: no column is an unnamed component (`offset_0`), and
    every numeric column has a unit in columns.csv (`1` for a count, a flag or an id), text none
    (issue 29: recorder_clock t0..t3, compensator_status offset_0..5, rezero_pose_0/1, loaded_at...)."""
    import csv
    import dataclasses
    import typing

    from fsd_common.keys import _TOPIC_SCHEMAS, Topics
    from fsd_common.messages import all_message_types
    from tests.test_messages import _value as sample_value  # a value of every field type

    types = all_message_types()
    topics = {t: s for t, s in _TOPIC_SCHEMAS.items() if s in types and t != Topics.TRIAL_LOG}
    topics |= {"/drill/measured_cf": "fsd.WrenchSample", "/robot/measured_js": "fsd.JointState",
               "/health/netft-bridge/drill": "fsd.Health"}
    w = TrialWriter(tmp_path / "all-001.mcap", session="lab", flush_interval_s=0)
    w.add_metadata("trial", {"label": "all", "trial": "lab-1", "session": "lab", "start_ns": str(T0)})
    for topic, schema in topics.items():
        cls = types[schema]
        hints = typing.get_type_hints(cls)
        fields = {f.name: sample_value(hints[f.name]) for f in dataclasses.fields(cls)}
        if "stamp" in fields:
            fields["stamp"] = T0
        if schema == "fsd.JointState":
            fields |= {"name": ("x", "roll"), "position": (0.1, 0.2), "velocity": (0.0, 0.0)}
        if schema == "fsd.TipForce":
            fields |= {"force": (0.0, 0.3, 0.4), "magnitude": 0.5, "wrench": (0.0, 0.0, 0.4, 0.0, 0.0, 0.0)}
        for i in range(3):
            w.write(topic, cls(**(fields | ({"seq": i + 1} if "seq" in fields else {}))), T0 + i * 1_000_000)
    path = w.finish()
    files = export_trial(read_trial(path), "csv", tmp_path / "out")
    with next(f for f in files if f.name.endswith(".columns.csv")).open() as fh:
        rows = list(csv.DictReader(fh))
    tables = {f.name.split(".")[-2]: read_export(f) for f in files if not f.name.endswith(".columns.csv")}
    seen = set()
    for r in rows:
        table, column, unit = r["table"], r["column"], r["unit"]
        leaf = column.rpartition(".")[2]
        assert not re.search(r"_\\d+$", leaf), f"{table}.{column}: an unnamed component"
        frame = tables[table]
        numeric = column in frame and frame[column].dtype.kind in "iufb"
        if numeric:
            assert unit, f"{table}.{column}: no unit (numbers need one; '1' for a count or a flag)"
        seen.add(table)
    assert {"recorder_clock", "compensator_status", "sim_truth", "tip_measured_cf", "drill_measured_cf"} <= seen
