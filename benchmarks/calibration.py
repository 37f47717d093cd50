"""Calibration benchmark: per-sample evaluation cost of every stored model, numpy evaluator vs
scikit-learn predict in the same run (ratios), and fitting time on simulated trials.

    python benchmarks/calibration.py            # full: default hand-force grids (minutes on 2 cores)
    python benchmarks/calibration.py --quick    # one candidate per model

Evaluation costs are the best of several repeats (the machine is shared), per single sample, as
the compensator calls them; "batch" is the per-sample cost inside a 1000-sample call.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import timeit
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def per_call_us(fn: Any, number: int) -> float:
    fn()
    return min(timeit.repeat(fn, number=number, repeat=7)) / number * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="quick hand-force grids (fitting time not comparable)")
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = ap.parse_args(argv)
    from threadpoolctl import threadpool_limits

    from fsd_common.calibration.bernstein import BernsteinRegressor
    from fsd_common.calibration.build import ArtifactBuilder
    from fsd_common.calibration.handforce import (
        ForestLeakageRegressor,
        LinearLeakageRegressor,
        MLPLeakageRegressor,
    )
    from services.calibration.handfit import GRIDS, QUICK_GRIDS, fit_hand_force, hand_trial
    from services.calibration.simdata import model, simulate
    from services.calibration.toolweight import fit_sensor

    out: dict[str, Any] = {"fit_s": {}, "eval_us": {}}
    rig = model(1)
    sweeps = [simulate("tool-weight-sweep", rig=rig, run=r) for r in (0, 1)]
    hands = [simulate("hand-force", rig=rig, run=r) for r in (0, 1, 2)]
    with threadpool_limits(limits=1):
        t0 = time.perf_counter()
        b = ArtifactBuilder(tip_offset_m=float(rig.r_tip[2]))
        fits = {}
        for s in ("drill", "wrist"):
            f = fit_sensor([getattr(t, s) for t in sweeps])
            fits[s] = f
            b.add_tool_weight(s, physics=f.physics.to_eval(), lo=f.lo, hi=f.hi, bernstein=(f.coef, f.degree, f.axis_degrees))
        tool = b.build()
        out["fit_s"]["tool_weight (2 sweeps, 2 sensors, degrees 1-8, grouped CV)"] = time.perf_counter() - t0
        hts = [hand_trial(h.drill, h.wrist, tool) for h in hands]
        t0 = time.perf_counter()
        fit, rep = fit_hand_force(hts, drill_to_wrist=rig.Ad_wd, grids=QUICK_GRIDS if args.quick else GRIDS,
                                  progress=lambda m: print(m, file=sys.stderr))
        key = "hand_force (3 trials, 2 variants x linear/forest/mlp, " + ("quick grids)" if args.quick else "default grids)")
        out["fit_s"][key] = time.perf_counter() - t0

        # --- evaluation: the same fitted models, sklearn vs numpy ----------------------------------
        X = np.concatenate([np.column_stack([t.dw, t.roll, t.tilt]) for t in hts])
        Y = np.concatenate([t.y for t in hts])
        models = {
            "linear": LinearLeakageRegressor().fit(X, Y),
            "mlp (32, 32) tanh": MLPLeakageRegressor(hidden_layer_sizes=(32, 32)).fit(X, Y),
            "forest 100 trees, depth 12": ForestLeakageRegressor(n_estimators=100, max_depth=12).fit(X, Y),
        }
        d = fits["drill"]
        bern = BernsteinRegressor(degree=d.degree, bounds=np.vstack([d.lo, d.hi])).fit(
            np.column_stack([sweeps[0].drill.roll, sweeps[0].drill.tilt]), sweeps[0].drill.wrench)
        x1 = X[17]
        xb = X[:1000]
        rows = []
        bev = bern.to_eval()
        r0, t0_ = float(sweeps[0].drill.roll[50]), float(sweeps[0].drill.tilt[50])
        rows.append((f"bernstein degree {d.degree} (6 axes)", per_call_us(lambda: bern.predict([[r0, t0_]]), 200),
                     per_call_us(lambda: bev(r0, t0_), 5000),
                     per_call_us(lambda: bern.predict(np.column_stack([sweeps[0].drill.roll[:1000], sweeps[0].drill.tilt[:1000]])), 5) / 1000,
                     per_call_us(lambda: bev.predict(sweeps[0].drill.roll[:1000], sweeps[0].drill.tilt[:1000]), 5) / 1000))
        for name, m in models.items():
            ev = m.to_eval()
            n_sk = 20 if "forest" in name else 200
            rows.append((name, per_call_us(lambda m=m: m.predict(x1[None]), n_sk), per_call_us(lambda ev=ev: ev(x1), 500 if "forest" in name else 5000),
                         per_call_us(lambda m=m: m.predict(xb), 3) / 1000, per_call_us(lambda ev=ev: ev.predict(xb), 3) / 1000))
        # the artifact calls the compensator makes
        art_b = ArtifactBuilder.from_artifact(tool)
        art_b.set_hand_force(variant="wrist-minus-drill", orientation=True, drill_to_wrist=rig.Ad_wd,
                             model=models["mlp (32, 32) tanh"], fallback=models["linear"], domain=fit.domain)
        art = art_b.build()
        w = hts[0].dw[40] + tool.tool_weight("wrist", hts[0].roll[40], hts[0].tilt[40])[0]
        dmt, rr, tt = hts[0].y[40], float(hts[0].roll[40]), float(hts[0].tilt[40])
        art_tw = per_call_us(lambda: art.tool_weight("drill", rr, tt), 5000)
        art_hf = per_call_us(lambda: art.hand_force(w, dmt, rr, tt), 5000)
    print("\nper-sample evaluation cost (µs), best of 7 repeats")
    print(f"{'model':34s} {'sklearn 1':>10s} {'numpy 1':>9s} {'ratio':>7s} {'sklearn/1000':>13s} {'numpy/1000':>11s} {'ratio':>7s}")
    for name, sk1, np1, skb, npb in rows:
        print(f"{name:34s} {sk1:10.1f} {np1:9.2f} {sk1 / np1:6.0f}x {skb:13.3f} {npb:11.3f} {skb / npb:6.1f}x")
        out["eval_us"][name] = {"sklearn_1": sk1, "numpy_1": np1, "ratio_1": sk1 / np1, "sklearn_batch": skb,
                                "numpy_batch": npb, "ratio_batch": skb / npb}
    print(f"\nartifact.tool_weight('drill', roll, tilt) (Bernstein degree {tool.meta['tool_weight']['drill']['degree']}): {art_tw:.2f} µs")
    print(f"artifact.hand_force(wrist, drill_minus_tool, roll, tilt) (wrist baseline + features + domain + MLP): {art_hf:.2f} µs")
    print(f"tool weight + hand force per drill sample: {art_tw + art_hf:.2f} µs")
    out["eval_us"]["artifact.tool_weight"] = art_tw
    out["eval_us"]["artifact.hand_force (mlp)"] = art_hf
    print("\nfitting time (s), BLAS limited to 1 thread")
    for k, v in out["fit_s"].items():
        print(f"  {k}: {v:.1f}")
    print(f"  selected: {rep['selected']}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
