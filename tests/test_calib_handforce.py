"""Hand-force calibration on the rig simulator's model: Table 1, held-out trials, leakage recovery,
the domain fallback, and the wrist-minus-drill variant keeping tip force out of the features."""

from __future__ import annotations

import numpy as np
import pytest

from fsd_common.calibration.build import ArtifactBuilder
from fsd_common.calibration.handforce import AXES, MODELS, StiffeningLeakageRegressor, signed_squares
from services.calibration.handfit import (
    QUICK_GRIDS,
    VARIANT_BAND,
    fit_hand_force,
    hand_trial,
    split_by_coverage,
    table1_markdown,
)
from services.calibration.toolweight import fit_sensor


@pytest.fixture(scope="module")
def rig():
    from services.calibration.simdata import model

    return model(3)


@pytest.fixture(scope="module")
def tool(rig):
    from services.calibration.simdata import simulate

    sweeps = [simulate("tool-weight-sweep", rig=rig, run=r, options={"grid": 7}) for r in range(2)]
    b = ArtifactBuilder(tip_offset_m=float(rig.r_tip[2]))
    for s in ("drill", "wrist"):
        f = fit_sensor([getattr(t, s) for t in sweeps], degrees=range(2, 7))
        b.add_tool_weight(s, physics=f.physics.to_eval(), lo=f.lo, hi=f.hi, bernstein=(f.coef, f.degree, f.axis_degrees))
    return b.build()


@pytest.fixture(scope="module")
def fitted(rig, tool):
    from services.calibration.simdata import simulate

    hts = []
    for r in range(4):
        st = simulate("hand-force", rig=rig, run=r, options={"trials": 2, "pushes": 5})
        hts.append(hand_trial(st.drill, st.wrist, tool, truth_leakage=st.truth_leakage))
    fit, report = fit_hand_force(hts, drill_to_wrist=rig.Ad_wd, grids=QUICK_GRIDS, max_samples=700)
    return hts, fit, report


def test_table1_for_both_variants_and_every_model(fitted) -> None:
    _, fit, rep = fitted
    assert set(rep["table1"]) == {"wrist-change", "wrist-minus-drill"}
    for rows in rep["table1"].values():
        assert set(rows) == set(MODELS)
        for r in rows.values():
            assert len(r["improvement_pct"]) == 6 and len(r["deployed_improvement_pct"]) == 6
            assert 0.0 <= r["heldout_inside_fraction"] <= 1.0
    assert rep["selected"] == {"variant": fit.variant, "model": fit.kind}
    assert rep["criterion"]["axes"] == ["fz", "tx", "ty"]
    # chosen by the inner CV on the training trials, not by the held-out scores Table 1 reports:
    # nothing beats the choice in CV by more than the stated tie margins
    cv = {(v, k): r["cv_criterion_pct"] for v, rows in rep["table1"].items() for k, r in rows.items()}
    assert max(cv.values()) - cv[(fit.variant, fit.kind)] <= VARIANT_BAND + 0.1
    assert max(c for (v, _), c in cv.items() if v == fit.variant) - cv[(fit.variant, fit.kind)] <= 0.1 + 1e-9
    assert "cross-validation on the training trials" in rep["criterion"]["rule"]
    md = table1_markdown(rep)
    assert "| linear" in md and "τx" in md and "✔" in md


def test_heldout_trials_are_disjoint_and_least_covered(fitted) -> None:
    hts, _, rep = fitted
    assert rep["heldout_trials"] and rep["train_trials"]
    assert not set(rep["heldout_trials"]) & set(rep["train_trials"])
    nov = rep["novelty"]
    worst_train = max(nov[t] for t in rep["train_trials"])
    assert all(nov[t] >= worst_train for t in rep["heldout_trials"])
    # grid search folds are grouped by training trial: one fold per trial
    for rows in rep["table1"].values():
        assert all(r["cv_folds"] == len(rep["train_trials"]) for r in rows.values())
    train, test, _ = split_by_coverage(hts, n_test=1)
    assert len(test) == 1 and len(train) == 3


def test_linear_model_recovers_the_configured_leakage(fitted) -> None:
    _, fit, rep = fitted
    # the linear model on held-out trials against the simulator's true leakage
    lin = rep["table1"]["wrist-minus-drill"]["linear"]["improvement_pct"]
    for a in ("fx", "fy", "tx", "ty", "tz"):
        assert lin[AXES.index(a)] > 70.0, (a, lin)
    rel = rep["truth_relative_error"]
    for a in ("fx", "fy", "tx", "ty", "tz"):
        assert rel[AXES.index(a)] < 0.25, (a, rel)


def test_artifact_evaluates_the_selected_model_with_domain_fallback(rig, tool, fitted) -> None:
    hts, fit, _ = fitted
    b = ArtifactBuilder.from_artifact(tool)
    b.set_hand_force(variant=fit.variant, orientation=True, drill_to_wrist=rig.Ad_wd, model=fit.model,
                     fallback=fit.fallback, domain=fit.domain)
    art = b.build()
    t = hts[0]
    base, _ = art.tool_weight_many("wrist", t.roll, t.tilt)
    wrist = t.dw + base
    Y, flags = art.hand_force_many(wrist, t.y, t.roll, t.tilt)
    X, _ = art.hand.features_many(wrist, t.y, t.roll, t.tilt)
    inside = ~flags
    np.testing.assert_allclose(Y[inside], fit.model.predict(X[inside]), atol=1e-9)
    np.testing.assert_allclose(Y[~inside], fit.fallback.predict(X[~inside]), atol=1e-9)
    for i in range(0, len(t.y), 97):
        y1, f1 = art.hand_force(wrist[i], t.y[i], t.roll[i], t.tilt[i])
        assert f1 == bool(flags[i])
        np.testing.assert_allclose(y1, Y[i], atol=1e-9)


def test_wrist_minus_drill_keeps_tip_force_out_of_the_features(rig, tool, fitted) -> None:
    """A tip force loads the drill sensor and, in series, the wrist. The wrist-change variant sees it
    as hand force; the wrist-minus-drill variant subtracts it before the model sees anything."""
    hts, fit, _ = fitted
    t = hts[1]
    tip = rig.tip_wrench(np.array([[0.3, -0.2, 1.0]]))[0]
    preds = {}
    for variant in ("wrist-change", "wrist-minus-drill"):
        b = ArtifactBuilder.from_artifact(tool)
        b.set_hand_force(variant=variant, orientation=True, drill_to_wrist=rig.Ad_wd, model=fit.fallback,
                         fallback=fit.fallback, domain=fit.domain)
        art = b.build()
        base, _ = art.tool_weight_many("wrist", t.roll[:50], t.tilt[:50])
        y0, _ = art.hand_force_many(t.dw[:50] + base, t.y[:50], t.roll[:50], t.tilt[:50])
        y1, _ = art.hand_force_many(t.dw[:50] + base + rig.Ad_wd @ tip, t.y[:50] + tip, t.roll[:50], t.tilt[:50])
        preds[variant] = np.abs(y1 - y0).max()
    assert preds["wrist-minus-drill"] < 1e-9
    assert preds["wrist-change"] > 1e-3


def test_the_command_line_offers_every_model() -> None:
    from services.calibration.cli import HAND_MODELS

    assert HAND_MODELS == MODELS


def test_the_stiffening_model_recovers_a_stiffening_leakage_the_linear_one_cannot(rig, fitted) -> None:
    """The simulator's leakage is K h_D + q ⊙ h_D ⊙ |h_D| (printed parts stiffening, in the drill
    frame). On held-out trials against that true leakage the stiffening model is much closer than
    the linear one on the axes the tip force is made of, and it is what the CV selects."""
    _, fit, rep = fitted
    rows = rep["table1"]["wrist-minus-drill"]
    lin, stiff = rows["linear"], rows["stiffening"]
    assert stiff["cv_criterion_pct"] > lin["cv_criterion_pct"] + 5.0
    for a in ("fz", "tx", "ty"):
        i = AXES.index(a)
        assert stiff["improvement_pct"][i] > lin["improvement_pct"][i], (a, stiff, lin)
    assert fit.kind == "stiffening"
    assert not np.any(fit.domain.precision)  # its domain is the box alone (BOX_ONLY)
    # the fallback outside the domain stays the plain linear model
    assert not hasattr(fit.fallback, "squares_coef_")


def test_stiffening_exports_what_it_predicts_and_reads_only_the_wrench(rig) -> None:
    rng = np.random.default_rng(4)
    X = np.column_stack([rng.normal(0, [3, 3, 3, 0.3, 0.3, 0.3], (600, 6)), rng.uniform(-0.5, 0.5, (600, 2))])
    Z = np.linalg.inv(rig.Ad_wd)
    y = X[:, :6] @ rng.normal(0, 0.05, (6, 6)) + signed_squares(X[:, :6], Z) @ rng.normal(0, 0.01, (6, 6)) + 0.01
    est = StiffeningLeakageRegressor(exclude_trailing=2, drill_from_wrist=Z).fit(X, y)
    np.testing.assert_allclose(est.predict(X), y, atol=1e-8)  # the form is exact: it is recovered exactly
    ev = est.to_eval()
    np.testing.assert_allclose(ev.predict(X), est.predict(X), atol=1e-12)
    for i in range(0, 600, 113):
        np.testing.assert_allclose(ev(X[i]), est.predict(X[i:i + 1])[0], atol=1e-12)
    X2 = X.copy()
    X2[:, 6:] += 1.0  # roll and tilt are not among its inputs
    np.testing.assert_allclose(ev.predict(X2), ev.predict(X), atol=1e-12)


def test_the_stiffening_domain_is_the_box_the_flexible_models_keep_the_distance(fitted) -> None:
    """Inside every feature's training range but in a combination no push had: still inside the
    domain for a model linear in its parameters (its error there is bounded), outside for the MLP."""
    from services.calibration.handfit import model_domain

    hts, _, _ = fitted
    X = np.concatenate([t.dw for t in hts])
    X = np.column_stack([X, np.zeros((len(X), 2))])
    box, full = model_domain(X, 2, box_only=True), model_domain(X, 2)
    odd = X.mean(axis=0)
    odd[:6] = np.where(np.arange(6) % 2 == 0, 0.9 * X[:, :6].max(axis=0), 0.9 * X[:, :6].min(axis=0))
    assert box.contains(odd) and not full.contains(odd)
    assert not box.contains(np.concatenate([X[:, :6].max(axis=0) * 1.5, [0.0, 0.0]]))


def test_an_artifact_with_a_squared_fallback_is_refused(rig, tool, fitted) -> None:
    """Outside its domain the artifact answers with its fallback, which must extrapolate benignly:
    a fallback with squares is refused at load, as a model with a bad squares array is."""
    from fsd_common.calibration.artifact import load_artifact
    from fsd_common.errors import CalibrationError

    _, fit, _ = fitted
    assert fit.kind == "stiffening"
    b = ArtifactBuilder.from_artifact(tool)
    b.set_hand_force(variant=fit.variant, orientation=True, drill_to_wrist=rig.Ad_wd, model=fit.model,
                     fallback=fit.model, domain=fit.domain)
    with pytest.raises(CalibrationError, match="fallback must be linear"):
        b.build()
    b = ArtifactBuilder.from_artifact(tool)
    b.set_hand_force(variant=fit.variant, orientation=True, drill_to_wrist=rig.Ad_wd, model=fit.model,
                     fallback=fit.fallback, domain=fit.domain)
    art = load_artifact(b.build().raw)  # the squares survive the file
    assert art.info()["models"]["hand_force"]["model"] == "stiffening"
    assert art.hand.model.squares is not None
