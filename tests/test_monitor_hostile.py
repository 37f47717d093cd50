"""The monitor and the dashboard read every fsd key of a session with no schema of their own, so
whatever any peer puts there (a type no fsd service sends, msgpack bin keys, NaN, a huge number,
an extension type such as Timestamp) must still give a JSON snapshot, a terminal frame and a
dashboard push: one bad health message once ended `fsd dashboard`."""

from __future__ import annotations

import json
import math
import time

import msgpack

from fsd_common.keys import Keys
from fsd_common.zsession import open_session
from services.monitor.core import SessionWatch
from services.monitor.dashboard import History, frame, levels, point
from services.monitor.render import render
from tests.helpers import wait_until

# values no fsd service sends in any of these fields
HOSTILE = [b"ok", 5, -(2**63), 2**64 - 1, True, None, math.nan, -math.inf, 1e308, [1, "x"], [1e300, 1e300, 1e300],
           {"k": [math.nan]}, {b"bin": 1}, msgpack.Timestamp(1, 2), msgpack.ExtType(5, b"\x01"), ""]


def _pack(d: dict) -> bytes:
    return msgpack.packb(d, use_bin_type=True, strict_types=False)


def test_no_payload_stops_the_snapshot_the_terminal_view_or_the_dashboard(make_session, router):
    cfg = make_session()
    router(cfg)
    with open_session(cfg) as watch_session, open_session(cfg) as peer:
        watch = SessionWatch(watch_session, Keys(cfg.session))
        keys = watch.keys
        hist = History(window_s=30.0, push_hz=10.0)
        try:
            for i, v in enumerate(HOSTILE):
                health = keys.health("svc", f"r{i}")
                peer.put(health, _pack({"stamp": v, "service": v, "name": v, "state": v, "rate_hz": v,
                                        "counters": {b"lost": 3, "x_lost": v, "samples": v}, "last_error": v}))
                peer.put(f"{keys.prefix}/svc{i}/status", _pack({"state": v, "trial": v, "elapsed_s": v, b"k": v}))
                peer.put(f"{keys.prefix}/recorder/status", _pack({"state": v, "trial": v, "label": v,
                                                                  "elapsed_s": v, "messages": v}))
                peer.put(f"{keys.prefix}/compensator/status", _pack({"state": v, "calibration": v}))
                peer.put(keys.tip_alarm, _pack({"state": v, "magnitude": v, "warn_level": v, "limit_level": v,
                                                "flags": [v] if i % 2 else v}))
                peer.put(keys.trial_event, _pack({"stamp": v, "event": v, "trial": v, "label": v, "text": v}))
                for key in (keys.tip, keys.measured_cf("drill")):
                    peer.put(key, _pack({"stamp": v, "seq": v, "force": v, "torque": v, "magnitude": v,
                                         "flags": [v, "stale"] if i % 2 else v, "calibration": v}))
                wait_until(lambda h=health: _seen(watch, h), timeout=10.0, what=f"round {i} ({v!r})")
                snap = watch.snapshot()
                text = json.dumps(snap, allow_nan=False)  # what `fsd monitor --json` prints
                assert json.loads(text)["session"] == cfg.session
                lines = render(snap, color=True, width=100)
                assert any(line.startswith("TIP |F|") for line in lines)
                f = frame(snap, i)
                f["point"] = point(snap, i)
                f["levels"] = levels(snap, None)
                f["marks"] = hist.add(f["point"], f["levels"], watch.take_trial_events())
                json.dumps(f, allow_nan=False)  # the dashboard's push
                json.loads(hist.encode(cfg.session, "boot"))
            # the views still show what a well-formed peer sends afterwards
            peer.put(keys.health("svc", "good"), _pack({"stamp": time.time_ns(), "service": "svc", "name": "good",
                                                       "state": "ok", "rate_hz": 100.0, "counters": {"lost": 2},
                                                       "last_error": ""}))
            wait_until(lambda: _seen(watch, keys.health("svc", "good")), timeout=10.0, what="the good health")
            good = watch.snapshot()["services"]["svc/good"]
            assert (good["state"], good["rate_hz"], good["losses"]) == ("ok", 100.0, {"lost": 2})
        finally:
            watch.close()


def _seen(watch: SessionWatch, health_key: str) -> bool:
    watch.poll()
    who = health_key.rsplit("/health/", 1)[1]
    return who in watch.snapshot()["services"]



def test_a_tip_whose_magnitude_is_not_its_force_is_counted_and_never_drawn(make_session, router):
    """A schema-valid TipForce of 1e6 N with force (0, 0, 0) (any peer with the service role can
    put one) is counted malformed by the views and the recorder's check alike, and the view keeps
    drawing the last tip that agreed with itself."""
    from fsd_common.messages import TipForce, tip_disagreement

    def tip(seq: int, force: tuple[float, float, float], magnitude: float) -> TipForce:
        return TipForce(stamp=time.time_ns(), seq=seq, force=force, magnitude=magnitude,
                        wrench=(0.0, 0.0, force[2], 0.0, 0.0, 0.0), tool_weight=(0.0,) * 6, hand_force=(0.0,) * 6,
                        calibration="", flags=(), latency_ns=0)

    cfg = make_session()
    router(cfg)
    with open_session(cfg) as watch_session, open_session(cfg) as peer:
        watch = SessionWatch(watch_session, Keys(cfg.session))
        try:
            good = tip(1, (0.0, 0.3, 0.4), 0.5)
            assert tip_disagreement(good.magnitude, good.force, good.wrench) == ""
            peer.put(watch.keys.tip, good.encode())
            wait_until(lambda: (watch.poll(), watch.snapshot()["tip"]["magnitude"])[1] == 0.5, what="the good tip")
            liar = tip(2, (0.0, 0.0, 0.0), 1e6)
            assert "not |force|" in tip_disagreement(liar.magnitude, liar.force, liar.wrench)
            peer.put(watch.keys.tip, liar.encode())
            wait_until(lambda: (watch.poll(), watch.snapshot()["streams"]["/tip/measured_cf"]["malformed"])[1] == 1,
                       what="the lying tip counted")
            snap = watch.snapshot()
            assert snap["tip"]["magnitude"] == 0.5 and 1e6 not in snap["tip"]["sparkline"]
            wrong_z = tip(3, (0.0, 0.0, 0.4), 0.4)
            object.__setattr__(wrong_z, "wrench", (0.0, 0.0, -2.0, 0.0, 0.0, 0.0))
            assert "f_z" in tip_disagreement(wrong_z.magnitude, wrong_z.force, wrong_z.wrench)
        finally:
            watch.close()
