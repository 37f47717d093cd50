"""`netft-bridge` service: one ATI Net F/T box -> `fsd/<session>/<sensor>/measured_cf`.

Owns the box's RDT stream (one owner per box: a second start request would steal it), publishes every
record it receives, raw (no tare) in SI units, with BLOCK congestion control, flags a nonzero status
in the message and in health, restarts the stream within `stall_timeout_s` of silence, never sends
the bias command (it restarts the RDT sequence and silently changes the data), and stops the stream
on exit.
"""

from __future__ import annotations

import logging
import threading
import time

from fsd_common import netft
from fsd_common.config import SensorConfig, SessionConfig
from fsd_common.errors import ConfigError, FsdError, ProtocolError
from fsd_common.messages import WrenchSample
from fsd_common.service import HealthSnapshot, RateMeter, ServiceRuntime

log = logging.getLogger(__name__)


def discover_calibration(sensor: SensorConfig, stop: threading.Event) -> netft.Calibration:
    """Counts per unit from the config, or from the box's netftapi2.xml (retrying until it answers)."""
    if sensor.counts_per_force is not None and sensor.counts_per_torque is not None:
        return netft.Calibration(sensor.counts_per_force, sensor.counts_per_torque, "N", "Nm", product="")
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
        return cal
    raise FsdError("stopped before the box answered")


class Bridge:
    """Turns RDT records into WrenchSample messages; health from the client's counters."""

    def __init__(self, rt: ServiceRuntime, sensor: SensorConfig, calibration: netft.Calibration) -> None:
        self.rt = rt
        self.sensor = sensor
        self.pub = rt.publisher(rt.keys.measured_cf(sensor.name), rate_hz=sensor.rate_hz)
        self.client = netft.RdtClient(sensor.host, sensor.port, calibration, self._on_record,
                                      stall_timeout_s=sensor.stall_timeout_s)
        self.seq = 0
        self.rate = RateMeter()
        self._lost_seen = 0
        self._lost_at = 0.0

    def _on_record(self, rec: netft.RdtRecord, recv_ns: int, force: tuple[float, float, float],
                   torque: tuple[float, float, float]) -> None:
        self.seq += 1
        self.pub.put(WrenchSample(stamp=recv_ns, seq=self.seq, rdt_seq=rec.rdt_sequence, ft_seq=rec.ft_sequence,
                                  status=rec.status, force=force, torque=torque, frame=self.sensor.frame))

    def health(self) -> HealthSnapshot:
        c = self.client.counters
        rate = self.rate.update(c.samples)
        now = time.monotonic()
        if c.lost != self._lost_seen:
            self._lost_seen, self._lost_at = c.lost, now
        recent_loss = now - self._lost_at < 5.0 and self._lost_at > 0
        silent = self.client.last_record_ns == 0 or time.time_ns() - self.client.last_record_ns > 1e9
        if silent:
            state = "error"
        elif rate < 0.9 * self.sensor.rate_hz or recent_loss or self.client.last_status:
            state = "degraded"
        else:
            state = "ok"
        counters = {"samples": c.samples, "lost": c.lost, "malformed": c.malformed,
                    "status_errors": c.status_errors, "reconnects": c.reconnects, "overflow": c.overflow,
                    "duplicates": c.duplicates, "out_of_order": c.out_of_order}
        last_error = self.client.last_error
        if self.client.last_status:
            last_error = f"status 0x{self.client.last_status:08x}"
        elif silent:
            last_error = last_error or f"no records from {self.sensor.host}:{self.sensor.port}"
        return HealthSnapshot(state=state, rate_hz=rate, counters=counters, last_error=last_error)


def run(cfg: SessionConfig, name: str, stop: threading.Event | None = None) -> None:
    stop = stop or threading.Event()
    if name not in cfg.sensors:
        raise ConfigError(cfg.path, f"sensors.{name}",
                          f"no such sensor (configured: {', '.join(cfg.sensors) or 'none'})")
    sensor = cfg.sensors[name]
    with ServiceRuntime(cfg, "netft-bridge", name, stop) as rt:
        calibration = discover_calibration(sensor, stop)
        bridge = Bridge(rt, sensor, calibration)
        rt.start_health(bridge.health)
        receiver = threading.Thread(target=bridge.client.run, name=f"rdt-{name}", daemon=True)
        receiver.start()
        log.info("%s: streaming from %s:%d to %s", name, sensor.host, sensor.port, rt.keys.measured_cf(name))
        stop.wait()
        bridge.client.stop()
        receiver.join(timeout=1.0)
