"""Rig physics against closed forms (no sockets): gravity, tip moment, wrist sum, phantom reaction,
leakage map, cable effects vs calibration fits, seeds, and the scenarios' force ranges."""

from __future__ import annotations

import dataclasses
import math
from math import comb

import numpy as np
import pytest

from fsd_common.kinematics import G, gravity_in_frame, rotation
from services.simulator.physics import RigModel, RigParams, SensorSpec, rotation_batch, rpy_matrix
from services.simulator.scenarios import SCENARIOS, build_plan
from services.simulator.scene import RigScene

RNG = np.random.default_rng(0)
POSES = [(float(r), float(t)) for r, t in RNG.uniform(-0.6, 0.6, (12, 2))]


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


@pytest.fixture
def rigid() -> RigModel:
    return RigModel(RigParams(cable=False), seed=1)


@pytest.mark.parametrize("roll,tilt", POSES)
def test_gravity_wrench_matches_the_papers_physics_model(rigid: RigModel, roll: float, tilt: float) -> None:
    p = rigid.params
    R_mount = rpy_matrix(p.drill_mount_rpy_deg)
    g = gravity_in_frame(roll, tilt, R_mount)  # kinematics' closed form: R_mountᵀ R(roll, tilt)ᵀ g_world
    F = p.drill_mass * g
    tau = _skew(np.array(p.drill_com)) @ F  # paper eq. 2: skew(C) R m g
    w = rigid.true_tool_weight("drill", roll, tilt)[0]
    np.testing.assert_allclose(w[:3], F, atol=1e-12)
    np.testing.assert_allclose(w[3:], tau, atol=1e-12)
    assert np.linalg.norm(w[:3]) == pytest.approx(p.drill_mass * G)


def test_gravity_at_home_and_upside_down_flip_sign(rigid: RigModel) -> None:
    w0 = rigid.true_tool_weight("drill", 0.0, 0.0)[0]
    w1 = rigid.true_tool_weight("drill", np.pi, 0.0)[0]
    # rolled by pi about x: the world z axis reverses in the end-effector frame, so does gravity's load
    R = rotation(np.pi, 0.0)
    assert R[2, 2] == pytest.approx(-1.0)
    np.testing.assert_allclose(w1[:3] @ rigid.R_drill.T @ np.array([0, 0, 1.0]),
                               -(w0[:3] @ rigid.R_drill.T @ np.array([0, 0, 1.0])), atol=1e-12)


@pytest.mark.parametrize("offset", [0.10, 0.125, 0.15])
def test_tip_moment_is_r_cross_f(offset: float) -> None:
    m = RigModel(RigParams(tip_offset=offset))
    f = RNG.normal(size=(20, 3))
    w = m.tip_wrench(f)
    r = np.array([0.0, 0.0, offset])
    np.testing.assert_allclose(w[:, :3], f)
    np.testing.assert_allclose(w[:, 3:], np.cross(r, f), atol=1e-15)
    # the paper's tip formula (|tau_x| = d |f_y|, |tau_y| = d |f_x|) and the inverse
    np.testing.assert_allclose(w[:, 3], -offset * f[:, 1])
    np.testing.assert_allclose(w[:, 4], offset * f[:, 0])
    np.testing.assert_allclose(m.tip_force_from_wrench(w), f, atol=1e-12)


def _random_inputs(m: RigModel, n: int = 16) -> tuple[np.ndarray, ...]:
    roll, tilt = RNG.uniform(-0.6, 0.6, (2, n))
    hand = np.column_stack([RNG.normal(scale=4.0, size=(n, 3)), RNG.normal(scale=0.2, size=(n, 3))])
    f_tip = RNG.normal(scale=1.0, size=(n, 3))
    tip = m.specimen_to_world(np.tile([0.0, 0.0, 0.07], (n, 1)) + RNG.normal(scale=0.005, size=(n, 3)))
    return roll, tilt, hand, f_tip, tip


def test_wrist_is_hand_plus_drill_side_load_plus_sleeve() -> None:
    m = RigModel(RigParams(cable=False, wrist_mount_rpy_deg=(0.0, 0.0, 90.0)))
    p = m.params
    roll, tilt, hand, f_tip, tip = _random_inputs(m)
    L = m.loads(roll, tilt, hand, f_tip, tip, np.ones(roll.size, bool))
    Rw = rpy_matrix(p.wrist_mount_rpy_deg)
    Rd = rpy_matrix(p.drill_mount_rpy_deg)
    pd = np.array(p.drill_position)
    for i in range(roll.size):
        g_e = rotation(roll[i], tilt[i]).T @ np.array([0.0, 0.0, -G])
        # drill side, about the drill sensor origin in D axes: tool weight + tip load (not the leakage)
        side = L.tool_weight[i] + L.tip_wrench[i]
        F_e = Rd @ side[:3]
        tau_e = Rd @ side[3:] + np.cross(pd, F_e)
        sleeve_F = p.sleeve_mass * g_e
        sleeve_tau = np.cross(np.array(p.sleeve_com), sleeve_F)
        expect = hand[i] + np.concatenate([Rw.T @ (F_e + sleeve_F), Rw.T @ (tau_e + sleeve_tau)])
        np.testing.assert_allclose(L.wrist[i], expect, atol=1e-12)
    # and the drill sensor carries tool weight + leakage + tip wrench
    np.testing.assert_allclose(L.drill, L.tool_weight + L.leakage + L.tip_wrench, atol=1e-12)
    np.testing.assert_allclose(L.tip_wrench, m.tip_wrench(np.einsum("nji,nj->ni", m.drill_to_world(roll, tilt), f_tip)))


def test_phantom_sees_the_reaction_in_its_own_frame() -> None:
    m = RigModel(RigParams(phantom_mount_rpy_deg=(3.0, -4.0, 40.0), phantom_position=(0.01, -0.02, -0.3)))
    roll, tilt, hand, f_tip, tip = _random_inputs(m)
    L = m.loads(roll, tilt, hand, f_tip, tip, np.ones(roll.size, bool))
    Rp = rpy_matrix((3.0, -4.0, 40.0))
    weight = m.true_tool_weight("phantom", roll, tilt)
    np.testing.assert_allclose(weight[:, :3] @ Rp.T, np.tile([0, 0, -G * m.params.specimen_mass], (roll.size, 1)),
                               atol=1e-12)
    react = L.phantom - weight
    np.testing.assert_allclose(react[:, :3] @ Rp.T, -f_tip, atol=1e-12)  # in world axes: -f
    r = (tip - np.array([0.01, -0.02, -0.3])) @ Rp
    np.testing.assert_allclose(react[:, 3:], np.cross(r, react[:, :3]), atol=1e-12)
    # the drill sensor sees the same force (its own axes): equal magnitude, opposite direction in the world
    f_d_world = np.einsum("nij,nj->ni", m.drill_to_world(roll, tilt), L.tip_wrench[:, :3])
    np.testing.assert_allclose(f_d_world, -(react[:, :3] @ Rp.T), atol=1e-12)


def test_leakage_follows_the_configured_map() -> None:
    K = RNG.normal(scale=0.03, size=(6, 6))
    q = (0.01, 0.0, 0.02, 0.0, 0.5, 0.0)
    m = RigModel(RigParams(leak_linear=tuple(map(tuple, K)), leak_quadratic=q))
    p = m.params
    Rd = rpy_matrix(p.drill_mount_rpy_deg)
    pd = np.array(p.drill_position)
    h = np.column_stack([RNG.normal(scale=4.0, size=(30, 3)), RNG.normal(scale=0.2, size=(30, 3))])
    # the hand wrench moved to the drill sensor (W = E here): F_D = Rdᵀ F, tau_D = Rdᵀ (tau - pd × F)
    h_d = np.column_stack([h[:, :3] @ Rd, (h[:, 3:] - np.cross(pd, h[:, :3])) @ Rd])
    expect = h_d @ K.T + np.array(q) * h_d * np.abs(h_d)
    np.testing.assert_allclose(m.leakage(h), expect, atol=1e-12)
    lin = RigModel(RigParams(leak_linear=tuple(map(tuple, K)), leak_quadratic=(0.0,) * 6))
    np.testing.assert_allclose(lin.leakage(h), h @ lin.leakage_matrix().T, atol=1e-12)
    # freehand (drill off the robot): no leakage, no tool weight on the drill sensor
    roll, tilt = np.zeros(30), np.zeros(30)
    L = m.loads(roll, tilt, h, np.zeros((30, 3)), np.zeros((30, 3)), np.zeros(30, bool))
    np.testing.assert_allclose(L.drill, 0.0)


def _bern(x: np.ndarray, n: int) -> np.ndarray:
    return np.stack([comb(n, j) * x**j * (1 - x) ** (n - j) for j in range(n + 1)], -1)


def _fit_residuals(params: RigParams) -> tuple[float, float, float, float]:
    m = RigModel(params, seed=5)
    scene = RigScene(m, clock=lambda: 0, epoch_ns=0, scenario="tool-weight-sweep")
    t = np.arange(int(1e9), int(scene.current(0).plan.duration * 1e9), 10_000_000)
    s = scene.sample(t)
    y = m.measure("drill", s.drill - m.bias("drill", t / 1e9), t / 1e9)
    roll, tilt = s.pose[:, 3], s.pose[:, 4]
    g_e = np.stack([rotation(r, k).T @ np.array([0, 0, -G]) for r, k in zip(roll, tilt, strict=True)])
    X = np.column_stack([g_e, np.ones(t.size)])  # rigid body with any mass, CoM, mount and bias
    rp = y - X @ np.linalg.lstsq(X, y, rcond=None)[0]
    (r0, r1), (t0, t1) = params.roll_range, params.tilt_range
    A, B = _bern((roll - r0) / (r1 - r0), 4), _bern((tilt - t0) / (t1 - t0), 4)
    Xb = np.einsum("ni,nj->nij", A, B).reshape(t.size, -1)
    rb = y - Xb @ np.linalg.lstsq(Xb, y, rcond=None)[0]
    rms = lambda r: float(np.sqrt((r**2).mean()))  # noqa: E731
    return rms(rp[:, :3]), rms(rb[:, :3]), rms(rp[:, 3:]), rms(rb[:, 3:])


def test_cables_make_the_rigid_fit_several_times_worse_than_bernstein() -> None:
    pf, bf, pt, bt = _fit_residuals(RigParams())
    assert pf > 3 * bf and pt > 3 * bt, (pf, bf, pt, bt)
    assert bf < 0.01 and bt < 0.2e-3  # the paper's Bernstein residual: ~0.01 N, ~0.2 N·mm
    pf, bf, pt, bt = _fit_residuals(RigParams(cable=False))
    assert pf < 1.2 * bf and pt < 1.2 * bt  # a rigid body: both fits reach the noise


def test_transducer_quantises_and_saturates() -> None:
    spec = RigParams().drill
    assert (spec.range_force, spec.range_torque, spec.resolution_force, spec.resolution_torque) == (
        18.0, 0.25, 0.004, 0.05e-3)  # Nano43, from the paper
    w = np.array([[0.0101, -0.0059, 20.0, 0.30, 1.01e-4, -0.0]])
    out, sat = SensorSpec(**{**dataclasses.asdict(spec), "noise_force": 0.0, "noise_torque": 0.0}).transduce(w)
    np.testing.assert_allclose(out[0], [0.012, -0.004, 18.0, 0.25, 1.0e-4, 0.0], atol=1e-12)
    assert sat[0]


def test_drift_is_off_by_default_and_slow_when_on() -> None:
    m = RigModel()
    np.testing.assert_allclose(m.bias("drill", np.array([0.0, 3600.0])), np.tile(m.params.drill.bias, (2, 1)))
    d = RigModel(RigParams(thermal_drift=True)).bias("drill", np.array([0.0, 1.0, 3600.0]))
    assert np.abs(d[1] - d[0]).max() < 1e-3 < np.abs(d[2] - d[0]).max()


def test_a_seed_reproduces_the_scene_and_another_differs() -> None:
    t = np.arange(0, 10_000_000_000, 7_000_000)
    a = RigScene(RigModel(seed=7), clock=lambda: 0, epoch_ns=0, scenario="egg-point").sample(t)
    b = RigScene(RigModel(seed=7), clock=lambda: 0, epoch_ns=0, scenario="egg-point").sample(t)
    c = RigScene(RigModel(seed=8), clock=lambda: 0, epoch_ns=0, scenario="egg-point").sample(t)
    np.testing.assert_array_equal(a.drill, b.drill)
    np.testing.assert_array_equal(a.phantom, b.phantom)
    assert not np.array_equal(a.drill, c.drill)
    m = RigModel(seed=7)
    np.testing.assert_array_equal(m.measure("drill", a.drill, t / 1e9), RigModel(seed=7).measure("drill", a.drill, t / 1e9))


def test_physics_config_overrides_and_refuses_unknown_keys() -> None:
    p = RigParams.from_config({"drill_mass": 0.25, "cable": False, "tip_offset": 0.14, "drill": {"noise_force": 0.0},
                               "drill_com": [0.0, 0.0, 0.05]})
    assert (p.drill_mass, p.cable, p.tip_offset, p.drill.noise_force, p.drill_com) == (0.25, False, 0.14, 0.0,
                                                                                        (0.0, 0.0, 0.05))
    with pytest.raises(ValueError, match="unknown physics parameter"):
        RigParams.from_config({"drill_mas": 0.3})


def _run(name: str, **opts: object) -> tuple[RigModel, object, np.ndarray]:
    m = RigModel(seed=3)
    plan = build_plan(name, m, options=opts)
    t = np.arange(0.0, plan.duration, 0.01)
    return m, plan, t


def test_scenarios_have_short_default_durations() -> None:
    m = RigModel(seed=3)
    durations = {s: build_plan(s, m).duration for s in SCENARIOS}
    assert 20 <= durations["tool-weight-sweep"] <= 32
    # hand-force visits 3 orientations per trial (the drilling poses must be in its domain): ~53 s
    assert all(10 <= d <= (56 if s == "hand-force" else 46) for s, d in durations.items()), durations
    assert sum(durations.values()) < 240
    # speed 2 halves dwell and drilling, not the approach, which keeps a surgeon's pace
    fast = build_plan("egg-point", m, options={"speed": 2}).duration
    assert durations["egg-point"] / 2 <= fast < durations["egg-point"] / 2 + 1.0


@pytest.mark.parametrize("speed", [1, 2])
def test_approaches_stay_inside_what_the_hand_force_trials_cover(speed) -> None:
    """Without contact the surgeon's hand wrench stays within the hand-force scenario's range (twists
    included), so the calibrated model, not its fallback, removes the leakage on the way in: a 4 N·m
    swing at speed 2 read as 1.6 N of tip force."""
    m = RigModel(seed=3)

    def reach(name: str, **options: float) -> tuple[float, float]:
        plan = build_plan(name, m, options=options)
        x = plan.inputs(np.arange(0.0, plan.duration, 0.005))
        h = x.hand_w[~x.contact]
        return float(np.linalg.norm(h[:, :3], axis=1).max()), float(np.linalg.norm(h[:, 3:], axis=1).max())

    f_cal, t_cal = reach("hand-force")
    for name in ("egg-point", "egg-path", "phantom"):
        f, t = reach(name, speed=speed)
        assert t <= t_cal and f <= 1.25 * f_cal, (name, f, t, f_cal, t_cal)


def test_tool_weight_sweep_covers_the_range_without_hand_or_contact() -> None:
    m, plan, t = _run("tool-weight-sweep")
    x = plan.inputs(t)
    assert np.ptp(x.pose[:, 3]) == pytest.approx(np.ptp(m.params.roll_range), abs=1e-6)
    assert np.ptp(x.pose[:, 4]) == pytest.approx(np.ptp(m.params.tilt_range), abs=1e-6)
    assert not x.contact.any() and not x.hand_w.any() and x.enabled.all()


def test_hand_force_pushes_with_actuators_disabled() -> None:
    m, plan, t = _run("hand-force", trials=2, pushes=4)
    x = plan.inputs(t)
    assert not x.contact.any()
    assert (~x.enabled).mean() > 0.5  # moves between its 3 orientations per trial take the rest
    assert np.all(x.vel[~x.enabled] == 0)
    assert np.linalg.norm(x.hand_w[:, :3], axis=1).max() > 1.5
    assert len({int(s) for s in x.step}) == 8
    # the pushes come in mirrored pairs: each second one is the one before it reversed, so every
    # axis of the hand wrench is trained with both signs (docs/calibration.md, what range to cover)
    for a, b in zip(plan.pushes[0::2], plan.pushes[1::2], strict=True):
        np.testing.assert_allclose(b.force, -a.force)
        np.testing.assert_allclose(b.torque, -a.torque)
    # the pushes happen at orientations spread over the range (a Latin hypercube per trial), so the
    # drilling poses are inside the hand-force model's domain: each trial's 3 poses fall in
    # different thirds of the roll range and of the tilt range
    held = np.round(x.pose[~x.enabled][:, 3:], 6)
    poses = np.unique(held, axis=0)
    assert len(poses) == 6
    lo, hi = np.array([m.params.roll_range[0], m.params.tilt_range[0]]) * 0.9, np.array([m.params.roll_range[1], m.params.tilt_range[1]]) * 0.9
    order = [tuple(p) for p in held[np.sort(np.unique(held, axis=0, return_index=True)[1])]]
    for trial in (order[:3], order[3:]):
        thirds = np.floor((np.asarray(trial) - lo) / (hi - lo) * 3).astype(int)
        assert sorted(thirds[:, 0]) == [0, 1, 2] and sorted(thirds[:, 1]) == [0, 1, 2], trial


def test_egg_point_nine_contacts_of_tens_to_hundreds_of_millinewtons() -> None:
    m, plan, t = _run("egg-point")
    x = plan.inputs(t)
    mag = np.linalg.norm(x.f_tip_world, axis=1)
    edges = np.flatnonzero(np.diff(x.contact.astype(int)) == 1)
    assert len(edges) == 9
    peaks = [mag[a:a + 200].max() for a in edges]
    assert min(peaks) > 0.03 and max(peaks) < 0.6
    # the tip stays on the egg while in contact, and the robot puts it there
    np.testing.assert_allclose(m.tip_world(x.pose[:, :3], x.pose[:, 3], x.pose[:, 4]), x.tip_world, atol=1e-9)


def test_egg_path_is_one_sustained_contact() -> None:
    m, plan, t = _run("egg-path")
    x = plan.inputs(t)
    assert np.count_nonzero(np.diff(x.contact.astype(int)) == 1) == 1
    assert x.contact.mean() > 0.7
    xy = x.tip_world[x.contact][:, :2]
    assert np.ptp(xy[:, 0]) > 0.01 and np.ptp(xy[:, 1]) > 0.01  # a circle of ~7 mm radius


def test_phantom_drilling_top_100_mean_near_two_newtons() -> None:
    m = RigModel(seed=3)
    scene = RigScene(m, clock=lambda: 0, epoch_ns=0, scenario="phantom")
    t = np.arange(0, int(scene.current(0).plan.duration * 1e9), 10_000_000)  # phantom sensor at 100 Hz
    s = scene.sample(t)
    f = np.linalg.norm((s.phantom - m.bias("phantom", t / 1e9) - m.true_tool_weight("phantom", 0, 0))[:, :3], axis=1)
    top = np.sort(f)[-100:].mean()
    assert 1.6 < top < 2.6, top
    assert f.max() < 3.2 and f[s.contact].mean() > 0.8


def test_freehand_only_the_phantom_sees_drilling() -> None:
    m = RigModel(seed=3)
    scene = RigScene(m, clock=lambda: 0, epoch_ns=0, scenario="freehand")
    t = np.arange(0, int(scene.current(0).plan.duration * 1e9), 10_000_000)
    s = scene.sample(t)
    assert s.contact.mean() > 0.3
    np.testing.assert_allclose(s.drill - m.bias("drill", t / 1e9), 0.0, atol=1e-12)
    ph = s.phantom - m.bias("phantom", t / 1e9) - m.true_tool_weight("phantom", 0, 0)
    assert np.linalg.norm(ph[:, :3], axis=1).max() > 0.05
    assert np.ptp(s.pose, axis=0).max() == 0.0  # the robot stands still


def test_truth_matches_the_loads() -> None:
    m = RigModel(seed=4)
    scene = RigScene(m, clock=lambda: 0, epoch_ns=0, scenario="egg-point")
    t = np.arange(0, 20_000_000_000, 10_000_000)
    s = scene.sample(t)
    np.testing.assert_allclose(s.drill - m.bias("drill", t / 1e9),
                               s.tool_weight + s.leakage + m.tip_wrench(s.tip_force), atol=1e-12)
    np.testing.assert_allclose(s.tool_weight, m.true_tool_weight("drill", s.pose[:, 3], s.pose[:, 4]), atol=1e-12)
    np.testing.assert_allclose(s.leakage, m.leakage(s.hand), atol=1e-12)
    tr = scene.truth(5, 6, int(t[700]))
    assert tr.contact == bool(s.contact[700]) and tr.scenario == "egg-point"
    np.testing.assert_allclose(tr.tip_force, s.tip_force[700])


def test_cached_rows_match_direct_sampling_at_todays_epoch() -> None:
    t0 = 1_797_000_000_123_456_789  # ticks * 1e9 overflows int64 here: the cache must not
    clock = [t0]
    scene = RigScene(RigModel(seed=2), clock=lambda: clock[0], scenario="idle")
    run = scene.start("egg-point", {"points": 1}, t_ns=t0 + 100_000_000)
    ts = [run.start_ns + 1_000_000 + k * 9_999_991 for k in range(300)]
    direct = scene.sample(np.array([t * 7000 // 1_000_000_000 * 1_000_000_000 // 7000 for t in ts]))
    for i, t in enumerate(ts[::37]):
        np.testing.assert_allclose(scene.wrench("drill", t), direct.drill[i * 37], atol=1e-9)
        assert scene.truth(1, 1, t).scenario == "egg-point"
    assert scene.current(run.start_ns).run == run.run


@pytest.mark.parametrize("at_s", [0.7, 2.2, 4.1])
def test_a_scenario_started_while_the_robot_moves_starts_from_rest_without_a_jolt(at_s: float) -> None:
    """Idle keeps the robot moving; a scenario requested mid-move must not stop it in one tick
    (a velocity step reads as a jolt of newtons to any acceleration estimate): the robot is braked
    to rest first, with pose, velocity and acceleration continuous, and the scenario starts then."""
    t0 = 1_800_000_000_000_000_000
    scene = RigScene(RigModel(seed=4), clock=lambda: t0, scenario="idle", epoch_ns=t0)
    t = t0 + int(at_s * 1e9)
    before = scene.sample(np.array([t - 1_000_000, t]))
    assert np.abs(before.vel[1]).max() > 1e-3  # idle is moving there
    run = scene.start("egg-point", {"points": 1}, t_ns=t)
    assert t < run.start_ns <= t + 0.5e9
    ts = np.arange(t - 50_000_000, run.start_ns + 50_000_000, 1_000_000)  # 1 ms steps across both switches
    s = scene.sample(ts)
    np.testing.assert_allclose(s.pose[ts < t][-1], before.pose[0], atol=1e-9)  # the past is unchanged
    dv = np.abs(np.diff(s.vel, axis=0)).max(axis=0)
    assert dv.max() < 0.02 * np.abs(before.vel[1]).max() + 1e-4, dv  # no step: velocity continuous at 1 ms
    assert np.abs(s.vel[np.searchsorted(ts, run.start_ns)]).max() < 1e-6  # at rest when the scenario starts
    acc = np.diff(s.vel, axis=0) / 1e-3
    assert np.abs(acc).max() < 20.0  # m/s², rad/s²: a brake, not a collision
    assert scene.current(run.start_ns).name == "egg-point" and scene.current(t).name == "idle"


def test_inertia_is_off_by_default_and_minus_m_a_when_on() -> None:
    roll, tilt = np.array([0.2, -0.3]), np.array([0.1, 0.4])
    acc = np.array([[0.5, -0.2, 1.0], [0.0, 0.3, -0.7]])
    zero = np.zeros((2, 3))
    args = (roll, tilt, np.zeros((2, 6)), zero, zero, np.ones(2, bool))
    off = RigModel().loads(*args, acc_world=acc)
    assert off.inertia is None
    m = RigModel(RigParams(inertia=True))
    on = m.loads(*args, acc_world=acc)
    f = -m.params.drill_mass * np.einsum("nji,nj->ni", m.drill_to_world(roll, tilt), acc)
    np.testing.assert_allclose(on.drill - off.drill, np.column_stack([f, np.cross(m.params.drill_com, f)]), atol=1e-12)
    # the wrist feels -(m_drill + m_sleeve)·a in total
    f_w = (on.wrist - off.wrist)[:, :3]
    np.testing.assert_allclose(np.einsum("nij,nj->ni", rotation_batch(roll, tilt), f_w),
                               -(m.params.drill_mass + m.params.sleeve_mass) * acc, atol=1e-12)


@pytest.mark.parametrize("name", SCENARIOS)
def test_plans_are_pure_functions_of_time(name: str) -> None:
    m = RigModel(seed=6)
    plan = build_plan(name, m)
    t = np.linspace(0.0, plan.duration, 700)
    perm = np.random.default_rng(1).permutation(t.size)
    a, b = plan.inputs(t), plan.inputs(t[perm])
    for field in ("pose", "hand_w", "f_tip_world", "contact", "step", "enabled"):
        np.testing.assert_allclose(getattr(b, field), getattr(a, field)[perm], atol=1e-12, err_msg=field)


def test_hand_force_large_twists_turn_about_each_axis_in_turn() -> None:
    """The large twists (0.5 N·m and up) turn about x, y, z in turn, so every axis of the sleeve's
    torque is trained to the range an approach applies (random axes had left one short)."""
    _, plan, _ = _run("hand-force", trials=2, pushes=8)
    large = [p for p in plan.pushes if np.linalg.norm(p.torque) >= 0.5]
    axes = [int(np.argmax(np.abs(p.torque))) for p in large[0::2]]  # one per mirrored pair
    assert len(axes) == 4 and axes == [0, 1, 2, 0], axes


def test_every_scenario_takes_the_options_the_session_file_spells_and_refuses_others() -> None:
    """simulator.scenarios in a session file is checked at load against services/simulator/config.py;
    build_plan refuses what that spec does not name (a typo in `fsd sim record --set` was ignored)."""
    from fsd_common.config import Section
    from services.simulator.config import SCENARIO_OPTIONS

    assert set(SCENARIO_OPTIONS.fields) == set(SCENARIOS)
    m = RigModel(seed=3)
    small = {"grid": 2, "dwell": 0.1, "move": 0.1, "jitter": 0.1, "shuttle": 0.001, "trials": 1, "pushes": 1,
             "poses": 1, "points": 1, "radius": 0.004, "path_s": 1.0, "strokes": 1, "duration": 1.0, "speed": 2.0}
    for name, sec in SCENARIO_OPTIONS.fields.items():
        assert isinstance(sec, Section)
        opts = {k: small[k] for k in sec.fields}
        assert build_plan(name, m, options=opts).duration > 0
        assert build_plan(name, m, options=opts).duration < build_plan(name, m).duration, name  # they are read
        with pytest.raises(ValueError, match="unknown option"):
            build_plan(name, m, options={**opts, "pointz": 3})
    for bad in ({"speed": 0}, {"speed": math.nan}, {"speed": "abc"}, {"points": "abc"}, {"points": 0}):
        with pytest.raises(ValueError, match="egg-point"):
            build_plan("egg-point", m, options=bad)


def test_a_spherical_burr_pushes_through_its_centre_and_the_pipeline_recovers_it_exactly() -> None:
    """issue 28: a spherical burr's contact force is normal to its surface, so its line passes
    through the burr's centre wherever it touches. The sphere contact's moment is (r_tip - radius
    axis) x f; the pipeline's lever arm to the centre (`tip_offset - burr_radius`) then gives the
    lateral force exactly, and the tip's lever arm is off by radius / offset."""
    from fsd_common.compensation.pipeline import tip_force as tip_force_of

    rng = np.random.default_rng(3)
    radius, offset = 0.0025, 0.12
    m = RigModel(RigParams(tip_offset=offset, burr_radius=radius, burr_contact="sphere"))
    f = rng.normal(0.0, 1.0, (50, 3))
    w = m.tip_wrench(f)
    axis = np.array([0.0, 0.0, 1.0])
    assert np.allclose(w[:, 3:], np.cross((offset - radius) * axis, f), atol=1e-12)
    centre = np.array([tip_force_of(row, offset - radius) for row in w])
    tip = np.array([tip_force_of(row, offset) for row in w])
    assert np.allclose(centre, f, atol=1e-9)
    assert np.allclose(tip[:, :2], f[:, :2] * (offset - radius) / offset, atol=1e-9)
    rim = RigModel(RigParams(tip_offset=offset, burr_radius=radius)).tip_wrench(f)  # the default: rim contact
    assert not np.allclose(rim[:, 3:], w[:, 3:], atol=1e-6)
    with pytest.raises(ValueError, match="burr_contact"):
        RigParams.from_config({"burr_contact": "cone"})


def test_robot_link_stalls_cover_their_share_of_time_and_are_reproducible() -> None:
    """RigParams.stall_end: one stall per interval, 50-100 % of pose_stall_s long, in the same
    places for the same seed; none without stalls; a stall longer than half its interval refused."""
    p = RigParams(pose_stall_every_s=2.0, pose_stall_s=0.1)
    t = np.arange(0, 60_000_000_000, 1_000_000)  # 60 s at 1 kHz
    ends = [p.stall_end(int(x), 5) for x in t]
    inside = np.array([e is not None for e in ends])
    assert 0.5 * 0.1 / 2.0 <= inside.mean() <= 0.1 / 2.0
    starts = np.flatnonzero(np.diff(inside.astype(int)) == 1)
    assert len(starts) in (29, 30, 31)  # one per 2 s interval
    assert all(e is None or e > x for e, x in zip(ends, t.tolist(), strict=True))
    assert [p.stall_end(int(x), 5) for x in t[:5000]] == ends[:5000]
    assert [p.stall_end(int(x), 6) for x in t] != ends
    assert all(RigParams().stall_end(int(x), 5) is None for x in t[::100])
    with pytest.raises(ValueError, match="pose_stall"):
        RigParams.from_config({"pose_stall_every_s": 0.1, "pose_stall_s": 0.08})
