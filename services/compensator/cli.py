"""`fsd rezero` and `fsd calibrate push ARTIFACT`: the compensator's control commands.

`fsd calibrate` belongs to the calibration package; it calls `add_push_parser(its_subparsers)`.
`register` also adds `push` to an existing `calibrate` group that lacks it (or creates the group),
so the command exists whichever package is installed. Exit status 1 when the compensator refuses.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from fsd_common.cli import add_session_args, resolve_target
from fsd_common.control import call
from fsd_common.errors import CalibrationError, FsdError
from services.compensator.service import SERVICE


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("rezero", help="pose-aware re-zero of the drill sensor (no contact, robot still)")
    add_session_args(p)
    p.add_argument("--samples", type=int, default=None, help="drill samples to average (default: config)")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the compensator")
    p.set_defaults(func=cmd_rezero)

    cal = subparsers.choices.get("calibrate")
    if cal is None:
        cal = subparsers.add_parser("calibrate", help="calibration artifacts")
        calsub = cal.add_subparsers(dest="calibrate_command", required=True, metavar="COMMAND")
    else:
        calsub = _subparsers_of(cal)
    if calsub is not None and "push" not in calsub.choices:
        add_push_parser(calsub)


def add_push_parser(calibrate_subparsers: Any) -> argparse.ArgumentParser:
    """Add `push ARTIFACT` to the `fsd calibrate` group (called by services/calibration/cli.py)."""
    p = calibrate_subparsers.add_parser(
        "push", help="send an artifact to the running compensator (validated there before it is swapped in)")
    p.add_argument("artifact", help="the .fsdcal file")
    add_session_args(p)
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the compensator")
    p.add_argument("--no-local-check", action="store_true", help="send without loading it here first")
    p.set_defaults(func=cmd_push)
    return p


def _subparsers_of(parser: argparse.ArgumentParser) -> Any:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action
    return None


def cmd_push(args: argparse.Namespace) -> int:
    path = Path(args.artifact)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FsdError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if not args.no_local_check:
        from fsd_common.calibration.artifact import load_artifact

        try:
            load_artifact(data)
        except CalibrationError as exc:
            raise CalibrationError(f"{path}: {exc} (not sent)") from None
    target = resolve_target(args)
    with target.open() as s:
        result = call(s, target.keys, SERVICE, "push", data=data, timeout_s=args.timeout)
    print(f"compensator now uses {result.get('calibration')} ({path})")
    return 0


def cmd_rezero(args: argparse.Namespace) -> int:
    target = resolve_target(args)
    a: dict[str, Any] = {"timeout_s": max(0.1, args.timeout - 1.0)}
    if args.samples is not None:
        a["samples"] = args.samples
    with target.open() as s:
        result = call(s, target.keys, SERVICE, "rezero", a, timeout_s=args.timeout)
    print(json.dumps(result, indent=2))
    return 0
