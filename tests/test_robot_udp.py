"""The `udp` robot adapter against the simulated robot controller (real UDP, real Zenoh, in-process)."""

from __future__ import annotations

import socket

from fsd_common import robot_udp
from fsd_common.config import parse_host_port
from fsd_common.keys import Keys
from fsd_common.zsession import open_session
from services import robot_bridge
from services.simulator.boxes import SimRobotController
from services.simulator.scene import ConstantScene
from tests.helpers import RobotWatch, ServiceThread, wait_until

POSE = {"x": 0.01, "y": -0.02, "z": 0.3, "roll": 0.25, "tilt": -0.4}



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
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as ctl:
                ctl.bind((host, port))
                ctl.settimeout(10.0)
                data, client = ctl.recvfrom(64)
                assert robot_udp.decode_request(data) == robot_udp.CMD_START
                good = robot_udp.encode_state(robot_udp.RobotState(1, 0, True, (0.0,) * 5, (0.0,) * 5))
                for junk in (b"", b"FSDJ", b"hello robot", good[:-1], good.replace(b"FSDJ", b"XXXX"),
                             robot_udp.encode_state(robot_udp.RobotState(2, 0, True, (float("nan"),) * 5, (0.0,) * 5))):
                    ctl.sendto(junk, client)
                ctl.sendto(good, client)
                wait_until(lambda: w.count() >= 1, what="the good state after the junk")
                wait_until(lambda: (h := w.last_health()) is not None and h.counters["malformed"] >= 5,
                           what="malformed counted")
                # (the empty datagram may or may not be delivered as a zero-length read)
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
