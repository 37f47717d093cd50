"""`simulator` service: the simulated rig. One Net F/T box per `sensors.<name>` (at its address and
http_port) and, if the robot adapter is `udp`, a robot controller at `robot.address`; one scene
owns the clock for all of them.

The scene is the rig (services/simulator/scene.py: RigScene, docs/simulator.md) unless a box has a
constant `wrench` (the backbone's ConstantScene, kept for protocol tests). The rig service also
publishes ground truth on `sim/truth` (one SimTruth per drill record, joined by rdt_seq), its state
on `sim/status`, and serves `sim/control`:

    scenario {name, options?, wait?=true}  start a scenario; with wait the reply comes when it ends
                                            (options.force_limit: force-limited drilling, docs/simulator.md)
    status                                  the current run
    stop                                    end the current run now (the idle loop takes over)
    list                                    the scenario names
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass
from typing import Any

import zenoh

from fsd_common import netft
from fsd_common.config import SessionConfig, parse_host_port
from fsd_common.errors import ConfigError
from fsd_common.messages import ControlReply, ControlRequest, SimTruth
from fsd_common.service import (
    CONTROL_DEADLINE_S,
    ControlCall,
    ControlServer,
    HealthSnapshot,
    Publisher,
    ServiceRuntime,
)
from services.simulator.boxes import BoxFaults, SimNetFTBox, SimRobotController
from services.simulator.messages import SimStatus
from services.simulator.physics import RigModel, RigParams
from services.simulator.scenarios import SCENARIOS
from services.simulator.scene import ConstantScene, RigScene, Run, Wrench

log = logging.getLogger(__name__)

DEFAULT_PRODUCTS = {"drill": "Nano43", "wrist": "Mini45", "phantom": "Gamma"}
CONTROL = "sim"  # fsd/<session>/sim/control and sim/status


def rig_mode(cfg: SessionConfig) -> bool:
    sim = cfg.section("simulator") or {}
    mode = sim.get("scene", "auto")
    if mode == "auto":
        return not any("wrench" in b for b in (sim.get("boxes") or {}).values())
    return mode == "rig"


def build_model(cfg: SessionConfig) -> RigModel:
    sim = cfg.section("simulator") or {}
    try:
        params = RigParams.from_config(sim.get("physics"), sim.get("profile", "ideal"))
    except (ValueError, TypeError) as exc:
        raise ConfigError(cfg.path, "simulator.physics", str(exc)) from None
    return RigModel(params, seed=int(sim.get("seed", 1)))


def build_scene(cfg: SessionConfig, *, clock: Any = None, truth_sink: Any = None) -> ConstantScene | RigScene:
    sim = cfg.section("simulator") or {}
    if not rig_mode(cfg):
        wrenches: dict[str, Wrench] = {}
        for name, box in (sim.get("boxes") or {}).items():
            if "wrench" in box:  # six numbers (config.py checks)
                fx, fy, fz, tx, ty, tz = (float(x) for x in box["wrench"])
                wrenches[name] = (fx, fy, fz, tx, ty, tz)
        return ConstantScene(wrenches)
    scenario = sim.get("scenario", "idle")
    if scenario not in SCENARIOS:
        raise ConfigError(cfg.path, "simulator.scenario", f"unknown scenario (known: {', '.join(SCENARIOS)})")
    kw = {"clock": clock} if clock is not None else {}
    limit = dict(sim.get("force_limit") or {})
    try:
        return RigScene(build_model(cfg), scenario=scenario, options=sim.get("scenarios") or {},
                        truth_sink=truth_sink, prefetch=clock is None, force_limit=limit if limit.get("enabled") else None,
                        **kw)
    except ValueError as exc:
        raise ConfigError(cfg.path, "simulator.force_limit", str(exc)) from None


def build_boxes(cfg: SessionConfig, scene: ConstantScene | RigScene) -> list[SimNetFTBox]:
    sim = cfg.section("simulator") or {}
    boxes_cfg = sim.get("boxes") or {}
    boxes = []
    for name, sensor in cfg.sensors.items():
        b = boxes_cfg.get(name, {})
        spec = scene.model.params.spec(name) if isinstance(scene, RigScene) and name in DEFAULT_PRODUCTS else None
        # the box's page gives the transducer's calibrated range (cfgmr), as a real box does
        rated = (spec.range_force,) * 3 + (spec.range_torque,) * 3 if spec is not None else None
        cal = netft.Calibration(
            b.get("counts_per_force", 1_000_000.0), b.get("counts_per_torque", 1_000.0),
            b.get("force_unit", "N"), b.get("torque_unit", "Nmm"),
            product=b.get("product", DEFAULT_PRODUCTS.get(name, "Nano43")), rated=rated,
        )
        boxes.append(SimNetFTBox(
            name, scene, host=sensor.host, port=sensor.port, http_port=sensor.http_port,
            rate_hz=b.get("rate_hz", sensor.rate_hz), calibration=cal, product=cal.product,
            noise_counts=b.get("noise_counts", 0.0), seed=sim.get("seed", 1),
            faults=BoxFaults(loss=b.get("loss", 0.0), junk_hz=b.get("junk_hz", 0.0),
                             status_error=b.get("status_error", 0.0)),
            spec=spec, rdt_buffer_size=sensor.rdt_buffer_size,
        ))
    return boxes


@dataclass
class _Waiter:
    call: ControlCall
    run: Run


def _deadline(req: ControlRequest) -> float | None:
    """A waited-for scenario is answered when it ends (or when the simulator stops), however long
    the scenario; everything else by the default deadline."""
    if req.command == "scenario" and req.args.get("wait", True):
        return None
    return CONTROL_DEADLINE_S


class RigService:
    """Truth and status publishing and the scenario control of a running RigScene."""

    def __init__(self, rt: ServiceRuntime, scene: RigScene, truth_q: queue.SimpleQueue[SimTruth | None],
                 drill_rate_hz: float) -> None:
        self.rt = rt
        self.scene = scene
        self.truth_q = truth_q
        self.truth_pub: Publisher = rt.publisher(rt.keys.sim_truth, rate_hz=drill_rate_hz)
        self.status_pub: Publisher = rt.publisher(rt.keys.status(CONTROL))
        self.waiters: list[_Waiter] = []  # the control thread adds, the control loop answers them
        self._waiters_lock = threading.Lock()
        self.control: ControlServer | None = None
        self.runs_done = 0
        self._wake = threading.Event()
        self._threads = [threading.Thread(target=f, name=f"sim-{f.__name__}", daemon=True)
                         for f in (self._truth_loop, self._control_loop)]

    @property
    def bad_requests(self) -> int:
        return self.control.bad if self.control is not None else 0

    def start(self) -> None:
        self.control = self.rt.control_calls(self._command, name=CONTROL, deadline_s=_deadline)
        for t in self._threads:
            t.start()

    def close(self) -> None:
        self.truth_q.put(None)
        self._wake.set()
        for t in self._threads:
            t.join(timeout=1.5)
        with self._waiters_lock:
            waiters, self.waiters = self.waiters, []
        for w in waiters:  # answer every waiting script rather than leave it to time out
            w.call.answer(ControlReply(ok=False, error="simulator stopped", result=self._run_result(w.run)))

    # --- workers -----------------------------------------------------------------------------------------

    def _truth_loop(self) -> None:
        while True:
            msg = self.truth_q.get()
            if msg is None:
                return
            try:
                self.truth_pub.put(msg)
            except zenoh.ZError as exc:
                log.debug("truth put: %s", exc)

    def _control_loop(self) -> None:
        last: tuple[int, int] | None = None
        next_status = 0.0
        while not self.rt.stop.is_set():
            try:
                now = self.scene.now_ns()
                with self._waiters_lock:
                    ended = [w for w in self.waiters if w.run.aborted or now >= w.run.end_ns]
                    self.waiters = [w for w in self.waiters if w not in ended]
                for w in ended:
                    self.runs_done += 1
                    w.call.answer(ControlReply(ok=True, error="", result=self._run_result(w.run)))
                st = self.scene.status(now)
                mono = time.monotonic()
                if (st["run"], st["step"]) != last or mono >= next_status:
                    last, next_status = (st["run"], st["step"]), mono + 1.0
                    self._publish_status(st, now)
            except Exception:  # the control loop must outlive any one bad turn
                log.exception("sim control loop")
            self._wake.wait(0.02)
            self._wake.clear()

    def _publish_status(self, st: dict[str, Any], now: int) -> None:
        try:
            self.status_pub.put(SimStatus(stamp=now, scenario=st["scenario"], run=st["run"], step=st["step"],
                                          started_ns=st["started_ns"], ends_ns=st["ends_ns"],
                                          requested=st["requested"], contact=st["contact"],
                                          enabled=st["enabled"], seed=st["seed"]))
        except zenoh.ZError as exc:
            log.debug("status put: %s", exc)

    def _command(self, call: ControlCall) -> ControlReply | None:
        """The runtime's control thread: answer now, or (a waited-for scenario) leave the call to the
        control loop, which answers it when the run ends."""
        req = call.request
        assert req is not None  # decoded before any handler runs
        a = req.args
        if req.command == "status":
            return ControlReply(ok=True, error="", result=self.scene.status())
        if req.command == "list":
            return ControlReply(ok=True, error="", result={"scenarios": list(SCENARIOS)})
        if req.command == "stop":
            self.scene.stop()
            return ControlReply(ok=True, error="", result=self.scene.status())
        if req.command != "scenario":
            return ControlReply(ok=False, error=f"unknown command {req.command!r} (scenario, status, stop, list)",
                                result={})
        name = a.get("name")
        if name not in SCENARIOS:
            return ControlReply(ok=False, error=f"unknown scenario {name!r} (known: {', '.join(SCENARIOS)})", result={})
        options = a.get("options") or {}
        if not isinstance(options, dict):
            return ControlReply(ok=False, error="options must be a map", result={})
        try:
            run = self.scene.start(name, options)
        except (ValueError, TypeError) as exc:
            return ControlReply(ok=False, error=str(exc), result={})
        log.info("scenario %s (run %d, %.1f s) started", name, run.run, run.plan.duration)
        if a.get("wait", True):
            with self._waiters_lock:
                self.waiters.append(_Waiter(call, run))
            self._wake.set()
            return None
        return ControlReply(ok=True, error="", result=self._run_result(run))

    def _run_result(self, run: Run) -> dict[str, Any]:
        return {"scenario": run.name, "run": run.run, "started_ns": run.start_ns, "ended_ns": run.end_ns,
                "duration_s": (run.end_ns - run.start_ns) / 1e9, "aborted": run.aborted,
                "completed": not run.aborted and self.scene.now_ns() >= run.end_ns, "seed": self.scene.model.seed}


def run(cfg: SessionConfig, name: str = "simulator", stop: threading.Event | None = None) -> None:
    stop = stop or threading.Event()
    sim = cfg.section("simulator") or {}
    truth_q: queue.SimpleQueue[SimTruth | None] = queue.SimpleQueue()
    scene = build_scene(cfg, truth_sink=truth_q.put if sim.get("truth", True) else None)
    boxes = build_boxes(cfg, scene)
    robot_ctl = None
    robot = cfg.robot
    if robot is not None and robot["adapter"] == "udp":
        host, port = parse_host_port(robot["address"])
        robot_ctl = SimRobotController(scene, host=host, port=port, rate_hz=sim.get("robot_rate_hz", 200.0))
    started: list = []
    rig: RigService | None = None
    try:
        for box in boxes:
            started.append(box.start())
            log.info("box %s: RDT udp %s:%d, http %s", box.sensor, box.host, box.port, box.http_port)
        if robot_ctl is not None:
            started.append(robot_ctl.start())
            log.info("robot controller: udp %s:%d at %.0f Hz", robot_ctl.host, robot_ctl.port, robot_ctl.rate_hz)
        with ServiceRuntime(cfg, "simulator", name, stop) as rt:
            if isinstance(scene, RigScene):
                drill_rate = cfg.sensors["drill"].rate_hz if "drill" in cfg.sensors else 100.0
                rig = RigService(rt, scene, truth_q, drill_rate)
                rig.start()
                log.info("rig scene: scenario %s, seed %d", sim.get("scenario", "idle"), scene.model.seed)

            def health() -> HealthSnapshot:
                counters: dict[str, int] = {}
                for b in boxes:
                    c = b.counters
                    counters |= {f"{b.sensor}_sent": c.sent, f"{b.sensor}_dropped": c.dropped,
                                 f"{b.sensor}_junk": c.junk}
                if robot_ctl is not None:
                    counters |= {"robot_sent": robot_ctl.sent, "robot_feedback": robot_ctl.feedback,
                                 "robot_feedback_malformed": robot_ctl.feedback_malformed,
                                 "robot_holds": robot_ctl.holds}
                if rig is not None:
                    counters |= {"truth": rig.truth_pub.count, "runs_done": rig.runs_done,
                                 "bad_requests": rig.bad_requests}
                return HealthSnapshot(state="ok", counters=counters)

            rt.start_health(health)
            try:
                stop.wait()
            finally:
                if rig is not None:
                    rig.close()
    finally:
        for part in reversed(started):
            part.close()
