"""Metrics against hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.analysis.metrics import (
    distribution,
    max_error,
    mean_force,
    rmse,
    summarize,
    top_n_count,
    top_n_mean,
)


def test_rmse_and_max_error_by_hand() -> None:
    pred = np.array([1.0, 2.0, 3.0, 4.0])
    truth = np.array([1.0, 1.0, 5.0, 4.0])
    # errors 0, 1, 2, 0 -> mean square 5/4
    assert rmse(pred, truth) == pytest.approx(math.sqrt(5 / 4))
    assert max_error(pred, truth) == pytest.approx(2.0)


def test_vector_errors_are_euclidean() -> None:
    pred = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0]])
    truth = np.zeros((2, 3))
    assert rmse(pred, truth) == pytest.approx(math.sqrt(25 / 2))
    assert max_error(pred, truth) == pytest.approx(5.0)
    assert mean_force(pred) == pytest.approx(2.5)


def test_shape_mismatch_and_empty() -> None:
    with pytest.raises(ValueError):
        rmse(np.zeros(3), np.zeros(4))
    assert math.isnan(rmse(np.zeros(0), np.zeros(0)))
    assert math.isnan(mean_force(np.zeros(0)))


def test_top100_at_paper_rate_and_scaled() -> None:
    f = np.arange(1, 1001, dtype=float) / 1000.0  # 1 mN .. 1 N
    mean, k = top_n_mean(f)  # 100 Hz: exactly the top 100 samples
    assert k == 100
    assert mean == pytest.approx(np.mean(np.arange(901, 1001)) / 1000.0)
    assert top_n_count(100, 1000.0) == 1000  # same 1 s at 1 kHz
    mean, k = top_n_mean(f, rate_hz=200.0)
    assert k == 200
    assert mean == pytest.approx(np.mean(np.arange(801, 1001)) / 1000.0)
    mean, k = top_n_mean(f[:10])  # fewer samples than the count: all of them
    assert k == 10 and mean == pytest.approx(0.0055)


def test_distribution_bins_and_percentiles() -> None:
    d = distribution(np.array([0.01, 0.06, 0.07, 0.12]), bin_width=0.05)
    assert d.counts == (1, 2, 1)
    assert d.edges[-1] == pytest.approx(0.15)
    assert d.p50 == pytest.approx(0.065)


def test_summary_sample_sd() -> None:
    s = summarize([0.040, 0.050, 0.060])
    assert s.mean == pytest.approx(0.050)
    assert s.sd == pytest.approx(0.010)  # ddof = 1
    assert s.n == 3
    assert summarize([0.04]).sd == 0.0
    assert summarize([]).n == 0
