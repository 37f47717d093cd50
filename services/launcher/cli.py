"""`fsd up [SESSION.yaml]`: start a whole session on this machine; `fsd init [PATH]`: a session
file of your own to edit, from one that ships with fsd."""

from __future__ import annotations

import argparse
import os
import re
from pathlib import Path
from typing import Any

from fsd_common.config import DEFAULT_SESSION_FILE
from fsd_common.errors import FsdError
from fsd_common.files import write_atomic
from services.registry import REGISTRY

DEFAULT_HELP = (f"session YAML (default: {DEFAULT_SESSION_FILE} when it exists here, as in the repository; "
                "anywhere else the simulated session installed with fsd, data under ~/fsd-data)")
INIT_DEFAULT = "session.yaml"


def register(sub: Any) -> None:
    p = sub.add_parser("up", help="start every service of a session (router, simulator, bridges, ...)")
    p.add_argument("session_file", nargs="?", default=DEFAULT_SESSION_FILE, help=DEFAULT_HELP)
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--status-every", type=float, default=5.0, help="seconds between status lines (0: none)")
    p.add_argument("--no-router", action="store_true", help="the session's router runs elsewhere")
    p.set_defaults(func=_up)

    i = sub.add_parser("init", help="write a commented session file to edit (from the simulated or the lab session)",
                       description="Write a session file of your own, a commented copy of a session that ships "
                                   "with fsd, to edit and then run with `fsd up PATH`.")
    i.add_argument("path", nargs="?", default=INIT_DEFAULT,
                   help=f"the file to write (default: ./{INIT_DEFAULT}; a directory: {INIT_DEFAULT} in it)")
    i.add_argument("--lab", action="store_true",
                   help="start from the lab rig (deploy/sessions/lab.yaml: real Net F/T boxes, REMS over "
                        "rosbridge) instead of the simulated rig (deploy/sessions/sim.yaml)")
    i.add_argument("--force", action="store_true", help="replace the file if it exists")
    i.set_defaults(func=_init)


def _up(args: argparse.Namespace) -> int:
    from services.launcher import up

    return up(args.session_file, duration_s=args.duration, status_every_s=args.status_every,
              router=not args.no_router)


# --- fsd init -------------------------------------------------------------------------------------

# keys of a session file whose value is a file; relative values are relative to the session file
_FILE_KEYS = ("router_config", "credentials")


def _init(args: argparse.Namespace) -> int:
    from fsd_common.config import load_config, packaged_session

    target = Path(args.path).expanduser()
    if target.is_dir():
        target = target / INIT_DEFAULT
    if target.exists() and not args.force:
        raise FsdError(f"{target} exists; not overwritten (--force replaces it)")
    name = "lab" if args.lab else "sim"
    template = packaged_session(name)
    try:
        text = template.read_text()
    except OSError as exc:
        raise FsdError(f"the {name} session that ships with fsd is missing ({template}: "
                       f"{exc.strerror or exc}): reinstall fsd") from None
    out, notes = session_text(text, template, target, name)
    target.parent.mkdir(parents=True, exist_ok=True)
    _write(target, out, replace=args.force)
    load_config(target, REGISTRY.sections)  # what `fsd up` will read: a ConfigError here is a bug of the template
    print(f"wrote {target} (from the {name} session of fsd): edit it, then `fsd up {target}`")
    for note in notes:
        print(f"  {note}")
    return 0


def session_text(text: str, template: Path, target: Path, name: str) -> tuple[str, list[str]]:
    """The template's text with a header, and with its paths made to mean the same from `target`:
    a relative data_dir of the simulated session goes under ~ (as when it runs as fsd's default
    session) and a relative file (zenoh.router_config, zenoh.credentials) becomes absolute."""
    notes: list[str] = []
    lines = text.splitlines()
    for n, line in enumerate(lines):
        m = re.match(r"^(?P<key>data_dir):(?P<sp>\s*)(?P<value>[^\s#]+)(?P<rest>.*)$", line)
        if m and not _absolute(m["value"]):
            value = "~/" + os.path.normpath(m["value"])
            lines[n] = f"data_dir:{m['sp']}{value}{m['rest']}"
            notes.append(f"data_dir: {value} (trials and calibrations go there; change it per experiment)")
            continue
        m = re.match(r"^(?P<ind>\s+)(?P<key>\w+):(?P<sp>\s*)(?P<value>[^\s#]+)(?P<rest>.*)$", line)
        if m and m["key"] in _FILE_KEYS and not _absolute(m["value"]):
            value = str((template.parent / m["value"]).resolve())
            lines[n] = f"{m['ind']}{m['key']}:{m['sp']}{value}{m['rest']}"
            notes.append(f"zenoh.{m['key']}: {value} is fsd's example; for a real lab copy it (and its users.txt, "
                         "see docs/remote.md) to a directory of yours and point here at the copy")
    header = [
        f"# A session file written by `fsd init{' --lab' if name == 'lab' else ''}` from fsd's "
        f"deploy/sessions/{name}.yaml.",
        f"# Edit it, then start the session with `fsd up {target.name}`; a bad key or value stops `fsd up`",
        "# (exit 2) with the file, the key and the reason before anything starts. Only `session`,",
        "# `zenoh.router` and each sensor's `address` are required; every other key has a default.",
        "# The session name goes into every key expression and trial path. Relative paths: data_dir and",
        "# compensator.artifact from the directory fsd runs in; zenoh.router_config and zenoh.credentials",
        "# from there, else from this file's directory.",
        "",
    ]
    return "\n".join(header + lines) + "\n", notes


def _absolute(value: str) -> bool:
    v = value.strip("'\"")
    return not v or v.startswith(("/", "~"))


def _write(path: Path, text: str, *, replace: bool) -> None:
    """Create `path` (never over an existing file unless `replace`), in one piece."""
    try:
        write_atomic(path, text.encode(), replace=replace)
    except FileExistsError:
        raise FsdError(f"{path} exists; not overwritten (--force replaces it)") from None
    except OSError as exc:
        raise FsdError(f"{path}: cannot write: {exc.strerror or exc}") from None
