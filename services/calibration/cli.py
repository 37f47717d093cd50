"""`fsd calibrate tool-weight | hand-force | show` (and `push`, `registration` from their packages).

    fsd calibrate tool-weight TRIAL... -o ARTIFACT
    fsd calibrate hand-force TRIAL... --tool-weight ARTIFACT -o ARTIFACT
    fsd calibrate show ARTIFACT

TRIAL is a trial file or a catalog id (with --config or --data-dir). Without -o the artifact goes
to `<data_dir>/<session>/calibration/<kind>-<UTC time>.fsdcal`. Next to the artifact go a Markdown
report and PNG figures (`<stem>.md`, `<stem>.tool-weight.png`, `<stem>.hand-force.png`).
Exit status: 0 ok, 1 a refused input or a bad artifact (with the reason), 2 bad arguments.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import time
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from fsd_common.cli import number_in
from fsd_common.errors import CalibrationError, ConfigError
from fsd_common.rig import BURR_RADIUS_MAX_M, CONVENTIONS, DEFAULT_CONVENTION, check_burr_radius

# fsd_common.calibration.handforce.MODELS, without importing scikit-learn to parse a command line
# (tests/test_calib_handforce.py keeps them equal)
HAND_MODELS = ("linear", "stiffening", "forest", "mlp")


def register(subparsers: Any) -> None:
    cal = subparsers.choices.get("calibrate")
    if cal is None:
        cal = subparsers.add_parser("calibrate", help="tool-weight and hand-force calibration artifacts",
                                    description="Fit, inspect and push calibration artifacts (docs/calibration.md).")
        calsub = cal.add_subparsers(dest="calibrate_command", required=True, metavar="COMMAND")
    else:
        calsub = next(a for a in cal._actions if isinstance(a, argparse._SubParsersAction))

    t = calsub.add_parser("tool-weight", help="fit the tool-weight models of the drill and wrist sensors",
                          description="Physics and Bernstein models of both sensors from calib-tool-weight "
                                      "trials; the Bernstein model (degree by grouped CV) goes into the artifact.")
    t.add_argument("trials", nargs="+", metavar="TRIAL", help="calib-tool-weight trials (files or catalog ids)")
    t.add_argument("-o", "--output", default=None, metavar="ARTIFACT",
                   help="artifact to write (default: under the session's calibration directory)")
    t.add_argument("--tip-offset", type=number_in(0.0, 1.0), default=None, metavar="M",
                   help="drill sensor origin to burr tip along the tool axis, m (default: the trials' rig metadata)")
    t.add_argument("--burr-radius", type=number_in(0.0, BURR_RADIUS_MAX_M), default=None, metavar="M",
                   help="the burr head's radius, m (half its diameter): the tip force's lever arm is the tip offset "
                        "minus it, to the burr's centre (default: the trials' rig metadata, else 0)")
    t.add_argument("--roll-tilt-convention", choices=CONVENTIONS, default=None,
                   help="how the robot composes roll and tilt, for the physics model (default: the trials' rig "
                        "metadata, else roll-tilt = Rx(roll)·Ry(tilt))")
    t.add_argument("--all-samples", action="store_true",
                   help="fit on every sample, also those taken while the robot moves (default: only where it "
                        "dwelt, roll/tilt rates below 0.01 rad/s for 0.15 s)")
    t.add_argument("--pose-latency", type=number_in(0.0, 2.0), default=None, metavar="S",
                   help="how late the robot's pose reaches the PC, s (default: estimated from the sweeps while "
                        "the robot turns; stored in the artifact as pose_latency_s)")
    t.add_argument("--model", choices=("bernstein", "physics"), default="bernstein",
                   help="which model the artifact uses (both are fitted and reported)")
    t.add_argument("--degrees", default="1-8", help="Bernstein degrees to try, e.g. 1-8 or 2,4,6")
    t.add_argument("--max-samples", type=number_in(10, 10**7, int), default=6000, help="samples per sensor used for fitting")
    _common(t)
    t.set_defaults(func=cmd_tool_weight)

    h = calsub.add_parser("hand-force", help="fit the hand-force leakage model against a tool-weight artifact",
                          description="Linear, random-forest and MLP leakage models, each tuned by grid search "
                                      "grouped by trial, scored on held-out trials (Table 1), one selected.")
    h.add_argument("trials", nargs="+", metavar="TRIAL", help="calib-hand-force trials (files or catalog ids)")
    h.add_argument("--tool-weight", required=True, metavar="ARTIFACT", help="artifact with both tool-weight models")
    h.add_argument("-o", "--output", default=None, metavar="ARTIFACT",
                   help="artifact to write (default: under the session's calibration directory)")
    h.add_argument("--test", nargs="+", default=None, metavar="TRIAL",
                   help="held-out trials (default: the trials least covered by the others)")
    h.add_argument("--variant", choices=("auto", "wrist-change", "wrist-minus-drill"), default="auto",
                   help="hand-force features: the wrist change, or wrist minus drill (auto: the better on held-out trials)")
    h.add_argument("--models", default=",".join(HAND_MODELS), help=f"comma-separated subset of {','.join(HAND_MODELS)}")
    h.add_argument("--criterion", default="fz,tx,ty", help="axes the selection maximises (default: the tip-force axes)")
    h.add_argument("--drill-in-wrist", default=None, metavar="X,Y,Z",
                   help="drill sensor origin in the wrist frame, m (default: rig metadata, else 0,0,0)")
    h.add_argument("--drill-in-wrist-rpy", default=None, metavar="R,P,Y",
                   help="drill sensor axes in the wrist frame, deg, Rz·Ry·Rx (default: rig metadata, else "
                        "estimated from the two physics fits)")
    h.add_argument("--quick", action="store_true", help="one candidate per model (tests, smoke runs); = --grid quick")
    h.add_argument("--grid", choices=("full", "reduced", "quick"), default=None,
                   help="hyper-parameter search: full (default; 16 candidates), reduced (two per model, what "
                        "fsd demo uses), quick (one per model)")
    h.add_argument("--no-rotation", action="store_true",
                   help="skip the rotated Table 1 (each trial held out once, tuning redone; default with 3+ trials)")
    h.add_argument("--jobs", type=number_in(1, 64, int), default=1, help="parallel fits (the lab PC has 2 cores)")
    h.add_argument("--max-samples", type=number_in(10, 10**7, int), default=2000, help="samples per trial used for fitting")
    _common(h)
    h.set_defaults(func=cmd_hand_force)

    s = calsub.add_parser("show", help="validate an artifact and print its summary and reports")
    s.add_argument("artifact", help="the .fsdcal file")
    s.add_argument("--json", action="store_true", help="print the manifest and reports as JSON")
    s.set_defaults(func=cmd_show)

    from services.calibration.push import add_current_parser, add_push_parser
    from services.calibration.registration import add_registration_parser

    add_push_parser(calsub)
    add_current_parser(calsub)
    add_registration_parser(calsub)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", "-c", default=None, help="session YAML (catalog ids, default output location)")
    p.add_argument("--data-dir", default=None, help="data directory (catalog ids, default output location)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress on stderr")
    p.add_argument("--json", action="store_true", help="print the report as JSON")


# --- helpers ------------------------------------------------------------------------------------


def _where(args: argparse.Namespace) -> tuple[Any, Path | None]:
    """(what resolve_trial takes, the default calibration directory)."""
    if args.config:
        from fsd_common.config import load_config

        cfg = load_config(args.config)
        return cfg, cfg.session_dir() / "calibration"
    if args.data_dir:
        return Path(args.data_dir), None
    return None, None


def _output(args: argparse.Namespace, kind: str, default_dir: Path | None) -> Path:
    if args.output:
        return Path(args.output)
    if default_dir is None:
        raise ConfigError("<command line>", "-o", "give -o ARTIFACT, or --config for the default location")
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    return default_dir / f"{kind}-{stamp}.fsdcal"


def _progress(args: argparse.Namespace) -> Any:
    from services.calibration.toolweight import quiet, stderr_progress

    line = getattr(args, "progress_line", None)  # _fitting's: each message also updates its line
    return quiet if args.quiet else line.note if line is not None else stderr_progress


@contextlib.contextmanager
def _fitting(args: argparse.Namespace, what: str) -> Iterator[None]:
    """A progress line on stderr while a fit runs (its elapsed time, redrawn or every few seconds
    even while one long fit says nothing); Ctrl-C says that no artifact was written."""
    from fsd_common.progress import Progress

    if args.quiet:
        yield
        return
    try:
        with Progress(what, heartbeat=True) as line:
            args.progress_line = line
            try:
                yield
            finally:
                args.progress_line = None
    except KeyboardInterrupt:  # said after the line's own "interrupted"
        left = getattr(args, "written", None)
        print(f"fsd calibrate: interrupted while {what}: "
              + (f"wrote {', '.join(left)}" if left else "no artifact written"), file=sys.stderr, flush=True)
        raise


def _degrees(text: str) -> tuple[int, ...]:
    out: list[int] = []
    try:
        for part in text.split(","):
            if "-" in part:
                a, b = part.split("-")
                out += range(int(a), int(b) + 1)
            else:
                out.append(int(part))
    except ValueError:
        raise ConfigError("<command line>", "--degrees", f"not a list of degrees: {text!r}") from None
    if not out or min(out) < 0 or max(out) > 12:
        raise ConfigError("<command line>", "--degrees", "degrees must be within 0..12")
    return tuple(sorted(set(out)))


def _triple(text: str | None, flag: str) -> np.ndarray | None:
    if text is None:
        return None
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise ConfigError("<command line>", flag, f"expected three numbers X,Y,Z, got {text!r}")
    return np.array(v)


def _read(refs: list[str], where: Any, progress: Any, label: str) -> list[Any]:
    from services.calibration.tooldata import from_trial

    out = []
    for ref in refs:
        td = from_trial(ref, ("drill", "wrist"), where)
        if td.label and td.label != label:
            progress(f"warning: {td.trial} is labelled {td.label!r}, not {label!r}")
        progress(f"read {td.trial}: " + ", ".join(f"{s} {len(p)} samples" for s, p in td.sensors.items()))
        out.append(td)
    return out


def _rig(trials: list[Any], key: str) -> Any:
    vals = [t.rig[key] for t in trials if key in t.rig]
    return vals[0] if vals else None


def _sensor_info(trials: list[Any]) -> dict[str, Any]:
    info: dict[str, Any] = {}
    for t in trials:
        for s, d in t.sensor_info.items():
            info.setdefault(s, {}).update(d)
    return info


def _write_report(out: Path, text: str) -> Path:
    p = out.with_suffix(".md")
    p.write_text(text + "\n")
    return p


# --- commands -----------------------------------------------------------------------------------


def cmd_tool_weight(args: argparse.Namespace) -> int:
    from threadpoolctl import threadpool_limits

    # small dense fits: contending BLAS threads only slow them
    with threadpool_limits(limits=1), _fitting(args, "fitting the tool-weight models"):
        return _tool_weight(args)


def _tool_weight(args: argparse.Namespace) -> int:
    from fsd_common.calibration.artifact import save_artifact
    from fsd_common.calibration.build import ArtifactBuilder
    from services.calibration.report import tool_weight_figure, tool_weight_markdown
    from services.calibration.toolweight import estimate_pose_latency, fit_sensor

    progress = _progress(args)
    where, default_dir = _where(args)
    out = _output(args, "tool-weight", default_dir)
    degrees = _degrees(args.degrees)
    t0 = time.perf_counter()
    trials = _read(args.trials, where, progress, "calib-tool-weight")
    tip = args.tip_offset if args.tip_offset is not None else _rig(trials, "tip_offset_m")
    if tip is None:
        raise ConfigError("<command line>", "--tip-offset",
                          "no rig metadata in the trials (a rig: section in the session file): give --tip-offset M")
    convention = args.roll_tilt_convention or _rig(trials, "roll_tilt_convention") or DEFAULT_CONVENTION
    if convention not in CONVENTIONS:
        raise ConfigError("<trial metadata>", "rig.roll_tilt_convention", f"{convention!r} is not one of "
                          f"{', '.join(CONVENTIONS)}")
    burr = args.burr_radius if args.burr_radius is not None else (_rig(trials, "burr_radius_m") or 0.0)
    bad = check_burr_radius(burr) or (None if burr < float(tip) else f"must be below the tip offset {float(tip):g} m")
    if bad:
        raise ConfigError("<trial metadata>" if args.burr_radius is None else "<command line>",
                          "rig.burr_radius_m" if args.burr_radius is None else "--burr-radius", bad)
    b = ArtifactBuilder(tip_offset_m=float(tip), sensors=_sensor_info(trials), source_trials=[t.trial for t in trials],
                        burr_radius_m=float(burr))
    fits = []
    reports: dict[str, Any] = {}
    for sensor in ("drill", "wrist"):
        progress(f"tool weight, {sensor}: physics and Bernstein (degrees {degrees[0]}..{degrees[-1]}), grouped CV")
        f = fit_sensor([t.sensors[sensor] for t in trials], degrees=degrees, max_samples=args.max_samples,
                       progress=progress, convention=convention, quasi_static=not args.all_samples)
        for line in f.report["plausibility"]["diagnosis"]:
            print(f"fsd calibrate: {sensor}: {line}", file=sys.stderr)
        fits.append(f)
        reports[sensor] = f.report
        bern = None if args.model == "physics" else (f.coef, f.degree, f.axis_degrees)
        b.add_tool_weight(sensor, physics=f.physics.to_eval(), lo=f.lo, hi=f.hi, bernstein=bern)
    reports["model"] = args.model
    reports["roll_tilt_convention"] = convention
    art = b.build()
    if args.pose_latency is not None:
        latency: dict[str, Any] = {"latency_s": float(args.pose_latency), "used": True, "reason": "given (--pose-latency)"}
    else:
        progress("pose latency: the lag between the robot's pose and the drill sensor while the robot turns")
        latency = estimate_pose_latency([t.sensors["drill"] for t in trials],
                                        lambda r, t: art.tool_weight_many("drill", r, t)[0], float(tip),
                                        inertial=lambda r, t, a: _inertial(art, r, t, a))
    b.pose_latency_s = latency["latency_s"]
    if latency.get("inertia_used"):
        b.set_inertia_scale("drill", latency["inertia_scale"], latency.get("inertia_com_m"))
    reports["pose_latency"] = latency
    reports["fit_seconds"] = round(time.perf_counter() - t0, 2)
    b.reports["tool_weight"] = reports
    art = b.build()
    save_artifact(art, out)
    text = f"# Calibration {art.id}\n\n" + tool_weight_markdown(reports)
    return _finish(args, art, out, text, reports,
                   lambda: tool_weight_figure(fits, out.with_suffix(".tool-weight.png")))


def _inertial(art: Any, roll: np.ndarray, tilt: np.ndarray, acc: np.ndarray) -> np.ndarray:
    """The drill's d'Alembert load under `acc` with the static fit's mass (zeros without a rigid body)."""
    w = art.inertial_load_many("drill", roll, tilt, acc)
    return np.zeros((len(roll), 6)) if w is None else w


def _finish(args: argparse.Namespace, art: Any, out: Path, text: str, report: dict[str, Any],
            figure: Callable[[], Path]) -> int:
    """Write the Markdown report (and the figure unless --no-figures), then print text or JSON."""
    files = [str(out), str(_write_report(out, text))]
    args.written = files  # what an interrupt leaves (_fitting)
    if not args.no_figures:
        files.append(str(figure()))
    if args.json:
        print(json.dumps({"artifact": str(out), "id": art.id, "files": files, "report": report}, indent=2))
    else:
        print(text)
        print(f"wrote {', '.join(files)} (artifact {art.id}, {report['fit_seconds']} s)")
    return 0


def cmd_hand_force(args: argparse.Namespace) -> int:
    with _fitting(args, "fitting the hand-force models"):
        return _hand_force(args)


def _hand_force(args: argparse.Namespace) -> int:
    from fsd_common.calibration.artifact import save_artifact
    from fsd_common.calibration.build import ArtifactBuilder
    from fsd_common.calibration.handforce import adjoint, rpy_matrix
    from services.analysis.batch import load_artifact_or_none
    from services.calibration.handfit import (
        GRIDS,
        QUICK_GRIDS,
        REDUCED_GRIDS,
        fit_hand_force,
        hand_trial,
        rotated_table1,
        rotated_table1_markdown,
        table1_markdown,
    )
    from services.calibration.report import hand_force_figure, tool_weight_markdown
    from services.calibration.toolweight import drill_to_wrist_rotation

    progress = _progress(args)
    where, default_dir = _where(args)
    out = _output(args, "hand-force", default_dir)
    tool = load_artifact_or_none(args.tool_weight)  # a refusal names the file
    if not (tool.has_tool_weight("drill") and tool.has_tool_weight("wrist")):
        raise CalibrationError(f"{args.tool_weight}: needs tool-weight models of both the drill and the wrist sensor")
    models = tuple(m.strip() for m in args.models.split(",") if m.strip())
    if not models or any(m not in HAND_MODELS for m in models):
        raise ConfigError("<command line>", "--models", f"a subset of {','.join(HAND_MODELS)}, got {args.models!r}")
    criterion = tuple(a.strip() for a in args.criterion.split(","))
    if any(a not in ("fx", "fy", "fz", "tx", "ty", "tz") for a in criterion):
        raise ConfigError("<command line>", "--criterion", f"axes among fx,fy,fz,tx,ty,tz, got {args.criterion!r}")
    t0 = time.perf_counter()
    trials = _read(args.trials + list(args.test or []), where, progress, "calib-hand-force")
    seen: dict[str, int] = {}
    for i, t in enumerate(trials):
        seen.setdefault(t.trial, i)
    trials = [trials[i] for i in sorted(seen.values())]
    test = None
    if args.test:
        test_ids = {_read_id(r, trials) for r in args.test}
        test = [i for i, t in enumerate(trials) if t.trial in test_ids]
    hts = [hand_trial(t.sensors["drill"], t.sensors["wrist"], tool, truth_leakage=t.truth_leakage) for t in trials]
    # drill -> wrist geometry: flags, else rig metadata, else rotation from the physics fits
    xyz = _triple(args.drill_in_wrist, "--drill-in-wrist")
    if xyz is None and _rig(trials, "drill_in_wrist_xyz") is not None:
        xyz = np.asarray(_rig(trials, "drill_in_wrist_xyz"), dtype=float)
    rpy = _triple(args.drill_in_wrist_rpy, "--drill-in-wrist-rpy")
    rpy_source = "given"
    if rpy is None and _rig(trials, "drill_in_wrist_R") is None and _rig(trials, "drill_in_wrist_rpy_deg") is not None:
        rpy = np.asarray(_rig(trials, "drill_in_wrist_rpy_deg"), dtype=float)
        rpy_source = "from the trials' rig metadata"
    geometry: dict[str, Any] = {}
    R_meta = _rig(trials, "drill_in_wrist_R")
    if rpy is not None:
        R = rpy_matrix(tuple(rpy))
        geometry["rotation"] = f"{rpy_source}: rpy {list(map(float, rpy))} deg"
    elif args.drill_in_wrist_rpy is None and R_meta is not None:
        R = np.asarray(R_meta, dtype=float)
        geometry["rotation"] = "from the trials' rig metadata"
    else:
        from fsd_common.calibration.physics import GravityWrenchRegressor

        phys = {}
        for s in ("drill", "wrist"):
            spec = tool.meta["tool_weight"][s]["physics"]
            g = GravityWrenchRegressor()
            g.A_ = tool.arrays[spec["A"]]
            phys[s] = g
        R, spread = drill_to_wrist_rotation(phys["drill"], phys["wrist"])
        geometry["rotation"] = f"estimated from the physics fits (non-orthogonality {spread:.2f} deg)"
    if xyz is None:
        xyz = np.zeros(3)
        geometry["position"] = "unknown: 0,0,0 assumed (give --drill-in-wrist for the wrist-minus-drill variant)"
    else:
        geometry["position"] = f"{list(map(float, xyz))} m"
    geometry["matrix"] = R.tolist()
    Ad = adjoint(R, xyz)
    grids = {"full": GRIDS, "reduced": REDUCED_GRIDS, "quick": QUICK_GRIDS}[
        args.grid or ("quick" if args.quick else "full")]
    fit, report = fit_hand_force(hts, drill_to_wrist=Ad, models=models, grids=grids,
                                 test=test, criterion=criterion, select_variant=args.variant,
                                 max_samples=args.max_samples, n_jobs=max(1, min(args.jobs, 2)), progress=progress)
    report["drill_to_wrist"] = geometry
    report["grid"] = args.grid or ("quick" if args.quick else "full")
    if len(hts) >= 3 and not args.no_rotation:
        report["table1_rotated"] = rotated_table1(
            hts, drill_to_wrist=Ad, models=models, grids=grids, criterion=criterion,
            select_variant=args.variant, max_samples=args.max_samples, n_jobs=max(1, min(args.jobs, 2)),
            random_state=0, variants=("wrist-change", "wrist-minus-drill"), progress=progress)
    report["fit_seconds"] = round(time.perf_counter() - t0, 2)
    report["tool_weight_artifact"] = tool.id
    b = ArtifactBuilder.from_artifact(tool)
    b.source_trials = list(dict.fromkeys(list(tool.source_trials) + [t.trial for t in trials]))
    for s, d in _sensor_info(trials).items():
        b.sensors.setdefault(s, {}).update(d)
    b.set_hand_force(variant=fit.variant, orientation=True, drill_to_wrist=Ad, model=fit.model,
                     fallback=fit.fallback, domain=fit.domain)
    b.reports["hand_force"] = report
    art = b.build()
    save_artifact(art, out)
    sel = report["selected"]
    text = (f"# Calibration {art.id}\n\n## Hand-force calibration\n\n"
            f"Selected: **{sel['model']}** on **{sel['variant']}** features ({report['criterion']['rule']}; "
            f"axes {', '.join(report['criterion']['axes'])}).\n\n"
            "Table 1: percent improvement in RMSE before/after hand-force calibration, per axis, mean over "
            "held-out trials (the raw model everywhere; 'deployed' uses the fitted linear fallback outside the "
            "domain).\n\n"
            + table1_markdown(report) + "\n"
            + (f"Fallback: linear {report['fallback']['params']}, scored on {report['fallback']['scored_on']}; "
               f"extrapolation ratio {report['fallback']['extrapolation_ratio']:.2f}"
               f"{'' if report['fallback']['extrapolates_sanely'] else ' (NOT SANE: above 10)'}.\n\n"
               if "fallback" in report else "")
            + (rotated_table1_markdown(report["table1_rotated"]) + "\n" if "table1_rotated" in report else "")
            + tool_weight_markdown(tool.reports.get("tool_weight", {})))
    return _finish(args, art, out, text, report, lambda: hand_force_figure(report, out.with_suffix(".hand-force.png")))


def _read_id(ref: str, trials: list[Any]) -> str:
    for t in trials:
        if t.path == ref or Path(t.path) == Path(ref) or t.trial == ref or Path(ref).name.split(".")[0] in (t.trial, Path(t.path).name.split(".")[0]):
            return t.trial
    return ref


def cmd_show(args: argparse.Namespace) -> int:
    from fsd_common.calibration.artifact import load_artifact
    from services.calibration.handfit import table1_markdown
    from services.calibration.report import tool_weight_markdown

    try:
        art = load_artifact(args.artifact)
    except CalibrationError as exc:
        print(f"fsd calibrate show: {args.artifact}: refused: {exc}", file=sys.stderr)
        return 1
    info = art.info()
    if args.json:
        print(json.dumps(info, indent=2, default=str))
        return 0
    print(f"artifact {info['id']} (format v{info['format_version']}, {info['bytes']} bytes), created {info['created']}")
    if info["derived_from"]:
        print(f"derived from {info['derived_from']}")
    burr = (f" (burr radius {art.burr_radius_m * 1e3:.2f} mm: lever arm {art.lever_arm_m * 1e3:.1f} mm to its centre)"
            if art.burr_radius_m else "")
    print(f"tip offset {art.tip_offset_m * 1e3:.1f} mm{burr}; source trials: {', '.join(map(str, info['source_trials'])) or '-'}")
    for s, d in info["sensors"].items():
        print(f"sensor {s}: " + ", ".join(f"{k} {v}" for k, v in d.items()))
    for s, m in info["models"]["tool_weight"].items():
        rng = f"roll {math.degrees(m['lo'][0]):.1f}..{math.degrees(m['hi'][0]):.1f} deg, tilt " \
              f"{math.degrees(m['lo'][1]):.1f}..{math.degrees(m['hi'][1]):.1f} deg"
        deg = f" degree {m['degree']}" if m.get("degree") is not None else ""
        print(f"tool weight {s}: {m['kind']}{deg}, {rng}")
    hf = info["models"]["hand_force"]
    print("hand force: " + (f"{hf['model']} on {hf['variant']} features, linear fallback outside its domain"
                            if hf else "none"))
    print("registration: " + ("none" if art.registration is None else str(np.round(art.registration, 4).tolist())))
    rep = art.reports
    if isinstance(rep.get("tool_weight"), dict):
        print()
        print(tool_weight_markdown(rep["tool_weight"]))
    if isinstance(rep.get("hand_force"), dict) and "table1" in rep["hand_force"]:
        print("## Hand-force calibration (Table 1)\n")
        print(table1_markdown(rep["hand_force"]))
    return 0
