"""Hand-force calibration on plain arrays: features, grouped grid search, Table 1, selection, domain.

Per hand-force trial (no contact): the drill residual after tool-weight removal is the target; the
wrist change from its no-hand baseline (and, in the `wrist-minus-drill` variant, minus the drill
residual carried to the wrist frame) plus (roll, tilt) are the features (`handforce.hand_features`).
Each model kind is tuned by `GridSearchCV` with `GroupKFold` over the TRAINING trials (no trial in
both a fold's train and test part), refitted on all training trials and scored on the disjoint
held-out trials. Held-out trials are chosen as those least covered by the others (largest fraction
of samples outside the domain of the remaining trials), so they include poses and force levels the
training never saw. A model is used inside its training domain only (`fit_domain`: the region the
training trials covered, their convex hull with a margin); outside it a linear fallback fitted for
those samples (`fit_fallback`) takes over, and Table 1 reports both the raw models and that
deployed behaviour.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np
from sklearn.model_selection import GridSearchCV, GroupKFold

from fsd_common.calibration.handforce import (
    AXES,
    DOMAIN_MARGIN,
    ESTIMATORS,
    MODELS,
    LinearLeakageRegressor,
    fit_domain,
    hand_features,
)
from fsd_common.calibration.runtime import Domain
from services.calibration.tooldata import CalibrationInputError

Progress = Callable[[str], None]
CRITERION_AXES = ("fz", "tx", "ty")
# within this many points of CV criterion the wrist-minus-drill variant is preferred: no-contact trials
# cannot show what the wrist-change variant costs in contact (it takes part of the tip force for
# leakage), so a small CV edge of it is no reason to take it (a 1.4-point edge, from a different
# choice of held-out trials, cost the oracle comparison's egg-point twice its error)
VARIANT_BAND = 2.0

# modest grids: a minute on 2 cores (docs/calibration.md); `exclude_trailing` 2 drops (roll, tilt).
# Read-only (module constants, not state): pass your own mapping to fit_hand_force to change them.
GRIDS: Mapping[str, Mapping[str, tuple[Any, ...]]] = MappingProxyType({
    "linear": MappingProxyType({"alpha": (1e-6, 1e-2), "exclude_trailing": (0, 2)}),
    "stiffening": MappingProxyType({"alpha": (1e-6, 1e-2), "exclude_trailing": (2,)}),
    "forest": MappingProxyType({"n_estimators": (60,), "max_depth": (8, 14), "min_samples_leaf": (5,),
                                "exclude_trailing": (0, 2)}),
    "mlp": MappingProxyType({"hidden_layer_sizes": ((16,), (32, 32)), "alpha": (1e-2,), "residual": (False, True),
                             "max_iter": (300,), "exclude_trailing": (0, 2)}),
})
# two candidates per model, for `fsd demo` (a real search that fits its five minutes): the
# regularisation of the linear model, the forest's depth, the MLP's size
REDUCED_GRIDS: Mapping[str, Mapping[str, tuple[Any, ...]]] = MappingProxyType({
    "linear": MappingProxyType({"alpha": (1e-6, 1e-2)}),
    "stiffening": MappingProxyType({"alpha": (1e-6, 1e-2), "exclude_trailing": (2,)}),
    "forest": MappingProxyType({"n_estimators": (30,), "max_depth": (8, 14), "exclude_trailing": (2,)}),
    "mlp": MappingProxyType({"hidden_layer_sizes": ((16,), (32, 32)), "alpha": (1e-2,), "residual": (True,),
                             "max_iter": (200,), "exclude_trailing": (2,)}),
})
QUICK_GRIDS: Mapping[str, Mapping[str, tuple[Any, ...]]] = MappingProxyType({
    "linear": MappingProxyType({"alpha": (1e-6,)}),
    "stiffening": MappingProxyType({"alpha": (1e-6,), "exclude_trailing": (2,)}),
    "forest": MappingProxyType({"n_estimators": (30,), "max_depth": (10,), "exclude_trailing": (2,)}),
    "mlp": MappingProxyType({"hidden_layer_sizes": ((16,),), "alpha": (1e-2,), "residual": (True,),
                             "max_iter": (200,), "exclude_trailing": (2,)}),
})


@dataclass
class HandTrial:
    """One hand-force trial on the drill timeline: target y (N,6), wrist change dw (N,6), pose."""

    trial: str
    y: np.ndarray
    dw: np.ndarray
    roll: np.ndarray
    tilt: np.ndarray
    truth_leakage: np.ndarray | None = None

    def decimate(self, max_samples: int) -> HandTrial:
        if len(self.y) <= max_samples:
            return self
        i = np.linspace(0, len(self.y) - 1, max_samples).round().astype(int)
        return HandTrial(self.trial, self.y[i], self.dw[i], self.roll[i], self.tilt[i],
                         None if self.truth_leakage is None else self.truth_leakage[i])


def split_by_coverage(trials: Sequence[HandTrial], n_test: int | None = None) -> tuple[list[int], list[int], list[float]]:
    """Indices of training and held-out trials: held out are the `n_test` (default ⌈n/3⌉) trials
    with the largest fraction of samples outside the domain of all the other trials."""
    n = len(trials)
    if n < 2:
        raise CalibrationInputError("hand-force calibration needs at least two trials (train and held-out)")
    k = max(1, -(-n // 3)) if n_test is None else n_test
    novelty = []
    for i in range(n):
        rest = np.concatenate([_raw_x(t) for j, t in enumerate(trials) if j != i])
        dom = fit_domain(rest)
        novelty.append(float(1.0 - dom.contains_many(_raw_x(trials[i])).mean()))
    order = sorted(range(n), key=lambda i: (-novelty[i], i))
    test = sorted(order[:k])
    return [i for i in range(n) if i not in test], test, novelty


def _raw_x(t: HandTrial) -> np.ndarray:
    return np.column_stack([t.dw, t.roll, t.tilt])


def _features(t: HandTrial, variant: str, Ad: np.ndarray) -> np.ndarray:
    return hand_features(t.dw, t.y, t.roll, t.tilt, variant=variant, orientation=True, drill_to_wrist=Ad)


def improvement(y: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """Percent improvement in RMSE per axis: 100 (1 - RMSE(y - pred) / RMSE(y))."""
    before = np.sqrt(np.mean(y**2, axis=0))
    after = np.sqrt(np.mean((y - pred) ** 2, axis=0))
    return 100.0 * (1.0 - after / np.where(before > 0, before, np.inf))


def criterion_scorer(axes: Sequence[str]) -> Callable[[Any, np.ndarray, np.ndarray], float]:
    """CV score: minus the mean over `axes` of RMSE / RMS(target) (scale-free, higher is better)."""
    idx = [AXES.index(a) for a in axes]

    def score(est: Any, X: np.ndarray, y: np.ndarray) -> float:
        r = y - est.predict(X)
        return -float(np.mean(np.sqrt(np.mean(r[:, idx] ** 2, axis=0)) / np.maximum(np.sqrt(np.mean(y[:, idx] ** 2, axis=0)), 1e-15)))

    return score


@dataclass
class HandFit:
    variant: str
    kind: str
    model: Any
    fallback: LinearLeakageRegressor
    domain: Domain
    report: dict[str, Any]


def fit_hand_force(trials: Sequence[HandTrial], *, drill_to_wrist: np.ndarray, variants: Sequence[str] = ("wrist-change", "wrist-minus-drill"),
                   models: Sequence[str] = MODELS, grids: Mapping[str, Mapping[str, Sequence[Any]]] | None = None,
                   test: Sequence[int] | None = None, criterion: Sequence[str] = CRITERION_AXES, select_variant: str = "auto",
                   max_samples: int = 2000, n_jobs: int = 1, random_state: int = 0,
                   progress: Progress = lambda s: None) -> tuple[HandFit, dict[str, Any]]:
    """Tune, score and select; returns the selected fit and the full report (Table 1 and more).

    BLAS is limited to one thread while fitting: small dense problems on a shared 2-core machine
    run ~10x slower with two contending BLAS threads (parallelism, if any, comes from n_jobs)."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        return _fit_hand_force(trials, drill_to_wrist=drill_to_wrist, variants=variants, models=models, grids=grids,
                               test=test, criterion=criterion, select_variant=select_variant,
                               max_samples=max_samples, n_jobs=n_jobs, random_state=random_state, progress=progress)


def _fit_hand_force(trials: Sequence[HandTrial], *, drill_to_wrist: np.ndarray, variants: Sequence[str],
                    models: Sequence[str], grids: Mapping[str, Mapping[str, Sequence[Any]]] | None, test: Sequence[int] | None,
                    criterion: Sequence[str], select_variant: str, max_samples: int, n_jobs: int, random_state: int,
                    progress: Progress) -> tuple[HandFit, dict[str, Any]]:
    grids = grids or GRIDS
    if "linear" not in models:
        models = ("linear", *models)  # the fallback is always fitted
    trials = [t.decimate(max_samples) for t in trials]
    if test is None:
        train_idx, test_idx, novelty = split_by_coverage(trials)
    else:
        test_idx = sorted(set(test))
        train_idx = [i for i in range(len(trials)) if i not in test_idx]
        novelty = [float("nan")] * len(trials)
    if not train_idx or not test_idx:
        raise CalibrationInputError("need at least one training and one held-out hand-force trial")
    train = [trials[i] for i in train_idx]
    heldout = [trials[i] for i in test_idx]
    groups = np.concatenate([np.full(len(t.y), i) for i, t in enumerate(train)])
    n_splits = min(5, len(train))
    if n_splits < 2:  # one training trial: contiguous segments of it, dealt round-robin
        groups = (np.minimum(np.arange(len(groups)) * 20 // len(groups), 19)) % 4
        n_splits = 4
    Y = np.concatenate([t.y for t in train])
    scorer = criterion_scorer(criterion)
    crit_idx = [AXES.index(a) for a in criterion]
    results: dict[str, dict[str, Any]] = {}
    fitted: dict[tuple[str, str], Any] = {}
    domains: dict[tuple[str, str], Domain] = {}
    fallbacks: dict[str, LinearLeakageRegressor] = {}
    fallback_reports: dict[str, dict[str, Any]] = {}
    total = len(variants) * len(models)
    step = 0
    for variant in variants:
        X = np.concatenate([_features(t, variant, drill_to_wrist) for t in train])
        fallbacks[variant], fallback_reports[variant] = fit_fallback(X, Y, groups, n_splits, criterion)
        progress(f"[hand-force] {variant} / fallback: linear {fallback_reports[variant]['params']}, scored on "
                 f"{fallback_reports[variant]['scored_on']}")
        for kind in models:
            step += 1
            grid = {k: list(v) for k, v in grids.get(kind, {}).items()}
            n_cand = int(np.prod([len(v) for v in grid.values()])) if grid else 1
            progress(f"[hand-force {step}/{total}] {variant} / {kind}: {n_cand} candidate(s) × {n_splits} grouped folds")
            base = ESTIMATORS[kind]()
            if "random_state" in base.get_params():
                base.set_params(random_state=random_state)
            if "drill_from_wrist" in base.get_params():  # the stiffening model's squares: in the drill frame
                base.set_params(drill_from_wrist=np.linalg.inv(drill_to_wrist))
            gs = GridSearchCV(base, grid, scoring=scorer, cv=GroupKFold(n_splits=n_splits), n_jobs=n_jobs,
                              refit=True, error_score="raise")
            gs.fit(X, Y, groups=groups)
            fitted[(variant, kind)] = gs.best_estimator_
            domains[(variant, kind)] = model_domain(X, int(gs.best_estimator_.get_params().get("exclude_trailing", 0)),
                                                    box_only=kind in BOX_ONLY)
            results.setdefault(variant, {})[kind] = {
                "best_params": _jsonable(gs.best_params_), "cv_score": float(gs.best_score_),
                # the same scale as Table 1 (percent RMSE improvement over the criterion axes), but
                # from the grouped CV on the training trials: what the model is selected by
                "cv_criterion_pct": 100.0 * (1.0 + float(gs.best_score_)),
                "cv_folds": int(n_splits), "candidates": n_cand,
            }
            progress(f"    best {gs.best_params_} (CV criterion {-gs.best_score_:.3f} of target RMS)")
    # --- scoring on held-out trials --------------------------------------------------------------
    table: dict[str, dict[str, Any]] = {}
    for variant in variants:
        train_box = fit_domain(np.concatenate([_features(t, variant, drill_to_wrist) for t in train]), margin=0.0,
                               hull=False)
        train_box = Domain(train_box.lo, train_box.hi, train_box.mean, np.zeros_like(train_box.precision), 1.0)
        lin = fallbacks[variant]
        for kind in models:
            est = fitted[(variant, kind)]
            per_trial, per_trial_dep, inside_err, outside_err, frac_in = [], [], [], [], []
            in_range_out: list[float] = []
            truth_err: list[np.ndarray] = []
            for t in heldout:
                Xt = _features(t, variant, drill_to_wrist)
                pred = est.predict(Xt)
                inside = domains[(variant, kind)].contains_many(Xt)
                dep = np.where(inside[:, None], pred, lin.predict(Xt))
                per_trial.append(improvement(t.y, pred))
                per_trial_dep.append(improvement(t.y, dep))
                frac_in.append(float(inside.mean()))
                in_range = train_box.contains_many(Xt)
                in_range_out.append(float((in_range & ~inside).mean()))
                r = t.y - pred
                if inside.any():
                    inside_err.append(np.sqrt(np.mean(r[inside] ** 2, axis=0)))
                if (~inside).any():
                    outside_err.append(np.sqrt(np.mean(r[~inside] ** 2, axis=0)))
                if t.truth_leakage is not None:
                    truth_err.append(np.sqrt(np.mean((dep - t.truth_leakage) ** 2, axis=0))
                                     / np.maximum(np.sqrt(np.mean(t.truth_leakage**2, axis=0)), 1e-15))
            imp = np.mean(per_trial, axis=0)
            imp_dep = np.mean(per_trial_dep, axis=0)
            table.setdefault(variant, {})[kind] = {
                "improvement_pct": [float(v) for v in imp],
                "deployed_improvement_pct": [float(v) for v in imp_dep],
                "criterion_pct": float(np.mean(imp[crit_idx])),
                "deployed_criterion_pct": float(np.mean(imp_dep[crit_idx])),
                "heldout_inside_fraction": float(np.mean(frac_in)),
                "heldout_inside_by_trial": {t.trial: f for t, f in zip(heldout, frac_in, strict=True)},
                # inside every feature's training range (no margin) yet outside the domain: a
                # combination of features the training did not cover
                "heldout_in_range_outside_fraction": float(np.mean(in_range_out)),
                "rmse_inside_domain": None if not inside_err else [float(v) for v in np.mean(inside_err, axis=0)],
                "rmse_outside_domain": None if not outside_err else [float(v) for v in np.mean(outside_err, axis=0)],
                "deployed_truth_relative_error": (None if len(truth_err) != len(heldout)
                                                  else [float(v) for v in np.mean(truth_err, axis=0)]),
                **results[variant][kind],
            }
    # --- selection -------------------------------------------------------------------------------
    cands = [(v, k) for v in variants for k in models]
    if select_variant != "auto":
        cands = [(v, k) for v, k in cands if v == select_variant]
    # selected by the inner (grouped) CV on the training trials only: the held-out trials Table 1
    # reports never choose the model they score
    best_score = max(table[v][k]["cv_criterion_pct"] for v, k in cands)
    # the variants score alike on no-contact trials; within VARIANT_BAND points prefer wrist-minus-drill (it keeps
    # tip force out of the features), then the best model of that variant (ties of 0.1 point: simpler)
    simple = {"linear": 0, "stiffening": 1, "mlp": 2, "forest": 3}
    near = [(v, k) for v, k in cands if table[v][k]["cv_criterion_pct"] >= best_score - VARIANT_BAND]
    variant = "wrist-minus-drill" if any(v == "wrist-minus-drill" for v, _ in near) else near[0][0]
    top = max(table[variant][k]["cv_criterion_pct"] for v, k in cands if v == variant)
    kind = min((k for v, k in cands if v == variant and table[v][k]["cv_criterion_pct"] >= top - 0.1),
               key=lambda k: simple.get(k, 9))
    before = [float(v) for v in np.mean([np.sqrt(np.mean(t.y**2, axis=0)) for t in heldout], axis=0)]
    truth = None
    if all(t.truth_leakage is not None for t in heldout):
        est = fitted[(variant, kind)]
        errs = []
        for t in heldout:
            leak = t.truth_leakage
            assert leak is not None  # all() above
            Xt = _features(t, variant, drill_to_wrist)
            inside = domains[(variant, kind)].contains_many(Xt)
            dep = np.where(inside[:, None], est.predict(Xt), fallbacks[variant].predict(Xt))
            errs.append(np.sqrt(np.mean((dep - leak) ** 2, axis=0)) / np.maximum(
                np.sqrt(np.mean(leak**2, axis=0)), 1e-15))
        truth = [float(v) for v in np.mean(errs, axis=0)]
    report = {
        "train_trials": [t.trial for t in train], "heldout_trials": [t.trial for t in heldout],
        "heldout_choice": "given" if test is not None else "least covered by the other trials' domain",
        "novelty": {t.trial: (nv if np.isfinite(nv) else None) for t, nv in zip(trials, novelty, strict=True)},
        "criterion": {"axes": list(criterion), "rule": "highest mean percent RMSE improvement over these axes in "
                      "the grouped cross-validation on the training trials (cv_criterion_pct; the held-out trials "
                      f"of Table 1 play no part); within {VARIANT_BAND:g} points prefer the wrist-minus-drill variant; "
                      "within 0.1 "
                      "point the simpler model (linear < stiffening < mlp < forest)"},
        "selected": {"variant": variant, "model": kind},
        "fallback": fallback_reports[variant] | {"rule": "a ridge map fitted for the samples outside the domain: "
                                                  "grouped CV scored on the test folds' samples outside their "
                                                  "training folds' domain (handfit.fit_fallback)"},
        "domain": {"rule": "per-feature training range, Mahalanobis distance up to the largest training distance "
                           "and the convex hull's supporting half-spaces, each widened by the margin "
                           "(handforce.fit_domain)" + ("; the box alone for a model linear in its parameters"
                                                      if kind in BOX_ONLY else ""),
                   "margin": DOMAIN_MARGIN,
                   "halfspaces": _n_halfspaces(domains[(variant, kind)]),
                   "heldout_inside_by_trial": table[variant][kind]["heldout_inside_by_trial"]},
        "heldout_rmse_before": before,
        "table1": table, "axes": list(AXES),
        "truth_relative_error": truth,
        "truth_note": None if truth is None else "simulated trials: RMSE of the selected model (as deployed) "
                      "against the simulator's true leakage, over the RMS of that leakage, per axis",
        "samples": {"train": int(len(Y)), "heldout": int(sum(len(t.y) for t in heldout))},
    }
    return HandFit(variant, kind, fitted[(variant, kind)], fallbacks[variant], domains[(variant, kind)],
                   report), report


def rotated_table1(trials: Sequence[HandTrial], *, drill_to_wrist: np.ndarray, progress: Progress = lambda s: None,
                   **kwargs: Any) -> dict[str, Any]:
    """Table 1 as a reviewer asks for it: every trial held out once, the models tuned (grouped CV)
    on the others each time, the deployed percent improvement per axis as mean ± sd over the
    rotations. The deployed model is not one of these fits: they only estimate how well the
    procedure generalises to a trial it has not seen."""
    from threadpoolctl import threadpool_limits

    per: dict[tuple[str, str], list[list[float]]] = {}
    crit: dict[tuple[str, str], list[float]] = {}
    held = []
    for i in range(len(trials)):
        progress(f"[Table 1 rotation {i + 1}/{len(trials)}] holding out {trials[i].trial}")
        with threadpool_limits(limits=1):
            _, rep = _fit_hand_force(trials, drill_to_wrist=drill_to_wrist, test=[i], progress=lambda s: None,
                                     **kwargs)
        held.append(trials[i].trial)
        for variant, rows in rep["table1"].items():
            for kind, r in rows.items():
                per.setdefault((variant, kind), []).append(r["deployed_improvement_pct"])
                crit.setdefault((variant, kind), []).append(r["deployed_criterion_pct"])
    out: dict[str, Any] = {"rotations": len(held), "heldout_trials": held, "table": {}}
    for (variant, kind), vals in per.items():
        a = np.asarray(vals, dtype=float)
        out["table"].setdefault(variant, {})[kind] = {
            "mean_pct": [float(v) for v in a.mean(axis=0)],
            "sd_pct": [float(v) for v in (a.std(axis=0, ddof=1) if len(a) > 1 else np.zeros(a.shape[1]))],
            "criterion_mean_pct": float(np.mean(crit[(variant, kind)])),
            "criterion_sd_pct": float(np.std(crit[(variant, kind)], ddof=1)) if len(a) > 1 else 0.0,
        }
    return out


def rotated_table1_markdown(rot: dict[str, Any]) -> str:
    lines = [f"**Table 1, rotated** (each of {rot['rotations']} trials held out once, tuning redone on the "
             "others; deployed improvement, mean ± sd)\n",
             "| variant | model | fx | fy | fz | τx | τy | τz | criterion |", "|---|---|---|---|---|---|---|---|---|"]
    for variant, rows in rot["table"].items():
        for kind, r in rows.items():
            cells = " | ".join(f"{m:.1f} ± {s:.1f}%" for m, s in zip(r["mean_pct"], r["sd_pct"], strict=True))
            lines.append(f"| {variant} | {kind} | {cells} | {r['criterion_mean_pct']:.1f} ± {r['criterion_sd_pct']:.1f}% |")
    return "\n".join(lines) + "\n"


# models linear in their parameters: within the per-feature ranges of their training data their error
# is bounded by their coefficients' error times the features (squared, for the stiffening terms), with
# no combination of features where they can do something else; a forest or an MLP has such regions
# off the training data, which the distance and the hull's half-spaces are there to catch
BOX_ONLY = frozenset({"linear", "stiffening"})


def model_domain(X: np.ndarray, exclude_trailing: int = 0, *, box_only: bool = False) -> Domain:
    """The training domain over the features a model uses (`fit_domain`: per-feature ranges, the
    distance and the hull's half-spaces, each with a margin); ignored trailing features (roll,
    tilt) get wide bounds and no weight in the distance or the half-spaces, so they never flag a
    sample. `box_only`: the per-feature ranges alone (see BOX_ONLY)."""
    k = int(exclude_trailing)
    f = X.shape[1]
    d = fit_domain(X[:, : f - k], hull=not box_only) if k else fit_domain(X, hull=not box_only)
    P = np.zeros((f, f))
    if not box_only:
        P[: f - k, : f - k] = d.precision
    hs = None
    if d.halfspaces is not None:
        A, c = d.halfspaces
        hs = (np.hstack([A, np.zeros((len(A), k))]), c)
    if k == 0:
        return Domain(d.lo, d.hi, d.mean, P, d.threshold, hs)
    wide = np.full(k, 1e6)
    return Domain(np.concatenate([d.lo, -wide]), np.concatenate([d.hi, wide]),
                  np.concatenate([d.mean, X[:, f - k:].mean(axis=0)]), P, d.threshold, hs)


# the fallback's candidates: ridge maps, with and without (roll, tilt) (`exclude_trailing` 2), fitted
# on equal samples or leaning toward the largest wrenches (`outer_weight`); scored on what a fallback
# is for (see fit_fallback)
FALLBACK_GRID: Mapping[str, tuple[Any, ...]] = MappingProxyType({"alpha": (1e-6, 1e-2),
                                                                 "exclude_trailing": (0, 2),
                                                                 "outer_weight": (0.0, 1.0, 4.0)})
FALLBACK_MIN_OUTSIDE = 50  # fewer held-out-fold samples outside their training folds' domain: score on all


def fit_fallback(X: np.ndarray, Y: np.ndarray, groups: np.ndarray, n_splits: int, criterion: Sequence[str],
                 grid: Mapping[str, Sequence[Any]] = FALLBACK_GRID) -> tuple[LinearLeakageRegressor, dict[str, Any]]:
    """The linear map used outside the selected model's domain, fitted for that job.

    Each candidate of `grid` is scored by grouped cross-validation on the samples of each test fold
    that lie OUTSIDE the domain of its training folds (`fit_domain`): the samples a fallback answers
    in service are those unlike the training data, and a map tuned on all samples (the model
    candidates' linear row) is tuned for the middle of the data instead. With fewer than
    FALLBACK_MIN_OUTSIDE such samples over the folds, all test samples score it. Ties within 1 %
    go to the candidate without (roll, tilt) (a pose outside the trials' poses then changes
    nothing), then to equal weights, then to the more regularised. Checked to extrapolate sanely: its prediction at the
    training extremes pushed twice as far from the mean, against the largest training target
    (`extrapolation_ratio`; a linear map gives about 2 there, a ratio above 10 is reported)."""
    idx = [AXES.index(a) for a in criterion]
    folds = list(GroupKFold(n_splits=n_splits).split(X, Y, groups))
    outside = []
    for tr, te in folds:
        outside.append(~fit_domain(X[tr]).contains_many(X[te]))
    n_out = int(sum(int(o.sum()) for o in outside))
    on_outside = n_out >= FALLBACK_MIN_OUTSIDE
    keys = list(grid)
    cands = [dict(zip(keys, vals, strict=True)) for vals in _product([list(grid[k]) for k in keys])]
    scores: list[float] = []
    for params in cands:
        res, ref = [], []
        for (tr, te), out in zip(folds, outside, strict=True):
            sel = te[out] if on_outside else te
            if not len(sel):
                continue
            est = LinearLeakageRegressor(**params).fit(X[tr], Y[tr])
            res.append(Y[sel] - est.predict(X[sel]))
            ref.append(Y[sel])
        r, y = np.concatenate(res), np.concatenate(ref)
        rms = np.sqrt(np.mean(r[:, idx] ** 2, axis=0)) / np.maximum(np.sqrt(np.mean(y[:, idx] ** 2, axis=0)), 1e-15)
        scores.append(float(np.mean(rms)))
    best = min(scores)
    near = [i for i, sc in enumerate(scores) if sc <= best * 1.01 + 1e-12]
    pick = max(near, key=lambda i: (int(cands[i].get("exclude_trailing", 0)), -float(cands[i].get("outer_weight", 0.0)),
                                    float(cands[i].get("alpha", 0.0))))
    est = LinearLeakageRegressor(**cands[pick]).fit(X, Y)
    # sanity of its extrapolation: the 1 % most extreme training samples pushed twice as far out
    sd = np.where(X.std(axis=0) > 1e-12, X.std(axis=0), 1.0)
    far = np.linalg.norm((X - X.mean(axis=0)) / sd, axis=1)
    ext = X[far >= np.quantile(far, 0.99)]
    probe = X.mean(axis=0) + 2.0 * (ext - X.mean(axis=0))
    ratio = float(np.max(np.abs(est.predict(probe)[:, idx]) / np.maximum(np.abs(Y[:, idx]).max(axis=0), 1e-15)))
    return est, {
        "params": _jsonable(cands[pick]), "scored_on": ("held-out fold samples outside their training folds' domain"
                                                        if on_outside else "all held-out fold samples (too few "
                                                        f"outside the training folds' domain: {n_out})"),
        "outside_samples": n_out, "cv_criterion_relative_rmse": scores[pick],
        "candidates": [{"params": _jsonable(c), "cv_criterion_relative_rmse": sc} for c, sc in zip(cands, scores, strict=True)],
        "extrapolation_ratio": ratio, "extrapolates_sanely": bool(ratio <= 10.0),
    }


def _n_halfspaces(domain: Domain) -> int:
    hs = domain.halfspaces
    return 0 if hs is None else len(hs[0])


def _product(lists: list[list[Any]]) -> list[tuple[Any, ...]]:
    out: list[tuple[Any, ...]] = [()]
    for values in lists:
        out = [o + (v,) for o in out for v in values]
    return out


def _jsonable(d: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        out[k] = list(v) if isinstance(v, tuple) else (v.item() if hasattr(v, "item") else v)
    return out


def table1_markdown(report: dict[str, Any]) -> str:
    """The paper's Table 1 for every variant: percent RMSE improvement per axis, mean over held-out trials."""
    lines = []
    sel = report["selected"]
    for variant, rows in report["table1"].items():
        lines.append(f"**{variant}** (held-out trials: {', '.join(report['heldout_trials'])})\n")
        lines.append("| model | fx | fy | fz | τx | τy | τz | criterion | deployed criterion | held-out inside domain |")
        lines.append("|---|---|---|---|---|---|---|---|---|---|")
        for kind, r in rows.items():
            mark = " ✔" if (variant == sel["variant"] and kind == sel["model"]) else ""
            cells = " | ".join(f"{v:.1f}%" for v in r["improvement_pct"])
            lines.append(f"| {kind}{mark} | {cells} | {r['criterion_pct']:.1f}% | {r['deployed_criterion_pct']:.1f}% "
                         f"| {100 * r['heldout_inside_fraction']:.0f}% |")
        if variant == sel["variant"] and sel["model"] in rows:
            by = rows[sel["model"]].get("heldout_inside_by_trial") or {}
            if by:
                lines.append("")
                lines.append(f"Inside the {sel['model']} model's domain, per held-out trial: "
                             + ", ".join(f"{t} {100 * f:.1f}%" for t, f in by.items())
                             + f" (inside every feature's training range but outside the domain: "
                             f"{100 * rows[sel['model']].get('heldout_in_range_outside_fraction', 0.0):.1f}%)")
        truths = {k: r.get("deployed_truth_relative_error") for k, r in rows.items()}
        if all(v is not None for v in truths.values()):
            lines.append("")
            lines.append("Simulated trials, deployed error against the true leakage (RMSE / RMS of the leakage): "
                         + "; ".join(f"{k} " + " ".join(f"{v:.2f}" for v in t) for k, t in truths.items()))
        lines.append("")
    return "\n".join(lines)


def hand_trial(drill: Any, wrist: Any, tool: Any, *, max_gap_ns: int = 20_000_000,
               truth_leakage: np.ndarray | None = None) -> HandTrial:
    """A hand-force trial on the drill timeline from drill and wrist `PoseWrench` samples and a
    tool-weight artifact (`tool.tool_weight_many(sensor, roll, tilt)`): the wrist is interpolated
    at the drill stamps (samples without wrist data within `max_gap_ns` are dropped)."""
    from services.calibration.tooldata import interp_wrench

    w, ok = interp_wrench(wrist.stamp, wrist.wrench, drill.stamp, max_gap_ns)
    if not ok.any():
        raise CalibrationInputError(f"{drill.trial}: no wrist samples alongside the drill samples")
    roll, tilt = drill.roll[ok], drill.tilt[ok]
    tw_d, _ = tool.tool_weight_many("drill", roll, tilt)
    tw_w, _ = tool.tool_weight_many("wrist", roll, tilt)
    return HandTrial(drill.trial, drill.wrench[ok] - tw_d, w[ok] - tw_w, roll, tilt,
                     None if truth_leakage is None else truth_leakage[ok])
