"""The `udp` robot adapter against the simulated robot controller (real UDP, real Zenoh, in-process)."""

from __future__ import annotations

import contextlib
import socket
import time
from collections.abc import Iterator

import numpy as np

from fsd_common import robot_udp
from fsd_common.config import parse_host_port
from fsd_common.keys import Keys
from fsd_common.messages import JointState
from fsd_common.zsession import open_session
from services import robot_bridge
from services.simulator.boxes import SimRobotController
from services.simulator.scene import ConstantScene
from tests.helpers import RobotWatch, ServiceThread, wait_until

POSE = {"x": 0.01, "y": -0.02, "z": 0.3, "roll": 0.25, "tilt": -0.4}


@contextlib.contextmanager
def _scripted_controller(host: str, port: int) -> Iterator[tuple[socket.socket, tuple[str, int]]]:
    """A controller socket on the session's robot address, once the bridge has asked it to start."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as ctl:
        ctl.bind((host, port))
        ctl.settimeout(10.0)
        data, client = ctl.recvfrom(64)
        assert robot_udp.decode_request(data) == robot_udp.CMD_START
        yield ctl, client



def test_udp_adapter_publishes_the_controller_state(make_session, router):
    cfg = make_session(robot=True)
    router(cfg)
    host, port = parse_host_port(cfg.robot["address"])
    scene = ConstantScene(pose=POSE)
    with SimRobotController(scene, host=host, port=port, rate_hz=200), open_session(cfg) as s:
        w = RobotWatch(s, Keys(cfg.session))
        bridge = ServiceThread(robot_bridge.run, cfg, "robot-bridge").start()
        try:
            wait_until(lambda: w.count() >= 50, what="50 robot states")
            js = w.js[-1]
            assert list(js.name) == list(robot_udp.JOINT_NAMES)
            assert list(js.position) == [POSE[n] for n in robot_udp.JOINT_NAMES]
            assert list(js.velocity) == [0.0] * 5 and js.enabled is True
            seqs = [j.seq for j in w.js]
            assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
            scene.enabled = False
            wait_until(lambda: w.js[-1].enabled is False, what="enabled False")
            wait_until(lambda: (h := w.last_health()) is not None and h.state == "ok", what="health ok")
        finally:
            bridge.stop()


def test_udp_adapter_counts_junk_and_recovers_after_a_controller_restart(make_session, router):
    cfg = make_session(robot=True, rates={"robot": 100})
    router(cfg)
    host, port = parse_host_port(cfg.robot["address"])
    scene = ConstantScene(pose=POSE)
    with open_session(cfg) as s:
        w = RobotWatch(s, Keys(cfg.session))
        bridge = ServiceThread(robot_bridge.run, cfg, "robot-bridge").start()
        try:
            # a controller that answers the start request with junk and one good state
            with _scripted_controller(host, port) as (ctl, client):
                good = robot_udp.encode_state(robot_udp.RobotState(1, 0, True, (0.0,) * 5, (0.0,) * 5))
                for junk in (b"", b"FSDJ", b"hello robot", good[:-1], good.replace(b"FSDJ", b"XXXX"),
                             robot_udp.encode_state(robot_udp.RobotState(2, 0, True, (float("nan"),) * 5, (0.0,) * 5)),
                             # well-formed, but not the five joints x, y, z, roll, tilt
                             robot_udp.encode_state(robot_udp.RobotState(3, 0, True, (0.1,) * 3, (0.0,) * 3)),
                             robot_udp.encode_state(robot_udp.RobotState(4, 0, True, (0.1,) * 7, (0.0,) * 7))):
                    ctl.sendto(junk, client)
                ctl.sendto(good, client)
                wait_until(lambda: w.count() >= 1, what="the good state after the junk")
                wait_until(lambda: (h := w.last_health()) is not None and h.counters["malformed"] >= 7,
                           what="malformed counted")
                # (the empty datagram may or may not be delivered as a zero-length read)
                assert [list(j.position) for j in w.js] == [[0.0] * 5], "only the good state is published"
            # the controller is gone for > 1 s (an outage), then a real one comes up on the same port
            wait_until(lambda: (h := w.last_health()) is not None and h.state == "error"
                       and h.counters["reconnects"] >= 1, timeout=8, what="stale health and an outage counted")
            with SimRobotController(scene, host=host, port=port, rate_hz=100):
                n = w.count()
                wait_until(lambda: w.count() >= n + 30, timeout=10, what="states after the controller restart")
                wait_until(lambda: (h := w.last_health()) is not None and h.state != "error", timeout=8,
                           what="recovered health")
                assert list(w.js[-1].position) == [POSE[j] for j in robot_udp.JOINT_NAMES]
        finally:
            bridge.stop()


def test_a_controller_whose_stamp_is_zero_or_frozen_is_stamped_on_receipt(make_session, router):
    """A controller that never fills its stamp (0), or whose clock stops, is no clock: pinned, its
    states would share one time for up to 0.5 s (then jump), and poses would pair with the wrong
    drill samples. Such states take their receive time, counted as `unstamped`."""
    cfg = make_session(robot=True, rates={"robot": 100})
    router(cfg)
    host, port = parse_host_port(cfg.robot["address"])
    with open_session(cfg) as s:
        w = RobotWatch(s, Keys(cfg.session))
        bridge = ServiceThread(robot_bridge.run, cfg, "robot-bridge").start()
        try:
            with _scripted_controller(host, port) as (ctl, client):
                for seq in range(1, 61):  # 20 unstamped, 20 frozen at 123 s, then 20 on a running clock
                    stamp = 0 if seq <= 20 else 123 * 10**9 if seq <= 40 else (123 * 10**9 + seq * 10**7)
                    ctl.sendto(robot_udp.encode_state(robot_udp.RobotState(seq, stamp, True, (0.0,) * 5, (0.0,) * 5)),
                               client)
                    time.sleep(0.01)
                wait_until(lambda: w.count() >= 60, what="60 states")
                h = wait_until(lambda: (x := w.last_health()) is not None and x.counters["samples"] >= 60 and x,
                               what="health after 60 states")
        finally:
            bridge.stop()
    stamps = [j.stamp for j in w.js[:60]]
    assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False)), "states share a time"
    gaps_ms = [(b - a) / 1e6 for a, b in zip(stamps, stamps[1:], strict=False)]
    assert max(gaps_ms[:38]) < 100, gaps_ms[:38]  # receive times, 10 ms apart as sent
    assert h.counters["unstamped"] == 39  # 0 x 20, then the frozen 123 s after its first time


def test_a_burst_after_a_controller_stall_keeps_the_controllers_spacing(make_session, router):
    """A controller (any implementation of the protocol) samples every 5 ms on its own clock; the
    host reads 20 of its states late, in one burst. measured_js must keep the controller's spacing
    on the host clock: stamped on receipt, the burst's states would share one time and every drill
    sample in the gap would pair with the wrong pose."""
    import time

    cfg = make_session(robot=True)
    router(cfg)
    host, port = parse_host_port(cfg.robot["address"])
    skew = -3_600_000_000_000  # the controller's clock is an hour behind the host's
    with open_session(cfg) as s:
        w = RobotWatch(s, Keys(cfg.session))
        bridge = ServiceThread(robot_bridge.run, cfg, "robot-bridge").start()
        try:
            with _scripted_controller(host, port) as (ctl, client):
                period = 5_000_000
                t0 = time.time_ns()
                sent = []
                held = []
                for k in range(120):
                    due = t0 + k * period
                    st = robot_udp.RobotState(k + 1, due + skew, True, (0.0, 0.0, 0.0, 0.001 * k, 0.0), (0.0,) * 5)
                    sent.append(due)
                    if 40 <= k < 60:  # sampled on time, but held back and sent with state 60
                        held.append(st)
                        continue
                    time.sleep(max(0.0, (due - time.time_ns()) / 1e9))
                    for h in [*held, st]:
                        ctl.sendto(robot_udp.encode_state(h), client)
                    held = []
                wait_until(lambda: w.count() >= 120, what="120 robot states")
        finally:
            bridge.stop()
    js = sorted(w.js[:120], key=lambda j: j.position[3])
    stamps = [j.stamp for j in js]
    gaps = [b - a for a, b in zip(stamps, stamps[1:], strict=False)]
    # every step is the controller's 5 ms (the pin may tighten by a few hundred µs once, early on)
    assert all(period - 1_000_000 <= g <= period + 1_000_000 for g in gaps[30:]), [(i, g) for i, g in enumerate(gaps) if abs(g - period) > 1_000_000]
    # and on the host clock: within a few ms of when the controller sampled (its clock is an hour off)
    assert all(abs(st - due) < 5_000_000 for st, due in zip(stamps[30:], sent[30:], strict=True))


class _RampScene:
    """A scene whose roll is its clock: each state says when it was sampled."""

    def now_ns(self) -> int:
        import time

        return time.time_ns()

    def robot_state(self, t_ns: int) -> tuple[bool, tuple[float, ...], tuple[float, ...]]:
        return True, (0.0, 0.0, 0.0, (t_ns % 10**12) * 1e-9, 0.0), (0.0,) * 5


def test_the_simulated_controller_samples_on_its_period_on_a_loaded_host():
    """A controller samples on its own clock, every period. The simulated one used to read the scene
    clock at each wake-up of its loop: on a loaded 2-core host the states' spacing varied by
    ±2.5 ms (the acceleration estimates, which take the period as the spacing, grew noisier and the
    demo's approach with them). Two CPU hogs here; every spacing is the period, every state is the
    scene's at its stamp, and the stamps keep to the scene clock."""
    import subprocess
    import sys
    import time

    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        with SimRobotController(_RampScene(), host="127.0.0.1", port=0, rate_hz=200) as ctl, \
                socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.settimeout(2.0)
            sock.connect(("127.0.0.1", ctl.port))
            sock.send(robot_udp.encode_request(robot_udp.CMD_START))
            states = []
            t_end = time.monotonic() + 2.0
            while time.monotonic() < t_end:
                states.append(robot_udp.decode_state(sock.recv(2048)))
            received_last = time.time_ns()
            sock.send(robot_udp.encode_request(robot_udp.CMD_STOP))
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    assert len(states) > 300
    stamps = [st.stamp for st in states]
    gaps = [b - a for a, b in zip(stamps, stamps[1:], strict=False)]
    assert all(abs(g - 5_000_000) <= 1000 for g in gaps), sorted(gaps)[:3] + sorted(gaps)[-3:]
    assert all(abs(st.position[3] - (st.stamp % 10**12) * 1e-9) < 1e-9 for st in states)
    assert 0 <= received_last - stamps[-1] < 300_000_000  # on the scene's clock, not drifting off it


class _StallingScene(_RampScene):
    """The ramp, through a link that stalls 80 ms every 400 ms (RigParams.stall_end's rule)."""

    def __init__(self) -> None:
        from services.simulator.physics import RigParams

        self.params = RigParams(pose_stall_every_s=0.4, pose_stall_s=0.08)

    def stall_end(self, t_ns: int) -> int | None:
        return self.params.stall_end(t_ns, 7)


def test_a_stalled_robot_link_holds_states_then_delivers_them_all_in_order():
    """issue 28's rig: a robot link that stalls 60-120 ms every few seconds. The simulated controller
    holds what it samples during a stall and sends it when the stall ends: no state is lost, the
    stamps keep the period, and the arrival gaps show the stalls."""
    import time

    scene = _StallingScene()
    with SimRobotController(scene, host="127.0.0.1", port=0, rate_hz=200) as ctl, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.settimeout(2.0)
        sock.connect(("127.0.0.1", ctl.port))
        sock.send(robot_udp.encode_request(robot_udp.CMD_START))
        got: list[tuple[int, robot_udp.RobotState]] = []
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            data = sock.recv(2048)
            got.append((time.monotonic_ns(), robot_udp.decode_state(data)))
        sock.send(robot_udp.encode_request(robot_udp.CMD_STOP))
        stalled = ctl.stalled
    seqs = [st.seq for _, st in got]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # nothing lost or reordered
    stamps = [st.stamp for _, st in got]
    assert all(b - a == 5_000_000 for a, b in zip(stamps, stamps[1:], strict=False))
    held = [st for _, st in got if scene.stall_end(st.stamp) is not None]
    assert stalled >= len(held) > 0
    arrivals = [t for t, _ in got]
    gaps = sorted(b - a for a, b in zip(arrivals, arrivals[1:], strict=False))
    assert gaps[-1] > 35_000_000  # at least one stall of >= 40 ms seen as silence (50-100 % of 80 ms)


def test_a_recorded_trial_with_link_stalls_keeps_the_states_in_order_and_dated_by_the_controller(make_session):
    """`fsd sim record` with stalls: the held states arrive late, together and in order (one link),
    dated as the controller dated them; without stalls, arrival follows within a millisecond."""
    from services.simulator.record import simulate

    def robot(physics: str) -> list[tuple[int, JointState]]:
        cfg = make_session(f"simulator:\n  seed: 3\n  profile: realistic\n  physics: {physics}\n",
                           sensors=("drill",), robot=True)
        msgs, _ = simulate(cfg, "egg-point", options={"points": 1}, start_ns=1_800_000_000_000_000_000)
        return [(t, m) for t, topic, m in msgs if topic == "/robot/measured_js"]

    plain = robot("{}")
    stalled = robot("{pose_stall_every_s: 1.0, pose_stall_s: 0.1}")
    for got in (plain, stalled):
        assert [m.seq for _, m in got] == list(range(1, len(got) + 1))  # the file's order is the link's
        assert all(b.stamp > a.stamp for (_, a), (_, b) in zip(got, got[1:], strict=False))
    assert [m.stamp for _, m in plain] == [m.stamp for _, m in stalled]  # the same dates
    late = np.array([t - m.stamp for t, m in stalled])
    assert np.percentile(late, 50) < 1_000_000 and late.max() > 45_000_000
    assert max(t - m.stamp for t, m in plain) < 2_000_000
