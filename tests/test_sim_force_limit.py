"""Force-limited drilling (issue 27): the feedback datagram's codec, the simulated controller's wall
over real UDP, the rig scene's physics of it, and the compensator -> controller path through real
Zenoh and real UDP."""

from __future__ import annotations

import socket
import statistics
import time
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest

from fsd_common import robot_udp
from fsd_common.errors import ProtocolError
from fsd_common.keys import Keys
from fsd_common.messages import Health
from services.simulator.boxes import SimRobotController
from services.simulator.forcelimit import ForceLimit, ForcePredictor, ramp
from services.simulator.physics import RigModel, RigParams
from services.simulator.scene import ConstantScene, RigScene
from tests.helpers import wait_until
from tests.test_compensator_service import make_art, reading, rig  # noqa: F401 (rig: the fixture)

V_AXIAL = 0.01  # m/s: the admittance velocity the hand asks for along the tool axis (z here)
PERIOD_S = 1 / 200
T0 = 1_700_000_000_000_000_000


def _fb(seq: int, magnitude: float, state: str = "ok", *, warn: float = 0.15, limit: float = 0.25,
        stamp: int | None = None) -> bytes:
    now = time.time_ns()
    return robot_udp.encode_feedback(robot_udp.Feedback(seq, now if stamp is None else stamp, now, state,
                                                        (0.0, 0.0, magnitude), magnitude, warn, limit))


# --- the codec ----------------------------------------------------------------------------------------


def test_feedback_datagram_round_trip_and_malformed():
    f = robot_udp.Feedback(7, T0, T0 + 5, "warn", (0.1, -0.2, 0.3), 0.374, 0.15, 0.25, keepalive=True)
    data = robot_udp.encode_feedback(f)
    assert len(data) == robot_udp.FEEDBACK_SIZE == 76 and robot_udp.is_feedback(data)
    assert robot_udp.decode_feedback(data) == f
    for state in robot_udp.FEEDBACK_STATES:
        assert robot_udp.decode_feedback(robot_udp.encode_feedback(
            robot_udp.Feedback(1, 2, 3, state, (0.0, 0.0, 0.0), 0.0, 1.0, 2.0))).state == state
    bad = [data[:-1], data + b"\0", b"FSDX" + data[4:], data[:4] + b"\0\2" + data[6:],  # length, magic, version
           data[:6] + b"\x09" + data[7:], data[:7] + b"\x05" + data[8:]]  # state code, kind
    nan = robot_udp.encode_feedback(robot_udp.Feedback(1, 2, 3, "ok", (float("nan"), 0.0, 0.0), 0.0, 1.0, 2.0))
    neg = robot_udp.encode_feedback(robot_udp.Feedback(1, 2, 3, "ok", (0.0, 0.0, 0.0), -1.0, 1.0, 2.0))
    upside = robot_udp.encode_feedback(robot_udp.Feedback(1, 2, 3, "ok", (0.0, 0.0, 0.0), 0.0, 2.0, 1.0))
    for d in [*bad, nan, neg, upside, b""]:
        with pytest.raises(ProtocolError):
            robot_udp.decode_feedback(d)


def test_force_predictor_extrapolates_a_rising_force_over_its_age():
    p = ForcePredictor(window_s=0.05, horizon_s=0.15)
    assert p.predict(T0) == 0.0
    for k in range(8):  # 2 N/s, a tip every 10 ms
        p.add(T0 + k * 10**7, 0.1 + 0.02 * k)
    newest = 0.1 + 0.02 * 7
    assert p.predict(T0 + 7 * 10**7 + 30 * 10**6) == pytest.approx(newest + 2.0 * 0.03)  # 30 ms old: +60 mN
    assert p.predict(T0 + 7 * 10**7 + 10**9) == pytest.approx(newest + 2.0 * 0.15)  # at most horizon_s
    assert p.predict(T0) == pytest.approx(newest)  # a stamp ahead of the clock: no age
    p.add(T0 + 7 * 10**7, 5.0)  # a repeat of the newest stamp (a keepalive): ignored
    q = ForcePredictor()
    for k in range(8):  # falling: never below the newest tip
        q.add(T0 + k * 10**7, 0.3 - 0.02 * k)
    assert q.predict(T0 + 8 * 10**7) == pytest.approx(0.3 - 0.02 * 7)


def test_force_limit_options():
    assert ForceLimit.from_options(None) is None and ForceLimit.from_options(False) is None
    assert ForceLimit.from_options(True) == ForceLimit()
    assert ForceLimit.from_options({"limit_n": 0.25}) == ForceLimit(0.25, 0.15)
    assert ForceLimit.from_options({"limit_n": 0.25, "predict": False}).predict is False
    assert ForceLimit.from_options({"enabled": False, "limit_n": 0.25}) is None
    for bad in ({"limit_n": 0.1, "warn_n": 0.2}, {"warn_n": 0.1}, {"limit_n": "x"}, {"limit": 1}, 3):
        with pytest.raises(ValueError):
            ForceLimit.from_options(bad)
    assert [ramp(m, 0.15, 0.25) for m in (0.0, 0.15, 0.2, 0.25, 0.4)] == pytest.approx([1, 1, 0.5, 0, 0])


# --- the controller over real UDP ------------------------------------------------------------------


@contextmanager
def _controller(limit: ForceLimit | None) -> Iterator[tuple[SimRobotController, ConstantScene, socket.socket]]:
    """A controller moving at V_AXIAL along z (limited by `limit`) and a client streaming its states."""
    scene = ConstantScene(velocity=(0.0, 0.0, V_AXIAL, 0.0, 0.0), limit=limit)
    with SimRobotController(scene, rate_hz=200) as ctl, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as client:
        client.settimeout(2.0)
        client.sendto(robot_udp.encode_request(robot_udp.CMD_START), ("127.0.0.1", ctl.port))
        client.recv(256)
        yield ctl, scene, client
        client.sendto(robot_udp.encode_request(robot_udp.CMD_STOP), ("127.0.0.1", ctl.port))


def _states_after(client: socket.socket, t_ns: int, n: int = 3) -> list[robot_udp.RobotState]:
    """The next n states sampled after t_ns (older ones queued in the socket are skipped)."""
    out: list[robot_udp.RobotState] = []
    deadline = time.monotonic() + 3.0
    while len(out) < n:
        assert time.monotonic() < deadline, "no robot states"
        st = robot_udp.decode_state(client.recv(256))
        if st.stamp > t_ns:
            out.append(st)
    return out


def test_controller_scales_the_axial_velocity_on_the_ramp_and_holds_on_stale_or_silence():
    limit = ForceLimit(0.25, 0.15, silence_s=0.05)
    with _controller(limit) as (ctl, scene, client):
        fb = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        seq = 0
        # no feedback yet: silence, the robot holds still
        st = _states_after(client, time.time_ns())
        assert all(s.velocity[2] == 0.0 for s in st) and ctl.held
        for level, mag in enumerate((0.05, 0.12, 0.17, 0.2, 0.23, 0.25, 0.3)):
            # a steady force: four tips 10 ms apart by their drill stamps (the predictor's slope is 0)
            for k in range(4):
                seq += 1
                fb.sendto(_fb(seq, mag, stamp=T0 + level * 10**9 + k * 10**7), ("127.0.0.1", ctl.port))
            want = V_AXIAL * ramp(mag, 0.15, 0.25)
            wait_until(lambda n=seq: ctl.last_feedback is not None and ctl.last_feedback.seq == n,
                       what="feedback heard")
            wait_until(lambda m=mag: scene.scale == pytest.approx(ramp(m, 0.15, 0.25)) and not scene.held,
                       what=f"scale at {mag} N")
            st = _states_after(client, time.time_ns())
            assert [s.velocity[2] for s in st] == pytest.approx([want] * 3, abs=1e-12), mag
            assert all(s.velocity[:2] == (0.0, 0.0) for s in st)
        assert st[-1].velocity[2] == 0.0  # at and above the limit
        # keep it fed below warn: moving at full admittance velocity
        seq += 1
        fb.sendto(_fb(seq, 0.05), ("127.0.0.1", ctl.port))
        wait_until(lambda: scene.scale == 1.0 and not scene.held, what="full speed again")
        # a stale alarm: still within one robot period of the datagram's arrival (median of five)
        delays = []
        for _ in range(5):
            seq += 1
            fb.sendto(_fb(seq, 0.05), ("127.0.0.1", ctl.port))
            wait_until(lambda: not scene.held, what="moving")
            seq += 1
            sent = time.monotonic()
            fb.sendto(_fb(seq, 0.05, "stale"), ("127.0.0.1", ctl.port))
            wait_until(lambda: scene.held, interval=0.0002, what="held after stale")
            delays.append(time.monotonic() - sent)
            st = _states_after(client, time.time_ns(), n=4)
            assert all(s.velocity[2] == 0.0 for s in st)
            assert len({s.position for s in st}) == 1  # the pose stays
        assert statistics.median(delays) <= PERIOD_S, delays
        # fed again, then silence: held after silence_s
        seq += 1
        fb.sendto(_fb(seq, 0.05), ("127.0.0.1", ctl.port))
        wait_until(lambda: not scene.held, what="moving after stale")
        wait_until(lambda: scene.held, timeout=1.0, what="held after silence")
        assert time.monotonic() - ctl.last_feedback_rx >= limit.silence_s
        st = _states_after(client, time.time_ns(), n=4)
        assert all(s.velocity[2] == 0.0 for s in st) and len({s.position for s in st}) == 1
        # malformed datagrams are counted and dropped; the controller goes on
        for junk in (b"FSDF" + b"\0" * 10, _fb(99, 0.1)[:-3], b"hello"):
            fb.sendto(junk, ("127.0.0.1", ctl.port))
        wait_until(lambda: ctl.feedback_malformed >= 3, what="junk counted")
        seq += 1
        fb.sendto(_fb(seq, 0.2), ("127.0.0.1", ctl.port))
        wait_until(lambda: scene.scale == pytest.approx(0.5) and not scene.held, what="feedback after junk")
        assert ctl.holds >= 7
        fb.close()


def test_controller_without_a_limit_ignores_feedback():
    with _controller(None) as (ctl, scene, client):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as fb:
            fb.sendto(_fb(1, 0.5, "stale"), ("127.0.0.1", ctl.port))
            wait_until(lambda: ctl.feedback == 1, what="feedback heard")
        st = _states_after(client, time.time_ns())
        assert [s.velocity[2] for s in st] == [V_AXIAL] * 3 and not ctl.held and ctl.holds == 0


# --- the rig scene's physics (virtual clock, the ideal profile) -------------------------------------


def _egg_point(limit: dict | None, *, hold_at: float | None = None, hold_s: float = 0.3):
    """Egg-point on a virtual clock with an ideal sensor fed back at once (the truth), every 2 ms."""
    now = [T0]
    scene = RigScene(RigModel(RigParams.from_config(None, "ideal"), seed=1), clock=lambda: now[0], epoch_ns=T0)
    opts: dict = {"speed": 2, "points": 4}
    if limit is not None:
        opts["force_limit"] = limit
    run = scene.start("egg-point", opts)
    t, rows = run.start_ns, []
    hold = None if hold_at is None else (run.start_ns + int(hold_at * 1e9), run.start_ns + int((hold_at + hold_s) * 1e9))
    while t < run.end_ns:
        now[0] = t
        tr = scene.truth(0, 0, t)
        mag = float(np.linalg.norm(tr.tip_force))
        phantom = scene.wrench("phantom", t)
        if limit is not None:
            held = hold is not None and hold[0] <= t < hold[1]
            scene.feedback(t, ramp(mag, limit["warn_n"], limit["limit_n"]), held)
        _, pose, vel = scene.robot_state(t)
        rows.append((t, mag, tr.contact, pose, vel, phantom, scene.wrench("wrist", t)))
        t += 2_000_000
    return run, rows


def test_rig_scene_limit_holds_the_tip_force_below_limit_n():
    limit = {"limit_n": 0.25, "warn_n": 0.15}
    _, off = _egg_point(None)
    run, on = _egg_point(limit)
    f_off, f_on = np.array([r[1] for r in off]), np.array([r[1] for r in on])
    assert f_off.max() > 0.3  # this seed's points: the limit bites
    assert f_on.max() <= 0.25 and np.sort(f_on)[-100:].mean() < 0.25
    assert (f_on <= f_off + 1e-12).all()
    # the phantom sees what the tip does; the wrist sees the surgeon's push the specimen no longer takes
    i = int(np.argmax(f_off - f_on))
    assert f_off[i] - f_on[i] > 0.05
    ph = lambda r: np.linalg.norm(np.array(r[5][:3]) - np.array(off[0][5][:3]))  # noqa: E731
    assert ph(on[i]) < ph(off[i])
    assert np.linalg.norm(np.array(on[i][6][:3]) - np.array(off[i][6][:3])) == pytest.approx(f_off[i] - f_on[i],
                                                                                              rel=0.05)
    # the tool is held back along its axis, no more than limit force / stiffness; back on plan after
    dpos = np.array([np.linalg.norm(np.array(a[3][:3]) - np.array(b[3][:3])) for a, b in zip(on, off, strict=True)])
    assert 0 < dpos.max() <= 0.35 / 2000.0
    assert dpos[-1] < 1e-9 and run.end_ns - run.start_ns == pytest.approx(off[-1][0] - off[0][0], abs=3e6)


def test_rig_scene_hold_stops_the_robot_and_the_run_ends_that_much_later():
    limit = {"limit_n": 5.0, "warn_n": 4.0}  # never reached: only the hold acts
    run_off, off = _egg_point(limit)
    run, on = _egg_point(limit, hold_at=1.0, hold_s=0.3)
    assert run.end_ns - run.start_ns == pytest.approx(run_off.end_ns - run_off.start_ns + 0.3e9, abs=3e6)
    t = np.array([r[0] for r in on]) - run.start_ns
    held = (t >= 1.0e9) & (t < 1.3e9)
    poses = np.array([r[3] for r in on])[held]
    assert np.ptp(poses, axis=0).max() < 1e-12  # still, at once
    assert np.abs(np.array([r[4] for r in on])[held]).max() == 0.0
    # after the hold the plan goes on where it stood: the same poses, 0.3 s later
    after = int(np.argmax(t >= 1.5e9))
    j = int(np.argmin(np.abs(np.array([r[0] for r in off]) - run_off.start_ns - (t[after] - 0.3e9))))
    assert np.array(on[after][3]) == pytest.approx(np.array(off[j][3]), abs=1e-6)


# --- the compensator -> controller path (real Zenoh, real UDP) -------------------------------------


def test_the_compensators_tip_reaches_the_controllers_wall(rig, tmp_path):  # noqa: F811
    art = make_art(0.3, 0.12)
    scene = ConstantScene(velocity=(0.0, 0.0, V_AXIAL, 0.0, 0.0), limit=ForceLimit())  # the compensator's levels
    with SimRobotController(scene, rate_hz=200) as ctl:
        r = rig(f"""  warn_n: 0.15
  limit_n: 0.25
  hysteresis_n: 0.02
robot:
  adapter: udp
  address: 127.0.0.1:{ctl.port}
  send_tip: true
""", artifact=art, rate_hz=200)
        for mag, want in ((0.1, 1.0), (0.2, 0.5), (0.3, 0.0)):
            f = (0.0, 0.0, mag)
            r.feeder.drill = reading(art, f)
            wait_until(lambda m=mag: ctl.last_feedback is not None and not ctl.last_feedback.keepalive
                       and ctl.last_feedback.magnitude == pytest.approx(m, abs=1e-3), timeout=5.0,
                       what=f"feedback at {mag} N")
            wait_until(lambda w=want: scene.scale == pytest.approx(w, abs=0.02) and not scene.held,
                       what=f"scale {want}")
            fb = ctl.last_feedback
            assert fb.warn_n == 0.15 and fb.limit_n == 0.25
            assert fb.state == ("ok" if mag < 0.15 else "warn" if mag < 0.25 else "limit")
        # the drill goes quiet: keepalives say stale after alarm_stale_s, the robot holds still
        r.feeder.drill_on.clear()
        wait_until(lambda: scene.held and ctl.last_feedback.keepalive and ctl.last_feedback.state == "stale",
                   timeout=3.0, what="held on the keepalive's stale")
        health: list[Health] = []
        r.session.declare_subscriber(Keys(r.cfg.session).health("compensator", "compensator"),
                                     lambda sample: health.append(Health.decode(sample.payload.to_bytes())))
        wait_until(lambda: health and health[-1].counters.get("tip_keepalives", 0) > 0, what="sender counters")
        c = health[-1].counters
        assert c["tip_sent"] > 0 and c["tip_send_errors"] == 0 and ctl.feedback_malformed == 0
