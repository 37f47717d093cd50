"""`robot-bridge` service: robot state -> `fsd/<session>/robot/measured_js` (CRTK naming).

Adapters (config `robot.adapter`): `udp` (services/robot_bridge/udp.py, the small documented datagram
protocol the simulator speaks) and `rosbridge` (services/robot_bridge/rosbridge.py, the REMS robot's
CRTK topics through rosbridge). Either way the message carries `roll` and `tilt` in the session's
`rig.roll_tilt_convention` (fsd_common/kinematics.py; the adapter gets it in its robot mapping as
`roll_tilt_convention`), and the stamp is the host receive time (the clock the F/T bridges use).
"""

from __future__ import annotations

import importlib
import logging
import threading
import time
from dataclasses import dataclass, field

from fsd_common.config import SessionConfig
from fsd_common.errors import ConfigError
from fsd_common.messages import JointState
from fsd_common.rig import DEFAULT_CONVENTION
from fsd_common.service import HealthSnapshot, RateMeter, ServiceRuntime

log = logging.getLogger(__name__)

ADAPTERS = {"udp": "services.robot_bridge.udp", "rosbridge": "services.robot_bridge.rosbridge"}


@dataclass
class RobotCounters:
    samples: int = 0
    malformed: int = 0
    reconnects: int = 0
    overflow: int = 0
    last_error: str = ""
    extra: dict[str, int] = field(default_factory=dict)


class StateSink:
    """What an adapter calls for every robot state; publishes measured_js."""

    def __init__(self, rt: ServiceRuntime, rate_hz: float) -> None:
        self.pub = rt.publisher(rt.keys.measured_js, rate_hz=rate_hz)
        self.lag = rt.load.lag  # health's input lag: publish time minus the state's acquisition stamp
        self.counters = RobotCounters()
        self.last_ns = 0
        self.seq = 0

    def __call__(self, names: tuple[str, ...], position: tuple[float, ...], velocity: tuple[float, ...],
                 enabled: bool, stamp: int | None = None) -> None:
        self.seq += 1
        now = time.time_ns()
        self.pub.put(JointState(stamp=stamp or now, seq=self.seq, name=list(names),
                                position=list(position), velocity=list(velocity), enabled=enabled))
        self.counters.samples += 1
        self.last_ns = now
        if stamp:  # an adapter's acquisition time (the controller's clock pinned to ours); else none known
            self.lag.add(now - stamp)


def run(cfg: SessionConfig, name: str = "robot-bridge", stop: threading.Event | None = None) -> None:
    stop = stop or threading.Event()
    robot = cfg.robot
    if robot is None:
        raise ConfigError(cfg.path, "robot", "the session has no robot section")
    adapter_mod = importlib.import_module(ADAPTERS[robot["adapter"]])
    with ServiceRuntime(cfg, "robot-bridge", name, stop) as rt:
        sink = StateSink(rt, robot["rate_hz"])
        # the adapter reads roll/tilt in the session's convention (the rig section's, default roll-tilt)
        convention = (cfg.rig or {}).get("roll_tilt_convention") or DEFAULT_CONVENTION
        adapter = adapter_mod.Adapter({**robot, "roll_tilt_convention": convention}, sink, stop)
        meter = RateMeter()

        def health() -> HealthSnapshot:
            c = sink.counters
            rate = meter.update(c.samples)
            stale = sink.last_ns == 0 or time.time_ns() - sink.last_ns > robot["stale_after_s"] * 1e9
            state = "error" if stale else ("degraded" if rate < 0.9 * robot["rate_hz"] else "ok")
            counters = {"samples": c.samples, "malformed": c.malformed, "reconnects": c.reconnects,
                        "overflow": c.overflow, **c.extra}
            err = c.last_error or ("no robot state" if stale else "")
            return HealthSnapshot(state=state, rate_hz=rate, counters=counters, last_error=err)

        rt.start_health(health)
        log.info("robot-bridge: adapter %s -> %s", robot["adapter"], rt.keys.measured_js)
        adapter.run()
