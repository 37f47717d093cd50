"""Quasi-static tool-weight fits: only samples where the robot dwelt. With the robot's pose reported
late (as the REMS does, tens of ms), samples taken while it moves pair a wrench with the wrong
pose; a fit on every sample learns that error, a fit on the dwell samples does not."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from fsd_common.calibration.build import ArtifactBuilder
from fsd_common.cli import main
from fsd_common.trialfile import read_trial
from services.calibration.tooldata import PoseWrench, quasi_static
from services.calibration.toolweight import fit_sensor

SIM = Path(__file__).resolve().parents[1] / "deploy" / "sessions" / "sim.yaml"
LATENCY_NS = 60_000_000


def _series(path: Path, latency_ns: int) -> tuple[PoseWrench, PoseWrench]:
    """The drill samples with poses as a late robot reports them, and with the true poses."""
    t = read_trial(path)
    js, d = t.arrays("/robot/measured_js"), t.arrays("/drill/measured_cf")
    names = list(js["name"][0])
    pos = np.asarray([list(p) for p in js["position"]], float)
    roll, tilt = pos[:, names.index("roll")], pos[:, names.index("tilt")]
    ts, td = js["acq_time"], d["acq_time"]
    w = np.column_stack([d["force"], d["torque"]])
    ok = (td > ts[0] + LATENCY_NS) & (td < ts[-1])
    still = quasi_static(ts, roll, tilt, td)
    late = PoseWrench(path.stem, "drill", td[ok], np.interp(td[ok] - latency_ns, ts, roll),
                      np.interp(td[ok] - latency_ns, ts, tilt), w[ok], still[ok])
    true = PoseWrench(path.stem, "drill", td[ok], np.interp(td[ok], ts, roll), np.interp(td[ok], ts, tilt), w[ok],
                      still[ok])
    return late, true


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory) -> list[Path]:
    d = tmp_path_factory.mktemp("qs")
    out = []
    for seed in (1, 2):
        p = d / f"tw{seed}.mcap"
        assert main(["sim", "record", "tool-weight-sweep", "-o", str(p), "--seed", str(seed), "-c", str(SIM),
                     "--set", "grid=5"]) == 0
        out.append(p)
    return out


def _rmse_at_rest(fit, truths: list[PoseWrench]) -> float:
    b = ArtifactBuilder(tip_offset_m=0.125)
    b.add_tool_weight("drill", physics=fit.physics.to_eval(), lo=fit.lo, hi=fit.hi,
                      bernstein=(fit.coef, fit.degree, fit.axis_degrees))
    art = b.build()
    res = []
    for tr in truths:  # what the compensator must remove: the wrench at the true pose, robot at rest
        m = tr.still
        pred, _ = art.tool_weight_many("drill", tr.roll[m], tr.tilt[m])
        res.append(tr.wrench[m] - pred)
    return float(np.sqrt(np.mean(np.concatenate(res)[:, :3] ** 2)))


def test_dwell_samples_only_keep_a_late_pose_out_of_the_fit(sweeps):
    pairs = [_series(p, LATENCY_NS) for p in sweeps]
    late, true = [a for a, _ in pairs], [b for _, b in pairs]
    for s in late:  # the sweep dwells about half the time: both kinds of sample are there
        assert 0.25 < s.still.mean() < 0.75
    qs = fit_sensor(late, degrees=(2, 3, 4), quasi_static=True)
    everything = fit_sensor(late, degrees=(2, 3, 4), quasi_static=False)
    rep = qs.report["quasi_static"]
    assert rep["kept"] == sum(int(s.still.sum()) for s in late) and rep["of"] == sum(len(s) for s in late)
    assert everything.report["quasi_static"]["kept"] == everything.report["quasi_static"]["of"]
    e_qs, e_all = _rmse_at_rest(qs, true), _rmse_at_rest(everything, true)
    print(f"tool weight at rest, late poses: dwell-only fit {e_qs * 1e3:.1f} mN RMS, all samples {e_all * 1e3:.1f} mN")
    assert e_qs < 0.7 * e_all, (e_qs, e_all)
    assert e_qs < 0.010  # near the sensor's noise: the late pose is harmless at rest


def test_quasi_static_marks_only_settled_samples():
    t = np.arange(0, 3_000_000_000, 5_000_000)                     # robot at 200 Hz for 3 s
    roll = np.where(t < 1_000_000_000, t * 0.2e-9, 0.2)             # moves for 1 s, then dwells
    tilt = np.zeros_like(roll, dtype=float)
    s = np.arange(0, 3_000_000_000, 10_000_000)                     # sensor at 100 Hz
    still = quasi_static(t, roll.astype(float), tilt, s, speed_rad_s=0.01, settle_s=0.15, after_s=0.0)
    assert not still[s < 1_150_000_000].any()                       # moving, or not yet settled
    assert still[(s > 1_160_000_000) & (s < 2_990_000_000)].all()


def test_quasi_static_looks_ahead_for_the_late_pose():
    """A robot reporting its pose ~10 ms late: the first samples of a move are taken before any
    state says it moves. Those within after_s before the move starts are not still."""
    t = np.arange(0, 3_000_000_000, 5_000_000)
    roll = np.where(t < 2_000_000_000, 0.0, (t - 2_000_000_000) * 0.2e-9)  # dwells 2 s, then turns
    s = np.arange(0, 3_000_000_000, 10_000_000)
    still = quasi_static(t, roll, np.zeros_like(roll), s, settle_s=0.15, after_s=0.05)
    assert still[(s > 160_000_000) & (s < 1_940_000_000)].all()
    assert not still[s >= 1_960_000_000].any()  # within 50 ms of the move, or in it


INERTIA_SIM = """
  profile: ideal
  physics:
    inertia: true
    pose_latency_s: 0.008
    cable_mass: 0.08
"""


def test_the_inertial_mass_is_identified_on_shuttling_sweeps(tmp_path):
    """The static fit weighs the drill with the cable's pull on it; only the drill is accelerated
    with the robot. Sweeps that shuttle the tool between poses give the inertial/static mass ratio,
    stored as the artifact's inertia_scale; its d'Alembert load then matches the simulator's truth
    (the drill's own mass). Sweeps that only turn leave the static mass, and say why."""
    import yaml

    from fsd_common.calibration.artifact import load_artifact
    from services.simulator.physics import RigParams

    doc = yaml.safe_load(SIM.read_text())
    sim = doc.setdefault("simulator", {})
    sim.update(yaml.safe_load("x:" + INERTIA_SIM)["x"])
    cfg = tmp_path / "inertia.yaml"
    cfg.write_text(yaml.safe_dump(doc))
    params = RigParams.from_config(sim["physics"], "ideal")
    out = {}
    for shuttle in (0.004, 0.0):
        files = []
        for seed in (1, 2):
            p = tmp_path / f"tw{seed}-{shuttle}.mcap"
            assert main(["sim", "record", "tool-weight-sweep", "-o", str(p), "--seed", str(seed), "-c", str(cfg),
                         "--set", "grid=5", "--set", f"shuttle={shuttle}"]) == 0
            files.append(str(p))
        o = tmp_path / f"tw-{shuttle}.fsdcal"
        assert main(["calibrate", "tool-weight", *files, "-o", str(o), "-q", "--no-figures", "--degrees", "2-4"]) == 0
        out[shuttle] = load_artifact(o.read_bytes())
    art = out[0.004]
    rep = art.reports["tool_weight"]
    static_mass = rep["drill"]["physics"]["mass_kg"]
    assert static_mass > params.drill_mass * 1.1  # the cable makes the static mass the wrong inertia
    lat = rep["pose_latency"]
    assert lat["inertia_used"] is True
    assert lat["inertia_scale"] == pytest.approx(params.drill_mass / static_mass, rel=0.08), lat
    assert art.meta["tool_weight"]["drill"]["inertia_scale"] == lat["inertia_scale"]
    acc = np.array([[0.0, 0.0, 1.0]])
    loaded = art.inertial_load_many("drill", np.zeros(1), np.zeros(1), acc)
    plain = out[0.0].inertial_load_many("drill", np.zeros(1), np.zeros(1), acc)
    assert np.linalg.norm(loaded[0, :3]) == pytest.approx(params.drill_mass, rel=0.08)  # m·|a|, |a| = 1
    assert np.linalg.norm(plain[0, :3]) == pytest.approx(static_mass, rel=0.02)
    flat = out[0.0].reports["tool_weight"]["pose_latency"]
    assert flat["inertia_used"] is False and "did not shuttle" in flat["inertia_reason"]
    assert "inertia_scale" not in out[0.0].meta["tool_weight"]["drill"]
    # tool and cable apart: the centre of mass of what the robot accelerates is the drill's own, not
    # the static fit's (which the cable's pull at its exit moves), and the inertial torque follows it
    com, static_com = np.asarray(lat["inertia_com_m"]), np.asarray(rep["drill"]["physics"]["com_m"])
    true_com = np.asarray(params.drill_com)
    assert np.linalg.norm(com - true_com) < 0.5 * np.linalg.norm(static_com - true_com), (com, static_com)
    assert art.meta["tool_weight"]["drill"]["inertia_com"] == lat["inertia_com_m"]
    for a in ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]):
        err = []
        for which in (art, out[0.0]):  # the rigid tool's centre of mass, the static fit's
            w = which.inertial_load_many("drill", np.array([0.2]), np.array([-0.1]), np.array([a]))[0]
            err.append(float(np.linalg.norm(w[3:] - np.cross(true_com, w[:3]))))  # torque of its force at the true centre
        assert err[0] < 0.5 * err[1], (a, err)
    md = (tmp_path / "tw-0.004.md").read_text()
    assert "Tool and cable apart" in md and "the tool's own centre of mass [" in md


def _art(fit) -> object:
    b = ArtifactBuilder(tip_offset_m=0.125)
    b.add_tool_weight("drill", physics=fit.physics.to_eval(), lo=fit.lo, hi=fit.hi,
                      bernstein=(fit.coef, fit.degree, fit.axis_degrees))
    return b.build()


def test_the_pose_latency_is_recovered_from_the_sweeps_moving_samples(sweeps):
    """A robot that reports its pose 60 ms late: the shift that best explains the samples taken
    while it turns is 60 ms; with the true poses it is none."""
    from services.calibration.toolweight import estimate_pose_latency

    pairs = [_series(p, LATENCY_NS) for p in sweeps]
    late, true = [a for a, _ in pairs], [b for _, b in pairs]
    for series, expected in ((late, LATENCY_NS * 1e-9), (true, 0.0)):
        art = _art(fit_sensor(series, degrees=(2, 3, 4), quasi_static=True))
        est = estimate_pose_latency(series, lambda r, t, a=art: a.tool_weight_many("drill", r, t)[0], 0.125)
        print(f"pose latency {expected * 1e3:.0f} ms estimated {est['latency_s'] * 1e3:.2f} ms ({est['reason']})")
        assert est["used"] and abs(est["latency_s"] - expected) < 0.0015, est
        assert est["rmse_at_latency_mN"] <= est["rmse_at_zero_mN"]


def test_fsd_calibrate_stores_the_robots_pose_latency_in_the_artifact(tmp_path):
    """End to end: sweeps from a simulated robot whose pose arrives 20 ms late give an artifact
    whose pose_latency_s says so; --pose-latency overrides the estimate."""
    import yaml

    from fsd_common.calibration.artifact import load_artifact

    doc = yaml.safe_load(SIM.read_text())
    doc.setdefault("simulator", {}).setdefault("physics", {}).update(pose_latency_s=0.02, pose_jitter_s=0.0)
    cfg = tmp_path / "late.yaml"
    cfg.write_text(yaml.safe_dump(doc))
    files = []
    for seed in (1, 2):
        p = tmp_path / f"tw{seed}.mcap"
        assert main(["sim", "record", "tool-weight-sweep", "-o", str(p), "--seed", str(seed), "-c", str(cfg),
                     "--set", "grid=5"]) == 0
        files.append(str(p))
    out = tmp_path / "tw.fsdcal"
    assert main(["calibrate", "tool-weight", *files, "-o", str(out), "--no-figures", "--degrees", "2-4"]) == 0
    art = load_artifact(out.read_bytes())
    assert art.pose_latency_s == pytest.approx(0.02, abs=0.0015)
    assert art.reports["tool_weight"]["pose_latency"]["used"] is True
    m = re.search(r"Robot pose latency ([\d.]+) ms", out.with_suffix(".md").read_text())
    assert m and abs(float(m.group(1)) - 20.0) < 1.5
    given = tmp_path / "given.fsdcal"
    assert main(["calibrate", "tool-weight", *files, "-o", str(given), "--no-figures", "--degrees", "2-4",
                 "--pose-latency", "0.012"]) == 0
    assert load_artifact(given.read_bytes()).pose_latency_s == pytest.approx(0.012)


def test_a_sweep_too_brief_to_dwell_is_reported_as_all_samples(tmp_path, sweeps):
    """A sweep whose dwells are shorter than the settle time gives too few dwell samples; the fit
    then uses all of that trial's samples, and the report must say so (and name the trial) rather
    than claim the samples were taken while the robot dwelt."""
    fast = tmp_path / "fast.mcap"
    assert main(["sim", "record", "tool-weight-sweep", "-o", str(fast), "--seed", "3", "-c", str(SIM),
                 "--set", "grid=4", "--set", "dwell=0.1"]) == 0
    out = tmp_path / "tw.fsdcal"
    assert main(["calibrate", "tool-weight", str(sweeps[0]), str(fast), "-o", str(out), "-q", "--no-figures"]) == 0
    report = out.with_suffix(".md").read_text()
    section = report.split("### drill sensor", 1)[1].split("###", 1)[0]
    fast_id = read_trial(fast).trial_id or fast.stem
    assert "dwelt too briefly" in section and str(fast_id) in section, section[:600]
    m = re.search(r"only (\d+) dwell samples", section)
    assert m and int(m.group(1)) < 100
