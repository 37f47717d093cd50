"""The compensator's inputs: drill payloads decoded into arrays and stamp-checked, the wrist and
robot rings drained into their histories. Malformed input is counted and dropped (a service never
dies on its input), and the last problem is kept for status and health.

Drill and wrist payloads are decoded into columns (fsd_common.columns), not into a checked message
per sample: at 7 kHz per sensor that object was the largest single cost of the worker (issue 17)."""

from __future__ import annotations

import logging
import time
from typing import Any, NamedTuple

import numpy as np
import zenoh

from fsd_common.columns import ColumnDecoder
from fsd_common.compensation.tracks import PoseTrack, WristTrack
from fsd_common.errors import CodecError
from fsd_common.messages import JointState, WrenchSample
from services.compensator.state import Counters

log = logging.getLogger(__name__)

RECENT_ERROR_NS = 5_000_000_000  # a problem this recent makes the status degraded


class DrillBatch(NamedTuple):
    """Drill samples in arrival order, as arrays."""

    stamp: np.ndarray  # (N,) int64, ns
    seq: np.ndarray  # (N,) int64, the bridge's counter
    wrench: np.ndarray  # (N, 6) raw [fx, fy, fz, tx, ty, tz]

    def __len__(self) -> int:  # type: ignore[override]  # samples, not fields
        return len(self.stamp)

    def take(self, rows: Any) -> DrillBatch:
        return DrillBatch(self.stamp[rows], self.seq[rows], self.wrench[rows])


NO_DRILLS = DrillBatch(np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros((0, 6)))
_WRENCH_FIELDS = ("stamp", "seq", "force", "torque")


def join(batches: list[DrillBatch]) -> DrillBatch:
    if not batches:
        return NO_DRILLS
    if len(batches) == 1:
        return batches[0]
    return DrillBatch(np.concatenate([b.stamp for b in batches]), np.concatenate([b.seq for b in batches]),
                      np.concatenate([b.wrench for b in batches]))


class Intake:
    """Runs on the worker (and on the ticker while no drill sample comes), under the worker's lock."""

    def __init__(self, counters: Counters, poses: PoseTrack, wrists: WristTrack, max_stamp_skew_s: float) -> None:
        self.counters = counters
        self.poses = poses
        self.wrists = wrists
        self._max_skew_ns = int(max_stamp_skew_s * 1e9)
        self.wrist_rx: Any = None  # the wrist and robot subscriptions' ring channels (set at start)
        self.robot_rx: Any = None
        self._last_seq = 0
        self._wrenches = ColumnDecoder(WrenchSample, _WRENCH_FIELDS)
        self.batched = False  # the last drill payloads held batches (a bridge in RDT buffered mode)
        self._last_error = ""
        self._last_error_ns = 0

    def drills(self, payloads: list[bytes]) -> DrillBatch:
        """The batch's drill samples that decode and are plausibly stamped, in arrival order."""
        now_ns = time.time_ns()  # one clock read per batch: the samples arrived within microseconds
        self.batched = False
        parts: list[DrillBatch] = []
        for payload in payloads:
            try:
                c = self._wrenches.decode(payload)  # one sample, or a buffered-mode batch
            except Exception as exc:  # a service never dies on input
                self.dropped(exc)
                continue
            self.batched = self.batched or len(c["stamp"]) > 1
            parts.append(DrillBatch(c["stamp"], c["seq"], np.hstack((c["force"], c["torque"]))))
        drills = join(parts)
        if len(drills):
            ok = self.plausible_many(drills.stamp, now_ns, "drill sample")
            if not ok.all():
                drills = drills.take(ok)
            self._count_gaps(drills.seq)
        return drills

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

    def _count_gaps(self, seq: np.ndarray) -> None:
        """Drill samples that never reached the worker (the ring overflowed while it fell more than
        `queue_max` behind, or the transport lost them) show as gaps in the bridge's `seq` (a smaller
        seq is a restarted bridge: counting starts again from it)."""
        if not len(seq):
            return
        prev = np.empty_like(seq)
        prev[0] = self._last_seq
        prev[1:] = seq[:-1]
        gap = (prev != 0) & (seq > prev + 1)
        if gap.any():
            self.counters.overflow += int((seq[gap] - prev[gap] - 1).sum())
        self._last_seq = int(seq[-1])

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

    def plausible_many(self, stamps: np.ndarray, now_ns: int, what: str) -> np.ndarray:
        """`plausible` for an array of stamps: which to keep (the others counted, the first named)."""
        ok = (stamps >= now_ns - self._max_skew_ns) & (stamps <= now_ns + self._max_skew_ns)  # no int64 overflow
        if not ok.all():
            bad = np.flatnonzero(~ok)
            self.counters.implausible_stamp += len(bad) - 1
            self.plausible(int(stamps[bad[0]]), now_ns, what)  # counts the first and says why
        return ok

    def _on_robot(self, payload: bytes) -> None:
        js = JointState.decode(payload)
        self.counters.robot += 1
        if self.plausible(js.stamp, time.time_ns(), "robot state"):
            self.poses.add(js.stamp, js.name, js.position, js.velocity)

    def _on_wrist(self, payload: bytes) -> None:
        now_ns = time.time_ns()
        c = self._wrenches.decode(payload)
        stamps = c["stamp"]
        self.counters.wrist += len(stamps)
        ok = self.plausible_many(stamps, now_ns, "wrist sample")
        w = np.hstack((c["force"], c["torque"]))
        if not ok.all():
            stamps, w = stamps[ok], w[ok]
        self.wrists.add_many(stamps.tolist(), list(map(tuple, w.tolist())))
