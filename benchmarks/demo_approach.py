"""The approach of a demo's drilling trials, live against offline: is the false force on the way to
the first contact made by the live path, or by the calibration?

For the egg-point, egg-path and phantom trials `fsd demo` recorded under DIR: the largest live tip
force (the recorded /tip/measured_cf) from the scenario's start to its first contact (by the
simulator's truth), the same recomputed offline from the raw streams with the demo's artifact
(`fsd analyze`'s code), and the share of those samples the compensator flagged outside the
hand-force model's domain, with the largest force inside and outside it, and the same largest
force recomputed with the oracle (the simulator's true parameters: what no calibration can beat,
the floor set by noise, hysteresis, vibration and the pose's latency).

    fsd demo --quick && python benchmarks/demo_approach.py fsd-demo
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from fsd_common.calibration.artifact import load_artifact  # noqa: E402
from fsd_common.config import load_config  # noqa: E402
from fsd_common.trialfile import read_trial  # noqa: E402
from services.analysis.trials import recompute_tip  # noqa: E402
from services.compensator.oracle import SimOracle  # noqa: E402
from services.simulator import build_model  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", type=Path, help="the demo's data directory (fsd-demo)")
    data = ap.parse_args().data
    art = load_artifact(data / "demo" / "calibration" / "demo-hand-force.fsdcal")
    oracle = SimOracle(build_model(load_config(data / "demo-session.yaml")))
    print(f"{'trial':10s} {'samples':>7s} {'live max mN':>11s} {'offline max mN':>14s} {'outside domain':>14s} "
          f"{'max inside mN':>13s} {'max outside mN':>14s} {'oracle max mN':>13s}")
    for label in ("egg-point", "egg-path", "phantom"):
        t = read_trial(sorted((data / "demo").glob(f"*/{label}-001.mcap"))[0])
        tip, truth, drill = (t.arrays(x, times=False) for x in ("/tip/measured_cf", "/sim/truth", "/drill/measured_cf"))
        offline = recompute_tip(t, art)
        off = dict(zip(offline.seq.tolist(), np.linalg.norm(offline.force, axis=1).tolist(), strict=True))
        exact = recompute_tip(t, oracle)
        orc = dict(zip(exact.seq.tolist(), np.linalg.norm(exact.force, axis=1).tolist(), strict=True))
        rdt = dict(zip(drill["seq"].tolist(), drill["rdt_seq"].tolist(), strict=True))
        at = {q: i for i, q in enumerate(truth["rdt_seq"].tolist())}
        final = str(tip["calibration"][-1])  # the pushed artifact's samples only
        rows = [(j, at[rdt[s]], s) for j, s in enumerate(tip["seq"].tolist())
                if str(tip["calibration"][j]) == final and rdt.get(s, -1) in at and s in off and s in orc]
        live = np.array([float(tip["magnitude"][j]) for j, _, _ in rows])
        offl = np.array([off[s] for _, _, s in rows])
        exa = np.array([orc[s] for _, _, s in rows])
        contact = np.array([bool(truth["contact"][i]) for _, i, _ in rows])
        inside = np.array([str(truth["scenario"][i]) == label for _, i, _ in rows])
        outside = np.array(["hand-outside-domain" in list(tip["flags"][j]) for j, _, _ in rows])
        start, first = int(np.argmax(inside)), int(np.argmax(inside & contact))
        a = slice(start, first)
        o, m = outside[a], live[a]
        print(f"{label:10s} {first - start:7d} {m.max() * 1e3:11.0f} {offl[a].max() * 1e3:14.0f} {o.mean():14.0%} "
              f"{(m[~o].max() * 1e3 if (~o).any() else 0):13.0f} {(m[o].max() * 1e3 if o.any() else 0):14.0f} "
              f"{exa[a].max() * 1e3:13.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
