"""Contact (drilling) events in the phantom sensor's stream, with the phantom zeroed per event.

The phantom sensor (ATI Gamma under the egg or bone phantom) is the ground truth, but it carries
the specimen's weight and drifts, so it is zeroed from its own no-contact baseline just before
each event: the per-axis median of up to `baseline_s` of samples that end `guard_s` before the
event starts and begin after the previous event ended.

Detection is hysteresis on the zeroed force magnitude: an event is a run of samples above
`off_n` that contains at least one sample above `on_n`; events closer than `merge_gap_s` are merged
and those shorter than `min_duration_s` dropped. Detection is repeated until it settles: first against the baseline
of the trial's first `baseline_s` (the recorder's pre-trigger buffer has no contact), then against
the per-event baselines found in the first pass, so slow drift does not bias the edges.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SegmentParams:
    on_n: float = 0.04         # N: above the Gamma's noise (~5 mN/axis + 6 mN steps), below the
    off_n: float = 0.02        # lightest egg-point contact (0.05 N)
    min_duration_s: float = 0.2
    merge_gap_s: float = 0.25
    baseline_s: float = 1.0
    guard_s: float = 0.1


@dataclass(frozen=True)
class Event:
    """One contact event: sample indices [start, stop) on the phantom timeline, times in s."""

    start: int
    stop: int
    t_start: float
    t_end: float
    baseline: tuple[float, ...]
    peak_n: float

    @property
    def duration_s(self) -> float:
        return self.t_end - self.t_start

    def to_dict(self) -> dict[str, object]:
        return {"t_start": self.t_start, "t_end": self.t_end, "duration_s": self.duration_s,
                "samples": self.stop - self.start, "peak": self.peak_n, "baseline": list(self.baseline)}


@dataclass(frozen=True)
class Segmentation:
    events: tuple[Event, ...]
    zeroed: np.ndarray       # (n, k) phantom channels minus the baseline in force at each sample
    contact: np.ndarray      # (n,) bool

    @property
    def intervals(self) -> list[tuple[float, float]]:
        return [(e.t_start, e.t_end) for e in self.events]


def segment_contacts(t_s: np.ndarray, phantom: np.ndarray, params: SegmentParams | None = None) -> Segmentation:
    """Find contact events in raw phantom readings `phantom` (n, 3) forces or (n, 6) wrench at `t_s`.

    Only the first three columns (forces) decide contact; all columns are zeroed.
    """
    p = params or SegmentParams()
    t = np.asarray(t_s, dtype=float)
    x = np.asarray(phantom, dtype=float)
    if x.ndim != 2 or x.shape[0] != t.shape[0]:
        raise ValueError("phantom must be (n, k) with one row per stamp")
    n = t.size
    if n == 0:
        return Segmentation((), x.copy(), np.zeros(0, dtype=bool))
    first = t <= t[0] + p.baseline_s
    base0 = np.median(x[first], axis=0)
    runs = _detect(t, x - base0, p)
    for _ in range(10):  # converges in 1-2 passes unless the drift is strong
        baselines = _baselines(t, x, runs, base0, p)
        zeroed = _zero(x, runs, baselines, base0)
        new = _detect(t, zeroed, p)
        if new == runs:
            break
        runs = new
    baselines = _baselines(t, x, runs, base0, p)
    zeroed = _zero(x, runs, baselines, base0)
    mag = np.linalg.norm(zeroed[:, :3], axis=1)
    contact = np.zeros(n, dtype=bool)
    events = []
    for (a, b), base in zip(runs, baselines, strict=True):
        contact[a:b] = True
        events.append(Event(a, b, float(t[a]), float(t[b - 1]), tuple(float(v) for v in base),
                            float(np.max(mag[a:b]))))
    return Segmentation(tuple(events), zeroed, contact)


def _detect(t: np.ndarray, zeroed: np.ndarray, p: SegmentParams) -> list[tuple[int, int]]:
    mag = np.linalg.norm(zeroed[:, :3], axis=1)
    above = mag > p.off_n
    runs: list[tuple[int, int]] = []
    # runs of `above`, kept if they reach on_n
    d = np.diff(np.concatenate(([0], above.astype(np.int8), [0])))
    starts, stops = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    for a, b in zip(starts.tolist(), stops.tolist(), strict=True):
        if np.max(mag[a:b]) > p.on_n:
            runs.append((a, b))
    merged: list[tuple[int, int]] = []
    for a, b in runs:
        if merged and t[a] - t[merged[-1][1] - 1] < p.merge_gap_s:
            merged[-1] = (merged[-1][0], b)
        else:
            merged.append((a, b))
    return [(a, b) for a, b in merged if t[b - 1] - t[a] >= p.min_duration_s]


def _baselines(t: np.ndarray, x: np.ndarray, runs: list[tuple[int, int]], base0: np.ndarray,
               p: SegmentParams) -> list[np.ndarray]:
    out = []
    prev_end_t = -np.inf
    prev = base0
    for a, b in runs:
        lo = max(prev_end_t + p.guard_s, t[a] - p.guard_s - p.baseline_s)
        hi = t[a] - p.guard_s
        sel = (t >= lo) & (t <= hi)
        base = np.median(x[sel], axis=0) if np.count_nonzero(sel) >= 3 else prev
        out.append(base)
        prev = base
        prev_end_t = t[b - 1]
    return out


def _zero(x: np.ndarray, runs: list[tuple[int, int]], baselines: list[np.ndarray], base0: np.ndarray) -> np.ndarray:
    """Each event, and the gap before it, minus that event's baseline; the tail minus the last one."""
    out = x.copy()
    begin = 0
    for (_, b), base in zip(runs, baselines, strict=True):
        out[begin:b] -= base
        begin = b
    out[begin:] -= baselines[-1] if baselines else base0
    return out
