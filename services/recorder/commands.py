"""Control commands: their arguments (checked before anything acts) and the hand-over from the
runtime's control thread to the recorder's main loop, which owns all state."""

from __future__ import annotations

import logging
import queue
import re
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from fsd_common.messages import ControlReply, ControlRequest

log = logging.getLogger(__name__)

LABEL_RE = re.compile(r"[a-z0-9][a-z0-9-]*")
LABEL_MAX = 64
TEXT_MAX_BYTES = 4096  # operator, specimen, notes, a mark: a trial's words, not its data
CONTROL_WAIT_S = 5.0  # how long a control request waits for the main loop

# every control command's arguments and their types: anything else is refused before it acts
COMMAND_ARGS: dict[str, dict[str, type]] = {
    "start": {"label": str, "operator": str, "specimen": str, "notes": str, "force": bool, "include_replay": bool},
    "stop": {"outcome": str},
    "mark": {"text": str},
    "status": {},
}


class Refused(Exception):
    """A command that changes nothing, with the reason the user sees."""


def check_label(label: Any) -> str:
    if isinstance(label, str) and len(label) > LABEL_MAX:
        raise ValueError(f"label is {len(label)} characters long: at most {LABEL_MAX}")
    if not isinstance(label, str) or not LABEL_RE.fullmatch(label):
        raise ValueError(f"bad label {label!r}: labels match [a-z0-9][a-z0-9-]* (e.g. egg-point, freehand)")
    return label


def check_args(command: str, args: dict[str, Any]) -> None:
    """Raise Refused naming the first unknown or mistyped argument of `command`."""
    spec = COMMAND_ARGS[command]
    for key, value in args.items():
        want = spec.get(key)
        if want is None:
            known = ", ".join(spec) or "none"
            raise Refused(f"{command}: unknown argument {str(key)[:40]!r} (known: {known})")
        if type(value) is not want:
            raise Refused(f"{command}: {key} must be {'true or false' if want is bool else 'text'}")
        if want is str:
            try:
                check_text(f"{command} {key}", value)
            except ValueError as exc:
                raise Refused(str(exc)) from None


def check_text(name: str, value: Any) -> str:
    if not isinstance(value, str):
        raise ValueError(f"{name} must be text")
    size = len(value.encode("utf-8", "surrogatepass"))
    if size > TEXT_MAX_BYTES:
        raise ValueError(f"{name} is {size} bytes: at most {TEXT_MAX_BYTES} (put long notes in a file "
                         "and attach its name)")
    return value


@dataclass
class Pending:
    """A control command handed from the control thread to the main loop."""

    command: str
    args: dict[str, Any]
    done: threading.Event = field(default_factory=threading.Event)
    ok: bool = False
    error: str = ""
    result: dict[str, Any] = field(default_factory=dict)
    abandoned: bool = False  # the asker stopped waiting: what the command did must be undone
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def reply(self, result: dict[str, Any]) -> bool:
        """Deliver the answer; False when nobody waits for it any more (undo what was done)."""
        with self._lock:
            self.ok, self.result = True, result
            self.done.set()
            return not self.abandoned

    def refuse(self, error: str) -> None:
        self.ok, self.error = False, error
        self.done.set()

    def wait(self, timeout: float) -> bool:
        """The asker's side: True with an answer; False (and abandoned) after `timeout`."""
        if self.done.wait(timeout):
            return True
        with self._lock:
            if self.done.is_set():  # answered just now
                return True
            self.abandoned = True
            return False


# what runs a command on the main loop: (result, something to do after the reply) or Refused
CommandRunner = Callable[[str, dict[str, Any]], tuple[dict[str, Any], Callable[[], None] | None]]


class CommandDesk:
    """The control thread's side (`on_control`) and the main loop's side (`serve`) of the commands."""

    def __init__(self, stop: threading.Event) -> None:
        self.stop = stop
        self._q: queue.Queue[Pending] = queue.Queue()

    def on_control(self, req: ControlRequest) -> ControlReply:
        """Control thread: hand the command to the main loop and wait (briefly) for its answer."""
        if req.command not in COMMAND_ARGS:
            return ControlReply(ok=False, error=f"unknown command {req.command!r} (start, stop, mark, status)",
                                result={})
        if self.stop.is_set():
            return ControlReply(ok=False, error="the recorder is stopping", result={})
        p = Pending(req.command, dict(req.args))
        self._q.put(p)
        if not p.wait(CONTROL_WAIT_S):
            what = " (a start is undone if it completes later)" if req.command == "start" else ""
            return ControlReply(ok=False, error=f"the recorder did not answer within {CONTROL_WAIT_S:g} s "
                                f"(overloaded, or the catalog is locked?){what}", result={})
        return ControlReply(ok=p.ok, error=p.error, result=p.result)

    def serve(self, run: CommandRunner, unheard: Callable[[str], None], after_each: Callable[[], None]) -> None:
        """Main loop: run every waiting command. `unheard(command)` is called for a command whose
        asker gave up before the answer (a start must then be undone); `after_each` after each."""
        while True:
            try:
                p = self._q.get_nowait()
            except queue.Empty:
                return
            after: Callable[[], None] | None = None
            if p.abandoned:  # the asker gave up before we got to it: do nothing
                continue
            try:
                check_args(p.command, p.args)
                result, after = run(p.command, p.args)
                if not p.reply(result):
                    after = None
                    unheard(p.command)
            except Refused as exc:
                p.refuse(str(exc))
            except Exception as exc:
                log.exception("command %s failed", p.command)
                p.refuse(f"{type(exc).__name__}: {exc}")
            if after is not None:
                after()
            after_each()

    def refuse_all(self, why: str) -> None:
        while True:
            try:
                self._q.get_nowait().refuse(why)
            except queue.Empty:
                return
