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
