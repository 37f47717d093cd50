"""Registration: the rotation from the phantom sensor's frame to the drill sensor's frame.

Without it, analysis compares force magnitudes (frame-free). With it, analysis compares components:
the phantom force, zeroed, carried into the drill frame as `M @ f_phantom`, against the tip force.

Fit from contact samples (pairs of zeroed phantom force p_i and tip force q_i, both N) by the
Kabsch/SVD solution of  min_R Σ |q_i - s R p_i|²  over proper rotations R (det +1), for both signs
s = ±1, keeping the better: the phantom sensor measures the force the burr exerts on the specimen
and the drill's tip force may be its reaction (Newton's third law), a sign no rotation can absorb.
The stored matrix is M = s R, orthogonal, with det M = s.

A rotation is only determined when the force directions vary: with forces along one axis the
rotation about that axis is free. `Registration.condition` reports the ratio of the second to the
first singular value of the cross-covariance (near 0 = poorly determined).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fsd_common.rig import CONVENTIONS, DEFAULT_CONVENTION, rotation_in_world


@dataclass(frozen=True)
class Registration:
    matrix: np.ndarray  # (3, 3) orthogonal, det = sign; truth_in_drill = matrix @ phantom_force
    sign: int
    rms_residual_n: float
    samples: int
    singular_values: tuple[float, float, float]

    @property
    def condition(self) -> float:
        s = self.singular_values
        return s[1] / s[0] if s[0] > 0 else 0.0

    @property
    def angle_deg(self) -> float:
        """Rotation angle of the proper part s·M."""
        r = self.sign * self.matrix
        c = (np.trace(r) - 1.0) / 2.0
        return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))

    def to_dict(self) -> dict[str, object]:
        return {"matrix": self.matrix.tolist(), "sign": self.sign, "rms_residual": self.rms_residual_n,
                "samples": self.samples, "singular_values": list(self.singular_values),
                "condition": self.condition, "angle_deg": self.angle_deg}


def kabsch(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Proper rotation R minimising Σ |q_i - R p_i|² (no centring: forces share the origin).

    Returns (R, singular values of the cross-covariance Σ q_i p_iᵀ).
    """
    p, q = np.asarray(p, float), np.asarray(q, float)
    if p.shape != q.shape or p.ndim != 2 or p.shape[1] != 3:
        raise ValueError("p and q must both be (n, 3)")
    h = q.T @ p
    u, s, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    r = u @ np.diag([1.0, 1.0, d]) @ vt
    return r, s


def fit_registration(phantom: np.ndarray, tip: np.ndarray) -> Registration:
    """Fit M (see the module docstring) from paired contact samples, (n, 3) each, N."""
    p, q = np.asarray(phantom, float), np.asarray(tip, float)
    if p.shape[0] < 3:
        raise ValueError(f"need at least 3 contact samples to fit a rotation, got {p.shape[0]}")
    best: Registration | None = None
    for sign in (1, -1):
        r, s = kabsch(p, sign * q)
        m = sign * r
        res = float(np.sqrt(np.mean(np.sum((q - p @ m.T) ** 2, axis=1))))
        cand = Registration(m, sign, res, int(p.shape[0]), (float(s[0]), float(s[1]), float(s[2])))
        if best is None or cand.rms_residual_n < best.rms_residual_n:
            best = cand
    assert best is not None
    return best


def apply_registration(matrix: np.ndarray, phantom: np.ndarray) -> np.ndarray:
    """Phantom forces (n, 3) into the drill frame with M."""
    return np.asarray(phantom, float) @ np.asarray(matrix, float).T


# --- pose-aware registration -----------------------------------------------------------------------
#
# The drill sensor turns with the robot (roll, tilt) while the phantom stays put, so one constant
# phantom->drill rotation only holds at one pose. When the artifact knows the drill's mounting
# rotation (its physics tool-weight model identifies A = m R_mountᵀ, fsd_common.kinematics
# convention: g_drill = R_mountᵀ R(roll, tilt)ᵀ g_world), every tip force can be carried into the
# world frame, v = R(roll, tilt) R_mount q, and the fixed phantom->world rotation B fitted there
# (Kabsch again, v ≈ s B p). The artifact's 3x3 slot then holds the phantom->drill rotation at the
# home pose, R_home = R_mountᵀ B, and at any pose  truth_drill = s R_mountᵀ R(roll, tilt)ᵀ R_mount R_home p.


def mount_from_artifact(artifact: object) -> np.ndarray | None:
    """R_mount (drill sensor axes in end-effector axes) from the artifact's physics tool-weight model
    of the drill sensor: the rotation nearest A/m (polar decomposition); None when there is none."""
    try:
        spec = artifact.meta["tool_weight"]["drill"]["physics"]  # type: ignore[attr-defined]
        a = np.asarray(artifact.arrays[spec["A"]], dtype=np.float64)  # type: ignore[attr-defined]
    except (AttributeError, KeyError, TypeError):
        return None
    if a.shape != (3, 3) or not np.all(np.isfinite(a)):
        return None
    u, _, vt = np.linalg.svd(a)
    r_t = u @ vt
    if np.linalg.det(r_t) < 0:
        return None
    return r_t.T


def ee_rotations(roll: np.ndarray, tilt: np.ndarray, convention: str = DEFAULT_CONVENTION) -> np.ndarray:
    """(n, 3, 3) end-effector orientations R(roll, tilt) in the robot's convention
    (fsd_common.rig.rotation_in_world; roll-tilt = Rx(roll) Ry(tilt))."""
    return rotation_in_world(np.asarray(roll, float), np.asarray(tilt, float), convention)


def convention_of(artifact: object) -> str:
    """The roll/tilt convention the artifact's drill physics model was fitted in (roll-tilt when it
    has none: artifacts from before it was stored)."""
    try:
        conv = artifact.meta["tool_weight"]["drill"]["physics"].get("convention")  # type: ignore[attr-defined]
    except (AttributeError, KeyError, TypeError):
        return DEFAULT_CONVENTION
    return conv if conv in CONVENTIONS else DEFAULT_CONVENTION


def drill_to_world(q: np.ndarray, roll: np.ndarray, tilt: np.ndarray, r_mount: np.ndarray,
                   convention: str = DEFAULT_CONVENTION) -> np.ndarray:
    """Drill-frame vectors (n, 3) into the world frame at each sample's pose."""
    return np.einsum("nij,nj->ni", ee_rotations(roll, tilt, convention), np.asarray(q, float) @ r_mount.T)


def world_to_drill(v: np.ndarray, roll: np.ndarray, tilt: np.ndarray, r_mount: np.ndarray,
                   convention: str = DEFAULT_CONVENTION) -> np.ndarray:
    """World-frame vectors (n, 3) into the drill frame at each sample's pose."""
    return np.einsum("nji,nj->ni", ee_rotations(roll, tilt, convention), np.asarray(v, float)) @ r_mount


def fit_pose_aware(phantom: np.ndarray, tip: np.ndarray, roll: np.ndarray, tilt: np.ndarray,
                   r_mount: np.ndarray, convention: str = DEFAULT_CONVENTION) -> tuple[Registration, np.ndarray]:
    """Fit B (phantom->world) from contact pairs at their poses; returns (fit in the world frame,
    R_home = R_mountᵀ B, the proper phantom->drill rotation at the home pose to store)."""
    reg = fit_registration(phantom, drill_to_world(tip, roll, tilt, r_mount, convention))
    b = reg.sign * reg.matrix
    return reg, r_mount.T @ b


def apply_pose_aware(r_home: np.ndarray, sign: int, phantom: np.ndarray, roll: np.ndarray, tilt: np.ndarray,
                     r_mount: np.ndarray, convention: str = DEFAULT_CONVENTION) -> np.ndarray:
    """Phantom forces (n, 3) into the drill frame at each sample's pose (see the section comment)."""
    world = sign * (np.asarray(phantom, float) @ (r_mount @ r_home).T)
    return world_to_drill(world, roll, tilt, r_mount, convention)
