"""The realistic profile's history- and position-dependent cable loads (docs/simulator.md): hysteresis of
the cable and the printed parts, stateful along time wherever the physics is evaluated, and a cable
pull that depends on where the robot is; both off (and the output unchanged) on the ideal profile."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from services.simulator.physics import RigModel, RigParams, hysteresis_relaxed
from services.simulator.scene import BLOCK, TICK_HZ, RigScene

REAL = RigParams.from_config(None, "realistic")
OFF = {"hysteresis": False, "cable_position": False}


def _roll_there_and_back(top: float = 0.3) -> tuple[np.ndarray, int, int]:
    """Roll 0 -> +top -> 0 -> -top -> 0 at tilt 0: the indices where roll is back at 0 coming down
    (from above) and coming up (from below)."""
    up = np.linspace(0.0, top, 200)
    down = np.linspace(top, -top, 401)
    back = np.linspace(-top, 0.0, 200)
    roll = np.concatenate([up, down[1:], back[1:]])
    return roll, up.size - 1 + 200, roll.size - 1  # the middle of `down`, the end


def test_same_pose_from_opposite_directions_differs_by_the_loop_width():
    roll, i_above, i_below = _roll_there_and_back()
    tilt = np.zeros_like(roll)
    assert roll[i_above] == pytest.approx(0.0, abs=1e-12) and roll[i_below] == pytest.approx(0.0, abs=1e-12)
    m = RigModel(REAL)
    h, _ = m.hysteresis(roll, tilt)
    assert h[i_above, 0] == pytest.approx(-1.0) and h[i_below, 0] == pytest.approx(1.0)  # saturated both ways
    drill = m.true_tool_weight("drill", roll, tilt, hysteresis=h)
    wrist = m.true_tool_weight("wrist", roll, tilt, hysteresis=h)
    df = drill[i_below] - drill[i_above]
    assert np.linalg.norm(df[:3]) == pytest.approx(REAL.hysteresis_force, rel=1e-6)  # the configured width
    lever = np.linalg.norm(REAL.cable_exit)
    assert 0.2 * lever * REAL.hysteresis_force < np.linalg.norm(df[3:]) <= lever * REAL.hysteresis_force + 1e-12
    # the wrist carries the cable's share of the drill-side loop (not the printed parts' internal one)
    # plus the holder cable's loop
    dw = np.linalg.norm((wrist[i_below] - wrist[i_above])[:3])
    lo = abs(REAL.hysteresis_holder - (1 - REAL.hysteresis_internal) * REAL.hysteresis_force)
    assert lo - 1e-9 <= dw <= REAL.hysteresis_holder + (1 - REAL.hysteresis_internal) * REAL.hysteresis_force + 1e-9
    # with the flag off (the ideal profile) the same trajectory reads the same both ways
    for params in (RigParams.from_config(None), dataclasses.replace(REAL, hysteresis=False)):
        ideal = RigModel(params)
        w = ideal.true_tool_weight("drill", roll, tilt, hysteresis=h)
        assert np.abs(w[i_below] - w[i_above]).max() < 1e-12


def test_hysteresis_holds_at_rest_and_a_small_reversal_only_partly_turns_the_loop():
    # a load that follows the velocity's sign would drop back at a dwell; the operator keeps it, and a
    # reversal shorter than the span moves it only part of the way
    m = RigModel(REAL)
    span = REAL.hysteresis_span
    roll = np.concatenate([np.linspace(0.0, 0.3, 100), np.full(50, 0.3), np.linspace(0.3, 0.3 - span / 4, 20),
                           np.full(50, 0.3 - span / 4)])
    h, _ = m.hysteresis(roll, np.zeros_like(roll))
    assert np.allclose(h[100:150, 0], 1.0)
    assert -0.9 < h[-1, 0] < 0.9 and h[-1, 0] < h[149, 0] - 0.1
    assert np.allclose(h[-50:, 0], h[-1, 0])
    assert np.allclose(h[:, 1], 0.0)  # tilt did not move


def test_state_carries_across_chunks():
    rng = np.random.default_rng(7)
    x = np.cumsum(rng.normal(0.0, 0.01, (3000, 2)), axis=0)
    m = RigModel(REAL)
    whole, last = m.hysteresis(x[:, 0], x[:, 1])
    state = None
    parts = []
    for chunk in np.array_split(np.arange(3000), [1, 17, 900, 901, 2048]):
        h, state = m.hysteresis(x[chunk, 0], x[chunk, 1], state if state is not None else
                                hysteresis_relaxed(x[0, 0], x[0, 1]))
        parts.append(h)
    np.testing.assert_array_equal(np.concatenate(parts), whole)
    np.testing.assert_array_equal(state, last)
    # a restart from the relaxed state (state dropped at a chunk boundary) would not be the same
    restarted, _ = m.hysteresis(x[900:, 0], x[900:, 1])
    assert np.abs(restarted - whole[900:]).max() > 0.1


def _scene(params: RigParams, scenario: str = "tool-weight-sweep") -> RigScene:
    return RigScene(RigModel(params, seed=2), clock=lambda: 0, epoch_ns=0, scenario=scenario)


def _ticks(t0_s: float, t1_s: float) -> np.ndarray:
    k = np.arange(int(t0_s * TICK_HZ), int(t1_s * TICK_HZ), dtype=np.int64)
    return (k // TICK_HZ) * 1_000_000_000 + (k % TICK_HZ) * 1_000_000_000 // TICK_HZ


def test_scene_blocks_give_the_same_loads_in_any_order_and_after_the_cache_forgot_them():
    """The live service evaluates the physics in cached blocks (RigScene._row), the robot's late pose
    asks for earlier blocks, a scenario start clears the cache: the hysteresis state must not depend
    on which block was evaluated first."""
    times = [int(b * BLOCK * 1e9 / TICK_HZ) + 1_000_000 for b in range(0, 60, 3)]
    forward = _scene(REAL)
    a = [forward._row(t)[0].drill.copy() for t in times]
    backward = _scene(REAL)
    b = [backward._row(t)[0].drill.copy() for t in reversed(times)][::-1]
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    forward._cache.clear()
    forward._hyst_cache.clear()
    np.testing.assert_array_equal(forward._row(times[5])[0].drill, a[5])
    # and the loads are the hysteresis of the whole trajectory run in one piece from the epoch
    t = _ticks(0.0, 9.0)
    s = _scene(REAL).sample(t)
    m = RigModel(REAL)
    h, _ = m.hysteresis(s.pose[:, 3], s.pose[:, 4])
    expect = m.true_tool_weight("drill", s.pose[:, 3], s.pose[:, 4], pos=s.pose[:, :3], hysteresis=h)
    np.testing.assert_allclose(s.tool_weight, expect, rtol=0, atol=1e-12)
    off = _scene(dataclasses.replace(REAL, hysteresis=False)).sample(t)
    assert np.abs(s.tool_weight - off.tool_weight)[:, :3].max() > 0.4 * REAL.hysteresis_force


def test_ideal_profile_is_the_model_with_the_flags_off():
    ideal = RigParams.from_config(None)
    assert not ideal.hysteresis and not ideal.cable_position
    assert REAL.hysteresis and REAL.cable_position
    # with the flags off the magnitudes do nothing: the ideal output is the rig without these effects
    wild = dataclasses.replace(ideal, hysteresis_force=1.0, hysteresis_holder=1.0, cable_position_gain=50.0,
                               cable_anchor=(1.0, 1.0, 1.0))
    for scenario in ("tool-weight-sweep", "egg-point"):
        t = np.arange(0, 6_000_000_000, 2_000_000)
        a, b = _scene(ideal, scenario).sample(t), _scene(wild, scenario).sample(t)
        for name in ("drill", "wrist", "phantom", "tool_weight", "pose"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        m = RigModel(ideal)
        np.testing.assert_array_equal(a.tool_weight, m.true_tool_weight("drill", a.pose[:, 3], a.pose[:, 4]))
    # and the realistic profile with both flags off is the realistic rig without them
    t = np.arange(0, 6_000_000_000, 2_000_000)
    with_off = _scene(RigParams.from_config(OFF, "realistic"), "egg-point").sample(t)
    on = _scene(REAL, "egg-point").sample(t)
    assert np.abs(on.tool_weight - with_off.tool_weight).max() > 1e-3


def test_cable_pull_varies_with_position_at_fixed_orientation():
    m = RigModel(REAL)
    n = 41
    roll, tilt = np.full(n, 0.1), np.full(n, -0.05)
    anchor = np.asarray(REAL.cable_anchor)
    away = -anchor / np.linalg.norm(anchor)
    pos = np.linspace(-0.08, 0.08, n)[:, None] * away  # through home, along the line to the anchor
    w = m.true_tool_weight("drill", roll, tilt, pos=pos)
    base = m.true_tool_weight("drill", roll, tilt)
    d = np.linalg.norm((w - base)[:, :3], axis=1)
    # zero near home, growing with the distance gained or lost: gain x distance (the holder is at home)
    assert d.min() < 0.1 * d.max()
    assert d.max() == pytest.approx(REAL.cable_position_gain * 0.08, rel=0.15)
    assert 0.005 < d.max() < 0.03  # a few to ~20 mN over the workspace
    signed = (w - base)[:, :3] @ (m.drill_to_world(roll, tilt)[0].T @ -away)  # pull towards the anchor
    assert np.all(np.diff(signed) > 0)  # farther from the anchor (larger index) pulls more towards it
    # the wrist sees it too (drill side carried plus the holder's share)
    ww = m.true_tool_weight("wrist", roll, tilt, pos=pos) - m.true_tool_weight("wrist", roll, tilt)
    assert np.linalg.norm(ww[-1, :3]) > np.linalg.norm((w - base)[-1, :3])
    # off on the ideal profile: position does nothing
    ideal = RigModel(RigParams.from_config(None))
    np.testing.assert_array_equal(ideal.true_tool_weight("drill", roll, tilt, pos=pos),
                                  ideal.true_tool_weight("drill", roll, tilt))
    # through the scene: the robot position it produces moves the tool weight in a guided scenario
    t = np.arange(0, 12_000_000_000, 5_000_000)
    s = _scene(dataclasses.replace(REAL, hysteresis=False), "phantom").sample(t)
    no_pos = RigModel(REAL).true_tool_weight("drill", s.pose[:, 3], s.pose[:, 4])
    effect = np.linalg.norm((s.tool_weight - no_pos)[:, :3], axis=1)
    assert np.ptp(s.pose[:, :3], axis=0).max() > 0.03 and 0.003 < effect.max() < 0.03


def test_recorded_trial_carries_the_hysteresis_of_the_whole_trajectory(make_session):
    """`fsd sim record` drives the scene box by box (cached blocks, out-of-step sensors, the late
    robot pose); its truth must be the scene evaluated in one piece at the same ticks."""
    from services.simulator import build_model
    from services.simulator.record import simulate
    from services.simulator.scene import _tick_of, _tick_time

    cfg = make_session("simulator:\n  seed: 3\n  profile: realistic\n", sensors=("drill", "wrist", "phantom"),
                       robot=True, rates={"wrist": 200})
    start = 1_800_000_000_000_000_000
    msgs, info = simulate(cfg, "egg-point", options={"points": 2}, start_ns=start)
    truths = [m for _, topic, m in msgs if topic == "/sim/truth"]
    assert len(truths) > 300
    stamps = np.array([x.stamp for x in truths], dtype=np.int64)
    tw = np.array([x.tool_weight for x in truths])
    model = build_model(cfg)
    assert model.params.hysteresis and model.params.cable_position
    scene = RigScene(model, clock=lambda: start, scenario="idle", epoch_ns=start)
    scene.start("egg-point", {"points": 2}, t_ns=info["requested_ns"])
    s = scene.sample(_tick_time(_tick_of(stamps)))
    np.testing.assert_allclose(tw, s.tool_weight, rtol=0, atol=1e-12)
    plain = model.true_tool_weight("drill", s.pose[:, 3], s.pose[:, 4], pos=s.pose[:, :3])
    assert np.abs(tw - plain)[:, :3].max() > 0.3 * model.params.hysteresis_force  # the loop is there
