"""The running compensator: three input streams in, tip force, alarm state and status out.

Threads (no work inside a zenoh callback; every slow step runs on a thread of its own):

- worker: the only thread that computes tip force. It blocks on the drill subscription's ring
  channel (zenoh hands samples over without taking the GIL, and nothing else wakes the worker),
  takes what else is waiting (up to `BATCH` samples), drains the wrist and robot rings into their
  histories, then compensates (one sample at a time, or as one batch when a backlog has built up)
  and publishes. It holds `_lock` while it does: whatever else changes the state it computes with
  (a calibration swap, a re-zero request, an idle drain of wrist/robot) takes the same lock, so it
  lands between two samples and every sample sees one calibration.
- control: compensator/control (push, rezero, reload, status) on the runtime's control thread
  (ServiceRuntime.control, with a reply deadline per request). A pushed artifact is loaded
  and validated as a `_Job`: a generator of 12-16 slices, most of 0.1-0.5 ms (decoding, each
  model, the probes, the batch check; fsd_common.steps). The worker runs a slice after a batch
  of samples that emptied its ring (at most one per `SLICE_EVERY_S`; at least one per
  `SLICE_FORCED_S` through a backlog), in the idle time of a 1 kHz stream; with no stream, the
  installing thread runs them. Why: as one ~5 ms burst on the control thread, a reload added up
  to ~1.8 ms to the samples around it on the busy 2-core VM (p99, GIL hand-overs and the
  scheduler's view of a CPU hog); sliced, 0.6-1.0 ms (docs/compensator.md, Speed).
- watcher: polls the artifact file (atomic replace = new inode/mtime) and installs it like a push.
- ticker: tip/alarm at `alarm_rate_hz` when the worker has not just sent it (stale when no tip
  sample came for `alarm_stale_s`), compensator/status at 1 Hz, and the wrist/robot rings drained
  while no drill samples arrive.

Why rings and not callbacks: on this kind of machine the cost of a wake-up, not of the arithmetic,
dominates (docs/benchmarks.md); a callback per sample took the GIL on a zenoh thread and then woke
the worker, twice per drill sample and once per wrist or robot sample.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Generator, Iterator
from dataclasses import dataclass, field
from typing import Any

import zenoh

from fsd_common import realtime
from fsd_common.compensation.pipeline import (
    OUTSIDE_DOMAIN,
    ZERO6,
    ArtifactLike,
    Limits,
    TipResult,
    Vec6,
    batch_consistent_steps,
    check_artifact_steps,
    compensate,
    compensate_many,
    has_batch,
)
from fsd_common.compensation.tracks import Pose, PoseTrack, WristTrack
from fsd_common.errors import CalibrationError, CodecError
from fsd_common.files import write_atomic
from fsd_common.messages import (
    ControlReply,
    ControlRequest,
    JointState,
    TipAlarm,
    TipForce,
    TrialEvent,
    WrenchSample,
)
from fsd_common.service import HealthSnapshot, RateMeter, ServiceRuntime, recovering_subscriber
from fsd_common.steps import drive
from services.compensator.alarm import STALE, ForceAlarm
from services.compensator.config import Settings
from services.compensator.messages import CompensatorStatus

log = logging.getLogger(__name__)

SERVICE = "compensator"

Loader = Callable[[bytes], ArtifactLike]  # a whole load in one call (on the installing thread)

AUX_RING = 1000  # wrist and robot samples kept between two drains (seconds of them at 200 Hz)
BATCH = 64  # most queue items taken at once: a backlog is compensated as one batch
# Below this many drill samples the per-sample path is as cheap or cheaper: on the 2-core VM 8
# samples cost 125-201 µs as a batch and 188-195 µs one by one, 32 samples 223-403 against 472-786
# (Bernstein + MLP artifact; benchmarks/compensator.py, "compensate_many" lines).
BATCH_MIN = 6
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


@dataclass(frozen=True)
class Active:
    """What the worker computes with; replaced as a whole (never mutated), so a sample sees one."""

    artifact: ArtifactLike | None
    source: str = ""
    loaded_at: int = 0
    path: str = ""  # a file holding exactly these bytes (history/<id>.fsdcal), "" when none could be written
    batch: bool = False  # its batch evaluators agree with the per-sample ones (pipeline.batch_consistent)
    offset: Vec6 = ZERO6
    rezero_stamp: int = 0
    rezero_pose: tuple[float, float] = (0.0, 0.0)

    @property
    def id(self) -> str:
        return self.artifact.id if self.artifact is not None else ""


@dataclass
class _Swap:
    artifact: ArtifactLike
    source: str
    path: str
    batch: bool
    done: threading.Event = field(default_factory=threading.Event)
    old: Active = field(default_factory=lambda: Active(None))  # what it replaced (set by the swap)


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


@dataclass
class _Rezero:
    samples: int
    calibration: str
    done: threading.Event = field(default_factory=threading.Event)
    cancelled: bool = False
    sums: list[float] = field(default_factory=lambda: [0.0] * 8)
    n: int = 0
    error: str = ""
    result: dict[str, Any] = field(default_factory=dict)


DOMAIN_WINDOW = 1000  # tip samples the status's in_domain share is taken over (10 s at 100 Hz)


@dataclass
class Counters:
    drill: int = 0
    wrist: int = 0
    robot: int = 0
    published: int = 0
    malformed: int = 0
    overflow: int = 0
    errors: int = 0
    reloads: int = 0
    refused: int = 0
    rezeros: int = 0
    no_calibration: int = 0
    nonfinite: int = 0
    missed: int = 0  # input samples lost in transport that recovery could not fetch again
    implausible_stamp: int = 0  # inputs stamped further from this host's clock than max_stamp_skew_s
    batched: int = 0  # drill samples compensated as part of a backlog batch
    wrist_held: int = 0  # drill samples with no wrist sample within wrist_skew_s: the newest one held
    hand_outside_domain: int = 0  # tip samples whose hand wrench was outside the model's training domain
    reload_slices: int = 0  # slices of hot-reload work the worker ran between samples

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class Compensator:
    def __init__(self, rt: ServiceRuntime, settings: Settings, loader: Loader | None = None) -> None:
        self.rt = rt
        self.s = settings
        self._max_skew_ns = int(settings.max_stamp_skew_s * 1e9)
        self.loader = loader  # None: artifacts load in slices (default_load_steps)
        self._job: _Job | None = None  # the reload being prepared, for the worker to run slices of
        self.keys = rt.keys
        self.counters = Counters()
        self._domain: deque[bool] = deque()  # the last DOMAIN_WINDOW tip samples: hand wrench outside the domain?
        self._outside_recent = 0
        self.active = Active(None)
        self.limits = Limits(settings.overload_force_n, settings.overload_torque_nm, settings.overload_fraction)
        self.poses = PoseTrack(settings.stale_after_ns, settings.moving_rad_s, settings.moving_m_s,
                               settings.roll_joint, settings.tilt_joint)
        self.wrists = WristTrack(settings.wrist_skew_ns)
        self.alarm = ForceAlarm(settings.warn_n, settings.limit_n, settings.hysteresis_n)
        self._lock = threading.Lock()  # held by the worker while it computes; see the module docstring
        self._last_seq = 0
        self._alarm_period_ns = int(1e9 / settings.alarm_rate_hz)
        self._last_alarm_ns = 0
        self._rezero: _Rezero | None = None
        self._pending_swap: _Swap | None = None  # set by install() (one at a time), taken by the worker
        self._last_tip_ns = 0
        self._last_error = ""
        self.last_refusal = ""
        self.refused_at = 0
        self._pub_lock = threading.Lock()
        self._load_lock = threading.Lock()
        self._file_sig: tuple[int, int, int] | None = None
        self.rate = RateMeter()
        drill_rate = settings_rate(rt, settings.drill_sensor)
        self.tip_pub = rt.publisher(self.keys.tip, rate_hz=drill_rate)
        self.alarm_pub = rt.publisher(self.keys.tip_alarm)
        self.status_pub = rt.publisher(self.keys.status(SERVICE), rate_hz=1.0)
        self.event_pub = rt.publisher(self.keys.trial_event, rate_hz=1.0)
        self.sender: Any = None
        self.scheduling = "other"  # set by run() (compensator.realtime_priority)
        self._threads: list[threading.Thread] = []
        self._closers: list[Callable[[], None]] = []
        self._last_error_ns = 0

    # --- lifecycle -------------------------------------------------------------------------------

    def start(self) -> None:
        self._initial_load()
        s = self.rt.session
        ring = zenoh.handlers.RingChannel
        subs = []
        for key, size in ((self.keys.measured_cf(self.s.drill_sensor), self.s.queue_max),
                          (self.keys.measured_cf(self.s.wrist_sensor), AUX_RING), (self.keys.measured_js, AUX_RING)):
            # recovering, like the recorder's: after a router restart the bridges' caches give back
            # what was published meanwhile, in order, so the tip stream has no gap (late, not missing)
            sub = recovering_subscriber(s, key, ring(size))
            miss = sub.sample_miss_listener(self._on_miss)
            subs.append(sub)
            # undeclaring a subscriber closes its channel: the worker's blocking recv ends with ZError
            self._closers += [miss.undeclare, sub.undeclare]
        drill, wrist, robot = subs
        self._drill_rx, self._wrist_rx, self._robot_rx = drill.handler, wrist.handler, robot.handler
        # control requests on the runtime's control thread (fsd_common.service.ControlServer): a push
        # or a re-zero waits there for the worker, never on a Zenoh callback thread
        self.rt.control(self.handle, name=SERVICE, deadline_s=self._control_deadline)
        if self.s.send_tip:
            from services.compensator.tipsender import TipSender

            self.sender = TipSender(self.s, self.rt.stop)
            self.sender.start()
        for target, name in ((self._work, "worker"), (self._watch, "watcher"), (self._tick, "ticker")):
            t = threading.Thread(target=target, name=f"compensator-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        self.rt.start_health(self.health)

    def _initial_load(self) -> None:
        path = self.s.artifact
        try:
            st = os.stat(path)
            data = path.read_bytes()
        except OSError:
            log.warning("compensator: no artifact at %s yet: tip force flagged no-calibration", path)
            return
        self._file_sig = (st.st_ino, st.st_mtime_ns, st.st_size)
        try:
            art, batch = drive(self._steps_for(data))
        except CalibrationError as exc:
            self._refused(f"file:{path}", exc)
            return
        self.active = Active(art, source=f"file:{path}", loaded_at=time.time_ns(), path=self._keep(art, data),
                             batch=batch)
        self.counters.reloads += 1
        log.info("compensator: calibration %s from %s", art.id, path)

    def run_until_stopped(self) -> None:
        try:
            self.rt.stop.wait()
        finally:
            self.close()

    def close(self) -> None:
        self.rt.stop.set()
        for close in reversed(self._closers):
            try:
                close()
            except Exception as exc:  # closing goes on whatever one part says
                log.debug("close: %s", exc)
        self._closers.clear()
        for t in self._threads:
            t.join(timeout=1.0)
        if self.sender is not None:
            self.sender.close()

    # --- the worker ------------------------------------------------------------------------------

    def _work(self) -> None:
        """Wait for a drill sample, take the others already waiting (up to `BATCH`), compute, publish;
        while a reload is being prepared, a slice of it when no sample is left waiting (at most one
        per `SLICE_EVERY_S`, and at least one per `SLICE_FORCED_S` however busy the stream is)."""
        realtime.below_io()  # under realtime_priority: zenoh's I/O threads preempt this one
        rx = self._drill_rx
        stop = self.rt.stop
        while not stop.is_set():
            emptied = False  # the ring had nothing more when the batch was taken
            try:
                samples = [rx.recv()]
                while len(samples) < BATCH:
                    more = rx.try_recv()
                    if more is None:
                        emptied = True
                        break
                    samples.append(more)
            except zenoh.ZError:  # the subscriber was undeclared: the service is stopping
                return
            with self._lock:
                self._step([smp.payload.to_bytes() for smp in samples])
            job = self._job
            if job is not None:
                since = time.monotonic() - job.last_slice
                if (emptied and since >= SLICE_EVERY_S) or since >= SLICE_FORCED_S:
                    self._run_slice(job, on_worker=True)

    def _run_slice(self, job: _Job, on_worker: bool) -> None:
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

    def _step(self, payloads: list[bytes]) -> None:
        """One batch of drill payloads, in arrival order (called with `_lock` held)."""
        sw = self._pending_swap
        if sw is not None:  # between two samples, never behind a backlog of samples
            self._on_swap(sw)
        self._drain_aux()
        drills: list[WrenchSample] = []
        now_ns = time.time_ns()  # one clock read per batch: the samples arrived within microseconds
        for payload in payloads:
            try:
                w = WrenchSample.decode(payload)
            except Exception as exc:  # a service never dies on input
                self._dropped(exc)
                continue
            if self._plausible(w.stamp, now_ns, "drill sample"):
                drills.append(w)
        if drills:
            self._count_gaps(drills)
        try:
            self._drills(drills)
        except Exception as exc:
            self._dropped(exc)

    def _drain_aux(self) -> None:
        """Everything the wrist and robot rings hold, into their histories (called with `_lock` held)."""
        for rx, on in ((self._wrist_rx, self._on_wrist), (self._robot_rx, self._on_robot)):
            try:
                while (smp := rx.try_recv()) is not None:
                    try:
                        on(smp.payload.to_bytes())
                    except Exception as exc:  # a service never dies on input
                        self._dropped(exc)
            except zenoh.ZError:  # closed: stopping
                return

    def _count_gaps(self, drills: list[WrenchSample]) -> None:
        """Drill samples that never reached the worker (the ring overflowed while it fell more than
        `queue_max` behind, or the transport lost them) show as gaps in the bridge's `seq`."""
        last = self._last_seq
        for w in drills:
            if last and w.seq > last + 1:
                self.counters.overflow += w.seq - last - 1
            last = w.seq  # a smaller seq is a restarted bridge: start counting from it
        self._last_seq = last

    def _dropped(self, exc: Exception) -> None:
        if isinstance(exc, (CodecError, ValueError)):  # malformed input: count it and drop it
            self.counters.malformed += 1
            self._error(str(exc))
            return
        self.counters.errors += 1
        self._error(f"{type(exc).__name__}: {exc}")
        if self.counters.errors <= 3:
            log.exception("compensator: input dropped")

    def _error(self, text: str) -> None:
        self._last_error = text
        self._last_error_ns = time.time_ns()

    def _recent_error(self) -> str:
        return self._last_error if time.time_ns() - self._last_error_ns < 5e9 else ""

    def _on_miss(self, miss: Any) -> None:
        """Samples a publisher's cache could no longer give back (zenoh thread): counted, never hidden."""
        self.counters.missed += int(miss.nb)

    def _plausible(self, stamp: int, now_ns: int, what: str) -> bool:
        """A stamp far from this host's clock (a day ahead, a sender whose clock is wrong) would
        stale every later sample or pair it with the wrong pose: count it and drop it."""
        skew = stamp - now_ns
        if -self._max_skew_ns <= skew <= self._max_skew_ns:
            return True
        self.counters.implausible_stamp += 1
        self._error(f"{what} stamped {skew / 1e9:+.3f} s from this host's clock (limit "
                    f"±{self._max_skew_ns / 1e9:g} s): dropped")
        return False

    def _on_robot(self, payload: bytes) -> None:
        js = JointState.decode(payload)
        self.counters.robot += 1
        if self._plausible(js.stamp, time.time_ns(), "robot state"):
            self.poses.add(js.stamp, js.name, js.position, js.velocity)

    def _on_wrist(self, payload: bytes) -> None:
        w = WrenchSample.decode(payload)
        self.counters.wrist += 1
        if self._plausible(w.stamp, time.time_ns(), "wrist sample"):
            self.wrists.add(w.stamp, w.force + w.torque)

    def _drills(self, ws: list[WrenchSample]) -> None:
        if not ws:
            return
        self.counters.drill += len(ws)
        act = self.active
        art = act.artifact
        s = self.s
        poses = [self.poses.at(w.stamp) for w in ws]
        wrists = [self.wrists.at(w.stamp) for w in ws]
        stale = [p.stale for p in poses]
        for i, x in enumerate(wrists):
            if x is None:  # late or lost wrist samples: hold the newest (flagged stale), not remove nothing
                x = self.wrists.held(ws[i].stamp, s.wrist_hold_ns)
                if x is not None:
                    wrists[i] = x
                    stale[i] = True
                    self.counters.wrist_held += 1
        if len(ws) < BATCH_MIN or not act.batch:
            results = [self._one(w, pose, wrist, art, act.offset, st)
                       for w, pose, wrist, st in zip(ws, poses, wrists, stale, strict=True)]
        else:
            self.counters.batched += len(ws)
            results = compensate_many([w.force + w.torque for w in ws], [p.roll for p in poses],
                                      [p.tilt for p in poses], wrists, art, act.offset,
                                      stale=stale, moving=[p.moving for p in poses],
                                      drill_sensor=s.drill_sensor, limits=self.limits,
                                      fallback_tip_offset_m=s.fallback_tip_offset_m, batch=True,
                                      acc=[p.acc for p in poses] if s.inertia else None)
        for w, pose, res in zip(ws, poses, results, strict=True):
            self._publish_tip(w, pose, res, art is None)

    def _one(self, w: WrenchSample, pose: Pose, wrist: Vec6 | None, art: ArtifactLike | None,
             offset: Vec6, stale: bool) -> TipResult:
        s = self.s
        return compensate(w.force + w.torque, pose.roll, pose.tilt, wrist, art, offset, stale=stale,
                          moving=pose.moving, drill_sensor=s.drill_sensor, limits=self.limits,
                          fallback_tip_offset_m=s.fallback_tip_offset_m, acc=pose.acc if s.inertia else None)

    def _publish_tip(self, w: WrenchSample, pose: Pose, res: TipResult, uncalibrated: bool) -> None:
        outside = OUTSIDE_DOMAIN in res.flags
        self._domain.append(outside)
        if outside:
            self.counters.hand_outside_domain += 1
            self._outside_recent += 1
        if len(self._domain) > DOMAIN_WINDOW:
            self._outside_recent -= self._domain.popleft()
        stamp = w.stamp
        now = time.time_ns()
        msg = TipForce(stamp=stamp, seq=w.seq, force=res.force, magnitude=res.magnitude, wrench=res.wrench,
                       tool_weight=res.tool_weight, hand_force=res.hand_force, calibration=res.calibration,
                       flags=res.flags, latency_ns=now - stamp)
        try:
            self.tip_pub.put(msg)
        except CodecError as exc:  # a non-finite model output: counted, never published
            self.counters.nonfinite += 1
            self._error(str(exc))
            return
        self.counters.published += 1
        if uncalibrated:
            self.counters.no_calibration += 1
        self._last_tip_ns = now
        before = self.alarm.state
        # on a change at once; otherwise once per alarm period, from here while samples come (this
        # thread is awake anyway; the ticker only covers silence)
        if self.alarm.update(res.magnitude, res.flags) != before or now - self._last_alarm_ns >= self._alarm_period_ns:
            self._publish_alarm(now)
        if self.sender is not None:
            self.sender.latest = (stamp, res.force)
        rz = self._rezero
        if rz is not None:
            self._accumulate(rz, res.wrench, pose.roll, pose.tilt, res.flags)

    def _on_swap(self, sw: _Swap) -> None:
        """Put a validated artifact in force (with `_lock` held, between two samples). Only the swap
        itself happens here; install() logs and publishes the event and status afterwards, off the
        worker, so the samples right after a swap do not wait for them."""
        self._pending_swap = None
        sw.old = self.active
        self.active = Active(sw.artifact, source=sw.source, loaded_at=time.time_ns(), path=sw.path, batch=sw.batch)
        self.poses.latency_ns = pose_latency_ns(self.s, sw.artifact)
        self.counters.reloads += 1
        rz = self._rezero
        if rz is not None:
            rz.error = "the calibration changed during the re-zero"
            self._finish_rezero(rz)
        sw.done.set()

    def _announce(self, sw: _Swap) -> None:
        old = sw.old
        log.info("compensator: calibration %s -> %s (%s)", old.id or "none", sw.artifact.id, sw.source)
        cleared = "; re-zero offset cleared" if old.rezero_stamp else ""
        self._event("calibration", f"loaded {sw.artifact.id} from {sw.source} (was {old.id or 'none'}){cleared}")
        self.publish_status()

    def _on_rezero(self, rz: _Rezero) -> None:
        if self._rezero is not None:
            rz.error = "a re-zero is already running"
            rz.done.set()
            return
        rz.calibration = self.active.id
        self._rezero = rz

    def _accumulate(self, rz: _Rezero, w: Vec6, roll: float, tilt: float, flags: tuple[str, ...]) -> None:
        if rz.cancelled:
            self._rezero = None
            return
        bad = [f for f in flags if f in ("stale", "moving", "overload")]
        if bad:
            rz.error = f"a sample was flagged {', '.join(bad)}: re-zero needs a still robot and fresh data"
            self._finish_rezero(rz)
            return
        s = rz.sums
        for i in range(6):
            s[i] += w[i]
        s[6] += roll
        s[7] += tilt
        rz.n += 1
        if rz.n < rz.samples:
            return
        mean = [x / rz.n for x in s]
        act = self.active
        d = act.artifact.tip_offset_m if act.artifact is not None else self.s.fallback_tip_offset_m
        f = (mean[4] / d, -mean[3] / d, mean[2])
        mag = (f[0] ** 2 + f[1] ** 2 + f[2] ** 2) ** 0.5
        if mag > self.s.rezero_max_n:
            rz.error = (f"tip force {mag:.3f} N before re-zero exceeds rezero_max_n {self.s.rezero_max_n:g} N: "
                        "is the burr touching something?")
            self._finish_rezero(rz)
            return
        offset = tuple(act.offset[i] + mean[i] for i in range(6))
        now = time.time_ns()
        self.active = Active(act.artifact, act.source, act.loaded_at, act.path, act.batch,
                             offset,  # type: ignore[arg-type]
                             rezero_stamp=now, rezero_pose=(mean[6], mean[7]))
        self.counters.rezeros += 1
        rz.result = {"calibration": act.id, "samples": rz.n, "offset": list(offset),
                     "delta": mean[:6], "roll": mean[6], "tilt": mean[7], "tip_force_before": mag}
        self._event("rezero", json.dumps(rz.result, separators=(",", ":")))
        self._finish_rezero(rz)
        self.publish_status()

    def _finish_rezero(self, rz: _Rezero) -> None:
        self._rezero = None
        rz.done.set()

    # --- artifacts -------------------------------------------------------------------------------

    def _prepare(self, data: bytes) -> Generator[None, None, tuple[ArtifactLike, bool]]:
        """Load and fully check an artifact, in slices; returns it and whether its batch evaluators
        may be used (pipeline.batch_consistent). Raises CalibrationError when it is refused."""
        with _refusing():
            art = yield from default_load_steps(data)
        return (yield from self._check_steps(art))

    def _check_steps(self, art: ArtifactLike) -> Generator[None, None, tuple[ArtifactLike, bool]]:
        yield from check_artifact_steps(art, self.s.drill_sensor, self.limits)
        batch = yield from batch_consistent_steps(art, self.s.drill_sensor)
        if not batch and has_batch(art):
            log.warning("compensator: artifact %s: its batch evaluators disagree with the per-sample ones; "
                        "a backlog is compensated per sample", art.id)
        return art, batch

    def _steps_for(self, data: bytes) -> Generator[None, None, tuple[ArtifactLike, bool]]:
        """The slices that load `data`. A custom `loader` (one call) runs here, on the calling thread,
        never on the worker: only the checks after it are sliced."""
        if self.loader is None:
            return self._prepare(data)
        with _refusing():
            art = self.loader(data)
        return self._check_steps(art)

    def _load(self, data: bytes, timeout_s: float = 5.0) -> tuple[ArtifactLike, bool]:
        """Prepare an artifact as a job: the worker runs its slices between samples; with no stream,
        this thread does. Raises CalibrationError (refused, stopping, or not done in `timeout_s`).
        Called by install() with `_load_lock` held: one job at a time."""
        job = _Job(self._steps_for(data))
        self._job = job
        deadline = time.monotonic() + timeout_s
        seen, moved = self.counters.published, time.monotonic()
        try:
            while not job.done.is_set():
                now = time.monotonic()
                if self.counters.published != seen:
                    seen, moved = self.counters.published, now
                if now - moved > IDLE_S:  # no tip for a while: no worker to leave the slices to
                    self._run_slice(job, on_worker=False)
                else:
                    job.done.wait(0.005)
                if job.done.is_set():
                    break
                if self.rt.stop.is_set():
                    raise CalibrationError("the compensator is stopping")
                if time.monotonic() > deadline:
                    raise CalibrationError(f"loading took longer than {timeout_s:g} s")
        finally:
            self._job = None
        if job.error is not None:
            raise job.error
        assert job.result is not None
        return job.result

    def install(self, data: bytes, source: str, timeout_s: float = 5.0) -> ArtifactLike:
        """Validate, then swap in between two samples; refuse with CalibrationError (old one stays)."""
        with self._load_lock:
            try:
                art, batch = self._load(data, timeout_s)
            except CalibrationError as exc:
                self._refused(source, exc)
                self.publish_status()
                raise
            if art.id == self.active.id:
                return art
            sw = _Swap(art, source, self._keep(art, data), batch)
            self._pending_swap = sw  # the worker takes it before its next batch of samples
            if not sw.done.wait(0.05):  # no drill stream, or a long batch: swap it in here, between two
                with self._lock:
                    if self._pending_swap is sw:
                        self._on_swap(sw)
            if not sw.done.wait(timeout_s):
                raise CalibrationError("the worker did not take the new artifact in time")
            self._announce(sw)
            return art

    def _keep(self, art: ArtifactLike, data: bytes) -> str:
        """Keep the bytes of an artifact put in force as history/<id>.fsdcal next to the watched file
        (content-addressed, written once, atomically), so the status can name a file that holds exactly
        what produced the tip force (the recorder attaches it to each trial), whatever the watched file
        holds later. "" when it cannot be written (the compensator works on regardless)."""
        target = self.s.artifact.parent / "history" / f"{art.id}.fsdcal"
        try:
            if target.exists() and target.read_bytes() == data:
                return str(target)
            target.parent.mkdir(parents=True, exist_ok=True)
            write_atomic(target, data)
        except OSError as exc:
            log.warning("compensator: cannot keep a copy of %s at %s: %s", art.id, target, exc)
            return ""
        return str(target)

    def _refused(self, source: str, exc: Exception) -> None:
        self.counters.refused += 1
        self.last_refusal = f"{source}: {exc}"
        self.refused_at = time.time_ns()
        log.warning("compensator: refused artifact from %s: %s", source, exc)

    def _watch(self) -> None:
        stop = self.rt.stop
        while not stop.is_set():
            try:
                self.check_file()
            except Exception as exc:  # the watcher keeps watching
                log.warning("compensator: artifact watch: %s", exc)
            stop.wait(self.s.watch_period_s)

    def check_file(self) -> bool:
        """Load the artifact file if it changed since the last look; True when something was swapped in."""
        path = self.s.artifact
        try:
            st = os.stat(path)
        except FileNotFoundError:
            self._file_sig = None
            return False
        sig = (st.st_ino, st.st_mtime_ns, st.st_size)
        if sig == self._file_sig:
            return False
        try:
            data = path.read_bytes()
        except OSError as exc:
            log.warning("compensator: cannot read %s: %s", path, exc)
            return False
        self._file_sig = sig
        before = self.active.id
        try:
            art = self.install(data, f"file:{path}")
        except CalibrationError:
            return False
        return art.id != before

    # --- control ---------------------------------------------------------------------------------

    def _control_deadline(self, req: ControlRequest) -> float:
        """A re-zero may take its timeout (the caller's or the session's), a push the load's 5 s; one
        second more for the reply, after which the control server answers with an error."""
        if req.command == "rezero":
            t = req.args.get("timeout_s", self.s.rezero_timeout_s)
            ok = isinstance(t, (int, float)) and not isinstance(t, bool) and 0 < t < 3600
            return (float(t) if ok else self.s.rezero_timeout_s) + 1.0  # a bad one is refused at once anyway
        return 6.0

    def handle(self, req: ControlRequest) -> ControlReply:
        try:
            if req.command == "push":
                if not req.data:
                    return ControlReply(ok=False, error="push needs the artifact bytes in data", result={})
                art = self.install(req.data, "push")
                return ControlReply(ok=True, error="", result={"calibration": art.id, **self._info(art)})
            if req.command == "rezero":
                return self._rezero_request(req.args)
            if req.command == "reload":
                self._file_sig = None
                self.check_file()
                return ControlReply(ok=True, error="", result={"calibration": self.active.id})
            if req.command == "status":
                return ControlReply(ok=True, error="", result=self.status().to_dict())
        except CalibrationError as exc:
            return ControlReply(ok=False, error=f"artifact refused: {exc}", result={})
        return ControlReply(ok=False, error=f"unknown command {req.command!r} (push, rezero, reload, status)",
                            result={})

    def _rezero_request(self, args: dict[str, Any]) -> ControlReply:
        # every argument is checked before anything acts: a bad one refuses the request whole
        unknown = sorted(set(args) - {"samples", "timeout_s"})
        if unknown:
            return ControlReply(ok=False, error=f"unknown rezero argument(s) {unknown} (samples, timeout_s)",
                                result={})
        n = args.get("samples", self.s.rezero_samples)
        if type(n) is not int or not 1 <= n <= 100_000:
            return ControlReply(ok=False, error="samples must be an integer from 1 to 100000", result={})
        timeout = args.get("timeout_s", self.s.rezero_timeout_s)
        if type(timeout) not in (int, float) or not 0 < timeout <= 600:
            return ControlReply(ok=False, error="timeout_s must be a number of seconds, > 0 and <= 600", result={})
        timeout = float(timeout)
        rz = _Rezero(samples=n, calibration="")
        with self._lock:  # the samples after this one are averaged
            self._on_rezero(rz)
        if not rz.done.wait(timeout):
            rz.cancelled = True
            return ControlReply(ok=False, error=f"only {rz.n} of {n} drill samples arrived in {timeout:g} s",
                                result={})
        if rz.error:
            return ControlReply(ok=False, error=rz.error, result={})
        return ControlReply(ok=True, error="", result=rz.result)

    # --- periodic output -------------------------------------------------------------------------

    def _tick(self) -> None:
        """The alarm when the worker has not sent one for a period and a quarter (so at least 80 % of
        `alarm_rate_hz`, also while no sample comes: silence means failure), status at 1 Hz, and the
        wrist/robot rings drained while no drill sample wakes the worker."""
        stop = self.rt.stop
        slack_ns = int(self._alarm_period_ns * 1.25)
        next_status = time.monotonic()
        while not stop.is_set():
            now_ns = time.time_ns()
            due = self._last_alarm_ns + slack_ns
            if now_ns >= due:
                self._publish_alarm(now_ns)
                due = now_ns + slack_ns
            if time.monotonic() >= next_status:
                self.publish_status()
                next_status = time.monotonic() + 1.0
            if now_ns - self._last_tip_ns > slack_ns:  # idle worker: keep the histories (and counters) current
                with self._lock:
                    self._drain_aux()
            stop.wait(max(0.0, (due - time.time_ns()) / 1e9))

    def alarm_state(self, now_ns: int) -> str:
        if self._last_tip_ns == 0 or now_ns - self._last_tip_ns > self.s.alarm_stale_ns:
            return STALE
        return self.alarm.state

    def _publish_alarm(self, now_ns: int) -> None:
        a = self.alarm
        msg = TipAlarm(stamp=now_ns, state=self.alarm_state(now_ns), magnitude=a.magnitude,
                       warn_level=a.warn_n, limit_level=a.limit_n, flags=a.flags)
        self._last_alarm_ns = now_ns
        with self._pub_lock:
            self.alarm_pub.put(msg)

    def _event(self, event: str, text: str) -> None:
        with self._pub_lock:
            self.event_pub.put(TrialEvent(stamp=time.time_ns(), session=self.keys.session, trial="", label="",
                                          event=event, text=text))

    def _info(self, art: ArtifactLike | None) -> dict[str, str]:
        """The artifact's summary for status, without its fit reports (kilobytes, and in the file)."""
        if art is None:
            return {}
        try:
            info = dict(art.info())  # type: ignore[attr-defined]
        except Exception:
            return {}
        info.pop("reports", None)
        return {str(k): v if isinstance(v, str) else json.dumps(v, default=str) for k, v in info.items()}

    def status(self) -> CompensatorStatus:
        act = self.active
        state = "no-calibration" if act.artifact is None else ("degraded" if self._recent_error() else "ok")
        return CompensatorStatus(
            stamp=time.time_ns(), name=self.rt.name, state=state, calibration=act.id, source=act.source,
            loaded_at=act.loaded_at, artifact_path=act.path, watch_path=str(self.s.artifact),
            info=self._info(act.artifact),
            offset=act.offset, rezero_stamp=act.rezero_stamp, rezero_pose=act.rezero_pose,
            last_refusal=self.last_refusal, refused_at=self.refused_at, send_tip=self.s.send_tip,
            scheduling=self.scheduling,
            counters=self.counters.as_dict(),
            in_domain=self.in_domain_share(),
        )

    def in_domain_share(self) -> float:
        """Share of the last DOMAIN_WINDOW tip samples whose hand wrench lay inside the hand-force
        model's training domain (1.0 before any sample)."""
        n = len(self._domain)
        return 1.0 if n == 0 else round(1.0 - self._outside_recent / n, 4)

    def publish_status(self) -> None:
        msg = self.status()
        with self._pub_lock:
            self.status_pub.put(msg)

    def health(self) -> HealthSnapshot:
        c = self.counters
        rate = self.rate.update(c.published)
        silent = self._last_tip_ns == 0 or time.time_ns() - self._last_tip_ns > 1e9
        state = "degraded" if self.active.artifact is None or silent else "ok"
        err = self._recent_error() or ("no calibration loaded" if self.active.artifact is None else "")
        if silent and not err:
            err = "no drill samples"
        counters = c.as_dict() | {"pose_out_of_order": self.poses.out_of_order,
                                  "wrist_out_of_order": self.wrists.out_of_order}
        if self.sender is not None:
            counters |= self.sender.counters()
        return HealthSnapshot(state=state, rate_hz=rate, counters=counters, last_error=err)


def pose_latency_ns(s: Settings, artifact: ArtifactLike | None) -> int:
    """The robot-state latency the pose lookups use: the session's `pose_latency_s`, else the
    artifact's (estimated on its tool-weight sweeps), else none."""
    if s.pose_latency_s is not None:
        return int(s.pose_latency_s * 1e9)
    return int(float(getattr(artifact, "pose_latency_s", 0.0) or 0.0) * 1e9)


def settings_rate(rt: ServiceRuntime, sensor: str) -> float:
    sc = rt.cfg.sensors.get(sensor)
    return sc.rate_hz if sc is not None else 1000.0
