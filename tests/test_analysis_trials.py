"""`analyze_trial` and `fsd analyze` on synthetic trial files written with the real TrialWriter:
known events, a known lag, a known clock offset, a known phantom->drill rotation."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fsd_common.messages import SimTruth, TipForce, WrenchSample
from fsd_common.trialfile import TrialWriter
from services.analysis.registration import fit_registration
from services.analysis.trials import AnalysisOptions, analyze_trial, contact_pairs

T0 = 1_800_000_000_000_000_000
R_TRUE = Rotation.from_euler("xyz", [5.0, -8.0, 120.0], degrees=True).as_matrix()


def _t(v: np.ndarray) -> tuple[float, ...]:
    return tuple(float(x) for x in v)


def write_trial(path: Path, *, label: str = "egg-point", events: int = 9, lag_s: float = 0.02,
                phantom_clock_ns: int = 3_000_000, noise: float = 0.01, tip: bool = True, seed: int = 0) -> Path:
    """Phantom at 100 Hz (egg weight -4 N on z, drifting), contacts with lateral components, and a tip
    stream = -(R_TRUE @ phantom force) delayed by lag_s plus noise; the phantom bridge's clock runs
    `phantom_clock_ns` ahead, which the /recorder/clock samples tell."""
    from services.recorder.messages import ClockSample

    rng = np.random.default_rng(seed)
    t = np.arange(0, 3.0 + 3.0 * events, 0.01)
    f = np.zeros((t.size, 3))
    for i in range(events):
        a = 2.0 + 3.0 * i
        m = (t >= a) & (t < a + 1.5)
        s = np.sin(np.pi * (t[m] - a) / 1.5) * (0.6 + 0.05 * i)
        d = np.array([0.3 * np.cos(i), 0.3 * np.sin(i), 1.0])
        f[m] = s[:, None] * d
    weight = np.column_stack([np.zeros(t.size), np.zeros(t.size), -4.0 + 0.002 * t])
    with TrialWriter(path, session="t") as w:
        w.add_metadata("trial", {"label": label, "trial": path.stem, "start_ns": str(T0)})
        for i, ti in enumerate(t):
            stamp = T0 + int(ti * 1e9)
            fp = f[i] + weight[i] + rng.normal(0, 0.003, 3)
            w.write("/phantom/measured_cf", WrenchSample(stamp + phantom_clock_ns, i, i, i, 0, _t(fp), (0.0, 0.0, 0.0),
                                                         "phantom"), stamp)
            if not tip:
                continue
            truth = -(R_TRUE @ np.array([np.interp(ti - lag_s, t, f[:, k]) for k in range(3)]))
            ft = truth + rng.normal(0, noise, 3)
            w.write("/drill/measured_cf", WrenchSample(stamp, i, 1000 + i, i, 0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                                                       "drill"), stamp)
            w.write("/tip/measured_cf", TipForce(stamp, i, _t(ft), float(np.linalg.norm(ft)), (0.0,) * 6,
                                                 (0.0,) * 6, (0.0,) * 6, "cal1", [], 1000), stamp)
            w.write("/sim/truth", SimTruth(stamp, 1000 + i, i, _t(truth), (0.0,) * 6, (0.0,) * 6, (0.0,) * 6,
                                           bool(np.linalg.norm(truth) > 0), label, i), stamp)
            if i % 200 == 0:
                t0 = stamp
                w.write("/recorder/clock", ClockSample(t0, "h", "netft-bridge", "phantom", t0,
                                                       t0 + 100_000 + phantom_clock_ns, t0 + 120_000 + phantom_clock_ns,
                                                       t0 + 220_000, phantom_clock_ns, 200_000, True), stamp)
    return path


def test_analyze_synthetic_egg_points(tmp_path: Path) -> None:
    p = write_trial(tmp_path / "egg-point-001.mcap")
    r = analyze_trial(p, options=AnalysisOptions(correct_lag=True))  # the 20 ms lag written in, removed
    assert r.events == 9
    assert r.label == "egg-point"
    assert r.clock_offsets["netft-bridge/phantom"] == pytest.approx(3_000_000)
    assert r.lag_s == pytest.approx(0.02, abs=0.003)
    assert r.comparison == "magnitude"
    # magnitudes: noise 10 mN per axis -> ~17 mN in the norm, minus what the norm hides
    assert 0.005 < r.rmse < 0.025
    assert r.rmse_truth is not None and r.rmse_truth == pytest.approx(np.sqrt(3) * 0.01, rel=0.2)
    assert r.top100_samples == 100 and r.top100_rate_hz == pytest.approx(100.0)
    assert 0.5 < r.top100_mean < 1.2
    js = r.to_json()
    assert js["events"] == 9 and js["trial"] == "egg-point-001"
    # beside the contact RMSE: signed bias, whole trial, error per force band (the bands hold the tip
    # samples inside the events once each; the phantom's contact samples are at the same rate here)
    assert r.bias is not None and abs(r.bias) < r.rmse
    assert r.rmse_whole is not None and r.rmse_whole > 0
    assert abs(sum(b["samples"] for b in r.error_by_force) - r.contact_samples) < 0.02 * r.contact_samples
    assert [b["lo_n"] for b in r.error_by_force] == sorted({b["lo_n"] for b in r.error_by_force})
    assert all(b["rmse"] >= abs(b["bias"]) for b in r.error_by_force)
    assert js["error_by_force"] == r.error_by_force and js["bias"] == pytest.approx(r.bias)


def test_registration_from_trials_and_component_comparison(tmp_path: Path) -> None:
    paths = [write_trial(tmp_path / f"egg-path-00{i}.mcap", label="egg-path", seed=i) for i in (1, 2)]
    p, q, used = contact_pairs(paths)
    assert used == ["egg-path-001", "egg-path-002"]
    reg = fit_registration(p, q)
    assert reg.sign == -1
    assert np.allclose(reg.sign * reg.matrix, R_TRUE, atol=0.02)
    # an artifact-like object with the registration: analysis now compares components
    art = SimpleNamespace(registration=reg.sign * reg.matrix, reports={"registration": {"sign": reg.sign}})
    from services.analysis.trials import registration_of

    m, sign = registration_of(art)
    assert sign == -1 and np.allclose(m, reg.matrix)


def test_freehand_trial_has_phantom_statistics_only(tmp_path: Path) -> None:
    p = write_trial(tmp_path / "freehand-001.mcap", label="freehand", tip=False, events=4)
    r = analyze_trial(p)
    assert r.events == 4 and r.rmse is None and r.comparison == "none"
    assert r.mean_force is not None and r.top100_mean is not None


def test_fsd_analyze_cli_json_report_and_catalog(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from fsd_common.catalog import Catalog
    from fsd_common.cli import main

    ddir = tmp_path / "data"
    day = ddir / "t" / "2026-12-13"
    day.mkdir(parents=True)
    paths = [write_trial(day / "egg-point-001.mcap", events=3), write_trial(day / "freehand-001.mcap",
                                                                            label="freehand", tip=False, events=3)]
    with Catalog(ddir) as cat:
        cat.reindex()
    out = tmp_path / "report"
    rc = main(["analyze", *map(str, paths), "--out", str(out), "--json", "--data-dir", str(ddir)])
    assert rc == 0
    data = json.loads(capsys.readouterr().out)
    assert [d["label"] for d in data] == ["egg-point", "freehand"]
    for key in ("trial", "label", "rmse", "max_error", "mean_force", "top100_mean", "lag_s", "events"):
        assert key in data[0]
    assert data[0]["events"] == 3 and data[1]["rmse"] is None
    assert (out / "report.md").exists() and (out / "trajectories.png").exists()
    with Catalog(ddir) as cat:
        row = cat.find("egg-point-001")
        assert row is not None
        assert row["metrics"]["analysis"]["events"] == 3
    # catalog ids work as TRIAL too
    rc = main(["analyze", "egg-point-001", "--out", str(out), "--data-dir", str(ddir)])
    assert rc == 0
    assert "41.7 ± 12.2" in capsys.readouterr().out


def test_the_lag_is_reported_but_not_fitted_away_by_default(tmp_path: Path) -> None:
    """A lag fitted on the trial it scores flatters the score: by default it is measured and
    reported, and the tip stream is scored where it is; --lag-correction is the opt-in."""
    p = write_trial(tmp_path / "egg-point-001.mcap")
    plain, corrected = analyze_trial(p), analyze_trial(p, options=AnalysisOptions(correct_lag=True))
    assert plain.lag_s == pytest.approx(0.02, abs=0.003)
    assert plain.rmse > 1.5 * corrected.rmse, (plain.rmse, corrected.rmse)
