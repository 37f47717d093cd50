"""The roll/tilt convention, written once (docs/robot.md) and used by the robot bridge, the simulator,
calibration and the compensator.

World frame: z up, gravity g_world = (0, 0, -9.80665) m/s². The robot's end-effector orientation in
the world is, in the session's `rig.roll_tilt_convention` (fsd_common/rig.py),

    roll-tilt (the default):  R(roll, tilt) = Rx(roll) @ Ry(tilt)
    tilt-roll:                R(roll, tilt) = Ry(tilt) @ Rx(roll)

i.e. (roll-tilt) roll about the base x axis, then tilt about the (rolled) y axis; both in rad, zero
at the robot's home pose. A wrench sensor mounted on the end-effector with mounting rotation R_mount
(sensor axes in end-effector axes) sees gravity as  g_sensor = R_mountᵀ R(roll, tilt)ᵀ g_world.
Every function here takes the convention (default roll-tilt, as before it was a parameter).
"""

from __future__ import annotations

import math

import numpy as np

G = 9.80665
G_WORLD = np.array([0.0, 0.0, -G])


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


ROLL_TILT, TILT_ROLL = "roll-tilt", "tilt-roll"  # fsd_common.rig.CONVENTIONS


def _check(convention: str) -> None:
    if convention not in (ROLL_TILT, TILT_ROLL):
        raise ValueError(f"unknown roll/tilt convention {convention!r} (one of {ROLL_TILT}, {TILT_ROLL})")


def rotation(roll: float, tilt: float, convention: str = ROLL_TILT) -> np.ndarray:
    """End-effector orientation in the world: Rx(roll) @ Ry(tilt) (roll-tilt) or Ry(tilt) @ Rx(roll)."""
    _check(convention)
    return rot_x(roll) @ rot_y(tilt) if convention == ROLL_TILT else rot_y(tilt) @ rot_x(roll)


def roll_tilt(R: np.ndarray, convention: str = ROLL_TILT) -> tuple[float, float]:
    """Inverse of `rotation` for a matrix of that form. roll-tilt: R[0,2] = sin(tilt),
    R[1,2]/R[2,2] = -tan(roll); tilt-roll: R[1,2] = -sin(roll), R[0,0] = cos(tilt), R[2,0] = -sin(tilt)
    (R[1,1] = cos(roll)). A matrix not of that form gives a projection (see `off_convention`)."""
    _check(convention)
    if convention == ROLL_TILT:
        tilt = math.asin(max(-1.0, min(1.0, float(R[0, 2]))))
        roll = math.atan2(-float(R[1, 2]), float(R[2, 2]))
        return roll, tilt
    roll = math.asin(max(-1.0, min(1.0, -float(R[1, 2]))))
    tilt = math.atan2(-float(R[2, 0]), float(R[0, 0]))
    return roll, tilt


def off_convention(R: np.ndarray, convention: str = ROLL_TILT) -> float:
    """How far R is from any `rotation(roll, tilt, convention)`: the element that is zero in that
    form, R[0,1] for roll-tilt (first row (cos t, 0, sin t)), R[1,0] for tilt-roll (second row
    (0, cos r, -sin r)). The robot bridge warns above a tolerance (the pose then has a yaw, or the
    convention is not the session's)."""
    _check(convention)
    return float(R[0, 1]) if convention == ROLL_TILT else float(R[1, 0])


def quat_to_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    """Rotation matrix of a unit quaternion in ROS order (x, y, z, w); normalises first (math.hypot
    scales, so no square over- or underflows: components of 1e160 or 1e-200 are fine)."""
    n = math.hypot(x, y, z, w)
    if n == 0.0:
        raise ValueError("zero quaternion")
    if not math.isfinite(n):
        raise ValueError(f"non-finite quaternion {(x, y, z, w)}")
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def gravity_in_frame(roll: float, tilt: float, R_mount: np.ndarray | None = None,
                     convention: str = ROLL_TILT) -> np.ndarray:
    """Gravity (m/s²) in a frame mounted on the end-effector with rotation R_mount."""
    g_ee = rotation(roll, tilt, convention).T @ G_WORLD
    return g_ee if R_mount is None else R_mount.T @ g_ee


def skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
