"""`fsd up [SESSION.yaml]`: start a whole session on this machine."""

from __future__ import annotations

import argparse
from typing import Any

from fsd_common.config import DEFAULT_SESSION_FILE


def register(sub: Any) -> None:
    p = sub.add_parser("up", help="start every service of a session (router, simulator, bridges, ...)")
    p.add_argument("session_file", nargs="?", default=DEFAULT_SESSION_FILE,
                   help=f"session YAML (default: {DEFAULT_SESSION_FILE})")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--status-every", type=float, default=5.0, help="seconds between status lines (0: none)")
    p.add_argument("--no-router", action="store_true", help="the session's router runs elsewhere")
    p.set_defaults(func=_up)


def _up(args: argparse.Namespace) -> int:
    from services.launcher import up

    return up(args.session_file, duration_s=args.duration, status_every_s=args.status_every,
              router=not args.no_router)
