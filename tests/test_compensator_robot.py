"""`robot.send_tip: true`: the compensator (a real `fsd run compensator` subprocess, because
roslibpy's Twisted reactor is one per process) sends the tip wrench to a fake rosbridge server as a
CRTK measured_cf (geometry_msgs/WrenchStamped)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from fsd_common.calibration.artifact import save_artifact
from fsd_common.messages import Health, TipForce
from fsd_common.service import ServiceRuntime
from fsd_common.zsession import open_session
from tests.fake_rosbridge import FakeRosbridge
from tests.helpers import free_port, wait_until
from tests.test_compensator_service import Feeder, make_art, reading

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("drill_clock_behind_s", [0.0, 0.3])
def test_send_tip_reaches_the_robot_over_rosbridge(make_session, router, tmp_path, drill_clock_behind_s):
    """...and only a fresh one: with the drill bridge's host clock 0.3 s behind, every tip is older
    than 0.1 s when its turn comes, so none is sent (a stale force must not steer the robot), and
    `tip_too_old` in the compensator's health says so."""
    art = make_art(0.3, 0.12)
    path = save_artifact(art, tmp_path / "cal.fsdcal")
    fake = FakeRosbridge(port=free_port(), rate_hz=10).start()
    log_path = tmp_path / "compensator.log"
    try:
        cfg = make_session(f"""
robot:
  adapter: rosbridge
  host: 127.0.0.1
  port: {fake.port}
  send_tip: true
compensator:
  artifact: {path}
  send_tip_rate_hz: 50
""")
        router(cfg)
        with open(log_path, "wb") as logf, ServiceRuntime(cfg, "test-feeder", "feeder") as rt, \
                open_session(cfg) as s:
            proc = subprocess.Popen([sys.executable, "-m", "fsd_common.cli", "run", "compensator", "--config",
                                     cfg.path], cwd=REPO, stdout=logf, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, env={**os.environ, "PYTHONUNBUFFERED": "1"})
            feeder = Feeder(rt, rate_hz=500)
            try:
                feeder.sensor_clock_behind_ns = int(drill_clock_behind_s * 1e9)
                feeder.start()
                f = (0.1, -0.05, 0.3)
                feeder.drill = reading(art, f)
                tips: list[bytes] = []
                s.declare_subscriber(rt.keys.tip, lambda sample: tips.append(sample.payload.to_bytes()))
                topic = "/REMS/Research/tip/measured_cf"
                if drill_clock_behind_s:
                    health: list[Health] = []
                    s.declare_subscriber(rt.keys.health("compensator", "compensator"),
                                         lambda sample: health.append(Health.decode(sample.payload.to_bytes())))
                    wait_until(lambda: len(tips) >= 100 and health and health[-1].counters.get("tip_too_old", 0) >= 10,
                               timeout=15, what="tips computed and counted too old to send")
                    assert not [p for p in list(fake.published) if p[0] == topic], "a stale tip was sent"
                    assert health[-1].counters["tip_sent"] == 0
                else:
                    wait_until(lambda: len([p for p in list(fake.published) if p[0] == topic]) >= 10, timeout=15,
                               what=f"tip wrenches on {topic}")
                    assert fake.advertised[topic] == "geometry_msgs/WrenchStamped"
                    msg = [p for p in list(fake.published) if p[0] == topic][-1][1]
                    force = msg["wrench"]["force"]
                    assert (force["x"], force["y"], force["z"]) == pytest.approx(f, abs=1e-6)
                    assert msg["wrench"]["torque"] == {"x": 0.0, "y": 0.0, "z": 0.0}
                    assert msg["header"]["frame_id"] == "drill_tip" and msg["header"]["stamp"]["secs"] > 0
                    assert TipForce.decode(tips[-1]).calibration == art.id
                assert proc.poll() is None, log_path.read_text()
            finally:
                feeder.stop()  # before the runtime whose publishers it uses closes
                if proc.poll() is None:
                    proc.send_signal(signal.SIGTERM)
                try:
                    rc = proc.wait(timeout=8)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
                    pytest.fail(f"compensator did not stop within 8 s:\n{log_path.read_text()}")
            assert rc == 0, log_path.read_text()
    finally:
        fake.stop()
