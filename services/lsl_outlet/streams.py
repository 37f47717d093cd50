"""What each LSL stream is: its channels (labels, units, types) and the StreamInfo describing it, and
the map from fsd's acquisition times (CLOCK_REALTIME ns) to LSL's `local_clock()` (seconds).

Nothing here touches Zenoh; `pylsl` is passed in (it is an optional extra, imported by the service
only when it runs), so this module imports without it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

from services.lsl_outlet.config import Settings, Source

WRENCH_TYPE = "Wrench"  # LSL content type of a 6-axis sensor's stream (no XDF standard type exists)
TIP_TYPE = "Force"  # ... of the tip force


@dataclass(frozen=True)
class Channel:
    label: str
    unit: str
    type: str


# the labels of `fsd export` (force_x ... torque_z, magnitude), the units of the wire (SI)
WRENCH_CHANNELS = tuple(Channel(f"force_{a}", "N", "Force") for a in "xyz") + \
    tuple(Channel(f"torque_{a}", "N·m", "Torque") for a in "xyz")
TIP_CHANNELS = tuple(Channel(f"force_{a}", "N", "Force") for a in "xyz") + (Channel("magnitude", "N", "Force"),)

TIME_NOTE = ("acquisition time: the Net F/T box's 7000 Hz sample counter pinned to the bridge host's clock by "
             "the least-delayed records (fsd_common.timebase.CounterClock), mapped to local_clock() of the "
             "outlet's host; the receive stamp until the counter has proven itself (~2 s)")
TIP_TIME_NOTE = ("acquisition time of the drill record the tip was computed from (joined by seq and stamp), "
                 "mapped to local_clock() of the outlet's host")


def channels(src: Source) -> tuple[Channel, ...]:
    return TIP_CHANNELS if src.is_tip else WRENCH_CHANNELS


def stream_info(lsl: Any, s: Settings, src: Source, key: str) -> Any:
    """The pylsl.StreamInfo of `src`: double64 channels (a force keeps every bit it had on the wire),
    the session's rate, and in the description the XDF meta-data convention's
    `<channels><channel><label/><unit/><type/></channel>...` plus an `<fsd>` block (session, key,
    frame, which time the stamps are)."""
    chans = channels(src)
    info = lsl.StreamInfo(s.stream_name(src), TIP_TYPE if src.is_tip else WRENCH_TYPE, len(chans), float(src.rate_hz),
                          lsl.cf_double64, s.stream_source_id(src))
    desc = info.desc()
    node = desc.append_child("channels")
    for c in chans:
        ch = node.append_child("channel")
        ch.append_child_value("label", c.label)
        ch.append_child_value("unit", c.unit)
        ch.append_child_value("type", c.type)
    fsd = desc.append_child("fsd")
    fsd.append_child_value("session", s.session)
    fsd.append_child_value("source", src.name)
    fsd.append_child_value("key", key)
    fsd.append_child_value("frame", src.frame)
    fsd.append_child_value("time", TIP_TIME_NOTE if src.is_tip else TIME_NOTE)
    return info


STEP_S = 0.001  # the offset moved by more than this: a clock step, followed at once
SMOOTHING = 0.25  # else: this share of the change per refresh
MAX_BRACKET_S = 100e-6  # a read whose two local_clock() calls are further apart than this was preempted


class LslClock:
    """fsd time (integer ns since the Unix epoch, CLOCK_REALTIME) -> LSL time (`local_clock()`, s).

    LSL timestamps are on `local_clock()`, a steady clock with an arbitrary origin; every fsd time
    is on the wall clock. So LSL time = wall time + offset, offset = local_clock() - wall clock,
    read with the wall clock bracketed by two local_clock() calls (the tightest of a few reads).

    The offset is measured again every `refresh_s`, not only once at start: the wall clock is the one
    NTP or chrony (or an admin) *steps*, which steady_clock never does, and on some systems the two
    are slewed at different rates, so an offset from start would drift or, after a step, put every
    later sample off by the step. A change above STEP_S is such a step and is followed at once
    (counted in `steps`); a smaller one is read noise or slow drift and is followed by SMOOTHING of
    it per refresh, so the stamps an inlet sees do not jitter with the reads.

    Times are kept relative to `ref_ns` (the wall clock at start), so the float seconds stay small
    and keep sub-microsecond precision (1.8e9 s in a double resolves only ~0.24 us)."""

    def __init__(self, local_clock: Any, refresh_s: float = 1.0) -> None:
        self._local_clock = local_clock
        self.refresh_s = refresh_s
        self.ref_ns = time.time_ns()
        self.steps = 0
        self.offset_s = self._tightest()[1]  # at start even a preempted read beats none
        self._next = time.monotonic() + refresh_s

    def refresh(self, force: bool = False) -> None:
        """Measure the offset again when due (every refresh_s)."""
        now = time.monotonic()
        if not force and now < self._next:
            return
        self._next = now + self.refresh_s
        width, new = self._tightest()
        if width > MAX_BRACKET_S:  # every read was preempted: keep the offset we have
            return
        change = new - self.offset_s
        if abs(change) > STEP_S:
            self.steps += 1
            self.offset_s = new
        else:
            self.offset_s += SMOOTHING * change

    def _tightest(self) -> tuple[float, float]:
        """(bracket width, local_clock() - (wall clock - ref_ns)), s, of the tightest of five reads."""
        best = (math.inf, 0.0)  # the first read always replaces it
        for _ in range(5):
            a = self._local_clock()
            wall = time.time_ns()
            b = self._local_clock()
            if b - a < best[0]:
                best = (b - a, (a + b) / 2 - (wall - self.ref_ns) * 1e-9)
        return best

    def lsl_time(self, ns: int) -> float:
        """The LSL time (local_clock() seconds) of fsd time `ns`."""
        return (ns - self.ref_ns) * 1e-9 + self.offset_s
