"""`netft-bridge` service: one ATI Net F/T box -> `fsd/<session>/<sensor>/measured_cf`.

Owns the box's RDT stream (one owner per box: a second start request would steal it), publishes every
record it receives, raw (no tare) in SI units, with BLOCK congestion control (in RDT buffered mode,
`rdt_buffer_size` > 1, the records of one read as one batch payload: `Message.decode_many`), flags a nonzero status
in the message and in health, restarts the stream within `stall_timeout_s` of silence, never sends
the bias command (it restarts the RDT sequence and silently changes the data), and stops the stream
on exit.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time

from fsd_common import netft
from fsd_common.config import SensorConfig, SessionConfig
from fsd_common.errors import ConfigError, FsdError, ProtocolError
from fsd_common.gcwatch import GcWatch
from fsd_common.messages import WrenchSample, encode_wire, wire
from fsd_common.service import HealthSnapshot, RateMeter, ServiceRuntime
from fsd_common.timebase import CounterClock

log = logging.getLogger(__name__)


def discover_calibration(sensor: SensorConfig, stop: threading.Event) -> tuple[netft.Calibration, float]:
    """(counts per unit, box rate) from the config, or from the box's netftapi2.xml (retrying until it
    answers); `rated_range` in the session overrides the range the box reports."""
    if sensor.counts_per_force is not None and sensor.counts_per_torque is not None:
        return netft.Calibration(sensor.counts_per_force, sensor.counts_per_torque, "N", "Nm", product="",
                                 rated=sensor.rated_range), sensor.rate_hz
    warned = False
    while not stop.is_set():
        try:
            cal, rate = netft.fetch_calibration(sensor.host, sensor.http_port, timeout=1.0)
        except ProtocolError as exc:
            if not warned:
                log.warning("%s: %s; retrying (set counts_per_force/torque to skip HTTP)", sensor.name, exc)
                warned = True
            stop.wait(0.5)
            continue
        log.info("%s: %s, %g counts/%s, %g counts/%s, box rate %d Hz", sensor.name, cal.product,
                 cal.counts_per_force, cal.force_unit, cal.counts_per_torque, cal.torque_unit, rate)
        if abs(rate - sensor.rate_hz) > 0.05 * sensor.rate_hz:
            log.warning("%s: box streams at %d Hz, session expects %g Hz", sensor.name, rate, sensor.rate_hz)
        if sensor.rated_range is not None:
            cal = dataclasses.replace(cal, rated=sensor.rated_range)
        elif cal.rated is None:
            log.warning("%s: the box reports no calibrated range (cfgmr) and the session gives no "
                        "rated_range: values are not range-checked", sensor.name)
        return cal, float(rate)
    raise FsdError("stopped before the box answered")


# counters whose growth in the last RECENT_S seconds makes the stream `degraded`, with why
_TROUBLE = (("lost", "lost"), ("suspect", "with an implausible sequence (dropped)"),
            ("implausible", "beyond the sensor's range (dropped)"), ("malformed", "malformed datagrams"),
            ("duplicates", "duplicated"), ("out_of_order", "out of order"))
RECENT_S = 5.0
LAG_BATCHES_HZ = 1000.0  # input lag measured on at most this many reads a second (a pin costs ~5 us)


class Bridge:
    """Turns RDT records into WrenchSample messages; health from the client's counters."""

    def __init__(self, rt: ServiceRuntime, sensor: SensorConfig, calibration: netft.Calibration,
                 box_rate_hz: float) -> None:
        self.rt = rt
        self.sensor = sensor
        self.calibration = calibration
        # the cache holds payloads: in buffered mode one per datagram, not one per record
        self.pub = rt.publisher(rt.keys.measured_cf(sensor.name), rate_hz=sensor.payload_rate_hz)
        self.client = netft.RdtClient(sensor.host, sensor.port, calibration, self._on_records,
                                      rate_hz=box_rate_hz, buffer_size=sensor.rdt_buffer_size,
                                      stall_timeout_s=sensor.stall_timeout_s)
        self.seq = 0
        self.rate = RateMeter()
        self._history: list[tuple[float, dict[str, int]]] = []  # (monotonic, counters) over RECENT_S
        self._wire = wire(WrenchSample)
        self.gc: GcWatch | None = None  # set by run(): the garbage collector's pauses delay receive stamps
        # input lag for health (fsd_common.load): when a record is published minus its acquisition
        # time (the box's counter pinned to the host clock, as every reader dates it; the kernel's
        # receive stamp until the counter is trusted), so a late box, network or bridge all show
        self._acq = CounterClock()
        self._lag_every = max(1, math.ceil(sensor.payload_rate_hz / LAG_BATCHES_HZ))
        self._lag_skip = 0

    def _on_records(self, batch: netft.Batch) -> None:
        # up to 7000 records a second: no message objects, one encode per record. In buffered mode
        # the records of one read go out as one payload (pack_batch): a zenoh put costs more CPU
        # than all the rest of a record's work (docs/benchmarks.md)
        f, t = self.calibration.force_si, self.calibration.torque_si
        wire, frame = self._wire, self.sensor.frame
        seq = self.seq
        items = []
        for rec, stamp in batch:
            c = rec.counts  # int32 counts times a finite scale: finite, as encode() demands
            seq += 1
            items.append(wire(stamp, seq, rec.rdt_sequence, rec.ft_sequence, rec.status,
                              (c[0] * f, c[1] * f, c[2] * f), (c[3] * t, c[4] * t, c[5] * t), frame))
        self.seq = seq
        if self.sensor.rdt_buffer_size > 1:
            self.pub.put(encode_wire(items))  # one encode for the batch: pack_batch's bytes
        else:
            for item in items:
                self.pub.put(encode_wire(item))
        self._lag_skip += 1
        if self._lag_skip >= self._lag_every:
            self._lag_skip = 0
            acq = self._acq.many([rec.ft_sequence for rec, _ in batch], [stamp for _, stamp in batch])
            now = time.time_ns()
            self.rt.load.lag.add_many([now - a for a in acq])

    def health(self) -> HealthSnapshot:
        """State and the reason as of now: silence is `error`; recent loss, dropped records, a
        nonzero status word or a low rate are `degraded`; a reason that is over is not repeated."""
        counters = self.client.counters.as_dict()
        if self.gc is not None:
            counters |= self.gc.counters()
        rate = self.rate.update(counters["samples"])
        now = time.monotonic()
        self._history = [(t, c) for t, c in self._history if now - t <= RECENT_S] + [(now, counters)]
        before = self._history[0][1]
        recent = [f"{counters[k] - before[k]} {what}" for k, what in _TROUBLE if counters[k] > before[k]]
        last_ns = self.client.last_record_ns
        silent_s = (time.time_ns() - last_ns) / 1e9 if last_ns else None
        c = self.client
        error_now = c.last_error if c.last_error_ns and time.time_ns() - c.last_error_ns < RECENT_S * 1e9 else ""
        if silent_s is None or silent_s > 1.0:
            since = f" for {silent_s:.1f} s" if silent_s is not None else " yet"
            detail = f" ({error_now})" if error_now else ""
            return HealthSnapshot(state="error", rate_hz=rate, counters=counters,
                                  last_error=f"no records from {self.sensor.host}:{self.sensor.port}{since}{detail}")
        reasons = []
        if c.last_status:
            reasons.append(f"status 0x{c.last_status:08x}")
        if recent:
            reasons.append(f"in the last {RECENT_S:g} s: " + ", ".join(recent))
        if rate < 0.9 * self.sensor.rate_hz and len(self._history) > 2:
            reasons.append(f"{rate:.0f} Hz, expected {self.sensor.rate_hz:g} Hz")
        return HealthSnapshot(state="degraded" if reasons else "ok", rate_hz=rate, counters=counters,
                              last_error="; ".join(reasons))


def run(cfg: SessionConfig, name: str, stop: threading.Event | None = None) -> None:
    stop = stop or threading.Event()
    if name not in cfg.sensors:
        hint = " (give the sensor: fsd run netft-bridge --name drill)" if name == "netft-bridge" else ""
        raise ConfigError(cfg.path, f"sensors.{name}",
                          f"no such sensor (configured: {', '.join(cfg.sensors) or 'none'}){hint}")
    sensor = cfg.sensors[name]
    with ServiceRuntime(cfg, "netft-bridge", name, stop) as rt:
        calibration, box_rate = discover_calibration(sensor, stop)
        bridge = Bridge(rt, sensor, calibration, box_rate)
        rt.start_health(bridge.health)
        receiver = threading.Thread(target=bridge.client.run, name=f"rdt-{name}", daemon=True)
        receiver.start()
        log.info("%s: streaming from %s:%d to %s", name, sensor.host, sensor.port, rt.keys.measured_cf(name))
        # started: what exists now is frozen out of later collections (fsd_common.gcwatch); a pause
        # stops the receiver, and every record read after it is stamped that much late
        with GcWatch() as bridge.gc:
            stop.wait()
        bridge.client.stop()
        receiver.join(timeout=1.0)
