"""The rig's geometry as the lab knows it (CAD drawings, a ruler), and the robot's roll/tilt convention.

The session file's `rig:` section (spec `RIG` in fsd_common/config.py) holds it; the recorder writes it into every trial as the `rig`
metadata record, and `fsd calibrate` reads it from there (its flags override it). It is what a lab
has, not the truth: on a real rig the values are a few mm and degrees off, and the simulated
sessions carry nominal values that differ from the simulator's true rig by such a CAD error.

Roll/tilt conventions (how the robot composes its two orientation joints into the tool's
orientation R, end-effector frame in world):

- `roll-tilt`: R = Rx(roll) · Ry(tilt) (the REMS as fsd reads it, docs/robot.md)
- `tilt-roll`: R = Ry(tilt) · Rx(roll)

The burr (`burr_radius_m`, default 0): a spherical burr's contact force is normal to its surface,
so its line of action passes through the burr's centre, `tip_offset_m - burr_radius_m` from the
drill sensor origin along the tool axis (`lever_arm_m`). The tip force divides the torque by that
lever arm (τ = c × F for any contact point on the sphere, c the centre); `tip_offset_m` stays the
distance to the tip, for reporting. Measure it as half the burr's diameter (the burr's catalogue,
or calipers across the head); 0 gives the lever arm to the tip, as before the key existed.

A physics tool-weight model needs the right one; the Bernstein model does not care (it is fitted
on roll and tilt directly), which is why a wrong convention shows up as a physics fit far worse
than the Bernstein fit (services/calibration/toolweight.py says so in its report).
"""

from __future__ import annotations

import json
import math
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np

G = 9.80665
CONVENTIONS = ("roll-tilt", "tilt-roll")
DEFAULT_CONVENTION = "roll-tilt"


def rig_metadata(section: dict[str, Any] | None) -> dict[str, str]:
    """The `rig` metadata record of a trial (JSON values) from a validated `rig:` section; empty
    when the session has none (then `fsd calibrate` needs its flags)."""
    if not section:
        return {}
    out: dict[str, str] = {"roll_tilt_convention": json.dumps(section.get("roll_tilt_convention",
                                                                          DEFAULT_CONVENTION))}
    for src, dst in (("tip_offset_m", "tip_offset_m"), ("burr_radius_m", "burr_radius_m"),
                     ("drill_in_wrist_xyz_m", "drill_in_wrist_xyz"), ("drill_in_wrist_rpy_deg", "drill_in_wrist_rpy_deg")):
        if section.get(src) is not None:
            out[dst] = json.dumps(section[src])
    if section.get("serials"):
        out["serials"] = json.dumps({k: str(v) for k, v in section["serials"].items()}, sort_keys=True)
    out["source"] = json.dumps(section.get("source") or "session rig: section")
    return out


BURR_RADIUS_MAX_M = 0.01  # a surgical burr head is 0.5-6 mm across; a larger radius is a unit error


def check_burr_radius(v: Any) -> str | None:
    """Why a `rig.burr_radius_m` value is bad (None: fine): a finite number of metres in [0, 10 mm]."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return f"must be a finite number of metres, got {v!r}"
    if not 0.0 <= v <= BURR_RADIUS_MAX_M:
        return (f"must be in [0, {BURR_RADIUS_MAX_M:g}] m (half the burr head's diameter: a 2.5 mm burr is "
                f"0.00125), got {v!r}")
    return None


def burr_radius_rule(section: dict[str, Any]) -> tuple[str, str] | None:
    """The `rig:` section's cross-field rule: the burr's centre lies between the sensor and the tip,
    0 <= burr_radius_m < tip_offset_m. Returns (key, reason) when broken."""
    r, d = section.get("burr_radius_m"), section.get("tip_offset_m")
    if r is None or d is None:
        return None
    if not r < d:
        return ("burr_radius_m", f"must be below tip_offset_m ({d:g} m): the burr's centre lies between the "
                                 f"drill sensor and the tip, got {r:g} m")
    return None


def lever_arm_m(tip_offset_m: float, burr_radius_m: float = 0.0) -> float:
    """The drill sensor origin to the burr's centre along the tool axis, m: the lever arm of a
    contact force normal to a spherical burr (fsd_common/compensation/pipeline.py)."""
    return float(tip_offset_m) - float(burr_radius_m)


def gravity_in_ee(roll: np.ndarray | float, tilt: np.ndarray | float, convention: str = DEFAULT_CONVENTION) -> np.ndarray:
    """Gravity in the end-effector frame, Rᵀ·(0, 0, -G), shape (N, 3), m/s², for either convention.

    roll-tilt: G·(sin t·cos r, -sin r, -cos t·cos r); tilt-roll: G·(sin t, -sin r·cos t, -cos r·cos t).
    """
    import numpy as np  # here, not at the top: every command loads this module through the config

    r = np.asarray(roll, dtype=np.float64)
    t = np.asarray(tilt, dtype=np.float64)
    if convention == "roll-tilt":
        return G * np.stack([np.sin(t) * np.cos(r), -np.sin(r), -np.cos(t) * np.cos(r)], axis=-1)
    if convention == "tilt-roll":
        return G * np.stack([np.sin(t), -np.sin(r) * np.cos(t), -np.cos(r) * np.cos(t)], axis=-1)
    raise ValueError(f"unknown roll/tilt convention {convention!r} (one of {', '.join(CONVENTIONS)})")


def rotation_in_world(roll: np.ndarray, tilt: np.ndarray, convention: str = DEFAULT_CONVENTION) -> np.ndarray:
    """R (end effector in world) for arrays of angles: shape (N, 3, 3) (the batch form of
    `fsd_common.kinematics.rotation` for roll-tilt)."""
    import numpy as np

    r = np.atleast_1d(np.asarray(roll, dtype=np.float64))
    t = np.atleast_1d(np.asarray(tilt, dtype=np.float64))
    cr, sr, ct, st = np.cos(r), np.sin(r), np.cos(t), np.sin(t)
    z = np.zeros_like(cr)
    if convention == "roll-tilt":  # Rx(roll) @ Ry(tilt), written out
        return np.stack([np.stack([ct, z, st], -1), np.stack([sr * st, cr, -sr * ct], -1),
                         np.stack([-cr * st, sr, cr * ct], -1)], -2)
    if convention == "tilt-roll":  # Ry(tilt) @ Rx(roll)
        return np.stack([np.stack([ct, st * sr, st * cr], -1), np.stack([z, cr, -sr], -1),
                         np.stack([-st, ct * sr, ct * cr], -1)], -2)
    raise ValueError(f"unknown roll/tilt convention {convention!r} (one of {', '.join(CONVENTIONS)})")


def world_to_ee(roll: float, tilt: float, v: tuple[float, float, float],
                convention: str = DEFAULT_CONVENTION) -> tuple[float, float, float]:
    """Rᵀ·v for one vector on plain floats (a world vector in end-effector axes; the per-sample
    form of `rotation_in_world`, used on the compensator's hot path)."""
    cr, sr, ct, st = math.cos(roll), math.sin(roll), math.cos(tilt), math.sin(tilt)
    x, y, z = v
    if convention == "roll-tilt":
        return (ct * x + sr * st * y - cr * st * z, cr * y + sr * z, st * x - sr * ct * y + cr * ct * z)
    if convention == "tilt-roll":
        return (ct * x - st * z, st * sr * x + cr * y + ct * sr * z, st * cr * x - sr * y + ct * cr * z)
    raise ValueError(f"unknown roll/tilt convention {convention!r} (one of {', '.join(CONVENTIONS)})")
