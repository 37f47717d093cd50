"""The compensator's inputs: drill payloads decoded and stamp-checked, the wrist and robot rings
drained into their histories. Malformed input is counted and dropped (a service never dies on its
input), and the last problem is kept for status and health."""

from __future__ import annotations

import logging
import time
from typing import Any, Protocol

import zenoh

from fsd_common.compensation.predict import MotionPredictor
from fsd_common.compensation.tracks import PoseTrack, WristTrack
from fsd_common.errors import CodecError
from fsd_common.messages import JointState, WrenchSample
from fsd_common.timebase import CounterClock
from services.compensator.state import Counters

log = logging.getLogger(__name__)

RECENT_ERROR_NS = 5_000_000_000  # a problem this recent makes the status degraded


class WrenchLike(Protocol):
    """What the compensator reads of a drill or wrist sample: a WrenchSample, or the read-only view
    `WrenchSample.decode_views` gives (the same fields, checked the same way)."""

    @property
    def stamp(self) -> int: ...
    @property
    def seq(self) -> int: ...
    @property
    def ft_seq(self) -> int: ...
    @property
    def force(self) -> tuple[float, float, float]: ...
    @property
    def torque(self) -> tuple[float, float, float]: ...


class Intake:
    """Runs on the worker (and on the ticker while no drill sample comes), under the worker's lock.

    Drill and wrist samples are paired with poses and with each other on their acquisition time
    (`CounterClock`: the box's 7000 Hz counter pinned by the least-delayed records), not on their
    receive stamp, which a stalled bridge makes tens of ms late for a whole burst."""

    def __init__(self, counters: Counters, poses: PoseTrack, wrists: WristTrack, max_stamp_skew_s: float,
                 predictor: MotionPredictor | None = None) -> None:
        self.counters = counters
        self.poses = poses
        self.wrists = wrists
        self.predictor = predictor  # fed the wrist samples too (predict_motion)
        self._max_skew_ns = int(max_stamp_skew_s * 1e9)
        self.wrist_rx: Any = None  # the wrist and robot subscriptions' ring channels (set at start)
        self.robot_rx: Any = None
        self._last_seq: dict[str, int] = {}  # per input: the last publisher `seq` seen
        self.batched = False  # the last drill payloads held batches (a bridge in RDT buffered mode)
        self._last_error = ""
        self._last_error_ns = 0
        self.drill_clock = CounterClock()
        self.wrist_clock = CounterClock()

    def drills(self, payloads: list[bytes]) -> tuple[list[WrenchLike], list[int]]:
        """The batch's drill samples that decode and are plausibly stamped, in arrival order (as
        read-only views: `WrenchSample.decode_views`), and their acquisition times."""
        drills: list[WrenchLike] = []
        stamps: list[int] = []
        now_ns = time.time_ns()  # one clock read per batch: the samples arrived within microseconds
        self.batched = False
        for payload in payloads:
            try:
                batch = WrenchSample.decode_views(payload)  # one sample, or a buffered-mode batch
            except Exception as exc:  # a service never dies on input
                self.dropped(exc)
                continue
            self.batched = self.batched or len(batch) > 1
            batch, st = self._plausible(batch, now_ns, "drill sample")
            drills += batch
            stamps += st
        if not drills:
            return drills, []
        self.counters.overflow += self._gaps("drill", [w.seq for w in drills])
        return drills, self.drill_clock.many([w.ft_seq for w in drills], stamps)

    def clock_counters(self) -> dict[str, int]:
        """For status and health: samples paired on their receive stamp, not the box counter's
        acquisition time (the counter has not yet shown that it counts host time, the first ~4 s of
        a stream, or it does not), and counters that stood still or stepped back (a restarted box)."""
        d, w = self.drill_clock, self.wrist_clock
        return {"receive_stamped": d.untrusted, "wrist_receive_stamped": w.untrusted,
                "counter_restarts": d.restarts + w.restarts}

    def _plausible(self, batch: list[WrenchLike], now_ns: int, what: str) -> tuple[list[WrenchLike], list[int]]:
        """The samples of a batch that are `plausible`ly stamped, and their stamps: the usual batch,
        every stamp within the skew, is told by its extremes."""
        stamps = [w.stamp for w in batch]
        skew = self._max_skew_ns
        if stamps and -skew <= min(stamps) - now_ns and max(stamps) - now_ns <= skew:
            return batch, stamps
        kept = [w for w in batch if self.plausible(w.stamp, now_ns, what)]
        return kept, [w.stamp for w in kept]

    def drain_aux(self) -> None:
        """Everything the wrist and robot rings hold, into their histories."""
        for rx, on in ((self.wrist_rx, self._on_wrist), (self.robot_rx, self._on_robot)):
            if rx is None:
                continue
            try:
                while (smp := rx.try_recv()) is not None:
                    try:
                        on(smp.payload.to_bytes())
                    except Exception as exc:  # a service never dies on input
                        self.dropped(exc)
            except zenoh.ZError:  # closed: stopping
                return

    def _gaps(self, stream: str, seqs: list[int]) -> int:
        """Samples of `stream` that never reached the worker: gaps in its publisher's `seq`. A ring
        dropped its oldest while the worker was behind (`queue_max` drill samples, AUX_RING wrist
        and robot ones), or the transport lost them."""
        last = self._last_seq.get(stream, 0)
        lost = 0
        for q in seqs:
            if last and q > last + 1:
                lost += q - last - 1
            last = q  # a smaller seq is a restarted publisher: start counting from it
        self._last_seq[stream] = last
        return lost

    def dropped(self, exc: Exception) -> None:
        if isinstance(exc, (CodecError, ValueError)):  # malformed input: count it and drop it
            self.counters.malformed += 1
            self.error(str(exc))
            return
        self.counters.errors += 1
        self.error(f"{type(exc).__name__}: {exc}")
        if self.counters.errors <= 3:
            log.exception("compensator: input dropped")

    def error(self, text: str) -> None:
        self._last_error = text
        self._last_error_ns = time.time_ns()

    def recent_error(self) -> str:
        return self._last_error if time.time_ns() - self._last_error_ns < RECENT_ERROR_NS else ""

    def on_miss(self, miss: Any) -> None:
        """Samples a publisher's cache could no longer give back (zenoh thread): counted, never hidden."""
        self.counters.missed += int(miss.nb)

    def plausible(self, stamp: int, now_ns: int, what: str) -> bool:
        """A stamp far from this host's clock (a day ahead, a sender whose clock is wrong) would
        stale every later sample or pair it with the wrong pose: count it and drop it."""
        skew = stamp - now_ns
        if -self._max_skew_ns <= skew <= self._max_skew_ns:
            return True
        self.counters.implausible_stamp += 1
        self.error(f"{what} stamped {skew / 1e9:+.3f} s from this host's clock (limit "
                   f"±{self._max_skew_ns / 1e9:g} s): dropped")
        return False

    def _on_robot(self, payload: bytes) -> None:
        js = JointState.decode(payload)
        self.counters.robot += 1
        if self.plausible(js.stamp, time.time_ns(), "robot state"):
            self.poses.add(js.stamp, js.name, js.position, js.velocity)
            if self.predictor is not None:  # the states now say what the robot did: the watchdog
                self.predictor.on_state()
            # after add: a state it refused (no roll/tilt) is someone else's, not a step in the bridge's seq
            self.counters.robot_overflow += self._gaps("robot", [js.seq])

    def _on_wrist(self, payload: bytes) -> None:
        now_ns = time.time_ns()
        batch = WrenchSample.decode_views(payload)
        self.counters.wrist += len(batch)
        batch, stamps = self._plausible(batch, now_ns, "wrist sample")
        if batch:
            acq, wrenches = self.wrist_clock.many([w.ft_seq for w in batch], stamps), [w.force + w.torque for w in batch]
            self.wrists.add_many(acq, wrenches)
            if self.predictor is not None:
                self.predictor.add_wrist(acq, wrenches)
            self.counters.wrist_overflow += self._gaps("wrist", [w.seq for w in batch])
