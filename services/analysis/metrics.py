"""The paper's accuracy metrics on plain arrays (forces in N, returned in N).

Conventions, stated once:
- Errors are computed sample by sample over *contact* samples only (the segmented drilling events),
  between the drill's tip force and the zeroed phantom force on one timeline.
- RMSE = sqrt(mean(e²)); max error = max |e|; with component vectors, e is the Euclidean norm of
  the per-sample difference vector, so both reduce to the magnitude case for 1-D input.
- "Top-100 mean" is the paper's "mean of the top 100 force values". The paper's phantom sensor ran
  at 100 Hz, so 100 samples are 1 s of data. `top_n_mean` keeps that meaning at other rates: it
  averages the largest `round(n * rate_hz / 100)` samples (the top 1 s), and reports the count it
  used. At 100 Hz it is exactly the paper's top-100.
- Over trials: mean ± sample standard deviation (ddof = 1; 0 for a single trial).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

PAPER_RATE_HZ = 100.0  # the drill and phantom sensors' rate in the paper (Mechanical Design section)


def _errors(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    p = np.asarray(pred, dtype=float)
    t = np.asarray(truth, dtype=float)
    if p.shape != t.shape:
        raise ValueError(f"prediction {p.shape} and truth {t.shape} differ in shape")
    d = p - t
    return np.abs(d) if d.ndim == 1 else np.linalg.norm(d, axis=1)


def rmse(pred: np.ndarray, truth: np.ndarray) -> float:
    """Root mean square error (N); NaN for no samples."""
    e = _errors(pred, truth)
    return float(np.sqrt(np.mean(e**2))) if e.size else math.nan


def max_error(pred: np.ndarray, truth: np.ndarray) -> float:
    """Largest absolute (or vector-norm) error (N); NaN for no samples."""
    e = _errors(pred, truth)
    return float(np.max(e)) if e.size else math.nan


def mean_force(force: np.ndarray) -> float:
    """Mean force magnitude (N) of 1-D magnitudes or (n, 3) vectors; NaN for no samples."""
    f = _magnitudes(force)
    return float(np.mean(f)) if f.size else math.nan


def top_n_count(n: int = 100, rate_hz: float = PAPER_RATE_HZ) -> int:
    """How many samples the paper's top-`n` stands for at `rate_hz` (the same span of time)."""
    if rate_hz <= 0:
        raise ValueError("rate_hz must be positive")
    return max(1, round(n * rate_hz / PAPER_RATE_HZ))


def top_n_mean(force: np.ndarray, n: int = 100, rate_hz: float = PAPER_RATE_HZ) -> tuple[float, int]:
    """Mean of the largest forces: the top `n` samples at 100 Hz, i.e. the top `n`/100 s of data.

    Returns (mean in N, sample count used). With fewer samples than the count, all are used.
    """
    f = _magnitudes(force)
    k = min(top_n_count(n, rate_hz), f.size)
    if k == 0:
        return math.nan, 0
    top = np.partition(f, f.size - k)[f.size - k:]
    return float(np.mean(top)), int(k)


def _magnitudes(force: np.ndarray) -> np.ndarray:
    f = np.asarray(force, dtype=float)
    return np.abs(f) if f.ndim == 1 else np.linalg.norm(f, axis=1)


@dataclass(frozen=True)
class Distribution:
    """A force distribution: fixed bins (N) so trials and groups compare, plus percentiles."""

    edges: tuple[float, ...]
    counts: tuple[int, ...]
    p5: float
    p50: float
    p95: float

    def to_dict(self) -> dict[str, object]:
        return {"edges": list(self.edges), "counts": list(self.counts), "p5": self.p5, "p50": self.p50,
                "p95": self.p95}


def distribution(force: np.ndarray, bin_width: float = 0.05, max_force: float | None = None) -> Distribution:
    """Histogram of force magnitudes from 0 N in `bin_width` bins up to `max_force` (default: the max)."""
    f = _magnitudes(force)
    if f.size == 0:
        return Distribution((0.0, bin_width), (0,), math.nan, math.nan, math.nan)
    top = max_force if max_force is not None else float(np.max(f))
    nbins = max(1, math.ceil(top / bin_width))
    edges = np.arange(nbins + 1) * bin_width
    counts, _ = np.histogram(np.clip(f, 0.0, edges[-1]), bins=edges)
    p5, p50, p95 = (float(x) for x in np.percentile(f, [5, 50, 95]))
    return Distribution(tuple(float(e) for e in edges), tuple(int(c) for c in counts), p5, p50, p95)


@dataclass(frozen=True)
class Summary:
    """mean ± sd over trials (sample sd, ddof = 1) and the trial count."""

    mean: float
    sd: float
    n: int

    def to_dict(self) -> dict[str, float | int]:
        return {"mean": self.mean, "sd": self.sd, "n": self.n}


def summarize(values: Sequence[float]) -> Summary:
    """Mean ± sample sd of the finite values; NaN mean for none, sd 0 for one."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size == 0:
        return Summary(math.nan, math.nan, 0)
    sd = float(np.std(v, ddof=1)) if v.size > 1 else 0.0
    return Summary(float(np.mean(v)), sd, int(v.size))
