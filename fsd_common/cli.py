"""The `fsd` command: `fsd run SERVICE`, `fsd up`, and the subcommands each service package adds.

Which services `fsd run` knows and which modules add commands (`register(subparsers)`) come from a
`Registry` (services/registry.py, passed in by `services.main`; `python -m fsd_common.cli` uses the
installed one), so adding a command never means editing this file. Exit status: 0 ok, 1 a refused
or failed operation, 2 a bad config or bad arguments, 130 interrupted.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from fsd_common import __version__
from fsd_common.config import DEFAULT_SESSION_FILE, SessionConfig, load_config
from fsd_common.errors import ConfigError, FsdError
from fsd_common.keys import Keys
from fsd_common.registry import Registry, installed

log = logging.getLogger("fsd")

# where a command without --config finds its session (fsd_common.config.default_session_file)
CONFIG_HELP = f"session YAML (default: {DEFAULT_SESSION_FILE} here, else the simulated session installed with fsd)"


def setup_logging(level: str = "INFO") -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format="%(asctime)s.%(msecs)03d %(levelname)-7s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
    )


# --- options shared by every command that talks to a running session -----------------------------


def add_session_args(p: argparse.ArgumentParser) -> None:
    """--config SESSION.yaml, or --connect ENDPOINT --session NAME (e.g. from another machine)."""
    g = p.add_argument_group("session")
    g.add_argument("--config", "-c", default=None, help=CONFIG_HELP)
    g.add_argument("--connect", default=None, help="router endpoint, e.g. tcp/lab-pc:7447 (with --session)")
    g.add_argument("--session", default=None, help="session name (with --connect)")
    g.add_argument("--credentials", default=None, help="YAML file with user and password for the router")


@dataclass
class Target:
    """Where a CLI tool connects: the config (if any), the session's keys and the router endpoint."""

    cfg: SessionConfig | None
    keys: Keys
    connect: str | None
    credentials: str | None

    def open(self, timeout_s: float = 3.0) -> Any:
        from fsd_common.zsession import open_session

        return open_session(self.cfg, connect=self.connect, timeout_s=timeout_s, credentials=self.credentials)


def resolve_target(args: argparse.Namespace) -> Target:
    if args.connect and not args.config:
        if not args.session:
            raise ConfigError("<command line>", "--session", "required with --connect")
        try:
            keys = Keys(args.session)
        except ValueError as exc:
            raise ConfigError("<command line>", "--session", str(exc)) from None
        return Target(None, keys, args.connect, args.credentials)
    registry: Registry | None = getattr(args, "registry", None)  # None: a parser not built here
    cfg = load_config(args.config or DEFAULT_SESSION_FILE, registry.sections if registry else None)
    session = args.session or cfg.session
    return Target(cfg, Keys(session), args.connect, args.credentials)


# --- fsd run --------------------------------------------------------------------------------------


def set_from_signal(event: threading.Event) -> None:
    """Set `event` from a signal handler without the deadlock of calling `event.set()` there.

    A handler runs in the main thread between two bytecodes, possibly while that thread is inside
    `event.wait()` holding the Event's internal lock; `set()` would then wait for a lock its own
    thread holds, for ever (`fsd replay` hung so, 1 in ~10 SIGTERMs). A short thread takes the
    lock once the main thread lets go of it."""
    threading.Thread(target=event.set, name="signal-stop", daemon=True).start()


def install_stop_handlers(stop: threading.Event) -> None:
    """SIGINT/SIGTERM set `stop`; services leave their loops and close their sessions."""

    def handler(signum: int, frame: Any) -> None:
        set_from_signal(stop)

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGHUP, handler)


PARENT_FD_ENV = "FSD_PARENT_FD"
PARENT_GONE_EXIT_S = 1.5


def watch_parent(stop: threading.Event) -> bool:
    """Under `fsd up`: stop when the launcher is gone, however it went (even SIGKILL). Returns
    whether this process runs under a launcher (and so watches it).

    The launcher passes the read end of a pipe whose write end only it holds; the kernel closes
    that end when the launcher dies, so the read returns EOF. (PR_SET_PDEATHSIG would fire when the
    launcher *thread* that spawned us exits, which the supervisor's restarts make unsafe.)
    """
    fd_text = os.environ.pop(PARENT_FD_ENV, "")
    if not fd_text.isdigit():
        return False
    fd = int(fd_text)

    def wait_for_eof() -> None:
        try:
            while os.read(fd, 1):
                pass
        except OSError:
            pass
        if not stop.is_set():
            logging.getLogger("fsd").warning("the launcher is gone; stopping")
            stop.set()
        time.sleep(PARENT_GONE_EXIT_S)  # a service that cannot stop in time must not outlive it
        os._exit(1)

    threading.Thread(target=wait_for_eof, name="parent-watch", daemon=True).start()
    return True


def exit_now(code: int = 0) -> None:
    """End a service process that has stopped cleanly (its files finished, its session closed)
    without the interpreter's teardown: unloading numpy, scipy, sklearn and zenoh module by module
    took 0.1-0.3 s after a service's "stopped" on an idle 2-core machine, several times that on a
    loaded one, where `fsd up` then killed services that had already stopped. Logs and stdio are
    flushed and the atexit handlers run first, so nothing said or registered is lost."""
    import atexit

    with contextlib.suppress(Exception):
        atexit._run_exitfuncs()
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(code)


RUN_ARGUMENTS_HOOK = "add_run_arguments"


def service_options(args: argparse.Namespace) -> tuple[argparse.Namespace, bool]:
    """Parse what follows `fsd run SERVICE` with the service's own parser: --config and --name, plus
    the flags its module adds with `add_run_arguments(parser)` (e.g. `fsd run audio-feedback --wav
    FILE`). Returns the options and whether the module takes them (then `run(..., options)`); a flag
    the service does not know is a usage error (exit 2) naming it, as before."""
    registry: Registry = args.registry
    module = importlib.import_module(registry.service(args.service).module)
    add = getattr(module, RUN_ARGUMENTS_HOOK, None)
    doc = (module.__doc__ or "").strip().split("\n\n")[0]
    p = argparse.ArgumentParser(prog=f"fsd run {args.service}", description=doc or None)
    p.add_argument("--config", "-c", default=args.config, help=CONFIG_HELP)
    p.add_argument("--name", default=args.name, help="instance name (netft-bridge: the sensor, e.g. drill)")
    if add is not None:
        add(p)
    return p.parse_args(args.options), add is not None


def cmd_run(args: argparse.Namespace) -> int:
    registry: Registry = args.registry
    options, takes_options = service_options(args)
    cfg = load_config(options.config or DEFAULT_SESSION_FILE, registry.sections)
    run = registry.run_function(args.service)
    stop = threading.Event()
    install_stop_handlers(stop)
    launched = watch_parent(stop)
    name = options.name or args.service
    if takes_options:
        run(cfg, name, stop, options)
    else:
        run(cfg, name, stop)
    if launched:  # under `fsd up`: gone within its grace period, however loaded the machine (exit_now)
        exit_now(0)
    return 0


def cmd_schemas(args: argparse.Namespace) -> int:
    from fsd_common.schemagen import write_schemas

    for path in write_schemas(args.out):
        print(path)
    return 0


def build_parser(registry: Registry | None = None) -> argparse.ArgumentParser:
    registry = registry or installed()
    p = argparse.ArgumentParser(prog="fsd", description="Force-sensing drill data acquisition and logging.")
    p.add_argument("--version", action="version", version=f"fsd {__version__}")
    p.add_argument("--log-level", default=os.environ.get("FSD_LOG_LEVEL", "INFO"), type=str.upper,
                   choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                   help="DEBUG, INFO, WARNING or ERROR (default: $FSD_LOG_LEVEL, else INFO)")
    p.set_defaults(registry=registry)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    r = sub.add_parser("run", help="run one service in the foreground (what `fsd up` and systemd use)")
    r.add_argument("service", choices=sorted(registry.service_names()), help="the service to run")
    r.add_argument("--config", "-c", default=None, help=CONFIG_HELP)
    r.add_argument("--name", default=None, help="instance name (netft-bridge: the sensor, e.g. drill)")
    # everything after SERVICE goes to the service's own parser (service_options): its flags, and
    # --config / --name as usual
    r.add_argument("options", nargs=argparse.REMAINDER, metavar="...",
                   help="options after SERVICE: --config, --name and the service's own flags "
                        "(fsd run SERVICE -h lists them, e.g. audio-feedback --wav FILE)")
    r.set_defaults(func=cmd_run)

    s = sub.add_parser("schemas", help="write the JSON Schemas of every wire message")
    s.add_argument("--out", default="schemas", help="directory to write them to (default: schemas)")
    s.set_defaults(func=cmd_schemas)

    for register in registry.registrars():
        register(sub)
    return p


def number_in(lo: float, hi: float, kind: type[int] | type[float] = float) -> Callable[[str], Any]:
    """An argparse `type`: a finite `kind` within [lo, hi]; anything else is a usage error (exit 2)
    naming the flag, before any work starts."""

    def parse(text: str) -> Any:
        v = kind(text)  # ValueError: argparse says "invalid <kind> value"
        if not (math.isfinite(v) and lo <= v <= hi):
            raise argparse.ArgumentTypeError(f"must be a number from {lo:g} to {hi:g}, got {text}")
        return v

    parse.__name__ = kind.__name__
    return parse


def main(argv: list[str] | None = None, registry: Registry | None = None) -> int:
    try:
        parser = build_parser(registry)
    except FsdError as exc:  # no registry installed (an install from before the registry existed)
        print(f"fsd: error: {exc}", file=sys.stderr)
        return 1
    args = parser.parse_args(argv)
    setup_logging(args.log_level)
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"fsd: config error: {exc}", file=sys.stderr)
        return 2
    except FsdError as exc:
        print(f"fsd: error: {exc}", file=sys.stderr)
        return 1
    except BrokenPipeError:  # `fsd trial status | head -1`: the reader has all it wanted
        # stdout to /dev/null, or the interpreter's own flush at exit fails on the closed pipe again
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except OSError as exc:  # a path the user gave: an --out that is a file, a directory that cannot be made
        where = " -> ".join(str(f) for f in (exc.filename, exc.filename2) if f is not None)
        print(f"fsd: error: {where + ': ' if where else ''}{exc.strerror or exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
