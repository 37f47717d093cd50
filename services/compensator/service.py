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

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import msgspec
import zenoh

from fsd_common import realtime
from fsd_common.compensation.pipeline import (
    OUTSIDE_DOMAIN,
    ArtifactLike,
    Limits,
    Rows,
    TipResult,
    Vec6,
    compensate,
    compensate_rows,
    lever_arm,
)
from fsd_common.compensation.predict import REFIT_S, MotionPredictor
from fsd_common.compensation.tracks import Pose, PoseTrack, WristTrack, pose_latency_ns
from fsd_common.errors import CalibrationError
from fsd_common.messages import (
    ControlReply,
    ControlRequest,
    TipForce,
    encode_wire,
    finite,
    wire,
)
from fsd_common.rig import DEFAULT_CONVENTION
from fsd_common.service import ServiceRuntime, recovering_subscriber
from services.compensator.config import Settings
from services.compensator.intake import Intake, WrenchLike
from services.compensator.reload import Loader, Reloader, _Swap
from services.compensator.report import Reporter
from services.compensator.rezero import Rezeroer
from services.compensator.state import Active, Counters

log = logging.getLogger(__name__)

SERVICE = "compensator"

AUX_RING = 1000  # wrist and robot samples kept between two drains (seconds of them at 200 Hz)
BATCH = 64  # most queue items taken at once: a backlog is compensated as one batch
# Below this many drill samples the per-sample path is as cheap or cheaper: on the 2-core VM 8
# samples cost 125-201 µs as a batch and 188-195 µs one by one, 32 samples 223-403 against 472-786
# (Bernstein + MLP artifact; benchmarks/compensator.py, "compensate_many" lines).
BATCH_MIN = 6


class Compensator:
    def __init__(self, rt: ServiceRuntime, settings: Settings, loader: Loader | None = None) -> None:
        self.rt = rt
        self.s = settings
        self.keys = rt.keys
        self.counters = Counters()
        self.active = Active(None)
        self.limits = Limits(settings.overload_force_n, settings.overload_torque_nm, settings.overload_fraction)
        self.poses = PoseTrack(settings.stale_after_ns, settings.moving_rad_s, settings.moving_m_s,
                               settings.roll_joint, settings.tilt_joint, acceleration=settings.inertia)
        self.wrists = WristTrack(settings.wrist_skew_ns)
        # the robot's acceleration predicted from the wrist (fsd_common.compensation.predict): only
        # the inertial load uses it, and only while its identified model beats the states' estimate
        convention = (rt.cfg.rig or {}).get("roll_tilt_convention") or DEFAULT_CONVENTION
        self.predictor = (MotionPredictor(self.poses, convention=convention)
                          if settings.inertia and settings.predict_motion else None)
        self.intake = Intake(self.counters, self.poses, self.wrists, settings.max_stamp_skew_s, self.predictor)
        self._lock = threading.Lock()  # held by the worker while it computes; see the module docstring
        self._pending_swap: _Swap | None = None  # handed over by the reloader (one at a time), taken by the worker
        # drill samples waiting for their robot states (pose_wait_s), with their acquisition times
        self._held: deque[tuple[int, WrenchLike, int]] = deque()  # (acquisition time, sample, held since)
        self._taken_ns = 0  # when the batch being compensated was taken from the ring (status latency)
        # its cache holds payloads: with the drill in buffered mode, a batch of tips per drill datagram
        self.tip_pub = rt.publisher(self.keys.tip, rate_hz=payload_rate(rt, settings.drill_sensor))
        self._tip_wire = wire(TipForce)  # no checked message object per tip (up to 7000 a second)
        self.reload = Reloader(artifact_path=settings.artifact, drill_sensor=settings.drill_sensor, limits=self.limits,
                               loader=loader, stop=rt.stop, counters=self.counters, current_id=lambda: self.active.id,
                               hand_over=self._hand_over, swap_now=self._swap_now, announce=self._announce,
                               refused_status=lambda: self.report.publish_status())
        self.report = Reporter(rt, SERVICE, settings, self.counters, lambda: self.active, self.intake, self.reload,
                               self.poses, self.wrists)
        self.report.predictor = self.predictor
        self.rezero = Rezeroer(settings, self.counters, self._lock, self._in_force, self._set_offset,
                               self.report.event, self.report.publish_status)
        self.sender: Any = None
        self._threads: list[threading.Thread] = []
        self._closers: list[Callable[[], None]] = []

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
            miss = sub.sample_miss_listener(self.intake.on_miss)
            subs.append(sub)
            # undeclaring a subscriber closes its channel: the worker's blocking recv ends with ZError
            self._closers += [miss.undeclare, sub.undeclare]
        drill, wrist, robot = subs
        self._drill_rx = drill.handler
        self.intake.wrist_rx, self.intake.robot_rx = wrist.handler, robot.handler
        # control requests on the runtime's control thread (fsd_common.service.ControlServer): a push
        # or a re-zero waits there for the worker, never on a Zenoh callback thread
        self.rt.control(self.handle, name=SERVICE, deadline_s=self._control_deadline)
        if self.s.send_tip:
            from services.compensator.tipsender import TipSender

            self.sender = self.report.sender = TipSender(self.s, self.rt.stop)
            self.sender.start()
        watch = lambda: self.reload.watch(self.s.watch_period_s)  # noqa: E731
        tick = lambda: self.report.tick(self._idle_drain)  # noqa: E731
        loops = [(self._work, "worker"), (watch, "watcher"), (tick, "ticker")]
        if self.predictor is not None:
            loops.append((self._identify, "predictor"))
        for target, name in loops:
            t = threading.Thread(target=target, name=f"compensator-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        self.rt.start_health(self.report.health)

    def _identify(self) -> None:
        """Refit the motion predictor every REFIT_S: the snapshot and the swap under the worker's
        lock, the fit (~10 ms of numpy) outside it."""
        p = self.predictor
        assert p is not None
        while not self.rt.stop.wait(REFIT_S):
            with self._lock:
                snap = p.snapshot()
            try:
                model = p.fit(snap) if snap is not None else None
            except Exception as exc:  # a degenerate window (singular, NaN): no model until the next fit
                log.debug("motion predictor fit: %s", exc)
                model = None
            with self._lock:
                p.install(model)

    def _initial_load(self) -> None:
        loaded = self.reload.initial()
        if loaded is not None:
            art, batch, source, path = loaded
            self.active = Active(art, source=source, loaded_at=time.time_ns(), path=path, batch=batch)
            self.poses.latency_ns = pose_latency_ns(self.s.pose_latency_s, art)
            self.counters.reloads += 1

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
            self.reload.maybe_slice(emptied)

    def _step(self, payloads: list[bytes]) -> None:
        """One batch of drill payloads, in arrival order (called with `_lock` held)."""
        self._taken_ns = time.time_ns()
        sw = self._pending_swap
        if sw is not None:  # between two samples, never behind a backlog of samples
            self._on_swap(sw)
        self.intake.drain_aux()
        drills, acq = self._release(*self.intake.drills(payloads))
        try:
            self._drills(drills, acq)
        except Exception as exc:
            self.intake.dropped(exc)

    def _release(self, new: list[WrenchLike], acq: list[int]) -> tuple[list[WrenchLike], list[int]]:
        """The drill samples to compensate now, oldest first, with their acquisition times: all of
        them (pose_wait_s 0, or the motion predictor in use: the wrist stands in for the late
        states), else those whose robot states have arrived (PoseTrack.covers) or that waited
        pose_wait_s; the rest are held for the next batch or the ticker."""
        wait = self.s.pose_wait_ns
        held = self._held
        # with a motion model in force the wrist stands in for the states not yet there: nothing
        # waits for them (what was held before the model came goes out first, in order)
        predicted = self.predictor is not None and self.predictor.in_use
        if not wait or (predicted and not held):
            return new, acq
        now = time.time_ns()
        held.extend((a, w, now) for a, w in zip(acq, new, strict=True))
        out: list[WrenchLike] = []
        times: list[int] = []
        covers = self.poses.covers
        while held:
            stamp, w, since = held[0]
            if not predicted and not covers(stamp):
                # at most pose_wait_s past its stamp and past its arrival: a sample stamped seconds
                # ahead (a drill host clock ahead, within max_stamp_skew_s) held every later one
                if now - stamp < wait and now - since < wait:
                    break
                self.counters.pose_wait_expired += 1  # compensated with extrapolated states after all
            held.popleft()
            out.append(w)
            times.append(stamp)
            self._taken_ns = min(self._taken_ns, since)  # a held sample's own latency counts its wait
        return out, times

    def _drills(self, ws: list[WrenchLike], stamps: list[int]) -> None:
        """Compensate drill samples `ws`, paired with poses and wrist samples at `stamps` (their
        acquisition times), and publish their tips."""
        if not ws:
            return
        self.counters.drill += len(ws)
        act = self.active
        art = act.artifact
        s = self.s
        rolls, tilts, stale, moving, accs = self.poses.at_many(stamps)
        if self.predictor is not None:
            accs = self.predictor.acc_many(stamps, rolls, tilts, accs)
        wrists = self.wrists.at_many(stamps)
        for i, x in enumerate(wrists):
            if x is None:  # late or lost wrist samples: hold the newest (flagged stale), not remove nothing
                x = self.wrists.held(stamps[i], s.wrist_hold_ns)
                if x is not None:
                    wrists[i] = x
                    stale[i] = True
                    self.counters.wrist_held += 1
        if len(ws) < BATCH_MIN or not act.batch:
            tips = []
            for w, roll, tilt, st, mv, acc, wrist in zip(ws, rolls, tilts, stale, moving, accs, wrists, strict=True):
                pose = Pose(roll, tilt, st, mv, acc)
                tip = self._tip(w, pose, self._one(w, pose, wrist, art, act.offset, st), art is None)
                if tip is not None:
                    tips.append(tip)
        else:
            assert art is not None  # act.batch is False without an artifact (batch_consistent)
            self.counters.batched += len(ws)
            rows = compensate_rows([w.force + w.torque for w in ws], rolls, tilts, wrists, art, act.offset,
                                   stale=stale, moving=moving, drill_sensor=s.drill_sensor, limits=self.limits,
                                   acc=accs if s.inertia else None)
            tips = self._batch_tips(ws, rows, rolls, tilts)
        if not tips:
            return
        if self.intake.batched:  # the drill came in batches (RDT buffered mode): so do the tips
            self.tip_pub.put(encode_wire(tips))  # one encode: pack_batch's bytes, as the bridge's
        else:
            for tip in tips:
                self.tip_pub.put(encode_wire(tip))
        self.counters.published += len(tips)
        now = time.time_ns()
        lags = [now - w.stamp for w in ws]
        self.report.note_latency(lags, now - self._taken_ns)
        self.rt.load.lag.add_many(lags)  # health's lag: the same drill stamp -> tip out

    def _batch_tips(self, ws: list[WrenchLike], rows: Rows, rolls: list[float],
                    tilts: list[float]) -> list[msgspec.Struct]:
        """The tip messages of a batch from compensate_rows' columns, with `_tip`'s accounting done
        once per batch: no TipResult per sample, one finiteness check, one alarm update."""
        now = time.time_ns()
        d, cal, wrench = rows.tip_offset_m, rows.calibration, rows.wrench
        make, sqrt = self._tip_wire, math.sqrt
        tips: list[msgspec.Struct] = []
        mags: list[float] = []
        for w, r, tw, hf, fl in zip(ws, wrench, rows.tool_weight, rows.hand_force, rows.flags, strict=True):
            fx, fy, fz = r[4] / d, -r[3] / d, r[2]  # as `compensate` does it: the same bits
            m = sqrt(fx * fx + fy * fy + fz * fz)
            mags.append(m)
            tips.append(make(w.stamp, w.seq, (fx, fy, fz), m, r, tw, hf, cal, fl, now - w.stamp))
        # NaN and ±inf survive a sum: one check for the batch, sample by sample (`_tip`) only if it fails
        if not math.isfinite(sum(mags) + sum(map(sum, wrench)) + sum(map(sum, rows.tool_weight))
                             + sum(map(sum, rows.hand_force))):
            out = []
            for w, res, roll, tilt in zip(ws, rows.tip_results(), rolls, tilts, strict=True):
                tip = self._tip(w, Pose(roll, tilt, False, False), res, False)
                if tip is not None:
                    out.append(tip)
            return out
        self.report.note_tips(now, mags, rows.flags)
        if self.sender is not None:
            r = wrench[-1]
            self.sender.offer(ws[-1].stamp, (r[4] / d, -r[3] / d, r[2]), mags[-1], rows.flags[-1])
        if self.rezero.running is not None:
            for r, roll, tilt, fl in zip(wrench, rolls, tilts, rows.flags, strict=True):
                self.rezero.accumulate(tuple(r), roll, tilt, fl)  # type: ignore[arg-type]
        return tips

    def _one(self, w: WrenchLike, pose: Pose, wrist: Vec6 | None, art: ArtifactLike | None,
             offset: Vec6, stale: bool) -> TipResult:
        s = self.s
        return compensate(w.force + w.torque, pose.roll, pose.tilt, wrist, art, offset, stale=stale,
                          moving=pose.moving, drill_sensor=s.drill_sensor, limits=self.limits,
                          fallback_tip_offset_m=s.fallback_tip_offset_m, acc=pose.acc if s.inertia else None)

    def _tip(self, w: WrenchLike, pose: Pose, res: TipResult, uncalibrated: bool) -> msgspec.Struct | None:
        """The tip message of one drill sample as its wire struct (None: not publishable), and its
        accounting."""
        stamp = w.stamp
        now = time.time_ns()
        if not finite(res.force, res.magnitude, res.wrench, res.tool_weight, res.hand_force):
            # a non-finite model output: counted, never published
            self.counters.nonfinite += 1
            self.intake.error("TipForce: non-finite number in the compensated wrench")
            return None
        # TipResult holds TipForce's fields from force to flags, in order (tests/test_compensator_service.py)
        data = self._tip_wire(stamp, w.seq, *res, now - stamp)
        if uncalibrated:
            self.counters.no_calibration += 1
        self.report.note_tip(now, res.magnitude, res.flags, OUTSIDE_DOMAIN in res.flags)
        if self.sender is not None:
            self.sender.offer(stamp, res.force, res.magnitude, res.flags)
        if self.rezero.running is not None:
            self.rezero.accumulate(res.wrench, pose.roll, pose.tilt, res.flags)
        return data

    def _hand_over(self, sw: _Swap) -> None:
        self._pending_swap = sw  # the worker takes it before its next batch of samples

    def _swap_now(self, sw: _Swap) -> None:
        """No drill stream (or a long batch): the swap on the installing thread, between two samples."""
        with self._lock:
            if self._pending_swap is sw:
                self._on_swap(sw)

    def _on_swap(self, sw: _Swap) -> None:
        """Put a validated artifact in force (with `_lock` held, between two samples). Only the swap
        itself happens here; the reloader logs and publishes the event and status afterwards, off the
        worker, so the samples right after a swap do not wait for them."""
        self._pending_swap = None
        old = self.active
        sw.old_id, sw.offset_cleared = old.id, bool(old.rezero_stamp)
        self.active = Active(sw.artifact, source=sw.source, loaded_at=time.time_ns(), path=sw.path, batch=sw.batch)
        self.poses.latency_ns = pose_latency_ns(self.s.pose_latency_s, sw.artifact)
        self.counters.reloads += 1
        self.rezero.cancel("the calibration changed during the re-zero")
        sw.done.set()

    def _announce(self, sw: _Swap) -> None:
        log.info("compensator: calibration %s -> %s (%s)", sw.old_id or "none", sw.artifact.id, sw.source)
        cleared = "; re-zero offset cleared" if sw.offset_cleared else ""
        self.report.event("calibration", f"loaded {sw.artifact.id} from {sw.source} (was {sw.old_id or 'none'}){cleared}")
        self.report.publish_status()

    def _in_force(self) -> tuple[str, float, Vec6]:
        act = self.active
        d = lever_arm(act.artifact) if act.artifact is not None else self.s.fallback_tip_offset_m
        return act.id, d, act.offset

    def _set_offset(self, offset: Vec6, stamp: int, pose: tuple[float, float]) -> None:
        """A re-zero's new offset, with the calibration in force (on the worker)."""
        act = self.active
        self.active = Active(act.artifact, act.source, act.loaded_at, act.path, act.batch, offset,
                             rezero_stamp=stamp, rezero_pose=pose)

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
                art = self.reload.install(req.data, "push")
                return ControlReply(ok=True, error="", result={"calibration": art.id, **self.report.info(art)})
            if req.command == "rezero":
                return self.rezero.request(req.args)
            if req.command == "reload":
                self.reload.file_sig = None
                self.reload.check_file()
                return ControlReply(ok=True, error="", result={"calibration": self.active.id})
            if req.command == "status":
                return ControlReply(ok=True, error="", result=self.report.status().to_dict())
        except CalibrationError as exc:
            return ControlReply(ok=False, error=f"artifact refused: {exc}", result={})
        return ControlReply(ok=False, error=f"unknown command {req.command!r} (push, rezero, reload, status)",
                            result={})

    def _idle_drain(self) -> None:
        """The ticker's, while no drill sample wakes the worker: histories (and counters) kept current,
        and held drill samples (pose_wait_s) released once their states came or their wait is over."""
        with self._lock:
            self.intake.drain_aux()
            if self._held:
                self._taken_ns = time.time_ns()
                try:
                    self._drills(*self._release([], []))
                except Exception as exc:
                    self.intake.dropped(exc)


def payload_rate(rt: ServiceRuntime, sensor: str) -> float:
    sc = rt.cfg.sensors.get(sensor)
    return sc.payload_rate_hz if sc is not None else 1000.0
