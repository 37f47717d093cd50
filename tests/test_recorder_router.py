"""A router restart in the middle of a trial loses no sample (advanced publishers + recovering subscriber)."""

from __future__ import annotations

import zenoh
import zenoh.ext

from fsd_common.control import call
from fsd_common.errors import ControlError
from fsd_common.keys import Keys
from fsd_common.messages import TipForce
from fsd_common.trialfile import read_trial
from fsd_common.zsession import open_session
from services import compensator, recorder
from services.recorder.testing import Feeder
from tests.helpers import ServiceThread, wait_until


def _try(s, keys, command, args=None):
    try:
        return call(s, keys, "recorder", command, args or {}, timeout_s=1.0)
    except ControlError:
        return None


def test_router_restart_loses_nothing(make_session, router):
    cfg = make_session("recorder:\n  pretrigger_s: 0.5\n  postroll_s: 0.5\n  reserve_mb: 1\n",
                       sensors=("drill",), robot=True, rates={"drill": 500, "robot": 100})
    rt = router(cfg)
    rec = ServiceThread(recorder.run, cfg, "recorder").start()
    feeder = Feeder(cfg, {"drill": 500}, robot_hz=100).start()
    keys = Keys(cfg.session)
    try:
        with open_session(cfg) as s:
            wait_until(lambda: (st := _try(s, keys, "status")) and st["streams"].get("/drill/measured_cf", {})
                       .get("received", 0) > 400, timeout=10, what="drill in the recorder")
            r = call(s, keys, "recorder", "start", {"label": "phantom"})
        rt.stop()  # the router goes away mid-trial; the feeder keeps publishing into its cache
        before = feeder.counts["drill"]
        wait_until(lambda: feeder.counts["drill"] > before + 500, timeout=10, what="1 s of publishing, no router")
        router(cfg)  # the same endpoint again
        with open_session(cfg) as s:
            wait_until(lambda: _try(s, keys, "status"), timeout=10, what="recorder reachable again")
            mark = feeder.counts["drill"] + 250
            wait_until(lambda: (st := _try(s, keys, "status")) and st["streams"]["/drill/measured_cf"]
                       ["received"] > mark, timeout=10, what="drill flowing again")
            call(s, keys, "recorder", "stop", {"outcome": "router restarted"})
            st = wait_until(lambda: (x := _try(s, keys, "status")) and x["state"] == "idle" and x, timeout=5,
                            what="trial finished")
    finally:
        feeder.close()
        rec.stop()
    assert st["last"]["status"] == "complete"
    t = read_trial(r["path"])
    for topic in ("/drill/measured_cf", "/robot/measured_js"):
        seq = sorted(int(x) for x in t.arrays(topic)["seq"])
        gaps = [(a, b) for a, b in zip(seq, seq[1:], strict=False) if b != a + 1]
        assert not gaps, f"{topic}: lost samples across the router restart: {gaps[:5]}"
        assert seq[-1] - seq[0] > 100
    assert st["overflow"] == 0


def test_router_restart_leaves_no_gap_in_the_tip_stream(make_session, router):
    """Seen on c0a5c7e: a router restart lost 304 tip samples although the raw streams had no gap.
    The compensator's inputs recover what the bridges' caches hold, so every drill sample still
    becomes a tip sample (late, never missing), and a recovering subscriber gets all of them."""
    cfg = make_session("compensator:\n  stale_after_s: 0.5\n", sensors=("drill", "wrist"), robot=True,
                       rates={"drill": 500, "wrist": 500, "robot": 100})
    rt = router(cfg)
    comp = ServiceThread(compensator.run, cfg, "compensator").start()
    feeder = Feeder(cfg, {"drill": 500, "wrist": 500}, robot_hz=100).start()
    keys = Keys(cfg.session)
    seqs: list[int] = []
    with open_session(cfg) as s:
        sub = zenoh.ext.declare_advanced_subscriber(
            s, keys.tip, lambda smp: seqs.append(TipForce.decode(smp.payload.to_bytes()).seq),
            recovery=zenoh.ext.RecoveryConfig(heartbeat=True))
        try:
            wait_until(lambda: len(seqs) > 300, timeout=15, what="tip samples")
            rt.stop()  # the router goes away; bridges (the feeder) keep publishing into their caches
            before = feeder.counts["drill"]
            wait_until(lambda: feeder.counts["drill"] > before + 500, timeout=10, what="1 s without a router")
            router(cfg)
            mark = feeder.counts["drill"] + 500
            wait_until(lambda: seqs and max(seqs) > mark, timeout=15, what="tips flowing again")
        finally:
            sub.undeclare()
            feeder.close()
            comp.stop()
    got = sorted(set(seqs))
    gaps = [(a, b) for a, b in zip(got, got[1:], strict=False) if b != a + 1]
    assert not gaps, f"tip samples missing across the router restart: {gaps[:5]}"
    assert len(seqs) == len(got), "no tip sample twice"
