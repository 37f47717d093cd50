"""Session launcher (`fsd up`): every service of a session as its own OS process, supervised.

Each service is started by exec (`python -m services.main run SERVICE --config ... --name ...`), never
forked from a process that holds a Zenoh session. The launcher merges their logs with a
`[service/name]` prefix, restarts a crashed service with exponential backoff, shows a compact status
from the services' health messages, and on stop sends SIGTERM to every process group and SIGKILL to
whatever is left after 2 s, so nothing is left behind.

    with Launcher("deploy/sessions/sim.yaml") as up:
        up.wait_alive()
        ...
"""

from __future__ import annotations

import collections
import contextlib
import fcntl
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from fsd_common.cli import set_from_signal
from fsd_common.config import SessionConfig, load_config
from fsd_common.errors import FsdError
from fsd_common.keys import Keys
from fsd_common.messages import Health
from fsd_common.registry import Registry
from services.registry import REGISTRY

log = logging.getLogger(__name__)

STOP_BUDGET_S = 2.0
# a service that has said "<service>/<name> stopped" (fsd_common.service, after closing its session)
# is ending its process, not hanging: on a loaded machine that may take longer than the budget, so
# it gets this much more before it is killed (a hung one is killed at the budget, as before)
EXITING_GRACE_S = 3.0
STOPPED_SUFFIX = " stopped"
BACKOFF_START_S = 0.5
BACKOFF_MAX_S = 15.0
STABLE_AFTER_S = 30.0  # a service that ran this long gets its backoff reset
MAX_QUICK_RESTARTS = 3  # restarts without ever running STABLE_AFTER_S: the failure is deterministic
EXIT_CONFIG_ERROR = 2   # what `fsd run` exits with on a bad config: restarting cannot help


@dataclass
class ProcSpec:
    service: str
    name: str

    @property
    def label(self) -> str:
        return self.service if self.name == self.service else f"{self.service}/{self.name}"


@dataclass
class Child:
    spec: ProcSpec
    proc: subprocess.Popen[bytes] | None = None
    started: float = 0.0
    restarts: int = 0
    backoff: float = BACKOFF_START_S
    next_start: float = 0.0
    reader: threading.Thread | None = None
    exit_codes: list[int] = field(default_factory=list)
    last_lines: collections.deque[str] = field(default_factory=lambda: collections.deque(maxlen=20))
    quick_restarts: int = 0
    said_stopped: bool = False  # its runtime logged "<service>/<name> stopped": it is exiting


def plan(cfg: SessionConfig, *, router: bool = True, registry: Registry = REGISTRY) -> list[ProcSpec]:
    """Which processes a session needs, in start order (the registry's order of services)."""
    return [ProcSpec(entry.name, name) for entry in registry.services
            if router or entry.name != "router" for name in entry.instances(cfg)]


class Launcher:
    def __init__(self, config_path: str | os.PathLike[str], *, router: bool = True, quiet: bool = False,
                 out: IO[str] | None = None, restart: bool = True, status_every_s: float = 0.0,
                 lock: IO[str] | None = None) -> None:
        """`lock`: the session's lock, already taken (`take_session_lock`, by a caller that must know
        before anything else that the session is free, as `fsd demo` does); the launcher then holds
        it and releases it on stop."""
        self.cfg = load_config(config_path, REGISTRY.sections)
        self.config_path = self.cfg.path  # the file it came from (the default: where it was found)
        self.specs = plan(self.cfg, router=router)
        self.children = [Child(s) for s in self.specs]
        self.quiet = quiet
        self.out = out or sys.stdout
        self.restart = restart
        self.status_every_s = status_every_s
        self.keys = Keys(self.cfg.session)
        self.health: dict[str, Health] = {}
        self.alive: set[str] = set()
        self._stopping = threading.Event()
        self._out_lock = threading.Lock()
        self._supervisor: threading.Thread | None = None
        self._session: Any = None
        self.failed: str | None = None  # why the supervisor gave up on the session
        self.gave_up = threading.Event()
        self.output_closed = threading.Event()
        self.ended = threading.Event()  # any reason to end the session: a signal, gave_up, output_closed
        self._lock_file: IO[str] | None = lock
        # children watch the read end; only we hold the write end, so our death (even SIGKILL) is EOF
        self._life_r, self._life_w = os.pipe()

    # --- lifecycle --------------------------------------------------------------------------------

    def __enter__(self) -> Launcher:
        self.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    def start(self) -> None:
        self._take_session_lock()
        try:
            self._check_router_free()
        except FsdError:
            self._release_session_lock()
            raise
        for child in self.children:
            self._spawn(child)
            if child.spec.service == "router":
                self._wait_router()
        self._open_status_session()
        self._supervisor = threading.Thread(target=self._supervise, name="launcher", daemon=True)
        self._supervisor.start()

    def stop(self) -> None:
        """SIGTERM everything (router last), SIGKILL what is left after the 2 s budget."""
        if self._stopping.is_set():
            return
        self._stopping.set()
        if self._supervisor is not None:
            self._supervisor.join(timeout=0.5)
        if self._session is not None:
            try:
                self._session.close()
            except Exception as exc:
                log.debug("status session close: %s", exc)
            self._session = None
        deadline = time.monotonic() + STOP_BUDGET_S
        services = [c for c in self.children if c.spec.service != "router"]
        routers = [c for c in self.children if c.spec.service == "router"]
        self._terminate(services, deadline - 0.8)
        self._terminate(routers, deadline - 0.2)
        for c in self.children:
            if c.proc is not None and c.proc.poll() is None:
                self._signal(c, signal.SIGKILL)
        for c in self.children:
            if c.proc is not None:
                try:  # SIGKILL cannot be refused, but a loaded machine may take a while to reap
                    c.proc.wait(timeout=5.0)
                except subprocess.TimeoutExpired:
                    self._notice(f"[launcher] {c.spec.label} (pid {c.proc.pid}) survived SIGKILL for 5 s")
        for c in self.children:
            if c.reader is not None:
                c.reader.join(timeout=0.5)
        self._release_session_lock()
        for fd in (self._life_w, self._life_r):
            with contextlib.suppress(OSError):
                os.close(fd)

    # --- one session, one set of services ---------------------------------------------------------

    def lock_path(self) -> Path:
        return session_lock_path(self.cfg.session)

    def _take_session_lock(self) -> None:
        if self._lock_file is None:
            self._lock_file = take_session_lock(self.cfg.session)
        self._write_lock()

    def _write_lock(self) -> None:
        if self._lock_file is None:
            return
        pids = " ".join(str(p) for p in self.pids())
        self._lock_file.seek(0)
        self._lock_file.truncate()
        self._lock_file.write(f"launcher pid {os.getpid()}, config {self.config_path}"
                              + (f", service pids {pids}" if pids else ""))
        self._lock_file.flush()

    def _release_session_lock(self) -> None:
        if self._lock_file is not None:
            release_session_lock(self._lock_file)
            self._lock_file = None

    def _router_listening(self) -> bool:
        host, port = self.cfg.router.split("/", 1)[1].rsplit(":", 1)
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=0.2):
                return True
        except OSError:
            return False

    def _check_router_free(self) -> None:
        """A router of ours must not start where one already listens (an orphaned session)."""
        if any(c.spec.service == "router" for c in self.children) and self._router_listening():
            raise FsdError(f"something already listens on the session's router endpoint {self.cfg.router}: "
                           "another session (or its leftover router) is running; stop it first")

    def _terminate(self, children: list[Child], until: float) -> None:
        for c in children:
            if c.proc is not None and c.proc.poll() is None:
                self._signal(c, signal.SIGTERM)
        for c in children:
            if c.proc is None:
                continue
            try:
                c.proc.wait(timeout=max(0.0, until - time.monotonic()))
            except subprocess.TimeoutExpired:
                if not c.said_stopped:
                    self._notice(f"[launcher] {c.spec.label} did not stop in time; killing it")
                    continue
                try:  # it stopped and is exiting: a loaded machine, not a hang (EXITING_GRACE_S)
                    c.proc.wait(timeout=EXITING_GRACE_S)
                except subprocess.TimeoutExpired:
                    self._notice(f"[launcher] {c.spec.label} stopped but did not exit within "
                                 f"{EXITING_GRACE_S:g} s more; killing it")

    @staticmethod
    def _signal(c: Child, sig: int) -> None:
        assert c.proc is not None
        with contextlib.suppress(ProcessLookupError):
            os.killpg(c.proc.pid, sig)

    # --- processes --------------------------------------------------------------------------------

    def command(self, spec: ProcSpec) -> list[str]:
        return [sys.executable, "-m", "services.main", "run", spec.service, "--config", self.config_path,
                "--name", spec.name]

    def _spawn(self, child: Child) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1", FSD_PARENT_FD=str(self._life_r))
        child.proc = subprocess.Popen(
            self.command(child.spec), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            env=env, start_new_session=True,  # own process group: Ctrl-C reaches the launcher only
            pass_fds=(self._life_r,),
        )
        child.started = time.monotonic()
        child.said_stopped = False
        self._write_lock()
        child.reader = threading.Thread(target=self._pump, args=(child, child.proc.stdout), daemon=True)
        child.reader.start()

    def _pump(self, child: Child, stream: IO[bytes] | None) -> None:
        if stream is None:
            return
        prefix = f"[{child.spec.label}] "
        stopped = f"{child.spec.service}/{child.spec.name}{STOPPED_SUFFIX}"
        for raw in iter(stream.readline, b""):
            line = raw.decode("utf-8", "replace").rstrip()
            child.last_lines.append(line)
            if line.endswith(stopped):
                child.said_stopped = True
            if not self.quiet:
                self._emit(prefix + line)
        stream.close()

    def _notice(self, line: str) -> None:
        """Launcher messages: shown with the service logs, or only logged when quiet."""
        if self.quiet:
            log.info("%s", line)
        else:
            self._emit(line)

    def _emit(self, line: str) -> None:
        if self.output_closed.is_set():
            return
        with self._out_lock:
            try:
                print(line, file=self.out, flush=True)
            except (BrokenPipeError, ValueError, OSError):
                # `fsd up | head -1`, a closed terminal: nobody reads us any more, so stop the session
                self.output_closed.set()
                self.ended.set()

    def _wait_router(self, timeout: float = 10.0) -> None:
        deadline = time.monotonic() + timeout
        router = self.children[0]
        while time.monotonic() < deadline:
            if router.proc is not None and router.proc.poll() is not None:
                raise FsdError(f"the router exited with status {router.proc.returncode} (is {self.cfg.router} in use?)")
            if self._router_listening():
                return
            time.sleep(0.05)
        raise FsdError(f"the router did not listen on {self.cfg.router} within {timeout:g} s")

    def _supervise(self) -> None:
        last_status = time.monotonic()
        while not self._stopping.wait(0.1):
            now = time.monotonic()
            for c in self.children:
                if c.proc is None:
                    if now >= c.next_start:
                        self._spawn(c)
                    continue
                rc = c.proc.poll()
                if rc is None:
                    continue
                c.exit_codes.append(rc)
                c.proc = None
                if not self.restart:
                    self._notice(f"[launcher] {c.spec.label} exited with status {rc}")
                    c.next_start = float("inf")
                    continue
                stable = now - c.started > STABLE_AFTER_S
                if stable:
                    c.backoff = BACKOFF_START_S
                    c.quick_restarts = 0
                else:
                    c.quick_restarts += 1
                if rc == EXIT_CONFIG_ERROR or c.quick_restarts > MAX_QUICK_RESTARTS:
                    self._give_up(c, rc)
                    return
                c.restarts += 1
                c.next_start = now + c.backoff
                self._notice(f"[launcher] {c.spec.label} exited with status {rc}; "
                             f"restart {c.restarts} in {c.backoff:.1f} s")
                c.backoff = min(c.backoff * 2, BACKOFF_MAX_S)
            if self.status_every_s and now - last_status >= self.status_every_s:
                last_status = now
                self._emit("[status] " + self.status_line())

    def _give_up(self, c: Child, rc: int) -> None:
        if c.reader is not None:
            c.reader.join(timeout=1.0)  # its last words
        last = next((ln for ln in reversed(c.last_lines) if ln.strip()), "")
        why = "a configuration error" if rc == EXIT_CONFIG_ERROR else f"{c.quick_restarts} restarts in a row"
        self.failed = (f"{c.spec.label} exited with status {rc} ({why}); not restarting it"
                       + (f": {last}" if last else ""))
        self._notice(f"[launcher] {self.failed}")
        self.gave_up.set()
        self.ended.set()

    # --- status -----------------------------------------------------------------------------------

    def _open_status_session(self) -> None:
        from fsd_common.zsession import open_session

        try:
            self._session = open_session(self.cfg, timeout_s=5.0)
        except FsdError as exc:
            self._notice(f"[launcher] no live status: {exc}")
            return
        s = self._session
        s.declare_subscriber(self.keys.health(), self._on_health)
        s.liveliness().declare_subscriber(self.keys.alive(), self._on_alive, history=True)

    def _on_health(self, sample: Any) -> None:
        try:
            h = Health.decode(sample.payload.to_bytes())
        except Exception:
            return
        self.health[f"{h.service}/{h.name}"] = h

    def _on_alive(self, sample: Any) -> None:
        parts = str(sample.key_expr).split("/")
        label = "/".join(parts[-2:])
        import zenoh

        if sample.kind == zenoh.SampleKind.PUT:
            self.alive.add(label)
        else:
            self.alive.discard(label)

    def wait_alive(self, timeout: float = 20.0, abort: threading.Event | None = None) -> None:
        """Block until every planned service holds its liveliness token (or `abort` is set)."""
        want = {f"{s.service}/{s.name}" for s in self.specs}
        deadline = time.monotonic() + timeout
        while not want <= self.alive:
            if abort is not None and abort.is_set():
                raise FsdError(self.failed or "the session is stopping")
            if time.monotonic() > deadline:
                missing = ", ".join(sorted(want - self.alive))
                raise FsdError(f"services not alive after {timeout:g} s: {missing}")
            time.sleep(0.05)

    def status_line(self) -> str:
        parts = []
        for s in self.specs:
            key = f"{s.service}/{s.name}"
            alive = key in self.alive
            h = self.health.get(key)
            text = s.label + (" up" if alive else " DOWN")
            if h is not None:
                text += f" {h.state}"
                if h.rate_hz:
                    text += f" {h.rate_hz:.0f}Hz"
                lost = h.counters.get("lost", 0) + h.counters.get("overflow", 0)
                if lost:
                    text += f" lost={lost}"
            parts.append(text)
        return " | ".join(parts)

    def restarts(self) -> dict[str, int]:
        return {c.spec.label: c.restarts for c in self.children}

    def pids(self) -> list[int]:
        return [c.proc.pid for c in self.children if c.proc is not None]


def session_lock_path(session: str) -> Path:
    """Where `fsd up` locks a session: per user, outside data_dir (which may be read-only)."""
    base = os.environ.get("XDG_RUNTIME_DIR") or f"/tmp/fsd-{os.getuid()}"
    return Path(base) / "fsd" / f"{session}.lock"


def take_session_lock(session: str, holder: str = "") -> IO[str]:
    """The session's lock (an flock held as long as the returned file is open), or FsdError naming
    who holds it. `holder` is written into it until a launcher writes its pids there."""
    path = session_lock_path(session)
    path.parent.mkdir(parents=True, exist_ok=True)
    f = open(path, "a+")  # noqa: SIM115 - held for the launcher's life
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        who = f.read().strip() or "unknown"
        f.close()
        raise FsdError(f"session {session!r} is already up ({who}; lock {path}): "
                       "stop it first (Ctrl-C in its terminal, or kill that launcher pid)") from None
    if holder:
        f.seek(0)
        f.truncate()
        f.write(holder)
        f.flush()
    return f


def release_session_lock(lock: IO[str]) -> None:
    """Give back a lock of `take_session_lock` that no launcher took over."""
    with contextlib.suppress(OSError):
        lock.truncate(0)
    lock.close()  # closing drops the flock


def up(config_path: str, *, duration_s: float | None = None, status_every_s: float = 5.0,
       router: bool = True) -> int:
    """`fsd up`: run a session until Ctrl-C, SIGTERM, SIGHUP or a closed stdout (or `duration_s`).

    Exit status: 0 after a requested stop; 1 when the session could not start or a service kept
    failing (its last error is printed)."""
    launcher = Launcher(config_path, router=router, status_every_s=status_every_s)

    def on_signal(signum: int, frame: Any) -> None:
        set_from_signal(launcher.ended)

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, on_signal)
    say = launcher._emit
    where = Path(launcher.cfg.data_dir).resolve()
    say(f"fsd up: session {launcher.cfg.session!r} from {launcher.config_path} (data under {where})")
    say("fsd up: starting " + ", ".join(s.label for s in launcher.specs))
    try:
        launcher.start()
    except FsdError as exc:
        launcher.stop()
        print(f"fsd up: refused: {exc}", file=sys.stderr, flush=True)
        return 1
    t0 = time.monotonic()
    try:
        try:
            launcher.wait_alive(timeout=30.0 if duration_s is None else max(1.0, min(30.0, duration_s)),
                                abort=launcher.ended)
            say("fsd up: all services alive; Ctrl-C stops the session")
        except FsdError as exc:
            say(f"fsd up: {exc}")
        deadline = None if duration_s is None else t0 + duration_s
        while not launcher.ended.is_set():
            if deadline is not None and time.monotonic() >= deadline:
                break
            launcher.ended.wait(0.1)
    finally:
        say("fsd up: stopping")
        launcher.stop()
        say("fsd up: stopped; restarts: " + ", ".join(f"{k}={v}" for k, v in launcher.restarts().items()))
    if launcher.output_closed.is_set():
        _quiet_stdout()
    if launcher.failed:
        print(f"fsd up: {launcher.failed}", file=sys.stderr, flush=True)
        return 1
    return 0


def _quiet_stdout() -> None:
    """Point stdout at /dev/null so the interpreter's final flush cannot raise on a closed pipe."""
    with contextlib.suppress(OSError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
