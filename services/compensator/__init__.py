"""`compensator` service: drill + wrist + robot state -> tip force, force-limit state and status.

Subscribes `drill/measured_cf`, `wrist/measured_cf` and `robot/measured_js`; publishes
`tip/measured_cf` (fsd.TipForce, one per drill sample), `tip/alarm` (fsd.TipAlarm, periodic),
`compensator/status` (fsd.CompensatorStatus) and re-zero/calibration events on `trial/event`;
serves `compensator/control` (push, rezero, reload, status). docs/compensator.md explains it.
"""

from __future__ import annotations

import logging
import sys
import threading

from fsd_common import realtime
from fsd_common.config import SessionConfig
from fsd_common.gcwatch import GcWatch
from fsd_common.service import ServiceRuntime
from services.compensator.config import Settings
from services.compensator.service import SERVICE, Compensator, Loader

log = logging.getLogger(__name__)

SWITCH_INTERVAL_S = 0.0001


def run(cfg: SessionConfig, name: str = "compensator", stop: threading.Event | None = None, *,
        loader: Loader | None = None) -> None:
    """Run until `stop` is set. `loader` turns artifact bytes into an artifact in one call (default:
    fsd_common.calibration.artifact.load_steps, in slices the worker runs between samples)."""
    stop = stop or threading.Event()
    settings = Settings.from_config(cfg)
    # A CPU-bound thread (loading and validating a pushed artifact) holds the GIL for up to the
    # switch interval (5 ms by default) before the worker gets it back (at 7 kHz, 35 samples): keep that short, so a hot
    # reload does not show up as a latency spike on the tip stream.
    switch = sys.getswitchinterval()
    sys.setswitchinterval(min(switch, SWITCH_INTERVAL_S))
    scheduling = realtime.describe()
    if settings.realtime_priority:  # before the session opens: zenoh's threads inherit it
        scheduling = realtime.set_fifo(settings.realtime_priority)
        if not scheduling.startswith("fifo"):
            log.warning("compensator: compensator.realtime_priority: %s", scheduling)
    with ServiceRuntime(cfg, SERVICE, name, stop) as rt:
        comp = Compensator(rt, settings, loader)
        comp.report.scheduling = scheduling
        comp.start()
        log.info("compensator: %s + %s + robot -> %s (artifact %s)", rt.keys.measured_cf(settings.drill_sensor),
                 rt.keys.measured_cf(settings.wrist_sensor), rt.keys.tip, settings.artifact)
        try:
            with GcWatch() as comp.report.gc:  # started: what exists now is frozen (fsd_common.gcwatch)
                comp.run_until_stopped()
        finally:
            sys.setswitchinterval(switch)
