"""PoseTrack.at_many / WristTrack.at_many (the compensator's batch lookups) give, for every stamp,
exactly what the per-sample lookups give: the same bits, every flag, on histories with holes,
clock steps, missing velocities, and stamps before, between and past the states."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import fsd_common.compensation.tracks as tracks
from fsd_common.compensation.tracks import PoseTrack, WristTrack

T0 = 1_700_000_000_000_000_000
NAMES = ("x", "y", "z", "roll", "tilt")


@pytest.fixture(params=[1, tracks.MANY], ids=["arrays", "default"])
def many(request, monkeypatch):
    """1: every lookup on the array path; the default: small batches take the scalar one."""
    monkeypatch.setattr(tracks, "MANY", request.param)
    return request.param


# on a 1 ms / 0.5 ms grid, so that ties (a gap equal to the stale limit or the skew, a query on a
# state's stamp) come up; negative gaps: states out of order, and clock steps
_gaps = st.lists(st.integers(-3, 30).map(lambda g: g * 1_000_000), min_size=0, max_size=40)
_queries = st.lists(st.integers(-160, 1800).map(lambda q: q * 500_000), min_size=1, max_size=90)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])  # it only sets a constant
@given(gaps=_gaps, seed=st.integers(0, 2**32 - 1), stale_ms=st.integers(1, 60), latency_ms=st.integers(0, 30),
       queries=_queries)
def test_pose_lookups_many_equal_one_by_one(many, gaps, seed, stale_ms, latency_ms, queries):
    rng = np.random.default_rng(seed)
    track = PoseTrack(stale_ms * 1_000_000, 0.05, 0.005, latency_ns=latency_ms * 1_000_000)
    t = T0
    for g in gaps:
        t += g
        velocity = rng.normal(size=5).tolist() if rng.random() < 0.7 else []
        track.add(t, NAMES, rng.normal(0, 0.3, size=5).tolist(), velocity)
    q = np.array(queries, dtype=np.int64) + T0
    got = track.at_many(q)
    for k, stamp in enumerate(q.tolist()):
        p = track.at(stamp)
        assert (got.roll[k], got.tilt[k], bool(got.stale[k]), bool(got.moving[k])) == (p.roll, p.tilt, p.stale, p.moving)
        assert tuple(got.acc[k].tolist()) == tuple(p.acc)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])  # it only sets a constant
@given(gaps=_gaps, seed=st.integers(0, 2**32 - 1), skew_ms=st.integers(1, 10),
       queries=_queries)
def test_wrist_lookups_many_equal_one_by_one(many, gaps, seed, skew_ms, queries):
    rng = np.random.default_rng(seed)
    track = WristTrack(skew_ms * 1_000_000)
    t = T0
    for g in gaps:
        t += g
        track.add(t, tuple(rng.normal(size=6).tolist()))
    q = np.array(queries, dtype=np.int64) + T0
    got, found = track.at_many(q)
    for k, stamp in enumerate(q.tolist()):
        w = track.at(stamp)
        assert bool(found[k]) == (w is not None)
        assert tuple(got[k].tolist()) == (tuple(w) if w is not None else (0.0,) * 6)


def test_covered_until_is_where_covers_turns_false():
    track = PoseTrack(50_000_000, 0.05, 0.005, latency_ns=7_000_000)
    assert track.covered_until() is None
    for i in range(12):
        track.add(T0 + i * 5_000_000, NAMES, (0.0, 0.0, 0.001 * i, 0.1, -0.1), (0.0, 0.0, 0.2, 0.0, 0.0))
    until = track.covered_until()
    assert until is not None and track.covers(until) and not track.covers(until + 1)
