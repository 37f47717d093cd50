"""The per-sample pipeline, the pose/wrist histories and the alarm, against closed forms.

Artifacts here are real `.fsdcal` artifacts built from given rigid-body parameters
(services/compensator/oracle.py: physics_artifact), so the expected values are plain mechanics.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from fsd_common.compensation.pipeline import (
    NANO43,
    ZERO6,
    Limits,
    check_artifact,
    compensate,
    compensate_many,
    tip_force,
)
from fsd_common.compensation.tracks import ZERO3, PoseTrack, WristTrack
from fsd_common.errors import CalibrationError
from fsd_common.kinematics import gravity_in_frame
from services.compensator.alarm import LIMIT, OK, STALE, WARN, ForceAlarm
from services.compensator.oracle import LinearHand, Ranges, RigidTool, physics_artifact

D = 0.12  # tip offset, m
MASS, COM = 0.3, (0.002, -0.001, 0.05)
BIAS = (0.05, -0.02, 0.1, 0.001, -0.002, 0.0005)
WRIST_MASS, WRIST_COM, WRIST_BIAS = 0.6, (0.0, 0.0, 0.03), (0.5, 0.3, -0.2, 0.01, 0.02, 0.0)
W_LEAK = np.diag([0.02, 0.03, 0.05, 0.01, 0.01, 0.0]) + 0.002


def expected_tool(mass: float, com: tuple[float, ...], bias: tuple[float, ...], roll: float,
                  tilt: float) -> np.ndarray:
    """Rigid body in closed form: F = m g_sensor, τ = c × F, plus the biases."""
    f = mass * gravity_in_frame(roll, tilt)
    return np.concatenate([f, np.cross(com, f)]) + np.asarray(bias)


def tip_wrench(f: tuple[float, float, float], d: float = D) -> np.ndarray:
    """What a force f at the tip r = (0, 0, d) makes the drill sensor read: [f, r × f]."""
    return np.concatenate([f, np.cross((0.0, 0.0, d), f)])


@pytest.fixture(scope="module")
def art():
    return physics_artifact(RigidTool.of(MASS, COM, BIAS), tip_offset_m=D,
                            wrist=RigidTool.of(WRIST_MASS, WRIST_COM, WRIST_BIAS),
                            hand=LinearHand(W=W_LEAK, lo=(-20,) * 3 + (-2,) * 3, hi=(20,) * 3 + (2,) * 3,
                                            fallback_W=W_LEAK * 0.5),
                            ranges=Ranges((-0.5, -0.5), (0.5, 0.5), (-0.5, -0.5), (0.5, 0.5)))


@pytest.fixture(scope="module")
def tool_only():
    return physics_artifact(RigidTool.of(MASS, COM, BIAS), tip_offset_m=D)


def test_tip_force_follows_the_cross_product_not_the_papers_axis_order():
    f = (0.2, -0.1, 0.5)
    w = tip_wrench(f)
    assert w[3] == pytest.approx(-D * f[1]) and w[4] == pytest.approx(D * f[0])
    assert tip_force(w, D) == pytest.approx(f)
    # the paper's [τx/d, τy/d, fz] gives (-Fy, Fx, Fz): other axes, same magnitude
    paper = (w[3] / D, w[4] / D, w[2])
    assert paper == pytest.approx((-f[1], f[0], f[2]))
    assert math.dist(paper, (0, 0, 0)) == pytest.approx(math.dist(f, (0, 0, 0)))


def test_tool_weight_removed_at_every_pose(tool_only):
    f = (0.05, 0.12, -0.3)
    for roll, tilt in ((0.0, 0.0), (0.3, -0.2), (-0.45, 0.4)):
        tw = expected_tool(MASS, COM, BIAS, roll, tilt)
        res = compensate(tuple(tw + tip_wrench(f)), roll, tilt, None, tool_only)
        assert res.tool_weight == pytest.approx(tuple(tw), abs=1e-12)
        assert res.force == pytest.approx(f, abs=1e-9)
        assert res.magnitude == pytest.approx(math.dist(f, (0, 0, 0)))
        assert res.wrench == pytest.approx(tuple(tip_wrench(f)), abs=1e-12)
        assert res.hand_force == ZERO6
        assert res.calibration == tool_only.id
        assert res.flags == ()


def test_hand_leakage_removed_from_the_wrist_change(art):
    roll, tilt = 0.2, -0.1
    hand = np.array([3.0, -2.0, 5.0, 0.2, -0.1, 0.05])  # the surgeon's wrench on the sleeve
    wrist = expected_tool(WRIST_MASS, WRIST_COM, WRIST_BIAS, roll, tilt) + hand
    leak = W_LEAK @ hand
    f = (-0.08, 0.03, 0.25)
    drill = expected_tool(MASS, COM, BIAS, roll, tilt) + leak + tip_wrench(f)
    res = compensate(tuple(drill), roll, tilt, tuple(wrist), art)
    assert res.hand_force == pytest.approx(tuple(leak), abs=1e-12)
    assert res.force == pytest.approx(f, abs=1e-9)
    assert res.flags == ()


def test_extrapolated_pose_and_hand_domain(art):
    # pose outside the calibrated range: the physics model still holds, the sample is flagged
    roll, tilt = 0.7, 0.0
    drill = expected_tool(MASS, COM, BIAS, roll, tilt)
    wrist = expected_tool(WRIST_MASS, WRIST_COM, WRIST_BIAS, roll, tilt)
    res = compensate(tuple(drill), roll, tilt, tuple(wrist), art)
    assert "extrapolated" in res.flags
    assert res.force == pytest.approx((0, 0, 0), abs=1e-9)
    # a hand force beyond the training domain: the linear fallback (here half the map) is used
    roll, tilt = 0.1, 0.1
    hand = np.array([30.0, 0, 0, 0, 0, 0])
    wrist = expected_tool(WRIST_MASS, WRIST_COM, WRIST_BIAS, roll, tilt) + hand
    drill = expected_tool(MASS, COM, BIAS, roll, tilt)
    res = compensate(tuple(drill), roll, tilt, tuple(wrist), art)
    assert res.flags == ("extrapolated", "hand-outside-domain")  # the alarm will not vouch for it
    assert res.hand_force == pytest.approx(tuple(0.5 * W_LEAK @ hand), abs=1e-12)
    # the batch path says the same
    many = compensate_many([tuple(drill)] * 3, [roll] * 3, [tilt] * 3, [tuple(wrist)] * 3, art)
    assert all(m.flags == res.flags for m in many)


def test_overload_near_the_sensor_range(tool_only):
    limits = Limits(18.0, 0.25, 0.95)
    base = [0.0] * 6
    for axis, value, expect in ((2, 17.0, False), (2, 17.2, True), (0, -17.2, True), (4, 0.23, False),
                                (4, 0.24, True), (5, -0.24, True)):
        w = list(base)
        w[axis] = value
        res = compensate(tuple(w), 0.0, 0.0, None, tool_only, limits=limits)
        assert ("overload" in res.flags) is expect, (axis, value)
    assert NANO43.force_n == 18.0 and NANO43.torque_nm == 0.25


def test_no_calibration_passes_the_raw_wrench_minus_offset():
    drill = (0.1, 0.2, 0.3, 0.012, -0.024, 0.0)
    off = (0.1, 0.0, 0.0, 0.0, 0.0, 0.0)
    res = compensate(drill, 0.0, 0.0, None, None, off, fallback_tip_offset_m=0.12)
    assert res.flags == ("no-calibration",)
    assert res.calibration == ""
    assert res.wrench == pytest.approx((0.0, 0.2, 0.3, 0.012, -0.024, 0.0))
    assert res.force == pytest.approx((-0.2, -0.1, 0.3))


def test_missing_wrist_sample_flags_stale_and_pose_flags_pass_through(art):
    drill = tuple(expected_tool(MASS, COM, BIAS, 0.0, 0.0))
    res = compensate(drill, 0.0, 0.0, None, art)
    assert res.flags == ("stale",) and res.hand_force == ZERO6
    res = compensate(drill, 0.0, 0.0, None, art, moving=True, stale=False)
    assert res.flags == ("stale", "moving")


def test_offset_is_removed_after_the_models(tool_only):
    roll, tilt = -0.2, 0.3
    drift = np.array([0.04, -0.03, 0.02, 0.002, 0.001, -0.001])
    tw = expected_tool(MASS, COM, BIAS, roll, tilt)
    res = compensate(tuple(tw + drift), roll, tilt, None, tool_only, tuple(drift))
    assert res.wrench == pytest.approx(ZERO6, abs=1e-12)


def test_pose_aware_rezero_stays_zero_at_other_poses_where_a_plain_tare_does_not(tool_only):
    """A thermal drift shifts the biases. Re-zero = mean compensated wrench at one pose; it stays
    right at every pose. A plain tare of the raw reading at that pose is wrong elsewhere."""
    drift = np.array([0.06, 0.04, -0.05, 0.003, -0.002, 0.001])
    a, b = (0.0, 0.0), (0.4, -0.35)
    raw_a = expected_tool(MASS, COM, BIAS, *a) + drift
    offset = compensate(tuple(raw_a), *a, None, tool_only).wrench  # with no contact, only the drift is left
    assert offset == pytest.approx(tuple(drift), abs=1e-12)
    raw_b = expected_tool(MASS, COM, BIAS, *b) + drift
    assert compensate(tuple(raw_b), *b, None, tool_only, offset).magnitude == pytest.approx(0.0, abs=1e-9)
    tare = raw_a  # a plain tare: subtract the raw reading at pose a, no model
    plain = compensate(tuple(raw_b), *b, None, None, tuple(tare), fallback_tip_offset_m=D)
    assert plain.magnitude > 0.3  # the tool weight changed with the pose: hundreds of mN of error


def test_check_artifact_refuses_what_the_pipeline_cannot_use(art):
    check_artifact(art)

    class NaNModel:
        id, tip_offset_m, has_hand_force = "x", 0.1, False

        def has_tool_weight(self, sensor):
            return True

        def tool_weight(self, sensor, roll, tilt):
            return np.full(6, np.nan), False

    with pytest.raises(CalibrationError, match="finite"):
        check_artifact(NaNModel())

    class NoDrill(NaNModel):
        def has_tool_weight(self, sensor):
            return False

    with pytest.raises(CalibrationError, match="no tool-weight model"):
        check_artifact(NoDrill())

    class FarTip(NaNModel):
        tip_offset_m = 5.0

    with pytest.raises(CalibrationError, match="tip offset"):
        check_artifact(FarTip())

    class Raises(NaNModel):
        def tool_weight(self, sensor, roll, tilt):
            raise IndexError("boom")

    with pytest.raises(CalibrationError, match="boom"):
        check_artifact(Raises())


# --- histories --------------------------------------------------------------------------------------

NAMES = ("x", "y", "z", "roll", "tilt")
MS = 1_000_000


def test_pose_interpolates_at_the_stamp_and_flags_stale():
    p = PoseTrack(stale_after_ns=50 * MS, moving_rad_s=0.05, moving_m_s=0.005)
    assert p.at(0).stale
    p.add(1000 * MS, NAMES, (0, 0, 0, 0.1, -0.2), (0, 0, 0, 0, 0))
    p.add(1010 * MS, NAMES, (0, 0, 0, 0.2, -0.1), (0, 0, 0, 0, 0))
    pose = p.at(1002 * MS)
    assert (pose.roll, pose.tilt) == pytest.approx((0.12, -0.18))
    assert not pose.stale and not pose.moving
    assert p.at(1050 * MS).stale is False  # 40 ms after the newest: still fresh
    late = p.at(1061 * MS)
    assert late.stale and (late.roll, late.tilt) == pytest.approx((0.2, -0.1))  # held, not extrapolated
    p.add(1200 * MS, NAMES, (0, 0, 0, 0.2, -0.1), (0, 0, 0, 0, 0))
    assert p.at(1100 * MS).stale  # a 190 ms hole in the robot data: no guessing across it


def test_pose_moving_from_velocity_or_position_change():
    p = PoseTrack(stale_after_ns=50 * MS, moving_rad_s=0.05, moving_m_s=0.005)
    p.add(0, NAMES, (0, 0, 0, 0, 0), (0, 0, 0, 0.1, 0))
    assert p.at(0).moving
    p.add(5 * MS, NAMES, (0, 0, 0, 0, 0), (0.01, 0, 0, 0, 0))  # 10 mm/s linear
    assert p.at(5 * MS).moving
    q = PoseTrack(stale_after_ns=50 * MS, moving_rad_s=0.05, moving_m_s=0.005)
    q.add(0, NAMES, (0, 0, 0, 0, 0), ())
    q.add(10 * MS, NAMES, (0, 0, 0, 0.0002, 0), ())  # 0.02 rad/s: still
    q.add(20 * MS, NAMES, (0, 0, 0, 0.0022, 0), ())  # 0.2 rad/s: moving
    assert not q.at(5 * MS).moving
    assert q.at(15 * MS).moving
    with pytest.raises(ValueError, match="roll"):
        q.add(30 * MS, ("x", "y"), (0, 0), ())
    q.add(1 * MS, NAMES, (0, 0, 0, 0, 0), ())
    assert q.out_of_order == 1


def test_wrist_nearest_within_skew():
    w = WristTrack(skew_ns=10 * MS)
    assert w.at(0) is None
    w.add(100 * MS, (1.0,) * 6)
    w.add(105 * MS, (2.0,) * 6)
    assert w.at(101 * MS) == pytest.approx((1.2,) * 6)
    assert w.at(112 * MS) == (2.0,) * 6
    assert w.at(120 * MS) is None
    assert w.at(91 * MS) == (1.0,) * 6
    assert w.at(80 * MS) is None
    # late neighbours: the newest sample up to the hold, never a future one
    assert w.held(150 * MS, 50 * MS) == (2.0,) * 6
    assert w.held(156 * MS, 50 * MS) is None
    assert w.held(99 * MS, 50 * MS) is None


def test_a_wrist_wrench_that_is_not_six_numbers_is_refused_and_the_history_stays_as_it_was():
    w = WristTrack(skew_ns=10 * MS)
    w.add(100 * MS, (1.0,) * 6)
    with pytest.raises(ValueError, match="6 numbers"):
        w.add(101 * MS, (1.0,) * 5)
    with pytest.raises(ValueError, match="6 numbers"):
        w.add_many([102 * MS, 103 * MS], [(2.0,) * 6, (2.0,) * 3])
    with pytest.raises(ValueError, match="6 numbers"):
        w.add_many([102 * MS, 103 * MS], [(2.0,) * 5, (2.0,) * 7])  # twelve numbers, not two wrenches
    with pytest.raises(TypeError):
        w.add_many([102 * MS, 103 * MS], [(2.0,) * 6, None])  # type: ignore[list-item]
    assert len(w) == 1 and w.at(104 * MS) == (1.0,) * 6  # nothing of the refused batches was kept
    w.add_many([105 * MS, 106 * MS], [(3.0,) * 6, (4.0,) * 6])
    assert w.at(105 * MS) == (3.0,) * 6 and w.at(106 * MS) == (4.0,) * 6


class TupleWrists:
    """The wrist history as it is specified, one tuple per sample, for WristTrack to be held to."""

    def __init__(self, skew_ns: int) -> None:
        self.skew, self.samples = skew_ns, []

    def add(self, stamp: int, wrench: tuple[float, ...]) -> None:
        self.samples.append((stamp, wrench))

    def at(self, stamp: int) -> tuple[float, ...] | None:
        before = [(t, w) for t, w in self.samples if t <= stamp and stamp - t <= self.skew]
        after = [(t, w) for t, w in self.samples if t > stamp and t - stamp <= self.skew]
        if before and after:
            (t0, w0), (t1, w1) = before[-1], after[0]
            a = (stamp - t0) / (t1 - t0)
            return tuple(x0 + a * (x1 - x0) for x0, x1 in zip(w0, w1, strict=True))
        if before:
            return before[-1][1]
        return after[0][1] if after else None


@settings(max_examples=150, deadline=None)
@given(steps=st.lists(st.integers(1, 9), min_size=1, max_size=60), batch=st.integers(1, 8),
       keep=st.integers(2, 12), probes=st.lists(st.integers(-15, 600), min_size=1, max_size=20))
def test_wrist_lookups_are_those_of_one_tuple_per_sample(steps, batch, keep, probes):
    """Each wrench component distinct, so a shifted or swapped float in the flat history shows;
    added in batches and trimmed, looked up and held at stamps around and between the samples."""
    w, ref = WristTrack(12 * MS, keep=keep), TupleWrists(12 * MS)
    stamps, wrenches = _all_added(steps)
    for i in range(0, len(stamps), batch):
        w.add_many(stamps[i:i + batch], wrenches[i:i + batch])
    kept = w._stamps[0]
    for stamp, wrench in zip(stamps, wrenches, strict=True):
        if stamp >= kept:  # what trimming left
            ref.add(stamp, wrench)
    for p in probes:
        stamp = kept + p * MS // 3
        got, want = w.at(stamp), ref.at(stamp)
        assert (got is None) == (want is None), stamp
        if want is not None:
            assert got == pytest.approx(want, abs=1e-12), stamp
        held = [x for x in ref.samples if x[0] <= stamp and stamp - x[0] <= 5 * MS]
        assert w.held(stamp, 5 * MS) == (held[-1][1] if held else None)


def _all_added(steps: list[int]) -> tuple[list[int], list[tuple[float, ...]]]:
    t, out_t, out_w = 0, [], []
    for k, step in enumerate(steps, start=1):
        t += step * MS
        out_t.append(t)
        out_w.append(tuple(float(10 * k + j) for j in range(6)))
    return out_t, out_w


# --- alarm ------------------------------------------------------------------------------------------


def test_alarm_hysteresis():
    a = ForceAlarm(warn_n=1.0, limit_n=2.0, hysteresis_n=0.1)
    assert a.state == STALE
    seq = [(0.5, OK), (0.99, OK), (1.0, WARN), (0.95, WARN), (0.91, WARN), (0.89, OK), (1.5, WARN),
           (2.0, LIMIT), (1.95, LIMIT), (1.91, LIMIT), (1.89, WARN), (2.5, LIMIT), (0.5, OK)]
    for mag, want in seq:
        assert a.update(mag) == want, mag
    assert a.update(0.1, ("overload",)) == LIMIT
    assert a.update(0.1, ("no-calibration",)) == STALE
    assert a.update(0.1, ("stale",)) == STALE
    assert a.update(0.1, ("moving", "extrapolated")) == OK
    # a hand wrench outside the model's domain: below warn it is ok, above it neither ok nor limit
    a = ForceAlarm(warn_n=1.0, limit_n=2.0, hysteresis_n=0.1)
    outside = ("moving", "extrapolated", "hand-outside-domain")
    assert a.update(0.5, outside) == OK
    assert a.update(1.6, outside) == STALE
    assert a.update(5.0, outside) == STALE       # never limit on a guess ...
    assert a.update(5.0, (*outside, "overload")) == LIMIT  # ... but a clipped sensor is as bad as it gets
    assert a.update(2.5, ("moving",)) == LIMIT   # inside the domain a force above the limit is a limit


@settings(max_examples=200, deadline=None)
@given(warn=st.floats(0.01, 10.0), extra=st.floats(0.0, 10.0), share=st.floats(0.0, 0.999),
       forces=st.lists(st.floats(0.0, 30.0), min_size=1, max_size=30))
@example(warn=1.0, extra=1.0, share=0.999, forces=[0.1, 1.5, 2.5, 0.5])
def test_for_any_valid_levels_the_alarm_clears_at_zero_force_and_meets_its_levels(warn, extra, share, forces):
    """Any warn <= limit with 0 <= hysteresis < warn: whatever came before, 0 N reads ok; at or
    above the limit it reads limit, from warn up at least warn, below warn - hysteresis ok, and
    limit never below limit - hysteresis. ForceAlarm(1, 2, 5) read
    `limit` at 0 N for ever after one excursion (issue 30): such levels are refused."""
    limit, hyst = warn + extra, share * warn
    a = ForceAlarm(warn, limit, hyst)
    for f in forces:
        st_ = a.update(f)
        if f >= limit:
            assert st_ == LIMIT
        elif f < warn - hyst:
            assert st_ == OK, (f, warn, limit, hyst)
        elif f >= warn:
            assert st_ in (WARN, LIMIT)
        if st_ == LIMIT:
            assert f >= limit - hyst
    assert a.update(0.0) == OK


@pytest.mark.parametrize(("warn", "limit", "hyst"), [(1.0, 2.0, 5.0), (1.0, 2.0, 1.0), (1.0, 2.0, -0.1)])
def test_levels_whose_alarm_could_not_clear_are_refused(warn, limit, hyst):
    with pytest.raises(ValueError, match="hysteresis"):
        ForceAlarm(warn, limit, hyst)


# --- the batch form used when a backlog builds up ---------------------------------------------------


@pytest.mark.parametrize("which", ["physics", "synthetic", "none"])
def test_compensate_many_equals_compensate_per_sample(which, art):
    from fsd_common.compensation.pipeline import batch_consistent, compensate_many
    from services.compensator.oracle import synthetic_artifact

    a = {"physics": art, "synthetic": synthetic_artifact(3), "none": None}[which]
    batch = batch_consistent(a)  # the service's own guard: a backlog uses the batch evaluators only if True
    if which == "physics":
        assert batch
    rng = np.random.default_rng(7)
    n = 200
    roll = rng.uniform(-0.8, 0.8, n)  # partly outside the calibrated ranges
    tilt = rng.uniform(-0.8, 0.8, n)
    drill = rng.normal(0, 2.0, (n, 6)) * [1, 1, 1, 0.02, 0.02, 0.02]
    drill[5, 2] = 17.5  # overload
    wrist: list[tuple[float, ...] | None] = [tuple(x) for x in rng.normal(0, 15.0, (n, 6)) * [1, 1, 1, 0.1, 0.1, 0.1]]
    wrist[3] = wrist[10] = None
    stale = rng.random(n) < 0.1
    moving = rng.random(n) < 0.1
    off = (0.01, -0.02, 0.03, 0.001, 0.0, -0.001)
    many = compensate_many(drill, roll, tilt, wrist, a, off, stale=stale, moving=moving, batch=batch)
    flags = set()
    for i, got in enumerate(many):
        one = compensate(tuple(drill[i]), float(roll[i]), float(tilt[i]), wrist[i], a, off, stale=bool(stale[i]),
                         moving=bool(moving[i]))
        assert got.flags == one.flags and got.calibration == one.calibration, i
        for field in ("force", "wrench", "tool_weight", "hand_force"):
            assert getattr(got, field) == pytest.approx(getattr(one, field), abs=1e-12, rel=1e-12), (i, field)
        assert got.magnitude == pytest.approx(one.magnitude, abs=1e-12, rel=1e-12)
        assert all(type(x) is float for x in got.force + got.wrench), [type(x) for x in got.force + got.wrench]
        flags |= set(got.flags)
    assert {"stale", "moving", "overload"} <= flags
    if a is not None:
        assert "extrapolated" in flags


def test_batch_consistent_in_slices_gives_the_same_answer():
    from fsd_common.compensation.pipeline import batch_consistent, batch_consistent_steps
    from fsd_common.steps import drive
    from services.compensator.oracle import synthetic_artifact
    from tests.helpers import run_slices

    art = synthetic_artifact(1)
    n, result = run_slices(batch_consistent_steps(art))
    assert n >= 3 and result is True and batch_consistent(art) is True
    assert drive(batch_consistent_steps(None)) is False  # nothing to batch


@given(history=st.integers(1, 50), step_s=st.floats(-86400.0, 86400.0).filter(lambda x: abs(x) > 1.0))
def test_tracks_survive_a_clock_step_or_a_future_stamp(history, step_s):
    """Seen on c0a5c7e: one robot state stamped +1 day made every later tip sample stale until a
    restart. After a step of the sender's clock, either way, the tracks follow within REBASE_AFTER
    samples (a single far-future stamp is a step forward and back)."""
    from fsd_common.compensation.tracks import REBASE_AFTER

    period = 5_000_000  # 200 Hz
    poses, wrists = PoseTrack(50_000_000, 0.05, 0.005), WristTrack(20_000_000)
    t = 1_700_000_000_000_000_000
    for k in range(history):
        poses.add(t + k * period, ("roll", "tilt"), (0.1, 0.2), ())
        wrists.add(t + k * period, (0.0,) * 6)
    stepped = t + history * period + int(step_s * 1e9)
    poses.add(stepped, ("roll", "tilt"), (0.1, 0.2), ())  # a stray stamp, or the clock stepping
    wrists.add(stepped, (0.0,) * 6)
    now = t + (history + 1) * period  # the genuine clock goes on
    for k in range(REBASE_AFTER + 1):
        poses.add(now + k * period, ("roll", "tilt"), (0.3, 0.4), ())
        wrists.add(now + k * period, (1.0,) * 6)
    at = now + REBASE_AFTER * period
    assert poses.at(at).stale is False and poses.at(at).roll == pytest.approx(0.3)
    assert wrists.at(at) == (1.0,) * 6


@pytest.mark.parametrize("scale", [1e300, 1e6])
def test_a_model_that_is_absurd_inside_its_domain_is_refused_however_well_formed(scale):
    """Seen on c0a5c7e: an MLP scaled to 1e300 (hash recomputed, so the file is well formed) was
    accepted; every tip result was then non-finite and the tip stream went silent. The check now
    runs the hand-force model itself at probes inside its training domain."""
    from fsd_common.calibration.artifact import build_artifact
    from services.calibration.synthetic import toy_artifact

    good, _ = toy_artifact(hand="mlp")
    check_artifact(good)
    arrays = dict(good.arrays)
    arrays["hf.model.W1"] = arrays["hf.model.W1"] * scale  # the output layer: big or inf at the domain mean
    with np.errstate(over="ignore", invalid="ignore"):
        bad = build_artifact(good.meta, arrays)  # a valid, re-hashed artifact
        with pytest.raises(CalibrationError, match="hand.force .*(beyond what the drill sensor can read|finite)"):
            check_artifact(bad)


def test_a_tool_weight_the_sensor_could_never_read_is_refused():
    class Heavy:
        id, tip_offset_m, has_hand_force = "heavy", 0.1, False

        def has_tool_weight(self, sensor):
            return True

        def tool_weight(self, sensor, roll, tilt):  # 40 kg on an 18 N sensor, at some poses only
            return np.array([0.0, 0.0, 400.0 * roll, 0.0, 0.0, 0.0]), False

    with pytest.raises(CalibrationError, match="beyond what the drill sensor can read"):
        check_artifact(Heavy())


def test_pose_paired_on_acquisition_time_when_the_robot_reports_late():
    """States stamped t carry the pose of t - 10 ms: with latency_ns the lookup at a drill sample's
    time returns the pose the robot had then (interpolated, or extrapolated with the reported
    velocity while the later state has not arrived); without it, the stale pose."""
    lat = 10 * MS
    rate = 0.2  # rad/s roll
    late = PoseTrack(stale_after_ns=50 * MS, moving_rad_s=0.05, moving_m_s=0.005, latency_ns=lat)
    plain = PoseTrack(stale_after_ns=50 * MS, moving_rad_s=0.05, moving_m_s=0.005)
    for k in range(0, 41):
        t = 1000 * MS + k * 5 * MS
        roll = rate * (t - lat - 1000 * MS) * 1e-9
        for p in (late, plain):
            p.add(t, NAMES, (0, 0, 0, roll, 0.0), (0, 0, 0, rate, 0.0))
    newest = 1200 * MS
    for at in (1100 * MS + 2 * MS, newest - 3 * MS, newest + 4 * MS):  # inside, near the end, past the newest
        truth = rate * (at - 1000 * MS) * 1e-9
        assert late.at(at).roll == pytest.approx(truth, abs=1e-9), at
        assert abs(plain.at(at).roll - truth) > 0.5 * rate * lat * 1e-9
    assert not late.at(newest + 4 * MS).stale


def test_acceleration_from_velocities_survives_jitter_and_a_stall():
    """v = a·t reported at 200 Hz with receive jitter, once delivered in a burst after a 60 ms
    stall: the estimate stays near a, never the huge slope of velocities over bunched stamps."""
    import random

    rng = random.Random(3)
    a = (0.8, -0.3, 0.1)
    p = PoseTrack(stale_after_ns=50 * MS, moving_rad_s=0.05, moving_m_s=0.005)
    stamps = []
    for k in range(200):
        t_true = k * 5 * MS
        recv = t_true + int(rng.uniform(0.2, 2.0) * MS)
        if 100 <= k < 112:  # a stall: twelve states arrive together 60 ms late
            recv = 112 * 5 * MS + (k - 100) * 50_000
        recv = max(recv, stamps[-1] + 1) if stamps else recv
        stamps.append(recv)
        v = tuple(ai * t_true * 1e-9 for ai in a)
        p.add(recv, NAMES, (*(0.5 * ai * (t_true * 1e-9) ** 2 for ai in a), 0.0, 0.0), (*v, 0.0, 0.0))
        if k >= 10:
            got = p.at(recv).acc
            if 100 <= k < 116:  # the late state looks like a hole until the rest arrive: no guess, or near a
                assert got == (0.0, 0.0, 0.0) or got == pytest.approx(a, rel=0.2), (k, got)
            else:
                assert got == pytest.approx(a, abs=0.05), (k, got)


# --- inertia ------------------------------------------------------------------------------------------

def _mount() -> np.ndarray:
    from services.simulator.physics import rpy_matrix

    return rpy_matrix((145.0, 0.0, 20.0))


@settings(deadline=None)  # the first example builds (and fully validates) an artifact
@given(st.floats(-0.6, 0.6), st.floats(-0.5, 0.5))
def test_an_upward_acceleration_of_one_g_weighs_like_gravity_once_more(roll, tilt):
    """The tool feels g − a: accelerating up at G doubles its weight, so the inertial load at
    a = (0, 0, G) equals the tool weight without its biases, at every pose and for either convention."""
    G = 9.80665
    bias = (0.1, -0.2, 0.3, 0.01, -0.02, 0.005)
    art = physics_artifact(RigidTool.of(0.41, (0.002, -0.003, 0.03), bias, mount=_mount()), tip_offset_m=0.125)
    tw, _ = art.tool_weight("drill", roll, tilt)
    load = art.inertial_load("drill", roll, tilt, (0.0, 0.0, G))
    assert np.asarray(load) == pytest.approx(np.asarray(tw) - np.asarray(bias), abs=1e-9)


def test_inertia_is_removed_with_the_tool_weight_and_batch_equals_single():
    art = physics_artifact(RigidTool.of(0.41, (0.002, -0.003, 0.03), mount=_mount()), tip_offset_m=0.125)
    rng = np.random.default_rng(5)
    n = 40
    roll, tilt = rng.uniform(-0.5, 0.5, n), rng.uniform(-0.4, 0.4, n)
    acc = [tuple(x) for x in rng.normal(0.0, 0.8, (n, 3)).tolist()]
    drill = rng.normal(0.0, 0.5, (n, 6)) * [1, 1, 1, 0.02, 0.02, 0.02]
    many = compensate_many(drill, roll, tilt, [None] * n, art, acc=acc)
    for i in range(n):
        plain = compensate(tuple(drill[i]), roll[i], tilt[i], None, art)
        with_acc = compensate(tuple(drill[i]), roll[i], tilt[i], None, art, acc=acc[i])
        load = np.asarray(art.inertial_load("drill", roll[i], tilt[i], acc[i]))
        # -m·Rdᵀa from first principles: the drill frame's rotation in the world is R(roll, tilt)·R_mount
        from fsd_common.rig import rotation_in_world

        Rd = rotation_in_world(roll[i:i + 1], tilt[i:i + 1])[0] @ _mount()
        f = -0.41 * Rd.T @ np.asarray(acc[i])
        assert load[:3] == pytest.approx(f, abs=1e-12)
        assert load[3:] == pytest.approx(np.cross((0.002, -0.003, 0.03), f), abs=1e-12)
        assert np.asarray(with_acc.tool_weight) == pytest.approx(np.asarray(plain.tool_weight) + load, abs=1e-12)
        assert np.asarray(with_acc.wrench) == pytest.approx(np.asarray(plain.wrench) - load, abs=1e-12)
        assert many[i].wrench == pytest.approx(with_acc.wrench, abs=1e-12)


def test_the_wrists_inertial_load_is_not_taken_for_the_hand():
    """The wrist carries the sleeve and the drill: as the robot accelerates it reads their
    d'Alembert load on top of the hand's wrench. That is no hand force, so the leakage estimated
    (and the tip force) of a moving robot must be those at rest, in the per-sample and the batch
    path alike."""
    art = physics_artifact(RigidTool.of(MASS, COM, BIAS, mount=_mount()), tip_offset_m=D,
                           wrist=RigidTool.of(WRIST_MASS, WRIST_COM, WRIST_BIAS),
                           hand=LinearHand(W=W_LEAK, lo=(-20,) * 3 + (-2,) * 3, hi=(20,) * 3 + (2,) * 3,
                                           fallback_W=W_LEAK * 0.5),
                           ranges=Ranges((-0.5, -0.5), (0.5, 0.5), (-0.5, -0.5), (0.5, 0.5)))
    rng = np.random.default_rng(11)
    n = 30
    roll, tilt = rng.uniform(-0.4, 0.4, n), rng.uniform(-0.4, 0.4, n)
    acc = [tuple(x) for x in rng.normal(0.0, 1.0, (n, 3)).tolist()]
    hands = rng.normal(0.0, 1.0, (n, 6)) * [2, 2, 2, 0.2, 0.2, 0.2]
    drills, wrists = [], []
    for i in range(n):
        at_rest_wrist = np.asarray(art.tool_weight("wrist", roll[i], tilt[i])[0]) + hands[i]
        wrists.append(tuple(at_rest_wrist + np.asarray(art.inertial_load("wrist", roll[i], tilt[i], acc[i]))))
        drills.append(tuple(np.asarray(art.tool_weight("drill", roll[i], tilt[i])[0])
                            + np.asarray(art.inertial_load("drill", roll[i], tilt[i], acc[i])) + W_LEAK @ hands[i]))
    many = compensate_many(drills, roll, tilt, wrists, art, acc=acc)
    for i in range(n):
        res = compensate(drills[i], roll[i], tilt[i], wrists[i], art, acc=acc[i])
        assert res.hand_force == pytest.approx(tuple(W_LEAK @ hands[i]), abs=1e-9)
        assert res.force == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
        assert many[i].hand_force == pytest.approx(res.hand_force, abs=1e-12)
        assert many[i].wrench == pytest.approx(res.wrench, abs=1e-12)
    # a missing wrist sample in the batch keeps the others' removal aligned
    gappy = list(wrists)
    gappy[3] = None
    part = compensate_many(drills, roll, tilt, gappy, art, acc=acc)
    for i in (0, 4, n - 1):
        assert part[i].hand_force == pytest.approx(many[i].hand_force, abs=1e-12)


def test_no_acceleration_is_guessed_across_lost_states():
    """States lost for 60 ms (not delayed: nothing arrives late): the index would count the hole as
    one period and read twelve times the acceleration; no estimate is made over it instead."""
    p = PoseTrack(stale_after_ns=50 * MS, moving_rad_s=0.05, moving_m_s=0.005)
    a = 0.5
    for k in list(range(0, 100)) + list(range(112, 140)):
        t = k * 5 * MS
        p.add(t, NAMES, (0.0, 0.0, 0.5 * a * (t * 1e-9) ** 2, 0.0, 0.0), (0.0, 0.0, a * t * 1e-9, 0.0, 0.0))
        got = p.at(t).acc[2]
        assert got <= a + 0.05, (k, got)
    assert p.at(139 * 5 * MS).acc[2] == pytest.approx(a, abs=0.05)  # and back once the window is whole


@settings(max_examples=200, deadline=None)
@given(batches=st.lists(st.lists(st.integers(-5, 40), min_size=1, max_size=12), min_size=1, max_size=12),
       keep=st.integers(3, 30))
@example(batches=[[0]] * 12 + [[0, 1, 2, 3, 4]], keep=3)  # a batch past 2 * keep: trimmed once, it kept 8, not 5
def test_a_wrist_batch_lands_in_the_track_as_its_samples_one_by_one_would(batches, keep):
    """WristTrack.add_many (the intake's batch append) against add per sample: in order, late,
    repeated and stepped-back stamps (rebases) alike, and the trimming of the kept history."""
    one, many = WristTrack(20 * MS, keep=keep), WristTrack(20 * MS, keep=keep)
    base = 1_000 * MS
    for b in batches:
        stamps = [base + x * MS for x in b]
        wrenches = [(float(x),) * 6 for x in b]
        for t, w in zip(stamps, wrenches, strict=True):
            one.add(t, w)
        many.add_many(stamps, wrenches)
        assert (many._stamps, many._w, many.out_of_order, many.rebased) == \
            (one._stamps, one._w, one.out_of_order, one.rebased)
        base += 10 * MS


@settings(max_examples=100, deadline=None)
@given(offsets=st.lists(st.integers(-60, 60), min_size=1, max_size=20), latency=st.integers(-5, 5))
def test_a_batch_of_pose_lookups_is_the_lookups_one_by_one(offsets, latency):
    """PoseTrack.at_many against acc_at per stamp and the interpolation written out, around and past
    the newest state and acceleration estimate (its shortcut), with a pose latency."""
    p = PoseTrack(50 * MS, 0.05, 0.005, latency_ns=latency * MS)
    for k in range(40):  # x moving with a changing velocity: acceleration estimates that differ
        v = 0.01 * math.sin(k / 5)
        p.add(1_000 * MS + 5 * MS * k, ("x", "y", "z", "roll", "tilt"), (0.0, 0.0, 0.0, 0.01 * k, -0.02 * k),
              (v, 0.0, 0.0, 0.1, -0.2))
    newest = 1_000 * MS + 5 * MS * 39
    stamps = [newest + o * MS for o in offsets]
    rolls, tilts, stale, moving, accs = p.at_many(stamps)
    for i, t in enumerate(stamps):
        assert accs[i] == p.acc_at(t + latency * MS)
        one = p.at(t)
        assert (rolls[i], tilts[i], stale[i], moving[i]) == (one.roll, one.tilt, one.stale, one.moving)
    assert any(a != ZERO3 for a in accs) or not p._acc_t


@given(n_dup=st.integers(1, 40), history=st.integers(2, 40))
def test_the_newest_stamp_again_is_dropped_without_losing_the_history(n_dup, history):
    """Five states with one stamp (a frozen robot clock, or a file's identical acquisition times)
    counted as a clock step: the history was dropped, and every earlier drill sample took the pose
    of the first state after it (roll 1.05 where it was 0.30) in the offline recompute."""
    period = 5_000_000
    poses, wrists = PoseTrack(50_000_000, 0.05, 0.005), WristTrack(20_000_000)
    t = 1_700_000_000_000_000_000
    for k in range(history):
        poses.add(t + k * period, ("roll", "tilt"), (0.01 * k, 0.0), ())
        wrists.add(t + k * period, (float(k),) * 6)
    last = t + (history - 1) * period
    for _ in range(n_dup):
        poses.add(last, ("roll", "tilt"), (1.05, 0.0), ())
        wrists.add(last, (99.0,) * 6)
    poses.add(last + period, ("roll", "tilt"), (0.01 * history, 0.0), ())
    mid = t + (history // 2) * period + period // 2
    assert poses.at(mid).roll == pytest.approx(0.01 * (history // 2) + 0.005)
    assert wrists.at(t + period) == (1.0,) * 6
    assert poses.rebased == 0 and poses.out_of_order == n_dup and wrists.at(last) == (float(history - 1),) * 6


BURR = 0.00125  # a 2.5 mm burr


def _on_the_burr(rng: np.random.Generator, n: int, d: float = D, radius: float = BURR) -> tuple[np.ndarray, np.ndarray]:
    """n contact points anywhere on a spherical burr centred at (0, 0, d - radius) and the forces
    there, each along the surface normal (pushed in or, for a test of the algebra, pulled out),
    0.05-3 N."""
    n_hat = rng.normal(size=(n, 3))
    n_hat /= np.linalg.norm(n_hat, axis=1, keepdims=True)
    points = np.array([0.0, 0.0, d - radius]) + radius * n_hat
    forces = -n_hat * rng.uniform(0.05, 3.0, (n, 1)) * rng.choice([-1.0, 1.0], (n, 1))
    return points, forces


def test_off_axis_contact_of_a_spherical_burr_gives_back_its_force_exactly(tool_only):
    """A force normal to the burr's surface passes through its centre: with rig.burr_radius_m the
    lever arm is to the centre and the tip force is exact for any contact point, per sample, in
    batches and from the Rows the live compensator builds its tip messages from (service.py
    `_batch_tips`: r[4] / rows.tip_offset_m, ...). With the lever arm to the tip (radius 0, as
    before) the same contacts are off by up to radius / lever arm of the lateral force."""
    from fsd_common.compensation.pipeline import compensate_rows, lever_arm

    burr = tool_only.replace(burr_radius_m=BURR)
    assert burr.tip_offset_m == D and burr.lever_arm_m == pytest.approx(D - BURR, abs=1e-15)
    assert lever_arm(burr) == burr.lever_arm_m and lever_arm(tool_only) == D  # without it: the tip, as before
    rng = np.random.default_rng(28)
    points, forces = _on_the_burr(rng, 60)
    poses = rng.uniform(-0.4, 0.4, (60, 2))
    drill = np.array([expected_tool(MASS, COM, BIAS, r, t) for r, t in poses])
    drill += np.column_stack([forces, np.cross(points, forces)])
    wrists = [None] * 60
    for i in range(60):
        res = compensate(tuple(drill[i]), float(poses[i, 0]), float(poses[i, 1]), None, burr)
        np.testing.assert_allclose(res.force, forces[i], atol=1e-9)
        old = compensate(tuple(drill[i]), float(poses[i, 0]), float(poses[i, 1]), None, tool_only)
        lateral = math.hypot(forces[i, 0], forces[i, 1])
        assert abs(math.dist(old.force, forces[i]) - lateral * BURR / D) < 1e-9 + 0.02 * lateral * BURR / D
    many = compensate_many(drill, poses[:, 0], poses[:, 1], wrists, burr)
    np.testing.assert_allclose([m.force for m in many], forces, atol=1e-9)
    rows = compensate_rows(drill, poses[:, 0], poses[:, 1], wrists, burr)
    d = rows.tip_offset_m
    assert d == burr.lever_arm_m
    np.testing.assert_allclose([(r[4] / d, -r[3] / d, r[2]) for r in rows.wrench], forces, atol=1e-9)


def test_the_burr_radius_is_checked_and_zero_leaves_the_artifact_as_it_was(tool_only):
    from fsd_common.calibration.artifact import load_artifact

    assert "burr_radius_m" not in tool_only.meta and tool_only.lever_arm_m == tool_only.tip_offset_m
    assert tool_only.info()["lever_arm_m"] == D and tool_only.info()["burr_radius_m"] == 0.0
    burr = tool_only.replace(burr_radius_m=BURR)
    assert load_artifact(burr.raw).lever_arm_m == burr.lever_arm_m  # it survives the file
    check_artifact(burr)
    for bad, why in ((-0.001, "burr_radius_m"), (0.5, "burr_radius_m"), (float(D), "burr_radius_m"),
                     (True, "wrong type")):
        with pytest.raises(CalibrationError, match=why):
            tool_only.replace(burr_radius_m=bad)


def test_the_rig_sections_burr_radius_rule_names_the_file_key_and_problem(tmp_path):
    """The checks the `rig:` section's spec takes (fsd_common/rig.py): finite, 0 <= r <= 10 mm, below
    the tip offset; a bad value is a ConfigError naming file, key and problem (exit 2)."""
    from fsd_common.config import RIG, Field, Section, validate
    from fsd_common.errors import ConfigError
    from fsd_common.rig import burr_radius_rule, check_burr_radius, rig_metadata

    spec = Section({**RIG.fields, "burr_radius_m": Field(float, default=0.0, check=check_burr_radius)},
                   rules=(burr_radius_rule,))
    good = validate(spec, {"tip_offset_m": 0.1211, "burr_radius_m": 0.00125}, "lab.yaml", "rig")
    assert rig_metadata(good)["burr_radius_m"] == "0.00125"
    for value, reason in ((-0.001, "must be in"), (2.5, "must be in"), (0.009, "below tip_offset_m")):
        tip = 0.005 if value == 0.009 else 0.12
        with pytest.raises(ConfigError) as exc:
            validate(spec, {"tip_offset_m": tip, "burr_radius_m": value}, "lab.yaml", "rig")
        assert exc.value.file == "lab.yaml" and exc.value.key == "rig.burr_radius_m" and reason in str(exc.value)
    assert check_burr_radius(float("nan")) and check_burr_radius(True) and check_burr_radius(0.0) is None
