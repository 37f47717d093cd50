"""`fsd rezero`: the compensator's own command (the `fsd calibrate push|current` commands that put
an artifact in force live with calibration, services/calibration/push.py)."""

from __future__ import annotations

import argparse
import json
from typing import Any

from fsd_common.cli import add_session_args, resolve_target
from fsd_common.control import call
from services.compensator.service import SERVICE


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("rezero", help="pose-aware re-zero of the drill sensor (no contact, robot still)")
    add_session_args(p)
    p.add_argument("--samples", type=int, default=None, help="drill samples to average (default: config)")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the compensator")
    p.set_defaults(func=cmd_rezero)


def cmd_rezero(args: argparse.Namespace) -> int:
    target = resolve_target(args)
    a: dict[str, Any] = {"timeout_s": max(0.1, args.timeout - 1.0)}
    if args.samples is not None:
        a["samples"] = args.samples
    with target.open() as s:
        result = call(s, target.keys, SERVICE, "rezero", a, timeout_s=args.timeout)
    print(json.dumps(result, indent=2))
    return 0
