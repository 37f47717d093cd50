"""The rig simulator as a service: truth joined to the drill stream, scenario control over Zenoh that
replies when the scenario ends, status; the rig boxes at 7000 Hz; the robot controller."""

from __future__ import annotations

import socket
import threading
import time
from typing import Any

import numpy as np
import pytest

from fsd_common import netft, robot_udp
from fsd_common.cli import main
from fsd_common.control import call
from fsd_common.errors import ControlError
from fsd_common.keys import Keys
from fsd_common.messages import SimTruth, WrenchSample
from fsd_common.zsession import open_session
from services import netft_bridge, simulator
from services.simulator.boxes import SimNetFTBox, SimRobotController
from services.simulator.messages import SimStatus
from services.simulator.physics import RigModel
from services.simulator.scene import ConstantScene, RigScene
from tests.helpers import ServiceThread, wait_until

EXTRA = """
simulator:
  seed: 3
  scenario: idle
  boxes:
    drill: {torque_unit: Nmm}
  scenarios:
    egg-point: {points: 1, speed: 2}
"""


class Capture:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.truth: list[SimTruth] = []
        self.drill: list[WrenchSample] = []
        self.status: list[SimStatus] = []

    def subscribe(self, s: Any, keys: Keys) -> None:
        for key, cls, dest in ((keys.sim_truth, SimTruth, self.truth), (keys.measured_cf("drill"), WrenchSample, self.drill),
                               (keys.status("sim"), SimStatus, self.status)):
            def on(sample: Any, cls: Any = cls, dest: list = dest) -> None:
                msg = cls.decode(sample.payload.to_bytes())
                with self.lock:
                    dest.append(msg)
            s.declare_subscriber(key, on)


@pytest.fixture
def sim_session(make_session, router):
    cfg = make_session(EXTRA, sensors=("drill", "wrist", "phantom"), robot=True)
    router(cfg)
    sim = ServiceThread(simulator.run, cfg, "simulator").start()
    bridge = ServiceThread(netft_bridge.run, cfg, "drill").start()
    try:
        with open_session(cfg) as s:
            cap = Capture()
            cap.subscribe(s, Keys(cfg.session))
            wait_until(lambda: len(cap.truth) > 5 and len(cap.drill) > 5, timeout=10, what="truth and drill samples")
            yield cfg, s, cap
    finally:
        bridge.stop()
        sim.stop()


def test_scenario_replies_when_it_ends_and_truth_joins_the_drill_stream(sim_session):
    cfg, s, cap = sim_session
    keys = Keys(cfg.session)
    t0 = time.monotonic()
    result = call(s, keys, "sim", "scenario", {"name": "egg-point"}, timeout_s=20)
    elapsed = time.monotonic() - t0
    assert result["scenario"] == "egg-point" and result["completed"] and not result["aborted"]
    assert elapsed >= 0.9 * result["duration_s"] > 1.0
    wait_until(lambda: any(m.scenario == "idle" and m.stamp > result["ended_ns"] for m in cap.truth), what="idle again")
    with cap.lock:
        truth, drill, status = list(cap.truth), list(cap.drill), list(cap.status)
    run = [m for m in truth if m.scenario == "egg-point"]
    assert run and any(m.contact for m in run)
    assert any(m.scenario == "egg-point" for m in status)
    # the oracle: drill reading - bias - tool weight - leakage - tip wrench = transducer noise only
    model = simulator.build_model(cfg)
    by_seq = {m.rdt_seq: m for m in drill}
    joined = [(by_seq[t.rdt_seq], t) for t in truth if t.rdt_seq in by_seq]
    assert len(joined) > 0.8 * len(truth)
    w = np.array([[*d.force, *d.torque] for d, _ in joined])
    est = np.array([np.array(t.tool_weight) + np.array(t.leakage) + model.tip_wrench(np.array(t.tip_force))[0]
                    for _, t in joined]) + np.array(model.params.drill.bias)
    err = w - est
    assert np.abs(err[:, :3]).max() < 0.04 and np.abs(err[:, 3:]).max() < 0.6e-3
    contact = np.array([t.contact for _, t in joined])
    assert np.abs(w[contact, 2] - w[~contact, 2].mean()).max() > 0.03  # the tip load is visible


def test_no_wait_stop_and_refusals(sim_session):
    cfg, s, cap = sim_session
    keys = Keys(cfg.session)
    got: dict[str, Any] = {}

    def waiting() -> None:
        got["result"] = call(s, keys, "sim", "scenario", {"name": "tool-weight-sweep"}, timeout_s=20)

    th = threading.Thread(target=waiting)
    th.start()
    wait_until(lambda: call(s, keys, "sim", "status", timeout_s=5)["scenario"] == "tool-weight-sweep",
               what="sweep running")
    st = call(s, keys, "sim", "stop", timeout_s=5)
    th.join(10)
    assert got["result"]["aborted"] and not got["result"]["completed"]
    assert st["scenario"] == "idle"
    quick = call(s, keys, "sim", "scenario", {"name": "hand-force", "wait": False, "options": {"trials": 1}},
                 timeout_s=5)
    assert quick["scenario"] == "hand-force" and 5 < quick["duration_s"] < 30
    with pytest.raises(ControlError, match="unknown scenario"):
        call(s, keys, "sim", "scenario", {"name": "bogus"}, timeout_s=5)
    with pytest.raises(ControlError, match="unknown command"):
        call(s, keys, "sim", "explode", timeout_s=5)
    assert "egg-path" in call(s, keys, "sim", "list", timeout_s=5)["scenarios"]
    # the CLI waits for the end too
    t0 = time.monotonic()
    assert main(["sim", "scenario", "egg-path", "--set", "path_s=0.5", "--speed", "4", "-c", cfg.path]) == 0
    assert time.monotonic() - t0 > 0.6


def test_rig_box_streams_7000_records_a_second_with_consecutive_sequence():
    scene = RigScene(RigModel(seed=1), scenario="phantom")
    with SimNetFTBox("drill", scene, rate_hz=7000, http_port=None, spec=scene.model.params.drill) as box, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        sock.settimeout(5.0)
        sock.sendto(netft.encode_request(netft.CMD_START_REALTIME), ("127.0.0.1", box.port))
        recs: list[netft.RdtRecord] = []
        first = None
        while True:
            recs += netft.decode_records(sock.recv(2048))
            now = time.monotonic()
            first = first or now
            if now - first >= 1.0:
                break
        sock.sendto(netft.encode_request(netft.CMD_STOP), ("127.0.0.1", box.port))
    seqs = [r.rdt_sequence for r in recs]
    assert seqs == list(range(1, len(seqs) + 1))
    # one record per 7 kHz tick of the box's clock, none lost. The wall-clock count has slack for a
    # loaded shared 2-core machine (a box starved of CPU sends in catch-up bursts, and skips ahead
    # like wall time after a stall of more than 0.2 s); unloaded it is ~7000.
    ft = np.array([r.ft_sequence for r in recs])
    assert np.median(np.diff(ft)) == 1
    assert len(recs) > 0.4 * 7000, len(recs)
    assert len(recs) > 0.5 * (ft[-1] - ft[0])


def test_the_box_counter_never_steps_back_when_its_thread_is_preempted():
    """The box dates a record from two clocks read one after the other. A thread preempted between
    them (tens of ms on a loaded host) must still give a counter that only goes forward, as every
    Net F/T box's does: one step back and the recorder's acquisition times fall back to receive
    stamps. The preemption is made explicit: every 40th read of the scene's clock comes 15 ms late."""
    reads = [0]

    def late_clock() -> int:
        reads[0] += 1
        if reads[0] % 40 == 0:
            time.sleep(0.015)
        return time.time_ns()

    scene = ConstantScene(clock=late_clock)
    with SimNetFTBox("drill", scene, rate_hz=500, http_port=None) as box, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.settimeout(5.0)
        sock.sendto(netft.encode_request(netft.CMD_START_REALTIME), ("127.0.0.1", box.port))
        recs: list[netft.RdtRecord] = []
        while len(recs) < 300:
            recs += netft.decode_records(sock.recv(2048))
        sock.sendto(netft.encode_request(netft.CMD_STOP), ("127.0.0.1", box.port))
    ft = np.array([r.ft_sequence for r in recs])
    assert (np.diff(ft) > 0).all(), np.flatnonzero(np.diff(ft) <= 0)[:5]
    assert np.median(np.diff(ft)) == 14  # 7000 / 500 ticks a record


def test_robot_controller_streams_the_scene_pose():
    t = [10_000_000_000]
    scene = RigScene(RigModel(seed=1), scenario="tool-weight-sweep", clock=lambda: t[0])
    with SimRobotController(scene, rate_hz=200) as ctl, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.settimeout(1.0)
        sock.sendto(robot_udp.encode_request(robot_udp.CMD_START), ("127.0.0.1", ctl.port))
        st = robot_udp.decode_state(sock.recv(2048))
    enabled, pos, vel = scene.robot_state(t[0])
    assert st.enabled == enabled and st.position == pytest.approx(pos) and st.stamp == t[0]
    assert len(st.position) == len(robot_udp.JOINT_NAMES)


class _StallingScene:
    """A scene whose robot state takes 60 ms once (a stalled controller) and otherwise reports the
    instant it is asked for: the state's time is its position."""

    def __init__(self) -> None:
        self.calls = 0

    def now_ns(self) -> int:
        return time.time_ns()

    def robot_state(self, t_ns: int) -> tuple[bool, tuple[float, ...], tuple[float, ...]]:
        self.calls += 1
        if self.calls == 5:
            time.sleep(0.06)
        return True, (t_ns * 1e-9, 0.0, 0.0, 0.0, 0.0), (0.0,) * 5


def test_a_stalled_robot_controller_catches_up_with_the_states_it_missed():
    """After a stall the controller sends the states of the instants they were due (a controller
    samples on its own clock), not several copies of the present: those differentiate into a huge
    acceleration and a false inertial force of newtons downstream."""
    scene = _StallingScene()
    with SimRobotController(scene, rate_hz=200) as ctl, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.settimeout(1.0)
        sock.sendto(robot_udp.encode_request(robot_udp.CMD_START), ("127.0.0.1", ctl.port))
        states = [robot_udp.decode_state(sock.recv(2048)) for _ in range(30)]
    t = np.array([st.position[0] for st in states])
    steps = np.diff(t) * 1e3  # ms between the instants the states describe
    assert np.all(steps > 2.0), steps  # never two states of (nearly) the same instant
    assert np.median(steps) == pytest.approx(5.0, abs=0.5)
