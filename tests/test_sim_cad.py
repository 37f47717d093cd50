"""The simulated sessions' `rig:` sections are nominal CAD: a realistic error off the simulator's
truth, never the truth itself (what a lab has), and they stay in step with the simulator."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fsd_common.config import load_config
from services.simulator.cad import nominal_rig, rotation_error_deg, true_geometry
from services.simulator.physics import RigParams, rpy_matrix

SIM = Path(__file__).resolve().parents[1] / "deploy" / "sessions" / "sim.yaml"


def test_sim_session_carries_the_nominal_cad_of_its_rig():
    cfg = load_config(SIM)
    params = RigParams.from_config((cfg.section("simulator") or {}).get("physics"))
    want = nominal_rig(params)
    got = cfg.rig
    assert got is not None
    assert got["tip_offset_m"] == pytest.approx(want["tip_offset_m"])
    np.testing.assert_allclose(got["drill_in_wrist_xyz_m"], want["drill_in_wrist_xyz_m"], atol=1e-6)
    np.testing.assert_allclose(got["drill_in_wrist_rpy_deg"], want["drill_in_wrist_rpy_deg"], atol=1e-4)
    assert got["roll_tilt_convention"] == want["roll_tilt_convention"]


@pytest.mark.parametrize("mm,deg", [(1.5, 1.5), (3.0, 0.5), (0.0, 0.0)])
def test_nominal_rig_is_off_the_truth_by_the_stated_error(mm, deg):
    params = RigParams()
    truth = true_geometry(params)
    rig = nominal_rig(params, error_mm=mm, error_deg=deg)
    assert abs(rig["tip_offset_m"] - truth["tip_offset_m"]) == pytest.approx(mm * 1e-3, abs=1e-6)
    pos_err = np.linalg.norm(np.asarray(rig["drill_in_wrist_xyz_m"]) - truth["drill_in_wrist_xyz_m"])
    assert pos_err == pytest.approx(mm * 1e-3, abs=2e-6)
    rot_err = rotation_error_deg(rpy_matrix(tuple(rig["drill_in_wrist_rpy_deg"])), truth["drill_in_wrist_R"])
    assert rot_err == pytest.approx(deg, abs=0.01)
