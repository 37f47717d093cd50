"""Registration recovers a known rotation (and the action-reaction sign)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from services.analysis.registration import apply_registration, fit_registration


@pytest.mark.parametrize("sign", [1, -1])
def test_registration_recovers_known_rotation(sign: int) -> None:
    rng = np.random.default_rng(7)
    r_true = Rotation.from_euler("xyz", [12.0, -30.0, 95.0], degrees=True).as_matrix()
    phantom = rng.normal(0, 1.0, (400, 3)) + np.array([0, 0, 1.5])  # varied directions, mostly axial
    tip = sign * phantom @ r_true.T + rng.normal(0, 0.004, (400, 3))
    reg = fit_registration(phantom, tip)
    assert reg.sign == sign
    assert np.allclose(reg.matrix, sign * r_true, atol=5e-3)
    assert np.linalg.det(reg.matrix) == pytest.approx(sign)
    assert reg.rms_residual_n < 0.01
    assert reg.condition > 0.3
    assert np.allclose(apply_registration(reg.matrix, phantom), tip, atol=0.03)


def test_registration_reports_poor_conditioning_for_one_direction() -> None:
    rng = np.random.default_rng(3)
    phantom = np.column_stack([np.zeros(100), np.zeros(100), rng.uniform(0.2, 1.5, 100)])
    reg = fit_registration(phantom, phantom)
    assert reg.condition < 1e-6


def test_registration_needs_samples() -> None:
    with pytest.raises(ValueError):
        fit_registration(np.zeros((2, 3)), np.zeros((2, 3)))


def test_calibrate_registration_cli_stores_it_and_analysis_compares_components(
        tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    import argparse

    from fsd_common.calibration.artifact import load_artifact, save_artifact
    from services.analysis.trials import analyze_trial
    from services.calibration.registration import add_registration_parser
    from services.calibration.synthetic import toy_artifact
    from tests.test_analysis_trials import R_TRUE, write_trial

    art, _ = toy_artifact(hand=None)
    src = save_artifact(art, tmp_path / "cal.fsdcal")
    trials = [write_trial(tmp_path / f"egg-path-00{i}.mcap", label="egg-path", seed=i, events=5) for i in (1, 2)]
    parser = argparse.ArgumentParser()
    add_registration_parser(parser.add_subparsers())
    out = tmp_path / "cal-reg.fsdcal"
    args = parser.parse_args(["registration", *map(str, trials), "--calibration", str(src), "-o", str(out)])
    assert args.func(args) == 0
    assert "sign -1" in capsys.readouterr().out
    new = load_artifact(out)
    assert new.id != art.id and new.meta["derived_from"] == art.id
    assert np.allclose(new.registration, R_TRUE, atol=0.02)
    assert new.reports["registration"]["sign"] == -1
    assert new.reports["registration"]["trials"] == ["egg-path-001", "egg-path-002"]
    r = analyze_trial(trials[0], registration=new)
    assert r.comparison == "components"
    assert r.rmse < 0.03  # 10 mN per axis of tip noise: ~17 mN in the vector norm
    assert analyze_trial(trials[0]).comparison == "magnitude"


def test_pose_aware_registration_recovers_phantom_to_world_across_poses() -> None:
    from fsd_common.kinematics import rotation
    from services.analysis.registration import apply_pose_aware, fit_pose_aware

    rng = np.random.default_rng(11)
    r_mount = Rotation.from_euler("xyz", [145.0, 0.0, 20.0], degrees=True).as_matrix()  # drill axes in E
    b_true = Rotation.from_euler("xyz", [1.5, -2.0, 30.0], degrees=True).as_matrix()    # phantom -> world
    n = 600
    roll = np.repeat([0.12, -0.1, 0.05], n // 3)
    tilt = np.repeat([-0.08, 0.1, 0.2], n // 3)
    p = rng.normal(0, 0.5, (n, 3)) + [0, 0, 1.0]
    world = -(p @ b_true.T)  # the force on the burr is the reaction of the force on the specimen
    q = np.array([r_mount.T @ rotation(r, t).T @ w for r, t, w in zip(roll, tilt, world, strict=True)])
    q += rng.normal(0, 0.003, q.shape)
    reg, r_home = fit_pose_aware(p, q, roll, tilt, r_mount)
    assert reg.sign == -1 and reg.rms_residual_n < 0.01
    assert np.allclose(r_home, r_mount.T @ b_true, atol=5e-3)
    assert np.allclose(apply_pose_aware(r_home, -1, p, roll, tilt, r_mount), q, atol=0.02)
    # a constant registration cannot follow the poses
    const = fit_registration(p, q)
    assert const.rms_residual_n > 10 * reg.rms_residual_n
