"""A zoo of rigs: does the fitted pipeline hold up on rigs it has never seen?

For each of N rigs drawn from a seed over plausible ranges (mass and centre of mass of the drill,
cable mass and tension, leakage gains with cross terms and nonlinearity, sensor noise, CAD error of
the session's `rig:` section, the robot's roll/tilt convention), on the realistic simulator profile:

1. record calibration and drilling trials with `fsd sim record` (2 tool-weight sweeps, 3 hand-force
   trials, egg-point, egg-path and phantom), the session carrying only the nominal CAD geometry;
2. `fsd calibrate tool-weight` and `fsd calibrate hand-force` with their full search (no --quick);
3. score the drilling trials through `fsd analyze`'s own code with the fitted artifact and with the
   oracle (the simulator's true parameters: services.compensator.oracle.SimOracle), over the
   contact samples and over the whole trial.

It prints per rig fitted and oracle RMSE and their ratio, then the median and worst ratio. Target
(issue 15): median ≤ 1.3×, worst ≤ 2× over 20 rigs, whole trials included.

    python benchmarks/accuracy.py [--rigs 20] [--seed 1] [--quick] [--keep DIR]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from fsd_common.calibration.artifact import load_artifact  # noqa: E402
from fsd_common.cli import main as fsd  # noqa: E402
from fsd_common.config import load_config  # noqa: E402
from services.analysis.trials import analyze_trial  # noqa: E402
from services.compensator.oracle import SimOracle  # noqa: E402
from services.simulator import build_model  # noqa: E402
from services.simulator.cad import nominal_rig, rig_yaml  # noqa: E402
from services.simulator.physics import RigParams, _default_leak_linear, _default_leak_quadratic  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
DRILLING = ("egg-point", "egg-path", "phantom")


def draw_rig(rng: np.random.Generator) -> tuple[dict[str, Any], dict[str, float | str]]:
    """simulator.physics overrides of one plausible rig, and the CAD error / convention it has."""
    leak = np.asarray(_default_leak_linear()) * rng.uniform(0.5, 1.6, (6, 6))
    leak += np.where(np.eye(6) > 0, 0.0, rng.normal(0.0, 0.004, (6, 6)))  # more cross terms
    physics = {
        "drill_mass": round(float(rng.uniform(0.20, 0.42)), 4),
        "drill_com": [round(float(v), 4) for v in rng.normal([0.003, -0.002, 0.031], [0.004, 0.004, 0.008])],
        "cable_mass": round(float(rng.uniform(0.03, 0.09)), 4),
        "cable_tension": round(float(rng.uniform(0.05, 0.2)), 4),
        "leak_linear": [[round(float(x), 5) for x in row] for row in leak],
        "leak_quadratic": [round(float(x), 5) for x in np.asarray(_default_leak_quadratic()) * rng.uniform(0.5, 2.0, 6)],
        "roll_tilt_convention": str(rng.choice(["roll-tilt", "tilt-roll"])),
        "drill": {"noise_force": round(float(rng.uniform(0.003, 0.008)), 4),
                  "noise_torque": round(float(rng.uniform(0.05e-3, 0.12e-3)), 7)},
    }
    cad = {"error_mm": round(float(rng.uniform(0.5, 3.0)), 2), "error_deg": round(float(rng.uniform(0.5, 3.0)), 2)}
    return physics, cad


def session(dirpath: Path, physics: dict[str, Any], cad: dict[str, float | str], seed: int) -> Path:
    """A session file for the rig: simulated, realistic profile, and the lab's nominal CAD view."""
    import yaml

    base = yaml.safe_load((ROOT / "deploy" / "sessions" / "sim.yaml").read_text())
    base["data_dir"] = str(dirpath / "data")
    base["simulator"] |= {"seed": seed, "profile": "realistic", "physics": physics}
    base.pop("rig", None)
    params = RigParams.from_config(physics, "realistic")
    rig = nominal_rig(params, error_mm=float(cad["error_mm"]), error_deg=float(cad["error_deg"]))
    path = dirpath / "session.yaml"
    path.write_text(yaml.safe_dump(base, sort_keys=False) + "\n" + rig_yaml(rig))
    return path


def run_rig(i: int, seed: int, work: Path, quick: bool) -> dict[str, Any]:
    rng = np.random.default_rng([seed, i])
    physics, cad = draw_rig(rng)
    d = work / f"rig{i:02d}"
    d.mkdir(parents=True, exist_ok=True)
    cfg_path = session(d, physics, cad, seed * 100 + i)
    plan = [("tool-weight-sweep", "tw", 2, []), ("hand-force", "hf", 3, []),
            *((s, s, 1, []) for s in DRILLING)]
    files: dict[str, list[Path]] = {}
    t0 = time.perf_counter()
    sink = io.StringIO()
    for scenario, key, n, sets in plan:
        for k in range(n):
            p = d / f"{key}-{k + 1}.mcap"
            args = ["--log-level", "WARNING", "sim", "record", scenario, "-o", str(p), "--seed", str(100 * i + k + 1),
                    "-c", str(cfg_path)]
            for x in sets:
                args += ["--set", x]
            with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
                if fsd(args) != 0:
                    raise RuntimeError(f"rig {i}: sim record {scenario} failed: {sink.getvalue()[-400:]}")
            files.setdefault(key, []).append(p)
    t_rec = time.perf_counter() - t0
    tw, hf = d / "tw.fsdcal", d / "hf.fsdcal"
    with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
        ok = fsd(["calibrate", "tool-weight", *map(str, files["tw"]), "-o", str(tw), "-q", "--no-figures"]) == 0
        ok = ok and fsd(["calibrate", "hand-force", *map(str, files["hf"]), "--tool-weight", str(tw), "-o", str(hf),
                         "-q", "--no-figures", "--jobs", "2", *(["--quick"] if quick else [])]) == 0
    if not ok:
        raise RuntimeError(f"rig {i}: calibration failed: {sink.getvalue()[-600:]}")
    t_cal = time.perf_counter() - t0 - t_rec
    art = load_artifact(hf)
    oracle = SimOracle(build_model(load_config(cfg_path)))
    scores: dict[str, dict[str, float]] = {}
    for s in DRILLING:
        p = files[s][0]
        f, o = analyze_trial(p, artifact=art), analyze_trial(p, artifact=oracle)
        scores[s] = {"contact_fitted": f.rmse, "contact_oracle": o.rmse,
                     "whole_fitted": whole_trial_rmse(f), "whole_oracle": whole_trial_rmse(o)}
    return {"rig": i, "physics": physics, "cad": cad, "scores": scores, "record_s": t_rec, "calibrate_s": t_cal,
            "tool_weight_plausible": all(art.reports["tool_weight"][s]["plausibility"]["plausible"]
                                         for s in ("drill", "wrist"))}


def whole_trial_rmse(res: Any) -> float:
    """RMSE of |tip| against the zeroed phantom |F| over every tip sample of the trial (contact or
    not: the approach counts), on the analysis's aligned timeline."""
    s = res.series
    if s is None or s.tip is None:
        return math.nan
    n = min(len(s.tip), len(s.truth))
    e = np.asarray(s.tip[:n]) - np.asarray(s.truth[:n])
    return float(np.sqrt(np.mean(e**2)))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rigs", type=int, default=20, help="how many rigs to draw")
    ap.add_argument("--seed", type=int, default=1, help="seed of the draws (the same seed, the same rigs)")
    ap.add_argument("--quick", action="store_true", help="one candidate per hand-force model (a smoke run)")
    ap.add_argument("--keep", default=None, help="keep trials and artifacts in this directory")
    args = ap.parse_args()
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="fsd-zoo-"))
    print(f"rig zoo: {args.rigs} rigs, seed {args.seed}, realistic profile, "
          f"{'quick' if args.quick else 'full'} hand-force search; work in {work}", file=sys.stderr)
    ratios_contact: list[float] = []
    ratios_whole: list[float] = []
    head = (f"{'rig':>3}  {'conv':9s} {'mass g':>6} {'CAD':>10}  " + "  ".join(
        f"{s + ' contact':>20} {s + ' whole':>20}" for s in DRILLING))
    print("RMSE fitted / oracle, mN (ratio)")
    print(head)
    for i in range(args.rigs):
        t0 = time.perf_counter()
        r = run_rig(i, args.seed, work, args.quick)
        cells = []
        for s in DRILLING:
            sc = r["scores"][s]
            for kind in ("contact", "whole"):
                f, o = sc[f"{kind}_fitted"], sc[f"{kind}_oracle"]
                ratio = f / o if f and o else math.nan
                (ratios_contact if kind == "contact" else ratios_whole).append(ratio)
                cells.append(f"{f * 1e3:6.1f}/{o * 1e3:5.1f} ({ratio:4.2f})")
        ph = r["physics"]
        print(f"{i:>3}  {ph['roll_tilt_convention']:9s} {ph['drill_mass'] * 1e3:6.0f} "
              f"{r['cad']['error_mm']:4.1f}mm/{r['cad']['error_deg']:3.1f}°  " + "  ".join(f"{c:>20}" for c in cells)
              + ("" if r["tool_weight_plausible"] else "  (tool-weight fit flagged implausible)"), flush=True)
        print(f"     rig {i}: recorded in {r['record_s']:.0f} s, calibrated in {r['calibrate_s']:.0f} s, "
              f"total {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    for name, rs in (("contact samples", ratios_contact), ("whole trials", ratios_whole)):
        ok = [x for x in rs if math.isfinite(x)]
        if ok:
            print(f"{name}: fitted/oracle median {statistics.median(ok):.2f}x, worst {max(ok):.2f}x "
                  f"over {len(ok)} trials (target: median <= 1.3x, worst <= 2x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
