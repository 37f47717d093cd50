"""The `rosbridge` robot adapter against a fake ROS 1 rosbridge server (tests/fake_rosbridge.py).

roslibpy's Twisted reactor cannot be restarted in a process, so the bridge runs as a real service
subprocess (`python -m fsd_common.cli run robot-bridge`), the way `fsd up` runs it; the router and
the fake rosbridge run in the test process, and the test reads measured_js and health over Zenoh.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from fsd_common.config import SessionConfig
from fsd_common.keys import Keys
from fsd_common.messages import JointState
from fsd_common.zsession import open_session
from services.robot_bridge.rosbridge import header_ns
from tests.fake_rosbridge import OPERATING_STATE_OLD, TRANSFORM_STAMPED, FakeRosbridge
from tests.helpers import RobotWatch, free_port, wait_until

REPO = Path(__file__).resolve().parents[1]
# the first milestone of each test includes the subprocess start (zenoh, numpy, Twisted imports): on a
# loaded 2-core CI box that alone took > 8 s; later steps are measured from data already flowing
STARTUP_S = 40.0
NAMES = ["x", "y", "z", "roll", "tilt"]


def quat_roll_tilt(roll: float, tilt: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of Rx(roll) @ Ry(tilt), as the Hamilton product qx ⊗ qy (independent of kinematics.py)."""
    sr, cr, st, ct = math.sin(roll / 2), math.cos(roll / 2), math.sin(tilt / 2), math.cos(tilt / 2)
    return (sr * ct, cr * st, sr * st, cr * ct)



@contextlib.contextmanager
def robot_bridge(cfg: SessionConfig, tmp_path: Path) -> Iterator[subprocess.Popen[bytes]]:
    """`fsd run robot-bridge` in a subprocess; on exit SIGTERM and require a clean exit (status 0)."""
    log_path = tmp_path / "robot-bridge.log"
    with open(log_path, "wb") as logf:
        proc = subprocess.Popen([sys.executable, "-m", "fsd_common.cli", "run", "robot-bridge", "--config", cfg.path],
                                cwd=REPO, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})
        try:
            yield proc
            assert proc.poll() is None, f"robot-bridge died:\n{log_path.read_text()}"
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
            try:
                rc = proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
                pytest.fail(f"robot-bridge did not stop within 20 s after SIGTERM:\n{log_path.read_text()}")
    assert rc == 0, f"robot-bridge exited with {rc}:\n{log_path.read_text()}"


def rosbridge_session(make_session: object, port: int, extra: str = "") -> SessionConfig:
    return make_session(extra=(f"robot:\n  adapter: rosbridge\n  host: 127.0.0.1\n  port: {port}\n"  # type: ignore[operator]
                               f"  rate_hz: 100\n  stale_after_s: 0.5\n{extra}"))


def near(js: JointState | None, expected: list[float], tol: float = 1e-9) -> bool:
    return js is not None and len(js.position) == 5 and all(abs(a - b) <= tol for a, b in zip(js.position, expected, strict=True))


def test_roll_tilt_from_measured_cp_quaternion_and_mm_to_m(make_session, router, tmp_path):
    fake = FakeRosbridge(port=free_port(), rate_hz=100).start()
    try:
        cfg = rosbridge_session(make_session, fake.port)
        router(cfg)
        with open_session(cfg) as s, robot_bridge(cfg, tmp_path):
            w = RobotWatch(s, Keys(cfg.session))
            pos_mm = (12.5, -3.0, 250.0)
            for roll, tilt in [(0.0, 0.0), (0.3, -0.2), (-1.1, 0.7), (2.5, -1.3), (0.0, 0.5), (-0.4, 0.0)]:
                fake.set_pose(pos_mm, quat_roll_tilt(roll, tilt))
                expected = [0.0125, -0.003, 0.25, roll, tilt]
                # (enabled is False until the first operating_state message: not known to be enabled)
                js = wait_until(lambda e=expected: (j := w.last_js()) is not None and near(j, e, 1e-9) and j.enabled
                                and j, timeout=STARTUP_S, what=f"measured_js with roll={roll} tilt={tilt}")
                assert list(js.name) == NAMES and list(js.velocity) == []
            # a non-unit quaternion is normalised; the stamp is the host receive time
            fake.set_pose(pos_mm, tuple(2.0 * q for q in quat_roll_tilt(0.2, 0.1)))
            js = wait_until(lambda: (j := w.last_js()) is not None and near(j, [0.0125, -0.003, 0.25, 0.2, 0.1], 1e-9)
                            and j, what="normalised quaternion")
            assert abs(js.stamp - time.time_ns()) < 2e9
            seqs = [j.seq for j in w.js[-20:]]
            assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
            # enabled follows operating_state
            fake.set_state("DISABLED")
            wait_until(lambda: (j := w.last_js()) is not None and j.enabled is False, what="enabled False")
            fake.set_state("ENABLED")
            wait_until(lambda: (j := w.last_js()) is not None and j.enabled is True, what="enabled True again")
            h = wait_until(lambda: w.health_where(lambda h: h.state == "ok"), what="health ok")
            assert h.counters["malformed"] == 0
        # the types were asked of rosapi and used for the subscriptions
        assert ("/rosapi/topic_type", {"topic": "/REMS/Research/measured_cp"}) in fake.service_calls
        assert ("/REMS/Research/measured_cp", "geometry_msgs/PoseStamped") in fake.subscribe_log
        assert ("/REMS/Research/operating_state", "crtk_msgs/OperatingState") in fake.subscribe_log
    finally:
        fake.stop()


def _hamilton(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float, float]:
    """a ⊗ b for (x, y, z, w) quaternions."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz)


def quat_of(roll: float, tilt: float, convention: str) -> tuple[float, float, float, float]:
    """(x, y, z, w) of Rx(roll) @ Ry(tilt) (roll-tilt) or Ry(tilt) @ Rx(roll) (tilt-roll), composed
    here from the two axis rotations (independent of kinematics.py)."""
    qx = (math.sin(roll / 2), 0.0, 0.0, math.cos(roll / 2))
    qy = (0.0, math.sin(tilt / 2), 0.0, math.cos(tilt / 2))
    return _hamilton(qx, qy) if convention == "roll-tilt" else _hamilton(qy, qx)


@pytest.mark.parametrize("convention", ["roll-tilt", "tilt-roll"])
def test_roll_tilt_and_the_convention_warning_follow_the_sessions_convention(make_session, router, tmp_path,
                                                                              convention):
    """With `rig.roll_tilt_convention` set, poses composed that way give their roll and tilt back with
    no `off_convention` and no warning; a pose composed the other way is counted and warned about once,
    the warning naming the session's form."""
    other = "tilt-roll" if convention == "roll-tilt" else "roll-tilt"
    form = {"roll-tilt": "Rx(roll) @ Ry(tilt)", "tilt-roll": "Ry(tilt) @ Rx(roll)"}
    fake = FakeRosbridge(port=free_port(), rate_hz=100).start()
    try:
        cfg = rosbridge_session(make_session, fake.port,
                                extra=f"rig:\n  tip_offset_m: 0.12\n  roll_tilt_convention: {convention}\n")
        router(cfg)
        with open_session(cfg) as s, robot_bridge(cfg, tmp_path):
            w = RobotWatch(s, Keys(cfg.session))
            for roll, tilt in [(0.3, -0.2), (-1.1, 0.7), (0.6, 0.9)]:
                fake.set_pose((0.0, 0.0, 100.0), quat_of(roll, tilt, convention))
                wait_until(lambda e=[0.0, 0.0, 0.1, roll, tilt]: near(w.last_js(), e, 1e-9), timeout=STARTUP_S,
                           what=f"{convention} pose roll={roll} tilt={tilt}")
            n = w.count()
            wait_until(lambda: w.count() > n + 20, what="more poses of the session's form")
            h = wait_until(lambda: w.health_where(lambda h: h.counters.get("samples", 0) > n + 20),
                           what="health after them")
            assert h.counters["off_convention"] == 0
            assert "orientation is not" not in (tmp_path / "robot-bridge.log").read_text()
            # the same angles composed the other way: not of the session's form
            fake.set_pose((0.0, 0.0, 100.0), quat_of(0.6, 0.9, other))
            wait_until(lambda: w.health_where(lambda h: h.counters.get("off_convention", 0) > 5),
                       what="off_convention counted")
            log_text = wait_until(lambda: (t := (tmp_path / "robot-bridge.log").read_text()) and
                                  "orientation is not" in t and t, what="the convention warning")
            assert f"orientation is not {form[convention]}" in log_text
            assert f"rig.roll_tilt_convention is {convention}" in log_text
            assert log_text.count("orientation is not") == 1
    finally:
        fake.stop()


def test_transform_stamped_old_crtk_state_and_joint_state_roll_tilt(make_session, router, tmp_path):
    fake = FakeRosbridge(port=free_port(), rate_hz=100, pose_type=TRANSFORM_STAMPED, state_type=OPERATING_STATE_OLD,
                         joint_names=("yaw", "roll", "tilt")).start()
    try:
        cfg = rosbridge_session(make_session, fake.port)
        router(cfg)
        fake.set_pose((1.0, 2.0, 3.0), quat_roll_tilt(0.05, 0.05))
        fake.set_joints((0.9, 0.4, -0.1))
        with open_session(cfg) as s, robot_bridge(cfg, tmp_path):
            w = RobotWatch(s, Keys(cfg.session))
            # roll and tilt come from measured_js (by joint name) when it is published, x y z from the pose
            wait_until(lambda: near(j := w.last_js(), [0.001, 0.002, 0.003, 0.4, -0.1], 1e-12) and j.enabled,
                       timeout=STARTUP_S, what="roll/tilt from measured_js, enabled from crtk_msgs/operating_state")
            h = wait_until(lambda: w.health_where(lambda h: h.counters.get("js_samples", 0) > 0), what="js counted")
            assert h.counters["wrong_type"] == 0
        assert ("/REMS/Research/measured_cp", TRANSFORM_STAMPED) in fake.subscribe_log
        assert ("/REMS/Research/operating_state", OPERATING_STATE_OLD) in fake.subscribe_log
        assert ("/REMS/Research/measured_js", "sensor_msgs/JointState") in fake.subscribe_log
    finally:
        fake.stop()


def test_reconnects_after_rosbridge_restart_and_staleness_shows_in_health(make_session, router, tmp_path):
    fake = FakeRosbridge(port=free_port(), rate_hz=100)
    try:
        cfg = rosbridge_session(make_session, fake.port)
        router(cfg)
        with open_session(cfg) as s, robot_bridge(cfg, tmp_path):
            w = RobotWatch(s, Keys(cfg.session))
            # the bridge starts before rosbridge (robot PC still booting): error with the reason, then data
            wait_until(lambda: w.health_where(lambda h: h.state == "error" and "cannot connect" in h.last_error),
                       timeout=STARTUP_S, what="cannot-connect health")
            fake.start()
            wait_until(lambda: w.count() >= 20, timeout=10, what="first states")
            wait_until(lambda: w.health_where(lambda h: h.state == "ok"), what="health ok")
            # the robot stops publishing but the connection stays: only the watchdog can tell
            fake.set_streaming(False)
            h = wait_until(lambda: w.health_where(lambda h: h.state == "error" and "measured_cp" in h.last_error),
                           timeout=8, what="stale health while connected")
            assert h.counters["stale_events"] >= 1
            fake.set_streaming(True)
            wait_until(lambda: w.health_where(lambda h: h.state != "error" and h.last_error == ""), timeout=8,
                       what="health recovers, last_error cleared")
            # rosbridge goes away: error with the reason, then data resumes after a restart on the same port
            fake.stop()
            h = wait_until(lambda: w.health_where(lambda h: h.state == "error" and "lost" in h.last_error),
                           timeout=8, what="connection-lost health")
            assert h.counters["disconnects"] >= 1
            n = w.count()
            fake.start()
            wait_until(lambda: w.count() >= n + 20, timeout=10, what="data after the restart")
            h = wait_until(lambda: w.health_where(lambda h: h.counters["reconnects"] >= 1 and h.state != "error"),
                           timeout=8, what="reconnect counted")
            assert fake.connections >= 2
    finally:
        fake.stop()


def test_malformed_messages_are_counted_not_fatal_and_no_rosapi_falls_back(make_session, router, tmp_path):
    fake = FakeRosbridge(port=free_port(), rate_hz=50, rosapi=False).start()
    try:
        cfg = rosbridge_session(make_session, fake.port)
        router(cfg)
        with open_session(cfg) as s, robot_bridge(cfg, tmp_path):
            w = RobotWatch(s, Keys(cfg.session))
            # without rosapi the default types are used: data still flows
            wait_until(lambda: w.count() >= 10, timeout=STARTUP_S, what="states without rosapi")
            bad = [
                {"header": {}, "pose": {"position": {"x": None, "y": 0, "z": 0},  # NaN travels as null
                                        "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}},
                {"header": {}, "pose": {"position": {"x": 0, "y": 0, "z": 0}}},  # no orientation
                {"header": {}, "pose": {"position": {"x": 0, "y": 0, "z": 0},
                                        "orientation": {"x": 0, "y": 0, "z": 0, "w": 0}}},  # zero quaternion
                {"header": {}, "pose": {"position": {"x": "1", "y": 0, "z": 0},
                                        "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}},  # a string
                "junk",
                [1, 2, 3],
            ]
            for msg in bad:
                fake.inject_msg("measured_cp", msg)
            fake.inject_msg("operating_state", {"header": {}, "state": 3})
            fake.inject("this is not json {")  # roslibpy itself drops it (logged); must not hurt the bridge
            fake.inject({"op": "no_such_op"})
            h = wait_until(lambda: w.health_where(lambda h: h.counters["malformed"] >= len(bad) + 1), timeout=10,
                           what="malformed counted")
            assert "malformed /REMS/Research/" in h.last_error
            assert h.counters["type_lookup_failures"] >= 1
            n = w.count()
            wait_until(lambda: w.count() >= n + 10, what="states keep coming")
            assert all(math.isfinite(v) for j in w.js for v in j.position)
    finally:
        fake.stop()


def test_wrong_topic_type_is_reported(make_session, router, tmp_path):
    fake = FakeRosbridge(port=free_port(), rate_hz=50, pose_type="geometry_msgs/PointStamped").start()
    try:
        cfg = rosbridge_session(make_session, fake.port)
        router(cfg)
        with open_session(cfg) as s, robot_bridge(cfg, tmp_path):
            w = RobotWatch(s, Keys(cfg.session))
            h = wait_until(lambda: w.health_where(lambda h: "PointStamped" in h.last_error), timeout=STARTUP_S,
                           what="wrong type in last_error")
            assert h.state == "error" and h.counters["wrong_type"] >= 1
            assert w.count() == 0
            # and it stops cleanly (exit 0, checked by robot_bridge) while rosbridge is gone
            fake.stop()
            wait_until(lambda: w.health_where(lambda h: "lost" in h.last_error), timeout=8, what="connection lost")
    finally:
        fake.stop()


RAMP_M = 1e-5  # the fake moves x by 0.01 mm a message: a state's x says which message it came from


def _stamp_errors_ms(w: RobotWatch, fake: FakeRosbridge, after_seq: int) -> dict[int, float]:
    """Per message (by seq) after `after_seq`: its state's stamp minus the host time it was made, ms."""
    with w.lock:
        js = list(w.js)
    errors = {}
    for j in js:
        seq = round(j.position[0] / RAMP_M)
        if seq > after_seq and seq in fake.made_ns:
            errors[seq] = (j.stamp - fake.made_ns[seq]) / 1e6
    return errors


@contextlib.contextmanager
def watched_bridge(fake: FakeRosbridge, make_session: object, router: object, tmp_path: Path) -> Iterator[RobotWatch]:
    """`fake` started, a session on it with its router, the bridge subprocess, and a watch of what it
    publishes; the fake stopped after."""
    fake.start()
    try:
        cfg = rosbridge_session(make_session, fake.port)
        router(cfg)  # type: ignore[operator]
        with open_session(cfg) as s, robot_bridge(cfg, tmp_path):
            yield RobotWatch(s, Keys(cfg.session))
    finally:
        fake.stop()


def _hold_burst(fake: FakeRosbridge, w, hold_s: float = 0.2, after: int = 50):
    """Hold the fake's messages back for `hold_s` (then they go out at once); wait for `after` more
    states and a health that counts them. (host time the hold started, that health)."""
    hold_start = time.time_ns()
    fake.hold(hold_s)
    time.sleep(hold_s)
    n = w.count()
    wait_until(lambda: w.count() >= n + after, timeout=10, what="states after the hold")
    h = wait_until(lambda: w.health_where(lambda h: h.counters["samples"] >= n + after), timeout=5,
                   what="health after the hold")
    return hold_start, h


def test_a_held_burst_keeps_the_robots_spacing_on_the_host_clock(make_session, router, tmp_path):
    """rosbridge (or the network) holds the robot's poses for 0.2 s and delivers them at once. Their
    stamps are the poses' header.stamp, on a robot clock an hour off the host's, moved onto the host
    clock: each lies within a few ms of when the robot made it. Stamped on receipt, the burst would
    share one time, up to 0.2 s late, and a moving tool would pair with stale poses."""
    fake = FakeRosbridge(port=free_port(), rate_hz=100, clock_offset_s=-3600.0, ramp_mm=RAMP_M * 1e3)
    with watched_bridge(fake, make_session, router, tmp_path) as w:
        wait_until(lambda: w.count() >= 100, timeout=STARTUP_S, what="100 states")
        settled = max(fake.made_ns)  # the pin has seen a second of states by now
        hold_start, h = _hold_burst(fake, w)
    errors = _stamp_errors_ms(w, fake, settled)
    held = [q for q, t in fake.made_ns.items() if hold_start <= t <= hold_start + 150_000_000]
    assert len(held) >= 10 and all(q in errors for q in held), "the test must hold poses back"
    worst = max(errors.items(), key=lambda kv: abs(kv[1]))
    assert all(-1.0 <= e <= 10.0 for e in errors.values()), f"stamp minus made, worst (seq, ms): {worst}"
    assert h.counters["unstamped"] == 0 and h.counters["clock_resets"] == 0


def test_each_pose_of_a_held_burst_takes_the_joint_state_of_its_own_time(make_session, router, tmp_path):
    """measured_cp and measured_js held back together and delivered at once: each pose takes roll and
    tilt from the joint state nearest its header.stamp (here 1 ms behind the pose's), not from the
    burst's newest, which would give every pose of the burst the joints of its end."""
    ramp = 1e-4  # rad per message: a state's roll says which joint state it came from
    fake = FakeRosbridge(port=free_port(), rate_hz=100, clock_offset_s=-3600.0, ramp_mm=RAMP_M * 1e3,
                         joint_names=("roll", "tilt"), joint_ramp_rad=ramp, js_lag_s=0.001)
    fake.set_joints((0.1, -0.2))
    with watched_bridge(fake, make_session, router, tmp_path) as w:
        wait_until(lambda: w.count() >= 100, timeout=STARTUP_S, what="100 states")
        hold_start, h = _hold_burst(fake, w)
    with w.lock:
        states = list(w.js)
    joints_of = {round(j.position[0] / RAMP_M): (j.position[3], j.position[4]) for j in states}
    held = [q for q, t in fake.made_ns.items() if hold_start <= t <= hold_start + 150_000_000 and q in joints_of]
    assert len(held) >= 10, "the test must hold poses back"
    # poses that came before the first joint state (subscriptions are made one by one) take roll and
    # tilt from their own quaternion, (0, 0); from the first joint state on, every pose has its own
    first = min(q for q, (roll, _) in joints_of.items() if roll != 0.0)
    off = {q: round((joints_of[q][0] - 0.1) / ramp) - q for q in joints_of if q >= first}
    wrong = {q: d for q, d in off.items() if d}
    # the held burst must pair exactly; in steady flow a pose waits at most JS_WAIT_S for its joint
    # state, so a stalled reactor may rarely leave one with the previous one
    assert not {q: d for q, d in wrong.items() if q in held}, f"held poses paired with another message's " \
        f"joints (seq: off by): {wrong}"
    assert len(wrong) <= max(1, len(off) // 100) and all(d == -1 for d in wrong.values()), \
        f"poses paired with another message's joints (seq: off by): {wrong}"
    assert all(abs(joints_of[q][1] - (-0.2 + ramp * q)) < ramp / 10 for q in held)
    assert h.counters["js_samples"] >= h.counters["samples"] - 5


def test_poses_without_a_header_stamp_are_stamped_on_receipt_and_counted(make_session, router, tmp_path):
    """Publishers that never fill header.stamp send zero: such a pose takes the time it arrived."""
    fake = FakeRosbridge(port=free_port(), rate_hz=100, header_stamps=False, ramp_mm=RAMP_M * 1e3)
    with watched_bridge(fake, make_session, router, tmp_path) as w:
        wait_until(lambda: w.count() >= 50, timeout=STARTUP_S, what="50 states")
        h = wait_until(lambda: w.health_where(lambda h: h.counters["samples"] >= 50), timeout=5, what="health")
    errors = _stamp_errors_ms(w, fake, 0)
    assert h.counters["unstamped"] == h.counters["samples"] >= 50
    # on the host clock, after the pose was made (never the zero header's 1970)
    assert len(errors) >= 50 and all(0 <= e < 1000 for e in errors.values())


@given(st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=5),
                 st.lists(st.integers(), max_size=3),
                 st.dictionaries(st.sampled_from(["secs", "nsecs", "sec", "nanosec", "x"]),
                                 st.one_of(st.integers(-2, 2**63), st.floats(), st.text(max_size=3), st.booleans(),
                                           st.none()),
                                 max_size=4)))
def test_header_stamp_is_a_time_or_zero_never_an_error(stamp):
    """Whatever a robot puts in header.stamp, the adapter reads a time only from whole, non-negative
    seconds and nanoseconds below one second (ROS 1 or ROS 2 names); anything else is 0."""
    ns = header_ns({"header": {"stamp": stamp}})
    ok = None
    if isinstance(stamp, dict):
        pair = (stamp.get("secs"), stamp.get("nsecs")) if "secs" in stamp else (stamp.get("sec"), stamp.get("nanosec"))
        if all(type(v) is int for v in pair) and pair[0] >= 0 and 0 <= pair[1] < 10**9:
            ok = pair[0] * 10**9 + pair[1]
    assert ns == (ok or 0)


def test_header_stamp_of_ros1_and_ros2_messages():
    assert header_ns({"header": {"stamp": {"secs": 3, "nsecs": 5}}}) == 3_000_000_005
    assert header_ns({"header": {"stamp": {"sec": 3, "nanosec": 5}}}) == 3_000_000_005
    assert header_ns({"header": {}}) == header_ns({}) == header_ns("junk") == 0
