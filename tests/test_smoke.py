"""End to end on loopback: simulated box -> real netft bridge -> router -> subscriber."""

from __future__ import annotations

import threading

from fsd_common.messages import WrenchSample
from fsd_common.zsession import open_session
from services import netft_bridge, simulator
from tests.helpers import ServiceThread, wait_until


def test_drill_samples_reach_a_subscriber(make_session, router):
    cfg = make_session(sensors=("drill",), extra="simulator:\n  boxes:\n    drill: {wrench: [1, 2, 3, 0.01, 0.02, 0.03]}\n")
    router(cfg)
    sim = ServiceThread(simulator.run, cfg, "simulator").start()
    bridge = ServiceThread(netft_bridge.run, cfg, "drill").start()
    got: list[WrenchSample] = []
    lock = threading.Lock()
    with open_session(cfg) as s:
        def on(sample):
            with lock:
                got.append(WrenchSample.decode(sample.payload.to_bytes()))
        s.declare_subscriber("fsd/t/drill/measured_cf", on)
        wait_until(lambda: len(got) >= 20, what="20 drill samples")
    bridge.stop()
    sim.stop()
    w = got[-1]
    assert w.force == (1.0, 2.0, 3.0)
    assert [round(x, 6) for x in w.torque] == [0.01, 0.02, 0.03]
    seqs = [m.seq for m in got]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
