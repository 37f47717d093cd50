"""The rosbridge adapter's message conversion, in-process (no roslibpy, no reactor: only `run()` needs them).

Property tests: any (roll, tilt) encoded as the quaternion of Rx(roll) @ Ry(tilt) — either sign, any
norm — comes back out of the adapter unchanged; positions are scaled; bad messages are counted.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from fsd_common import kinematics
from services.robot_bridge import RobotCounters
from services.robot_bridge.rosbridge import Adapter

ROBOT = {"host": "127.0.0.1", "port": 9090, "namespace": "/REMS/Research", "measured_cp": "measured_cp",
         "measured_js": "measured_js", "operating_state": "operating_state", "position_scale": 0.001,
         "stale_after_s": 0.5}


class Sink:
    def __init__(self) -> None:
        self.counters = RobotCounters()
        self.states: list[tuple[Any, ...]] = []

    def __call__(self, names: tuple[str, ...], position: tuple[float, ...], velocity: tuple[float, ...],
                 enabled: bool, stamp: int | None = None) -> None:
        self.states.append((names, position, velocity, enabled, stamp))


def adapter(**over: Any) -> tuple[Adapter, Sink]:
    sink = Sink()
    return Adapter(ROBOT | over, sink, threading.Event()), sink


def pose_msg(pos: tuple[float, float, float], q: tuple[float, float, float, float]) -> dict[str, Any]:
    return {"header": {"seq": 1, "stamp": {"secs": 0, "nsecs": 0}, "frame_id": "base"},
            "pose": {"position": dict(zip("xyz", pos, strict=True)), "orientation": dict(zip("xyzw", q, strict=True))}}


def quat(roll: float, tilt: float) -> tuple[float, float, float, float]:
    sr, cr, st_, ct = math.sin(roll / 2), math.cos(roll / 2), math.sin(tilt / 2), math.cos(tilt / 2)
    return (sr * ct, cr * st_, sr * st_, cr * ct)


def angle_close(a: float, b: float, tol: float = 1e-9) -> bool:
    return abs(math.remainder(a - b, math.tau)) <= tol


@settings(max_examples=300, deadline=None)
@given(roll=st.floats(-math.pi, math.pi), tilt=st.floats(-1.55, 1.55), sign=st.sampled_from([1.0, -1.0]),
       norm=st.floats(0.01, 100.0), pos=st.tuples(*[st.floats(-500.0, 500.0)] * 3))
def test_roll_tilt_round_trip_through_the_quaternion(roll, tilt, sign, norm, pos):
    a, sink = adapter()
    q = tuple(sign * norm * c for c in quat(roll, tilt))
    a.streams["measured_cp"].queue.append((123, pose_msg(pos, q)))
    a._drain()
    (names, position, velocity, enabled, stamp), = sink.states
    assert names == ("x", "y", "z", "roll", "tilt") and velocity == () and stamp == 123
    assert all(abs(p - 0.001 * v) <= 1e-12 for p, v in zip(position[:3], pos, strict=True))
    assert angle_close(position[3], roll, 1e-7) and abs(position[4] - tilt) <= 1e-7
    # the derived angles rebuild the same rotation (also checks the convention end to end)
    R = kinematics.quat_to_matrix(*q)
    assert np.allclose(kinematics.rotation(position[3], position[4]), R, atol=1e-9)
    assert enabled is False  # no operating_state message yet
    assert sink.counters.malformed == 0 and sink.counters.extra["off_convention"] == 0


def test_known_values_signs_and_transform_stamped():
    a, sink = adapter(position_scale=0.001)
    # +0.5 rad roll: the tool's y axis turns toward +z
    msg = {"header": {}, "child_frame_id": "tool",
           "transform": {"translation": {"x": 10.0, "y": 20.0, "z": -30.0}, "rotation": dict(zip("xyzw", quat(0.5, 0.0),
                                                                                                strict=True))}}
    a.streams["measured_cp"].queue.append((1, msg))
    a.streams["operating_state"].queue.append((1, {"header": {}, "state": "ENABLED", "is_homed": True, "is_busy": False}))
    a._drain()
    _, position, _, enabled, _ = sink.states[-1]
    assert np.allclose(position, (0.01, 0.02, -0.03, 0.5, 0.0), atol=1e-12)
    R = kinematics.rotation(position[3], position[4])
    assert R[2, 1] > 0  # y axis has a +z component
    assert enabled is True
    # +0.3 rad tilt: the tool's z axis turns toward +x
    a.streams["measured_cp"].queue.append((2, pose_msg((0, 0, 0), quat(0.0, 0.3))))
    a._drain()
    assert np.allclose(sink.states[-1][1], (0, 0, 0, 0.0, 0.3), atol=1e-12)
    assert kinematics.rotation(0.0, 0.3)[0, 2] > 0


def test_joint_state_roll_tilt_wins_and_yaw_is_flagged():
    a, sink = adapter()
    t0 = time.time_ns()  # arrival times are host time: a joint state's freshness is judged by them
    a.streams["measured_js"].queue.append((t0, {"header": {}, "name": ["roll", "tilt"], "position": [0.1, 0.2],
                                                "velocity": [], "effort": []}))
    a.streams["measured_cp"].queue.append((t0 + 1, pose_msg((1, 2, 3), quat(0.7, 0.7))))
    a._drain()
    assert np.allclose(sink.states[-1][1], (0.001, 0.002, 0.003, 0.1, 0.2))
    # a pose with yaw (rotation about z) is not of the form Rx @ Ry: counted
    yaw = (0.0, 0.0, math.sin(0.2), math.cos(0.2))
    a.streams["measured_cp"].queue.append((t0 + 2, pose_msg((0, 0, 0), yaw)))
    a._drain()
    assert sink.counters.extra["off_convention"] == 1
    # joint state without roll/tilt names: counted, pose used
    a._js.clear()
    a.streams["measured_js"].queue.append((t0 + 3, {"header": {}, "name": ["j1", "j2"], "position": [1.0, 2.0]}))
    a.streams["measured_cp"].queue.append((t0 + 4, pose_msg((0, 0, 0), quat(0.4, -0.2))))
    a._drain()
    assert sink.counters.extra["js_without_roll_tilt"] == 1
    assert np.allclose(sink.states[-1][1], (0, 0, 0, 0.4, -0.2))


def test_a_stale_joint_state_gives_way_to_the_pose_orientation():
    a, sink = adapter()
    old = time.time_ns() - int(2 * a.stale_after_s * 1e9)  # arrived two staleness windows ago
    a.streams["measured_js"].queue.append((old, {"header": {}, "name": ["roll", "tilt"], "position": [0.1, 0.2]}))
    a.streams["measured_cp"].queue.append((time.time_ns(), pose_msg((0, 0, 0), quat(0.4, -0.2))))
    a._drain()
    assert np.allclose(sink.states[-1][1], (0, 0, 0, 0.4, -0.2))


def test_poses_pair_with_the_joint_state_nearest_their_header_stamp():
    a, sink = adapter()
    now = time.time_ns()
    stamp = 1_700_000_000 * 10**9

    def header(ns: int) -> dict[str, Any]:
        return {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}}

    # three joint states 10 ms apart, all arrived in one burst; poses stamped near each of them
    for k in range(3):
        a.streams["measured_js"].queue.append((now, {"header": header(stamp + k * 10**7), "name": ["roll", "tilt"],
                                                     "position": [0.1 * k, -0.1 * k]}))
    for k in (2, 0, 1):
        msg = pose_msg((0, 0, 0), quat(0.7, 0.7))
        msg["header"] = header(stamp + k * 10**7 + 3 * 10**6)  # 3 ms after joint state k, 7 ms before k + 1
        a.streams["measured_cp"].queue.append((now, msg))
    a._drain()
    got = [tuple(round(v, 9) for v in s[1][3:]) for s in sink.states]
    assert got == [(0.2, -0.2), (0.0, 0.0), (0.1, -0.1)]


def test_malformed_messages_are_counted():
    a, sink = adapter()
    q = a.streams["measured_cp"].queue
    for bad in ("junk", None, 3, [1, 2], {"pose": {}}, pose_msg((math.nan, 0, 0), (0, 0, 0, 1)),
                pose_msg((0, 0, 0), (0, 0, 0, 0)), pose_msg((True, 0, 0), (0, 0, 0, 1)),
                {"pose": {"position": {"x": 0, "y": 0, "z": 0}, "orientation": {"x": None, "y": 0, "z": 0, "w": 1}}}):
        q.append((1, bad))
    a.streams["operating_state"].queue.append((1, {"state": None}))
    a.streams["measured_js"].queue.append((1, {"name": ["roll", "tilt"], "position": [0.1]}))
    a._drain()
    assert sink.states == []
    assert sink.counters.malformed == 11
    assert sink.counters.last_error.startswith("malformed /REMS/Research/")


def test_operating_state_disabled_and_no_state_topic():
    a, sink = adapter()
    a.streams["operating_state"].queue.append((1, {"state": "DISABLED"}))
    a.streams["measured_cp"].queue.append((1, pose_msg((0, 0, 0), (0, 0, 0, 1))))
    a._drain()
    assert sink.states[-1][3] is False
    b, sink_b = adapter(operating_state="", measured_js="")
    assert set(b.streams) == {"measured_cp"}
    b.streams["measured_cp"].queue.append((1, pose_msg((0, 0, 0), (0, 0, 0, 1))))
    b._drain()
    assert sink_b.states[-1][3] is True  # no state topic configured: enabled
    c, _ = adapter(measured_cp="/other/ns/pose")
    assert c.streams["measured_cp"].name == "/other/ns/pose"


@settings(max_examples=300, deadline=None)
@given(roll=st.floats(-3.0, 3.0), tilt=st.floats(-1.5, 1.5), exp=st.integers(-300, 300), sign=st.sampled_from([1, -1]))
def test_a_quaternion_of_any_finite_scale_gives_its_rotation(roll, tilt, exp, sign):
    """Poses come from another program: a quaternion scaled by 1e160 or 1e-200 (no normalisation on
    the robot side) is still that rotation, not the identity its overflowed norm gave."""
    q = quat(roll, tilt)
    R = kinematics.quat_to_matrix(*(sign * c * 10.0**exp for c in q))
    assert np.allclose(R, kinematics.rotation(roll, tilt), atol=1e-9)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)
