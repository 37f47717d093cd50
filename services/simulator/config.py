"""The `simulator` section of a session config."""

from __future__ import annotations

import math
from typing import Any

from fsd_common.config import Field, Section, in_range, non_negative, one_of, positive

# services/simulator/scenarios.py SCENARIOS (spelled here so loading a config does not import numpy)
SCENARIO_NAMES = ("tool-weight-sweep", "hand-force", "egg-point", "egg-path", "phantom", "freehand", "idle")



def _six_finite(v: Any) -> str | None:
    if not isinstance(v, list) or len(v) != 6 or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v):
        return "must be six finite numbers [fx, fy, fz, tx, ty, tz] (N, N·m)"
    return None


# Each scenario's options (services/simulator/scenarios.py reads them; `speed` is every scenario's
# time scale). Spelled here, without numpy, so a typo or a bad value in a session file is refused at
# load, naming the key, not when the scenario starts.
_SPEED = Field(float, check=in_range(0.01, 100), doc="time scale (2 = twice as fast)")
_COUNT = in_range(1, 1000)
SCENARIO_OPTIONS = Section(
    {
        "tool-weight-sweep": Section({
            "speed": _SPEED,
            "grid": Field(int, check=in_range(2, 50), doc="n x n roll/tilt grid"),
            "dwell": Field(float, check=in_range(0.01, 600), doc="s at each pose"),
            "move": Field(float, check=in_range(0.01, 600), doc="s between poses"),
            "jitter": Field(float, check=in_range(0, 1), doc="interior poses moved by up to this part of a step"),
            "shuttle": Field(float, check=in_range(0, 0.05), doc="m of position detour between poses"),
        }),
        "hand-force": Section({"speed": _SPEED, "trials": Field(int, check=_COUNT), "pushes": Field(int, check=_COUNT),
                               "poses": Field(int, check=_COUNT)}),
        "egg-point": Section({"speed": _SPEED, "points": Field(int, check=_COUNT)}),
        "egg-path": Section({"speed": _SPEED, "radius": Field(float, check=in_range(0.0005, 0.05), doc="m"),
                             "path_s": Field(float, check=in_range(0.1, 3600), doc="s")}),
        "phantom": Section({"speed": _SPEED, "strokes": Field(int, check=_COUNT)}),
        "freehand": Section({"speed": _SPEED, "points": Field(int, check=_COUNT)}),
        "idle": Section({"speed": _SPEED, "duration": Field(float, check=in_range(0.01, 86400), doc="s")}),
    },
    doc="per scenario name: options, e.g. {egg-point: {speed: 2, points: 9}}",
)


BOX = Section(
    {
        "rate_hz": Field(float, check=in_range(1, 7000), doc="RDT output rate (default: sensors.<name>.rate_hz)"),
        "product": Field(str, doc="prodname in netftapi2.xml (default: Nano43 drill, Gamma phantom, Mini45 wrist)"),
        "force_unit": Field(str, default="N", check=one_of("N", "lbf", "kN", "kgf")),
        "torque_unit": Field(str, default="Nmm", check=one_of("Nm", "Nmm", "lbf-in", "lbf-ft", "kgf-cm")),
        "counts_per_force": Field(float, default=1_000_000.0, check=positive, doc="counts per force unit"),
        "counts_per_torque": Field(float, default=1_000.0, check=positive, doc="counts per torque unit"),
        "noise_counts": Field(float, default=0.0, check=non_negative, doc="count noise std (backbone scene)"),
        "wrench": Field(list, check=_six_finite, doc="backbone scene: constant [fx, fy, fz, tx, ty, tz] in N, N·m"),
        "loss": Field(float, default=0.0, check=in_range(0, 1), doc="fault: probability a record is lost"),
        "junk_hz": Field(float, default=0.0, check=non_negative, doc="fault: junk datagrams per second"),
        "status_error": Field(float, default=0.0, check=in_range(0, 1), doc="fault: probability of a bad status"),
    }
)

FORCE_LIMIT = Section(
    {
        "enabled": Field(bool, default=False, doc="force-limit every drilling run (egg-point, egg-path, phantom)"),
        "limit_n": Field(float, check=in_range(0.001, 1000), doc="the wall, N; unset = the compensator's limit_n "
                         "(from each feedback datagram)"),
        "warn_n": Field(float, check=in_range(0.001, 1000), doc="the ramp starts here, N; unset = 0.6 limit_n, or "
                        "the compensator's warn_n"),
        "silence_s": Field(float, default=0.05, check=in_range(0.001, 10),
                           doc="no feedback for this long: the robot holds still"),
    },
    rules=(lambda sec: ("warn_n", f"must be below limit_n ({sec['limit_n']:g} N)")
           if "warn_n" in sec and "limit_n" in sec and sec["warn_n"] >= sec["limit_n"] else None,),
    doc="force-limited drilling (docs/simulator.md): the controller scales its admittance velocity along the "
        "tool axis to 0 as the tip force approaches limit_n; a scenario's `force_limit` option overrides it",
)

SECTION = Section(
    {
        "force_limit": FORCE_LIMIT,
        "seed": Field(int, default=1, doc="random seed: a seed reproduces the run"),
        "scenario": Field(str, default="idle", check=one_of(*SCENARIO_NAMES), doc="scenario at start"),
        "boxes": Section(each=BOX, doc="per sensor name: the simulated box"),
        "robot_rate_hz": Field(float, default=200.0, check=in_range(1, 2000), doc="robot controller rate"),
        "scene": Field(str, default="auto", check=one_of("auto", "rig", "constant"),
                       doc="rig physics, or the backbone's constant wrenches (auto: constant when a box has `wrench`)"),
        "profile": Field(str, default="ideal", check=one_of("ideal", "realistic"),
                         doc="ideal: the clean rig; realistic: inertia, drift, burr radius, motor vibration, "
                             "robot pose latency and jitter (docs/simulator.md); physics overrides either"),
        "physics": Section(open=True, doc="rig physics parameters (RigParams fields, docs/simulator.md)"),
        "scenarios": SCENARIO_OPTIONS,
        "truth": Field(bool, default=True, doc="publish sim/truth for every drill record"),
    }
)
