"""ClockPin: a sender's sample stamps moved onto the host clock by the least-delayed message."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from fsd_common.timebase import ClockPin

PERIOD = 5_000_000


@settings(max_examples=200, deadline=None)
@given(offset=st.integers(-10**15, 10**15),
       delays=st.lists(st.integers(0, 80_000_000), min_size=50, max_size=400),
       fast=st.integers(0, 300_000))
def test_pinned_times_are_true_to_the_fastest_delay(offset, delays, fast):
    """Whatever the delays (never negative; every 20th message quick, as on a working host), each
    pinned time is the true sample time plus at most the quickest delay seen so far in the window:
    a late message is not stamped late."""
    pin = ClockPin(window_s=10.0, max_behind_s=0.5)
    best = None
    for k, d in enumerate(delays):
        d = fast if k % 20 == 0 else d
        true = 1_700_000_000_000_000_000 + k * PERIOD
        best = d if best is None else min(best, d)
        t = pin(true - offset, true + d)
        assert true <= t <= true + best


def test_a_sender_clock_step_is_followed():
    pin = ClockPin(window_s=10.0, max_behind_s=0.5)
    t0 = 1_700_000_000_000_000_000
    for k in range(100):
        assert pin(k * PERIOD, t0 + k * PERIOD + 1000) == t0 + k * PERIOD + 1000
    # the sender's clock jumps back 2 s: pinned times would be 2 s early; followed at once
    k = 100
    assert pin(k * PERIOD - 2_000_000_000, t0 + k * PERIOD + 1000) == t0 + k * PERIOD + 1000
    assert pin((k + 1) * PERIOD - 2_000_000_000, t0 + (k + 1) * PERIOD + 5000) == t0 + (k + 1) * PERIOD + 1000
    assert pin.resets == 1
    # forward 2 s: the smaller offset takes over at once
    assert pin((k + 2) * PERIOD + 2_000_000_000, t0 + (k + 2) * PERIOD + 700) == t0 + (k + 2) * PERIOD + 700
