"""CounterClock: a Net F/T record's acquisition time, live, from the box's 7000 Hz counter (ft_seq).

The records are made here as a box and a busy host would make them: sampled on the box's clock
(which may run a little fast or slow), received after a delay that is never negative, sometimes
held back tens of ms by a stall and then delivered in a burst."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from fsd_common.timebase import FT_RATE_HZ, CounterClock

T0 = 1_700_000_000_000_000_000
SEC = 1_000_000_000


def _stream(n: int, rate_hz: int, delays: list[int], *, ft0: int = 0, ppm: float = 0.0,
            stall_every: int = 0, stall_ns: int = 0) -> list[tuple[int, int, int]]:
    """(true acquisition ns, ft_seq, receive ns) for n records at rate_hz. A stall holds every record
    of the next stall_ns back until its end (a burst), as a preempted bridge delivers them."""
    step = FT_RATE_HZ // rate_hz
    out = []
    release = 0
    for k in range(n):
        true = T0 + k * SEC // rate_hz
        ft = (ft0 + round(k * step * (1 + ppm * 1e-6))) & 0xFFFFFFFF
        if stall_every and k % stall_every == 0:
            release = true + stall_ns
        recv = max(true + delays[k % len(delays)], release)
        out.append((true, ft, recv))
    return out


@settings(max_examples=60, deadline=None)
@given(delays=st.lists(st.integers(50_000, 3_000_000), min_size=20, max_size=200),
       ppm=st.floats(-100, 100), ft0=st.integers(0, 0xFFFFFFFF),
       stall_ns=st.integers(0, 60_000_000), rate=st.sampled_from([100, 200, 1000]), batch=st.integers(1, 40))
def test_acquisition_times_are_true_to_a_ms_through_stalls_and_a_counter_wrap(delays, ppm, ft0, stall_ns, rate,
                                                                              batch):
    """Once the counter has proved itself (two checkpoints, 4 s), every record's time is within 1 ms
    of when the box sampled it, even those a stall delivered up to 60 ms late in a burst; the
    counter may start anywhere, so it wraps in some examples. Records come `batch` at a time, as
    the compensator takes them (RDT buffered mode, a backlog)."""
    clock = CounterClock()
    recs = _stream(12 * rate, rate, delays, ft0=ft0, ppm=ppm, stall_every=rate // 2 + 7, stall_ns=stall_ns)
    times: list[int] = []
    for i in range(0, len(recs), batch):
        chunk = recs[i:i + batch]
        times += clock.many([ft for _, ft, _ in chunk], [recv for _, _, recv in chunk])
    worst_receive = 0
    for (true, _, recv), t in zip(recs, times, strict=True):
        if recv - T0 > 5 * SEC:
            assert clock.trusted
            assert abs(t - true) <= 1_000_000, (t - true, recv - true)
            worst_receive = max(worst_receive, recv - true)
    assert worst_receive >= min(stall_ns, 3_000_000) * 0.5  # the receive stamps really were late
    assert clock.restarts == 0


def test_until_the_counter_is_proven_and_when_it_does_not_count_host_time_the_receive_stamp_stands():
    # a counter that runs at half the host's pace (a replay at --rate 2, an emulator's own counter)
    clock = CounterClock()
    for _true, ft, recv in _stream(2000, 200, [200_000], ppm=-500_000):
        assert clock(ft, recv) == recv
    assert not clock.trusted
    # one counting the records (ft_seq = seq), as some test feeders do
    clock = CounterClock()
    for k in range(2000):
        recv = T0 + k * 5_000_000 + 300_000
        assert clock(k, recv) == recv
    # a good counter: receive stamps for the first two checkpoints, then the counter
    clock = CounterClock()
    got = [(clock(ft, recv), true, recv) for true, ft, recv in _stream(1400, 200, [300_000, 2_000_000])]
    assert all(t == recv for t, _, recv in got[:400])
    assert all(abs(t - true) <= 400_000 for t, true, _ in got[900:])


def test_a_box_restart_starts_the_proof_again_and_then_follows_the_new_counter():
    clock = CounterClock()
    first = _stream(1200, 200, [250_000])
    for _, ft, recv in first:
        clock(ft, recv)
    assert clock.trusted
    # power-cycled: ft_seq starts again from 0, 2 s later
    later = [(true + 8 * SEC, ft, recv + 8 * SEC) for true, ft, recv in _stream(1200, 200, [250_000, 4_000_000])]
    got = [(clock(ft, recv), true, recv) for true, ft, recv in later]
    assert clock.restarts == 1
    assert got[0][0] == got[0][2]  # the receive stamp while the new counter proves itself
    assert clock.trusted and all(abs(t - true) <= 300_000 for t, true, _ in got[1000:])


@settings(max_examples=60, deadline=None)
@given(delays=st.lists(st.integers(0, 8_000_000), min_size=5, max_size=100), rate=st.sampled_from([200, 1000, 7000]))
def test_times_never_step_back_when_the_counter_takes_over_from_receive_stamps(delays, rate):
    """The switch from receive stamps to the (earlier) pinned counter, and a quick record lowering
    the pin, would step times back by up to the receive delay: at 7 kHz that is a run of samples
    a history drops (and five in a row read as a clock step)."""
    clock = CounterClock()
    recs = _stream(6 * rate, rate, delays)
    times = [clock(ft, recv) for _, ft, recv in recs[: 3 * rate]]
    for i in range(3 * rate, len(recs), 7):
        times += clock.many([ft for _, ft, _ in recs[i:i + 7]], [recv for _, _, recv in recs[i:i + 7]])
    assert clock.trusted
    assert all(b > a for a, b in zip(times, times[1:], strict=False))


@settings(max_examples=60, deadline=None)
@given(delays=st.lists(st.integers(50_000, 3_000_000), min_size=20, max_size=200),
       rate_ratio=st.floats(0.9, 1.1), ft0=st.integers(0, 0xFFFFFFFF), rate=st.sampled_from([100, 200, 1000]))
def test_a_counter_that_runs_slow_or_fast_never_dates_records_by_more_than_its_allowance(delays, rate_ratio, ft0,
                                                                                           rate):
    """A box counter running at 0.9-1.1x host time (an emulator, a bad crystal): every record's time
    is within the drift allowance (0.1 % of the 2 s window) plus the receive delay of its truth,
    trusted or not; one off by more than 0.2 % is not trusted (its receive stamps stand), one
    within 100 ppm is. With the 1 % allowance a 0.99x counter came out 17-39 ms early, trusted."""
    clock = CounterClock()
    ppm = (rate_ratio - 1.0) * 1e6
    recs = _stream(8 * rate, rate, delays, ft0=ft0, ppm=ppm)
    times = clock.many([ft for _, ft, _ in recs[:1]], [recs[0][2]])
    for _, ft, recv in recs[1:]:
        times.append(clock(ft, recv))
    for (true, _, recv), t in zip(recs, times, strict=True):
        if recv - T0 > 5 * SEC:
            assert abs(t - true) <= 2_000_000 + max(delays) + 1_000, (t - true, rate_ratio, clock.trusted)
    if abs(ppm) > 2000:
        assert not clock.trusted
    elif abs(ppm) <= 100:
        assert clock.trusted
