"""The realistic simulator profile: each effect is there, sized as docs/simulator.md says, and the
ideal profile is the rig it always was."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from services.simulator.physics import PROFILES, RigModel, RigParams
from services.simulator.scene import RigScene


def test_profiles_set_the_effects_and_physics_overrides_win():
    ideal, real = RigParams.from_config(None), RigParams.from_config(None, "realistic")
    assert ideal == RigParams()
    changed = {f.name for f in dataclasses.fields(RigParams) if getattr(ideal, f.name) != getattr(real, f.name)}
    assert changed == set(PROFILES["realistic"])
    assert real.inertia and real.thermal_drift and real.burr_radius > 0 and real.pose_latency_s > 0
    assert RigParams.from_config({"inertia": False}, "realistic").inertia is False
    with pytest.raises(ValueError, match="profile"):
        RigParams.from_config(None, "lab")


def test_burr_radius_adds_radius_times_axial_force_to_the_moment():
    f = np.array([[0.3, -0.1, 2.0]])  # mostly axial, as when drilling
    ideal, real = RigModel(RigParams()), RigModel(RigParams(burr_radius=0.002))
    extra = real.tip_wrench(f)[0, 3:] - ideal.tip_wrench(f)[0, 3:]
    assert np.allclose(real.tip_wrench(f)[0, :3], f[0])  # the force is the same
    assert np.linalg.norm(extra) == pytest.approx(0.002 * 2.0, rel=0.05)
    # the compensator reads the lateral force from the moment (F_x = τ_y/d, F_y = -τ_x/d): off by
    # radius/d x axial force, which no calibration of the tool removes
    d = float(np.linalg.norm(ideal.r_tip))
    w = real.tip_wrench(f)[0]
    lateral_error = np.linalg.norm(np.array([w[4] / d, -w[3] / d]) - f[0, :2])
    assert lateral_error == pytest.approx(0.002 / d * 2.0, rel=0.05)


def _scene(params: RigParams, scenario: str) -> RigScene:
    return RigScene(RigModel(params, seed=2), clock=lambda: 0, epoch_ns=0, scenario=scenario)


def test_pose_latency_makes_the_reported_pose_lag_the_true_one():
    lag, jitter = 0.008, 0.004
    late = _scene(RigParams(pose_latency_s=lag, pose_jitter_s=jitter), "tool-weight-sweep")
    true = _scene(RigParams(), "tool-weight-sweep")
    t = np.arange(2_000_000_000, 8_000_000_000, 5_000_000)
    reported = np.array([late.robot_state(int(x))[1][3] for x in t])
    actual = true.sample(t).pose[:, 3]
    moving = np.abs(np.gradient(actual, t * 1e-9)) > 0.05
    assert moving.sum() > 50
    # the reported roll is the true roll of between lag and lag + jitter ago
    earliest = np.interp(t - int((lag + jitter) * 1e9), t, actual)
    latest = np.interp(t - int(lag * 1e9), t, actual)
    lo, hi = np.minimum(earliest, latest), np.maximum(earliest, latest)
    inside = (reported >= lo - 2e-4) & (reported <= hi + 2e-4)
    assert inside[moving].mean() > 0.95
    assert np.abs(reported - actual)[moving].mean() > 1e-3  # and it is not the true pose


def test_motor_vibration_shakes_the_drill_while_drilling_without_contact():
    t = np.arange(0, 1_000_000_000, 1_000_000)  # the first second of egg-point: the approach, no contact
    quiet = _scene(RigParams(), "egg-point").sample(t)
    shaking = _scene(RigParams(motor_vibration=0.015), "egg-point").sample(t)
    assert not shaking.contact.any()
    d = shaking.drill[:, :3] - quiet.drill[:, :3]
    assert 0.005 < float(np.std(d)) < 0.02
    assert np.allclose(shaking.tool_weight, quiet.tool_weight)  # not part of the truth: only the reading
