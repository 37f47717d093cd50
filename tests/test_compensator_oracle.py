"""The oracle compensator (the simulator's TRUE parameters through the same pipeline) and the
done-when comparison: egg-point / egg-path tip-force RMSE of a calibration fitted from simulated
trials, next to the oracle, within 1.5x of it.

The comparison runs at array level (services/calibration/simdata.py: the simulator's scenario plans,
true loads and transducer model, poses exact at the sensor stamps; fitting with the calibration
package's own functions), so it takes seconds, not the minutes of recording trial files. The same
comparison over recorded trial files and the `fsd calibrate` CLI: `python benchmarks/compensator.py
--oracle`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from fsd_common.compensation.pipeline import compensate
from services.compensator.oracle import SimOracle


def _rig(seed: int = 1) -> Any:
    from services.simulator.physics import RigModel, RigParams

    return RigModel(RigParams(), seed=seed)


def test_oracle_recovers_the_true_tip_force_from_noise_free_loads():
    m = _rig()
    o = SimOracle(m)
    rng = np.random.default_rng(3)
    n = 40
    roll, tilt = rng.uniform(-0.5, 0.5, n), rng.uniform(-0.4, 0.4, n)
    hand = rng.normal(0, 1, (n, 6)) * [4, 4, 6, 0.2, 0.2, 0.1]
    f_world = rng.normal(0, 0.3, (n, 3))
    loads = m.loads(roll, tilt, hand, f_world, np.zeros((n, 3)), np.ones(n, bool))
    bias_d, bias_w = o._bias["drill"], o._bias["wrist"]
    for i in range(n):
        res = compensate(tuple(loads.drill[i] + bias_d), roll[i], tilt[i], tuple(loads.wrist[i] + bias_w), o)
        assert res.force == pytest.approx(tuple(loads.tip_wrench[i, :3]), abs=1e-6)
        assert res.hand_force == pytest.approx(tuple(loads.leakage[i]), abs=1e-6)
        assert res.tool_weight == pytest.approx(tuple(loads.tool_weight[i] + bias_d), abs=1e-12)


# --- the done-when comparison -------------------------------------------------------------------------


def _contact_trial(m: Any, scenario: str, run: int = 0) -> dict[str, np.ndarray]:
    """An egg trial as arrays: drill 100 Hz, wrist 200 Hz, measured through the transducer model, the
    pose at each stamp, and the true tip force in the drill frame (what /sim/truth carries)."""
    from services.simulator.scenarios import build_plan

    plan = build_plan(scenario, m, (0.0, 0.0, 0.0, 0.0, 0.0), run=run)
    out: dict[str, np.ndarray] = {}
    for sensor, hz in (("drill", 100.0), ("wrist", 200.0)):
        t = np.arange(0.0, plan.duration, 1.0 / hz)
        inp = plan.inputs(t)
        loads = m.loads(inp.drill_rt[:, 0], inp.drill_rt[:, 1], inp.hand_w, inp.f_tip_world, inp.tip_world,
                        inp.mounted)
        out[sensor] = m.measure(sensor, loads.drill if sensor == "drill" else loads.wrist, t,
                                m.rng(f"oracle-test:{scenario}:{run}:{sensor}"))
        out[f"{sensor}_t"] = t
        if sensor == "drill":
            out["roll"], out["tilt"] = inp.pose[:, 3].copy(), inp.pose[:, 4].copy()
            out["truth"] = loads.tip_wrench[:, :3]
            out["contact"] = np.linalg.norm(loads.tip_wrench[:, :3], axis=1) > 0
    return out


def _score(trial: dict[str, np.ndarray], artifact: Any) -> dict[str, float]:
    """RMSE (N) of the tip-force vector over the contact samples (the paper's and `fsd analyze`'s
    metric) and over the whole trial, wrist interpolated at the drill stamps."""
    wt, w = trial["wrist_t"], trial["wrist"]
    err = []
    for i, t in enumerate(trial["drill_t"]):
        wrist = tuple(np.interp(t, wt, w[:, k]) for k in range(6))
        res = compensate(tuple(trial["drill"][i].tolist()), float(trial["roll"][i]), float(trial["tilt"][i]),
                         wrist, artifact)
        err.append(np.subtract(res.force, trial["truth"][i]))
    e2 = (np.asarray(err) ** 2).sum(axis=1)
    return {"contact": float(math.sqrt(e2[trial["contact"]].mean())), "all": float(math.sqrt(e2.mean()))}


def _fitted_artifact(m: Any) -> Any:
    from fsd_common.calibration.build import ArtifactBuilder
    from fsd_common.calibration.handforce import adjoint, rpy_matrix
    from services.calibration.handfit import QUICK_GRIDS, fit_hand_force, hand_trial
    from services.calibration.simdata import simulate
    from services.calibration.toolweight import fit_sensor
    from services.simulator.cad import nominal_rig

    # what a lab has: nominal CAD geometry, 1.5 mm and 1.5 deg off the truth (only the oracle has it)
    cad = nominal_rig(m.params)
    drill_to_wrist = adjoint(rpy_matrix(tuple(cad["drill_in_wrist_rpy_deg"])), np.asarray(cad["drill_in_wrist_xyz_m"]))
    sweeps = [simulate("tool-weight-sweep", seed=m.seed, run=r, rig=m) for r in (0, 1)]
    b = ArtifactBuilder(tip_offset_m=float(cad["tip_offset_m"]), source_trials=[s.trial for s in sweeps])
    for sensor in ("drill", "wrist"):
        f = fit_sensor([getattr(s, sensor) for s in sweeps], degrees=(2, 4, 6, 8), max_samples=6000)
        b.add_tool_weight(sensor, physics=f.physics.to_eval(), lo=f.lo, hi=f.hi,
                          bernstein=(f.coef, f.degree, f.axis_degrees))
    tool = b.build()
    # six hand-force runs: with three, egg-point sat at 1.6x the oracle (data-limited f_z leakage fit)
    hands = [simulate("hand-force", seed=m.seed, run=r, rig=m) for r in range(6)]
    hts = [hand_trial(h.drill, h.wrist, tool) for h in hands]
    fit, _report = fit_hand_force(hts, drill_to_wrist=drill_to_wrist, models=("linear", "mlp"), grids=QUICK_GRIDS,
                                  max_samples=2000)
    b = ArtifactBuilder.from_artifact(tool)
    b.set_hand_force(variant=fit.variant, orientation=True, drill_to_wrist=drill_to_wrist, model=fit.model,
                     fallback=fit.fallback, domain=fit.domain)
    return b.build()


@pytest.fixture(scope="module")
def comparison() -> dict[str, dict[str, float]]:
    pytest.importorskip("fsd_common.calibration.build")
    pytest.importorskip("services.calibration.handfit")
    m = _rig(seed=1)
    fitted = _fitted_artifact(m)
    oracle = SimOracle(m)
    table: dict[str, dict[str, dict[str, float]]] = {}
    for scenario in ("egg-point", "egg-path"):
        trial = _contact_trial(m, scenario)
        table[scenario] = {"fitted": _score(trial, fitted), "oracle": _score(trial, oracle)}
    print("\n tip-force RMSE (mN)   contact: fitted  oracle  ratio    all samples: fitted  oracle  ratio")
    for k, v in table.items():
        f, o = v["fitted"], v["oracle"]
        print(f" {k:18s} {f['contact'] * 1e3:15.1f} {o['contact'] * 1e3:7.1f} {f['contact'] / o['contact']:6.2f}"
              f" {f['all'] * 1e3:20.1f} {o['all'] * 1e3:7.1f} {f['all'] / o['all']:6.2f}")
    return table


def test_oracle_is_at_the_noise_floor(comparison):
    for scenario, v in comparison.items():
        for where in ("contact", "all"):
            assert v["oracle"][where] < 0.015, f"{scenario}: oracle RMSE {v['oracle'][where] * 1e3:.1f} mN ({where})"


def test_fitted_calibration_within_1_5x_of_the_oracle(comparison):
    """Scored over the contact samples, as the paper scores and as `fsd analyze` reports; the whole
    trial also includes the fast approach before the first contact, where the hand wrench leaves the
    hand-force model's domain (flagged extrapolated and moving) and the linear fallback is coarse."""
    for scenario, v in comparison.items():
        f, o = v["fitted"]["contact"], v["oracle"]["contact"]
        assert f <= 1.5 * o, f"{scenario}: fitted {f * 1e3:.1f} mN vs oracle {o * 1e3:.1f} mN"


def test_the_oracles_inertial_load_is_the_simulators():
    """The oracle's short form of the inertial load equals what RigModel.loads adds with inertia on,
    and is absent on a rig simulated without inertia."""
    from services.simulator.physics import RigModel, RigParams

    rng = np.random.default_rng(4)
    real = RigModel(RigParams.from_config({}, "realistic"), seed=2)
    oracle = SimOracle(real)
    for _ in range(5):
        roll, tilt = rng.uniform(-0.5, 0.5, 2)
        acc = rng.normal(0.0, 0.8, 3)
        loads = real.loads(np.array([roll]), np.array([tilt]), np.zeros((1, 6)), np.zeros((1, 3)), np.zeros((1, 3)),
                           np.array([True]), acc_world=acc[None, :])
        assert np.asarray(oracle.inertial_load("drill", roll, tilt, tuple(acc))) == pytest.approx(loads.inertia[0], abs=1e-12)
    assert SimOracle(RigModel(RigParams.from_config({}, "ideal"))).inertial_load("drill", 0.1, 0.2, (1.0, 0, 0)) is None


def test_on_a_spherical_burr_the_oracle_recovers_the_tip_force_through_the_centre():
    """A spherical burr's force passes through its centre (RigParams.burr_contact "sphere"): the
    oracle divides the torque by the distance to it and recovers the tip force exactly, for contact
    anywhere on the sphere; with the burr tip's lever arm it would be off by radius / offset."""
    from services.simulator.physics import RigModel, RigParams

    m = RigModel(RigParams(burr_radius=0.003, burr_contact="sphere"), seed=1)
    o = SimOracle(m)
    assert o.lever_arm_m == pytest.approx(o.tip_offset_m - 0.003)
    rng = np.random.default_rng(5)
    n = 20
    roll, tilt = rng.uniform(-0.5, 0.5, n), rng.uniform(-0.4, 0.4, n)
    f_world = rng.normal(0, 0.5, (n, 3))
    loads = m.loads(roll, tilt, np.zeros((n, 6)), f_world, np.zeros((n, 3)), np.ones(n, bool))
    for i in range(n):
        res = compensate(tuple(loads.drill[i] + o._bias["drill"]), roll[i], tilt[i],
                         tuple(loads.wrist[i] + o._bias["wrist"]), o)
        assert res.force == pytest.approx(tuple(loads.tip_wrench[i, :3]), abs=1e-6)


def test_error_terms_hybrid_is_the_fitted_artifact_or_the_oracle_term_by_term():
    """benchmarks/error_terms.py's Hybrid: no oracle term gives the fitted artifact's tip force,
    every term the oracle's, and one term changes only what that term computes."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from benchmarks.error_terms import TERMS, Hybrid
    from services.compensator.oracle import LinearHand, RigidTool, physics_artifact

    m = _rig()
    o = SimOracle(m)
    fitted = physics_artifact(RigidTool.of(0.31, (0.003, -0.002, 0.03)), wrist=RigidTool.of(0.5),
                              hand=LinearHand(np.eye(6) * 0.03), tip_offset_m=0.12)
    rng = np.random.default_rng(6)
    for _ in range(5):
        drill, wrist = tuple(rng.normal(0, 1, 6) * 0.5), tuple(rng.normal(0, 1, 6) * 2)
        roll, tilt = rng.uniform(-0.5, 0.5, 2)
        f, orc = compensate(drill, roll, tilt, wrist, fitted), compensate(drill, roll, tilt, wrist, o)
        none, every = Hybrid(fitted, o, set()), Hybrid(fitted, o, set(TERMS))
        assert compensate(drill, roll, tilt, wrist, none).force == pytest.approx(f.force, abs=1e-12)
        assert compensate(drill, roll, tilt, wrist, every).force == pytest.approx(orc.force, abs=1e-9)
        tw = compensate(drill, roll, tilt, wrist, Hybrid(fitted, o, {"tool weight"}))
        assert tw.tool_weight == pytest.approx(orc.tool_weight, abs=1e-12)
    with pytest.raises(ValueError, match="unknown terms"):
        Hybrid(fitted, o, {"tool-weight"})
