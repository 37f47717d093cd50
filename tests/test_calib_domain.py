"""The hand-force domain contains the region the hand-force trials covered (issue 28, item 1).

The training data come from a hand model of this file, not the simulator's: a surgeon guiding the
tool by admittance, who mostly twists the sleeve with little push (0.3-0.8 N·m about a random axis,
under 0.3 N of incidental force) and now and then pushes (1-6 N, a little twist), at a few poses
per trial. Held-out samples drawn inside that region (inside every feature's range and inside the
convex hull of the training samples, checked by linear programming) must never be flagged
`hand-outside-domain`, whatever the model; samples clearly outside it must be. The domain as it was
before (box without margin, Mahalanobis threshold at 1.05 x its 99.9th percentile) flags many of
the same inside samples: that is what the first test guards against.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linprog

from fsd_common.calibration.build import ArtifactBuilder
from fsd_common.calibration.handforce import LinearLeakageRegressor, MLPLeakageRegressor, fit_domain
from fsd_common.calibration.runtime import Domain, PhysicsEval
from fsd_common.compensation.pipeline import OUTSIDE_DOMAIN, compensate, compensate_rows
from services.calibration.handfit import BOX_ONLY, HandTrial, fit_fallback, fit_hand_force, model_domain

RATE = 250.0


def _bump(n: int) -> np.ndarray:
    """A raised-cosine press and release over n samples, 0 → 1 → 0."""
    return 0.5 * (1.0 - np.cos(2.0 * np.pi * np.arange(n) / max(n - 1, 1)))


GRIP = np.array([0.0, 0.03, -0.08])  # where the hand holds the sleeve, in the wrist sensor frame [m]


def guiding_trial(rng: np.random.Generator, *, poses: int = 3, pushes: int = 24, twist_s: float = 0.06,
                  twist_only: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(N, 6) hand wrench at the wrist [N, N·m] and (N, 2) pose [rad] of one trial of this file's
    hand, at `poses` (roll, tilt) poses. A calibration trial: `pushes` pushes at the grip (1-6 N in
    random directions, held 0.6-1.4 s; the torque at the wrist is GRIP x F plus the little twist a
    hand cannot help) and one quick twist (`twist_s` long) each way about each sleeve axis (0.3-0.8
    N·m, hardly any push), as an operator does them. A guiding trial (`twist_only`): the surgeon's
    hand while drilling, twists about the same axes held 0.6-1.4 s with little push."""
    pose_set = np.column_stack([rng.uniform(-0.35, 0.35, poses), rng.uniform(-0.3, 0.3, poses)])
    kinds = ["twist"] * (18 if twist_only else 6) + ([] if twist_only else ["push"] * pushes)
    rng.shuffle(kinds)
    W, P = [], []
    for k, kind in enumerate(kinds):
        v = rng.normal(size=3)
        v /= np.linalg.norm(v)
        if kind == "twist":
            u = np.zeros(3)
            u[k % 3] = 1.0 if (k // 3) % 2 == 0 else -1.0
            u = u + rng.normal(0.0, 0.1, 3)
            u /= np.linalg.norm(u)
            f, t = v * rng.uniform(0.0, 0.3), u * rng.uniform(0.3, 0.8)
            n = int(RATE * (rng.uniform(0.6, 1.4) if twist_only else twist_s))
        else:
            u = rng.normal(size=3)
            u /= np.linalg.norm(u)
            f, t = u * rng.uniform(1.0, 6.0), v * rng.uniform(0.0, 0.06)
            n = int(RATE * rng.uniform(0.6, 1.4))
        t = t + np.cross(GRIP, f)
        w = _bump(n)[:, None] * np.concatenate([f, t])
        rest = np.zeros((int(RATE * rng.uniform(0.2, 0.5)), 6))
        seg = np.vstack([w, rest])
        seg += rng.normal(0.0, [0.02, 0.02, 0.02, 0.0008, 0.0008, 0.0008], seg.shape)
        W.append(seg)
        P.append(np.repeat(pose_set[[k % poses]], len(seg), axis=0))
    return np.vstack(W), np.vstack(P)


def leakage(w: np.ndarray) -> np.ndarray:
    """This file's sleeve: a coupled, saturating share of the hand wrench (not the simulator's form)."""
    K = np.array([[0.02, 0.004, 0.0, 0.0, 0.03, 0.0], [0.0, 0.018, 0.003, -0.03, 0.0, 0.0],
                  [0.002, 0.0, 0.01, 0.0, 0.0, 0.01], [0.0, -0.0006, 0.0, 0.02, 0.0, 0.0],
                  [0.0007, 0.0, 0.0, 0.0, 0.022, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.015]])
    lin = w @ K.T
    return lin + 0.3 * np.tanh(3.0 * lin) * np.abs(lin)


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(28)
    trials = [guiding_trial(rng) for _ in range(3)]  # calibration: pushes and quick twists
    X = np.vstack([np.column_stack(t) for t in trials])  # (N, 8): wrench then roll, tilt
    held_w, held_p = guiding_trial(np.random.default_rng(2028), twist_only=True)  # guiding: held twists
    # the held-out trial at the training poses (a drilling pose the trials had)
    held_p = X[rng.integers(len(X), size=len(held_p)), 6:]
    return trials, X, np.column_stack([held_w, held_p])


def in_hull(points: np.ndarray, x: np.ndarray) -> bool:
    """x in the convex hull of `points` (rows): λ >= 0, Σλ = 1, pointsᵀλ = x is feasible."""
    n = len(points)
    res = linprog(np.zeros(n), A_eq=np.vstack([points.T, np.ones(n)]), b_eq=np.concatenate([x, [1.0]]),
                  bounds=(0, None), method="highs")
    return bool(res.status == 0)


def extreme_samples(X: np.ndarray, rng: np.random.Generator, n: int = 120) -> np.ndarray:
    """As large as the largest the trials had: the training samples furthest from the mean (by
    Mahalanobis distance), each moved 0-5 % of the way back to the mean (inside the hull: a convex
    combination of a sample and the mean)."""
    mean = X.mean(0)
    P = np.linalg.pinv(np.cov(X, rowvar=False))
    d = np.einsum("ij,jk,ik->i", X - mean, P, X - mean)
    top = X[np.argsort(d)[-n:]]
    return mean + rng.uniform(0.95, 1.0, (n, 1)) * (top - mean)


def inside_samples(X: np.ndarray, held: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Samples inside the training region: convex combinations of training samples (among them a
    twist at its peak scaled down, a twist with little push), the outermost training samples
    themselves, and the held-out trial's samples that lie in the hull of a subset of the training
    samples (so in the hull of all of them) and inside every feature's range."""
    out = [extreme_samples(X, rng), twist_like(X, rng)]
    twist = np.linalg.norm(X[:, 3:6], axis=1) > 0.25
    rest = np.linalg.norm(X[:, :6] / [1, 1, 1, 0.1, 0.1, 0.1], axis=1) < 0.1
    for _ in range(150):
        i = rng.choice(np.flatnonzero(twist))
        j = rng.choice(np.flatnonzero(rest & np.all(X[:, 6:] == X[i, 6:], axis=1)))
        a = rng.uniform(0.05, 1.0)
        out.append((a * X[i] + (1 - a) * X[j])[None, :])
    for _ in range(150):
        idx = rng.integers(len(X), size=3)
        lam = rng.dirichlet(np.full(3, 0.5))
        out.append((lam @ X[idx])[None, :])
    out.append(held_inside(X, held, rng))
    return np.vstack(out)


def held_inside(X: np.ndarray, held: np.ndarray, rng: np.random.Generator, n: int = 150) -> np.ndarray:
    """The held-out trial's samples (of n drawn) that lie inside every feature's training range and
    in the convex hull of the 2500 training samples furthest from the mean (a subset: so in the
    hull of all of them)."""
    z = np.linalg.norm((X - X.mean(0)) / X.std(0), axis=1)
    sub = X[np.argsort(z)[-2500:]]
    cand = held[rng.choice(len(held), size=n, replace=False)]
    lo, hi = X.min(0), X.max(0)
    kept = [c for c in cand if np.all((c >= lo) & (c <= hi)) and in_hull(sub, c)]
    assert len(kept) >= n // 5  # a good part of the held-out trial lies inside what the training covered
    return np.array(kept)


def twist_like(X: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Twists as the trials had them: each training sample with more than 0.25 N·m of twist (torque
    not explained by a push at the grip), moved 0-10 % of the way to a rest sample of its pose."""
    twist = np.linalg.norm(X[:, 3:6] - np.cross(GRIP, X[:, :3]), axis=1) > 0.25
    rest = np.linalg.norm(X[:, :6] / [1, 1, 1, 0.1, 0.1, 0.1], axis=1) < 0.1
    out = []
    for i in np.flatnonzero(twist):
        j = rng.choice(np.flatnonzero(rest & np.all(X[:, 6:] == X[i, 6:], axis=1)))
        a = rng.uniform(0.9, 1.0)
        out.append(a * X[i] + (1 - a) * X[j])
    return np.array(out)


def old_domain(X: np.ndarray) -> Domain:
    """The domain as it was fitted before: no margin, distance threshold 1.05 x its 99.9th percentile."""
    mean = X.mean(0)
    cov = np.cov(X, rowvar=False)
    cov = cov + np.eye(len(cov)) * float(np.trace(cov)) / len(cov) * 1e-9
    P = np.linalg.pinv(cov)
    d = np.sqrt(np.einsum("ij,jk,ik->i", X - mean, P, X - mean))
    return Domain(X.min(0), X.max(0), mean, P, 1.05 * float(np.quantile(d, 0.999)))


def test_no_sample_inside_the_training_region_is_outside_the_domain(data) -> None:
    _, X, held = data
    inside = inside_samples(X, held, np.random.default_rng(5))
    for k in (0, 2):  # with and without (roll, tilt) among the model's features
        for box_only in (False, True):
            dom = model_domain(X, k, box_only=box_only)
            flagged = ~dom.contains_many(inside)
            assert not flagged.any(), (k, box_only, int(flagged.sum()), inside[flagged][:3])
            assert all(dom.contains(x) for x in inside[::7])  # the per-sample test agrees
    # the test has teeth: the domain as it was turned away a good share of the twists the trials had
    twists = twist_like(X, np.random.default_rng(7))
    assert len(twists) > 100 and (~old_domain(X).contains_many(twists)).mean() > 0.05
    assert model_domain(X, 0).contains_many(twists).all()


def test_samples_clearly_outside_the_training_region_are_flagged(data) -> None:
    _, X, _ = data
    X = X[::6]  # every sixth sample: the hull checks below solve a linear program over all of them
    dom = model_domain(X, 0)
    lo, hi, mean = X.min(0), X.max(0), X.mean(0)
    fmax = np.abs(X[:, :3]).max()
    tmax = np.abs(X[:, 3:6]).max()
    far = []
    for axis in range(6):  # 1.5 x the largest push or twist on each axis, at a trained pose
        x = mean.copy()
        x[axis] = 1.5 * (fmax if axis < 3 else tmax)
        far.append(x)
    # a full twist with a full push at once: the trials had one or the other, never both
    both = mean.copy()
    both[0], both[4] = 0.9 * hi[0], 0.9 * hi[4]
    assert not in_hull(X, mean + (both - mean) / 1.3)
    far.append(both)
    far.append(np.concatenate([np.zeros(6), [hi[6] + 0.3, mean[7]]]))  # a pose no trial had
    far = np.array(far)
    assert not dom.contains_many(far).any()
    assert not any(dom.contains(x) for x in far)
    # every feature near an extreme at once
    rng = np.random.default_rng(9)
    corners = mean + 0.9 * np.where(rng.random((50, 8)) < 0.5, lo - mean, hi - mean)
    assert not dom.contains_many(corners).any()
    # points of the box well outside the hull (still outside it when brought a third of the way
    # back to the mean): the half-spaces approximate the hull from outside, so nearly all, not all
    box = lo + (hi - lo) * rng.random((60, 8))
    shrunk = np.array([x for x in box if not in_hull(X, mean + (x - mean) / 1.5)])
    assert len(shrunk) > 40
    assert (~dom.contains_many(shrunk)).mean() >= 0.9


def _flat_tool(builder: ArtifactBuilder) -> None:
    """Zero tool weights over a range wider than every pose here: the wrist change is the wrist reading."""
    zero = PhysicsEval(np.zeros((3, 3)), np.zeros(3), np.zeros(6))
    for s in ("drill", "wrist"):
        builder.add_tool_weight(s, physics=zero, lo=(-1.0, -1.0), hi=(1.0, 1.0),
                                bernstein=(np.zeros((9, 6)), 2, [2] * 6))


@pytest.fixture(scope="module")
def inside(data):
    _, X, held = data
    return inside_samples(X, held, np.random.default_rng(6))


@pytest.mark.parametrize("orientation_used", [True, False])
def test_the_artifact_keeps_the_model_wherever_the_trials_went(data, inside, orientation_used) -> None:
    """Through the file and every path the compensator takes (per sample, batch, fused batch), an
    MLP's domain flags none of the inside samples and all of the clearly outside ones."""
    _, X, _ = data
    k = 0 if orientation_used else 2
    Y = leakage(X[:, :6])
    mlp = MLPLeakageRegressor(hidden_layer_sizes=(16,), alpha=1e-2, residual=True, max_iter=60,
                              exclude_trailing=k).fit(X[::20], Y[::20])
    fallback = LinearLeakageRegressor(exclude_trailing=2).fit(X, Y)
    b = ArtifactBuilder(tip_offset_m=0.12)
    _flat_tool(b)
    b.set_hand_force(variant="wrist-change", orientation=True, drill_to_wrist=np.eye(6), model=mlp,
                     fallback=fallback, domain=model_domain(X, k))
    art = b.build()
    assert art.hand.domain.halfspaces is not None
    far = np.vstack([X.mean(0) + 2.0 * (X[np.argmax(X[:, 3])] - X.mean(0)),
                     np.concatenate([[6.0, 0, 0, 0, 0.7, 0], X[0, 6:]])])
    for sample, want_outside in ((inside, False), (far, True)):
        n = len(sample)
        wrist = [tuple(r) for r in sample[:, :6].tolist()]
        drill = [(0.0,) * 6] * n
        rows = compensate_rows(drill, sample[:, 6], sample[:, 7], wrist, art)
        _, ex = art.hand_force_many(sample[:, :6], np.zeros((n, 6)), sample[:, 6], sample[:, 7])
        assert [OUTSIDE_DOMAIN in f for f in rows.flags] == [want_outside] * n
        assert ex.tolist() == [want_outside] * n
        for i in range(0, n, max(1, n // 40)):
            one = compensate(drill[i], float(sample[i, 6]), float(sample[i, 7]), wrist[i], art)
            assert (OUTSIDE_DOMAIN in one.flags) == want_outside, i


def saturating(w: np.ndarray) -> np.ndarray:
    """A sleeve whose share of the hand wrench falls off as it is loaded harder (it slips)."""
    lin = w @ (0.02 * np.eye(6) + 0.004 * np.eye(6, k=1)).T
    scale = np.array([6.0, 6.0, 6.0, 0.8, 0.8, 0.8])
    return lin / (1.0 + 0.8 * np.abs(w / scale))


def test_the_fallback_is_fitted_for_the_samples_outside_the_domain(data) -> None:
    """fit_fallback scores its candidates on the samples each fold's training does not cover, the
    ones a fallback answers: here (each trial at its own poses with its own small drift, a leakage
    that flattens at large wrenches and does not depend on the pose) mostly the other trials' poses. The map it fits for
    them leaves (roll, tilt) out, and at a pose and wrenches no trial had it is closer to the truth
    than the raw linear map (orientation included, every sample alike)."""
    trials, _, _ = data
    rng = np.random.default_rng(3)
    X = np.vstack([np.column_stack(t) for t in trials])
    groups = np.concatenate([np.full(len(t[0]), g) for g, t in enumerate(trials)])
    # each trial's drill sensor drifted a little (thermally) since its re-zero: an offset per trial,
    # which a map with (roll, tilt) ties to that trial's poses
    drift = rng.normal(0, 0.03, (3, 6)) * [1, 1, 1, 0.02, 0.02, 0.02]
    Y = saturating(X[:, :6]) + drift[groups] + rng.normal(0, 1e-3, (len(X), 6)) * [1, 1, 1, 0.01, 0.01, 0.01]
    est, rep = fit_fallback(X, Y, groups, 3, ("fz", "tx", "ty"))
    assert rep["scored_on"].startswith("held-out fold samples outside") and rep["outside_samples"] >= 50
    assert rep["params"]["exclude_trailing"] == 2 and rep["extrapolates_sanely"]
    best = min(c["cv_criterion_relative_rmse"] for c in rep["candidates"])
    assert rep["cv_criterion_relative_rmse"] <= 1.01 * best
    plain = LinearLeakageRegressor(alpha=1e-6).fit(X, Y)  # the raw linear map
    w, p = guiding_trial(np.random.default_rng(77), pushes=30)
    w = 1.4 * w  # beyond every push and twist the trials had
    p = np.tile([0.6, -0.55], (len(w), 1))  # at a pose no trial had
    Xn = np.column_stack([w, p])
    out = ~model_domain(X, 0).contains_many(Xn)
    assert out.mean() > 0.05
    err = [float(np.sqrt(np.mean((saturating(w[out]) - m.predict(Xn[out]))[:, [2, 3, 4]] ** 2))) for m in (est, plain)]
    assert err[0] < 0.8 * err[1], err


def test_the_fit_stores_the_fitted_fallback_and_reports_each_trials_share(data) -> None:
    trials, _, _ = data
    hts = []
    for i, (w, p) in enumerate(trials):
        hts.append(HandTrial(f"t{i}", leakage(w), w, p[:, 0], p[:, 1]))
    quick = {"linear": {"alpha": (1e-6,)}, "mlp": {"hidden_layer_sizes": ((16,),), "alpha": (1e-2,),
                                                      "residual": (True,), "max_iter": (150,), "exclude_trailing": (2,)}}
    fit, rep = fit_hand_force(hts, drill_to_wrist=np.eye(6), models=("linear", "mlp"), variants=("wrist-change",),
                              grids=quick, max_samples=1500)
    assert rep["fallback"]["scored_on"] and "params" in rep["fallback"]
    assert fit.fallback.get_params()["alpha"] == rep["fallback"]["params"]["alpha"]
    row = rep["table1"]["wrist-change"][fit.kind]
    assert set(row["heldout_inside_by_trial"]) == set(rep["heldout_trials"])
    assert rep["domain"]["heldout_inside_by_trial"] == row["heldout_inside_by_trial"]
    # held-out trials of the same hand at the same poses: hardly anything outside the domain
    assert min(row["heldout_inside_by_trial"].values()) > 0.9
    assert ("linear" in BOX_ONLY) and rep["domain"]["halfspaces"] == (0 if fit.kind in BOX_ONLY else
                                                                      len(fit.domain.halfspaces[0]))
    assert fit_domain(np.vstack([t.dw for t in hts])).halfspaces is not None
