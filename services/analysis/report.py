"""The analysis report: Markdown + JSON + PNG figures like the paper's (matplotlib, Agg backend).

Figures (each written only when its data is there):
- `trajectories.png`: force trajectories with ground truth, one panel per trial kind (paper Fig. 6)
- `errors.png`: RMSE and max error per trial, grouped by label, the paper's mean as a line (Fig. 7)
- `robot_vs_freehand.png`: mean force, top-100 mean and force distributions (Fig. 8)
- `tool_weight.png`: tool-weight residual vs roll and tilt (Fig. 4)
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import numpy as np

from services.analysis.metrics import PAPER_RATE_HZ, Summary
from services.analysis.results import (
    FREEHAND_LABEL,
    PAPER_RMSE_MN,
    PAPER_TOP100_N,
    ROBOT_EGG_LABELS,
    LabelSummary,
    TrialResult,
    summarize_labels,
)

COLORS = MappingProxyType({"egg-point": "tab:blue", "egg-path": "tab:orange", "phantom": "tab:green",
                           "freehand": "tab:red"})


def _pyplot():  # noqa: ANN202 (matplotlib.pyplot has no useful static type here)
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:  # noqa: ANN001
    """Write atomically (tmp + rename), so an interrupted run leaves no half-written PNG."""
    tmp = path.with_name(path.name + ".tmp")
    fig.savefig(tmp, dpi=100, format="png")
    os.replace(tmp, path)
    return path


# --- figures --------------------------------------------------------------------------------------


def fig_trajectories(results: Sequence[TrialResult], path: Path) -> Path | None:
    """One example trial per scored label: tip force magnitude against the zeroed phantom force."""
    examples: dict[str, TrialResult] = {}
    for r in results:
        if r.series is not None and r.series.tip is not None and r.label not in examples:
            examples[r.label] = r
    if not examples:
        return None
    plt = _pyplot()
    n = len(examples)
    fig, axes = plt.subplots(n, 1, figsize=(9, 2.6 * n + 0.6), squeeze=False)
    for ax, (label, r) in zip(axes[:, 0], examples.items(), strict=True):
        s = r.series
        assert s is not None and s.tip is not None
        for a, b in s.intervals:
            ax.axvspan(a, b, color="0.9", lw=0)
        ax.plot(s.t, s.truth, color="k", lw=1.0, label="ground truth (phantom sensor)")
        ax.plot(s.t, s.tip, color=COLORS.get(label, "tab:blue"), lw=0.9, alpha=0.85, label="drill tip force")
        rm = f"{r.rmse * 1e3:.1f} mN" if r.rmse is not None else "n/a"
        ax.set_title(f"{label}: {r.trial} (RMSE {rm}, {r.events} events)", fontsize=10)
        ax.set_ylabel("force (N)")
        ax.legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("time (s)")
    fig.tight_layout()
    out = _save(fig, path)
    plt.close(fig)
    return out


def fig_errors(results: Sequence[TrialResult], path: Path) -> Path | None:
    """RMSE and max error per trial (mN), grouped by label; the paper's mean RMSE as a dashed line."""
    scored = [r for r in results if r.rmse is not None]
    if not scored:
        return None
    plt = _pyplot()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
    x = np.arange(len(scored))
    colors = [COLORS.get(r.label, "tab:gray") for r in scored]
    a1.bar(x, [(r.rmse or 0.0) * 1e3 for r in scored], color=colors)  # all scored: not None
    a2.bar(x, [(r.max_error or 0.0) * 1e3 for r in scored], color=colors)
    for label, (mean, _sd, _n) in PAPER_RMSE_MN.items():
        idx = [i for i, r in enumerate(scored) if r.label == label]
        if idx:
            a1.hlines(mean, idx[0] - 0.4, idx[-1] + 0.4, colors="k", linestyles="dashed", lw=1)
    for ax, title in ((a1, "(a) RMSE per trial (mN; dashed: paper mean)"), (a2, "(b) max error per trial (mN)")):
        ax.set_xticks(x, [Path(r.path).name.split(".")[0] for r in scored], rotation=60, fontsize=7)
        ax.set_title(title, fontsize=10)
    handles = [plt.Rectangle((0, 0), 1, 1, color=COLORS[k]) for k in COLORS if any(r.label == k for r in scored)]
    a1.legend(handles, [k for k in COLORS if any(r.label == k for r in scored)], fontsize=8)
    fig.tight_layout()
    out = _save(fig, path)
    plt.close(fig)
    return out


def fig_robot_vs_freehand(results: Sequence[TrialResult], path: Path) -> Path | None:
    """The phantom sensor in robot-assisted egg trials vs freehand trials (paper Fig. 8)."""
    robot = [r for r in results if r.label in ROBOT_EGG_LABELS and r.series is not None]
    free = [r for r in results if r.label == FREEHAND_LABEL and r.series is not None]
    if not robot or not free:
        return None
    plt = _pyplot()
    fig, (a1, a2, a3) = plt.subplots(1, 3, figsize=(12, 3.8))
    groups = (("robot-assisted", robot, "tab:blue"), ("freehand", free, "tab:red"))
    for ax, attr, title in ((a1, "mean_force", "(a) mean force (N)"), (a2, "top100_mean", "(b) top-100 mean (N)")):
        data = [[getattr(r, attr) for r in g if getattr(r, attr) is not None] for _, g, _ in groups]
        ax.boxplot(data, tick_labels=[name for name, _, _ in groups])
        for i, d in enumerate(data):
            ax.scatter(np.full(len(d), i + 1.0), d, s=12, color=groups[i][2], zorder=3)
        ax.set_title(title, fontsize=10)
    for name, g, color in groups:
        f = np.concatenate([r.series.contact_forces for r in g if r.series is not None])
        if f.size:
            a3.hist(f, bins=40, density=True, alpha=0.5, color=color, label=f"{name} ({len(g)} trials)")
    a3.set_xlabel("phantom force during contact (N)")
    a3.set_title("(c) distribution of drilling force", fontsize=10)
    if a3.get_legend_handles_labels()[0]:
        a3.legend(fontsize=8)
    fig.tight_layout()
    out = _save(fig, path)
    plt.close(fig)
    return out


@dataclass
class ToolWeightResidual:
    """Residual drill wrench after tool-weight removal, at no contact, vs orientation (rad, N, N·m)."""

    trial: str
    roll: np.ndarray
    tilt: np.ndarray
    force_error: np.ndarray   # |F residual| per sample, N
    torque_error: np.ndarray  # |τ residual| per sample, N·m

    def rms(self) -> tuple[float, float]:
        return (float(np.sqrt(np.mean(self.force_error**2))), float(np.sqrt(np.mean(self.torque_error**2))))


def fig_tool_weight(residuals: Sequence[ToolWeightResidual], path: Path) -> Path | None:
    """Tool-weight residual (force, torque) vs roll and tilt, colour = error (paper Fig. 4)."""
    rs = [r for r in residuals if r.roll.size]
    if not rs:
        return None
    plt = _pyplot()
    roll = np.degrees(np.concatenate([r.roll for r in rs]))
    tilt = np.degrees(np.concatenate([r.tilt for r in rs]))
    fe = np.concatenate([r.force_error for r in rs]) * 1e3
    te = np.concatenate([r.torque_error for r in rs]) * 1e3
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, err, title in ((axes[0], fe, "(a) force error (mN)"), (axes[1], te, "(b) torque error (N·mm)")):
        sc = ax.scatter(roll, tilt, c=err, s=6, cmap="viridis")
        fig.colorbar(sc, ax=ax)
        ax.set_xlabel("roll (deg)")
        ax.set_ylabel("tilt (deg)")
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    out = _save(fig, path)
    plt.close(fig)
    return out


# --- text -----------------------------------------------------------------------------------------


def _pm(s: Summary, scale: float = 1.0, digits: int = 1) -> str:
    if s.n == 0 or not math.isfinite(s.mean):
        return "–"
    if s.n == 1:  # no spread from one trial
        return f"{s.mean * scale:.{digits}f}"
    return f"{s.mean * scale:.{digits}f} ± {s.sd * scale:.{digits}f}"


def _paper(label: str) -> tuple[str, str]:
    rm = PAPER_RMSE_MN.get(label)
    tp = PAPER_TOP100_N.get(label)
    return (f"{rm[0]} ± {rm[1]} (n={rm[2]})" if rm else "–", f"{tp[0]} ± {tp[1]}" if tp else "–")


def accuracy_table(summaries: Sequence[LabelSummary]) -> str:
    """The accuracy table next to the paper's numbers (RMSE and max error in mN, forces in N)."""
    rows = ["| label | trials | RMSE (mN) | paper RMSE (mN) | max error (mN) | mean force (N) "
            "| top-100 mean (N) | paper top-100 (N) |",
            "|---|---|---|---|---|---|---|---|"]
    for s in summaries:
        prm, ptp = _paper(s.label)
        rows.append(f"| {s.label} | {s.trials} | {_pm(s.rmse, 1e3)} | {prm} | {_pm(s.max_error, 1e3)} "
                    f"| {_pm(s.mean_force, 1, 3)} | {_pm(s.top100_mean, 1, 2)} | {ptp} |")
    return "\n".join(rows)


def plain_table(summaries: Sequence[LabelSummary]) -> str:
    """The same table for a terminal."""
    head = f"{'label':<10} {'n':>3} {'RMSE mN':>15} {'paper mN':>13} {'max err mN':>15} {'top-100 N':>12} {'paper N':>11}"
    lines = [head, "-" * len(head)]
    for s in summaries:
        rm = PAPER_RMSE_MN.get(s.label)
        tp = PAPER_TOP100_N.get(s.label)
        lines.append(f"{s.label:<10} {s.trials:>3} {_pm(s.rmse, 1e3):>15} "
                     f"{(f'{rm[0]} ± {rm[1]}' if rm else '–'):>13} {_pm(s.max_error, 1e3):>15} "
                     f"{_pm(s.top100_mean, 1, 2):>12} {(f'{tp[0]} ± {tp[1]}' if tp else '–'):>11}")
    return "\n".join(lines)


def _f(v: float | None, scale: float = 1.0, digits: int = 1) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{v * scale:.{digits}f}"


def markdown(results: Sequence[TrialResult], figures: dict[str, Path], *,
             tool_weight: Sequence[ToolWeightResidual] = (), title: str = "fsd analysis report") -> str:
    summaries = summarize_labels(results)
    rate = sorted({round(r.top100_rate_hz) for r in results}) or [round(PAPER_RATE_HZ)]
    out = [f"# {title}", "",
           "Tip force of the force-sensing drill against the phantom sensor (ground truth), over the "
           "segmented contact events, the phantom zeroed from its no-contact baseline before each event. "
           "RMSE and max error in mN; mean ± sd over trials (sample sd). Top-100 mean: the mean of the "
           f"largest 100 samples at {PAPER_RATE_HZ:g} Hz (the paper's sensor rate), i.e. the top 1 s of "
           f"contact data; at other rates the count is scaled (rates here: {', '.join(f'{x:g} Hz' for x in rate)}).",
           "", "## Accuracy, next to the paper", "", accuracy_table(summaries), ""]
    if any(s.rmse_truth.n for s in summaries):
        out += ["Simulated trials also carry the simulator's true tip force (`/sim/truth`): RMSE of the tip "
                "force against it, per label: "
                + ", ".join(f"{s.label} {_pm(s.rmse_truth, 1e3)} mN" for s in summaries if s.rmse_truth.n) + ".", ""]
    out += ["## Trials", "",
            "| trial | label | compared | source | events | contact samples | RMSE (mN) | max error (mN) "
            "| mean force (N) | top-100 mean (N) | lag (ms) | calibration |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        out.append(f"| {r.trial} | {r.label} | {r.comparison} | {r.source} | {r.events} | {r.contact_samples} "
                   f"| {_f(r.rmse, 1e3)} | {_f(r.max_error, 1e3)} | {_f(r.mean_force, 1, 3)} "
                   f"| {_f(r.top100_mean, 1, 3)} | {_f(r.lag_s, 1e3)} | {r.calibration or '–'} |")
    notes = [(r.trial, n) for r in results for n in r.notes]
    if notes:
        out += ["", "Notes:", ""] + [f"- {t}: {n}" for t, n in notes]
    if tool_weight:
        out += ["", "## Tool-weight residual", "",
                "| trial | samples | force RMS (mN) | torque RMS (N·mm) |", "|---|---|---|---|"]
        for tw in tool_weight:
            fr, tr = tw.rms()
            out.append(f"| {tw.trial} | {tw.roll.size} | {fr * 1e3:.1f} | {tr * 1e3:.2f} |")
    if figures:
        out += ["", "## Figures", ""]
        for name, p in figures.items():
            out += [f"### {name}", "", f"![{name}]({p.name})", ""]
    return "\n".join(out) + "\n"




def write_report(results: Sequence[TrialResult], out_dir: Path, *,
                 tool_weight: Sequence[ToolWeightResidual] = (), figures: bool = True, note: str = "",
                 progress: Callable[[str], None] | None = None) -> dict[str, Path]:
    """Write report.md, results.json and the figures into out_dir; returns what was written.

    report.md and results.json come first (quick), then each figure (seconds each), then both again
    naming the figures: an interrupt among the figures leaves a whole report of every trial, without
    the figures not drawn yet. `note` (e.g. "interrupted after 2 of 5 trials") heads the report and
    goes into results.json."""
    out_dir.mkdir(parents=True, exist_ok=True)
    md, js = _write_texts(results, out_dir, {}, tool_weight, note)
    drawn: dict[str, Path] = {}
    if figures:
        figures_of: list[tuple[str, str, Callable[[Path], Path | None]]] = [
            ("force trajectories", "trajectories.png", lambda p: fig_trajectories(results, p)),
            ("RMSE and max error per trial", "errors.png", lambda p: fig_errors(results, p)),
            ("robot-assisted vs freehand", "robot_vs_freehand.png", lambda p: fig_robot_vs_freehand(results, p)),
            ("tool-weight error vs orientation", "tool_weight.png", lambda p: fig_tool_weight(tool_weight, p)),
        ]
        for name, fname, draw in figures_of:
            if progress is not None:
                progress(f"figure {fname}")
            p = draw(out_dir / fname)
            if p is not None:
                drawn[name] = p
        _write_texts(results, out_dir, drawn, tool_weight, note)
    return {"report": md, "json": js, **{f"figure:{k}": v for k, v in drawn.items()}}


def _write_texts(results: Sequence[TrialResult], out_dir: Path, figures: dict[str, Path],
                 tool_weight: Sequence[ToolWeightResidual], note: str) -> tuple[Path, Path]:
    md = out_dir / "report.md"
    text = markdown(results, figures, tool_weight=tool_weight)
    if note:
        head, _, rest = text.partition("\n")
        text = f"{head}\n\n**{note}**\n{rest}"
    _atomic_text(md, text)
    js = out_dir / "results.json"
    payload = {
        "trials": [r.to_json() for r in results],
        "labels": [s.to_dict() for s in summarize_labels(results)],
        "paper": {"rmse_mN": {k: list(v) for k, v in PAPER_RMSE_MN.items()},
                  "top100_N": {k: list(v) for k, v in PAPER_TOP100_N.items()}},
        "tool_weight": [{"trial": t.trial, "samples": int(t.roll.size), "force_rms": t.rms()[0],
                         "torque_rms": t.rms()[1]} for t in tool_weight],
        "figures": {k: v.name for k, v in figures.items()},
        **({"note": note} if note else {}),
    }
    _atomic_text(js, json.dumps(json_safe(payload), indent=2, allow_nan=False))
    return md, js


def json_safe(v: object) -> object:
    """NaN and infinities become null (JSON has neither); containers are walked."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [json_safe(x) for x in v]
    return v


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
