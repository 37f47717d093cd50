"""`fsd calibrate push ARTIFACT` and `fsd calibrate current`: putting an artifact in force.

A pushed artifact that the compensator accepted also becomes the session's current calibration:
the file the compensator loads at start and watches (`compensator.artifact`, default
`<data_dir>/<session>/calibration/current.fsdcal`), replaced atomically, with a copy kept as
`<dir>/history/<UTC time>-<id>.fsdcal` (never overwritten). The compensator's watcher then sees
a new file with the artifact it already uses and keeps it (no swap, so a re-zero offset or a
re-zero in progress stays). A refused artifact, or one that never reached the compensator, is not
installed; `--install-only` installs without the compensator, after the checks it would make.
Exit status 1 when the compensator refuses.
"""

from __future__ import annotations

import argparse
import os
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from fsd_common.cli import Target, add_session_args, resolve_target
from fsd_common.control import call
from fsd_common.errors import CalibrationError, ConfigError, ControlError, FsdError
from fsd_common.files import write_atomic
from services.compensator.service import SERVICE  # the compensator's control key

HISTORY = "history"


def add_push_parser(calibrate_subparsers: Any) -> argparse.ArgumentParser:
    """Add `push ARTIFACT` to the `fsd calibrate` group (called by services/calibration/cli.py)."""
    p = calibrate_subparsers.add_parser(
        "push", help="send an artifact to the running compensator (validated there before it is swapped in) "
                     "and, once it is accepted, install it as the session's current calibration",
        description="Send an artifact to the running compensator, which validates it and swaps it in "
                    "between two samples. Once it is accepted it is also installed as the session's current "
                    "calibration (compensator.artifact, default <data_dir>/<session>/calibration/"
                    "current.fsdcal; a copy goes to history/), so the next `fsd up` starts with it. "
                    "A refused artifact, or one that did not reach the compensator, is not installed.")
    p.add_argument("artifact", help="the .fsdcal file")
    add_session_args(p)
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the compensator")
    p.add_argument("--no-local-check", action="store_true", help="send without loading it here first")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--install-only", action="store_true",
                      help="do not contact the compensator: check the artifact here as the compensator would "
                           "(with the session's compensator settings) and install it as the session's current "
                           "calibration; a running compensator loads it from that file, a stopped one at start")
    mode.add_argument("--no-install", action="store_true",
                      help="only hot-load it into the running compensator; the session's current calibration "
                           "(what the next start loads) stays as it is")
    p.set_defaults(func=cmd_push)
    return p


def add_current_parser(calibrate_subparsers: Any) -> argparse.ArgumentParser:
    """Add `current` to the `fsd calibrate` group."""
    p = calibrate_subparsers.add_parser(
        "current", help="the session's installed calibration and the one the live compensator uses, "
                        "and whether they agree")
    add_session_args(p)
    p.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for the compensator's answer")
    p.set_defaults(func=cmd_current)
    return p


def current_path(target: Target) -> Path | None:
    """The file the session's compensator loads and watches (None without a session file here)."""
    if target.cfg is None:
        return None
    from services.compensator.config import Settings

    return Settings.from_config(target.cfg).artifact


def install_artifact(data: bytes, art_id: str, current: Path) -> Path:
    """Make `data` the current calibration: first a copy `<dir>/history/<UTC time>-<id>.fsdcal`
    (a new name for every install, never overwritten), then `current` replaced atomically (a
    temporary file in its directory, fsync, os.replace, fsync of the directory). Returns the copy."""
    history = current.parent / HISTORY
    history.mkdir(parents=True, exist_ok=True)
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S.%fZ")
    for n in range(1000):
        kept = history / (f"{stamp}-{art_id}.fsdcal" if n == 0 else f"{stamp}-{n}-{art_id}.fsdcal")
        try:
            write_atomic(kept, data, replace=False, sync_dir=True)  # a history file is never replaced
            break
        except FileExistsError:
            continue
    else:
        raise FsdError(f"no free name for a history copy in {history}")
    write_atomic(current, data, sync_dir=True)
    return kept


def history_of(current: Path) -> list[Path]:
    """Installed artifacts, oldest first (the compensator's own `history/<id>.fsdcal` copies aside)."""
    history = current.parent / HISTORY
    if not history.is_dir():
        return []
    return sorted(p for p in history.glob("*-*.fsdcal") if not p.name.startswith("."))


def _check_like_the_compensator(art: Any, target: Target) -> None:
    """What the compensator checks before it swaps an artifact in, with this session's settings."""
    from fsd_common.compensation.pipeline import Limits, check_artifact
    from services.compensator.config import Settings

    assert target.cfg is not None
    s = Settings.from_config(target.cfg)
    check_artifact(art, s.drill_sensor, Limits(s.overload_force_n, s.overload_torque_nm, s.overload_fraction))


# --- fsd calibrate push -------------------------------------------------------------------------------


def cmd_push(args: argparse.Namespace) -> int:
    from fsd_common.calibration.artifact import load_artifact

    path = Path(args.artifact)
    if args.install_only and args.no_local_check:
        raise ConfigError("<command line>", "--no-local-check",
                          "not with --install-only: an artifact is installed only after the full check")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FsdError(f"{path}: cannot read: {exc.strerror or exc}") from None
    art = None
    if not args.no_local_check:
        try:
            art = load_artifact(data)
        except CalibrationError as exc:
            raise CalibrationError(f"{path}: {exc} (not sent)") from None
    target = resolve_target(args)
    current = None if args.no_install else current_path(target)
    if args.install_only:
        return _install_only(path, data, art, target, current)
    try:
        session = target.open()
    except FsdError as exc:
        raise FsdError(f"{exc}; {path} not sent and not installed ({_install_only_hint(current)})") from None
    with session as s:
        try:
            result = call(s, target.keys, SERVICE, "push", data=data, timeout_s=args.timeout)
        except ControlError as exc:
            if str(exc).startswith("no reply"):
                raise FsdError(f"{exc}; {path} not installed ({_install_only_hint(current)})") from None
            raise  # refused: the reason is the compensator's, and nothing is installed
    used = result.get("calibration")
    if current is None:
        why = "--no-install" if args.no_install else "no session file here to find it (--config)"
        print(f"compensator now uses {used} ({path}); not installed as the session's current calibration ({why})")
        return 0
    if art is None:  # --no-local-check: the compensator has accepted it, so it loads
        art = load_artifact(data)
    try:
        kept = install_artifact(data, art.id, current)
    except OSError as exc:
        raise FsdError(f"compensator now uses {used} ({path}), but installing it as the session's current "
                       f"calibration {current} failed: {exc.strerror or exc}; the next start loads the old "
                       "one") from None
    print(f"compensator now uses {used} ({path}); installed as the session's current calibration {current} "
          f"(copy: {kept.name})")
    return 0


def _install_only_hint(current: Path | None) -> str:
    if current is None:
        return "the compensator was not reached"
    return "the compensator was not reached; --install-only installs it for the compensator's next start"


def _install_only(path: Path, data: bytes, art: Any, target: Target, current: Path | None) -> int:
    if current is None:
        raise ConfigError("<command line>", "--install-only",
                          "needs the session file (--config): the current calibration is a file of the session")
    try:
        _check_like_the_compensator(art, target)
    except CalibrationError as exc:
        raise CalibrationError(f"{path}: refused: {exc} (not installed)") from None
    try:
        kept = install_artifact(data, art.id, current)
    except OSError as exc:
        raise FsdError(f"{current}: cannot install: {exc.strerror or exc}") from None
    print(f"installed {art.id} ({path}) as the session's current calibration {current} (copy: {kept.name}); "
          "the compensator was not contacted: a running one loads it from that file, a stopped one at start")
    return 0


# --- fsd calibrate current --------------------------------------------------------------------------


def cmd_current(args: argparse.Namespace) -> int:
    """Installed (the file's manifest) and live (the compensator's status), and whether they agree.
    Exit 0 whatever the answer; a missing file or an unreachable compensator is one line each."""
    from fsd_common.calibration.artifact import load_artifact

    target = resolve_target(args)
    current = current_path(target)
    installed = None
    if current is None:
        print("installed: unknown here (no session file: --config names it)")
    elif not current.exists():
        print(f"installed: nothing at {current} (`fsd calibrate push ARTIFACT` installs one)")
    else:
        try:
            installed = load_artifact(current)
        except CalibrationError as exc:
            print(f"installed: {current} is not a usable artifact: {exc}")
        else:
            print(f"installed: {current}")
            print(f"  calibration {installed.id}, created {installed.created}")
            print(f"  models: {_models(installed.info().get('models') or {})}")
            hist = history_of(current)
            if hist:
                n = len(hist)
                print(f"  history: {n} install{'s' if n != 1 else ''} in {hist[-1].parent} (newest {hist[-1].name})")
    live = _live_status(target, args.timeout)
    if isinstance(live, str):
        print(f"live: compensator not reachable ({live})")
        return 0
    used = live.get("calibration") or ""
    if used:
        print(f"live: compensator uses {used} (state {live.get('state')}, from {live.get('source') or '?'}"
              f"{_loaded_at(live.get('loaded_at'))})")
    else:
        print(f"live: compensator uses no calibration (state {live.get('state')})")
    watched = live.get("watch_path") or ""
    if current is not None and watched and os.path.abspath(watched) != os.path.abspath(current):
        print(f"note: the compensator watches {watched}, not {current} (another session file?)")
    if installed is not None:
        if used == installed.id:
            print("they agree")
        else:
            print(f"they differ: the compensator uses {used or 'none'}, the next start loads {installed.id} "
                  f"from {current}")
    return 0


def _live_status(target: Target, timeout_s: float) -> dict[str, Any] | str:
    """The compensator's status reply, or why there is none (one line)."""
    try:
        with target.open(timeout_s=timeout_s) as s:
            return call(s, target.keys, SERVICE, "status", timeout_s=timeout_s)
    except ConfigError:
        raise  # a bad credentials file is the user's to fix (exit 2), not an absent compensator
    except FsdError as exc:
        return str(exc).split("; ")[0]


def _loaded_at(ns: Any) -> str:
    if not isinstance(ns, int) or ns <= 0:
        return ""
    return ", loaded " + datetime.fromtimestamp(ns / 1e9, UTC).isoformat(timespec="seconds")


def _models(models: dict[str, Any]) -> str:
    parts = []
    for sensor, m in (models.get("tool_weight") or {}).items():
        kind = m.get("kind") or "?"
        degree = f" degree {m['degree']}" if m.get("degree") is not None else ""
        parts.append(f"tool weight {sensor}: {kind}{degree}")
    hf = models.get("hand_force")
    if hf:
        parts.append(f"hand force: {hf.get('variant')} {hf.get('model')}")
    else:
        parts.append("hand force: none")
    return "; ".join(parts)
