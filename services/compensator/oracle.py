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
        hand_lo, hand_hi = np.asarray(hand.lo, dtype=float), np.asarray(hand.hi, dtype=float)
        arrays["hf_lo"], arrays["hf_hi"] = hand_lo, hand_hi
        arrays["hf_mean"] = (hand_lo + hand_hi) / 2
        arrays["hf_prec"] = np.diag(1.0 / np.maximum((hand_hi - hand_lo) / 2, 1e-9) ** 2)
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


def synthetic_artifact(seed: int, degree: int = 4, hidden: tuple[int, ...] = (32, 32)) -> Artifact:
    """A realistic-shape artifact with small random coefficients: Bernstein tool weight (drill and
    wrist, degree `degree`, range ±0.6 rad) and an MLP hand-force model (tanh, `hidden` layers) with a
    linear fallback. For benchmarks and batch-vs-single tests, not for physics."""
    rng = np.random.default_rng(seed)
    n = degree
    arrays: dict[str, np.ndarray] = {}
    tw: dict[str, Any] = {}
    for s, mass in (("drill", 0.3), ("wrist", 0.6)):
        arrays[f"{s}_A"] = np.eye(3) * mass
        arrays[f"{s}_c"] = np.array([0.001, 0.0, 0.04])
        arrays[f"{s}_bias"] = rng.normal(0, 0.01, 6)
        # N and N·m within what a Nano43 can read (check_artifact refuses what it could not)
        arrays[f"{s}_coef"] = rng.normal(0, 1.0, ((n + 1) ** 2, 6)) * [0.5, 0.5, 0.5, 0.02, 0.02, 0.02]
        tw[s] = {"kind": "bernstein", "degree": n, "coef": f"{s}_coef", "lo": [-0.6, -0.6], "hi": [0.6, 0.6],
                 "axis_degrees": [n] * 6, "physics": {"A": f"{s}_A", "c": f"{s}_c", "bias": f"{s}_bias"}}
    sizes = (6, *hidden, 6)
    for i in range(len(sizes) - 1):
        arrays[f"W{i}"] = rng.normal(0, 0.3, (sizes[i], sizes[i + 1]))
        arrays[f"b{i}"] = rng.normal(0, 0.1, sizes[i + 1])
    arrays |= {"xm": np.zeros(6), "xs": np.ones(6), "ym": np.zeros(6), "ys": np.full(6, 0.01),
               "fW": rng.normal(0, 0.01, (6, 6)) * np.array([1.0] * 3 + [0.05] * 3)[:, None], "fb": np.zeros(6), "adj": np.eye(6),
               "lo": np.array([-50.0] * 3 + [-5.0] * 3), "hi": np.array([50.0] * 3 + [5.0] * 3),
               "mean": np.zeros(6), "prec": np.eye(6) * 1e-4}
    hand = {"variant": "wrist-change", "orientation_features": False, "features": [f"f{i}" for i in range(6)],
            "drill_to_wrist": "adj",
            "model": {"kind": "mlp", "weights": [f"W{i}" for i in range(len(sizes) - 1)],
                      "biases": [f"b{i}" for i in range(len(sizes) - 1)],
                      "activation": "tanh", "x_mean": "xm", "x_scale": "xs", "y_mean": "ym", "y_scale": "ys"},
            "fallback": {"kind": "linear", "W": "fW", "b": "fb"},
            "domain": {"lo": "lo", "hi": "hi", "mean": "mean", "precision": "prec", "threshold": 100.0}}
    return build_artifact({"tip_offset_m": 0.12, "tool_weight": tw, "hand_force": hand,
                           "reports": {"source": f"synthetic seed {seed}"}}, arrays)


class SimOracle:
    """The oracle compensator: an artifact-compatible object that answers with the rig simulator's
    TRUE parameters (services/simulator/physics.py RigModel), for the comparison "fitted calibration
    vs the best any calibration could do" on the same simulated trials through the same pipeline.

    tool_weight: the true orientation-dependent load plus the sensor's true bias (thermal drift off).
    hand_force: the true leakage of the hand wrench recovered from the wrist: the wrist reads
    hand + its tool weight + the drill-side load carried to it, so
    hand = wrist − bias − tool_weight_wrist − Ad(D→W)·(drill_minus_tool − leakage(hand)), solved by
    fixed-point iteration (leakage is a few per cent of the hand wrench). Slow (vectorised code on
    one sample) and meant for offline scoring, not the live service.
    """

    hand_variant = "true-parameters"
    has_hand_force = True

    def __init__(self, model: Any, iterations: int = 50) -> None:
        self.model = model
        self.iterations = iterations
        r = np.asarray(model.r_tip, dtype=float)
        if abs(r[0]) > 1e-12 or abs(r[1]) > 1e-12:
            raise ValueError("the oracle assumes the tip on the drill sensor's z axis (as the pipeline does)")
        self.tip_offset_m = float(r[2])
        p = model.params
        # a spherical burr's force passes through its centre: the oracle divides by that distance
        self.lever_arm_m = self.tip_offset_m - (p.burr_radius if p.burr_contact == "sphere" else 0.0)
        self.id = f"oracle-seed{model.seed}"
        self._bias = {s: np.asarray(model.bias(s, np.zeros(1)), dtype=float).reshape(-1, 6)[0] for s in ("drill", "wrist")}
        self.raw = b""
        # the robot's true mean report delay (a fixed latency plus, on average, half its jitter)
        self.pose_latency_s = float(p.pose_latency_s + p.pose_jitter_s / 2)

    def has_tool_weight(self, sensor: str) -> bool:
        return sensor in self._bias

    def tool_weight(self, sensor: str, roll: float, tilt: float) -> tuple[np.ndarray, bool]:
        w = self.model.true_tool_weight(sensor, np.array([roll]), np.array([tilt]))[0]
        return w + self._bias[sensor], False

    def inertial_load(self, sensor: str, roll: float, tilt: float, acc: Any) -> tuple[float, ...] | None:
        """The true d'Alembert load of the drill (the simulator's model of it: drill mass at its
        centre of mass, linear acceleration only); None on a rig simulated without inertia."""
        m = self.model
        if sensor != "drill" or not m.params.inertia:
            return None
        # what RigModel.loads adds with params.inertia: -m·R_dᵀa at the drill's centre of mass (the
        # full loads() costs ~1.7 ms a sample, this ~20 µs)
        Rd = m.drill_to_world(np.array([roll]), np.array([tilt]))[0]
        f = -m.params.drill_mass * (Rd.T @ np.asarray(acc, dtype=float).reshape(3))
        tau = np.cross(np.asarray(m.params.drill_com, dtype=float), f)
        return tuple(float(x) for x in (*f, *tau))

    def hand_force(self, wrist_raw6: Any, drill_minus_tool6: Any, roll: float, tilt: float) -> tuple[np.ndarray, bool]:
        m = self.model
        base = np.asarray(wrist_raw6, dtype=float) - self.tool_weight("wrist", roll, tilt)[0]
        dmt = np.asarray(drill_minus_tool6, dtype=float)
        leak = np.zeros(6)
        for _ in range(self.iterations):
            hand = base - m.Ad_wd @ (dmt - leak)
            new = m.leakage(hand[None, :])[0]
            done = float(np.abs(new - leak).max()) < 1e-12
            leak = new
            if done:
                break
        return leak, False

    def info(self) -> dict[str, Any]:
        return {"id": self.id, "kind": "oracle (simulator true parameters)", "tip_offset_m": self.tip_offset_m}
