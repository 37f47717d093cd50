"""The roll/tilt convention, written once (docs/robot.md) and used by the robot bridge, the simulator,
calibration and the compensator.

World frame: z up, gravity g_world = (0, 0, -9.80665) m/s². The robot's end-effector orientation in
the world is

    R(roll, tilt) = Rx(roll) @ Ry(tilt)

i.e. roll about the base x axis, then tilt about the (rolled) y axis; both in rad, zero at the robot's
home pose. A wrench sensor mounted on the end-effector with mounting rotation R_mount (sensor axes
in end-effector axes) sees gravity as  g_sensor = R_mountᵀ R(roll, tilt)ᵀ g_world.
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


def rotation(roll: float, tilt: float) -> np.ndarray:
    """End-effector orientation in the world: Rx(roll) @ Ry(tilt)."""
    return rot_x(roll) @ rot_y(tilt)


def roll_tilt(R: np.ndarray) -> tuple[float, float]:
    """Inverse of `rotation` for a matrix of that form: R[0,2] = sin(tilt), R[1,2]/R[2,2] = -tan(roll)."""
    tilt = math.asin(max(-1.0, min(1.0, float(R[0, 2]))))
    roll = math.atan2(-float(R[1, 2]), float(R[2, 2]))
    return roll, tilt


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


def gravity_in_frame(roll: float, tilt: float, R_mount: np.ndarray | None = None) -> np.ndarray:
    """Gravity (m/s²) in a frame mounted on the end-effector with rotation R_mount."""
    g_ee = rotation(roll, tilt).T @ G_WORLD
    return g_ee if R_mount is None else R_mount.T @ g_ee


def skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
