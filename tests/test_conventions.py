"""Every place that composes roll and tilt takes the session's convention (issue 28, item 4).

Each is checked against a reference composed here from the two axis rotations, for both
`roll-tilt` (R = Rx(roll) Ry(tilt)) and `tilt-roll` (R = Ry(tilt) Rx(roll)), at poses where the two
differ. Places that compose roll and tilt without taking a convention are listed at the end as
strict expected failures, naming the file: when one learns the convention its test passes and
the strict mark fails, so the list cannot go stale.
"""

from __future__ import annotations

import inspect
import math
import threading
from typing import Any

import numpy as np
import pytest

CONVENTIONS = ("roll-tilt", "tilt-roll")
POSES = [(0.4, -0.7), (-1.1, 0.6), (0.9, 1.2), (0.0, 0.5), (0.3, 0.0)]
G_WORLD = np.array([0.0, 0.0, -9.80665])


def ref_rotation(roll: float, tilt: float, convention: str) -> np.ndarray:
    cr, sr, ct, st = math.cos(roll), math.sin(roll), math.cos(tilt), math.sin(tilt)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[ct, 0, st], [0, 1, 0], [-st, 0, ct]])
    return rx @ ry if convention == "roll-tilt" else ry @ rx


def test_the_two_conventions_differ_at_these_poses() -> None:
    for roll, tilt in POSES[:3]:
        assert not np.allclose(ref_rotation(roll, tilt, "roll-tilt"), ref_rotation(roll, tilt, "tilt-roll"))


@pytest.mark.parametrize("convention", CONVENTIONS)
def test_kinematics(convention: str) -> None:
    from fsd_common import kinematics

    for roll, tilt in POSES:
        R = ref_rotation(roll, tilt, convention)
        np.testing.assert_allclose(kinematics.rotation(roll, tilt, convention), R, atol=1e-12)
        assert kinematics.roll_tilt(R, convention) == pytest.approx((roll, tilt), abs=1e-12)
        assert abs(kinematics.off_convention(R, convention)) < 1e-12
        np.testing.assert_allclose(kinematics.gravity_in_frame(roll, tilt, None, convention), R.T @ G_WORLD, atol=1e-12)
    # a pose composed the other way is off the convention (where the two differ)
    other = "tilt-roll" if convention == "roll-tilt" else "roll-tilt"
    assert abs(kinematics.off_convention(ref_rotation(0.4, -0.7, other), convention)) > 0.1
    with pytest.raises(ValueError, match="convention"):
        kinematics.rotation(0.1, 0.2, "yaw-pitch")


@pytest.mark.parametrize("convention", CONVENTIONS)
def test_rig_batch_and_per_sample_forms(convention: str) -> None:
    from fsd_common import rig

    roll = np.array([p[0] for p in POSES])
    tilt = np.array([p[1] for p in POSES])
    Rs = rig.rotation_in_world(roll, tilt, convention)
    g = rig.gravity_in_ee(roll, tilt, convention)
    for i, (r, t) in enumerate(POSES):
        R = ref_rotation(r, t, convention)
        np.testing.assert_allclose(Rs[i], R, atol=1e-12)
        np.testing.assert_allclose(g[i], R.T @ G_WORLD, atol=1e-12)
        v = np.array([0.3, -1.2, 2.0])
        np.testing.assert_allclose(rig.world_to_ee(r, t, tuple(v), convention), R.T @ v, atol=1e-12)


@pytest.mark.parametrize("convention", CONVENTIONS)
def test_calibration_physics_fit_and_evaluator(convention: str) -> None:
    """The rigid-body tool-weight model (fitted and evaluated) sees gravity in the convention it is given."""
    from fsd_common.calibration.physics import GravityWrenchRegressor
    from fsd_common.calibration.runtime import PhysicsEval

    rng = np.random.default_rng(2)
    A = 0.4 * np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 0.4 kg, turned about z
    c = np.array([0.002, -0.001, 0.05])
    poses = rng.uniform(-0.9, 0.9, (200, 2))
    F = np.array([A @ (ref_rotation(r, t, convention).T @ G_WORLD) for r, t in poses])
    Y = np.column_stack([F, np.cross(c, F)])
    est = GravityWrenchRegressor(convention=convention).fit(poses, Y)
    np.testing.assert_allclose(est.predict(poses), Y, atol=1e-9)
    ev = PhysicsEval(A, c, np.zeros(6), convention)
    np.testing.assert_allclose(ev.predict(poses[:, 0], poses[:, 1]), Y, atol=1e-12)
    for i in range(0, 200, 37):
        np.testing.assert_allclose(ev(float(poses[i, 0]), float(poses[i, 1])), Y[i], atol=1e-12)


@pytest.mark.parametrize("convention", CONVENTIONS)
def test_the_artifacts_inertial_load(convention: str) -> None:
    """The compensator's d'Alembert load rotates the world acceleration into the tool's axes by the
    convention stored with the rigid-body model (what `fsd calibrate` fitted with)."""
    from fsd_common.calibration.build import ArtifactBuilder
    from fsd_common.calibration.runtime import PhysicsEval

    A, c = 0.3 * np.eye(3), np.array([0.0, 0.0, 0.04])
    b = ArtifactBuilder(tip_offset_m=0.12)
    b.add_tool_weight("drill", physics=PhysicsEval(A, c, np.zeros(6), convention), lo=(-1.5, -1.5), hi=(1.5, 1.5))
    art = b.build()
    acc = (0.7, -0.4, 0.25)
    rolls, tilts = np.array([p[0] for p in POSES]), np.array([p[1] for p in POSES])
    many = art.inertial_load_many("drill", rolls, tilts, np.tile(acc, (len(POSES), 1)))
    for i, (r, t) in enumerate(POSES):
        a_ee = ref_rotation(r, t, convention).T @ np.array(acc)
        want = -np.concatenate([A @ a_ee, np.cross(c, A @ a_ee)])
        np.testing.assert_allclose(art.inertial_load("drill", r, t, acc), want, atol=1e-12)
        np.testing.assert_allclose(many[i], want, atol=1e-12)


class _Sink:
    def __init__(self) -> None:
        from services.robot_bridge import RobotCounters

        self.counters = RobotCounters()
        self.states: list[tuple[float, ...]] = []

    def __call__(self, names: Any, position: tuple[float, ...], velocity: Any, enabled: bool,
                 stamp: int | None = None) -> None:
        self.states.append(position)


def _quat(R: np.ndarray) -> dict[str, float]:
    """(x, y, z, w) of a rotation matrix (Shepperd), as a ROS message field."""
    w = math.sqrt(max(0.0, 1.0 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1.0 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1.0 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    return {"x": x, "y": y, "z": z, "w": w}


@pytest.mark.parametrize("convention", CONVENTIONS)
def test_the_rosbridge_adapter_reads_roll_and_tilt_in_the_sessions_convention(convention: str) -> None:
    """The adapter's own parsing step (tests/test_robot_rosbridge.py runs it against a rosbridge server)."""
    from services.robot_bridge.rosbridge import Adapter

    robot = {"host": "127.0.0.1", "port": 1, "position_scale": 0.001, "stale_after_s": 0.5, "namespace": "/R",
             "measured_cp": "measured_cp", "measured_js": "", "operating_state": "",
             "roll_tilt_convention": convention}
    sink = _Sink()
    a = Adapter(robot, sink, threading.Event())
    for r, t in POSES:
        msg = {"header": {"stamp": {"secs": 0, "nsecs": 0}},
               "pose": {"position": {"x": 1.0, "y": 2.0, "z": 3.0}, "orientation": _quat(ref_rotation(r, t, convention))}}
        a.streams["measured_cp"].queue.append((0, msg))
    a._drain()
    np.testing.assert_allclose(np.array(sink.states)[:, 3:], np.array(POSES), atol=1e-9)
    np.testing.assert_allclose(np.array(sink.states)[:, :3], np.tile([0.001, 0.002, 0.003], (len(POSES), 1)))
    assert sink.counters.extra["off_convention"] == 0


@pytest.mark.parametrize("convention", CONVENTIONS)
def test_the_simulators_rotation(convention: str) -> None:
    from services.simulator.physics import rotation_batch

    roll, tilt = np.array([p[0] for p in POSES]), np.array([p[1] for p in POSES])
    Rs = rotation_batch(roll, tilt, convention)
    for i, (r, t) in enumerate(POSES):
        np.testing.assert_allclose(Rs[i], ref_rotation(r, t, convention), atol=1e-12)


def test_the_robot_bridge_hands_the_session_convention_to_its_adapter() -> None:
    """services/robot_bridge/__init__.py passes the rig section's convention in the adapter's mapping."""
    import services.robot_bridge as rb

    src = inspect.getsource(rb.run)
    assert '"roll_tilt_convention": convention' in src and "cfg.rig" in src


@pytest.mark.parametrize("convention", CONVENTIONS)
def test_the_motion_predictor_turns_its_tool_frame_prediction_into_the_world_in_the_convention(convention: str) -> None:
    """MotionPredictor(convention=...): the fit's tool-frame targets and the live prediction's world
    axes use R(roll, tilt) of that convention (fsd_common.rig.rotation_in_world)."""
    import inspect as _inspect

    from fsd_common.compensation.predict import MotionPredictor, identify
    from fsd_common.compensation.tracks import PoseTrack

    assert "convention" in _inspect.signature(identify).parameters
    pred = MotionPredictor(PoseTrack(10**8, 0.05, 0.005), convention=convention)
    a_tool = (0.3, -0.2, 0.5)
    pred._coef = np.zeros((1, 3))  # a model in force; its prediction put by hand
    pred._acc_t, pred._acc = [1000], [a_tool]
    for r, t in POSES:
        (got,) = pred.acc_many([1000], [r], [t], [(0.0, 0.0, 0.0)])
        want = np.clip(ref_rotation(r, t, convention) @ np.array(a_tool), -5.0, 5.0)
        np.testing.assert_allclose(got, want, atol=1e-12)
    with pytest.raises(ValueError, match="convention"):
        MotionPredictor(PoseTrack(10**8, 0.05, 0.005), convention="yaw-pitch")


@pytest.mark.parametrize("convention", CONVENTIONS)
def test_the_registrations_end_effector_orientations(convention: str) -> None:
    """services/analysis/registration.py: the pose-aware phantom registration composes roll and
    tilt in the convention its artifact's physics model was fitted in."""
    from services.analysis.registration import convention_of, ee_rotations

    roll, tilt = np.array([p[0] for p in POSES]), np.array([p[1] for p in POSES])
    Rs = ee_rotations(roll, tilt, convention)
    for i, (r, t) in enumerate(POSES):
        np.testing.assert_allclose(Rs[i], ref_rotation(r, t, convention), atol=1e-12)

    class _Art:
        meta = {"tool_weight": {"drill": {"physics": {"convention": convention}}}}

    assert convention_of(_Art()) == convention
    assert convention_of(object()) == "roll-tilt"  # no physics model: the default
