"""Contact segmentation with per-event phantom zeroing, on synthetic phantom streams."""

from __future__ import annotations

import numpy as np
import pytest

from services.analysis.segment import segment_contacts


def _trial(n_events: int = 9, drift: float = 0.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray, list]:
    rng = np.random.default_rng(seed)
    t = np.arange(0, 4 + 3.0 * n_events, 0.01)
    f = np.zeros((t.size, 3))
    f[:, 2] = -4.0 + drift * t  # specimen weight on the phantom sensor, drifting
    truth = []
    for i in range(n_events):
        a = 3.0 + 3.0 * i
        b = a + 1.2 + 0.1 * i
        m = (t >= a) & (t < b)
        shape = np.sin(np.pi * (t[m] - a) / (b - a)) * (0.5 + 0.1 * i)
        f[m, 2] += shape
        f[m, 0] += 0.2 * shape
        truth.append((a, b))
    f += rng.normal(0, 0.003, f.shape)
    return t, f, truth


def test_segmentation_finds_nine_points_and_zeroes() -> None:
    t, f, truth = _trial(drift=0.004)
    seg = segment_contacts(t, f)
    assert len(seg.events) == 9
    for ev, (a, b) in zip(seg.events, truth, strict=True):
        assert ev.t_start == pytest.approx(a, abs=0.15)
        assert ev.t_end == pytest.approx(b, abs=0.15)
        assert ev.baseline[2] == pytest.approx(-4.0 + 0.004 * a, abs=0.01)  # baseline just before
    # zeroed: no contact samples near zero
    off = ~seg.contact
    assert np.abs(seg.zeroed[off, 2]).max() < 0.08


def test_no_contact_no_events() -> None:
    t = np.arange(0, 10, 0.01)
    f = np.random.default_rng(1).normal(0, 0.003, (t.size, 6))
    seg = segment_contacts(t, f)
    assert seg.events == ()
    assert not seg.contact.any()


def test_short_blips_dropped_and_close_events_merged() -> None:
    t = np.arange(0, 10, 0.01)
    f = np.zeros((t.size, 3))
    f[(t > 2) & (t < 2.05), 2] = 1.0     # 50 ms blip: dropped
    f[(t > 4) & (t < 5), 2] = 0.5
    f[(t > 5.1) & (t < 6), 2] = 0.5      # 100 ms gap: merged with the previous
    seg = segment_contacts(t, f)
    assert len(seg.events) == 1
    assert seg.events[0].t_start == pytest.approx(4.0, abs=0.02)
    assert seg.events[0].t_end == pytest.approx(6.0, abs=0.02)
