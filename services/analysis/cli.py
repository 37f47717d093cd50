"""`fsd analyze TRIAL...`, `fsd demo`, and `fsd calibrate registration` (added to the calibrate group
by `add_registration_parser`, which services/calibration/cli.py calls)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from fsd_common.errors import FsdError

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
    d.set_defaults(func=cmd_demo)


def add_registration_parser(calibrate_subparsers: Any) -> argparse.ArgumentParser:
    """`fsd calibrate registration TRIAL... --calibration ARTIFACT [-o ARTIFACT]`."""
    r = calibrate_subparsers.add_parser(
        "registration", help="fit the phantom->drill rotation from contact samples into an artifact",
        description="Fits the rotation from the phantom sensor's frame to the drill sensor's frame "
                    "(Kabsch/SVD over the contact samples of the trials, with the action-reaction "
                    "sign) and stores it in a copy of the artifact (new id). With a registration, "
                    "`fsd analyze` compares force components instead of magnitudes.")
    r.add_argument("trials", nargs="+", metavar="TRIAL", help="contact trials (egg-point, egg-path, phantom)")
    r.add_argument("--calibration", required=True, metavar="ARTIFACT", help="the artifact to add it to")
    r.add_argument("-o", "--output", default=None, metavar="ARTIFACT",
                   help="where to write the new artifact (default: replace --calibration atomically)")
    r.add_argument("--recompute", action="store_true",
                   help="recompute the tip force with the artifact instead of using the recorded tip stream")
    r.add_argument("--config", "-c", default=None, help="session YAML (for catalog ids)")
    r.add_argument("--data-dir", default=None, help="data directory holding the catalog")
    r.add_argument("--json", action="store_true", help="print the fit as JSON")
    r.set_defaults(func=cmd_registration)
    return r


# --- helpers --------------------------------------------------------------------------------------


def _data_dir(args: argparse.Namespace) -> Path | None:
    if getattr(args, "data_dir", None):
        return Path(args.data_dir)
    if getattr(args, "config", None):
        from fsd_common.config import load_config

        return Path(load_config(args.config).data_dir)
    return None


def resolve_paths(refs: list[str], data_dir: Path | None) -> list[Path]:
    from fsd_common.trialfile import resolve_trial

    return [resolve_trial(ref, data_dir) for ref in refs]


def _load_artifact(path: str | None) -> Any:
    if path is None:
        return None
    from fsd_common.calibration.artifact import load_artifact

    return load_artifact(path)


# --- fsd analyze ----------------------------------------------------------------------------------


def cmd_analyze(args: argparse.Namespace) -> int:
    from services.analysis.batch import analyze_paths, write_catalog
    from services.analysis.report import json_safe, plain_table
    from services.analysis.results import summarize_labels

    data_dir = _data_dir(args)
    paths = resolve_paths(args.trials, data_dir)
    artifact = _load_artifact(args.calibration)
    out_dir = Path(args.out or DEFAULT_OUT)
    err = sys.stderr
    results, residuals, files, skipped = analyze_paths(paths, artifact=artifact, out_dir=out_dir,
                                                       correct_lag=bool(args.lag_correction) and not args.no_lag_correction,
                                                       registration=_load_artifact(args.registration))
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


def cmd_registration(args: argparse.Namespace) -> int:
    import numpy as np

    from fsd_common.calibration.artifact import save_artifact
    from services.analysis.registration import fit_pose_aware, fit_registration, mount_from_artifact
    from services.analysis.trials import contact_pairs

    data_dir = _data_dir(args)
    paths = resolve_paths(args.trials, data_dir)
    artifact = _load_artifact(args.calibration)
    pairs = contact_pairs(paths, artifact=artifact if args.recompute else None)
    n = pairs.phantom.shape[0]
    if n < 50:
        raise FsdError(f"only {n} contact samples in {len(paths)} trial(s): need at least 50 "
                       "(record egg-point, egg-path or phantom trials with a tip stream)")
    r_mount = mount_from_artifact(artifact)
    pose_aware = r_mount is not None and pairs.has_poses
    if pose_aware:
        reg, proper = fit_pose_aware(pairs.phantom, pairs.tip, pairs.roll, pairs.tilt, r_mount)
        how = "pose-aware: phantom->world fitted with the drill mount of the artifact's physics model"
    else:
        reg = fit_registration(pairs.phantom, pairs.tip)
        proper = reg.sign * reg.matrix  # the artifact stores a proper rotation; the sign goes in its report
        how = ("constant (no physics tool-weight model or no robot poses): valid at the pose of these "
               "trials only")
    report = {"registration": {**reg.to_dict(), "matrix": proper.tolist(), "trials": pairs.trials,
                               "pose_aware": pose_aware, "frame": "phantom -> drill at the home pose"
                               if pose_aware else "phantom -> drill"}}
    new = artifact.replace(registration=np.asarray(proper), reports=report)
    out = save_artifact(new, args.output or args.calibration)
    if args.json:
        print(json.dumps({"artifact": str(out), "id": new.id, **report["registration"]}, indent=2))
    else:
        print(f"registration from {reg.samples} contact samples of {len(pairs.trials)} trial(s), {how}: "
              f"sign {reg.sign:+d}, residual {reg.rms_residual_n * 1e3:.1f} mN RMS")
        for row in proper:
            print("  [" + ", ".join(f"{x:+.5f}" for x in row) + "]")
        print(f"wrote {out} (id {new.id}, derived from {artifact.id})")
    if reg.condition < 0.05:
        print(f"fsd calibrate registration: warning: poorly conditioned (σ2/σ1 = {reg.condition:.3f}): the "
              "contact forces point mostly one way, so the rotation about that axis is barely determined; "
              "add trials with lateral forces (egg-path)", file=sys.stderr)
    return 0


# --- fsd demo -------------------------------------------------------------------------------------


def cmd_demo(args: argparse.Namespace) -> int:
    from services.analysis.demo import run_demo

    return run_demo(Path(args.data_dir), quick=args.quick, seed=args.seed)
