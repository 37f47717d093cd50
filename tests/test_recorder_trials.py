"""Recorder over Zenoh: start/stop/mark from a second session, the file read back with the mcap reader."""

from __future__ import annotations

import json
import time

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from fsd_common.catalog import Catalog
from fsd_common.cli import main as fsd_main
from fsd_common.control import call
from fsd_common.errors import ControlError
from fsd_common.keys import Keys
from fsd_common.messages import JointState, TrialEvent, WrenchSample, schema_for
from fsd_common.trialfile import read_trial
from fsd_common.zsession import open_session
from services import recorder
from services.recorder.testing import Feeder
from tests.helpers import ServiceThread, wait_until

RECORDER = """
recorder:
  pretrigger_s: 1.0
  postroll_s: 0.3
  reserve_mb: 1
  clock_period_s: 0.5
  clock_exchanges: 2
simulator:
  physics: {api_token: s3cret-value}
rig:
  tip_offset_m: 0.126
  drill_in_wrist_xyz_m: [0.001, 0.034, -0.059]
  drill_in_wrist_rpy_deg: [145.5, 1.0, 19.5]
  roll_tilt_convention: tilt-roll
  serials: {drill: FT4711}
"""


def _status(s, keys):
    try:
        return call(s, keys, "recorder", "status", timeout_s=1.0)
    except ControlError:
        return None


def _wait_rate(s, keys, topic, hz):
    def ok():
        st = _status(s, keys)
        s_ = st and st["streams"].get(topic, {})
        # at rate, and for longer than the pre-trigger buffer (1 s)
        return s_ and s_["rate_hz"] > 0.9 * hz and s_["received"] > 1.3 * hz
    wait_until(ok, timeout=10, interval=0.05, what=f"{topic} at {hz} Hz in the recorder")


def test_trial_over_zenoh_file_contents(make_session, router):
    cfg = make_session(RECORDER, sensors=("drill", "phantom"), robot=True,
                       rates={"drill": 500, "phantom": 250, "robot": 200})
    router(cfg)
    rec = ServiceThread(recorder.run, cfg, "recorder").start()
    feeder = Feeder(cfg, {"drill": 500, "phantom": 250}, robot_hz=200).start()
    keys = Keys(cfg.session)
    events: list[TrialEvent] = []
    try:
        with open_session(cfg) as s:
            s.declare_subscriber(keys.trial_event, lambda smp: events.append(TrialEvent.decode(smp.payload.to_bytes())))
            wait_until(lambda: _status(s, keys), timeout=10, what="recorder control")
            _wait_rate(s, keys, "/drill/measured_cf", 500)
            _wait_rate(s, keys, "/robot/measured_js", 200)
            # bad label, stop and mark with no trial: clear errors, nothing changes
            with pytest.raises(ControlError, match="bad label"):
                call(s, keys, "recorder", "start", {"label": "Egg_Point"})
            with pytest.raises(ControlError, match="no trial is running"):
                call(s, keys, "recorder", "stop", {})
            with pytest.raises(ControlError, match="no trial is running"):
                call(s, keys, "recorder", "mark", {"text": "x"})
            r = call(s, keys, "recorder", "start", {"label": "egg-point", "operator": "ana", "specimen": "egg-7",
                                                     "notes": "first"})
            assert r["state"] == "recording" and r["label"] == "egg-point"
            assert r["path"].endswith("/egg-point-001.mcap") and r["trial"].endswith("egg-point-001")
            with pytest.raises(ControlError, match="is running"):
                call(s, keys, "recorder", "start", {"label": "egg-point"})
            wait_until(lambda: _status(s, keys)["elapsed_s"] > 0.6, timeout=5, what="0.6 s of trial")
            m = call(s, keys, "recorder", "mark", {"text": "contact"})
            assert m["trial"] == r["trial"]
            wait_until(lambda: _status(s, keys)["elapsed_s"] > 2.0, timeout=5, what="2 s of trial")
            stop = call(s, keys, "recorder", "stop", {"outcome": "good"})
            assert stop["state"] == "stopping"
            st = wait_until(lambda: (x := _status(s, keys)) and x["state"] == "idle" and x, timeout=5,
                            what="trial finished")
            assert st["last"]["status"] == "complete"
            wait_until(lambda: len(events) >= 3, timeout=3, what="3 trial events")
    finally:
        feeder.close()
        rec.stop()
    assert [e.event for e in events] == ["start", "mark", "stop"]
    assert events[1].text == "contact" and events[2].text == "good"
    path = r["path"]
    assert not list(cfg.session_dir().rglob("*.part"))

    # --- read back with the plain mcap reader, once the times are written in (a child process) ---
    from fsd_common.trialfile import wait_for_times

    assert wait_for_times()
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        chans = {c.topic: c for c in summary.channels.values()}
        for topic in ("/drill/measured_cf", "/phantom/measured_cf", "/robot/measured_js", "/trial/event",
                      "/recorder/clock"):
            assert topic in chans, topic
            assert chans[topic].message_encoding == "json"
        sch = summary.schemas[chans["/drill/measured_cf"].schema_id]
        assert sch.name == "fsd.WrenchSample" and sch.encoding == "jsonschema"
        # the wire schema plus the file-only header.stamp, where Foxglove's plots look for a time, and
        # acq_time_s, PlotJuggler's (tests/test_file_times.py)
        file_schema = json.loads(sch.data)
        assert {k: v for k, v in file_schema["properties"].items() if k not in ("header", "acq_time_s")} == \
            schema_for(WrenchSample)["properties"]
        assert set(file_schema["properties"]["header"]["properties"]["stamp"]["properties"]) == {"sec", "nsec"}
        assert chans["/drill/measured_cf"].metadata["stamp_clock"] == "netft-bridge/drill"
        assert chans["/robot/measured_js"].metadata["stamp_clock"] == "robot-bridge/robot-bridge"
        log_chan = chans["/trial/log"]
        assert summary.schemas[log_chan.schema_id].name == "foxglove.Log"
        logs = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/trial/log"])]
        assert [x["message"].split()[0] for x in logs] == ["start", "mark", "stop"]
        assert all(set(x["timestamp"]) == {"sec", "nsec"} and x["level"] == 2 for x in logs)
        drill_msgs = [m for _, _, m in reader.iter_messages(topics=["/drill/measured_cf"])]
        acq = read_trial(path).arrays("/drill/measured_cf")["acq_time"].tolist()
        assert len(acq) == len(drill_msgs)
        for m, a in zip(drill_msgs, acq, strict=True):  # MCAP sequence = the publisher's seq; header.stamp = acq_time
            body = json.loads(m.data)
            assert m.sequence == body["seq"]
            stamp = body["header"]["stamp"]
            assert stamp["sec"] * 1_000_000_000 + stamp["nsec"] == a and 0 <= stamp["nsec"] < 1e9
        counts = {chans_t: summary.statistics.channel_message_counts[c.id] for chans_t, c in chans.items()}
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        atts = {a.name: a for a in reader.iter_attachments()}
        _, _, first_msg = next(reader.iter_messages(topics=["/drill/measured_cf"]))
        assert json.loads(first_msg.data)["frame"] == "drill"
        assert abs(first_msg.publish_time - first_msg.log_time) < 1e9  # the router's timestamp, ns since 1970
    trial, end = meta["trial"], meta["trial_end"]
    assert {"trial", "streams", "trial_end"} <= set(meta)
    # the file spans its pre-trigger window, not the recorder's last clock round before it
    assert summary.statistics.message_start_time >= int(trial["start_ns"]) - 1.0e9 - 1
    assert 0.9 <= float(end["pretrigger_recorded_s"]) <= 1.0
    assert trial["label"] == "egg-point" and trial["operator"] == "ana" and trial["specimen"] == "egg-7"
    assert trial["session"] == cfg.session and trial["config_hash"] == cfg.config_hash
    for k in ("start_ns", "host", "fsd_version", "calibration", "notes", "trial"):
        assert k in trial
    assert end["outcome"] == "good" and end["status"] == "complete"
    # the lab's rig: section, for fsd calibrate (JSON values)
    rig = {k: json.loads(v) for k, v in meta["rig"].items()}
    assert rig["tip_offset_m"] == 0.126 and rig["drill_in_wrist_xyz"] == [0.001, 0.034, -0.059]
    assert rig["drill_in_wrist_rpy_deg"] == [145.5, 1.0, 19.5] and rig["roll_tilt_convention"] == "tilt-roll"
    assert rig["serials"] == {"drill": "FT4711"}
    start_ns, stop_ns = int(trial["start_ns"]), int(end["stop_ns"])
    window = (stop_ns - start_ns) / 1e9 + 1.0 + 0.3  # pre-trigger + trial + post-roll
    for topic, hz in (("/drill/measured_cf", 500), ("/phantom/measured_cf", 250), ("/robot/measured_js", 200)):
        assert abs(counts[topic] - hz * window) <= 0.02 * hz * window, (topic, counts[topic], hz * window)
    streams = json.loads(end["streams"])
    d = streams["/drill/measured_cf"]
    assert d["count"] == counts["/drill/measured_cf"] and d["lost"] == 0 and d["malformed"] == 0
    assert abs(d["rate_hz"] - 500) < 10
    assert json.loads(meta["streams"]["/robot/measured_js"])["schema"] == "fsd.JointState"
    assert atts["session.yaml"].media_type == "application/yaml"
    conf = atts["session.yaml"].data.decode()
    assert "s3cret-value" not in conf and "<redacted>" in conf
    assert yaml.safe_load(conf)["session"] == cfg.session

    # --- the fsd reader gives dataclasses and arrays; the pre-trigger lead-in is there ---
    t = read_trial(path)
    drill = t.arrays("/drill/measured_cf")
    assert drill["force"].shape == (counts["/drill/measured_cf"], 3)
    assert (drill["log_time"] < start_ns - 0.9e9).any()  # pre-trigger buffer
    assert (drill["log_time"] > stop_ns + 0.2e9).any()  # post-roll
    seq = drill["seq"]
    assert (seq[1:] - seq[:-1] == 1).all()
    assert [e.event for e in t.events()] == ["start", "mark", "stop"]
    clock = t.messages("/recorder/clock")
    assert any(c.best and c.service == "feeder" for c in clock)
    assert all(abs(c.offset_ns) < 50e6 for c in clock if c.best)

    with Catalog(cfg.data_dir) as cat:
        row = cat.get(r["trial"])
    assert row is not None and row["status"] == "complete" and row["outcome"] == "good"
    assert row["counts"]["/drill/measured_cf"] == counts["/drill/measured_cf"]


def test_preflight_labels_and_cli(make_session, router, capsys):
    extra = RECORDER.split("simulator:")[0] + "  required:\n    phantom-only: [phantom]\n"
    cfg = make_session(extra, sensors=("drill", "wrist", "phantom"),
                       rates={"drill": 200, "wrist": 200, "phantom": 200})
    router(cfg)
    rec = ServiceThread(recorder.run, cfg, "recorder").start()
    feeder = Feeder(cfg, {"drill": 200, "phantom": 200}).start()  # no wrist
    keys = Keys(cfg.session)
    cli = ["--config", cfg.path]
    try:
        with open_session(cfg) as s:
            wait_until(lambda: _status(s, keys), timeout=10, what="recorder control")
            _wait_rate(s, keys, "/phantom/measured_cf", 200)
            _wait_rate(s, keys, "/drill/measured_cf", 200)
            with pytest.raises(ControlError, match=r"wrist \(/wrist/measured_cf\) missing"):
                call(s, keys, "recorder", "start", {"label": "egg-point"})
            assert _status(s, keys)["state"] == "idle"
        # the CLI: refusals exit nonzero and say why
        assert fsd_main(["trial", "start", "Bad Label", *cli]) == 1
        assert "bad label" in capsys.readouterr().err
        assert fsd_main(["trial", "start", "egg-point", *cli]) == 1
        assert "wrist" in capsys.readouterr().err
        assert fsd_main(["trial", "stop", *cli]) == 1
        assert "no trial is running" in capsys.readouterr().err
        # freehand needs only the phantom; a configured label its own list
        assert fsd_main(["trial", "start", "freehand", *cli]) == 0
        assert "freehand-001" in capsys.readouterr().out
        assert fsd_main(["trial", "start", "freehand", *cli]) == 1
        assert "is running" in capsys.readouterr().err
        assert fsd_main(["trial", "mark", "burr in", *cli]) == 0
        assert fsd_main(["trial", "status", *cli]) == 0
        assert "recording" in capsys.readouterr().out
        assert fsd_main(["trial", "stop", "--outcome", "fine", *cli]) == 0
        out = capsys.readouterr().out
        assert "(complete)" in out and "freehand-001.mcap" in out
        assert fsd_main(["trial", "start", "phantom-only", *cli]) == 0
        assert fsd_main(["trial", "stop", *cli]) == 0
        # --force starts despite the missing stream and records why
        assert fsd_main(["trial", "start", "egg-point", "--force", *cli]) == 0
        assert "wrist" in capsys.readouterr().err
        assert fsd_main(["trial", "stop", *cli]) == 0
        assert fsd_main(["trials", "list", "--label", "egg-point", "--json", *cli]) == 0
        capsys.readouterr()
    finally:
        feeder.close()
        rec.stop()
    files = sorted(p.name for p in cfg.session_dir().rglob("*.mcap"))
    assert files == ["egg-point-001.mcap", "freehand-001.mcap", "phantom-only-001.mcap"]
    forced = read_trial(next(cfg.session_dir().rglob("egg-point-001.mcap")))
    assert forced.metadata["trial"]["forced"] == "true" and "wrist" in forced.metadata["trial"]["preflight"]
    fh = read_trial(next(cfg.session_dir().rglob("freehand-001.mcap")))
    assert [e.event for e in fh.events()] == ["start", "mark", "stop"]
    assert fh.metadata["trial_end"]["outcome"] == "fine"


def _good() -> WrenchSample:
    """A genuine sample, stamped now (the recorder drops stamps max_stamp_skew_s from its clock)."""
    return WrenchSample(stamp=time.time_ns(), seq=1, rdt_seq=1, ft_seq=1, status=0, force=(1.0, 2.0, 3.0),
                        torque=(0.0, 0.0, 0.0), frame="drill")


def _bare_recorder(make_session, router):
    """A recorder with no pre-trigger on a session with a drill sensor, its router running. No
    stream is required: these trials hold single hand-made samples, not a live stream."""
    cfg = make_session("recorder:\n  pretrigger_s: 0\n  postroll_s: 0.2\n  reserve_mb: 1\n  required: {default: []}\n",
                       sensors=("drill",))
    router(cfg)
    return cfg, ServiceThread(recorder.run, cfg, "recorder").start(), Keys(cfg.session)


def test_malformed_payloads_counted_and_dropped(make_session, router):
    import msgpack

    cfg, rec, keys = _bare_recorder(make_session, router)
    good = _good()
    nan = dict(good.to_dict(), force=[1.0, float("nan"), 0.0])
    try:
        with open_session(cfg) as s:
            wait_until(lambda: _status(s, keys), timeout=10, what="recorder control")
            r = call(s, keys, "recorder", "start", {"label": "junk-test", "force": True})
            key = keys.measured_cf("drill")
            for payload in (b"\xc1 not msgpack", msgpack.packb({"x": 1}), msgpack.packb(nan),
                            msgpack.packb([1, 2]), good.encode()):
                s.put(key, payload)
            s.put(f"{keys.prefix}/odd/stream", msgpack.packb({"what": "unknown"}))
            wait_until(lambda: _status(s, keys)["messages"] >= 2, timeout=5, what="the good sample")
            wait_until(lambda: _status(s, keys)["malformed"] >= 5, timeout=5, what="5 malformed counted")
            call(s, keys, "recorder", "stop", {})
            st = wait_until(lambda: (x := _status(s, keys)) and x["state"] == "idle" and x, timeout=5, what="idle")
    finally:
        rec.stop()
    assert st["last"]["status"] == "complete"
    t = read_trial(r["path"])
    assert t.messages("/drill/measured_cf") == [good]
    end = json.loads(t.metadata["trial_end"]["streams"])
    assert end["/drill/measured_cf"]["malformed"] == 4


def test_hostile_values_never_enter_the_file_or_the_catalog(make_session, router):
    """Seen on c0a5c7e: seq 2^64-1 overflowed the catalog (trial stuck `recording`, reindex and export
    crashed) and a JointState with position ["a", ...] was written, so arrays() raised on reading."""
    import msgpack

    cfg, rec, keys = _bare_recorder(make_session, router)
    good = _good()
    huge = dict(good.to_dict(), seq=2**64 - 1)
    js = JointState(stamp=time.time_ns(), seq=1, name=("x", "roll"), position=(0.0, 0.1), velocity=(), enabled=True)
    letters = dict(js.to_dict(), position=["a", "b"])
    try:
        with open_session(cfg) as s:
            wait_until(lambda: _status(s, keys), timeout=10, what="recorder control")
            r = call(s, keys, "recorder", "start", {"label": "hostile", "force": True})
            s.put(keys.measured_cf("drill"), good.encode())
            s.put(keys.measured_js, js.encode())
            s.put(keys.measured_cf("drill"), msgpack.packb(huge))
            s.put(keys.measured_js, msgpack.packb(letters))
            wait_until(lambda: _status(s, keys)["malformed"] >= 2, timeout=5, what="both hostile samples refused")
            call(s, keys, "recorder", "stop", {})
            wait_until(lambda: (x := _status(s, keys)) and x["state"] == "idle" and x, timeout=5, what="idle")
    finally:
        rec.stop()
    t = read_trial(r["path"])
    assert t.messages("/drill/measured_cf") == [good]
    assert t.arrays("/robot/measured_js")["position"].tolist() == [[0.0, 0.1]]
    (row,) = Catalog(cfg.data_dir).list()
    assert row["status"] == "complete"


def test_a_start_during_the_post_roll_waits_for_it_and_starts(make_session, router):
    """`fsd trial stop` then at once `fsd trial start`: the start used to be refused ("is stopping;
    stop it first") for a trial already stopping by itself. Now the post-roll runs out, the first
    file is complete, and the second trial starts."""
    cfg, rec, keys = _bare_recorder(make_session, router)
    try:
        with open_session(cfg) as s:
            wait_until(lambda: _status(s, keys), timeout=10, what="recorder control")
            first = call(s, keys, "recorder", "start", {"label": "one", "force": True})
            s.put(keys.measured_cf("drill"), _good().encode())
            call(s, keys, "recorder", "stop", {})
            t0 = time.monotonic()
            second = call(s, keys, "recorder", "start", {"label": "two", "force": True})
            waited = time.monotonic() - t0
            call(s, keys, "recorder", "stop", {})
            wait_until(lambda: (x := _status(s, keys)) and x["state"] == "idle" and x, timeout=5, what="idle")
    finally:
        rec.stop()
    assert waited < 2.0
    assert read_trial(first["path"]).metadata["trial_end"]["status"] == "complete"
    assert read_trial(second["path"]).metadata["trial"]["label"] == "two"


def test_a_tip_whose_fields_contradict_each_other_never_enters_the_file(make_session, router):
    """A schema-valid TipForce with magnitude 1e6 N and force (0, 0, 0): counted malformed and
    dropped, while a tip that agrees with itself is written."""
    from fsd_common.messages import TipForce

    def tip(seq: int, force: tuple[float, float, float], magnitude: float) -> TipForce:
        return TipForce(stamp=time.time_ns(), seq=seq, force=force, magnitude=magnitude,
                        wrench=(0.0, 0.0, force[2], 0.0, 0.0, 0.0), tool_weight=(0.0,) * 6, hand_force=(0.0,) * 6,
                        calibration="", flags=(), latency_ns=0)

    cfg, rec, keys = _bare_recorder(make_session, router)
    good = tip(1, (0.0, 0.3, 0.4), 0.5)
    try:
        with open_session(cfg) as s:
            wait_until(lambda: _status(s, keys), timeout=10, what="recorder control")
            r = call(s, keys, "recorder", "start", {"label": "liar", "force": True})
            s.put(keys.tip, good.encode())
            s.put(keys.tip, tip(2, (0.0, 0.0, 0.0), 1e6).encode())
            wait_until(lambda: _status(s, keys)["malformed"] >= 1, timeout=5, what="the lying tip refused")
            call(s, keys, "recorder", "stop", {})
            wait_until(lambda: (x := _status(s, keys)) and x["state"] == "idle" and x, timeout=5, what="idle")
    finally:
        rec.stop()
    t = read_trial(r["path"])
    assert t.messages("/tip/measured_cf") == [good]
    assert json.loads(t.metadata["trial_end"]["streams"])["/tip/measured_cf"]["malformed"] == 1


def test_a_gap_and_the_bridges_losses_reach_trial_end_and_the_catalog(make_session, router):
    """Seen on c0a5c7e: a trial recorded across an 8 s jam of the drill stream was `complete` with
    lost 0. Now each stream's gaps and its bridge's own losses are in trial_end and the catalog, and
    a required stream without data for > 0.5 s makes the trial `gaps`, with the reason."""
    from fsd_common.messages import Health
    from fsd_common.service import ServiceRuntime

    cfg = make_session("recorder:\n  pretrigger_s: 0\n  postroll_s: 0.2\n  reserve_mb: 1\n"
                       "  required:\n    default: [drill]\n", sensors=("drill",))
    router(cfg)
    rec = ServiceThread(recorder.run, cfg, "recorder").start()
    keys = Keys(cfg.session)
    with ServiceRuntime(cfg, "test-bridge", "drill") as rt, open_session(cfg) as s:
        pub = rt.publisher(keys.measured_cf("drill"), rate_hz=100)
        health = rt.publisher(keys.health("netft-bridge", "drill"))
        seq = 0

        def bridge_health(lost: int, suspect: int) -> None:
            health.put(Health(stamp=time.time_ns(), service="netft-bridge", name="drill", state="ok", rate_hz=100.0,
                              counters={"samples": seq, "lost": lost, "suspect": suspect}, last_error=""))

        def stream(seconds: float) -> None:
            nonlocal seq
            for _ in range(int(seconds * 100)):
                seq += 1
                pub.put(WrenchSample(stamp=time.time_ns(), seq=seq, rdt_seq=seq, ft_seq=seq, status=0,
                                     force=(0.0, 0.0, 1.0), torque=(0.0, 0.0, 0.0), frame="drill"))
                time.sleep(0.01)

        try:
            wait_until(lambda: _status(s, keys), timeout=10, what="recorder control")
            bridge_health(lost=7, suspect=1)  # what the bridge had lost before the trial: not this trial's
            stream(0.5)
            r = call(s, keys, "recorder", "start", {"label": "freehand", "force": True})
            stream(0.5)
            gap_from = time.time_ns()
            time.sleep(1.2)  # the jam: the box's records never reach the wire
            bridge_health(lost=7 + 120, suspect=1 + 3)
            stream(0.5)
            call(s, keys, "recorder", "stop", {})
            wait_until(lambda: (x := _status(s, keys)) and x["state"] == "idle", timeout=5, what="idle")
        finally:
            rec.stop()
    t = read_trial(r["path"])
    end = json.loads(t.metadata["trial_end"]["streams"])["/drill/measured_cf"]
    assert end["gap_count"] == 1 and 1.1 < end["gap_max_s"] < 1.6
    (start_ns, length_s), = end["gaps"]
    assert abs(start_ns - gap_from) < 50_000_000 and length_s == end["gap_max_s"]
    assert (end["source_lost"], end["source_dropped"]) == (120, 3)
    assert t.metadata["trial_end"]["status"] == "gaps"
    (row,) = Catalog(cfg.data_dir).list()
    assert row["status"] == "gaps" and "/drill/measured_cf" in row["reason"] and row["lost"] >= 120


def test_a_sample_stamped_a_day_off_is_counted_and_not_written(make_session, router):
    """The recorder validates what it takes in like every service: a stamp a day from its clock is
    counted `implausible_stamp` and dropped; the genuine samples around it are written."""
    cfg, rec, keys = _bare_recorder(make_session, router)
    day = 86_400 * 10**9
    try:
        with open_session(cfg) as s:
            wait_until(lambda: _status(s, keys), timeout=10, what="recorder control")
            r = call(s, keys, "recorder", "start", {"label": "hostile", "force": True})
            for k, skew in enumerate((0, day, -day, 0)):
                s.put(keys.measured_cf("drill"), WrenchSample(
                    stamp=time.time_ns() + skew, seq=k + 1, rdt_seq=k + 1, ft_seq=k + 1, status=0,
                    force=(1.0, 2.0, 3.0), torque=(0.0, 0.0, 0.0), frame="drill").encode())
            wait_until(lambda: _status(s, keys)["messages"] >= 3, timeout=5, what="the two genuine samples")
            call(s, keys, "recorder", "stop", {})
            wait_until(lambda: (x := _status(s, keys)) and x["state"] == "idle", timeout=5, what="idle")
    finally:
        rec.stop()
    t = read_trial(r["path"])
    assert [m.seq for m in t.messages("/drill/measured_cf")] == [1, 4]
    end = json.loads(t.metadata["trial_end"]["streams"])["/drill/measured_cf"]
    assert end["implausible_stamp"] == 2


def test_control_arguments_are_checked_whole_before_anything_acts(make_session, router):
    """`"force": "no"` used to mean force (bool("no")); an unknown argument passed silently."""
    cfg, rec, keys = _bare_recorder(make_session, router)
    try:
        with open_session(cfg) as s:
            wait_until(lambda: _status(s, keys), timeout=10, what="recorder control")
            for bad, why in (({"label": "egg-point", "force": "no"}, "force must be true or false"),
                             ({"label": "egg-point", "forse": True}, "unknown argument"),
                             ({"label": "egg-point", "notes": "x" * 5000}, "at most 4096")):
                with pytest.raises(ControlError, match=why):
                    call(s, keys, "recorder", "start", bad)
            assert _status(s, keys)["state"] == "idle"
    finally:
        rec.stop()
    assert Catalog(cfg.data_dir).list() == []


def test_a_10000_character_label_is_a_one_line_refusal(make_session, capsys):
    """Seen on c0a5c7e: a 10 000-character label gave a 10 KB traceback."""
    cfg = make_session(sensors=("drill",))
    assert fsd_main(["trial", "start", "a" * 10_000, "--config", cfg.path]) == 1
    err = capsys.readouterr().err
    assert "at most 64" in err and len(err) < 300 and "Traceback" not in err


def test_back_to_back_trials_each_get_the_full_pretrigger(make_session, router):
    """The second trial starts the moment the first is done: its file still opens a full pre-trigger
    (1.0 s) before its start, overlapping the first file's post-roll, and says so in trial_end."""
    cfg = make_session(RECORDER, sensors=("drill",), robot=False, rates={"drill": 500})
    router(cfg)
    rec = ServiceThread(recorder.run, cfg, "recorder").start()
    feeder = Feeder(cfg, {"drill": 500}, robot_hz=0).start()
    keys = Keys(cfg.session)
    paths = []
    try:
        with open_session(cfg) as s:
            wait_until(lambda: _status(s, keys), timeout=10, what="recorder control")
            _wait_rate(s, keys, "/drill/measured_cf", 500)
            for _ in range(2):
                r = call(s, keys, "recorder", "start", {"label": "egg-point", "force": True})
                paths.append(r["path"])
                time.sleep(0.4)
                call(s, keys, "recorder", "stop", {})
                wait_until(lambda: (x := _status(s, keys)) and x["state"] == "idle", timeout=5, what="idle")
    finally:
        feeder.close()
        rec.stop()
    for path in paths:
        t = read_trial(path)
        start = t.start_ns
        log_time = t.arrays("/drill/measured_cf")["log_time"]
        lead = (start - log_time.min()) / 1e9
        assert 0.95 <= lead <= 1.0 + 1e-9, (path, lead)
        assert float(t.metadata["trial_end"]["pretrigger_recorded_s"]) == pytest.approx(lead, abs=0.01)
        # no message of the file (clock rounds included) lies before the pre-trigger window
        assert min(m.log_time for m in t.raw()) >= start - 1_000_000_000


@given(n=st.integers(3, 300), gaps=st.lists(st.tuples(st.integers(0, 299), st.floats(0.25, 2.0)), max_size=4),
       at=st.integers(1, 299), leap_s=st.floats(3.0, 59.0))
@settings(max_examples=200, deadline=None)
def test_one_stray_stamp_ahead_makes_no_gap_and_hides_none(n, gaps, at, leap_s):
    """A sender's single stamp up to a minute ahead (within the skew the recorder takes) made a false
    gap of that length, and the stream's real gaps in the next minute went unseen. The stray is
    written and counted; the gaps and span are those of the stream without it."""
    from services.recorder.streams import TrialStream

    at = min(at, n - 1)  # a stray followed by at least one sample (the last one can't be told from a step)
    extra = dict(gaps)
    stamps, t = [], 1_800_000_000_000_000_000
    for i in range(n):
        t += 10_000_000 + int(extra.get(i, 0.0) * 1e9)
        stamps.append(t)
    clean, dirty = TrialStream("k", "s"), TrialStream("k", "s")
    for i, s in enumerate(stamps):
        if i == at:
            dirty.stamped(stamps[at - 1] + int(leap_s * 1e9))
            dirty.count += 1
        for ts in (clean, dirty):
            ts.stamped(s)
            ts.count += 1
    assert (dirty.gap_count, dirty.gaps, dirty.last_stamp) == (clean.gap_count, clean.gaps, clean.last_stamp)
    assert dirty.stray_stamp == 1 and clean.stray_stamp == 0
