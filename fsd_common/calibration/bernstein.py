"""Tensor-product Bernstein polynomial regression of a wrench on (roll, tilt).

The paper fits, per wrench axis, P(roll, tilt) = Σ_j Σ_k c_jk A_j,n(roll) B_k,n(tilt) by least
squares, with A and B the degree-n Bernstein bases. Its text writes P(x) as a monomial sum and the
binomial of B_k,n as C(n, j): both are typos, the basis is b_{k,n}(t) = C(n, k) t^k (1 - t)^(n-k)
with roll and tilt normalised to [0, 1] over the calibrated range.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from sklearn.base import BaseEstimator, MultiOutputMixin, RegressorMixin
from sklearn.utils.validation import check_is_fitted, validate_data

from fsd_common.calibration.runtime import BernsteinEval, tensor_design


class BernsteinRegressor(MultiOutputMixin, RegressorMixin, BaseEstimator):
    """Least-squares tensor-product Bernstein polynomial in two inputs.

    Parameters
    ----------
    degree : int, default=4
        Polynomial degree n in each input ((n + 1)² coefficients per output).
    bounds : array-like of shape (2, 2) or None, default=None
        [[roll_lo, tilt_lo], [roll_hi, tilt_hi]] in rad, the range normalised to [0, 1]; None
        takes the training data's range.
    ridge : float, default=1e-10
        Tikhonov weight (relative to the mean diagonal of the normal matrix) that keeps sparse
        corners of the range well posed.

    Attributes
    ----------
    coef_ : ndarray of shape ((n + 1)², n_outputs)
        Bernstein coefficients c_jk, row j·(n + 1) + k.
    lo_, hi_ : ndarray of shape (2,)
        The normalisation range (the calibrated range).
    n_features_in_ : int
        Always 2: roll and tilt in rad.

    Examples
    --------
    X (N, 2) [roll, tilt] rad, y (N, 6) wrench [N, N·m]: ``BernsteinRegressor(degree=5).fit(X, y)``.
    """

    def __init__(self, *, degree: int = 4, bounds: Any = None, ridge: float = 1e-10) -> None:
        self.degree = degree
        self.bounds = bounds
        self.ridge = ridge

    def fit(self, X: Any, y: Any) -> BernsteinRegressor:
        X, y = validate_data(self, X, y, multi_output=True, y_numeric=True, dtype=np.float64)
        if X.shape[1] != 2:
            raise ValueError(f"BernsteinRegressor takes 2 features (roll, tilt), got n_features = {X.shape[1]}")
        if not (isinstance(self.degree, (int, np.integer)) and 0 <= self.degree <= 20):
            raise ValueError(f"degree must be an integer in 0..20, got {self.degree!r}")
        if self.bounds is None:
            lo, hi = X.min(axis=0), X.max(axis=0)
        else:
            b = np.asarray(self.bounds, dtype=np.float64)
            lo, hi = b[0], b[1]
        hi = np.where(hi > lo, hi, lo + 1e-6)
        self.lo_, self.hi_ = lo.astype(np.float64), hi.astype(np.float64)
        u, v = self._normalise(X)
        Phi = tensor_design(u, v, int(self.degree))
        y2 = y.reshape(len(y), -1)
        G = Phi.T @ Phi
        lam = float(self.ridge) * (np.trace(G) / len(G) if len(G) else 0.0)
        self.coef_ = np.linalg.solve(G + lam * np.eye(len(G)), Phi.T @ y2)
        self._y_1d = y.ndim == 1
        return self

    def _normalise(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        span = self.hi_ - self.lo_
        return (X[:, 0] - self.lo_[0]) / span[0], (X[:, 1] - self.lo_[1]) / span[1]

    def predict(self, X: Any) -> np.ndarray:
        """Wrench at each pose, shape (N, n_outputs) (or (N,) when fitted on 1-D y)."""
        check_is_fitted(self)
        X = validate_data(self, X, reset=False, dtype=np.float64)
        u, v = self._normalise(X)
        y = tensor_design(u, v, int(self.degree)) @ self.coef_
        return y.ravel() if self._y_1d else y

    def outside(self, X: Any) -> np.ndarray:
        """True where a pose lies outside the calibrated range."""
        check_is_fitted(self)
        X = validate_data(self, X, reset=False, dtype=np.float64)
        u, v = self._normalise(X)
        return (u < -1e-9) | (u > 1 + 1e-9) | (v < -1e-9) | (v > 1 + 1e-9)

    def to_eval(self) -> BernsteinEval:
        check_is_fitted(self)
        return BernsteinEval(self.coef_, int(self.degree), self.lo_, self.hi_)
