"""False force on the approach: the largest tip sample without contact, from recorded trials.

On the realistic simulator profile (inertia, pose latency and jitter, drift, burr radius, motor
vibration, CAD error), with the default rig:

1. `fsd sim record`: 2 tool-weight sweeps, 3 hand-force trials, egg-point, egg-path, phantom;
2. `fsd calibrate tool-weight` (which estimates the robot's pose latency) and `hand-force`;
3. each drilling trial's tip force recomputed through the compensator's pipeline
   (services.analysis.trials.recompute_tip) with the fitted artifact and with the oracle (the
   simulator's true parameters), once with inertia compensation and pose latency and once without;
4. printed per trial: the largest |tip| over the approach (scenario start to first contact) and
   over every sample without contact, and the contact RMSE against the simulator's true tip force.

The oracle's row is the floor any calibration could reach with this pipeline; "without" shows what
inertia compensation and pose pairing on acquisition time remove. Issue 15's target: no approach
sample above 50 mN. Offline trials have no host load: the live demo's robot states arrive in
bursts on a loaded 2-core machine, which this does not measure (docs/compensator.md).

    python benchmarks/approach.py [--keep DIR] [--quick] [--seed 7]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import services.analysis.trials as trials_mod  # noqa: E402
from fsd_common.calibration.artifact import load_artifact  # noqa: E402
from fsd_common.cli import main as fsd  # noqa: E402
from fsd_common.config import load_config  # noqa: E402
from fsd_common.table import format_table  # noqa: E402
from fsd_common.trialfile import read_trial  # noqa: E402
from services.compensator.oracle import SimOracle  # noqa: E402
from services.simulator import build_model  # noqa: E402
from services.simulator.cad import nominal_rig, rig_yaml  # noqa: E402
from services.simulator.physics import RigParams  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
DRILLING = ("egg-point", "egg-path", "phantom")


def session(d: Path, seed: int) -> Path:
    import yaml

    base = yaml.safe_load((ROOT / "deploy" / "sessions" / "sim.yaml").read_text())
    base["data_dir"] = str(d / "data")
    base["simulator"] |= {"seed": seed, "profile": "realistic"}
    base["compensator"]["inertia"] = True
    base.pop("rig", None)
    rig = nominal_rig(RigParams.from_config({}, "realistic"), error_mm=1.5, error_deg=1.5)
    path = d / "session.yaml"
    path.write_text(yaml.safe_dump(base, sort_keys=False) + "\n" + rig_yaml(rig))
    return path


def record_and_fit(d: Path, cfg: Path, quick: bool) -> tuple[dict[str, Path], Path]:
    files: dict[str, Path] = {}
    sink = io.StringIO()
    plan = [("tool-weight-sweep", "tw", 2), ("hand-force", "hf", 3), *((s, s, 1) for s in DRILLING)]
    tw: list[str] = []
    hf: list[str] = []
    for scenario, key, n in plan:
        for k in range(n):
            p = d / f"{key}-{k + 1}.mcap"
            with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
                if fsd(["--log-level", "WARNING", "sim", "record", scenario, "-o", str(p), "--seed", str(k + 1),
                        "-c", str(cfg)]) != 0:
                    raise RuntimeError(f"sim record {scenario}: {sink.getvalue()[-400:]}")
            {"tw": tw, "hf": hf}.get(key, []).append(str(p))
            files[key] = p
        print(f"  recorded {scenario} x{n}", file=sys.stderr)
    art_tw, art_hf = d / "tw.fsdcal", d / "hf.fsdcal"
    with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
        ok = fsd(["calibrate", "tool-weight", *tw, "-o", str(art_tw), "-q", "--no-figures"]) == 0
        ok = ok and fsd(["calibrate", "hand-force", *hf, "--tool-weight", str(art_tw), "-o", str(art_hf), "-q",
                         "--no-figures", "--jobs", "2", *(["--quick"] if quick else [])]) == 0
    if not ok:
        raise RuntimeError(f"calibration failed: {sink.getvalue()[-600:]}")
    return files, art_hf


def score(path: Path, artifact: Any, label: str) -> dict[str, float]:
    t = read_trial(path)
    truth = t.arrays("/sim/truth", times=False)
    drill = t.arrays("/drill/measured_cf", times=False)
    at = {r: i for i, r in enumerate(truth["rdt_seq"].tolist())}
    rdt = dict(zip(drill["seq"].tolist(), drill["rdt_seq"].tolist(), strict=True))
    tip = trials_mod.recompute_tip(t, artifact)
    J = np.array([j for j, q in enumerate(tip.seq.tolist()) if rdt.get(q, -1) in at])
    ix = np.array([at[rdt[int(tip.seq[j])]] for j in J])
    force = np.asarray(tip.force)[J]
    contact = truth["contact"][ix].astype(bool)
    inside = truth["scenario"][ix] == label
    start, first = int(np.argmax(inside)), int(np.argmax(contact & inside))
    mag = np.linalg.norm(force, axis=1)
    err = np.linalg.norm(force - np.asarray(truth["tip_force"])[ix], axis=1)
    return {"approach": float(mag[start:first].max()), "free": float(mag[~contact].max()),
            "rmse": float(np.sqrt(np.mean(err[contact] ** 2)))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--keep", default=None, help="keep trials and artifacts in this directory")
    ap.add_argument("--quick", action="store_true", help="one candidate per hand-force model")
    ap.add_argument("--seed", type=int, default=7, help="simulator seed of the rig's noise")
    args = ap.parse_args()
    with contextlib.ExitStack() as stack:
        d = Path(args.keep) if args.keep else Path(stack.enter_context(tempfile.TemporaryDirectory()))
        d.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        cfg = session(d, args.seed)
        files, hf = record_and_fit(d, cfg, args.quick)
        art = load_artifact(hf.read_bytes())
        oracle = SimOracle(build_model(load_config(cfg)))
        print(f"fitted pose latency {art.pose_latency_s * 1e3:.1f} ms (true mean {oracle.pose_latency_s * 1e3:.1f} ms)")
        rows = []
        real = trials_mod._compensator_section
        for mode, section in (("inertia + latency", {"inertia": True}),
                              ("without", {"inertia": False, "pose_latency_s": 0.0})):
            trials_mod._compensator_section = lambda trial, s=section: dict(s)  # the same trials, another setting
            try:
                for label in DRILLING:
                    f, o = score(files[label], art, label), score(files[label], oracle, label)
                    rows.append([label, mode, f"{f['approach'] * 1e3:.0f}", f"{o['approach'] * 1e3:.0f}",
                                 f"{f['free'] * 1e3:.0f}", f"{o['free'] * 1e3:.0f}",
                                 f"{f['rmse'] * 1e3:.1f}", f"{o['rmse'] * 1e3:.1f}"])
            finally:
                trials_mod._compensator_section = real
        print(format_table(["trial", "compensation", "approach max fitted mN", "oracle", "no-contact max fitted",
                            "oracle", "contact RMSE fitted", "oracle"], rows))
        print(f"({time.perf_counter() - t0:.0f} s; target: approach max <= 50 mN)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
