"""The recorder's clock exchanges: the least-delayed exchange of each service sets its offset, so a
reply whose times cannot be (it held the query longer than the whole round trip took) must not
count: as the 'least delayed' it would move that service's stream by whatever it claims."""

from __future__ import annotations

import threading
import time

import zenoh

from fsd_common.keys import Keys
from fsd_common.messages import ClockReply
from fsd_common.service import ServiceRuntime
from fsd_common.zsession import open_session
from services.recorder.clock import ClockMeter


def test_a_reply_with_a_negative_round_trip_is_refused(make_session, router):
    cfg = make_session()
    router(cfg)
    keys = Keys(cfg.session)
    with ServiceRuntime(cfg, "netft-bridge", "drill"), open_session(cfg) as peer, open_session(cfg) as rec:

        def forged(query: zenoh.Query) -> None:  # says it is the drill bridge, half a second ahead
            now = time.time_ns()
            query.reply(query.key_expr, ClockReply(recv_ns=now, send_ns=now + 1_000_000_000, host="h",
                                                   service="netft-bridge", name="drill").encode())

        q = peer.declare_queryable(keys.clock("other", "x"), forged)
        meter = ClockMeter(rec, keys, period_s=1.0, exchanges=4, stop=threading.Event())
        for _ in range(20):  # until the forged queryable has answered too (routes are made one by one)
            meter.measure()
            best = meter.best.get("netft-bridge/drill")
            if best is not None and (meter.refused or abs(best["offset_ns"]) > 100_000_000):
                break
        assert best is not None, "the genuine clock queryable never answered"
        assert abs(best["offset_ns"]) < 50_000_000, best  # same host: the genuine offset is ~0
        assert best["rtt_ns"] >= 0 and meter.refused > 0
        q.undeclare()
