"""`fsd export --format rosbag2`: a trial as a ROS 2 bag, read back with rosbags and compared, value
by value, with `read_trial` (real files, no mocks)."""

from __future__ import annotations

import dataclasses
import json
import typing
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader

from fsd_common.cli import main as fsd_main
from fsd_common.messages import Message, SimTruth, TipAlarm, TipForce, TrialEvent
from fsd_common.trialfile import Trial, TrialWriter, read_trial
from services.compensator.messages import CompensatorStatus
from services.recorder.conventions import LOG_SCHEMA, LOG_SCHEMA_NAME, LOG_TOPIC, foxglove_log
from services.recorder.export import export_trial
from services.recorder.rosbag import ros_topic
from tests.test_recorder_files import T0, make_trial

WRENCH = "geometry_msgs/msg/WrenchStamped"


def bag_trial(path: Path) -> Path:
    """make_trial's drill, wrist, robot, health and start event, plus a tip stream, a tip alarm, a
    sim truth, a compensator status (maps of every kind), a stop event (a warning) and the events'
    foxglove.Log copy (a foreign topic: not exported)."""
    w = make_trial(path, finish=False, health=True)
    assert isinstance(w, TrialWriter)
    for i in range(0, 1000, 5):
        t = T0 + i * 1_000_000
        f = (0.5, -0.25 * i / 1000, 1.0 + i / 1000)
        w.write("/tip/measured_cf", TipForce(
            stamp=t, seq=i + 1, force=f, magnitude=float(np.linalg.norm(f)), wrench=(*f, 0.01, 0.02, -0.03),
            tool_weight=(0.0, 0.0, -1.5, 0.0, 0.0, 0.0), hand_force=(0.1, 0.0, 0.0, 0.0, 0.0, 0.001),
            calibration="cal-7", flags=("moving",) if i % 2 else (), latency_ns=250_000 + i), t + 400_000)
        if i % 50 == 0:
            w.write("/tip/alarm", TipAlarm(stamp=t, state="ok", magnitude=1.0, warn_level=2.0, limit_level=3.0,
                                           flags=("stale", "moving")), t)
            w.write("/sim/truth", SimTruth(stamp=t, rdt_seq=i + 1, ft_seq=i + 1, tip_force=f,
                                           tool_weight=(0, 0, -1.5, 0, 0, 0), leakage=(0.1,) * 6,
                                           hand_force=(1, 2, 3, 0.1, 0.2, 0.3), contact=i > 500,
                                           scenario="egg-point", step=i // 50), t)
    w.write("/compensator/status", CompensatorStatus(
        stamp=T0 + 1, name="compensator", state="ok", calibration="cal-7", source="push", loaded_at=T0 - 5,
        artifact_path="/x/cal-7.fsdcal", watch_path="", info={"kind": "tool-weight", "n": "12"},
        offset=(0.1, 0.2, 0.3, 0.0, 0.0, 0.01), rezero_stamp=0, rezero_pose=(0.1, -0.2), last_refusal="",
        refused_at=0, send_tip=False, scheduling="other", counters={"drill": 1000, "published": 200},
        latency={"stamp_p50": 0.25, "stamp_p99": 1.5}, motion_model={}, in_domain=1.0), T0 + 1)
    stop = TrialEvent(stamp=T0 + 999_000_000, session="lab", trial="lab-20270115-egg-point-001", label="egg-point",
                      event="gaps", text="wrist: 1 gap")
    w.write("/trial/event", stop, stop.stamp)
    w.write_foreign(LOG_TOPIC, LOG_SCHEMA_NAME, LOG_SCHEMA, foxglove_log(stop), stop.stamp)
    w.add_metadata("trial_end", {"trial": "lab-20270115-egg-point-001", "stop_ns": str(T0 + 10**9),
                                 "status": "complete", "outcome": "ok"})
    return w.finish()


# what each trial topic becomes: (bag topic, ROS type) per view, the standard one first
EXPECTED = {
    "/drill/measured_cf": [("/drill/measured_cf", WRENCH), ("/drill/measured_cf/fsd", "fsd_msgs/msg/WrenchSample")],
    "/wrist/measured_cf": [("/wrist/measured_cf", WRENCH), ("/wrist/measured_cf/fsd", "fsd_msgs/msg/WrenchSample")],
    "/tip/measured_cf": [("/tip/measured_cf", WRENCH), ("/tip/measured_cf/fsd", "fsd_msgs/msg/TipForce")],
    "/robot/measured_js": [("/robot/measured_js", "sensor_msgs/msg/JointState"),
                           ("/robot/measured_js/fsd", "fsd_msgs/msg/JointState")],
    "/health/netft-bridge/drill": [("/health/netft_bridge/drill", "diagnostic_msgs/msg/DiagnosticArray"),
                                   ("/health/netft_bridge/drill/fsd", "fsd_msgs/msg/Health")],
    "/trial/event": [("/trial/event", "rcl_interfaces/msg/Log"), ("/trial/event/fsd", "fsd_msgs/msg/TrialEvent")],
    "/tip/alarm": [("/tip/alarm", "fsd_msgs/msg/TipAlarm")],
    "/sim/truth": [("/sim/truth", "fsd_msgs/msg/SimTruth")],
    "/compensator/status": [("/compensator/status", "fsd_msgs/msg/CompensatorStatus")],
}


def read_bag(bag: Path) -> tuple[dict[str, tuple[str, int]], dict[str, list[tuple[int, Any]]], dict[str, Any]]:
    """Per bag topic: (type, count) as rosbags reports them, and the (log time, message) list."""
    with AnyReader([bag]) as reader:
        conns = {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
        msgs: dict[str, list[tuple[int, Any]]] = {c.topic: [] for c in reader.connections}
        times = [ts for _, ts, _ in reader.messages()]
        for c, ts, raw in reader.messages():
            msgs[c.topic].append((ts, reader.deserialize(raw, c.msgtype)))
        assert reader.message_count == sum(n for _, n in conns.values()) == len(times)
        assert {t: (i.msgtype, i.msgcount) for t, i in reader.topics.items()} == conns
    assert times == sorted(times), "the bag is in log-time order"
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    return conns, msgs, meta


def stamp_ns(t: Any) -> int:
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


def record_back(cls: type[Message], ros: Any) -> Message:
    """The fsd message an fsd_msgs record stands for: each field by its name, a map from its
    `_keys`/`_values` pair, a free-form map from its JSON text."""
    hints = typing.get_type_hints(cls)
    d: dict[str, Any] = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        tp = hints[f.name]
        if typing.get_origin(tp) is dict:
            if typing.get_args(tp)[1] is Any:
                d[f.name] = json.loads(getattr(ros, f.name))
            else:
                keys, values = getattr(ros, f"{f.name}_keys"), getattr(ros, f"{f.name}_values")
                d[f.name] = dict(zip(keys, np.asarray(values).tolist() if not isinstance(values, list) else values,
                                     strict=True))
        else:
            v = getattr(ros, f.name)
            d[f.name] = v.tobytes() if tp is bytes else (v.tolist() if isinstance(v, np.ndarray) else v)
    return cls.from_dict(d)


def check_standard(topic: str, m: Any, ros: Any, acq: int) -> None:
    """One standard-typed message against its fsd message."""
    if topic.endswith("/measured_cf"):
        assert stamp_ns(ros.header.stamp) == acq
        w = ros.wrench
        assert [w.force.x, w.force.y, w.force.z] == list(m.force)
        if isinstance(m, TipForce):
            assert ros.header.frame_id == "drill" and [w.torque.x, w.torque.y, w.torque.z] == [0.0, 0.0, 0.0]
        else:
            assert ros.header.frame_id == m.frame and [w.torque.x, w.torque.y, w.torque.z] == list(m.torque)
    elif topic == "/robot/measured_js":
        assert stamp_ns(ros.header.stamp) == acq
        assert ros.name == list(m.name) and ros.position.tolist() == list(m.position)
        assert ros.velocity.tolist() == list(m.velocity) and ros.effort.size == 0
    elif topic.startswith("/health/"):
        assert stamp_ns(ros.header.stamp) == acq
        (s,) = ros.status
        level = {"ok": 0, "degraded": 1, "error": 2}.get(m.state, 3)
        assert (s.level, s.name, s.message) == (level, f"{m.service}/{m.name}", m.last_error or m.state)
        values = {kv.key: kv.value for kv in s.values}
        assert values == {"state": m.state, "rate_hz": repr(m.rate_hz), **{k: str(v) for k, v in m.counters.items()}}
    elif topic == "/trial/event":
        assert stamp_ns(ros.stamp) == acq
        fox = foxglove_log(m)
        assert ros.msg == fox["message"] and ros.name == m.trial
        assert ros.level == (30 if m.event == "gaps" else 20)
    else:
        raise AssertionError(f"no standard type expected for {topic}")


def check_bag_equals_trial(bag: Path, trial: Trial) -> None:
    conns, msgs, meta = read_bag(bag)
    want_topics = {t: v for t, v in EXPECTED.items() if t in trial.fsd_topics}
    assert conns == {bt: (typ, trial.counts[t]) for t, views in want_topics.items() for bt, typ in views}
    assert meta["storage_identifier"] == "mcap" and meta["version"] == 8
    for topic, views in want_topics.items():
        cls = trial.message_class(topic)
        acq = trial.acquisition_time(topic).ns
        order = np.argsort(acq, kind="stable")
        stored = trial.messages(topic)
        fsd = [stored[i] for i in order]
        acq_sorted = [int(acq[i]) for i in order]
        for bag_topic, typ in views:
            got = msgs[bag_topic]
            assert [ts for ts, _ in got] == acq_sorted, f"{bag_topic}: log time = acquisition time"
            for (_, ros), m, a in zip(got, fsd, acq_sorted, strict=True):
                if typ.startswith("fsd_msgs/"):
                    assert record_back(cls, ros) == m, bag_topic
                    if hasattr(ros, "header"):
                        assert stamp_ns(ros.header.stamp) == a
                else:
                    check_standard(topic, m, ros, a)


def test_bag_is_ros2_with_every_value_of_read_trial(tmp_path):
    src = bag_trial(tmp_path / "egg-point-001.mcap")
    trial = read_trial(src)
    assert LOG_TOPIC in trial.topics and set(EXPECTED) == set(trial.fsd_topics)
    bag = tmp_path / "bag"
    written = export_trial(trial, "rosbag2", bag)
    assert written == [bag / "metadata.yaml", bag / "bag.mcap"]
    # the MCAP itself: profile ros2, ros2msg schemas, cdr messages, zstd chunks
    with open(bag / "bag.mcap", "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert summary is not None
        assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
        assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
        assert {ci.compression for ci in summary.chunk_indexes} == {"zstd"}
    check_bag_equals_trial(bag, trial)
    _, _, meta = read_bag(bag)
    custom = meta["custom_data"]
    assert custom["fsd.trial"] == "lab-20270115-egg-point-001" and custom["fsd.skipped"] == LOG_TOPIC
    assert json.loads(custom["fsd.metadata.trial"]) == trial.metadata["trial"]
    # the shipped .msg files are what the bag's schemas were made from
    with AnyReader([bag]) as r:
        tip = next(c for c in r.connections if c.msgtype == "fsd_msgs/msg/TipForce")
        assert "float64[3] force" in tip.msgdef.data and "std_msgs/Header header" in tip.msgdef.data


def test_ros_topic_names():
    assert ros_topic("/drill/measured_cf") == "/drill/measured_cf"
    assert ros_topic("/health/netft-bridge/drill") == "/health/netft_bridge/drill"
    assert ros_topic("/2nd/measured_cf") == "/_2nd/measured_cf"


def test_cli_exports_a_bag_and_refuses_a_used_directory(tmp_path, capsys):
    src = make_trial(tmp_path / "egg-point-002.mcap", health=True)
    assert isinstance(src, Path)
    out = tmp_path / "bag"
    assert fsd_main(["export", str(src), "--format", "rosbag2", "--out", str(out)]) == 0
    printed = capsys.readouterr().out.split()
    assert str(out / "metadata.yaml") in printed and str(out / "bag.mcap") in printed
    check_bag_equals_trial(out, read_trial(src))
    # the default: <trial>-rosbag2 beside the file
    assert fsd_main(["export", str(src), "--format", "rosbag2"]) == 0
    capsys.readouterr()
    with AnyReader([tmp_path / "egg-point-002-rosbag2"]) as r:
        assert {c.topic for c in r.connections} >= {"/drill/measured_cf", "/robot/measured_js"}
    # a directory that holds anything is refused, naming it, and left as it was
    assert fsd_main(["export", str(src), "--format", "rosbag2", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert str(out) in err and "not empty" in err and err.count("\n") == 1
    assert sorted(p.name for p in out.iterdir()) == ["bag.mcap", "metadata.yaml"]
    # an empty one is taken
    empty = tmp_path / "empty"
    empty.mkdir()
    assert fsd_main(["export", str(src), "--format", "rosbag2", "--out", str(empty)]) == 0
    capsys.readouterr()
    assert (empty / "metadata.yaml").exists()
    # the other formats still work beside it
    assert fsd_main(["export", str(src), "--format", "csv", "--out", str(tmp_path / "csv")]) == 0
    assert any(p.endswith(".drill_measured_cf.csv") for p in capsys.readouterr().out.split())


def test_a_cut_file_exports_what_was_read_or_is_refused(tmp_path, capsys):
    whole = make_trial(tmp_path / "egg-point-003.mcap", seconds=2.0, flush_every=200)
    assert isinstance(whole, Path)
    data = whole.read_bytes()
    cut = tmp_path / "cut" / "egg-point-003.mcap"
    cut.parent.mkdir()
    cut.write_bytes(data[: len(data) // 2])
    out = tmp_path / "b1"
    assert fsd_main(["export", str(cut), "--format", "rosbag2", "--out", str(out)]) == 0
    assert "cut short" in capsys.readouterr().err
    trial = read_trial(cut)
    assert not trial.complete and 0 < trial.counts["/drill/measured_cf"] < 2000
    check_bag_equals_trial(out, trial)
    cut.write_bytes(data[:200])
    assert fsd_main(["export", str(cut), "--format", "rosbag2", "--out", str(tmp_path / "b2")]) == 1
    err = capsys.readouterr().err
    assert str(cut) in err and "nothing to export" in err
    assert not (tmp_path / "b2").exists()


@pytest.mark.parametrize("fmt", ["csv", "rosbag2"])
def test_unknown_topics_do_not_stop_an_export(tmp_path, fmt):
    """A foreign topic (the events' foxglove.Log copy) is left out of every format."""
    src = bag_trial(tmp_path / "egg-point-004.mcap")
    written = export_trial(read_trial(src), fmt, tmp_path / "out")
    assert written and not any("trial_log" in p.name for p in written)


def test_records_of_an_older_fsd_export_with_the_missing_fields_empty(tmp_path):
    """A status recorded before a field was added (the demo's compensator status had no `latency`)
    exports with that field empty and the bag naming it; what was recorded is exported as it was."""
    w = make_trial(tmp_path / "egg-point-005.mcap", finish=False)
    assert isinstance(w, TrialWriter)
    status = CompensatorStatus(
        stamp=T0, name="compensator", state="ok", calibration="", source="", loaded_at=0, artifact_path="",
        watch_path="", info={}, offset=(0.0,) * 6, rezero_stamp=0, rezero_pose=(0.0, 0.0), last_refusal="",
        refused_at=0, send_tip=True, scheduling="other", counters={"drill": 3}, latency={"stamp_p50": 1.0},
        motion_model={}, in_domain=0.5)
    old = status.to_json_dict()
    del old["latency"]
    w.write_json("/compensator/status", CompensatorStatus, json.dumps({**old, "retired": 1}).encode(), T0)
    src = w.finish()
    trial = read_trial(src)
    bag = tmp_path / "bag"
    export_trial(trial, "rosbag2", bag)
    _, msgs, meta = read_bag(bag)
    ((ts, ros),) = msgs["/compensator/status"]
    assert ts == T0 and record_back(CompensatorStatus, ros) == dataclasses.replace(status, latency={})
    assert meta["custom_data"]["fsd.defaulted"].startswith("/compensator/status: latency")


def test_a_message_that_cannot_be_written_leaves_no_bag(tmp_path, capsys):
    """A mark text with a lone surrogate (JSON holds one, UTF-8 and so CDR cannot): refused, naming
    the topic and message, and the half-written bag is gone (an empty --out stays as it was)."""
    w = make_trial(tmp_path / "egg-point-006.mcap", finish=False)
    assert isinstance(w, TrialWriter)
    mark = (b'{"stamp":%d,"session":"lab","trial":"t","label":"egg-point","event":"mark","text":"bad \\ud800"}'
            % (T0 + 500_000_000))
    w.write_json("/trial/event", TrialEvent, mark, T0 + 500_000_000)
    src = w.finish()
    out = tmp_path / "empty"
    out.mkdir()
    assert fsd_main(["export", str(src), "--format", "rosbag2", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "/trial/event: message 2 cannot be written" in err and err.count("\n") == 1
    assert out.is_dir() and not any(out.iterdir())
