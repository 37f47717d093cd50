"""`fsd analyze TRIAL...` and `fsd demo` (`fsd calibrate registration`, which fits with analysis's
registration code, lives with the other calibrate commands: services/calibration/registration.py)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

DEFAULT_OUT = "fsd-analysis"


def register(subparsers: Any) -> None:
    a = subparsers.add_parser(
        "analyze", help="score trials against the phantom ground truth; Markdown/JSON report and figures",
        description="Tip force vs the phantom sensor over the segmented contact events of each trial "
                    "(RMSE, max error, mean force, top-100 mean at 100 Hz, distributions), per label "
                    "mean ± sd next to the paper's numbers; writes report.md, results.json and PNG "
                    "figures, and the metrics into the trial catalog.")
    a.add_argument("trials", nargs="+", metavar="TRIAL", help="trial file or catalog id")
    a.add_argument("--out", default=None, help=f"report directory (default: ./{DEFAULT_OUT})")
    a.add_argument("--calibration", default=None, metavar="ARTIFACT",
                   help="recompute the tip force from the raw streams with this artifact "
                        "(default: use the recorded tip stream)")
    a.add_argument("--registration", default=None, metavar="ARTIFACT",
                   help="compare components with this artifact's phantom->drill registration, keeping the "
                        "recorded tip stream (default: the registration of --calibration, else of the "
                        "artifact attached to each trial)")
    a.add_argument("--json", action="store_true", help="print the per-trial results as JSON on stdout")
    a.add_argument("--config", "-c", default=None, help="session YAML (for catalog ids and the catalog)")
    a.add_argument("--data-dir", default=None, help="data directory holding the catalog (instead of --config)")
    a.add_argument("--lag-correction", action="store_true",
                   help="shift the tip stream by the residual lag fitted on the trial it scores (flatters the "
                        "score; default: report the lag, do not apply it)")
    a.add_argument("--no-lag-correction", action="store_true",
                   help="the default (kept for scripts written when correction was): report the lag, do not apply it")
    a.add_argument("--no-catalog", action="store_true", help="do not write the metrics into the catalog")
    a.set_defaults(func=cmd_analyze)

    d = subparsers.add_parser(
        "demo", help="the paper's experiments end to end on the simulated rig (no hardware)",
        description="Brings up a simulated session on free ports, records a tool-weight sweep and "
                    "hand-force trials, fits and pushes the calibration, records egg-point, egg-path, "
                    "phantom and freehand trials, analyses them and prints the accuracy table next "
                    "to the paper's numbers.")
    d.add_argument("--data-dir", default="fsd-demo", help="where everything is written (default: ./fsd-demo)")
    d.add_argument("--quick", action="store_true", help="fewer and shorter trials (CI)")
    d.add_argument("--seed", type=int, default=1, help="simulator seed")
    d.add_argument("--session", default="demo", type=_session_name,
                   help="session name (default: demo): a second demo beside a running one needs its own "
                        "(and its own --data-dir); a name already up is refused before anything starts")
    d.set_defaults(func=cmd_demo)


def _session_name(text: str) -> str:
    from fsd_common.keys import check_name

    try:
        return check_name("session", text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


# --- helpers --------------------------------------------------------------------------------------


# --- fsd analyze ----------------------------------------------------------------------------------


def cmd_analyze(args: argparse.Namespace) -> int:
    from services.analysis.batch import (
        AnalysisInterrupted,
        analyze_paths,
        data_dir_of,
        load_artifact_or_none,
        resolve_paths,
        write_catalog,
    )
    from services.analysis.report import json_safe, plain_table
    from services.analysis.results import summarize_labels

    data_dir = data_dir_of(args)
    paths = resolve_paths(args.trials, data_dir)
    artifact = load_artifact_or_none(args.calibration)
    out_dir = Path(args.out or DEFAULT_OUT)
    err = sys.stderr
    try:
        results, residuals, files, skipped = analyze_paths(
            paths, artifact=artifact, out_dir=out_dir, correct_lag=bool(args.lag_correction) and not args.no_lag_correction,
            registration=load_artifact_or_none(args.registration))
    except AnalysisInterrupted as exc:  # Ctrl-C: say what is left (the catalog is not touched)
        print(f"fsd analyze: {exc.describe()}; the catalog was not updated", file=err, flush=True)
        return 130
    for s in skipped:
        print(f"fsd analyze: skipped {s}", file=err)
    if not args.no_catalog:
        n = write_catalog(results, data_dir)
        if n:
            print(f"fsd analyze: metrics of {n} trial(s) written to the catalog", file=err)
    if args.json:
        print(json.dumps(json_safe([r.to_json() for r in results]), indent=2, allow_nan=False))
    else:
        print(plain_table(summarize_labels(results)))
        for tw in residuals:
            fr, tr = tw.rms()
            print(f"tool-weight residual {tw.trial}: force {fr * 1e3:.1f} mN RMS, torque {tr * 1e3:.2f} N·mm RMS")
    print(f"fsd analyze: report {files['report']}", file=err)
    if not results and not residuals:
        print("fsd analyze: nothing could be analysed", file=err)
        return 1
    return 0


# --- fsd calibrate registration -------------------------------------------------------------------


def cmd_demo(args: argparse.Namespace) -> int:
    from services.analysis.demo import run_demo

    return run_demo(Path(args.data_dir), quick=args.quick, seed=args.seed, session=args.session)
