"""One timeline for streams from several hosts: clock offsets, then the residual lag.

The clock offsets and the box-counter acquisition times live in `fsd_common.timebase` (the one
acquisition time of every sample, shared with export, `read_trial`, calibration and replay); they
are re-exported here.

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
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fsd_common.timebase import (  # noqa: F401 - re-exported: the analysis API predates fsd_common.timebase
    FT_RATE_HZ,
    ClockOffset,
    ClockSample,
    Dejitter,
    best_offset,
    dejitter,
    median_period,
    to_local,
)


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
