"""Hand-force leakage estimators and their features.

Target: the drill-sensor wrench left after tool-weight removal (no contact), i.e. what leaks from the
surgeon's hand through the printed sleeve. Features (paper, Hand Force Calibration): the wrist
wrench change from its orientation-dependent no-hand baseline, ΔW = W - W_tw(roll, tilt), in one of
two variants:

- ``wrist-change``:       x = ΔW
- ``wrist-minus-drill``:  x = ΔW - Ad · D, with D the drill wrench after tool-weight removal carried
                          to the wrist frame by the 6×6 adjoint Ad. The wrist carries the drill-side
                          load in series, so a tip force shows up in ΔW; subtracting it keeps the
                          model from removing real drilling force as "hand force".

optionally followed by (roll, tilt). Every estimator standardises the target per axis (the six
axes have different units and scales) and exports its fitted state as plain arrays for the
numpy evaluators in `runtime.py`.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

import numpy as np
from sklearn.base import BaseEstimator, MultiOutputMixin, RegressorMixin
from sklearn.ensemble import RandomForestRegressor
from sklearn.exceptions import ConvergenceWarning
from sklearn.linear_model import Ridge
from sklearn.neural_network import MLPRegressor
from sklearn.utils.validation import check_is_fitted, validate_data

from fsd_common.calibration.runtime import Domain, ForestEval, LinearEval, MLPEval, signed_squares

WRENCH_FEATURES = ("dFx", "dFy", "dFz", "dTx", "dTy", "dTz")
AXES = ("fx", "fy", "fz", "tx", "ty", "tz")


def adjoint(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """6×6 map of a wrench [F; τ] from frame d to frame w, with R = R_wd and p the origin of d in w."""
    R = np.asarray(R, dtype=np.float64)
    px = np.array([[0.0, -p[2], p[1]], [p[2], 0.0, -p[0]], [-p[1], p[0], 0.0]])
    out = np.zeros((6, 6))
    out[:3, :3] = R
    out[3:, 3:] = R
    out[3:, :3] = px @ R
    return out


def rpy_matrix(rpy_deg: Any) -> np.ndarray:
    """Rz(yaw) Ry(pitch) Rx(roll) from (roll, pitch, yaw) in degrees."""
    a, b, c = np.radians(np.asarray(rpy_deg, dtype=np.float64))
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    return rz @ ry @ rx


def hand_features(wrist_change: np.ndarray, drill_minus_tool: np.ndarray, roll: np.ndarray, tilt: np.ndarray,
                  *, variant: str, orientation: bool, drill_to_wrist: np.ndarray) -> np.ndarray:
    """Feature matrix (N, 6 or 8) as the artifact's runtime computes it."""
    X = np.asarray(wrist_change, dtype=np.float64)
    if variant == "wrist-minus-drill":
        X = X - np.asarray(drill_minus_tool, dtype=np.float64) @ np.asarray(drill_to_wrist).T
    elif variant != "wrist-change":
        raise ValueError(f"unknown variant {variant!r}")
    if orientation:
        X = np.column_stack([X, np.ravel(roll), np.ravel(tilt)])
    return X


def feature_names(orientation: bool) -> list[str]:
    return list(WRENCH_FEATURES) + (["roll", "tilt"] if orientation else [])


class _StandardisedRegressor(MultiOutputMixin, RegressorMixin, BaseEstimator):
    """Shared fit/predict: standardise y per output, fit an inner scikit-learn model."""

    _scale_x = False

    def _inner(self) -> Any:  # pragma: no cover - abstract
        raise NotImplementedError

    def _before_inner(self, Xs: np.ndarray, Z: np.ndarray) -> np.ndarray:
        """Hook: the standardised target the inner model is fitted to."""
        return Z

    def _after_inner(self, Xs: np.ndarray, Z: np.ndarray) -> np.ndarray:
        """Hook: the standardised prediction from the inner model's."""
        return Z

    def _sample_weight(self, X: np.ndarray) -> np.ndarray | None:
        """Hook: per-sample weights of the inner fit (None: equal)."""
        return None

    def _used(self, X: np.ndarray) -> np.ndarray:
        k = int(self.exclude_trailing)
        return X[:, : X.shape[1] - k] if k else X

    def fit(self, X: Any, y: Any) -> _StandardisedRegressor:
        X, y = validate_data(self, X, y, multi_output=True, y_numeric=True, dtype=np.float64)
        if not (isinstance(self.exclude_trailing, (int, np.integer)) and 0 <= self.exclude_trailing < X.shape[1]):
            raise ValueError(f"exclude_trailing must be an integer in [0, n_features), got {self.exclude_trailing!r}")
        X = self._used(X)
        self._y_1d = y.ndim == 1
        Y = y.reshape(len(y), -1)
        self.y_mean_ = Y.mean(axis=0)
        sd = Y.std(axis=0)
        self.y_scale_ = np.where(sd > 1e-12, sd, 1.0)
        self.x_mean_ = X.mean(axis=0) if self._scale_x else np.zeros(X.shape[1])
        xs = X.std(axis=0) if self._scale_x else np.ones(X.shape[1])
        self.x_scale_ = np.where(xs > 1e-12, xs, 1.0)
        Z = (Y - self.y_mean_) / self.y_scale_
        est = self._inner()
        Xs = (X - self.x_mean_) / self.x_scale_
        Z = self._before_inner(Xs, Z)
        sw = self._sample_weight(X)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            if sw is None:
                est.fit(Xs, Z if Z.shape[1] > 1 else Z.ravel())
            else:
                est.fit(Xs, Z if Z.shape[1] > 1 else Z.ravel(), sample_weight=sw)
        self.estimator_ = est
        if hasattr(est, "n_iter_"):
            self.n_iter_ = est.n_iter_
        return self

    def predict(self, X: Any) -> np.ndarray:
        """Leakage (N, 6) [N, N·m] (or (N,) when fitted on 1-D y)."""
        check_is_fitted(self)
        X = self._used(validate_data(self, X, reset=False, dtype=np.float64))
        Xs = (X - self.x_mean_) / self.x_scale_
        Z = self._after_inner(Xs, np.asarray(self.estimator_.predict(Xs)).reshape(len(X), -1))
        y = Z * self.y_scale_ + self.y_mean_
        return y.ravel() if self._y_1d else y


class LinearLeakageRegressor(_StandardisedRegressor):
    """Linear leakage map y = W x + b (the paper's M as a matrix), ridge-regularised.

    Parameters
    ----------
    alpha : float, default=1e-6
        Ridge penalty on the standardised target.
    exclude_trailing : int, default=0
        Ignore the last k feature columns (2 drops the orientation features).
    outer_weight : float, default=0.0
        Weight each sample by 1 + outer_weight · (r / median r)², r its standardised distance from
        the features' mean: the fit leans toward the largest wrenches (the fallback's candidates,
        which answer outside the training domain, services/calibration/handfit.fit_fallback).

    Attributes
    ----------
    estimator_ : Ridge
    coef_ : ndarray of shape (n_outputs, n_features)
    intercept_ : ndarray of shape (n_outputs,)
    """

    def __init__(self, *, alpha: float = 1e-6, exclude_trailing: int = 0, outer_weight: float = 0.0) -> None:
        self.alpha = alpha
        self.exclude_trailing = exclude_trailing
        self.outer_weight = outer_weight

    def _sample_weight(self, X: np.ndarray) -> np.ndarray | None:
        w = float(self.outer_weight)
        if not w:
            return None
        if not (np.isfinite(w) and w > 0):
            raise ValueError(f"outer_weight must be a non-negative number, got {self.outer_weight!r}")
        sd = X.std(axis=0)
        r = np.linalg.norm((X - X.mean(axis=0)) / np.where(sd > 1e-12, sd, 1.0), axis=1)
        med = float(np.median(r))
        return 1.0 + w * (r / med) ** 2 if med > 0 else None

    def _inner(self) -> Ridge:
        return Ridge(alpha=self.alpha)

    def fit(self, X: Any, y: Any) -> LinearLeakageRegressor:
        super().fit(X, y)
        coef = np.asarray(self.estimator_.coef_).reshape(len(self.y_scale_), -1)
        pad = np.zeros((coef.shape[0], int(self.exclude_trailing)))
        self.coef_ = np.hstack([coef * self.y_scale_[:, None], pad])
        self.intercept_ = np.asarray(self.estimator_.intercept_).reshape(-1) * self.y_scale_ + self.y_mean_
        return self

    def to_eval(self) -> LinearEval:
        check_is_fitted(self)
        return LinearEval(self.coef_, self.intercept_)

    def to_spec(self, prefix: str) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        check_is_fitted(self)
        return {"kind": "linear", "W": prefix + "W", "b": prefix + "b"}, {prefix + "W": self.coef_, prefix + "b": self.intercept_}


class StiffeningLeakageRegressor(LinearLeakageRegressor):
    """The linear map plus a signed square per axis of the hand wrench in the drill sensor's frame:
    y = W x + b + S (z ⊙ |z|), z = drill_from_wrist · x[:6], ridge-regularised.

    Why this form: the leakage is the part of the hand wrench that the printed sleeve and clamp route
    through the drill sensor, so it is a function of the hand wrench in the drill sensor's frame; as
    the parts are loaded they stiffen, the same way pushed or pulled, which makes the leakage odd in
    each axis and steeper than linear (z|z| is the lowest such term). A linear model fitted to such
    a leakage errs most at the largest guiding wrenches: a fast approach (docs/calibration.md). It is
    one candidate among the others, chosen by the same grouped cross-validation only when it wins;
    the fallback outside the training domain stays linear (a square extrapolates steeply).

    Parameters
    ----------
    alpha : float, default=1e-6
    exclude_trailing : int, default=0
    drill_from_wrist : ndarray of shape (6, 6) or None
        The adjoint taking a wrist-frame wrench to the drill sensor's frame (the inverse of the
        artifact's drill_to_wrist); None: the identity (the features' own frame).

    Attributes
    ----------
    coef_ : ndarray of shape (6, n_features)
    squares_coef_ : ndarray of shape (6, 6)
    intercept_ : ndarray of shape (6,)
    """

    def __init__(self, *, alpha: float = 1e-6, exclude_trailing: int = 0,
                 drill_from_wrist: np.ndarray | None = None, outer_weight: float = 0.0) -> None:
        super().__init__(alpha=alpha, exclude_trailing=exclude_trailing, outer_weight=outer_weight)
        self.drill_from_wrist = drill_from_wrist

    def _frame(self) -> np.ndarray:
        if self.drill_from_wrist is not None:
            return np.asarray(self.drill_from_wrist, dtype=np.float64)
        return np.eye(min(6, int(self.n_features_in_)))  # the features' own frame (fewer than 6: scikit-learn's checks)

    def _used(self, X: np.ndarray) -> np.ndarray:
        frame = self._frame()
        return np.hstack([super()._used(X), signed_squares(X[:, : frame.shape[0]], frame)])

    def fit(self, X: Any, y: Any) -> StiffeningLeakageRegressor:
        _StandardisedRegressor.fit(self, X, y)
        coef = np.asarray(self.estimator_.coef_).reshape(len(self.y_scale_), -1) * self.y_scale_[:, None]
        n_lin = coef.shape[1] - self._frame().shape[0]
        self.coef_ = np.hstack([coef[:, :n_lin], np.zeros((coef.shape[0], int(self.exclude_trailing)))])
        self.squares_coef_ = coef[:, n_lin:]
        self.intercept_ = np.asarray(self.estimator_.intercept_).reshape(-1) * self.y_scale_ + self.y_mean_
        return self

    def to_eval(self) -> LinearEval:
        check_is_fitted(self)
        return LinearEval(self.coef_, self.intercept_, (self._frame(), self.squares_coef_))

    def to_spec(self, prefix: str) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        spec, arrays = super().to_spec(prefix)
        spec |= {"squares_frame": prefix + "squares_frame", "squares_W": prefix + "squares_W"}
        arrays |= {prefix + "squares_frame": self._frame(), prefix + "squares_W": self.squares_coef_}
        return spec, arrays


class ForestLeakageRegressor(_StandardisedRegressor):
    """Random forest on the raw features, standardised multi-output target.

    Parameters
    ----------
    n_estimators : int, default=100
    max_depth : int or None, default=12
    min_samples_leaf : int, default=5
    max_features : float, int or str, default=1.0
    random_state : int or None, default=0
    n_jobs : int or None, default=1
    exclude_trailing : int, default=0
        Ignore the last k feature columns (2 drops the orientation features).

    Attributes
    ----------
    estimator_ : RandomForestRegressor
    """

    def __init__(self, *, n_estimators: int = 100, max_depth: int | None = 12, min_samples_leaf: int = 5,
                 max_features: Any = 1.0, random_state: int | None = 0, n_jobs: int | None = 1,
                 exclude_trailing: int = 0) -> None:
        self.n_estimators = n_estimators
        self.max_depth = max_depth
        self.min_samples_leaf = min_samples_leaf
        self.max_features = max_features
        self.random_state = random_state
        self.n_jobs = n_jobs
        self.exclude_trailing = exclude_trailing

    def _inner(self) -> RandomForestRegressor:
        return RandomForestRegressor(n_estimators=self.n_estimators, max_depth=self.max_depth,
                                     min_samples_leaf=self.min_samples_leaf, max_features=self.max_features,
                                     random_state=self.random_state, n_jobs=self.n_jobs)

    def _arrays(self) -> dict[str, np.ndarray]:
        feats, thrs, lefts, rights, values, roots = [], [], [], [], [], []
        offset = 0
        n_out = len(self.y_scale_)
        for tree in self.estimator_.estimators_:
            t = tree.tree_
            n = t.node_count
            leaf = t.children_left == -1
            roots.append(offset)
            feats.append(np.where(leaf, -1, t.feature).astype(np.int32))
            thrs.append(np.where(leaf, 0.0, t.threshold))
            lefts.append(np.where(leaf, -1, t.children_left + offset).astype(np.int32))
            rights.append(np.where(leaf, -1, t.children_right + offset).astype(np.int32))
            values.append(t.value.reshape(n, n_out))
            offset += n
        value = np.concatenate(values)
        if n_out == 1:  # evaluator expects 6 outputs; only 6-output forests are stored
            value = np.repeat(value, 6, axis=1)
        return {"feature": np.concatenate(feats), "threshold": np.concatenate(thrs), "left": np.concatenate(lefts),
                "right": np.concatenate(rights), "value": value, "roots": np.array(roots, dtype=np.int32)}

    def to_eval(self) -> ForestEval:
        check_is_fitted(self)
        a = self._arrays()
        return ForestEval(a["feature"], a["threshold"], a["left"], a["right"], a["value"], a["roots"],
                          self.y_mean_, self.y_scale_, n_features=self.n_features_in_)

    def to_spec(self, prefix: str) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        check_is_fitted(self)
        arrays = {prefix + k: v for k, v in self._arrays().items()}
        arrays[prefix + "y_mean"] = self.y_mean_
        arrays[prefix + "y_scale"] = self.y_scale_
        keys = ("feature", "threshold", "left", "right", "value", "roots", "y_mean", "y_scale")
        return {"kind": "forest", **{k: prefix + k for k in keys}}, arrays


class MLPLeakageRegressor(_StandardisedRegressor):
    """Multi-layer perceptron on standardised features and target (L-BFGS by default).

    Parameters
    ----------
    hidden_layer_sizes : tuple of int, default=(32, 32)
    activation : {'relu', 'tanh', 'logistic', 'identity'}, default='tanh'
    alpha : float, default=1e-4
        L2 penalty.
    solver : str, default='lbfgs'
    max_iter : int, default=400
    random_state : int or None, default=0
    exclude_trailing : int, default=0
        Ignore the last k feature columns (2 drops the orientation features).
    residual : bool, default=False
        Fit a linear (ridge) map first and the network to what it leaves: the prediction is
        linear + MLP, so far from the data it stays close to the linear model, and the network
        only has to learn the (small) nonlinear part such as the stiffening of printed parts.

    Attributes
    ----------
    estimator_ : MLPRegressor
    linear_ : Ridge or None
        The linear part (standardised units) when `residual`.
    """

    _scale_x = True

    def __init__(self, *, hidden_layer_sizes: tuple[int, ...] = (32, 32), activation: str = "tanh",
                 alpha: float = 1e-4, solver: str = "lbfgs", max_iter: int = 400,
                 random_state: int | None = 0, exclude_trailing: int = 0, residual: bool = False) -> None:
        self.hidden_layer_sizes = hidden_layer_sizes
        self.activation = activation
        self.alpha = alpha
        self.solver = solver
        self.max_iter = max_iter
        self.random_state = random_state
        self.exclude_trailing = exclude_trailing
        self.residual = residual

    def _before_inner(self, Xs: np.ndarray, Z: np.ndarray) -> np.ndarray:
        self.linear_ = None
        if not self.residual:
            return Z
        self.linear_ = Ridge(alpha=1e-6).fit(Xs, Z)
        return Z - np.asarray(self.linear_.predict(Xs)).reshape(Z.shape)

    def _after_inner(self, Xs: np.ndarray, Z: np.ndarray) -> np.ndarray:
        if self.linear_ is None:
            return Z
        return Z + np.asarray(self.linear_.predict(Xs)).reshape(Z.shape)

    def _linear_part(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(W (n_features, 6), b (6,)) of the linear part in standardised units, or None."""
        if self.linear_ is None:
            return None
        coef = np.asarray(self.linear_.coef_, dtype=np.float64).reshape(len(self.y_mean_), -1)
        b = np.asarray(self.linear_.intercept_, dtype=np.float64).reshape(-1)
        W = np.vstack([coef.T, np.zeros((int(self.exclude_trailing), coef.shape[0]))])
        if W.shape[1] == 1:
            W, b = np.repeat(W, 6, axis=1), np.repeat(b, 6)
        return W, b

    def _inner(self) -> MLPRegressor:
        return MLPRegressor(hidden_layer_sizes=self.hidden_layer_sizes, activation=self.activation,
                            alpha=self.alpha, solver=self.solver, max_iter=self.max_iter,
                            random_state=self.random_state)

    def _layers(self) -> tuple[list[np.ndarray], list[np.ndarray]]:
        ws = [np.asarray(w, dtype=np.float64) for w in self.estimator_.coefs_]
        bs = [np.asarray(b, dtype=np.float64) for b in self.estimator_.intercepts_]
        k = int(self.exclude_trailing)
        if k:  # ignored inputs: zero weights (their standardisation is the identity)
            ws[0] = np.vstack([ws[0], np.zeros((k, ws[0].shape[1]))])
        if ws[-1].shape[1] == 1:  # single-output fit: replicate to the 6-output layout
            ws[-1] = np.repeat(ws[-1], 6, axis=1)
            bs[-1] = np.repeat(bs[-1], 6)
        return ws, bs

    def _y6(self) -> tuple[np.ndarray, np.ndarray]:
        if len(self.y_mean_) == 1:
            return np.repeat(self.y_mean_, 6), np.repeat(self.y_scale_, 6)
        return self.y_mean_, self.y_scale_

    def _x_stats(self) -> tuple[np.ndarray, np.ndarray]:
        k = int(self.exclude_trailing)
        return np.concatenate([self.x_mean_, np.zeros(k)]), np.concatenate([self.x_scale_, np.ones(k)])

    def to_eval(self) -> MLPEval:
        check_is_fitted(self)
        ws, bs = self._layers()
        ym, ys = self._y6()
        xm, xs = self._x_stats()
        return MLPEval(ws, bs, self.activation, xm, xs, ym, ys, linear=self._linear_part())

    def to_spec(self, prefix: str) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        check_is_fitted(self)
        ws, bs = self._layers()
        ym, ys = self._y6()
        arrays = {f"{prefix}W{i}": w for i, w in enumerate(ws)} | {f"{prefix}b{i}": b for i, b in enumerate(bs)}
        xm, xs = self._x_stats()
        arrays |= {prefix + "x_mean": xm, prefix + "x_scale": xs,
                   prefix + "y_mean": ym, prefix + "y_scale": ys}
        spec = {"kind": "mlp", "activation": self.activation,
                "weights": [f"{prefix}W{i}" for i in range(len(ws))], "biases": [f"{prefix}b{i}" for i in range(len(bs))],
                "x_mean": prefix + "x_mean", "x_scale": prefix + "x_scale",
                "y_mean": prefix + "y_mean", "y_scale": prefix + "y_scale"}
        lin = self._linear_part()
        if lin is not None:
            arrays |= {prefix + "linear_W": lin[0], prefix + "linear_b": lin[1]}
            spec |= {"linear_W": prefix + "linear_W", "linear_b": prefix + "linear_b"}
        return spec, arrays


ESTIMATORS: Mapping[str, type[_StandardisedRegressor]] = MappingProxyType({
    "linear": LinearLeakageRegressor, "stiffening": StiffeningLeakageRegressor, "forest": ForestLeakageRegressor,
    "mlp": MLPLeakageRegressor,
})
MODELS = tuple(ESTIMATORS)  # the candidates `fsd calibrate hand-force` tries by default


DOMAIN_MARGIN = 0.1  # each bound of a fitted domain lies this fraction of the data's width beyond its extreme


def hull_directions(n_features: int, *, n_random: int = 200, seed: int = 0) -> np.ndarray:
    """Unit directions (K, F) in standardised feature space whose supporting half-spaces bound a
    data set's convex hull: every axis, every pair of axes (both signs: the combinations of two
    features, a twist with a push), and `n_random` more pairs of opposite random directions (the
    combinations of three or more). K = 2F + 2F(F-1) + 2·n_random."""
    f = int(n_features)
    eye = np.eye(f)
    dirs = [eye, -eye]
    for i in range(f):
        for j in range(i + 1, f):
            for si, sj in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
                v = np.zeros(f)
                v[i], v[j] = si, sj
                dirs.append(v[None, :] / np.sqrt(2.0))
    if n_random and f > 2:
        r = np.random.default_rng(seed).normal(size=(n_random, f))
        r /= np.linalg.norm(r, axis=1, keepdims=True)
        dirs += [r, -r]
    return np.vstack(dirs)


def fit_domain(X: np.ndarray, *, margin: float = DOMAIN_MARGIN, hull: bool = True, n_random: int = 200,
               seed: int = 0) -> Domain:
    """The training domain of features X, made to contain the region the training data covered:

    - per feature: [min - margin·width, max + margin·width];
    - jointly, on features standardised by the training mean and sd: the Mahalanobis distance at
      most (1 + margin) × the largest training distance (an ellipsoid through the outermost training
      sample, so it contains the training data's convex hull: an ellipsoid is convex);
    - with `hull`: for each direction u of `hull_directions`, u·z at most its training maximum plus
      margin × the training data's width along u. Each such half-space contains every training
      sample, hence their convex hull, and together they approximate the hull from outside: a
      combination of features the training had (a twist with little push between a twist and a
      rest) is inside, one it never came near (a full twist with a full push where the trials had
      one or the other) is outside.

    Before (up to 2026-12), the distance's threshold was 1.05 × its 99.9th percentile and the box had
    no margin: the outermost 0.1 % of the training samples, and the held-out samples like them
    (the largest twists of a guiding hand, off the axis the pushes made long), were outside."""
    X = np.asarray(X, dtype=np.float64)
    n, f = X.shape
    mean = X.mean(axis=0)
    sd = X.std(axis=0)
    sd = np.where(sd > 1e-12, sd, 1.0)
    lo, hi = X.min(axis=0), X.max(axis=0)
    width = hi - lo
    Z = (X - mean) / sd
    cov = np.atleast_2d(np.cov(Z, rowvar=False)) if n > 1 else np.eye(f)
    cov = cov + np.eye(f) * max(float(np.trace(cov)) / f, 1e-12) * 1e-9
    pz = np.linalg.pinv(cov)
    pz = (pz + pz.T) / 2
    d = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", Z, pz, Z), 0.0))
    thr = float(d.max()) * (1.0 + margin) if n else 1.0
    precision = pz / np.outer(sd, sd)
    halfspaces = None
    if hull:
        U = hull_directions(f, n_random=n_random, seed=seed)
        P = Z @ U.T
        top, bottom = P.max(axis=0), P.min(axis=0)
        cz = top + margin * (top - bottom) + 1e-12
        A = U / sd
        halfspaces = (A, cz + A @ mean)
    return Domain(lo - margin * width, hi + margin * width, mean, precision, max(thr, 1e-9), halfspaces)


def domain_spec(domain: Domain, prefix: str) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    arrays = {prefix + "lo": domain.lo, prefix + "hi": domain.hi, prefix + "mean": domain.mean,
              prefix + "precision": domain.precision}
    spec: dict[str, Any] = {"lo": prefix + "lo", "hi": prefix + "hi", "mean": prefix + "mean",
                            "precision": prefix + "precision", "threshold": domain.threshold}
    if domain.halfspaces is not None:
        arrays |= {prefix + "halfspace_A": domain.halfspaces[0], prefix + "halfspace_c": domain.halfspaces[1]}
        spec |= {"halfspace_A": prefix + "halfspace_A", "halfspace_c": prefix + "halfspace_c"}
    return spec, arrays
