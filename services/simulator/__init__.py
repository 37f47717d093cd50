"""`simulator` service: the simulated rig. One Net F/T box per `sensors.<name>` (at its address and
http_port) and, if the robot adapter is `udp`, a robot controller at `robot.address`; one scene
owns the clock for all of them.
"""

from __future__ import annotations

import logging
import threading

from fsd_common import netft
from fsd_common.config import SessionConfig, parse_host_port
from fsd_common.service import HealthSnapshot, ServiceRuntime
from services.simulator.boxes import BoxFaults, SimNetFTBox, SimRobotController
from services.simulator.scene import ConstantScene

log = logging.getLogger(__name__)

DEFAULT_PRODUCTS = {"drill": "Nano43", "wrist": "Mini45", "phantom": "Gamma"}


def build_scene(cfg: SessionConfig) -> ConstantScene:
    sim = cfg.section("simulator") or {}
    wrenches = {}
    for name, box in (sim.get("boxes") or {}).items():
        if "wrench" in box:
            wrenches[name] = tuple(float(x) for x in box["wrench"])
    return ConstantScene(wrenches)


def build_boxes(cfg: SessionConfig, scene: ConstantScene) -> list[SimNetFTBox]:
    sim = cfg.section("simulator") or {}
    boxes_cfg = sim.get("boxes") or {}
    boxes = []
    for name, sensor in cfg.sensors.items():
        b = boxes_cfg.get(name, {})
        cal = netft.Calibration(
            b.get("counts_per_force", 1_000_000.0), b.get("counts_per_torque", 1_000.0),
            b.get("force_unit", "N"), b.get("torque_unit", "Nmm"),
            product=b.get("product", DEFAULT_PRODUCTS.get(name, "Nano43")),
        )
        boxes.append(SimNetFTBox(
            name, scene, host=sensor.host, port=sensor.port, http_port=sensor.http_port,
            rate_hz=b.get("rate_hz", sensor.rate_hz), calibration=cal, product=cal.product,
            noise_counts=b.get("noise_counts", 0.0), seed=sim.get("seed", 1),
            faults=BoxFaults(loss=b.get("loss", 0.0), junk_hz=b.get("junk_hz", 0.0),
                             status_error=b.get("status_error", 0.0)),
        ))
    return boxes


def run(cfg: SessionConfig, name: str = "simulator", stop: threading.Event | None = None) -> None:
    stop = stop or threading.Event()
    scene = build_scene(cfg)
    boxes = build_boxes(cfg, scene)
    robot_ctl = None
    robot = cfg.robot
    if robot is not None and robot["adapter"] == "udp":
        host, port = parse_host_port(robot["address"])
        robot_ctl = SimRobotController(scene, host=host, port=port,
                                       rate_hz=(cfg.section("simulator") or {}).get("robot_rate_hz", 200.0))
    started: list = []
    try:
        for box in boxes:
            started.append(box.start())
            log.info("box %s: RDT udp %s:%d, http %s", box.sensor, box.host, box.port, box.http_port)
        if robot_ctl is not None:
            started.append(robot_ctl.start())
            log.info("robot controller: udp %s:%d at %.0f Hz", robot_ctl.host, robot_ctl.port, robot_ctl.rate_hz)
        with ServiceRuntime(cfg, "simulator", name, stop) as rt:
            def health() -> HealthSnapshot:
                counters = {}
                for b in boxes:
                    c = b.counters
                    counters |= {f"{b.sensor}_sent": c.sent, f"{b.sensor}_dropped": c.dropped,
                                 f"{b.sensor}_junk": c.junk}
                if robot_ctl is not None:
                    counters["robot_sent"] = robot_ctl.sent
                return HealthSnapshot(state="ok", counters=counters)

            rt.start_health(health)
            stop.wait()
    finally:
        for part in reversed(started):
            part.close()
