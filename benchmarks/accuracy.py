"""A zoo of rigs: does the fitted pipeline hold up on rigs it has never seen?

For each of N rigs drawn from a seed (`draw_rig`; `--zoo narrow` is issue 15's: mass and centre of
mass of the drill, cable mass and tension, leakage gains with cross terms and nonlinearity, sensor
noise, CAD error of the session's `rig:` section, the roll/tilt convention; `--zoo wide`, the
default, issue 28's: also the mounts (a wrist sensor upside down, any drill sensor turn), tip
offset, a rim or spherical burr, backlash, the cable's position-dependent pull, the robot's
admittance and tremor, pose latency and link stalls, and sensor and robot rates of 100-1000 Hz),
on the realistic simulator profile:

1. record calibration and drilling trials with `fsd sim record` (2 tool-weight sweeps, 3 hand-force
   trials, egg-point, egg-path and phantom), the session carrying only the nominal CAD geometry;
2. `fsd calibrate tool-weight` and `fsd calibrate hand-force` with their full search (no --quick);
3. score the drilling trials with the fitted artifact and with the oracle (the simulator's true
   parameters: services.compensator.oracle.SimOracle):
   - static: through `fsd analyze`'s own code (every robot state known, against the phantom sensor),
     over the contact samples and over the whole trial;
   - causal: as the live compensator computes it with `pose_wait_s: 0` (benchmarks/causal_replay.py:
     only the robot and wrist samples that had arrived), against the simulator's true tip force:
     contact RMSE and the largest |tip| where there is no contact.

It prints per trial fitted and oracle figures and their ratio, then the median and worst ratio of
each. Targets (issue 28): median <= 1.3x, worst <= 1.6x against the causal oracle; free force <= 1.2x.

    python benchmarks/accuracy.py [--rigs 20] [--seed 1] [--zoo wide|narrow] [--quick] [--keep DIR]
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

from benchmarks.causal_replay import replay as causal_tips  # noqa: E402
from benchmarks.causal_replay import score as causal_score  # noqa: E402
from fsd_common.calibration.artifact import load_artifact  # noqa: E402
from fsd_common.cli import main as fsd  # noqa: E402
from fsd_common.config import load_config  # noqa: E402
from fsd_common.trialfile import read_trial  # noqa: E402
from services.analysis.trials import analyze_trial  # noqa: E402
from services.compensator.oracle import SimOracle  # noqa: E402
from services.simulator import build_model  # noqa: E402
from services.simulator.cad import nominal_rig, rig_yaml  # noqa: E402
from services.simulator.physics import RigParams, _default_leak_linear, _default_leak_quadratic  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
DRILLING = ("egg-point", "egg-path", "phantom")


def draw_rig(rng: np.random.Generator, zoo: str = "wide") -> tuple[dict[str, Any], dict[str, Any]]:
    """simulator.physics overrides of one rig, and the lab's view of it (CAD error, sensor and robot
    rates). `narrow`: the project's own model with other numbers (issue 15's zoo). `wide` (issue 28):
    also what that model leaves out or never varied: a wrist sensor mounted upside down and any
    drill sensor turn about the tool axis, backlash (a play operator: the hysteresis with a narrow
    span), a cable pull that grows with the robot's position, a spherical burr, the robot's admittance
    and hand tremor, pose latency and a robot link that stalls, and rates of 100-1000 Hz."""
    leak = np.asarray(_default_leak_linear()) * rng.uniform(0.5, 1.6, (6, 6))
    leak += np.where(np.eye(6) > 0, 0.0, rng.normal(0.0, 0.004, (6, 6)))  # more cross terms
    physics: dict[str, Any] = {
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
    lab: dict[str, Any] = {"error_mm": round(float(rng.uniform(0.5, 3.0)), 2),
                           "error_deg": round(float(rng.uniform(0.5, 3.0)), 2)}
    if zoo == "narrow":
        return physics, lab
    sphere = bool(rng.random() < 0.5)
    physics |= {
        # the dovetail's angle and the sensor's turn about the tool axis: anything a holder allows
        "drill_mount_rpy_deg": [round(float(rng.uniform(120, 170)), 2), round(float(rng.uniform(-15, 15)), 2),
                                round(float(rng.uniform(-180, 180)), 2)],
        "drill_position": [round(float(v), 4) for v in rng.normal([0.0, 0.035, -0.06], [0.01, 0.01, 0.01])],
        # the wrist sensor upside down (half the rigs) and turned
        "wrist_mount_rpy_deg": [180.0 if rng.random() < 0.5 else 0.0, 0.0, round(float(rng.uniform(-180, 180)), 2)],
        "tip_offset": round(float(rng.uniform(0.10, 0.15)), 4),
        "burr_radius": round(float(rng.uniform(0.001, 0.003)), 4),
        "burr_contact": "sphere" if sphere else "rim",
        # backlash: loops up to twice the default's, saturating within 0.02-0.15 rad
        "hysteresis_force": round(float(rng.uniform(0.005, 0.03)), 4),
        "hysteresis_holder": round(float(rng.uniform(0.003, 0.02)), 4),
        "hysteresis_span": round(float(rng.uniform(0.02, 0.15)), 3),
        "cable_position_gain": round(float(rng.uniform(0.1, 0.5)), 3),
        "cable_anchor": [round(float(v), 3) for v in rng.normal([-0.30, 0.40, 0.25], 0.1)],
        "admittance_filter_s": round(float(rng.uniform(0.01, 0.06)), 3),
        "admittance_delay_s": round(float(rng.uniform(0.001, 0.006)), 4),
        "tremor": round(float(rng.uniform(0.03, 0.10)), 3),
        "pose_latency_s": round(float(rng.uniform(0.004, 0.012)), 4),
        "pose_jitter_s": round(float(rng.uniform(0.001, 0.005)), 4),
    }
    if rng.random() < 0.5:  # a link that stalls 60-120 ms every few seconds (a rosbridge robot)
        physics |= {"pose_stall_every_s": round(float(rng.uniform(2.0, 6.0)), 2),
                    "pose_stall_s": round(float(rng.uniform(0.06, 0.12)), 3)}
    lab |= {"rates": {"drill": int(rng.choice([100, 250, 500, 1000])), "wrist": int(rng.choice([200, 500, 1000])),
                      "phantom": int(rng.choice([100, 250, 500]))},
            "robot_rate_hz": int(rng.choice([100, 200, 250, 500]))}
    return physics, lab


def session(dirpath: Path, physics: dict[str, Any], lab: dict[str, Any], seed: int) -> Path:
    """A session file for the rig: simulated, realistic profile, and the lab's nominal CAD view."""
    import yaml

    base = yaml.safe_load((ROOT / "deploy" / "sessions" / "sim.yaml").read_text())
    base["data_dir"] = str(dirpath / "data")
    base["simulator"] |= {"seed": seed, "profile": "realistic", "physics": physics}
    for name, hz in lab.get("rates", {}).items():
        base["sensors"][name]["rate_hz"] = hz
    if "robot_rate_hz" in lab:
        base["simulator"]["robot_rate_hz"] = base["robot"]["rate_hz"] = lab["robot_rate_hz"]
    base.pop("rig", None)
    params = RigParams.from_config(physics, "realistic")
    rig = nominal_rig(params, error_mm=float(lab["error_mm"]), error_deg=float(lab["error_deg"]))
    path = dirpath / "session.yaml"
    path.write_text(yaml.safe_dump(base, sort_keys=False) + "\n" + rig_yaml(rig))
    return path


def run_rig(i: int, seed: int, work: Path, quick: bool, zoo: str = "wide") -> dict[str, Any]:
    rng = np.random.default_rng([seed, i])
    physics, lab = draw_rig(rng, zoo)
    d = work / f"rig{i:02d}"
    d.mkdir(parents=True, exist_ok=True)
    cfg_path = session(d, physics, lab, seed * 100 + i)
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
        # the live path's view: each drill sample with only the robot and wrist samples that had
        # arrived (benchmarks/causal_replay.py), against the simulator's truth, fitted and oracle alike
        trial = read_trial(p)
        with contextlib.redirect_stderr(sink):
            cf = causal_score(trial, causal_tips(trial, art, "causal"), s)
            co = causal_score(trial, causal_tips(trial, oracle, "causal"), s)
        scores[s] |= {"causal_contact_fitted": cf[2], "causal_contact_oracle": co[2],
                      "free_max_fitted": cf[0], "free_max_oracle": co[0]}
    return {"rig": i, "physics": physics, "lab": lab, "scores": scores, "record_s": t_rec, "calibrate_s": t_cal,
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


KINDS = (("contact", "static contact"), ("whole", "static whole"), ("causal_contact", "causal contact"),
         ("free_max", "causal free max"))


def describe(r: dict[str, Any]) -> str:
    ph, lab = r["physics"], r["lab"]
    parts = [ph["roll_tilt_convention"], f"{ph['drill_mass'] * 1e3:.0f} g",
             f"CAD {lab['error_mm']:.1f} mm/{lab['error_deg']:.1f}°"]
    if "rates" in lab:
        rt = lab["rates"]
        parts += [f"{rt['drill']}/{rt['wrist']}/{rt['phantom']} Hz, robot {lab['robot_rate_hz']} Hz",
                  f"{ph['burr_contact']} burr {ph['burr_radius'] * 1e3:.1f} mm",
                  f"wrist {'upside down' if ph['wrist_mount_rpy_deg'][0] else 'upright'}",
                  f"backlash span {ph['hysteresis_span'] * 1e3:.0f} mrad",
                  f"pose {ph['pose_latency_s'] * 1e3:.0f}+{ph['pose_jitter_s'] * 1e3:.0f} ms"
                  + (f", stalls {ph['pose_stall_s'] * 1e3:.0f} ms every {ph['pose_stall_every_s']:.1f} s"
                     if "pose_stall_s" in ph else "")]
    return ", ".join(parts)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rigs", type=int, default=20, help="how many rigs to draw")
    ap.add_argument("--seed", type=int, default=1, help="seed of the draws (the same seed, the same rigs)")
    ap.add_argument("--zoo", choices=("wide", "narrow"), default="wide",
                    help="wide: also the load paths, mounts, rates and links the model leaves out (default); "
                         "narrow: issue 15's zoo, the model's own parameters")
    ap.add_argument("--quick", action="store_true", help="one candidate per hand-force model (a smoke run)")
    ap.add_argument("--keep", default=None, help="keep trials and artifacts in this directory")
    args = ap.parse_args()
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="fsd-zoo-"))
    print(f"rig zoo ({args.zoo}): {args.rigs} rigs, seed {args.seed}, realistic profile, "
          f"{'quick' if args.quick else 'full'} hand-force search; work in {work}", file=sys.stderr)
    ratios: dict[str, list[float]] = {k: [] for k, _ in KINDS}
    print("fitted / oracle, mN (ratio): static = every robot state known (fsd analyze); causal = the live "
          "path's arrival order (pose_wait_s 0); free max = the largest |tip| where the truth has no contact")
    print(f"{'rig':>3} {'trial':10s} " + " ".join(f"{name:>21s}" for _, name in KINDS))
    for i in range(args.rigs):
        t0 = time.perf_counter()
        r = run_rig(i, args.seed, work, args.quick, args.zoo)
        print(f"{i:>3} {describe(r)}" + ("" if r["tool_weight_plausible"] else " (tool-weight fit flagged implausible)"))
        for s in DRILLING:
            sc, cells = r["scores"][s], []
            for kind, _ in KINDS:
                f, o = sc[f"{kind}_fitted"], sc[f"{kind}_oracle"]
                ratio = f / o if f and o else math.nan
                ratios[kind].append(ratio)
                cells.append(f"{f * 1e3:7.1f}/{o * 1e3:6.1f} ({ratio:4.2f})")
            print(f"{'':>3} {s:10s} " + " ".join(f"{c:>21s}" for c in cells), flush=True)
        print(f"     rig {i}: recorded in {r['record_s']:.0f} s, calibrated in {r['calibrate_s']:.0f} s, "
              f"total {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    for kind, name in KINDS:
        ok = [x for x in ratios[kind] if math.isfinite(x)]
        if ok:
            print(f"{name}: fitted/oracle median {statistics.median(ok):.2f}x, worst {max(ok):.2f}x over {len(ok)} "
                  "trials (targets: median <= 1.3x, worst <= 1.6x against the causal oracle; free max <= 1.2x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
