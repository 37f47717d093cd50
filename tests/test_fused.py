"""The fused batch path (fsd_common.calibration.fused) gives what `compensate` gives per sample, for
the artifacts a calibration writes: Bernstein tool weights (one or two ranges), MLP (with or without
a linear part), linear and stiffening hand-force models, both variants, orientation features, a
Mahalanobis or a box-only domain, samples inside and outside it, re-zero offsets, overload."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fsd_common.calibration.artifact import build_artifact
from fsd_common.calibration.fused import FusedBatch
from fsd_common.compensation.pipeline import batch_consistent, compensate, compensate_many
from services.compensator.oracle import synthetic_artifact

SCALE = np.array([0.5, 0.5, 0.5, 0.02, 0.02, 0.02])


def make_artifact(rng: np.random.Generator, degree: int, same_range: bool, model: str, activation: str,
                  linear_part: bool, variant: str, orientation: bool, box_only: bool, width: float) -> Any:
    arrays: dict[str, np.ndarray] = {}
    tw: dict[str, Any] = {}
    for s, mass, (lo, hi) in (("drill", 0.3, ((-0.6, -0.5), (0.6, 0.5))),
                              ("wrist", 0.6, ((-0.6, -0.5), (0.6, 0.5)) if same_range else ((-0.7, -0.4), (0.5, 0.55)))):
        arrays[f"{s}_A"] = np.eye(3) * mass
        arrays[f"{s}_c"] = np.array([0.001, 0.0, 0.04])
        arrays[f"{s}_bias"] = rng.normal(0, 0.01, 6)
        arrays[f"{s}_coef"] = rng.normal(0, 1.0, ((degree + 1) ** 2, 6)) * SCALE
        tw[s] = {"kind": "bernstein", "degree": degree, "coef": f"{s}_coef", "lo": list(lo), "hi": list(hi),
                 "axis_degrees": [degree] * 6, "physics": {"A": f"{s}_A", "c": f"{s}_c", "bias": f"{s}_bias"}}
    nf = 8 if orientation else 6
    if model == "mlp":
        sizes = (nf, 16, 8, 6)
        for i in range(len(sizes) - 1):
            arrays[f"W{i}"] = rng.normal(0, 0.3, (sizes[i], sizes[i + 1]))
            arrays[f"b{i}"] = rng.normal(0, 0.1, sizes[i + 1])
        arrays |= {"xm": rng.normal(0, 0.5, nf), "xs": rng.uniform(0.5, 2.0, nf), "ym": rng.normal(0, 0.01, 6),
                   "ys": np.full(6, 0.01)}
        spec: dict[str, Any] = {"kind": "mlp", "weights": [f"W{i}" for i in range(3)], "biases": [f"b{i}" for i in range(3)],
                                "activation": activation, "x_mean": "xm", "x_scale": "xs", "y_mean": "ym", "y_scale": "ys"}
        if linear_part:
            arrays |= {"lW": rng.normal(0, 0.05, (nf, 6)), "lb": rng.normal(0, 0.01, 6)}
            spec |= {"linear_W": "lW", "linear_b": "lb"}
    else:
        arrays |= {"mW": rng.normal(0, 0.01, (6, nf)), "mb": rng.normal(0, 0.001, 6)}
        spec = {"kind": "linear", "W": "mW", "b": "mb"}
        if model == "stiffening":
            q, _ = np.linalg.qr(rng.normal(size=(6, 6)))
            arrays |= {"sq_frame": q, "sq_W": rng.normal(0, 1e-3, (6, 6))}
            spec |= {"squares_frame": "sq_frame", "squares_W": "sq_W"}
    lo = np.array([-width] * 3 + [-width / 10] * 3 + ([-1e6, -1e6] if orientation else []))
    arrays |= {"fW": rng.normal(0, 0.01, (6, nf)), "fb": np.zeros(6), "adj": np.eye(6) + rng.normal(0, 0.01, (6, 6)),
               "lo": lo, "hi": -lo, "mean": np.zeros(nf),
               "prec": np.zeros((nf, nf)) if box_only else _precision(rng, nf, width)}
    hand = {"variant": variant, "orientation_features": orientation, "features": [f"f{i}" for i in range(nf)],
            "drill_to_wrist": "adj", "model": spec, "fallback": {"kind": "linear", "W": "fW", "b": "fb"},
            "domain": {"lo": "lo", "hi": "hi", "mean": "mean", "precision": "prec", "threshold": 2.5}}
    return build_artifact({"tip_offset_m": 0.12, "tool_weight": tw, "hand_force": hand,
                           "reports": {"source": "tests/test_fused.py"}}, arrays)


def _precision(rng: np.random.Generator, nf: int, width: float) -> np.ndarray:
    """An ellipsoid that cuts into the box (threshold 2.5): each bound decides for some samples."""
    scale = np.array([width / 2] * 3 + [width / 20] * 3 + [1.0] * (nf - 6))
    c = np.eye(nf) + np.triu(rng.normal(0, 0.1, (nf, nf)), 1)
    p = c @ c.T / np.outer(scale, scale)
    if nf == 8:  # roll and tilt: no weight in the distance (as a fitted domain leaves them)
        p[6:, :] = p[:, 6:] = 0.0
    return p


def assert_same_as_per_sample(a: Any, drill: np.ndarray, roll: np.ndarray, tilt: np.ndarray,
                              wrist: list[tuple[float, ...]], offset: tuple[float, ...]) -> list[Any]:
    many = compensate_many([tuple(r) for r in drill.tolist()], roll.tolist(), tilt.tolist(), wrist, a, offset)
    for i, got in enumerate(many):
        one = compensate(tuple(drill[i].tolist()), float(roll[i]), float(tilt[i]), wrist[i], a, offset)
        assert got.flags == one.flags, i
        for field in ("force", "wrench", "tool_weight", "hand_force"):
            assert getattr(got, field) == pytest.approx(getattr(one, field), abs=1e-10, rel=1e-9), (i, field)
        assert all(type(x) is float for x in got.force + got.wrench + got.tool_weight + got.hand_force)
    return many


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31), degree=st.integers(1, 5), same_range=st.booleans(),
       model=st.sampled_from(["mlp", "linear", "stiffening"]), activation=st.sampled_from(["tanh", "relu", "logistic"]),
       linear_part=st.booleans(), variant=st.sampled_from(["wrist-change", "wrist-minus-drill"]),
       orientation=st.booleans(), box_only=st.booleans(), n=st.integers(1, 40), offset=st.booleans(),
       overload=st.booleans())
def test_the_fused_path_gives_what_compensate_gives_per_sample(seed, degree, same_range, model, activation,
                                                                linear_part, variant, orientation, box_only, n,
                                                                offset, overload):
    rng = np.random.default_rng(seed)
    a = make_artifact(rng, degree, same_range, model, activation, linear_part, variant, orientation, box_only,
                      width=20.0)
    fused = a.fused("drill")
    assert fused is not None
    roll = rng.uniform(-0.4, 0.4, n)  # inside both ranges: the fused path runs
    tilt = rng.uniform(-0.35, 0.35, n)
    drill = rng.normal(0, 2.0, (n, 6)) * [1, 1, 1, 0.02, 0.02, 0.02]
    if overload:
        drill[rng.integers(n), rng.integers(6)] = 40.0
    # wrist wrenches around the domain's edge: some samples inside it, some outside (the fallback)
    wrist = [tuple(x) for x in (rng.normal(0, 12.0, (n, 6)) * [1, 1, 1, 0.1, 0.1, 0.1]).tolist()]
    off = tuple(rng.normal(0, 0.01, 6).tolist()) if offset else (0.0,) * 6
    got = fused([tuple(r) for r in drill.tolist()], wrist, roll.tolist(), tilt.tolist(), off)
    assert got is not None  # it ran, and is what compensate_many returned:
    many = assert_same_as_per_sample(a, drill, roll, tilt, wrist, off)
    assert np.array_equal(np.array([m.wrench for m in many]), got[1])


def test_the_probes_exercise_both_outcomes_of_the_domain():
    """The property test above is only as good as its inputs: with its widths, its batches hold
    samples inside and outside the hand-force domain."""
    rng = np.random.default_rng(1)
    a = make_artifact(rng, 3, True, "mlp", "tanh", False, "wrist-change", False, False, width=20.0)
    n = 40
    roll, tilt = rng.uniform(-0.4, 0.4, n), rng.uniform(-0.35, 0.35, n)
    drill = rng.normal(0, 2.0, (n, 6)) * [1, 1, 1, 0.02, 0.02, 0.02]
    wrist = [tuple(x) for x in (rng.normal(0, 12.0, (n, 6)) * [1, 1, 1, 0.1, 0.1, 0.1]).tolist()]
    many = assert_same_as_per_sample(a, drill, roll, tilt, wrist, (0.0,) * 6)
    outside = np.array(["hand-outside-domain" in m.flags for m in many])
    assert 0 < outside.sum() < n
    # and each bound of the domain is the one that decides for some samples
    dom = a.hand
    x = np.array(wrist) - np.array([dom.wrist(r, t)[0] for r, t in zip(roll, tilt, strict=True)])
    in_box = ((x >= dom.domain.lo) & (x <= dom.domain.hi)).all(axis=1)
    in_ellipse = dom.domain.distance(x) <= dom.domain.threshold
    assert (in_box & ~in_ellipse).any() and (~in_box & in_ellipse).any()
    assert np.array_equal(outside, ~(in_box & in_ellipse))


def test_a_pose_outside_a_range_takes_the_general_path_with_its_extrapolation():
    a = synthetic_artifact(2)
    rng = np.random.default_rng(3)
    n = 12
    roll, tilt = rng.uniform(-0.4, 0.4, n), rng.uniform(-0.4, 0.4, n)
    roll[5] = 0.9  # beyond the ±0.6 rad calibrated range
    drill = rng.normal(0, 1.0, (n, 6)) * [1, 1, 1, 0.02, 0.02, 0.02]
    wrist = [tuple(x) for x in rng.normal(0, 1.0, (n, 6)).tolist()]
    assert a.fused("drill")([tuple(r) for r in drill.tolist()], wrist, roll.tolist(), tilt.tolist(), (0.0,) * 6) is None
    many = assert_same_as_per_sample(a, drill, roll, tilt, wrist, (0.0,) * 6)
    assert "extrapolated" in many[5].flags and "extrapolated" not in many[4].flags


def test_models_the_fused_path_does_not_cover_are_left_to_the_general_path(art_physics):
    assert FusedBatch.of(art_physics, "drill") is None  # a physics-only tool weight
    assert art_physics.fused("drill") is None and batch_consistent(art_physics)


@pytest.fixture
def art_physics():
    from services.compensator.oracle import LinearHand, RigidTool, physics_artifact

    return physics_artifact(RigidTool.of(0.3, (0.0, 0.0, 0.04)), tip_offset_m=0.12,
                            wrist=RigidTool.of(0.6, (0.0, 0.0, 0.03)), hand=LinearHand(W=np.eye(6) * 0.02))


def test_batch_consistent_runs_the_fused_path_and_refuses_it_when_it_disagrees():
    """The service's per-artifact guard must see the fused path: one that is off by a micronewton
    makes the artifact's batches go per sample."""
    a = synthetic_artifact(4)
    assert batch_consistent(a)
    real = a._fused["drill"]
    calls = []

    def off_by_a_little(*args):
        calls.append(1)
        got = real(*args)
        return None if got is None else (got[0], got[1] + 1e-6, *got[2:])

    a._fused["drill"] = off_by_a_little
    try:
        assert not batch_consistent(a)
        assert calls
    finally:
        a._fused["drill"] = real
