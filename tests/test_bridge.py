"""The Net F/T bridge against the simulated box over real UDP, through a real router."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

from fsd_common import netft
from fsd_common.config import SessionConfig
from fsd_common.messages import Health, WrenchSample
from fsd_common.zsession import open_session
from services import netft_bridge
from services.simulator.boxes import BoxFaults, SimNetFTBox
from services.simulator.scene import ConstantScene
from tests.helpers import ServiceThread, wait_until

WRENCH = (1.5, -2.0, 3.25, 0.012, -0.034, 0.056)


class Capture:
    """Subscriber that keeps every drill sample and the latest health of the bridge."""

    def __init__(self, cfg: SessionConfig, sensor: str = "drill") -> None:
        self.samples: list[WrenchSample] = []
        self.health: Health | None = None
        self._lock = threading.Lock()
        self.session = open_session(cfg)
        self.session.declare_subscriber(f"fsd/{cfg.session}/{sensor}/measured_cf", self._on_sample)
        self.session.declare_subscriber(f"fsd/{cfg.session}/health/netft-bridge/{sensor}", self._on_health)

    def _on_sample(self, s) -> None:
        m = WrenchSample.decode_many(s.payload.to_bytes())
        with self._lock:
            self.samples.extend(m)

    def _on_health(self, s) -> None:
        self.health = Health.decode(s.payload.to_bytes())

    def count(self) -> int:
        with self._lock:
            return len(self.samples)

    def close(self) -> None:
        self.session.close()


@contextmanager
def rig(make_session, router, *, rate: float = 500, calibration: netft.Calibration | None = None,
        faults: BoxFaults | None = None, stall: float = 0.25,
        buffer: int = 1) -> Iterator[tuple[SimNetFTBox, Capture, ServiceThread]]:
    cfg = make_session(sensors=("drill",), rates={"drill": rate}, sensor_keys={"rdt_buffer_size": buffer})
    s = cfg.sensors["drill"]
    router(cfg)
    scene = ConstantScene({"drill": WRENCH})
    box = SimNetFTBox("drill", scene, host=s.host, port=s.port, http_port=s.http_port, rate_hz=rate,
                      calibration=calibration, faults=faults, seed=3, rdt_buffer_size=buffer).start()
    cap = Capture(cfg)
    bridge = ServiceThread(netft_bridge.run, cfg, "drill").start()
    try:
        yield box, cap, bridge
    finally:
        bridge.stop()
        cap.close()
        box.close()


def quiesce(box: SimNetFTBox, cap: Capture) -> None:
    """Stop injecting loss, let a few clean records through, then silence the box for good."""
    box.faults.loss = 0.0
    box.faults.junk_hz = 0.0
    n = box.counters.sent
    wait_until(lambda: box.counters.sent >= n + 20, what="clean records")
    box.silence(3600)


@pytest.mark.parametrize("buffer", [1, 7], ids=["realtime", "buffered"])
def test_exact_accounting_with_loss_and_junk(make_session, router, buffer):
    with rig(make_session, router, rate=1000, faults=BoxFaults(loss=0.03, junk_hz=40),
             buffer=buffer) as (box, cap, _):
        wait_until(lambda: cap.count() >= 1500, timeout=10, what="1500 samples")
        quiesce(box, cap)
        # in buffered mode the records of a part-filled datagram are never sent (counted `unsent`)
        wait_until(lambda: cap.health is not None and cap.health.counters["samples"] + cap.health.counters["lost"]
                   == box.counters.generated - box.counters.unsent, timeout=5, what="bridge counters to settle")
        generated = box.counters.generated - box.counters.unsent
        h = cap.health.counters
        wait_until(lambda: cap.count() == h["samples"], timeout=3, what="every published sample to arrive")
        assert box.counters.dropped > 10, "the test must actually lose records"
        assert h["lost"] == box.counters.dropped
        assert cap.count() + h["lost"] == generated  # records sent = published + counted lost
        assert h["malformed"] == box.counters.junk > 0
        seqs = [m.seq for m in cap.samples]
        assert seqs == list(range(1, len(seqs) + 1)), "seq is +1 per published record"


def test_buffered_mode_stamps_each_record_at_its_own_time(make_session, router):
    """In buffered mode the box packs 10 records a datagram: the bridge asks for that mode, publishes
    every record, and stamps record i of 10 (9 - i) periods before the datagram's arrival, so a
    stream's stamps advance by the box's period, not in steps of 10 (what a receive stamp gives)."""
    with rig(make_session, router, rate=1000, buffer=10) as (box, cap, _):
        wait_until(lambda: cap.count() >= 500, timeout=10, what="500 samples")
        assert box.counters.commands[0] == (netft.CMD_START_BUFFERED, 0)
        got = list(cap.samples)
    rdt = [m.rdt_seq for m in got]
    assert rdt == list(range(1, len(got) + 1)), "every record, once, in order"
    steps = [b.stamp - a.stamp for a, b in zip(got, got[1:], strict=False)]
    assert sum(s == 1_000_000 for s in steps) >= 0.85 * len(steps), "one 1 kHz period between records"
    assert all(m.force == pytest.approx(WRENCH[:3], abs=1e-3) for m in got)


def test_values_are_si_from_box_units(make_session, router):
    cal = netft.Calibration(1000, 1000, "lbf", "lbf-in")
    with rig(make_session, router, rate=200, calibration=cal) as (_, cap, _b):
        wait_until(lambda: cap.count() >= 5, what="samples")
        m = cap.samples[-1]
    # the box quantises to 1/1000 lbf and 1/1000 lbf-in
    assert m.force == pytest.approx(WRENCH[:3], abs=0.5e-3 * 4.45)
    assert m.torque == pytest.approx(WRENCH[3:], abs=0.5e-3 * 0.113)
    assert m.frame == "drill" and m.status == 0


def test_status_errors_are_published_and_counted(make_session, router):
    with rig(make_session, router, rate=500, faults=BoxFaults(status_error=0.2)) as (box, cap, _):
        wait_until(lambda: cap.count() >= 300, what="samples")
        quiesce(box, cap)
        wait_until(lambda: cap.health and cap.health.counters["samples"] == cap.count(), what="health")
        bad = [m for m in cap.samples if m.status]
        assert bad and all(m.status == box.faults.status_word for m in bad)
        assert cap.health.counters["status_errors"] == len(bad) == box.counters.status_errors


def test_resumes_within_one_second_after_box_restart(make_session, router):
    with rig(make_session, router, rate=500) as (box, cap, _):
        wait_until(lambda: cap.count() >= 100, what="samples")
        box.reboot(downtime_s=0.5)
        back_at = time.monotonic() + 0.5
        n = cap.count()
        wait_until(lambda: box.streaming, timeout=3, what="the bridge to restart the stream")
        wait_until(lambda: cap.count() > n + 10, timeout=3, what="samples after restart")
        resumed = time.monotonic()
        assert resumed - back_at < 1.0
        first_new = next(m for m in cap.samples[n:] if m.rdt_seq < 100)
        assert first_new.ft_seq < 7000, "the box's ft_sequence restarted at power-up"
        wait_until(lambda: cap.health and cap.health.counters["reconnects"] >= 1, what="reconnect counted")


def test_never_biases_and_stops_the_stream_on_exit(make_session, router):
    with rig(make_session, router, rate=100) as (box, cap, bridge):
        wait_until(lambda: cap.count() >= 5, what="samples")
        bridge.stop()
        assert box.wait_for_command(netft.CMD_STOP, timeout=2)
        bridge.stop = lambda timeout=5.0: None  # already stopped
    cmds = [c for c, _ in box.counters.commands]
    assert netft.CMD_SET_BIAS not in cmds
    assert cmds[0] == netft.CMD_START_REALTIME and cmds[-1] == netft.CMD_STOP


def test_health_degrades_on_silence(make_session, router):
    with rig(make_session, router, rate=200) as (box, cap, _):
        wait_until(lambda: cap.health and cap.health.state == "ok", timeout=5, what="ok health")
        box.silence(3.0)
        wait_until(lambda: cap.health.state == "error", timeout=4, what="error health")
        assert "no records" in cap.health.last_error or cap.health.last_error


def test_health_counts_the_collectors_pauses(make_session, router):
    """A collection stops the receive thread, and every record read after it is stamped that much
    late: the bridge's health says how many there were and the longest (fsd_common.gcwatch). The
    bridge runs in this process here, so a collection made here is one it counts."""
    import gc

    with rig(make_session, router, rate=200) as (_, cap, _b):
        wait_until(lambda: cap.health and "gc_full_collections" in cap.health.counters, timeout=5,
                   what="health with the collector's counters")
        before = cap.health.counters["gc_full_collections"]
        gc.collect()
        wait_until(lambda: cap.health.counters["gc_full_collections"] > before, timeout=5,
                   what="the full collection counted")
        h = cap.health.counters
        assert h["gc_collections"] >= h["gc_full_collections"] > before
        assert h["gc_pause_total_us"] >= h["gc_pause_max_us"] >= 0
