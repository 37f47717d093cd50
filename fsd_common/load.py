"""How loaded a service is, measured by the service itself: its CPU share, its input lag and its
scheduling stalls, for its health (docs/overload.md).

`ServiceRuntime` owns one `LoadMeter` per service and adds its figures to every health message's
`counters`, so every service reports them without code of its own; a service that receives
timestamped data also feeds `rt.load.lag` (or hands its own `LagWindow` in its `HealthSnapshot`).
The figures are integers with their unit in the name (as `counters` is a map of integers):

| counter | what |
|---|---|
| `cpu_permille` | process CPU time (all threads, user + system) / wall time since the last health message, x1000 (1000 = one core busy) |
| `lag_n` | samples whose lag was measured in that period |
| `lag_p50_us`, `lag_p99_us`, `lag_max_us` | their lag: when the service handled a sample minus the sample's acquisition time |
| `lag_late` | of those, how many were later than `OVERLOAD_LAG_P99_S` (250 ms): summed over a trial, more than 1 % of `lag_n` is a p99 above it |
| `stalls` | since the start: how often the meter's own thread, asking to sleep `TICK_S` (10 ms), woke more than `STALL_S` (50 ms) late |
| `stall_max_ms` | the latest wake-up of that thread in the period (ms; 0 when none was late by more than a tick) |

A stall is the process not getting the CPU (a busy host), the GIL (a thread holding it in C), or
every thread stopped (a garbage collection): whatever it was, every thread of the service was that
late too. Lags are kept in buckets an eighth of an octave wide (`LagHistogram`): a quantile is the
upper edge of its bucket, at most 12.5 % (and 1 us) above the true value.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass

TICK_S = 0.010   # the stall thread's sleep
STALL_S = 0.050  # a wake-up later than this past its tick is a stall

# The overload rule (docs/overload.md), one place for its numbers: a trial's required stream whose
# rate while it streamed is below OVERLOAD_RATE x nominal, or whose lag p99 at the recorder is above
# OVERLOAD_LAG_P99_S, makes the trial `overloaded` (services/recorder/streams.py); the live views
# flag a service whose last health period had a stall or a lag p99 above OVERLOAD_LAG_P99_S.
OVERLOAD_RATE = 0.9
OVERLOAD_LAG_P99_S = 0.25
LATE_NS = int(OVERLOAD_LAG_P99_S * 1e9)  # a sample this late counts in `lag_late`
_BUCKETS = 8 * 48  # up to 2**44 us (~200 days) of lag; anything beyond lands in the last bucket


def _bucket(us: int) -> int:
    """The bucket of a lag in us: 0..15 exact, then 8 per octave (bit length e, top 4 bits)."""
    if us < 16:
        return us if us > 0 else 0
    e = us.bit_length()
    i = 8 * e - 32 + (us >> (e - 4))
    return i if i < _BUCKETS else _BUCKETS - 1


def _upper_us(i: int) -> int:
    """The upper edge (us) of bucket i: every lag in it is at most this."""
    if i < 16:
        return i
    e, top = i // 8 + 3, i % 8 + 8
    return ((top + 1) << (e - 4)) - 1


@dataclass(frozen=True)
class LagFigures:
    """Quantiles of a set of lags (us); all 0 when `n` is 0."""

    n: int = 0
    p50_us: int = 0
    p99_us: int = 0
    max_us: int = 0
    late: int = 0  # later than LATE_NS

    def counters(self) -> dict[str, int]:
        return {"lag_n": self.n, "lag_p50_us": self.p50_us, "lag_p99_us": self.p99_us, "lag_max_us": self.max_us,
                "lag_late": self.late}


class LagHistogram:
    """Lags in log buckets: bounded memory whatever the count, ~0.3 us per `add` in CPython."""

    __slots__ = ("counts", "n", "max_us", "late")

    def __init__(self) -> None:
        self.counts = [0] * _BUCKETS
        self.n = 0
        self.max_us = 0
        self.late = 0

    def add(self, lag_ns: int) -> None:
        us = lag_ns // 1000
        self.counts[_bucket(us)] += 1
        self.n += 1
        if us > self.max_us:
            self.max_us = us
        if lag_ns > LATE_NS:
            self.late += 1

    def add_many(self, lags_ns: Iterable[int]) -> None:
        for lag in lags_ns:
            self.add(lag)

    def quantile_us(self, q: float) -> int:
        """The upper edge of the bucket holding quantile q (0..1); 0 when empty."""
        if self.n == 0:
            return 0
        rank = max(1, int(q * self.n + 0.999999))  # the ceil(q n)-th smallest
        seen = 0
        for i, c in enumerate(self.counts):
            seen += c
            if seen >= rank:
                return min(_upper_us(i), self.max_us) if i < _BUCKETS - 1 else self.max_us
        return self.max_us

    def figures(self) -> LagFigures:
        if self.n == 0:
            return LagFigures()
        return LagFigures(self.n, self.quantile_us(0.5), self.quantile_us(0.99), self.max_us, self.late)


class LagWindow:
    """The lags of the current health period: `add` from the one thread that handles samples,
    `take` (the period's figures, and a fresh period) from the health thread. The hand-over swaps
    the histogram whole, so neither waits for a lock; an `add` racing the swap may land in the
    period that just ended (and be lost): one sample of a period, never a wrong figure."""

    def __init__(self) -> None:
        self._h = LagHistogram()

    def add(self, lag_ns: int) -> None:
        self._h.add(lag_ns)

    def add_many(self, lags_ns: Iterable[int]) -> None:
        self._h.add_many(lags_ns)

    def take(self) -> LagFigures:
        h, self._h = self._h, LagHistogram()
        return h.figures()


class StallWatch:
    """A thread that sleeps TICK_S at a time and counts the wake-ups more than STALL_S late."""

    def __init__(self, stop: threading.Event, *, tick_s: float = TICK_S, stall_s: float = STALL_S) -> None:
        self.tick_s = tick_s
        self.stall_s = stall_s
        self.stalls = 0
        self._late_max_s = 0.0  # the latest wake-up of the current period
        self._stop = stop
        self._thread = threading.Thread(target=self._run, name="load-stalls", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def join(self, timeout: float) -> None:
        if self._thread.is_alive():
            self._thread.join(timeout)

    def _run(self) -> None:
        tick, stall = self.tick_s, self.stall_s
        clock = time.perf_counter
        while not self._stop.is_set():
            t0 = clock()
            time.sleep(tick)
            late = clock() - t0 - tick
            if late > self._late_max_s:
                self._late_max_s = late
            if late > stall:
                self.stalls += 1

    def take_late_max_s(self) -> float:
        late, self._late_max_s = self._late_max_s, 0.0
        return late


class LoadMeter:
    """A service's CPU share, input lag and stalls over each health period (module docstring)."""

    def __init__(self, stop: threading.Event) -> None:
        self.lag = LagWindow()
        self.stall = StallWatch(stop)
        self._cpu0 = time.process_time()
        self._wall0 = time.monotonic()

    def start(self) -> None:
        self.stall.start()

    def join(self, timeout: float) -> None:
        self.stall.join(timeout)

    def figures(self, lag: LagWindow | None = None) -> dict[str, int]:
        """The counters of the period since the last call (see the module docstring); `lag`: the
        service's own window instead of `self.lag`."""
        cpu, wall = time.process_time(), time.monotonic()
        dcpu, dwall = cpu - self._cpu0, wall - self._wall0
        self._cpu0, self._wall0 = cpu, wall
        late = self.stall.take_late_max_s()
        out = {"cpu_permille": round(1000 * dcpu / dwall) if dwall > 0 else 0}
        out |= (lag if lag is not None else self.lag).take().counters()
        out |= {"stalls": self.stall.stalls,
                "stall_max_ms": round(late * 1000) if late > self.stall.tick_s else 0}
        return out


def live_overload(counters: dict[str, int]) -> str:
    """Why a service's last health says it is overloaded (a stall in its last period, or a lag p99
    above OVERLOAD_LAG_P99_S), or "" when it does not."""
    why = []
    stall_ms = counters.get("stall_max_ms", 0)
    if stall_ms > STALL_S * 1000:
        why.append(f"stalled {stall_ms} ms")
    lag_ms = counters.get("lag_p99_us", 0) / 1000
    if lag_ms > OVERLOAD_LAG_P99_S * 1000:
        why.append(f"lag p99 {lag_ms:.0f} ms")
    return ", ".join(why)


LOAD_COUNTERS = ("cpu_permille", "lag_n", "lag_p50_us", "lag_p99_us", "lag_max_us", "lag_late", "stalls",
                 "stall_max_ms")
