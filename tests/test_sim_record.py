"""`fsd sim record`: a scenario run faster than real time into a trial file that reads like a live one."""

from __future__ import annotations

import numpy as np

from fsd_common.cli import main
from fsd_common.robot_udp import JOINT_NAMES
from fsd_common.trialfile import read_trial
from services.simulator.record import record_trial

EXTRA = """
simulator:
  seed: 5
  boxes:
    drill: {torque_unit: Nmm}
    phantom: {torque_unit: Nm, counts_per_torque: 1000000}
"""
TOPICS = {"/drill/measured_cf", "/wrist/measured_cf", "/phantom/measured_cf", "/robot/measured_js", "/sim/truth",
          "/sim/status", "/trial/event"}


def _cfg(make_session):
    return make_session(EXTRA, sensors=("drill", "wrist", "phantom"), robot=True, rates={"wrist": 200})


def test_record_writes_a_live_like_trial(make_session, tmp_path):
    cfg = _cfg(make_session)
    res = record_trial(cfg, "egg-point", tmp_path / "egg.mcap", seed=4, options={"points": 2})
    t = read_trial(res.path)
    assert set(t.topics) >= TOPICS
    meta = t.metadata["trial"]
    assert meta["label"] == "egg-point" and meta["trial"] == res.trial and meta["session"] == cfg.session
    assert meta["simulated"] == "true" and meta["seed"] == "4"
    assert [e.event for e in t.events()] == ["start", "scenario", "stop"]
    dur = res.sim_s
    c = t.counts
    assert abs(c["/drill/measured_cf"] - 100 * dur) <= 2 and abs(c["/phantom/measured_cf"] - 100 * dur) <= 2
    assert abs(c["/wrist/measured_cf"] - 200 * dur) <= 2 and abs(c["/robot/measured_js"] - 200 * dur) <= 2
    for topic in ("/drill/measured_cf", "/wrist/measured_cf", "/phantom/measured_cf"):
        a = t.arrays(topic)
        assert list(a["rdt_seq"]) == list(range(1, len(a["rdt_seq"]) + 1))
        assert list(a["seq"]) == list(range(1, len(a["seq"]) + 1))
        dft = np.diff(a["ft_seq"])
        rate = {"/wrist/measured_cf": 200}.get(topic, 100)
        assert abs(np.median(dft) - 7000 / rate) <= 1 and a["ft_seq"][0] > 7000 * 3000  # powered up long ago
        assert np.all(np.diff(a["stamp"]) > 0) and np.all(a["log_time"] > a["stamp"])
    js = t.messages("/robot/measured_js")
    assert tuple(js[0].name) == JOINT_NAMES and js[0].enabled
    truth = t.messages("/sim/truth")
    drill = {m.rdt_seq: m for m in t.messages("/drill/measured_cf")}
    assert {m.rdt_seq for m in truth} == set(drill)
    contact = [m for m in truth if m.contact]
    assert contact and all(m.scenario == "egg-point" for m in contact)
    # in contact the phantom sees the tip force (its reaction): same magnitude as the truth
    ph = t.arrays("/phantom/measured_cf")
    base = np.median(ph["force"][: 40], axis=0)  # idle pre-roll: specimen weight + bias
    f_ph = np.linalg.norm(ph["force"] - base, axis=1)
    f_true = np.array([np.linalg.norm(m.tip_force) for m in truth])
    n = min(len(f_ph), len(f_true))
    assert abs(np.sort(f_ph[:n])[-50:].mean() - np.sort(f_true[:n])[-50:].mean()) < 0.03


def test_a_seed_reproduces_the_file(make_session, tmp_path):
    cfg = _cfg(make_session)
    kw = {"options": {"points": 1}, "start_ns": 1_797_000_000_000_000_000}
    a = read_trial(record_trial(cfg, "egg-point", tmp_path / "a.mcap", seed=9, **kw).path)
    b = read_trial(record_trial(cfg, "egg-point", tmp_path / "b.mcap", seed=9, **kw).path)
    c = read_trial(record_trial(cfg, "egg-point", tmp_path / "c.mcap", seed=10, **kw).path)
    for topic in ("/drill/measured_cf", "/sim/truth", "/robot/measured_js"):
        assert [m.data for m in a.raw(topic)] == [m.data for m in b.raw(topic)]
    assert [m.data for m in a.raw("/drill/measured_cf")] != [m.data for m in c.raw("/drill/measured_cf")]


def test_cli_records_and_never_overwrites(make_session, tmp_path, capsys):
    cfg = _cfg(make_session)
    out = tmp_path / "sweep.mcap"
    argv = ["sim", "record", "tool-weight-sweep", "-o", str(out), "--seed", "2", "--set", "grid=3",
            "--speed", "2", "-c", cfg.path]
    assert main(argv) == 0
    assert capsys.readouterr().out.strip() == str(out)
    t = read_trial(out)
    roll = np.array([m.position[3] for m in t.messages("/robot/measured_js")])
    assert np.ptp(roll) > 1.0
    assert main(argv) == 1  # the file exists


def test_bad_simulator_config_is_a_config_error(make_session, tmp_path, capsys):
    for extra, key in (("simulator:\n  scenario: eggs\n", "simulator.scenario"),
                       ("simulator:\n  physics: {drill_mas: 0.3}\n", "simulator.physics")):
        path = tmp_path / f"bad-{key}.yaml"
        path.write_text(f"session: t\nzenoh:\n  router: tcp/127.0.0.1:7447\n{extra}"
                        "sensors:\n  drill: {address: 127.0.0.1:1, http_port: 2}\n")
        assert main(["sim", "record", "idle", "-o", str(tmp_path / "x.mcap"), "-c", str(path)]) == 2
        assert key in capsys.readouterr().err
