"""Clock offsets and residual lag estimation."""

from __future__ import annotations

import numpy as np
import pytest

from services.analysis.timeline import ClockSample, best_offset, estimate_lag, to_local


def _pulses(t: np.ndarray, centers: list[float], width: float = 0.4) -> np.ndarray:
    return sum(np.exp(-0.5 * ((t - c) / (width / 4)) ** 2) for c in centers)


@pytest.mark.parametrize("lag", [0.0, 0.030, -0.0437, 0.1234])
def test_lag_estimation_recovers_injected_lag(lag: float) -> None:
    rng = np.random.default_rng(1)
    t_ref = np.arange(0, 20, 0.01)  # 100 Hz, like the paper's sensors
    centers = [2.0, 4.5, 7.0, 9.2, 12.0, 15.3, 17.5]
    ref = _pulses(t_ref, centers) + rng.normal(0, 0.003, t_ref.size)
    t_sig = np.arange(0.003, 20, 0.01)  # a different phase: another bridge
    sig = _pulses(t_sig - lag, centers) * 1.05 + rng.normal(0, 0.003, t_sig.size)
    est = estimate_lag(t_ref, ref, t_sig, sig, max_lag_s=0.5)
    assert est.lag_s == pytest.approx(lag, abs=0.002)  # well under one sample period
    assert est.correlation > 0.95


def test_lag_of_constant_signal_is_reported_unknown() -> None:
    t = np.arange(0, 5, 0.01)
    est = estimate_lag(t, np.ones_like(t), t, np.ones_like(t))
    assert est.lag_s == 0.0 and np.isnan(est.correlation)


def test_best_offset_uses_minimum_delay_sample() -> None:
    true_offset = 5_000_000  # remote clock 5 ms ahead
    samples = []
    for t0, out_ns, back_ns in ((0, 2_000_000, 9_000_000), (100_000_000, 300_000, 300_000),
                                (200_000_000, 4_000_000, 100_000)):
        t1 = t0 + out_ns + true_offset
        t2 = t1 + 50_000
        t3 = t2 - true_offset + back_ns
        samples.append(ClockSample(t0, t1, t2, t3))
    off = best_offset(samples)
    assert off is not None
    assert off.offset_ns == pytest.approx(true_offset)  # symmetric sample: exact
    assert off.delay_ns == 600_000
    assert off.samples == 3
    local = to_local(np.array([1_000_000_000 + true_offset]), off)
    assert local[0] == 1_000_000_000
    assert best_offset([]) is None


def test_dejitter_recovers_acquisition_times_from_the_box_counter() -> None:
    from services.analysis.timeline import dejitter

    rng = np.random.default_rng(5)
    n = 3000
    t_true = 1_800_000_000_000_000_000 + np.cumsum(rng.integers(9_000_000, 11_000_000, n))  # ~100 Hz, uneven
    ft_seq = 123_456 + ((t_true - t_true[0]) * 7000 * (1 + 50e-6) // 1_000_000_000)  # box crystal 50 ppm fast
    delay = rng.exponential(2e6, n) + (rng.random(n) < 0.05) * rng.uniform(0, 200e6, n)  # stalls up to 200 ms
    stamps = (t_true + delay).astype(np.int64)
    out, info = dejitter(stamps, ft_seq)
    assert info.applied and info.p95_ms > 5
    err = (out - t_true) / 1e6
    assert np.percentile(np.abs(err - np.median(err)), 99) < 0.5   # sub-ms, vs stalls of 200 ms
    assert abs(np.median(err)) < 1.0
    same, info = dejitter(stamps, ft_seq[::-1].copy())
    assert not info.applied and np.array_equal(same, stamps)


def test_tip_times_join_their_own_drill_records_across_a_bridge_restart(tmp_path) -> None:
    """A Net F/T bridge that restarts within a trial counts seq from 1 again while the box's counter
    runs on. Tip samples join the drill record they came from by (seq, stamp): by seq alone, the
    first run's tips took the second run's acquisition times, 30 s late."""
    from fsd_common.messages import TipForce, WrenchSample
    from fsd_common.trialfile import TrialWriter, read_trial

    t0, period, n, gap = 1_800_000_000_000_000_000, 10_000_000, 300, 30_000_000_000
    w = TrialWriter(tmp_path / "egg-point-001.mcap", session="lab", flush_interval_s=0)
    w.add_metadata("trial", {"label": "egg-point", "trial": "lab-1", "session": "lab", "start_ns": str(t0)})
    rng = np.random.default_rng(3)
    truth = {}
    for run, start in ((1, t0), (2, t0 + n * period + gap)):
        for i in range(n):
            t = start + i * period
            ft = 1000 + (t - t0) * 7000 // 1_000_000_000  # the box counter runs through the restart
            stamp = t + int(rng.exponential(1e6))  # host receive stamps trail the truth
            seq = i + 1  # the bridge's own counter, from 1 in each run
            w.write("/drill/measured_cf", WrenchSample(stamp=stamp, seq=seq, rdt_seq=seq, ft_seq=ft, status=0,
                                                       force=(0.0, 0.0, 1.0), torque=(0.0,) * 3, frame="drill"), stamp)
            if run == 1:
                truth[seq] = t
                w.write("/tip/measured_cf", TipForce(stamp=stamp, seq=seq, force=(0.0, 0.0, 1.0), magnitude=1.0,
                                                     wrench=(0.0, 0.0, 1.0, 0.0, 0.0, 0.0), tool_weight=(0.0,) * 6,
                                                     hand_force=(0.0,) * 6, calibration="c", flags=[],
                                                     latency_ns=0), stamp + 1000)
    trial = read_trial(w.finish())
    tip = trial.acquisition_time("/tip/measured_cf")
    assert tip.method == "drill-record"
    want = np.array([truth[s] for s in trial.arrays("/tip/measured_cf", times=False)["seq"].tolist()])
    err_ms = np.abs(tip.ns - want) / 1e6
    assert err_ms.max() < 5, f"tip times off by up to {err_ms.max():.0f} ms"


def test_a_datagram_delivered_late_does_not_cost_the_trial_its_box_counter_times(tmp_path) -> None:
    """The network delivers one record after the next one (StreamGuard passes a late record on):
    its stamp is its late receipt. The box counter still orders every record, so the trial keeps
    box-counter times, and the late record gets its true one."""
    from fsd_common.messages import WrenchSample
    from fsd_common.trialfile import TrialWriter, read_trial

    t0, period, n = 1_800_000_000_000_000_000, 10_000_000, 400
    rng = np.random.default_rng(4)
    recs = []
    for i in range(n):
        t = t0 + i * period
        recs.append((i + 1, t, 1000 + i * 70, t + int(rng.exponential(1e6))))  # seq, truth, ft, stamp
    late = 200  # record 201 arrives after record 202, 15 ms late
    recs[late] = (*recs[late][:3], recs[late + 1][3] + 5_000_000)
    recs[late], recs[late + 1] = recs[late + 1], recs[late]
    w = TrialWriter(tmp_path / "egg-point-001.mcap", session="lab", flush_interval_s=0)
    w.add_metadata("trial", {"label": "egg-point", "trial": "lab-1", "session": "lab", "start_ns": str(t0)})
    for seq, _, ft, stamp in recs:
        w.write("/drill/measured_cf", WrenchSample(stamp=stamp, seq=seq, rdt_seq=seq, ft_seq=ft, status=0,
                                                   force=(0.0, 0.0, 1.0), torque=(0.0,) * 3, frame="drill"), stamp)
    trial = read_trial(w.finish())
    at = trial.acquisition_time("/drill/measured_cf")
    assert at.method == "box-counter", at
    truth = np.array([r[1] for r in recs])
    assert np.abs(at.ns - truth).max() < 3_000_000  # each record, the late one too, within 3 ms
