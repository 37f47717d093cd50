"""`fsd sim ...`: drive the rig simulator of a running session, or record a scenario offline.

    fsd sim scenario NAME [--speed X] [--set key=value ...] [--no-wait]   # replies when it ends
    fsd sim status | fsd sim stop | fsd sim list
    fsd sim record SCENARIO -o FILE [--seed N] [--speed X] [--set key=value ...]
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import yaml

from fsd_common.cli import add_session_args, resolve_target
from fsd_common.config import DEFAULT_SESSION_FILE, load_config
from fsd_common.control import call
from fsd_common.errors import ConfigError, FsdError
from services.registry import REGISTRY
from services.simulator.scenarios import SCENARIOS


def _options(args: argparse.Namespace) -> dict[str, Any]:
    opts: dict[str, Any] = {}
    for item in args.set or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError("<command line>", "--set", f"wants key=value, got {item!r}")
        opts[key] = yaml.safe_load(value)
    if args.speed is not None:
        opts["speed"] = args.speed
    return opts


def cmd_scenario(args: argparse.Namespace) -> int:
    target = resolve_target(args)
    with target.open() as s:
        result = call(s, target.keys, "sim", "scenario",
                      {"name": args.name, "options": _options(args), "wait": not args.no_wait},
                      timeout_s=args.timeout)
    print(json.dumps(result, sort_keys=True))
    return 1 if result.get("aborted") else 0


def _simple(command: str) -> Any:
    def run(args: argparse.Namespace) -> int:
        target = resolve_target(args)
        with target.open() as s:
            result = call(s, target.keys, "sim", command, {}, timeout_s=args.timeout)
        print(json.dumps(result, sort_keys=True))
        return 0

    return run


def cmd_record(args: argparse.Namespace) -> int:
    from services.simulator.record import record_trial

    cfg = load_config(args.config or DEFAULT_SESSION_FILE, REGISTRY.sections)
    try:
        res = record_trial(cfg, args.scenario, args.output, seed=args.seed, options=_options(args),
                           label=args.label)
    except FileExistsError as exc:
        raise FsdError(str(exc)) from None
    except ValueError as exc:  # a scenario option: from --set/--speed or simulator.scenarios.<name>
        raise ConfigError(cfg.path,
                          f"simulator.scenarios.{args.scenario} / --set", str(exc)) from None
    print(f"{res.path}: {res.scenario}, seed {res.seed}, {res.sim_s:.1f} s simulated in {res.wall_s:.1f} s, "
          + ", ".join(f"{t} {n}" for t, n in sorted(res.counts.items())), file=sys.stderr)
    print(res.path)
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("sim", help="the rig simulator: run a scenario, status, record a scenario offline")
    ss = p.add_subparsers(dest="sim_command", required=True, metavar="SIMCOMMAND")

    sc = ss.add_parser("scenario", help="run a scenario in the running simulator; replies when it ends")
    sc.add_argument("name", choices=SCENARIOS, help="the scenario to run")
    sc.add_argument("--speed", type=float, default=None, help="time scale (2 = twice as fast)")
    sc.add_argument("--set", action="append", metavar="KEY=VALUE", help="scenario option, e.g. points=3")
    sc.add_argument("--no-wait", action="store_true", help="reply at once instead of at the scenario's end")
    sc.add_argument("--timeout", type=float, default=600.0, help="give up waiting after this many s")
    add_session_args(sc)
    sc.set_defaults(func=cmd_scenario)

    for name, text in (("status", "the running scenario"), ("stop", "end the running scenario now"),
                       ("list", "scenario names")):
        q = ss.add_parser(name, help=text)
        q.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the simulator")
        add_session_args(q)
        q.set_defaults(func=_simple(name))

    r = ss.add_parser("record", help="simulate a scenario faster than real time into a trial file")
    r.add_argument("scenario", choices=SCENARIOS, help="the scenario to simulate")
    r.add_argument("-o", "--output", required=True, help="trial file to write (.mcap; never overwritten)")
    r.add_argument("--seed", type=int, default=None, help="random seed (default: simulator.seed)")
    r.add_argument("--speed", type=float, default=None, help="time scale (2 = twice as fast)")
    r.add_argument("--set", action="append", metavar="KEY=VALUE", help="scenario option, e.g. points=3")
    r.add_argument("--label", default=None, help="trial label (default: the scenario)")
    r.add_argument("--config", "-c", default=None, help=f"session YAML (default: {DEFAULT_SESSION_FILE})")
    r.set_defaults(func=cmd_record)
