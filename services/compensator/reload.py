"""Hot reload: an artifact loaded and checked in slices, then swapped in between two samples.

A pushed or watched artifact becomes a `_Job`: a generator of 12-16 slices, most of 0.1-0.5 ms
(decoding, each model, the probes, the batch check; fsd_common.steps). The worker runs a slice
after a batch of samples that emptied its ring (at most one per `SLICE_EVERY_S`; at least one per
`SLICE_FORCED_S` through a backlog); with no stream, the installing thread runs them. Why: as one
~5 ms burst on the control thread, a reload added up to ~1.8 ms to the samples around it on the
busy 2-core VM (p99); sliced, 0.6-1.0 ms (docs/compensator.md, Speed).

A validated artifact is handed to the worker as a `_Swap` (`hand_over`), which puts it in force
before its next batch; with no stream, `swap_now` does it under the worker's lock.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from collections.abc import Callable, Generator, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from fsd_common.compensation.pipeline import (
    ArtifactLike,
    Limits,
    batch_consistent_steps,
    check_artifact_steps,
    has_batch,
)
from fsd_common.errors import CalibrationError
from fsd_common.files import write_atomic
from fsd_common.steps import drive
from services.compensator.state import Counters

log = logging.getLogger(__name__)

Loader = Callable[[bytes], ArtifactLike]  # a whole load in one call (on the installing thread)

SLICE_EVERY_S = 0.0005  # reload slices at most this often: spread out, not one burst of CPU
SLICE_FORCED_S = 0.005  # ... and at least this often while samples keep waiting (a backlog)
IDLE_S = 0.02  # no tip published for this long: no stream; the installing thread runs the slices


def default_load_steps(data: bytes) -> Generator[None, None, ArtifactLike]:
    """fsd_common.calibration.artifact.load_steps (validates fully; raises CalibrationError)."""
    try:
        from fsd_common.calibration.artifact import load_steps
    except ImportError as exc:
        raise CalibrationError(f"calibration artifacts cannot be read here: {exc}") from None
    return (yield from load_steps(data))


@contextlib.contextmanager
def _refusing() -> Iterator[None]:
    """Whatever a loader raises refuses the artifact (CalibrationError); it never kills the caller."""
    try:
        yield
    except CalibrationError:
        raise
    except Exception as exc:
        raise CalibrationError(f"{type(exc).__name__}: {exc}") from None


@dataclass
class _Swap:
    artifact: ArtifactLike
    source: str
    path: str
    batch: bool
    done: threading.Event = field(default_factory=threading.Event)
    old_id: str = ""  # what it replaced (set by the swap)
    offset_cleared: bool = False  # the replaced calibration had a re-zero offset


@dataclass
class _Job:
    """A hot reload being prepared: `steps` yields between slices and returns (artifact, batch ok).
    Whoever holds `lock` runs the next slice (the worker, or the installing thread with no stream)."""

    steps: Generator[None, None, tuple[ArtifactLike, bool]]
    lock: threading.Lock = field(default_factory=threading.Lock)
    done: threading.Event = field(default_factory=threading.Event)
    result: tuple[ArtifactLike, bool] | None = None
    error: CalibrationError | None = None
    last_slice: float = field(default_factory=time.monotonic)


class Reloader:
    """Loads, checks and installs artifacts (push, file watch, start); keeps a copy of each one put
    in force. Talks to the worker only through `hand_over(swap)` and `swap_now(swap)`, and reads
    the artifact in force through `current_id()`; counts in the service's `Counters`."""

    def __init__(self, *, artifact_path: Path, drill_sensor: str, limits: Limits, loader: Loader | None,
                 stop: threading.Event, counters: Counters, current_id: Callable[[], str],
                 hand_over: Callable[[_Swap], None], swap_now: Callable[[_Swap], None],
                 announce: Callable[[_Swap], None], refused_status: Callable[[], None]) -> None:
        self.artifact_path = artifact_path
        self.drill_sensor = drill_sensor
        self.limits = limits
        self.loader = loader  # None: artifacts load in slices (default_load_steps)
        self.stop = stop
        self.counters = counters  # refused, reload_slices counted here; published read
        self._current_id = current_id
        self._hand_over = hand_over
        self._swap_now = swap_now
        self._announce = announce
        self._refused_status = refused_status
        self.job: _Job | None = None  # the reload being prepared, for the worker to run slices of
        self.last_refusal = ""
        self.refused_at = 0
        self.file_sig: tuple[int, int, int] | None = None
        self._load_lock = threading.Lock()

    # --- preparing ---------------------------------------------------------------------------------

    def _prepare(self, data: bytes) -> Generator[None, None, tuple[ArtifactLike, bool]]:
        """Load and fully check an artifact, in slices; returns it and whether its batch evaluators
        may be used (pipeline.batch_consistent). Raises CalibrationError when it is refused."""
        with _refusing():
            art = yield from default_load_steps(data)
        return (yield from self._check_steps(art))

    def _check_steps(self, art: ArtifactLike) -> Generator[None, None, tuple[ArtifactLike, bool]]:
        yield from check_artifact_steps(art, self.drill_sensor, self.limits)
        batch = yield from batch_consistent_steps(art, self.drill_sensor)
        if not batch and has_batch(art):
            log.warning("compensator: artifact %s: its batch evaluators disagree with the per-sample ones; "
                        "a backlog is compensated per sample", art.id)
        return art, batch

    def steps_for(self, data: bytes) -> Generator[None, None, tuple[ArtifactLike, bool]]:
        """The slices that load `data`. A custom `loader` (one call) runs here, on the calling thread,
        never on the worker: only the checks after it are sliced."""
        if self.loader is None:
            return self._prepare(data)
        with _refusing():
            art = self.loader(data)
        return self._check_steps(art)

    def run_slice(self, job: _Job, on_worker: bool) -> None:
        """The next slice of `job` (whoever calls it: the lock makes the two callers take turns)."""
        with job.lock:
            if job.done.is_set():
                return
            try:
                next(job.steps)
            except StopIteration as fin:
                job.result = fin.value
                job.done.set()
            except CalibrationError as exc:
                job.error = exc
                job.done.set()
            except Exception as exc:  # a bug refuses the artifact; it never stops the worker
                log.exception("compensator: preparing an artifact failed")
                job.error = CalibrationError(f"{type(exc).__name__}: {exc}")
                job.done.set()
            job.last_slice = time.monotonic()
            if on_worker:
                self.counters.reload_slices += 1

    def maybe_slice(self, emptied: bool) -> None:
        """On the worker after a batch: a slice of the job in preparation when it is due."""
        job = self.job
        if job is not None:
            since = time.monotonic() - job.last_slice
            if (emptied and since >= SLICE_EVERY_S) or since >= SLICE_FORCED_S:
                self.run_slice(job, on_worker=True)

    def load(self, data: bytes, timeout_s: float = 5.0) -> tuple[ArtifactLike, bool]:
        """Prepare an artifact as a job: the worker runs its slices between samples; with no stream,
        this thread does. Raises CalibrationError (refused, stopping, or not done in `timeout_s`).
        Called by install() with `_load_lock` held: one job at a time."""
        job = _Job(self.steps_for(data))
        self.job = job
        deadline = time.monotonic() + timeout_s
        seen, moved = self.counters.published, time.monotonic()
        try:
            while not job.done.is_set():
                now = time.monotonic()
                if self.counters.published != seen:
                    seen, moved = self.counters.published, now
                if now - moved > IDLE_S:  # no tip for a while: no worker to leave the slices to
                    self.run_slice(job, on_worker=False)
                else:
                    job.done.wait(0.005)
                if job.done.is_set():
                    break
                if self.stop.is_set():
                    raise CalibrationError("the compensator is stopping")
                if time.monotonic() > deadline:
                    raise CalibrationError(f"loading took longer than {timeout_s:g} s")
        finally:
            self.job = None
        if job.error is not None:
            raise job.error
        assert job.result is not None
        return job.result

    # --- putting in force --------------------------------------------------------------------------

    def install(self, data: bytes, source: str, timeout_s: float = 5.0) -> ArtifactLike:
        """Validate, then swap in between two samples; refuse with CalibrationError (old one stays)."""
        with self._load_lock:
            try:
                art, batch = self.load(data, timeout_s)
            except CalibrationError as exc:
                self.refuse(source, exc)
                self._refused_status()
                raise
            if art.id == self._current_id():
                return art
            sw = _Swap(art, source, self.keep(art, data), batch)
            self._hand_over(sw)  # the worker takes it before its next batch of samples
            if not sw.done.wait(0.05):  # no drill stream, or a long batch: swap it in here, between two
                self._swap_now(sw)
            if not sw.done.wait(timeout_s):
                raise CalibrationError("the worker did not take the new artifact in time")
            self._announce(sw)
            return art

    def initial(self) -> tuple[ArtifactLike, bool, str, str] | None:
        """The artifact file at start, loaded on this thread: (artifact, batch ok, source, kept copy),
        or None (no file, or refused: then the tip force is flagged no-calibration)."""
        path = self.artifact_path
        try:
            st = os.stat(path)
            data = path.read_bytes()
        except OSError:
            log.warning("compensator: no artifact at %s yet: tip force flagged no-calibration", path)
            return None
        self.file_sig = (st.st_ino, st.st_mtime_ns, st.st_size)
        source = f"file:{path}"
        try:
            art, batch = drive(self.steps_for(data))
        except CalibrationError as exc:
            self.refuse(source, exc)
            return None
        log.info("compensator: calibration %s from %s", art.id, path)
        return art, batch, source, self.keep(art, data)

    def keep(self, art: ArtifactLike, data: bytes) -> str:
        """Keep the bytes of an artifact put in force as history/<id>.fsdcal next to the watched file
        (content-addressed, written once, atomically), so the status can name a file that holds exactly
        what produced the tip force (the recorder attaches it to each trial), whatever the watched file
        holds later. "" when it cannot be written (the compensator works on regardless)."""
        target = self.artifact_path.parent / "history" / f"{art.id}.fsdcal"
        try:
            if target.exists() and target.read_bytes() == data:
                return str(target)
            target.parent.mkdir(parents=True, exist_ok=True)
            write_atomic(target, data)
        except OSError as exc:
            log.warning("compensator: cannot keep a copy of %s at %s: %s", art.id, target, exc)
            return ""
        return str(target)

    def refuse(self, source: str, exc: Exception) -> None:
        self.counters.refused += 1
        self.last_refusal = f"{source}: {exc}"
        self.refused_at = time.time_ns()
        log.warning("compensator: refused artifact from %s: %s", source, exc)

    # --- the watched file --------------------------------------------------------------------------

    def watch(self, period_s: float) -> None:
        """The watcher thread: installs the artifact file whenever it is replaced."""
        while not self.stop.is_set():
            try:
                self.check_file()
            except Exception as exc:  # the watcher keeps watching
                log.warning("compensator: artifact watch: %s", exc)
            self.stop.wait(period_s)

    def check_file(self) -> bool:
        """Load the artifact file if it changed since the last look; True when something was swapped in."""
        path = self.artifact_path
        try:
            st = os.stat(path)
        except FileNotFoundError:
            self.file_sig = None
            return False
        sig = (st.st_ino, st.st_mtime_ns, st.st_size)
        if sig == self.file_sig:
            return False
        try:
            data = path.read_bytes()
        except OSError as exc:
            log.warning("compensator: cannot read %s: %s", path, exc)
            return False
        self.file_sig = sig
        before = self._current_id()
        try:
            art = self.install(data, f"file:{path}")
        except CalibrationError:
            return False
        return art.id != before
