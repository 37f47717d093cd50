"""Artifacts from known parameters: closed-form test artifacts and the oracle compensator.

`physics_artifact` builds a real `.fsdcal` artifact (fsd_common.calibration.artifact) whose models
are given, not fitted: rigid-body tool weight per sensor (F = A g + b_F, τ = c × A g + b_τ with
A = m·R_mountᵀ) and a linear hand-force model. Tests use it for closed-form expectations; the
oracle comparison uses it with the simulator's TRUE parameters, so the oracle runs through exactly
the pipeline and artifact code that a fitted calibration does.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fsd_common.calibration.artifact import Artifact, build_artifact

FEATURES = ("dFx", "dFy", "dFz", "dTx", "dTy", "dTz")


@dataclass(frozen=True)
class RigidTool:
    """A rigid tool on a sensor: A = m·R_mountᵀ (3x3, kg), centre of mass c (m), biases (6,)."""

    A: Any
    c: Sequence[float] = (0.0, 0.0, 0.0)
    bias: Sequence[float] = (0.0,) * 6

    @classmethod
    def of(cls, mass_kg: float, com_m: Sequence[float] = (0.0, 0.0, 0.0), bias: Sequence[float] = (0.0,) * 6,
           mount: Any = None) -> RigidTool:
        R = np.eye(3) if mount is None else np.asarray(mount, dtype=float)
        return cls(mass_kg * R.T, tuple(com_m), tuple(bias))


@dataclass(frozen=True)
class LinearHand:
    """Leakage = W·x + b with x the wrist change from its no-hand baseline (or, for the
    wrist-minus-drill variant, minus the drill-side load carried to the wrist by `drill_to_wrist`).
    Inside [lo, hi] (and the distance threshold) the model is used, outside the fallback (same
    linear map unless `fallback_W` is given) and the sample is flagged extrapolated."""

    W: Any
    b: Sequence[float] = (0.0,) * 6
    lo: Sequence[float] = (-50.0, -50.0, -50.0, -5.0, -5.0, -5.0)
    hi: Sequence[float] = (50.0, 50.0, 50.0, 5.0, 5.0, 5.0)
    threshold: float = 1e6
    variant: str = "wrist-change"
    drill_to_wrist: Any = None
    fallback_W: Any = None
    fallback_b: Sequence[float] | None = None


@dataclass(frozen=True)
class Ranges:
    drill_lo: tuple[float, float] = (-0.6, -0.6)
    drill_hi: tuple[float, float] = (0.6, 0.6)
    wrist_lo: tuple[float, float] = (-0.6, -0.6)
    wrist_hi: tuple[float, float] = (0.6, 0.6)
    extra: dict[str, Any] = field(default_factory=dict)


def physics_artifact(drill: RigidTool, *, tip_offset_m: float, wrist: RigidTool | None = None,
                     hand: LinearHand | None = None, ranges: Ranges | None = None,
                     note: str = "") -> Artifact:
    """A real, fully validated artifact from given parameters (see the module docstring)."""
    ranges = ranges or Ranges()
    arrays: dict[str, np.ndarray] = {}
    tw: dict[str, Any] = {}
    sensors = [("drill", drill, ranges.drill_lo, ranges.drill_hi)]
    if wrist is not None:
        sensors.append(("wrist", wrist, ranges.wrist_lo, ranges.wrist_hi))
    for name, tool, lo, hi in sensors:
        arrays[f"{name}_A"] = np.asarray(tool.A, dtype=float).reshape(3, 3)
        arrays[f"{name}_c"] = np.asarray(tool.c, dtype=float)
        arrays[f"{name}_bias"] = np.asarray(tool.bias, dtype=float)
        tw[name] = {"kind": "physics", "lo": list(lo), "hi": list(hi),
                    "physics": {"A": f"{name}_A", "c": f"{name}_c", "bias": f"{name}_bias"}}
    hand_spec = None
    if hand is not None:
        if wrist is None:
            raise ValueError("a hand-force model needs the wrist tool (its no-hand baseline)")
        arrays["hf_W"] = np.asarray(hand.W, dtype=float).reshape(6, 6)
        arrays["hf_b"] = np.asarray(hand.b, dtype=float)
        arrays["hf_fW"] = np.asarray(hand.W if hand.fallback_W is None else hand.fallback_W, dtype=float)
        arrays["hf_fb"] = np.asarray(hand.b if hand.fallback_b is None else hand.fallback_b, dtype=float)
        arrays["hf_adj"] = np.eye(6) if hand.drill_to_wrist is None else np.asarray(hand.drill_to_wrist, dtype=float)
        lo, hi = np.asarray(hand.lo, dtype=float), np.asarray(hand.hi, dtype=float)
        arrays["hf_lo"], arrays["hf_hi"] = lo, hi
        arrays["hf_mean"] = (lo + hi) / 2
        arrays["hf_prec"] = np.diag(1.0 / np.maximum((hi - lo) / 2, 1e-9) ** 2)
        hand_spec = {
            "variant": hand.variant, "orientation_features": False, "features": list(FEATURES),
            "drill_to_wrist": "hf_adj", "model": {"kind": "linear", "W": "hf_W", "b": "hf_b"},
            "fallback": {"kind": "linear", "W": "hf_fW", "b": "hf_fb"},
            "domain": {"lo": "hf_lo", "hi": "hf_hi", "mean": "hf_mean", "precision": "hf_prec",
                       "threshold": float(hand.threshold)},
        }
    meta = {"tip_offset_m": float(tip_offset_m), "tool_weight": tw, "hand_force": hand_spec,
            "reports": {"source": "given parameters" + (f": {note}" if note else ""), **ranges.extra}}
    return build_artifact(meta, arrays)
