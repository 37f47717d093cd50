"""scikit-learn compliance of every calibration estimator, and numpy evaluators vs sklearn predict.

Expected failures (listed per check below): `BernsteinRegressor` and `GravityWrenchRegressor` are
models of a wrench over exactly two inputs, roll and tilt; the generic checks feed 1, 3, 4, 5 or 10
features (and the physics model also needs y of shape (N, 6)), which they refuse with a ValueError
naming the reason. Every check that runs on their own input shape passes.
"""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.utils.estimator_checks import parametrize_with_checks

from fsd_common.calibration.bernstein import BernsteinRegressor
from fsd_common.calibration.handforce import (
    ForestLeakageRegressor,
    LinearLeakageRegressor,
    MLPLeakageRegressor,
    StiffeningLeakageRegressor,
)
from fsd_common.calibration.physics import GravityWrenchRegressor
from fsd_common.calibration.runtime import BernsteinEval, elevate, tensor_design

_TWO_INPUTS = "models a wrench over exactly two inputs (roll, tilt); the check feeds another number of features"
_SIX_OUTPUTS = "the rigid-body model needs y of shape (N, 6) (fx fy fz tx ty tz); the check gives other targets"
_COMMON = [
    "check_fit_score_takes_y", "check_dont_overwrite_parameters", "check_n_features_in_after_fitting",
    "check_estimators_dtypes", "check_dtype_object", "check_pipeline_consistency", "check_estimators_nan_inf",
    "check_estimators_pickle", "check_f_contiguous_array_estimator", "check_regressors_train",
    "check_regressor_data_not_an_array", "check_regressor_multioutput", "check_regressors_no_decision_function",
    "check_supervised_y_2d", "check_regressors_int", "check_methods_sample_order_invariance",
    "check_methods_subset_invariance", "check_fit2d_1sample", "check_dict_unchanged",
    "check_fit2d_predict1d", "check_positive_only_tag_during_fit", "check_readonly_memmap_input",
    "check_estimators_overwrite_params", "check_estimators_fit_returns_self", "check_fit_idempotent",
    "check_fit_check_is_fitted", "check_n_features_in", "check_sample_weights_not_an_array",
]
_SIX = {"check_estimators_overwrite_params", "check_estimators_fit_returns_self", "check_readonly_memmap_input",
        "check_fit_idempotent", "check_fit_check_is_fitted", "check_n_features_in"}


def _expected(est: object) -> dict[str, str]:
    if isinstance(est, BernsteinRegressor):  # it fits any y shape, so the y-shape checks pass
        return dict.fromkeys((c for c in _COMMON if c not in _SIX), _TWO_INPUTS)
    if isinstance(est, GravityWrenchRegressor):
        return {c: (_SIX_OUTPUTS if c in _SIX else _TWO_INPUTS) for c in _COMMON}
    return {}


@parametrize_with_checks(
    [LinearLeakageRegressor(), StiffeningLeakageRegressor(), ForestLeakageRegressor(n_estimators=4, max_depth=4),
     MLPLeakageRegressor(hidden_layer_sizes=(4,), max_iter=20),
     MLPLeakageRegressor(hidden_layer_sizes=(4,), max_iter=20, residual=True), BernsteinRegressor(degree=3),
     GravityWrenchRegressor()],
    expected_failed_checks=_expected,
)
def test_sklearn_compliance(estimator, check) -> None:
    check(estimator)


@pytest.fixture(scope="module")
def leak_data() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(3)
    X = np.column_stack([rng.normal(0, [3, 3, 3, 0.1, 0.1, 0.1], (1500, 6)), rng.uniform(-0.5, 0.5, (1500, 2))])
    y = X[:, :6] @ rng.normal(0, 0.02, (6, 6)).T + 0.003 * np.tanh(X[:, :6]) * X[:, 6:7]
    return X, y


@pytest.mark.parametrize("est", [
    LinearLeakageRegressor(), LinearLeakageRegressor(exclude_trailing=2),
    StiffeningLeakageRegressor(exclude_trailing=2), StiffeningLeakageRegressor(),
    MLPLeakageRegressor(hidden_layer_sizes=(16, 16), max_iter=100),
    MLPLeakageRegressor(hidden_layer_sizes=(8,), activation="relu", max_iter=100, exclude_trailing=2),
    MLPLeakageRegressor(hidden_layer_sizes=(8,), max_iter=100, exclude_trailing=2, residual=True),
    ForestLeakageRegressor(n_estimators=20, max_depth=10),
    ForestLeakageRegressor(n_estimators=10, max_depth=None, min_samples_leaf=1, exclude_trailing=2),
], ids=["linear", "linear-noorient", "stiffening-noorient", "stiffening", "mlp-tanh", "mlp-relu-noorient", "mlp-residual-noorient", "forest",
     "forest-deep-noorient"])
def test_numpy_evaluator_matches_sklearn(est, leak_data) -> None:
    X, y = leak_data
    est.fit(X, y)
    ev = est.to_eval()
    rng = np.random.default_rng(9)
    Xt = np.vstack([X[:200], X[:50] * 3.0, rng.normal(0, 5, (50, 8))])  # inside and far outside
    ref = est.predict(Xt)
    np.testing.assert_allclose(ev.predict(Xt), ref, rtol=0, atol=1e-9)
    for x, r in zip(Xt[::7], ref[::7], strict=True):
        np.testing.assert_allclose(ev(x), r, rtol=0, atol=1e-9)


def test_forest_compares_in_float32_like_sklearn(leak_data) -> None:
    """Inputs a hair either side of a split threshold go the way sklearn's float32 cast sends them."""
    X, y = leak_data
    est = ForestLeakageRegressor(n_estimators=3, max_depth=3).fit(X, y)
    ev = est.to_eval()
    t = est.estimator_.estimators_[0].tree_
    f, thr = int(t.feature[0]), float(t.threshold[0])
    probes = []
    for x in (np.nextafter(thr, -np.inf), thr, np.nextafter(thr, np.inf), thr + 1e-9, thr - 1e-9):
        p = X[0].copy()
        p[f] = x
        probes.append(p)
    P = np.array(probes)
    np.testing.assert_allclose(ev.predict(P), est.predict(P), rtol=0, atol=1e-9)


def test_bernstein_fits_a_polynomial_exactly_and_elevates() -> None:
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(-0.6, 0.6, 400), rng.uniform(-0.5, 0.5, 400)])
    y = np.column_stack([1 + X[:, 0] ** 3 - 2 * X[:, 0] * X[:, 1] ** 2, np.cos(X[:, 1]) * 0 + X[:, 1]] + [X[:, 0]] * 4)
    m = BernsteinRegressor(degree=3).fit(X, y)
    np.testing.assert_allclose(m.predict(X), y, atol=1e-8)
    ev = m.to_eval()
    out, flag = ev.predict(X[:, 0], X[:, 1])
    np.testing.assert_allclose(out, y, atol=1e-8)
    assert not flag.any()
    # exact degree elevation: same polynomial at degree 6
    c6 = elevate(m.coef_.reshape(4, 4, 6), 3, 6).reshape(49, 6)
    u = (X[:, 0] - m.lo_[0]) / (m.hi_[0] - m.lo_[0])
    v = (X[:, 1] - m.lo_[1]) / (m.hi_[1] - m.lo_[1])
    np.testing.assert_allclose(tensor_design(u, v, 6) @ c6, y, atol=1e-8)
    ev6 = BernsteinEval(c6, 6, m.lo_, m.hi_)
    for i in range(0, 400, 37):
        np.testing.assert_allclose(ev6(X[i, 0], X[i, 1])[0], y[i], atol=1e-8)


def test_bernstein_range_and_extrapolation_flag() -> None:
    X = np.column_stack([np.linspace(-0.5, 0.5, 200), np.tile(np.linspace(-0.3, 0.3, 20), 10)])
    y = np.column_stack([X[:, 0], X[:, 1]] + [X[:, 0] * X[:, 1]] * 4)
    m = BernsteinRegressor(degree=2).fit(X, y)
    assert list(m.outside([[0.0, 0.0], [0.5, 0.3], [0.51, 0.0], [0.0, -0.31]])) == [False, False, True, True]
    ev = m.to_eval()
    assert ev(0.5, 0.3)[1] is False and ev(0.6, 0.0)[1] is True and ev(0.0, -0.4)[1] is True


def test_physics_identifies_mass_com_and_mount() -> None:
    from services.calibration.synthetic import BIAS, COM, MASS, MOUNT, sweep

    d = sweep("t", n=1200, cable=0.0, noise=(1e-4, 1e-6))
    m = GravityWrenchRegressor().fit(d.X, d.wrench)
    assert m.mass_ == pytest.approx(MASS, rel=1e-3)
    np.testing.assert_allclose(m.c_, COM, atol=2e-4)
    np.testing.assert_allclose(m.bias_, BIAS, atol=2e-4)
    np.testing.assert_allclose(m.R_mount_, MOUNT, atol=2e-3)
    # over a small range the fit is ill-conditioned, and says so
    small = sweep("s", n=1200, cable=0.0, roll=(-0.05, 0.05), tilt=(-0.05, 0.05))
    ms = GravityWrenchRegressor().fit(small.X, small.wrench)
    assert ms.condition_["force_design"] > 10 * m.condition_["force_design"]
    assert ms.condition_["mass_se_kg"] > 10 * m.condition_["mass_se_kg"]
