"""`fsd monitor`, `fsd dashboard`, `fsd foxglove`: read-only views of a running session, from any machine.

All three are Zenoh clients of the session's router (from another machine: `--connect
tcp/LAB-PC:7447 --session NAME --credentials monitor.yaml`), declare only subscribers, and so work
with the router's `monitor` role. See docs/remote.md.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import sys
import threading
import time
from typing import Any

from fsd_common.cli import add_session_args, install_stop_handlers, resolve_target
from fsd_common.config import Section, validate
from services.monitor.config import DASHBOARD, MONITOR


def register(subparsers: Any) -> None:
    m = subparsers.add_parser("monitor", help="live terminal dashboard of a session (works from another machine)")
    add_session_args(m)
    m.add_argument("--once", action="store_true", help="print one snapshot and exit")
    m.add_argument("--json", action="store_true", help="JSON instead of text (with --once: one object; "
                   "without: one object per line at --rate)")
    # defaults None: the session's `monitor:` section fills what the command line leaves out
    m.add_argument("--rate", type=float, default=None, help="redraws per second (default: monitor.rate_hz, 5)")
    m.add_argument("--wait", type=float, default=None,
                   help="--once: seconds to gather before printing (health and status come at 1 Hz; "
                   "default: monitor.wait_s, 2)")
    m.add_argument("--no-color", action="store_true", default=None, help="no ANSI colours (monitor.color: false)")
    m.set_defaults(func=cmd_monitor)

    d = subparsers.add_parser("dashboard", help="read-only web dashboard with live plots (served by fsd, no CDN)")
    add_session_args(d)
    d.add_argument("--port", type=int, default=None, help="HTTP port (default: dashboard.port, 8080)")
    d.add_argument("--host", default=None,
                   help="address to bind (default: dashboard.host, 127.0.0.1; 0.0.0.0 = every interface)")
    d.add_argument("--push-hz", type=float, default=None,
                   help="plot updates per second pushed to browsers (>= 10; default: dashboard.push_hz, 20)")
    d.set_defaults(func=cmd_dashboard)

    f = subparsers.add_parser("foxglove", help="live bridge to the Foxglove app (same topics and schemas as trial files)")
    add_session_args(f)
    f.add_argument("--port", type=int, default=8765, help="Foxglove WebSocket port (default 8765)")
    f.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    f.add_argument("--max-rate", type=float, default=0.0,
                   help="forward at most this many messages per second per topic (0 = all)")
    f.set_defaults(func=cmd_foxglove)


def _settings(target: Any, name: str, spec: Section) -> dict[str, Any]:
    """The session's `name:` section, or the spec's defaults when it has none (or no --config)."""
    section = target.cfg.section(name) if target.cfg is not None else None
    return section if section is not None else validate(spec, {}, "<defaults>", name)


def _endpoint(target: Any) -> str:
    return target.connect or (target.cfg.router if target.cfg is not None else "")


# --- fsd monitor ---------------------------------------------------------------------------------


def cmd_monitor(args: argparse.Namespace) -> int:
    from services.monitor.core import SessionWatch
    from services.monitor.render import render

    target = resolve_target(args)
    settings = _settings(target, "monitor", MONITOR)
    rate = settings["rate_hz"] if args.rate is None else args.rate
    wait = settings["wait_s"] if args.wait is None else args.wait
    color = settings["color"] and not args.no_color
    stop = threading.Event()
    if not args.once:
        install_stop_handlers(stop)
    period = 1.0 / max(0.5, min(rate, 60.0))
    with target.open() as session:
        watch = SessionWatch(session, target.keys)
        try:
            if args.once:
                deadline = time.monotonic() + max(0.0, wait)
                while time.monotonic() < deadline:
                    watch.poll()
                    time.sleep(0.05)
                watch.poll()
                snap = watch.snapshot()
                snap["router"] = _endpoint(target)
                if args.json:
                    print(json.dumps(snap, allow_nan=False))
                else:
                    print("\n".join(render(snap, endpoint=_endpoint(target), color=False)))
                return 0
            if args.json:
                _loop(stop, period, watch, lambda snap: print(json.dumps(snap, allow_nan=False), flush=True))
                return 0
            return _terminal(stop, period, watch, _endpoint(target), color=color, render=render)
        finally:
            watch.close()


def _loop(stop: threading.Event, period: float, watch: Any, emit: Any) -> None:
    """Poll and emit at a steady rate: ticks are scheduled on a fixed grid, so a slow tick is caught
    up by skipping, never by drifting or queueing work."""
    next_t = time.monotonic()
    while not stop.is_set():
        watch.poll()
        emit(watch.snapshot())
        next_t += period
        now = time.monotonic()
        if next_t < now:
            next_t = now + period
        stop.wait(next_t - now)


def _terminal(stop: threading.Event, period: float, watch: Any, endpoint: str, *, color: bool, render: Any) -> int:
    out = sys.stdout
    tty_in = sys.stdin.isatty()
    saved = None
    if tty_in:
        import termios
        import tty

        fd = sys.stdin.fileno()
        saved = termios.tcgetattr(fd)
        tty.setcbreak(fd)
    out.write("\x1b[?1049h\x1b[?25l")  # alternate screen, hide cursor
    try:
        next_t = time.monotonic()
        while not stop.is_set():
            watch.poll()
            try:
                width = os.get_terminal_size(out.fileno()).columns
            except OSError:
                width = 0
            width = width if width >= 40 else 100  # a pty nobody sized says 0
            lines = render(watch.snapshot(), endpoint=endpoint, color=color, width=width)
            out.write("\x1b[H" + "".join(line + "\x1b[K\n" for line in lines) + "\x1b[J")
            out.flush()
            next_t += period
            now = time.monotonic()
            if next_t < now:
                next_t = now + period
            if _wait_key(tty_in, next_t - now, stop):
                break
    finally:
        out.write("\x1b[?25h\x1b[?1049l")
        out.flush()
        if saved is not None:
            import termios

            termios.tcsetattr(sys.stdin.fileno(), termios.TCSADRAIN, saved)
    return 0


def _wait_key(tty_in: bool, timeout: float, stop: threading.Event) -> bool:
    """Wait up to `timeout`; True when the user pressed q."""
    if not tty_in:
        stop.wait(max(0.0, timeout))
        return False
    end = time.monotonic() + max(0.0, timeout)
    while not stop.is_set():
        left = end - time.monotonic()
        if left <= 0:
            return False
        r, _, _ = select.select([sys.stdin], [], [], min(left, 0.1))
        if r:
            ch = os.read(sys.stdin.fileno(), 32)
            if b"q" in ch or b"Q" in ch or b"\x03" in ch:
                return True
    return False


# --- fsd dashboard / fsd foxglove ------------------------------------------------------------------


def cmd_dashboard(args: argparse.Namespace) -> int:
    from services.monitor.dashboard import serve_dashboard

    target = resolve_target(args)
    settings = _settings(target, "dashboard", DASHBOARD)
    host = settings["host"] if args.host is None else args.host
    port = settings["port"] if args.port is None else args.port
    push_hz = settings["push_hz"] if args.push_hz is None else args.push_hz
    stop = threading.Event()
    install_stop_handlers(stop)
    serve_dashboard(target, host=host, port=port, push_hz=max(10.0, push_hz), stop=stop)
    return 0


def cmd_foxglove(args: argparse.Namespace) -> int:
    from services.monitor.foxglove_bridge import serve_foxglove

    target = resolve_target(args)
    stop = threading.Event()
    install_stop_handlers(stop)
    serve_foxglove(target, host=args.host, port=args.port, max_rate=args.max_rate, stop=stop)
    return 0
