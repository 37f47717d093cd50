"""Calibration trials straight from the rig simulator's model, as arrays (no files, no Zenoh).

For tests and benchmarks of the fitting code: the simulator's scenario plans give the robot pose,
the hand and the tip force at each instant; its `RigModel` gives the true loads; `measure` adds
bias, noise and quantisation. The robot orientation is taken exactly at each sensor stamp (what a
trial gives after interpolation). Trial files go through `fsd sim record` instead.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from services.calibration.tooldata import PoseWrench


@dataclass
class SimTrial:
    trial: str
    drill: PoseWrench
    wrist: PoseWrench
    truth_tool_weight: np.ndarray   # (N_drill, 6) true tool weight on the drill sensor (no bias)
    truth_leakage: np.ndarray       # (N_drill, 6) true leakage on the drill sensor
    truth_drill_bias: np.ndarray    # (N_drill, 6)


def model(seed: int = 1, **physics: Any) -> Any:
    from services.simulator.physics import RigModel, RigParams

    return RigModel(RigParams.from_config(physics), seed=seed)


def simulate(scenario: str, *, seed: int = 1, run: int = 0, physics: dict[str, Any] | None = None,
             options: dict[str, Any] | None = None, drill_hz: float = 100.0, wrist_hz: float = 200.0,
             start_pose: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0), rig: Any = None) -> SimTrial:
    """One simulated trial of `scenario` (e.g. tool-weight-sweep, hand-force) as arrays."""
    from services.simulator.scenarios import build_plan

    m = rig if rig is not None else model(seed, **(physics or {}))
    plan = build_plan(scenario, m, start_pose, options=options, run=run)
    name = f"sim-{scenario}-s{seed}-r{run}"
    out = {}
    truth = {}
    for sensor, hz in (("drill", drill_hz), ("wrist", wrist_hz)):
        t = np.arange(0.0, plan.duration, 1.0 / hz)
        inp = plan.inputs(t)
        # the hysteresis operator runs along this sensor's own samples, relaxed at the start (it is
        # rate-independent, so the drill's and the wrist's differ only at reversals between samples)
        hyst = m.hysteresis(inp.pose[:, 3], inp.pose[:, 4])[0] if m.params.hysteresis else None
        loads = m.loads(inp.drill_rt[:, 0], inp.drill_rt[:, 1], inp.hand_w, inp.f_tip_world, inp.tip_world,
                        inp.mounted, pos=inp.pose[:, :3], hysteresis=hyst)
        load = loads.drill if sensor == "drill" else loads.wrist
        rng = m.rng(f"calib-sim:{scenario}:{run}:{sensor}")
        reading = m.measure(sensor, load, t, rng)
        stamp = (1_700_000_000_000_000_000 + (t * 1e9)).astype(np.int64)
        out[sensor] = PoseWrench(name, sensor, stamp, inp.pose[:, 3].copy(), inp.pose[:, 4].copy(), reading)
        if sensor == "drill":
            truth = {"tw": loads.tool_weight, "leak": loads.leakage, "bias": m.bias("drill", t)}
    return SimTrial(name, out["drill"], out["wrist"], truth["tw"], truth["leak"], truth["bias"])
