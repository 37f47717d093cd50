"""The physics (rigid-body) tool-weight model, identified by linear least squares.

A sensor on the end-effector reads F = m R_mountᵀ g_ee + b_F and τ = c × (m R_mountᵀ g_ee) + b_τ,
with g_ee = R(roll, tilt)ᵀ g_world. Writing A = m R_mountᵀ keeps the model linear in the unknowns
even when the mounting (dovetail) angle is unknown: forces give A and b_F (12 unknowns), then the
torques give the centre of mass c and b_τ (6 unknowns) from τ = -[A g]× c + b_τ. The mass is
m = ‖A‖_F / √3 and R_mount the nearest rotation to Aᵀ/m.

Over a small roll/tilt range g_ee barely changes direction, so the column of g_ee along gravity and
the bias column are nearly collinear: mass and bias barely separate. `condition_` reports it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from sklearn.base import BaseEstimator, MultiOutputMixin, RegressorMixin
from sklearn.utils.validation import check_is_fitted, validate_data

from fsd_common.calibration.runtime import PhysicsEval, gravity_ee
from fsd_common.kinematics import G


class GravityWrenchRegressor(MultiOutputMixin, RegressorMixin, BaseEstimator):
    """Rigid-body gravity wrench of a tool on a sensor, linear in the gravity direction.

    Parameters
    ----------
    fit_bias : bool, default=True
        Identify the six sensor biases (else they are taken as zero).
    convention : {"roll-tilt", "tilt-roll"}, default="roll-tilt"
        How the robot composes roll and tilt into the tool's orientation (fsd_common.rig).

    Attributes
    ----------
    A_ : ndarray of shape (3, 3)
        Mass-weighted mounting matrix m R_mountᵀ [kg].
    c_ : ndarray of shape (3,)
        Centre of mass in the sensor frame [m].
    bias_ : ndarray of shape (6,)
        Sensor biases [N, N·m].
    mass_ : float
        Identified mass [kg].
    R_mount_ : ndarray of shape (3, 3)
        Nearest rotation to A_ᵀ / mass_.
    condition_ : dict
        Condition numbers of the force and torque designs (columns scaled to unit norm), and the
        standard errors of mass and centre of mass from the residual variance.
    n_features_in_ : int
        Always 2: roll and tilt in rad. Outputs: 6 (fx, fy, fz, tx, ty, tz).
    """

    def __init__(self, *, fit_bias: bool = True, convention: str = "roll-tilt") -> None:
        self.fit_bias = fit_bias
        self.convention = convention

    def fit(self, X: Any, y: Any) -> GravityWrenchRegressor:
        X, y = validate_data(self, X, y, multi_output=True, y_numeric=True, dtype=np.float64)
        if X.shape[1] != 2:
            raise ValueError(f"GravityWrenchRegressor takes 2 features (roll, tilt), got n_features = {X.shape[1]}")
        if y.ndim != 2 or y.shape[1] != 6:
            raise ValueError("GravityWrenchRegressor needs y of shape (N, 6): fx fy fz tx ty tz")
        n = len(X)
        g = gravity_ee(X[:, 0], X[:, 1], self.convention)
        Xf = np.column_stack([g, np.ones(n)]) if self.fit_bias else g
        sol, *_ = np.linalg.lstsq(Xf, y[:, :3], rcond=None)
        A = sol[:3].T
        bf = sol[3] if self.fit_bias else np.zeros(3)
        f = g @ A.T
        # τ = c × f + b = -[f]× c + b, stacked over samples (3 rows each)
        Xt = np.zeros((3 * n, 6 if self.fit_bias else 3))
        Xt[0::3, 1], Xt[0::3, 2] = f[:, 2], -f[:, 1]
        Xt[1::3, 0], Xt[1::3, 2] = -f[:, 2], f[:, 0]
        Xt[2::3, 0], Xt[2::3, 1] = f[:, 1], -f[:, 0]
        if self.fit_bias:
            Xt[0::3, 3] = Xt[1::3, 4] = Xt[2::3, 5] = 1.0
        st, *_ = np.linalg.lstsq(Xt, y[:, 3:].reshape(-1), rcond=None)
        self.A_ = A
        self.c_ = st[:3]
        self.bias_ = np.concatenate([bf, st[3:] if self.fit_bias else np.zeros(3)])
        self.mass_ = float(np.linalg.norm(A) / np.sqrt(3.0))
        U, _, Vt = np.linalg.svd(A.T / max(self.mass_, 1e-12))
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
        self.R_mount_ = U @ D @ Vt
        self.condition_ = self._conditioning(Xf, Xt, y, g)
        return self

    def _conditioning(self, Xf: np.ndarray, Xt: np.ndarray, y: np.ndarray, g: np.ndarray) -> dict[str, Any]:
        def cond(M: np.ndarray) -> float:
            norms = np.linalg.norm(M, axis=0)
            return float(np.linalg.cond(M / np.where(norms > 0, norms, 1.0)))

        resid_f = y[:, :3] - (g @ self.A_.T + self.bias_[:3])
        dof = max(len(Xf) - Xf.shape[1], 1)
        s2 = float((resid_f**2).sum() / (3 * dof))
        # mass: m ≈ ‖A‖/√3; its standard error from the covariance of A's entries
        try:
            cov = s2 * np.linalg.inv(Xf.T @ Xf)
            se_A = np.sqrt(np.clip(np.diag(cov)[:3], 0, None))
            grad = self.A_ / max(np.sqrt(3.0) * self.mass_, 1e-12)  # d m / d A_ij
            se_m = float(np.sqrt(np.sum((grad**2) * (se_A[None, :] ** 2))))
            resid_t = y[:, 3:].reshape(-1) - Xt @ np.concatenate([self.c_, self.bias_[3:]] if Xt.shape[1] == 6 else [self.c_])
            s2t = float((resid_t**2).sum() / max(len(Xt) - Xt.shape[1], 1))
            covt = s2t * np.linalg.inv(Xt.T @ Xt)
            se_c = np.sqrt(np.clip(np.diag(covt)[:3], 0, None))
        except np.linalg.LinAlgError:
            se_m, se_c = float("inf"), np.full(3, np.inf)
        spread = float(np.degrees(np.arccos(np.clip((g / G) @ (g.mean(0) / np.linalg.norm(g.mean(0))), -1, 1)).max()))
        return {"force_design": cond(Xf), "torque_design": cond(Xt), "mass_se_kg": se_m,
                "com_se_m": [float(v) for v in se_c], "gravity_spread_deg": spread}

    def predict(self, X: Any) -> np.ndarray:
        """Wrench (N, 6) [N, N·m] at poses X (N, 2) [roll, tilt] rad."""
        check_is_fitted(self)
        X = validate_data(self, X, reset=False, dtype=np.float64)
        return self.to_eval().predict(X[:, 0], X[:, 1])

    def to_eval(self) -> PhysicsEval:
        check_is_fitted(self)
        return PhysicsEval(self.A_, self.c_, self.bias_, self.convention)
