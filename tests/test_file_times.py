"""The times other tools look for, in finished trial files (docs/recorder.md, "Which time each field
is"): `header.stamp` is the acquisition time to the ns (Foxglove's "header stamp"), `acq_time_s` the
same in float seconds on every fsd message (PlotJuggler's "use field as timestamp"), joint states
carry `joints.<name>`; schemas describe all of it (0 violations); readers drop it (replay sends the
wire payload, exports and `read_trial` are unchanged); files without it still read."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from fsd_common.keys import Keys
from fsd_common.messages import ClockReply, JointState, TipForce, TrialEvent, WrenchSample, all_message_types
from fsd_common.trialfile import (
    JOINTS_FIELD,
    SECONDS_FIELD,
    TIME_FIELD,
    TrialWriter,
    has_time,
    part_path,
    read_trial,
    recover_part,
    wait_for_times,
    write_acquisition_times,
)
from fsd_common.zsession import open_session
from services import recorder
from services.recorder.messages import ClockSample
from services.recorder.replay import wire_payload
from services.recorder.testing import Feeder
from tests.helpers import ServiceThread, wait_until

T0 = 1_800_000_000_000_000_000
NS = 1_000_000_000


# --- a small JSON Schema check: the keywords fsd's and foxglove's schemas use ----------------------

_TYPES: dict[str, Any] = {
    "object": lambda v: isinstance(v, dict), "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str), "boolean": lambda v: isinstance(v, bool),
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
}


def violations(value: Any, schema: dict[str, Any], path: str = "$") -> list[str]:
    """Where `value` breaks `schema` (type, properties, required, additionalProperties, items,
    minItems, maxItems, minimum, maximum, const, oneOf)."""
    out: list[str] = []
    t = schema.get("type")
    if t is not None and not _TYPES[t](value):
        return [f"{path}: {type(value).__name__}, not {t}"]
    if "const" in schema and value != schema["const"]:
        out.append(f"{path}: {value!r} != {schema['const']!r}")
    if "oneOf" in schema and sum(not violations(value, s, path) for s in schema["oneOf"]) != 1:
        out.append(f"{path}: matches not exactly one of oneOf")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if "minimum" in schema and value < schema["minimum"]:
            out.append(f"{path}: {value} < {schema['minimum']}")
        if "maximum" in schema and value > schema["maximum"]:
            out.append(f"{path}: {value} > {schema['maximum']}")
    if isinstance(value, dict):
        props = schema.get("properties", {})
        out += [f"{path}: no {k}" for k in schema.get("required", []) if k not in value]
        extra = schema.get("additionalProperties", True)
        for k, v in value.items():
            if k in props:
                out += violations(v, props[k], f"{path}.{k}")
            elif extra is False:
                out.append(f"{path}: unexpected {k}")
            elif isinstance(extra, dict):
                out += violations(v, extra, f"{path}.{k}")
    if isinstance(value, list):
        if "minItems" in schema and len(value) < schema["minItems"]:
            out.append(f"{path}: {len(value)} items < {schema['minItems']}")
        if "maxItems" in schema and len(value) > schema["maxItems"]:
            out.append(f"{path}: {len(value)} items > {schema['maxItems']}")
        for i, v in enumerate(value):
            out += violations(v, schema.get("items", {}), f"{path}[{i}]")
    return out


def read_back(path: Path) -> tuple[dict[str, list[tuple[Any, dict[str, Any]]]], dict[str, str], list[str]]:
    """With the plain mcap reader (as Foxglove reads a file): per topic (MCAP message, JSON body),
    per topic its schema name, and every schema violation of the file."""
    bodies: dict[str, list[tuple[Any, dict[str, Any]]]] = {}
    names: dict[str, str] = {}
    problems: list[str] = []
    with open(path, "rb") as f:
        for sch, ch, m in make_reader(f).iter_messages():
            body = json.loads(m.data)
            bodies.setdefault(ch.topic, []).append((m, body))
            names[ch.topic] = sch.name
            problems += [f"{ch.topic}: {p}" for p in violations(body, json.loads(sch.data))]
    return bodies, names, problems


def header_ns(body: dict[str, Any]) -> int:
    st = body[TIME_FIELD]["stamp"]
    return st["sec"] * NS + st["nsec"]


def check_times(path: Path) -> dict[str, list[tuple[Any, dict[str, Any]]]]:
    """The file's promises: every fsd message has `acq_time_s` (the acquisition time within the
    float's resolution), every stamped one `header.stamp` = `acq_time` to the ns; 0 violations."""
    t = read_trial(path)
    bodies, names, problems = read_back(path)
    assert problems == [], problems[:10]
    known = all_message_types()
    for topic, msgs in bodies.items():
        cls = known.get(names[topic])
        if cls is None:  # the foxglove.Log copy
            continue
        # the mcap reader gives messages in log-time order, as read_trial does (stable)
        acq = t.arrays(topic)["acq_time"]
        assert len(acq) == len(msgs), topic
        got = np.array([b[SECONDS_FIELD] for _, b in msgs], dtype=np.float64)
        assert np.all(np.abs(got - acq / NS) < 1e-6), f"{topic}: acq_time_s is not the acquisition time"
        if has_time(cls):
            assert [header_ns(b) for _, b in msgs] == acq.tolist(), f"{topic}: header.stamp != acq_time"
    return bodies


# --- files made here --------------------------------------------------------------------------------


def jittered_trial(path: Path, *, acq_times: bool | str = True, finish: bool = True) -> TrialWriter | Path:
    """1 s of a Net F/T drill stream whose receive stamps lag its box counter by a random 0-8 ms
    (so the acquisition time differs from the stamp), the tip force of each record, a robot state,
    a clock round and the trial events."""
    rng = np.random.default_rng(7)
    w = TrialWriter(path, session="lab", flush_interval_s=0, acq_times=acq_times)
    w.add_metadata("trial", {"label": "egg-point", "trial": "lab-x-egg-point-001", "session": "lab",
                             "start_ns": str(T0), "host": "lab-pc"})
    w.write("/trial/event", TrialEvent(stamp=T0, session="lab", trial="x", label="egg-point", event="start",
                                       text=""), T0)
    for i in range(1000):
        true = T0 + i * 1_000_000
        stamp = true + 3_000_000 + int(rng.exponential(1.5e6))
        w.write("/drill/measured_cf", WrenchSample(stamp=stamp, seq=i + 1, rdt_seq=i + 1, ft_seq=1000 + 7 * i, status=0,
                                                   force=(1.0, 2.0, 0.001 * i), torque=(0.0, 0.1, 0.0), frame="drill"),
                stamp + 200_000)
        w.write("/tip/measured_cf", TipForce(stamp=stamp, seq=i + 1, force=(0.0, 0.0, 1.0), magnitude=1.0,
                                             wrench=(0.0, 0.0, 1.0, 0.0, 0.0, 0.0), tool_weight=(0.0,) * 6,
                                             hand_force=(0.0,) * 6, calibration="c", flags=[], latency_ns=1),
                stamp + 400_000)
        if i % 10 == 0:
            w.write("/robot/measured_js", JointState(stamp=true, seq=i // 10 + 1, name=["x", "roll", "tilt"],
                                                     position=[0.1, 0.01 * i, -0.2], velocity=[0.0, 0.5, 0.0],
                                                     enabled=True), true + 100_000)
        if i == 500:
            mark = TrialEvent(stamp=stamp, session="lab", trial="x", label="egg-point", event="mark", text="contact")
            w.write("/trial/event", mark, stamp)
            w.write("/recorder/clock", ClockSample(stamp=stamp, host="lab-pc", service="netft-bridge", name="drill",
                                                   t0=stamp, t1=stamp + 10, t2=stamp + 20, t3=stamp + 30, offset_ns=0,
                                                   rtt_ns=20, best=True), stamp + 30)
            # a class without a stamp (none is recorded today): its acquisition time is the log time
            w.write("/test/clock_reply", ClockReply(recv_ns=stamp, send_ns=stamp + 1, host="lab-pc",
                                                              service="netft-bridge", name="drill"), stamp + 50)
    if not finish:
        return w
    return w.finish()


def test_header_stamp_is_the_acquisition_time_and_every_message_has_seconds(tmp_path):
    path = jittered_trial(tmp_path / "egg-point-001.mcap")
    assert isinstance(path, Path) and sorted(p.name for p in tmp_path.iterdir()) == ["egg-point-001.mcap"]
    t = read_trial(path)
    assert t.acquisition_time("/drill/measured_cf").method == "box-counter"
    assert t.acquisition_time("/tip/measured_cf").method == "drill-record"
    bodies = check_times(path)
    drill = t.arrays("/drill/measured_cf")
    assert np.mean(drill["acq_time"] != drill["stamp"]) > 0.9  # the point: not the receive stamp
    # Foxglove's header-stamp time of a drill sample is its acq_time, to the ns
    assert [header_ns(b) for _, b in bodies["/drill/measured_cf"]] == drill["acq_time"].tolist()
    # the tip force: the acquisition time of its drill record
    assert [header_ns(b) for _, b in bodies["/tip/measured_cf"]] == drill["acq_time"].tolist()
    # a class without a stamp gets the seconds too: its acquisition time is the log time
    ((m, reply),) = bodies["/test/clock_reply"]
    assert TIME_FIELD not in reply and reply[SECONDS_FIELD] == m.log_time / NS
    ((_, clock),) = bodies["/recorder/clock"]
    assert header_ns(clock) == clock["stamp"]  # the recorder's own clock: the stamp
    # joints by name, where PlotJuggler (joints/roll/position) and Foxglove (.joints.roll.position) see them
    js = [b for _, b in bodies["/robot/measured_js"]]
    assert js[3][JOINTS_FIELD] == {"x": {"position": 0.1, "velocity": 0.0}, "roll": {"position": 0.3, "velocity": 0.5},
                                   "tilt": {"position": -0.2, "velocity": 0.0}}
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    schemas = {s.name: json.loads(s.data) for s in summary.schemas.values()}
    assert set(schemas["fsd.JointState"]["properties"][JOINTS_FIELD]["properties"]) == {"x", "roll", "tilt"}
    assert schemas["fsd.WrenchSample"]["properties"][SECONDS_FIELD]["type"] == "number"
    # the rest of the file is as written: sequence numbers, log and publish times, metadata
    assert sorted(m.sequence for m, _ in bodies["/drill/measured_cf"]) == list(range(1, 1001))
    assert t.metadata["trial"]["start_ns"] == str(T0)


def test_in_the_background_the_file_is_whole_at_once_and_timed_when_the_child_is_done(tmp_path):
    """`acq_times="background"` (the recorder's): finish() puts the file in place as recorded (it
    reads, header.stamp = the stamp) and returns; a child process then replaces it with the timed
    copy, the same one the synchronous rewrite makes."""
    path = jittered_trial(tmp_path / "egg-point-001.mcap", acq_times="background")
    assert isinstance(path, Path)
    first = read_trial(path)  # whole at once, whichever version it is
    assert first.counts["/drill/measured_cf"] == 1000
    assert wait_for_times(60)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["egg-point-001.mcap"]  # no .times left
    bodies = check_times(path)
    drill = read_trial(path).arrays("/drill/measured_cf")
    assert [header_ns(b) for _, b in bodies["/drill/measured_cf"]] == drill["acq_time"].tolist()
    sync = jittered_trial(tmp_path / "sync" / "egg-point-001.mcap")
    assert isinstance(sync, Path) and path.read_bytes() == sync.read_bytes()
    with pytest.raises(ValueError, match="acq_times"):
        TrialWriter(tmp_path / "x.mcap", session="lab", acq_times="later")


def test_readers_see_the_wire_message(tmp_path):
    """read_trial, replay and the arrays know nothing of the file-only fields."""
    timed = read_trial(jittered_trial(tmp_path / "a.mcap"))
    plain = read_trial(jittered_trial(tmp_path / "b.mcap", acq_times=False))
    for topic in ("/drill/measured_cf", "/tip/measured_cf", "/robot/measured_js", "/trial/event", "/recorder/clock",
                  "/test/clock_reply"):
        assert timed.messages(topic) == plain.messages(topic)
        for a, b in zip(timed.raw(topic), plain.raw(topic), strict=True):
            assert wire_payload(timed, a) == wire_payload(plain, b) == timed.decode(a).encode()
        ta, pa = timed.arrays(topic), plain.arrays(topic)
        assert set(ta) == set(pa) and all(np.array_equal(ta[k], pa[k]) for k in ta if ta[k].dtype != object)
    assert timed.counts == plain.counts and timed.topics == plain.topics


def test_an_older_file_still_reads_and_can_be_given_the_times(tmp_path):
    """A file of an older fsd (header.stamp = the stamp, no seconds) reads as before; the same
    rewrite the writer does turns it into a file with the times."""
    old = jittered_trial(tmp_path / "old.mcap", acq_times=False)
    assert isinstance(old, Path)
    bodies, _, problems = read_back(old)
    assert problems == []
    b = bodies["/drill/measured_cf"][0][1]
    assert header_ns(b) == b["stamp"] and SECONDS_FIELD not in b
    t = read_trial(old)
    assert t.acquisition_time("/drill/measured_cf").method == "box-counter"
    new = tmp_path / "new.mcap"
    assert write_acquisition_times(old, new) == sum(t.counts.values())
    check_times(new)
    assert read_trial(new).messages("/drill/measured_cf") == t.messages("/drill/measured_cf")


def test_a_recovered_file_has_the_times(tmp_path):
    w = jittered_trial(tmp_path / "egg-point-002.mcap", finish=False)
    assert isinstance(w, TrialWriter)
    w.flush()
    part = w.abort()
    assert part == part_path(tmp_path / "egg-point-002.mcap")
    rec = recover_part(part)
    assert rec.messages > 0 and not part.exists()
    check_times(rec.path)


def test_a_topic_without_an_acquisition_time_gets_its_stamp(tmp_path):
    """Payloads today's class cannot read (an older, smaller status) have no acquisition time; they
    get their stamp, and the file is still finished with the times everywhere else."""
    from services.compensator.messages import CompensatorStatus

    w = TrialWriter(tmp_path / "old-001.mcap", session="lab", flush_interval_s=0)
    w.write("/drill/measured_cf", WrenchSample(stamp=T0, seq=1, rdt_seq=1, ft_seq=1, status=0, force=(1.0, 2.0, 3.0),
                                               torque=(0.1, 0.2, 0.3), frame="drill"), T0)
    old_status = {"stamp": T0 + 5, "name": "compensator", "state": "ok", "calibration": "c1"}
    w.write_json("/compensator/status", CompensatorStatus, json.dumps(old_status).encode(), T0 + 9, T0 + 9, 1)
    t = read_trial(w.finish())
    bodies, _, _ = read_back(t.path)
    ((_, st),) = bodies["/compensator/status"]
    assert header_ns(st) == T0 + 5 and st[SECONDS_FIELD] == (T0 + 5) / NS
    assert t.wire_fields(t.raw("/compensator/status")[0]) == old_status


def test_a_recorded_trial_has_the_times(make_session, router):
    """The recorder's files: header.stamp = acq_time on every stamped message, acq_time_s on every
    message, 0 schema violations, joints by name."""
    from fsd_common.control import call

    cfg = make_session("recorder:\n  pretrigger_s: 0.5\n  postroll_s: 0.2\n  reserve_mb: 1\n"
                       "  clock_period_s: 0.5\n  clock_exchanges: 2\n",
                       sensors=("drill",), robot=True, rates={"drill": 200, "robot": 100})
    router(cfg)
    rec = ServiceThread(recorder.run, cfg, "recorder").start()
    feeder = Feeder(cfg, {"drill": 200}, robot_hz=100).start()
    keys = Keys(cfg.session)
    try:
        with open_session(cfg) as s:
            def status() -> dict[str, Any] | None:
                try:
                    return call(s, keys, "recorder", "status", timeout_s=1.0)
                except Exception:
                    return None
            wait_until(lambda: (st := status()) and st["streams"].get("/drill/measured_cf", {}).get("received", 0) > 200,
                       timeout=15, what="drill in the recorder")
            r = call(s, keys, "recorder", "start", {"label": "egg-point", "force": True})
            wait_until(lambda: status()["elapsed_s"] > 0.5, timeout=5, what="0.5 s of trial")
            call(s, keys, "recorder", "mark", {"text": "contact"})
            wait_until(lambda: status()["elapsed_s"] > 1.2, timeout=5, what="1.2 s of trial")
            call(s, keys, "recorder", "stop", {})
            wait_until(lambda: (st := status()) and st["state"] == "idle", timeout=10, what="trial finished")
    finally:
        feeder.close()
        rec.stop()
    path = Path(r["path"])
    assert wait_for_times()  # the recorder's rewrite runs in a child process (TrialWriter "background")
    bodies = check_times(path)
    for topic in ("/drill/measured_cf", "/robot/measured_js", "/trial/event", "/recorder/clock"):
        assert bodies.get(topic), topic
    js = bodies["/robot/measured_js"][0][1]
    assert set(js[JOINTS_FIELD]) == {"x", "y", "z", "roll", "tilt"}
    assert js[JOINTS_FIELD]["roll"]["position"] == js["position"][3]
    assert [b["message"].split()[0] for _, b in bodies["/trial/log"]] == ["start", "mark", "stop"]
    t = read_trial(path)
    for topic in t.fsd_topics:  # read_trial gives today's classes back, as before
        assert all(t.schema_names[topic] == type(m).SCHEMA_NAME for m in t.messages(topic))


def plotjuggler_series(topic: str, body: dict[str, Any], stamp_field: str) -> tuple[float | None, dict[str, float]]:
    """What PlotJuggler's JSON parser (NlohmannParser::parseMessageImpl) makes of one message, with
    "use field as timestamp if available" and that field name: the time (a top-level number, else
    None: the parser then falls back to the MCAP time for the rest of the topic) and the flattened
    series (arrays as name[i], objects as name/key; numbers and booleans; strings are dropped)."""
    ts = body.get(stamp_field)
    time_s = float(ts) if isinstance(ts, (int, float)) and not isinstance(ts, bool) else None
    out: dict[str, float] = {}

    def flatten(prefix: str, v: Any) -> None:
        if isinstance(v, list):
            for i, x in enumerate(v):
                flatten(f"{prefix}[{i}]", x)
        elif isinstance(v, dict):
            for k, x in v.items():
                flatten(f"{prefix}/{k}", x)
        elif isinstance(v, (bool, int, float)):
            out[prefix] = float(v)

    flatten(topic, body)
    return time_s, out


def test_a_trial_in_plotjugglers_terms(tmp_path):
    """Timestamp field `acq_time_s` is found on every message of every fsd topic (one message
    without it would switch the whole topic back to the MCAP time), and the joints are named."""
    path = jittered_trial(tmp_path / "egg-point-001.mcap")
    bodies, names, _ = read_back(path)
    t = read_trial(path)
    for topic, msgs in bodies.items():
        if names[topic] not in all_message_types():
            continue
        times = [plotjuggler_series(topic, b, SECONDS_FIELD)[0] for _, b in msgs]
        assert None not in times, topic
        assert np.allclose(times, t.arrays(topic)["acq_time"] / NS, rtol=0, atol=1e-6)
    _, series = plotjuggler_series("/robot/measured_js", bodies["/robot/measured_js"][5][1], SECONDS_FIELD)
    assert series["/robot/measured_js/joints/roll/position"] == series["/robot/measured_js/position[1]"] == 0.5
    assert "/drill/measured_cf/force[2]" in plotjuggler_series("/drill/measured_cf", bodies["/drill/measured_cf"][0][1],
                                                                SECONDS_FIELD)[1]
