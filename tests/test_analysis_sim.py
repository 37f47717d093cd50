"""Analysis on trials from the rig simulator (`fsd sim record`, faster than real time)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fsd_common.cli import main
from fsd_common.trialfile import read_trial
from services.analysis.demo import session_yaml
from services.analysis.trials import analyze_trial


@pytest.fixture(scope="module")
def egg_point(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("sim")
    cfg = d / "session.yaml"
    cfg.write_text(session_yaml(d, 1))
    out = d / "egg-point-001.mcap"
    assert main(["--log-level", "WARNING", "sim", "record", "egg-point", "-o", str(out), "--seed", "3", "--speed", "2",
                 "--config", str(cfg)]) == 0
    return out, cfg


def _truth_intervals(path: Path) -> list[tuple[float, float]]:
    t = read_trial(path)
    tr = t.arrays("/sim/truth")
    t0 = int(t.metadata["trial"]["start_ns"])
    ts = (tr["stamp"] - t0) * 1e-9
    c = tr["contact"].astype(np.int8)
    d = np.diff(np.concatenate(([0], c, [0])))
    return [(float(ts[a]), float(ts[b - 1])) for a, b in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1),
                                                              strict=True)]


def test_segmentation_finds_the_nine_egg_points(egg_point: tuple[Path, Path]) -> None:
    path, _ = egg_point
    r = analyze_trial(path)
    assert r.events == 9
    truth = _truth_intervals(path)
    assert len(truth) == 9
    for ev, (a, b) in zip(r.event_list, truth, strict=True):
        # the ramps below the 0.02 N off-threshold are not contact for the phantom
        assert a - 0.05 <= ev["t_start"] <= a + 0.6, (ev, a)
        assert b - 0.6 <= ev["t_end"] <= b + 0.05, (ev, b)
    assert r.rmse is None  # sim record writes no tip stream: phantom statistics only
    assert 0.04 < r.mean_force < 0.4


def test_rescoring_with_the_oracle_recomputes_the_tip(egg_point: tuple[Path, Path],
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    """The oracle (the simulator's true parameters) through the compensator pipeline: the tip force
    is recomputed from the raw streams and agrees with the phantom within the sensors' noise."""
    from services.compensator.oracle import SimOracle
    from services.simulator.physics import RigModel

    path, _ = egg_point
    r = analyze_trial(path, artifact=SimOracle(RigModel(seed=3)))
    assert r.source == "recomputed" and r.calibration == "oracle-seed3"
    assert r.events == 9 and r.comparison == "magnitude"
    assert r.rmse is not None and r.rmse < 0.05, r.rmse
    assert r.rmse_truth is not None and r.rmse_truth < 0.05
    assert r.lag_s is not None and abs(r.lag_s) < 0.02


def test_fsd_analyze_json_on_a_simulated_trial(egg_point: tuple[Path, Path], tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    path, _ = egg_point
    assert main(["analyze", str(path), "--out", str(tmp_path / "rep"), "--json", "--no-catalog"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data[0]["events"] == 9 and data[0]["label"] == "egg-point"
