"""`fsd calibrate registration TRIAL... --calibration ARTIFACT`: the phantom->drill rotation fitted
from contact samples and stored in a copy of the artifact (the fitting itself is analysis's,
services/analysis/registration.py, which `fsd analyze` uses to compare components)."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from fsd_common.errors import FsdError
from services.analysis.batch import data_dir_of, load_artifact_or_none, resolve_paths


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


def cmd_registration(args: argparse.Namespace) -> int:
    import numpy as np

    from fsd_common.calibration.artifact import save_artifact
    from services.analysis.registration import (
        convention_of,
        fit_pose_aware,
        fit_registration,
        mount_from_artifact,
    )
    from services.analysis.trials import contact_pairs

    data_dir = data_dir_of(args)
    paths = resolve_paths(args.trials, data_dir)
    artifact = load_artifact_or_none(args.calibration)
    pairs = contact_pairs(paths, artifact=artifact if args.recompute else None)
    n = pairs.phantom.shape[0]
    if n < 50:
        raise FsdError(f"only {n} contact samples in {len(paths)} trial(s): need at least 50 "
                       "(record egg-point, egg-path or phantom trials with a tip stream)")
    r_mount = mount_from_artifact(artifact)
    pose_aware = r_mount is not None and pairs.has_poses
    if r_mount is not None and pose_aware:
        reg, proper = fit_pose_aware(pairs.phantom, pairs.tip, pairs.roll, pairs.tilt, r_mount, convention_of(artifact))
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
