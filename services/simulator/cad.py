"""What a lab would have for the simulated rig: nominal CAD geometry, a realistic error off its truth.

A real lab measures nothing exactly: the drill sensor's origin and axes in the wrist frame and the
tip offset come from drawings and a ruler, a few mm and degrees off. The simulated sessions carry
such values (`nominal_rig`: the true geometry moved by `error_mm` and turned by `error_deg`, in
fixed directions so the files are reproducible) in their `rig:` section, so the fitted path meets
what it would meet in a lab; only the oracle comparison reads the truth (`build_model`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from services.simulator.physics import RigParams, rpy_matrix

CAD_ERROR_MM = 1.5
CAD_ERROR_DEG = 1.5
# fixed, not random: one nominal rig per true rig, the same in every run and every file
_POSITION_ERROR_DIR = np.array([0.6, -0.5, 0.62])
_ROTATION_ERROR_AXIS = np.array([0.3, 0.8, -0.52])


def true_geometry(params: RigParams) -> dict[str, Any]:
    """The simulator's true tip offset and drill-in-wrist transform (the oracle's, not a lab's)."""
    tip = np.asarray(params.tip_position if params.tip_position is not None else (0.0, 0.0, params.tip_offset))
    R_w, R_d = rpy_matrix(params.wrist_mount_rpy_deg), rpy_matrix(params.drill_mount_rpy_deg)
    return {"tip_offset_m": float(np.linalg.norm(tip)), "drill_in_wrist_R": R_w.T @ R_d,
            "drill_in_wrist_xyz_m": R_w.T @ np.asarray(params.drill_position, dtype=float),
            "roll_tilt_convention": params.roll_tilt_convention}


def nominal_rig(params: RigParams, *, error_mm: float = CAD_ERROR_MM, error_deg: float = CAD_ERROR_DEG,
                convention: str | None = None) -> dict[str, Any]:
    """A `rig:` section for the simulated rig: its true geometry with a CAD error of `error_mm`
    (tip offset and sensor origin) and `error_deg` (sensor axes). `convention` overrides the
    roll/tilt convention the session claims (to play a lab that got it wrong)."""
    g = true_geometry(params)
    e = error_mm * 1e-3
    xyz = g["drill_in_wrist_xyz_m"] + e * _POSITION_ERROR_DIR / np.linalg.norm(_POSITION_ERROR_DIR)
    axis = _ROTATION_ERROR_AXIS / np.linalg.norm(_ROTATION_ERROR_AXIS)
    R = _axis_angle(axis, math.radians(error_deg)) @ g["drill_in_wrist_R"]
    return {
        "tip_offset_m": round(g["tip_offset_m"] + e, 6),
        "drill_in_wrist_xyz_m": [round(float(v), 6) for v in xyz],
        "drill_in_wrist_rpy_deg": [round(float(v), 4) for v in matrix_rpy_deg(R)],
        "roll_tilt_convention": convention or g["roll_tilt_convention"],
        # a lab measures its burr with calipers; the rig section describes a spherical burr
        **({"burr_radius_m": params.burr_radius} if params.burr_contact == "sphere" and params.burr_radius > 0 else {}),
        "serials": {"drill": "SIM-drill", "wrist": "SIM-wrist", "phantom": "SIM-phantom"},
        "source": f"nominal CAD of the simulated rig (its truth off by {error_mm:g} mm and {error_deg:g} deg)",
    }


def rig_yaml(rig: dict[str, Any]) -> str:
    """The `rig:` section as session-file YAML."""
    lines = ["rig:                             # geometry as the lab knows it (CAD), written into every trial"]
    for k, v in rig.items():
        if isinstance(v, dict):
            lines.append(f"  {k}: {{{', '.join(f'{a}: {b}' for a, b in v.items())}}}")
        elif isinstance(v, str):
            lines.append(f'  {k}: "{v}"')
        else:
            lines.append(f"  {k}: {v}")
    return "\n".join(lines) + "\n"


def matrix_rpy_deg(R: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in degrees with R = Rz(yaw)·Ry(pitch)·Rx(roll) (the inverse of rpy_matrix)."""
    pitch = math.asin(max(-1.0, min(1.0, -float(R[2, 0]))))
    roll = math.atan2(float(R[2, 1]), float(R[2, 2]))
    yaw = math.atan2(float(R[1, 0]), float(R[0, 0]))
    return math.degrees(roll), math.degrees(pitch), math.degrees(yaw)


def rotation_error_deg(A: np.ndarray, B: np.ndarray) -> float:
    """The angle of the rotation between A and B, degrees."""
    c = (np.trace(A.T @ B) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, float(c)))))


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    x, y, z = axis
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)
