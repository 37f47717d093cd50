"""Tool-weight fitting: grouped CV, degree choice, held-out reports, physics vs Bernstein on the
closed-form synthetic rig and on the rig simulator's model."""

from __future__ import annotations

import numpy as np
import pytest

from fsd_common.calibration.build import ArtifactBuilder
from services.calibration.synthetic import sweep
from services.calibration.toolweight import fit_sensor, grouped_splits, make_groups


def test_groups_are_trials_and_folds_never_share_one() -> None:
    groups, k = make_groups(["a", "b", "c", "a"], [10, 20, 30, 5])
    assert k == 3
    assert list(np.unique(groups[:10])) == [0] and list(np.unique(groups[60:])) == [0]
    for tr, te in grouped_splits(groups, k):
        assert not set(groups[tr]) & set(groups[te])
        assert len(set(groups[te])) == 1  # one trial held out per fold


def test_single_trial_groups_are_time_segments_spread_over_the_sweep() -> None:
    groups, k = make_groups(["only"], [1000], segments=40, folds=5)
    assert k == 5
    # contiguous runs of 25 samples share a group; each group spans the whole trial
    assert all(len(set(groups[i:i + 25])) == 1 for i in range(0, 1000, 25))
    for g in range(5):
        idx = np.flatnonzero(groups == g)
        assert idx.min() < 200 and idx.max() > 800
    for tr, te in grouped_splits(groups, k):
        assert not set(groups[tr]) & set(groups[te])


def test_grouped_cv_really_groups_a_trial_offset_shows_up_held_out() -> None:
    """Each trial gets its own bias offset: held-out (grouped) errors must see it, while the
    in-sample fit hides it — proof that no trial is in both a fold's train and test part."""
    trials = []
    for i, off in enumerate((0.0, 0.05, -0.05)):
        d = sweep(f"t{i}", n=900, cable=1.0, seed=i)
        d.wrench[:, 2] += off
        trials.append(d)
    fit = fit_sensor(trials, degrees=(3, 4))
    heldout = fit.report["bernstein"]["heldout"]["rmse"][2]
    assert heldout > 0.03  # the ±0.05 N trial offsets cannot be learnt from the other trials
    assert fit.report["folds"] == 3 and fit.report["cv_groups"] == "trial"


def test_bernstein_beats_physics_with_cables_and_both_reach_noise_without() -> None:
    noise = (0.003, 4e-5)
    with_cable = [sweep(f"c{i}", n=1200, cable=1.0, noise=noise, seed=i) for i in range(2)]
    fit = fit_sensor(with_cable, degrees=range(1, 7))
    ratio = np.array(fit.report["ratio_physics_over_bernstein"])
    assert np.all(ratio > 3), ratio
    bern = np.array(fit.report["bernstein"]["heldout"]["rmse"])
    assert np.all(bern < 1.3 * np.array([noise[0]] * 3 + [noise[1]] * 3)), bern
    assert max(fit.axis_degrees) == fit.degree and fit.coef.shape == ((fit.degree + 1) ** 2, 6)
    no_cable = [sweep(f"n{i}", n=1200, cable=0.0, noise=noise, seed=10 + i) for i in range(2)]
    fit0 = fit_sensor(no_cable, degrees=range(1, 7))
    floor = np.array([noise[0]] * 3 + [noise[1]] * 3)
    for model in ("physics", "bernstein"):
        r = np.array(fit0.report[model]["heldout"]["rmse"])
        assert np.all(r < 1.15 * floor), (model, r)
    assert fit0.report["physics"]["mass_kg"] == pytest.approx(0.3, rel=0.01)


def test_small_range_is_reported_as_ill_conditioned() -> None:
    d = sweep("small", n=1000, cable=0.0, roll=(-0.08, 0.08), tilt=(-0.08, 0.08))
    fit = fit_sensor([d], degrees=(1, 2))
    notes = fit.report["physics"]["notes"]
    assert notes and "barely separate" in notes[0]


def test_stored_model_flags_outside_range_and_reproduces_fit() -> None:
    d = sweep("a", n=1200, cable=1.0)
    fit = fit_sensor([d], degrees=(2, 4, 6))
    b = ArtifactBuilder(tip_offset_m=0.12)
    b.add_tool_weight("drill", physics=fit.physics.to_eval(), lo=fit.lo, hi=fit.hi,
                      bernstein=(fit.coef, fit.degree, fit.axis_degrees))
    art = b.build()
    y, ex = art.tool_weight_many("drill", d.roll, d.tilt)
    assert not ex.any()
    assert np.sqrt(np.mean((y - d.wrench) ** 2, axis=0))[2] < 0.005
    assert art.tool_weight("drill", fit.hi[0] + 0.05, 0.0)[1]
    assert art.tool_weight("drill", 0.0, fit.lo[1] - 0.05)[1]


@pytest.fixture(scope="module")
def sim_sweeps() -> dict[str, list]:
    from services.calibration.simdata import model, simulate

    out = {}
    for cable in (True, False):
        m = model(1, cable=cable)
        out[str(cable)] = [simulate("tool-weight-sweep", rig=m, run=r, options={"grid": 7}) for r in range(2)]
    return out


def _floor(trials: list) -> np.ndarray:
    r = np.concatenate([t.drill.wrench - t.truth_tool_weight - t.truth_drill_bias for t in trials])
    return np.sqrt(np.mean(r**2, axis=0))


def test_simulator_cables_on_bernstein_beats_physics_several_times(sim_sweeps) -> None:
    trials = sim_sweeps["True"]
    fit = fit_sensor([t.drill for t in trials])
    ratio = np.array(fit.report["ratio_physics_over_bernstein"])
    assert np.all(ratio > 3), ratio
    bern = np.array(fit.report["bernstein"]["heldout"]["rmse"])
    assert np.all(bern < 1.3 * _floor(trials)), (bern, _floor(trials))


def test_simulator_cables_off_both_models_reach_the_noise_floor(sim_sweeps) -> None:
    trials = sim_sweeps["False"]
    fit = fit_sensor([t.drill for t in trials])
    floor = _floor(trials)
    for model in ("physics", "bernstein"):
        r = np.array(fit.report[model]["heldout"]["rmse"])
        assert np.all(r < 1.15 * floor), (model, r, floor)
    from services.calibration.simdata import model as rig

    p = rig(1).params
    assert fit.report["physics"]["mass_kg"] == pytest.approx(p.drill_mass, rel=0.01)
    np.testing.assert_allclose(fit.report["physics"]["com_m"], p.drill_com, atol=5e-4)


def test_one_trial_and_several_trials_agree(sim_sweeps) -> None:
    """A fit on one sweep (CV over its time segments) and on several sweeps give the same model."""
    trials = sim_sweeps["True"]
    one = fit_sensor([trials[0].drill])
    many = fit_sensor([t.drill for t in trials])
    rr = np.linspace(max(one.lo[0], many.lo[0]), min(one.hi[0], many.hi[0]), 15)
    tt = np.linspace(max(one.lo[1], many.lo[1]), min(one.hi[1], many.hi[1]), 15)
    R, T = (a.ravel() for a in np.meshgrid(rr, tt))
    b = ArtifactBuilder(tip_offset_m=0.12)
    for name, f in (("one", one), ("many", many)):
        b.add_tool_weight(name, physics=f.physics.to_eval(), lo=f.lo, hi=f.hi, bernstein=(f.coef, f.degree, f.axis_degrees))
    art = b.build()
    y1, _ = art.tool_weight_many("one", R, T)
    y2, _ = art.tool_weight_many("many", R, T)
    floor = _floor(trials)
    diff = np.sqrt(np.mean((y1 - y2) ** 2, axis=0))
    assert np.all(diff < 0.6 * floor), (diff, floor)
