"""Analyse a batch of trial files: the report and the catalog metrics (what `fsd analyze` and
`fsd demo` both run; the command-line parsing stays in cli.py)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any


def _find_catalog_dir(path: Path, data_dir: Path | None) -> Path | None:
    """The data_dir whose catalog indexes `path`: given, or <data_dir>/<session>/<date>/<file>."""
    from fsd_common.catalog import CATALOG_NAME

    if data_dir is not None:
        return data_dir
    for parent in list(path.resolve().parents)[:4]:
        if (parent / CATALOG_NAME).exists():
            return parent
    return None


def write_catalog(results: list[Any], data_dir: Path | None) -> int:
    """Merge each trial's metrics into its catalog row; returns how many rows were written."""
    from fsd_common.catalog import Catalog, row_from_file

    n = 0
    for r in results:
        ddir = _find_catalog_dir(Path(r.path), data_dir)
        if ddir is None:
            continue
        with Catalog(ddir) as cat:
            row = cat.find(r.trial) or cat.find(str(r.path))
            if row is None:
                cat.upsert(row_from_file(r.path))
                row = cat.find(str(r.path))
            if row is None:
                continue
            js = r.to_json()
            cat.set_metrics(row["id"], {"analysis": {k: js[k] for k in (
                "rmse", "max_error", "mean_force", "top100_mean", "top100_samples", "top100_rate_hz", "lag_s",
                "events", "contact_samples", "comparison", "source", "calibration", "rmse_truth")}})
            n += 1
    return n



class AnalysisInterrupted(KeyboardInterrupt):
    """Ctrl-C during `analyze_paths`: what it left. A KeyboardInterrupt, so every caller that only
    stops on one (the demo, the CLI's exit 130) still does; `fsd analyze` also says what was left."""

    def __init__(self, done: int, total: int, files: list[Path], stage: str) -> None:
        super().__init__(f"interrupted {stage}")
        self.done, self.total, self.files, self.stage = done, total, files, stage

    def describe(self) -> str:
        written = ", ".join(str(p) for p in self.files) or "nothing"
        return f"interrupted {self.stage} ({self.done} of {self.total} trial(s) analysed); wrote {written}"


def analyze_paths(paths: list[Path], *, artifact: Any = None, out_dir: Path, correct_lag: bool = False,
                  log: Any = None, registration: Any = None,
                  progress: bool = True) -> tuple[list[Any], list[Any], dict[str, Path], list[str]]:
    """Analyse trial files and write the report; returns (results, tool-weight residuals, files, skipped).

    A progress line on stderr names the trial (then the figure) being worked on, from a second in
    (`progress=False`: none). Ctrl-C raises AnalysisInterrupted after writing what it can within a moment: while trials
    are analysed, report.md and results.json of the trials done so far (headed "interrupted", no
    figures); while the figures are drawn, the whole report and the figures drawn so far."""
    from fsd_common.progress import Progress
    from fsd_common.trialfile import read_trial
    from services.analysis.report import write_report
    from services.analysis.trials import (
        PHANTOM,
        AnalysisError,
        AnalysisOptions,
        analyze_trial,
        tool_weight_residual,
        trial_label,
    )

    opt = AnalysisOptions(correct_lag=correct_lag)
    results: list[Any] = []
    residuals: list[Any] = []
    skipped: list[str] = []
    line = Progress("analysing", total=len(paths), show=progress, heartbeat=True, delay_s=1.0,  # quick: silent
                    detail=paths[0].name if paths else "")
    done = 0
    t_start = time.time()
    try:
        for p in paths:
            line.update(done, p.name)
            trial = read_trial(p)
            label = trial_label(trial)
            try:
                if label == "calib-tool-weight":
                    tw = tool_weight_residual(p, artifact=artifact, trial=trial)
                    if tw is None:
                        skipped.append(f"{p.name}: tool-weight trial recorded without a calibration "
                                       "(pass --calibration to see its residual)")
                    else:
                        residuals.append(tw)
                elif label.startswith("calib-"):
                    skipped.append(f"{p.name}: {label} is a calibration trial, not a drilling trial "
                                   "(see its report from fsd calibrate)")
                elif trial.counts.get(PHANTOM):
                    results.append(analyze_trial(p, artifact=artifact, options=opt, trial=trial,
                                                 registration=registration))
                else:
                    skipped.append(f"{p.name}: label {label!r} has no phantom stream to score against")
            except AnalysisError as exc:
                skipped.append(str(exc))
            done += 1
            if log is not None:
                log(f"analysed {p.name}")
    except KeyboardInterrupt:
        line.close("interrupted")
        note = f"interrupted after {done} of {len(paths)} trial(s): the report of those, without figures"
        files = write_report(results, out_dir, tool_weight=residuals, figures=False, note=note)
        raise AnalysisInterrupted(done, len(paths), list(files.values()), "while analysing the trials") from None
    line.update(done, "writing the report")
    try:
        files = write_report(results, out_dir, tool_weight=residuals, progress=lambda s: line.update(detail=s))
    except KeyboardInterrupt:
        line.close("interrupted")
        left = [f for f in (out_dir / "report.md", out_dir / "results.json", *out_dir.glob("*.png"))
                if f.exists() and f.stat().st_mtime >= t_start - 1.0]
        raise AnalysisInterrupted(done, len(paths), left, "while drawing the figures") from None
    line.close()
    return results, residuals, files, skipped


def data_dir_of(args: argparse.Namespace) -> Path | None:
    """The data directory a command's --data-dir or --config names (None: neither)."""
    if getattr(args, "data_dir", None):
        return Path(args.data_dir)
    if getattr(args, "config", None):
        from fsd_common.config import load_config

        return Path(load_config(args.config).data_dir)
    return None


def resolve_paths(refs: list[str], data_dir: Path | None) -> list[Path]:
    from fsd_common.trialfile import resolve_trial

    return [resolve_trial(ref, data_dir) for ref in refs]


def load_artifact_or_none(path: str | None) -> Any:
    """The artifact at `path` (None: none); CalibrationError naming the file when it is refused."""
    if path is None:
        return None
    from fsd_common.calibration.artifact import load_artifact
    from fsd_common.errors import CalibrationError

    try:
        return load_artifact(path)
    except CalibrationError as exc:  # the loader names the file only when it cannot read it
        text = str(exc)
        raise CalibrationError(text if text.startswith(str(path)) else f"{path}: {text}") from None
