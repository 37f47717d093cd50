"""Report and figures from synthetic results: files written, figures of the right size, not blank."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from services.analysis.metrics import distribution
from services.analysis.report import ToolWeightResidual, plain_table, write_report
from services.analysis.results import TrialResult, TrialSeries, summarize_labels


def _result(label: str, i: int, rmse: float | None, tip: bool = True) -> TrialResult:
    rng = np.random.default_rng(i)
    t = np.arange(0, 10, 0.01)
    truth = np.clip(np.sin(t), 0, None) * (1.0 + 0.1 * i)
    tipf = truth + rng.normal(0, 0.04, t.size) if tip else None
    contact = truth[truth > 0.05]
    return TrialResult(
        trial=f"{label}-{i:03d}", label=label, path=f"/x/{label}-{i:03d}.mcap", rmse=rmse,
        max_error=None if rmse is None else 3 * rmse, mean_force=float(contact.mean()),
        top100_mean=float(np.sort(contact)[-100:].mean()), top100_samples=100, top100_rate_hz=100.0,
        lag_s=0.004 if tip else None, events=2, comparison="magnitude" if tip else "none",
        source="recorded" if tip else "none", calibration="abc123" if tip else "", contact_samples=contact.size,
        distribution=distribution(contact),
        series=TrialSeries(t, truth, tipf, [(0.1, 3.0), (6.4, 9.3)], contact),
    )


def _png_ok(path: Path, min_w: int = 500, min_h: int = 250) -> None:
    import matplotlib.image as mpimg

    img = mpimg.imread(path)
    h, w = img.shape[:2]
    assert w >= min_w and h >= min_h, (path, w, h)
    rgb = img[..., :3]
    non_white = np.mean(np.any(rgb < 0.95, axis=-1))
    assert non_white > 0.02, f"{path.name} looks blank ({non_white:.3%} non-white pixels)"
    assert np.unique(rgb.reshape(-1, 3), axis=0).shape[0] > 10


def test_report_markdown_json_and_figures(tmp_path: Path) -> None:
    results = [_result("egg-point", 1, 0.040), _result("egg-point", 2, 0.050), _result("egg-path", 3, 0.045),
               _result("phantom", 4, 0.080), _result("freehand", 5, None, tip=False),
               _result("freehand", 6, None, tip=False)]
    rng = np.random.default_rng(0)
    tw = ToolWeightResidual("calib-tool-weight-001", rng.uniform(-0.5, 0.5, 300), rng.uniform(-0.4, 0.4, 300),
                            np.abs(rng.normal(0, 0.01, 300)), np.abs(rng.normal(0, 2e-4, 300)))
    written = write_report(results, tmp_path, tool_weight=[tw])
    md = written["report"].read_text()
    assert "| egg-point | 2 | 45.0 ± 7.1 | 41.7 ± 12.2 (n=16)" in md
    assert "76.6 ± 11.4" in md and "2.15 ± 0.44" in md
    data = json.loads(written["json"].read_text())
    first = data["trials"][0]
    for key in ("trial", "label", "rmse", "max_error", "mean_force", "top100_mean", "lag_s", "events"):
        assert key in first
    assert data["labels"][0]["label"] == "egg-point"
    names = {p.name for k, p in written.items() if k.startswith("figure:")}
    assert names == {"trajectories.png", "errors.png", "robot_vs_freehand.png", "tool_weight.png"}
    for k, p in written.items():
        if k.startswith("figure:"):
            _png_ok(p)
            assert f"]({p.name})" in md
    assert not list(tmp_path.glob("*.tmp"))
    table = plain_table(summarize_labels(results))
    assert "egg-point" in table and "41.7 ± 12.2" in table
