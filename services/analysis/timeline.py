"""One timeline for streams from several hosts: clock offsets, then the residual lag.

Clock offsets come from the NTP-style samples the recorder stores in every trial. One sample is the
four stamps (t0 local send, t1 remote receive, t2 remote send, t3 local receive), all ns:

    offset = ((t1 - t0) + (t2 - t3)) / 2      remote clock minus local clock
    delay  = (t3 - t0) - (t2 - t1)             round trip spent on the network

The sample with the smallest delay bounds the offset best (its error is at most delay / 2), so
that one is used. A remote stamp goes onto the local (recorder's) timeline as `t - offset`.

What remains after offsets is the residual lag between the drill's tip force and the phantom's
ground truth (different bridges, filtering, transport). `estimate_lag` finds it by normalised
cross-correlation of the two force magnitudes on a common uniform grid, refined to a fraction of
a grid step by fitting a parabola through the peak.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ClockSample:
    """One NTP-style exchange (ns): local send, remote receive, remote send, local receive."""

    t0: int
    t1: int
    t2: int
    t3: int

    @property
    def offset_ns(self) -> float:
        return ((self.t1 - self.t0) + (self.t2 - self.t3)) / 2.0

    @property
    def delay_ns(self) -> int:
        return (self.t3 - self.t0) - (self.t2 - self.t1)


@dataclass(frozen=True)
class ClockOffset:
    """The offset (remote minus local, ns) from the minimum-delay sample, with its error bound."""

    offset_ns: float
    delay_ns: int
    samples: int

    @property
    def bound_ns(self) -> float:
        return self.delay_ns / 2.0


def best_offset(samples: Iterable[ClockSample]) -> ClockOffset | None:
    """The minimum-delay sample's offset; None for no samples (same host: offset 0)."""
    ss = [s for s in samples if s.delay_ns >= 0]
    if not ss:
        return None
    best = min(ss, key=lambda s: s.delay_ns)
    return ClockOffset(best.offset_ns, best.delay_ns, len(ss))


def to_local(stamps_ns: np.ndarray, offset: ClockOffset | None) -> np.ndarray:
    """Remote stamps (ns) onto the local timeline."""
    s = np.asarray(stamps_ns, dtype=np.int64)
    if offset is None:
        return s
    return s - np.int64(round(offset.offset_ns))


def median_period(t_s: np.ndarray) -> float:
    d = np.diff(np.asarray(t_s, dtype=float))
    d = d[d > 0]
    return float(np.median(d)) if d.size else math.nan


@dataclass(frozen=True)
class Lag:
    """Residual lag: `signal` trails `reference` by `lag_s` (so signal(t) ≈ reference(t - lag_s))."""

    lag_s: float
    correlation: float
    grid_s: float

    def to_dict(self) -> dict[str, float]:
        return {"lag_s": self.lag_s, "correlation": self.correlation, "grid_s": self.grid_s}


def estimate_lag(
    t_ref: np.ndarray,
    x_ref: np.ndarray,
    t_sig: np.ndarray,
    x_sig: np.ndarray,
    *,
    max_lag_s: float = 0.5,
    grid_s: float | None = None,
) -> Lag:
    """Lag of `x_sig` behind `x_ref` (times in s) by normalised cross-correlation over ±max_lag_s.

    Both series are linearly resampled onto a uniform grid (default: the coarser median sample
    period) over their overlap. Returns lag 0 with correlation NaN when there is nothing to
    correlate (no overlap, or a constant signal).
    """
    t_ref, x_ref = np.asarray(t_ref, float), np.asarray(x_ref, float)
    t_sig, x_sig = np.asarray(t_sig, float), np.asarray(x_sig, float)
    if grid_s is None:
        grid_s = max(median_period(t_ref), median_period(t_sig))
    if not math.isfinite(grid_s) or grid_s <= 0:
        return Lag(0.0, math.nan, math.nan)
    lo, hi = max(t_ref[0], t_sig[0]), min(t_ref[-1], t_sig[-1])
    n = int((hi - lo) / grid_s) + 1
    k_max = int(math.ceil(max_lag_s / grid_s))
    if n < 2 * k_max + 3:
        k_max = max(1, (n - 3) // 2)
    if n < 5:
        return Lag(0.0, math.nan, grid_s)
    grid = lo + np.arange(n) * grid_s
    a = np.interp(grid, t_ref, x_ref)
    b = np.interp(grid, t_sig, x_sig)
    lags = np.arange(-k_max, k_max + 1)
    corr = np.array([_ncc(a, b, int(k)) for k in lags])
    if not np.any(np.isfinite(corr)):
        return Lag(0.0, math.nan, grid_s)
    i = int(np.nanargmax(corr))
    frac = 0.0
    if 0 < i < len(corr) - 1 and np.all(np.isfinite(corr[i - 1:i + 2])):
        y0, y1, y2 = corr[i - 1], corr[i], corr[i + 1]
        den = y0 - 2 * y1 + y2
        if den < 0:
            frac = float(np.clip(0.5 * (y0 - y2) / den, -0.5, 0.5))
    return Lag(float((lags[i] + frac) * grid_s), float(corr[i]), float(grid_s))


def _ncc(a: np.ndarray, b: np.ndarray, k: int) -> float:
    """Correlation coefficient of a[i] with b[i + k] (b delayed by k samples)."""
    if k >= 0:
        x, y = a[: len(a) - k], b[k:]
    else:
        x, y = a[-k:], b[: len(b) + k]
    if x.size < 3:
        return math.nan
    x = x - x.mean()
    y = y - y.mean()
    den = math.sqrt(float(x @ x) * float(y @ y))
    return float(x @ y) / den if den > 0 else math.nan


def interp_rows(t_new: np.ndarray, t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Linear interpolation of each column of x (n, k) or of x (n,) at t_new."""
    x = np.asarray(x, float)
    if x.ndim == 1:
        return np.interp(t_new, t, x)
    return np.column_stack([np.interp(t_new, t, x[:, j]) for j in range(x.shape[1])])


def in_intervals(t: np.ndarray, intervals: Sequence[tuple[float, float]]) -> np.ndarray:
    """Boolean mask of the times that fall inside any closed interval."""
    t = np.asarray(t, float)
    mask = np.zeros(t.shape, dtype=bool)
    for a, b in intervals:
        mask |= (t >= a) & (t <= b)
    return mask


FT_RATE_HZ = 7000  # the Net F/T box's internal sample counter (ft_sequence) runs at 7000 Hz


@dataclass(frozen=True)
class Dejitter:
    """How `dejitter` moved a stream's stamps: the receive delay it removed (ms)."""

    applied: bool
    p50_ms: float
    p95_ms: float
    max_ms: float
    reason: str = ""


def dejitter(stamp_ns: np.ndarray, ft_seq: np.ndarray, *, window_s: float = 2.0,
             tick_hz: float = FT_RATE_HZ) -> tuple[np.ndarray, Dejitter]:
    """Acquisition times from the box's own sample counter instead of the host receive stamps.

    A Net F/T record's host stamp is its *receive* time: true time plus a delay that is never
    negative and, on a busy host, sometimes tens of ms. The box's ft_sequence counts its 7000 Hz
    internal samples, so x = ft_seq / 7000 s is the acquisition time on the box's clock. The
    least-delayed records (the minimum of stamp - x in each `window_s`) pin the box clock to the
    host clock; a line through them (offset and rate: the box's crystal against the host's clock)
    maps every x to a host time. Returns the stamps unchanged when the counter is not strictly
    increasing (a box restart inside the trial) or there are too few records.
    """
    s = np.asarray(stamp_ns, dtype=np.int64)
    q = np.asarray(ft_seq, dtype=np.int64)
    if s.size < 10 or q.size != s.size:
        return s, Dejitter(False, math.nan, math.nan, math.nan, "too few records")
    if np.any(np.diff(q) <= 0):
        return s, Dejitter(False, math.nan, math.nan, math.nan, "ft_sequence not increasing (box restart?)")
    x = (q - q[0]).astype(float) * (1e9 / tick_hz)          # ns since the first record, box clock
    host_span = float(s[-1] - s[0])
    if host_span <= 0 or not 0.8 < x[-1] / host_span < 1.25:  # a stall may delay the last record
        return s, Dejitter(False, math.nan, math.nan, math.nan, "counter does not run at 7000 Hz of host time")
    r = (s - s[0]).astype(float) - x                          # receive delay + clock offset/drift
    span = x[-1]
    nwin = max(1, int(span / (window_s * 1e9)))
    edges = np.linspace(0.0, span, nwin + 1)
    xs, rs = [], []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        m = (x >= a) & (x <= b)
        if m.any():
            i = np.flatnonzero(m)[np.argmin(r[m])]
            xs.append(x[i])
            rs.append(r[i])
    if len(xs) >= 2:
        slope, icpt = np.polyfit(np.asarray(xs), np.asarray(rs), 1)
    else:
        slope, icpt = 0.0, float(rs[0])
    if abs(slope) > 1e-3:  # a 7000 Hz counter agrees with the host clock to far better than 1000 ppm
        return s, Dejitter(False, math.nan, math.nan, math.nan, "counter does not run at 7000 Hz")
    fitted = icpt + slope * x
    delay = r - fitted
    if np.min(delay) < -50e6:  # more than 50 ms "early": the counter does not track the clock
        return s, Dejitter(False, math.nan, math.nan, math.nan, "counter and stamps disagree")
    out = s[0] + np.round(x + fitted).astype(np.int64)
    d = np.clip(delay, 0.0, None) / 1e6
    return out, Dejitter(True, float(np.median(d)), float(np.percentile(d, 95)), float(np.max(d)))
