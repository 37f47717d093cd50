"""Analysis results as plain data: per trial, per label, and the paper's numbers to compare with."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from services.analysis.metrics import Distribution, Summary, summarize

# The paper's drilling validation (Experimental Results): RMSE in mN (mean ± sd over trials) and the
# phantom trials' mean of the top-100 forces in N.
PAPER_RMSE_MN: Mapping[str, tuple[float, float, int]] = MappingProxyType({
    "egg-point": (41.7, 12.2, 16),
    "egg-path": (48.3, 13.7, 16),
    "phantom": (76.6, 11.4, 5),
})
PAPER_TOP100_N: Mapping[str, tuple[float, float, int]] = MappingProxyType({"phantom": (2.15, 0.44, 5)})

# Labels scored against ground truth (drill on the robot + phantom sensor) and the freehand one
# (bare drill, phantom sensor only); the robot-vs-freehand comparison uses the egg labels.
SCORED_LABELS = ("egg-point", "egg-path", "phantom")
FREEHAND_LABEL = "freehand"
ROBOT_EGG_LABELS = ("egg-point", "egg-path")


@dataclass
class TrialSeries:
    """What the figures draw for one trial (s from trial start, N)."""

    t: np.ndarray
    truth: np.ndarray            # zeroed phantom magnitude (or registered component norm) at t
    tip: np.ndarray | None       # tip force magnitude at t (None for freehand)
    intervals: list[tuple[float, float]]
    contact_forces: np.ndarray   # phantom (zeroed) magnitudes over contact samples


@dataclass
class TrialResult:
    """Per-trial metrics; forces in N, times in s. `to_json` is the `--json` contract."""

    trial: str
    label: str
    path: str
    rmse: float | None
    max_error: float | None
    mean_force: float | None
    top100_mean: float | None
    top100_samples: int
    top100_rate_hz: float
    lag_s: float | None
    events: int
    comparison: str                  # magnitude | components | none (freehand)
    source: str                      # recorded | recomputed | none
    calibration: str
    contact_samples: int
    rmse_truth: float | None = None  # simulated trials: tip vs the simulator's true tip force
    lag_correlation: float | None = None
    clock_offsets: dict[str, float] = field(default_factory=dict)
    timing: dict[str, object] = field(default_factory=dict)  # per stream: receive jitter removed
    event_list: list[dict[str, object]] = field(default_factory=list)
    distribution: Distribution | None = None
    notes: list[str] = field(default_factory=list)
    series: TrialSeries | None = None
    pairs: tuple[np.ndarray, ...] | None = None  # (zeroed phantom xyz, tip xyz, roll, tilt) over contact
    # what a reviewer asks for beside the contact RMSE (services/analysis/trials.py `_reviewer_metrics`)
    bias: float | None = None                # signed mean error over contact samples (tip - truth), N
    rmse_whole: float | None = None          # over every tip sample of the trial, contact or not
    rmse_axial: float | None = None          # component comparison only: the drill's z axis
    rmse_lateral: float | None = None        # ... and the norm of its x-y error
    error_by_force: list[dict[str, object]] = field(default_factory=list)  # RMSE per truth-force band

    def to_json(self) -> dict[str, object]:
        d: dict[str, object] = {
            "trial": self.trial, "label": self.label, "rmse": _num(self.rmse),
            "max_error": _num(self.max_error), "mean_force": _num(self.mean_force),
            "top100_mean": _num(self.top100_mean), "lag_s": _num(self.lag_s), "events": self.events,
            "path": self.path, "top100_samples": self.top100_samples, "top100_rate_hz": self.top100_rate_hz,
            "comparison": self.comparison, "source": self.source, "calibration": self.calibration,
            "contact_samples": self.contact_samples, "rmse_truth": _num(self.rmse_truth),
            "lag_correlation": _num(self.lag_correlation), "clock_offsets_ns": self.clock_offsets,
            "timing": self.timing,
            "bias": _num(self.bias), "rmse_whole": _num(self.rmse_whole), "rmse_axial": _num(self.rmse_axial),
            "rmse_lateral": _num(self.rmse_lateral), "error_by_force": self.error_by_force,
            "event_list": self.event_list, "notes": self.notes,
        }
        if self.distribution is not None:
            d["distribution"] = self.distribution.to_dict()
        return d


def _num(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


@dataclass(frozen=True)
class LabelSummary:
    label: str
    trials: int
    rmse: Summary
    max_error: Summary
    mean_force: Summary
    top100_mean: Summary
    rmse_truth: Summary

    def to_dict(self) -> dict[str, object]:
        return {"label": self.label, "trials": self.trials, "rmse": self.rmse.to_dict(),
                "max_error": self.max_error.to_dict(), "mean_force": self.mean_force.to_dict(),
                "top100_mean": self.top100_mean.to_dict(), "rmse_truth": self.rmse_truth.to_dict()}


def summarize_labels(results: Sequence[TrialResult]) -> list[LabelSummary]:
    """mean ± sd over the trials of each label, in a stable order (the paper's first)."""
    order = [*SCORED_LABELS, FREEHAND_LABEL]
    labels = sorted({r.label for r in results}, key=lambda x: (order.index(x) if x in order else 99, x))
    out = []
    for lab in labels:
        rs = [r for r in results if r.label == lab]

        def s(attr: str, rs: list[TrialResult] = rs) -> Summary:
            return summarize([getattr(r, attr) for r in rs if getattr(r, attr) is not None])

        out.append(LabelSummary(lab, len(rs), s("rmse"), s("max_error"), s("mean_force"), s("top100_mean"),
                                s("rmse_truth")))
    return out
