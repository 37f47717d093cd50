"""Closed-form synthetic calibration data (gravity from fsd_common.kinematics plus a nonlinear cable
term), for tests and examples that must not depend on the simulator."""

from __future__ import annotations

import numpy as np

from fsd_common.calibration.build import ArtifactBuilder
from fsd_common.calibration.handforce import (
    ForestLeakageRegressor,
    LinearLeakageRegressor,
    MLPLeakageRegressor,
    adjoint,
    fit_domain,
)
from fsd_common.kinematics import gravity_in_frame, rot_x, rot_z
from services.calibration.tooldata import PoseWrench

MASS = 0.3
COM = np.array([0.003, -0.002, 0.03])
MOUNT = rot_z(np.radians(20.0)) @ rot_x(np.radians(145.0))
BIAS = np.array([0.35, -0.22, 0.61, 4.1e-3, -2.7e-3, 1.3e-3])


def rigid_wrench(roll: np.ndarray, tilt: np.ndarray, mass: float = MASS, com: np.ndarray = COM,
                 mount: np.ndarray = MOUNT) -> np.ndarray:
    g = np.array([gravity_in_frame(r, t, mount) for r, t in zip(roll, tilt, strict=True)])
    f = mass * g
    return np.column_stack([f, np.cross(com, f)])


def cable_wrench(roll: np.ndarray, tilt: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """A smooth, non-rigid-body load: what slack cables add (largest with tilt)."""
    s = scale * np.column_stack([
        0.12 * np.sin(2.7 * tilt + 0.3) * np.cos(2 * roll), 0.08 * np.cos(3.0 * roll) * np.sin(3.0 * tilt), 0.08 * np.sin(3.0 * roll + tilt) * np.cos(2.0 * tilt),
        1.5e-3 * np.sin(3.1 * tilt), 1.0e-3 * roll**2 * tilt, 0.5e-3 * np.sin(2 * roll) * tilt])
    return s


def sweep(trial: str, *, n: int = 1500, cable: float = 1.0, noise: tuple[float, float] = (0.003, 4e-5),
          roll: tuple[float, float] = (-0.6, 0.6), tilt: tuple[float, float] = (-0.5, 0.5), seed: int = 0,
          sensor: str = "drill") -> PoseWrench:
    """A serpentine roll/tilt sweep with rigid gravity, biases, cable term and Gaussian noise."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0, 1, n)
    rows = 8
    row = np.minimum((s * rows).astype(int), rows - 1)
    frac = s * rows - row
    frac = np.where(row % 2 == 0, frac, 1 - frac)
    r = roll[0] + (roll[1] - roll[0]) * frac + rng.normal(0, 0.005, n)
    t = tilt[0] + (tilt[1] - tilt[0]) * (row + 0.5 * frac) / rows + rng.normal(0, 0.005, n)
    w = rigid_wrench(r, t) + cable_wrench(r, t, cable) + BIAS
    w += rng.normal(0, 1, (n, 6)) * np.array([noise[0]] * 3 + [noise[1]] * 3)
    stamp = 1_700_000_000_000_000_000 + (np.arange(n) * 1e7).astype(np.int64)
    return PoseWrench(trial, sensor, stamp, r, t, w)


def toy_artifact(*, hand: str | None = "mlp", seed: int = 0) -> tuple[object, dict[str, object]]:
    """A small but complete artifact (Bernstein tool weight on both sensors, a hand-force model of the
    given kind) and the fitted estimators it came from."""
    from fsd_common.calibration.bernstein import BernsteinRegressor
    from fsd_common.calibration.physics import GravityWrenchRegressor

    data = sweep("toy", n=800, seed=seed)
    bp = BernsteinRegressor(degree=4).fit(data.X, data.wrench)
    ph = GravityWrenchRegressor().fit(data.X, data.wrench)
    b = ArtifactBuilder(tip_offset_m=0.125, sensors={"drill": {"serial": "FT0001", "product": "Nano43"}},
                        source_trials=["toy"])
    for s in ("drill", "wrist"):
        b.add_tool_weight(s, physics=ph.to_eval(), lo=bp.lo_, hi=bp.hi_, bernstein=(bp.coef_, 4, [4] * 6))
    out: dict[str, object] = {"bernstein": bp, "physics": ph}
    if hand is not None:
        rng = np.random.default_rng(seed)
        X = np.column_stack([rng.normal(0, [3, 3, 3, 0.1, 0.1, 0.1], (600, 6)), rng.uniform(-0.5, 0.5, (600, 2))])
        K = rng.normal(0, 0.02, (6, 6))
        y = X[:, :6] @ K.T + 0.002 * np.tanh(X[:, :6])
        est = {"mlp": MLPLeakageRegressor(hidden_layer_sizes=(16,), max_iter=200),
               "forest": ForestLeakageRegressor(n_estimators=10, max_depth=6),
               "linear": LinearLeakageRegressor()}[hand].fit(X, y)
        lin = LinearLeakageRegressor().fit(X, y)
        b.set_hand_force(variant="wrist-minus-drill", orientation=True,
                         drill_to_wrist=adjoint(np.eye(3), np.array([0.0, 0.035, -0.06])),
                         model=est, fallback=lin, domain=fit_domain(X))
        out |= {"hand": est, "linear": lin, "X": X, "y": y}
    b.reports["note"] = "toy"
    return b.build(), out
