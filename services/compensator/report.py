"""What the compensator says about itself: tip/alarm (periodic: silence means failure), trial
events, compensator/status and health.

The worker tells it about each published tip sample (`note_tip`: the alarm and the in-domain
share); the ticker thread (`tick`) sends the alarm when the worker has not, status at 1 Hz, and
drains the wrist and robot rings while no drill sample wakes the worker.
"""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from fsd_common.compensation.pipeline import OUTSIDE_DOMAIN, ArtifactLike
from fsd_common.compensation.tracks import PoseTrack, WristTrack
from fsd_common.gcwatch import GcWatch
from fsd_common.messages import TipAlarm, TrialEvent
from fsd_common.service import HealthSnapshot, RateMeter, ServiceRuntime
from services.compensator.alarm import LIMIT, OK, STALE, ForceAlarm
from services.compensator.config import Settings
from services.compensator.intake import Intake
from services.compensator.messages import CompensatorStatus
from services.compensator.reload import Reloader
from services.compensator.state import Active, Counters

DOMAIN_WINDOW = 1000  # tip samples the status's in_domain share is taken over (10 s at 100 Hz)


class Reporter:
    """Reads the calibration in force through `active()`, the inputs' last problem from `intake`,
    the refusals from `reload`, the histories' counters from `poses` and `wrists`."""

    def __init__(self, rt: ServiceRuntime, service: str, settings: Settings, counters: Counters,
                 active: Callable[[], Active], intake: Intake, reload: Reloader, poses: PoseTrack,
                 wrists: WristTrack) -> None:
        self.rt = rt
        self.s = settings
        self.counters = counters
        self._active = active
        self._intake = intake
        self._reload = reload
        self._poses = poses
        self._wrists = wrists
        self.alarm = ForceAlarm(settings.warn_n, settings.limit_n, settings.hysteresis_n)
        self.alarm_pub = rt.publisher(rt.keys.tip_alarm)
        self.status_pub = rt.publisher(rt.keys.status(service), rate_hz=1.0)
        self.event_pub = rt.publisher(rt.keys.trial_event, rate_hz=1.0)
        self._pub_lock = threading.Lock()  # the worker, the ticker and the control thread publish here
        self._alarm_period_ns = int(1e9 / settings.alarm_rate_hz)
        self._last_alarm_ns = 0
        self.last_tip_ns = 0
        self._domain: deque[bool] = deque()  # the last DOMAIN_WINDOW tip samples: hand wrench outside the domain?
        self._outside_recent = 0
        # the last DOMAIN_WINDOW tips' latencies, ns: from the drill stamp, and from the worker's take
        self._latency: deque[int] = deque(maxlen=DOMAIN_WINDOW)
        self._compute: deque[int] = deque(maxlen=DOMAIN_WINDOW)
        self.rate = RateMeter()
        self.scheduling = "other"  # set by run() (compensator.realtime_priority)
        self.gc: GcWatch | None = None  # set by run(): the garbage collector's pauses
        self.sender: Any = None  # the robot tip sender (robot.send_tip), for its counters
        self.predictor: Any = None  # the motion predictor (predict_motion), for its state

    # --- from the worker, per tip sample -------------------------------------------------------------

    def note_latency(self, lags_ns: list[int], compute_ns: int) -> None:
        """The published tips of one batch: each one's drill stamp -> publish, and the batch's
        ring -> publish."""
        self._latency.extend(lags_ns)
        self._compute.extend([compute_ns] * len(lags_ns))

    def motion_model(self) -> dict[str, float]:
        """The motion predictor's state (CompensatorStatus.motion_model); empty when it is off."""
        p = self.predictor
        if p is None:
            return {}
        out = {"fits": float(p.fits), "predicted": float(p.predicted), "withdrawn": float(p.withdrawn)}
        return out | (p.model.summary() if p.model is not None else {"used": 0.0})

    def latency(self) -> dict[str, float]:
        """Percentiles of the recent tips' latencies, ms (CompensatorStatus.latency)."""
        out: dict[str, float] = {}
        for name, window in (("stamp", self._latency), ("compute", self._compute)):
            if window:
                ms = sorted(window)
                n = len(ms)
                out |= {f"{name}_p50": round(ms[n // 2] / 1e6, 3), f"{name}_p99": round(ms[min(n - 1, n * 99 // 100)] / 1e6, 3),
                        f"{name}_max": round(ms[-1] / 1e6, 3)}
        return out

    def note_tip(self, now_ns: int, magnitude: float, flags: tuple[str, ...], outside: bool) -> None:
        self._domain.append(outside)
        if outside:
            self.counters.hand_outside_domain += 1
            self._outside_recent += 1
        if len(self._domain) > DOMAIN_WINDOW:
            self._outside_recent -= self._domain.popleft()
        self.last_tip_ns = now_ns
        before = self.alarm.state
        # on a change at once; otherwise once per alarm period, from here while samples come (this
        # thread is awake anyway; the ticker only covers silence)
        if self.alarm.update(magnitude, flags) != before or now_ns - self._last_alarm_ns >= self._alarm_period_ns:
            self.publish_alarm(now_ns)

    def note_tips(self, now_ns: int, magnitudes: list[float], flags: list[tuple[str, ...]]) -> None:
        """`note_tip` for each sample of a batch, all at `now_ns`. A batch with no flag whose every
        magnitude is below warn less the hysteresis (ok) or at or above the limit (limit) puts the
        alarm in that state whatever it was, so it is done once: the same state, counters and alarm
        messages as sample by sample."""
        a = self.alarm
        state = None
        if not any(flags):
            if max(magnitudes) < a.warn_n - a.hysteresis_n:
                state = OK
            elif min(magnitudes) >= a.limit_n:
                state = LIMIT
        if state is None:
            for m, fl in zip(magnitudes, flags, strict=True):
                self.note_tip(now_ns, m, fl, OUTSIDE_DOMAIN in fl)
            return
        dom = self._domain
        dom.extend([False] * len(magnitudes))
        while len(dom) > DOMAIN_WINDOW:
            self._outside_recent -= dom.popleft()
        self.last_tip_ns = now_ns
        before = a.state
        # the first sample sets the state (and publishes as note_tip would: on a change or when the
        # period is over, the same for every sample at one now_ns); the others leave it as it is
        a.state, a.magnitude, a.flags = state, magnitudes[0], ()
        if before != state or now_ns - self._last_alarm_ns >= self._alarm_period_ns:
            self.publish_alarm(now_ns)
        a.magnitude = magnitudes[-1]

    # --- the ticker --------------------------------------------------------------------------------

    def tick(self, idle_drain: Callable[[], None]) -> None:
        """The alarm when the worker has not sent one for a period and a quarter (so at least 80 % of
        `alarm_rate_hz`, also while no sample comes: silence means failure), status at 1 Hz, and
        `idle_drain()` while no drill sample wakes the worker."""
        stop = self.rt.stop
        slack_ns = int(self._alarm_period_ns * 1.25)
        next_status = time.monotonic()
        while not stop.is_set():
            now_ns = time.time_ns()
            due = self._last_alarm_ns + slack_ns
            if now_ns >= due:
                self.publish_alarm(now_ns)
                due = now_ns + slack_ns
            if time.monotonic() >= next_status:
                self.publish_status()
                next_status = time.monotonic() + 1.0
            if now_ns - self.last_tip_ns > slack_ns:  # idle worker: keep the histories (and counters) current
                idle_drain()
            stop.wait(max(0.0, (due - time.time_ns()) / 1e9))

    # --- messages ------------------------------------------------------------------------------------

    def alarm_state(self, now_ns: int) -> str:
        if self.last_tip_ns == 0 or now_ns - self.last_tip_ns > self.s.alarm_stale_ns:
            return STALE
        return self.alarm.state

    def publish_alarm(self, now_ns: int) -> None:
        a = self.alarm
        msg = TipAlarm(stamp=now_ns, state=self.alarm_state(now_ns), magnitude=a.magnitude,
                       warn_level=a.warn_n, limit_level=a.limit_n, flags=list(a.flags))
        self._last_alarm_ns = now_ns
        with self._pub_lock:
            self.alarm_pub.put(msg)

    def event(self, event: str, text: str) -> None:
        with self._pub_lock:
            self.event_pub.put(TrialEvent(stamp=time.time_ns(), session=self.rt.keys.session, trial="", label="",
                                          event=event, text=text))

    @staticmethod
    def info(art: ArtifactLike | None) -> dict[str, str]:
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
        act = self._active()
        state = "no-calibration" if act.artifact is None else ("degraded" if self._intake.recent_error() else "ok")
        return CompensatorStatus(
            stamp=time.time_ns(), name=self.rt.name, state=state, calibration=act.id, source=act.source,
            loaded_at=act.loaded_at, artifact_path=act.path, watch_path=str(self.s.artifact),
            info=self.info(act.artifact),
            offset=act.offset, rezero_stamp=act.rezero_stamp, rezero_pose=act.rezero_pose,
            last_refusal=self._reload.last_refusal, refused_at=self._reload.refused_at, send_tip=self.s.send_tip,
            scheduling=self.scheduling,
            counters=self.counters.as_dict() | self._intake.clock_counters() | self._gc_counters(),
            latency=self.latency(), motion_model=self.motion_model(), in_domain=self.in_domain_share(),
        )

    def _gc_counters(self) -> dict[str, int]:
        return self.gc.counters() if self.gc is not None else {}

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
        act = self._active()
        rate = self.rate.update(c.published)
        silent = self.last_tip_ns == 0 or time.time_ns() - self.last_tip_ns > 1e9
        state = "degraded" if act.artifact is None or silent else "ok"
        err = self._intake.recent_error() or ("no calibration loaded" if act.artifact is None else "")
        if silent and not err:
            err = "no drill samples"
        counters = c.as_dict() | self._intake.clock_counters() | self._gc_counters() | {
            "pose_out_of_order": self._poses.out_of_order, "wrist_out_of_order": self._wrists.out_of_order}
        if self.sender is not None:
            counters |= self.sender.counters()
        return HealthSnapshot(state=state, rate_hz=rate, counters=counters, last_error=err)
