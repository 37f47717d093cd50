"""The fused batch path and the per-sample path agree on a domain with the convex hull's half-spaces
(fsd_common.calibration.fused, MLPEval.gated, Domain.contains): the same samples go to the model
and to the fallback, and the same numbers come out, for MLP (with and without a linear part),
linear and stiffening models, with and without orientation features."""

from __future__ import annotations

import zlib
from typing import Any

import numpy as np
import pytest

from fsd_common.calibration.build import ArtifactBuilder
from fsd_common.calibration.handforce import (
    LinearLeakageRegressor,
    MLPLeakageRegressor,
    StiffeningLeakageRegressor,
)
from fsd_common.calibration.runtime import PhysicsEval
from fsd_common.compensation.pipeline import OUTSIDE_DOMAIN, batch_consistent, compensate, compensate_many
from services.calibration.handfit import model_domain


def _training(rng: np.random.Generator, n: int = 3000) -> np.ndarray:
    """Star-shaped hand wrenches (one axis at a time, both ways) at a few poses: a hull far from a box."""
    axis = rng.integers(6, size=n)
    mag = rng.uniform(-1.0, 1.0, n) * np.where(axis < 3, 5.0, 0.6)
    X = np.zeros((n, 8))
    X[np.arange(n), axis] = mag
    X[:, :6] += rng.normal(0.0, [0.05, 0.05, 0.05, 0.003, 0.003, 0.003], (n, 6))
    poses = rng.uniform(-0.3, 0.3, (4, 2))
    X[:, 6:] = poses[rng.integers(4, size=n)]
    return X


def _artifact(rng: np.random.Generator, kind: str, k: int) -> Any:
    X = _training(rng)
    Y = X[:, :6] @ rng.normal(0, 0.02, (6, 6)) + 0.1 * np.tanh(X[:, :6] @ rng.normal(0, 0.3, (6, 6)))
    if kind == "mlp":
        model: Any = MLPLeakageRegressor(hidden_layer_sizes=(8,), max_iter=30, exclude_trailing=k,
                                         residual=bool(rng.integers(2))).fit(X[::4], Y[::4])
    elif kind == "stiffening":
        model = StiffeningLeakageRegressor(exclude_trailing=2).fit(X, Y)
    else:
        model = LinearLeakageRegressor(exclude_trailing=k).fit(X, Y)
    b = ArtifactBuilder(tip_offset_m=0.12)
    zero = PhysicsEval(np.eye(3) * 0.3, np.array([0.0, 0.0, 0.04]), np.zeros(6))
    for s in ("drill", "wrist"):
        b.add_tool_weight(s, physics=zero, lo=(-1.0, -1.0), hi=(1.0, 1.0),
                          bernstein=(rng.normal(0, 0.01, (9, 6)), 2, [2] * 6))
    b.set_hand_force(variant="wrist-minus-drill", orientation=True, drill_to_wrist=np.eye(6) + rng.normal(0, 0.01, (6, 6)),
                     model=model, fallback=LinearLeakageRegressor(exclude_trailing=2).fit(X, Y),
                     domain=model_domain(X, k))  # the hull for every model here, the box alone too for linear ones
    return b.build(), X


@pytest.mark.parametrize(("kind", "k"), [("mlp", 0), ("mlp", 2), ("linear", 0), ("stiffening", 2)])
def test_the_fused_and_per_sample_paths_agree_on_a_hull_domain(kind: str, k: int) -> None:
    # a seed of its own per case, the same in every process (hash() of a str is salted per process,
    # which made this test pass or fail by run: 1 in 3 for stiffening-2)
    rng = np.random.default_rng(zlib.crc32(f"{kind}-{k}".encode()))
    art, X = _artifact(rng, kind, k)
    assert art.hand.domain.halfspaces is not None and art.fused("drill") is not None
    assert batch_consistent(art)
    n = 40
    idx = rng.integers(len(X), size=n)
    # half of them training-like (inside), half mixing two axes at full size (outside the star's hull)
    wr = X[idx, :6].copy()
    wr[n // 2:] = 0.9 * (X[idx[n // 2:], :6] + X[rng.integers(len(X), size=n - n // 2), :6])
    roll, tilt = X[idx, 6], X[idx, 7]
    drill = rng.normal(0, 0.02, (n, 6))
    base = np.array([art.tool_weight("wrist", r, t)[0] for r, t in zip(roll, tilt, strict=True)])
    tw = np.array([art.tool_weight("drill", r, t)[0] for r, t in zip(roll, tilt, strict=True)])
    wrist = [tuple(x) for x in (wr + base + (drill - tw) @ art.hand.adjoint.T).tolist()]  # features: exactly wr
    many = compensate_many([tuple(d) for d in drill.tolist()], roll.tolist(), tilt.tolist(), wrist, art)
    flags = [OUTSIDE_DOMAIN in m.flags for m in many]
    assert 0 < sum(flags) < n  # both outcomes are exercised, and the half-spaces decide for some
    dom = art.hand.domain
    x = np.column_stack([wr, roll, tilt])
    in_box = ((x >= dom.lo) & (x <= dom.hi)).all(axis=1)
    assert (in_box & ~dom.inside_hull(x)).any()
    assert flags == (~dom.contains_many(x)).tolist()
    for i, got in enumerate(many):
        one = compensate(tuple(drill[i].tolist()), float(roll[i]), float(tilt[i]), wrist[i], art)
        assert got.flags == one.flags, i
        assert got.wrench == pytest.approx(one.wrench, abs=1e-10, rel=1e-9), i
