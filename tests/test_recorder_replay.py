"""`fsd replay`: original timing scaled by --rate, and a round trip (record a replay, compare)."""

from __future__ import annotations

import threading

import numpy as np

from fsd_common.control import call
from fsd_common.errors import ControlError
from fsd_common.keys import Keys
from fsd_common.trialfile import read_trial
from fsd_common.zsession import open_session
from services import recorder
from services.recorder.replay import replay
from tests.helpers import ServiceThread, wait_until
from tests.test_recorder_files import make_trial


def _try(s, keys, command, args=None):
    try:
        return call(s, keys, "recorder", command, args or {}, timeout_s=1.0)
    except ControlError:
        return None


def _finish(s, keys):
    call(s, keys, "recorder", "stop", {})
    st = wait_until(lambda: (x := _try(s, keys, "status")) and x["state"] == "idle" and x, timeout=8,
                    what="trial finished")
    return st["last"]


def test_replay_timing_and_round_trip(make_session, router, tmp_path):
    src = make_trial(tmp_path / "src" / "egg-point-001.mcap", seconds=1.5)
    original = read_trial(src)
    cfg = make_session("recorder:\n  pretrigger_s: 0.2\n  postroll_s: 0.3\n  reserve_mb: 1\n")
    router(cfg)
    rec = ServiceThread(recorder.run, cfg, "recorder").start()
    keys = Keys(cfg.session)
    try:
        with open_session(cfg) as s:
            wait_until(lambda: _try(s, keys, "status"), timeout=10, what="recorder control")
            # 1) a trial that asks for replayed data records it: the round trip
            call(s, keys, "recorder", "start", {"label": "replay-check", "include_replay": True, "force": True})
            stats = replay(original, cfg, rate=2.0)
            last = _finish(s, keys)
            # 2) a normal trial skips replayed messages (the recorder does not record them twice)
            call(s, keys, "recorder", "start", {"label": "live", "force": True})
            stop = threading.Event()
            stats2 = replay(original, cfg, rate=8.0, topics=["/drill/measured_cf"], stop=stop, linger_s=0.2)
            skipped = _try(s, keys, "status")
            last2 = _finish(s, keys)
    finally:
        rec.stop()
    assert stats.published == 1500 + 750 + 150 and stats.loops == 1
    assert abs(stats.duration_s - 1.5 / 2.0) < 0.15, stats
    assert stats2.published == 1500
    got = read_trial(last["path"])
    assert got.metadata["trial"]["replay"] == "true"
    for topic in ("/drill/measured_cf", "/wrist/measured_cf", "/robot/measured_js"):
        assert got.messages(topic) == original.messages(topic), topic
    # the recorder's own topics are not replayed: /trial/event holds only this trial's events
    assert {e.label for e in got.events()} == {"replay-check"}
    # timing: the gaps between recorded arrivals follow the original ones / rate
    lt = got.arrays("/drill/measured_cf")["log_time"]
    ot = original.arrays("/drill/measured_cf")["log_time"]
    span = (lt[-1] - lt[0]) / 1e9
    assert abs(span - (ot[-1] - ot[0]) / 1e9 / 2.0) < 0.1, span
    mid = (lt[len(lt) // 2] - lt[0]) / 1e9
    assert abs(mid - (ot[len(ot) // 2] - ot[0]) / 1e9 / 2.0) < 0.1
    assert np.median(np.diff(lt)) / 1e6 < 1.0  # 1 ms gaps at rate 2 -> 0.5 ms
    live = read_trial(last2["path"])
    assert "/drill/measured_cf" not in live.topics
    assert skipped is not None


def test_replay_loop_topics_and_session_via_cli(make_session, router, tmp_path, capsys):
    from fsd_common.cli import main as fsd_main

    src = make_trial(tmp_path / "src" / "egg-point-001.mcap", seconds=0.5)
    original = read_trial(src)
    cfg = make_session()
    router(cfg)
    other = Keys("other")
    got: list[bytes] = []
    atts: list[bytes] = []
    stop = threading.Event()
    n = original.counts["/drill/measured_cf"]

    def on(sample):
        got.append(sample.payload.to_bytes())
        atts.append(sample.attachment.to_bytes() if sample.attachment is not None else b"")
        if len(got) > 1.5 * n:
            stop.set()  # seen more than one pass: the loop works

    with open_session(cfg) as s:
        s.declare_subscriber(other.measured_cf("drill"), on)
        robot: list[bytes] = []
        s.declare_subscriber(other.measured_js, lambda smp: robot.append(b""))
        stats = replay(original, cfg, session="other", rate=4.0, loop=True, topics=["/drill/measured_cf"],
                       stop=stop, linger_s=0.0)
        assert stats.loops >= 2 and len(got) > 1.5 * n
        assert not robot  # only the topics asked for
        assert set(atts) == {b"fsd-replay"}
        first = [m.encode() for m in original.messages("/drill/measured_cf")]
        assert got[:n] == first  # the same payloads, in order
        got.clear()
        # the CLI: a path, into another session, faster than real time
        assert fsd_main(["replay", str(src), "--config", cfg.path, "--session", "other", "--rate", "5",
                         "--topics", "/drill/measured_cf"]) == 0
        assert f"replayed {n} messages" in capsys.readouterr().out
        wait_until(lambda: len(got) >= n, timeout=5, what="the CLI replay received")


def test_replay_stops_within_a_second_of_a_signal_at_any_moment(make_session, router, tmp_path):
    """SIGTERM or SIGINT while `fsd replay` starts, reads the trial, or publishes: it ends within
    1 s (a stop during loading was ignored for the ~8 s the conversion took, once for minutes)."""
    import signal
    import subprocess
    import sys
    import time

    src = make_trial(tmp_path / "src" / "egg-point-001.mcap", seconds=4.0)
    cfg = make_session()
    router(cfg)
    for sig, after in ((signal.SIGTERM, 0.6), (signal.SIGINT, 1.0), (signal.SIGTERM, 1.4), (signal.SIGTERM, 3.0)):
        proc = subprocess.Popen([sys.executable, "-m", "services.main", "replay", str(src), "--config", str(cfg.path),
                                 "--loop"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        time.sleep(after)
        sent = time.monotonic()
        proc.send_signal(sig)
        try:
            out, err = proc.communicate(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()  # reaped here, not warned about in a later test
            raise AssertionError(f"{sig.name} {after} s after the start: still running 5 s later") from None
        took = time.monotonic() - sent
        assert took < 1.0, (sig.name, after, took, err[-400:])
        assert b"Traceback" not in err, err[-800:]


def test_a_trial_recorded_by_an_older_fsd_replays_as_it_was_recorded(make_session, router, tmp_path):
    """A status recorded before a field was added (a CompensatorStatus without `latency`) goes out
    as recorded, not refused by today's class: the payload is the recorded fields, in order."""
    import json

    import msgpack

    from fsd_common.messages import WrenchSample
    from fsd_common.trialfile import TrialWriter
    from services.compensator.messages import CompensatorStatus
    from services.recorder.replay import wire_payload

    path = tmp_path / "old-001.mcap"
    w = TrialWriter(path, session="lab", flush_interval_s=0)
    t0 = 1_800_000_000_000_000_000
    sample = WrenchSample(stamp=t0, seq=1, rdt_seq=1, ft_seq=1, status=0, force=(1.0, 2.0, 3.0),
                          torque=(0.1, 0.2, 0.3), frame="drill")
    w.write("/drill/measured_cf", sample, t0)
    old_status = {"stamp": t0, "name": "compensator", "state": "ok", "calibration": "c1"}  # an older, smaller status
    w.write_json("/compensator/status", CompensatorStatus, json.dumps(old_status).encode(), t0 + 1, t0 + 1, 1)
    path = w.finish()
    t = read_trial(path)
    (m,) = t.raw("/drill/measured_cf")
    assert wire_payload(t, m) == sample.encode()  # today's messages: the very bytes a live sender puts
    (st,) = t.raw("/compensator/status")
    assert msgpack.unpackb(wire_payload(t, st)) == old_status
