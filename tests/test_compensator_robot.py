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
from fsd_common.messages import TipForce
from fsd_common.service import ServiceRuntime
from fsd_common.zsession import open_session
from tests.fake_rosbridge import FakeRosbridge
from tests.helpers import free_port, wait_until
from tests.test_compensator_service import Feeder, make_art, reading

REPO = Path(__file__).resolve().parents[1]


def test_send_tip_reaches_the_robot_over_rosbridge(make_session, router, tmp_path):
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
            try:
                feeder = Feeder(rt, rate_hz=500).start()
                f = (0.1, -0.05, 0.3)
                feeder.drill = reading(art, f)
                tips: list[bytes] = []
                s.declare_subscriber(rt.keys.tip, lambda sample: tips.append(sample.payload.to_bytes()))
                topic = "/REMS/Research/tip/measured_cf"
                wait_until(lambda: len([p for p in list(fake.published) if p[0] == topic]) >= 10, timeout=15,
                           what=f"tip wrenches on {topic}")
                assert fake.advertised[topic] == "geometry_msgs/WrenchStamped"
                msg = [p for p in list(fake.published) if p[0] == topic][-1][1]
                force = msg["wrench"]["force"]
                assert (force["x"], force["y"], force["z"]) == pytest.approx(f, abs=1e-6)
                assert msg["wrench"]["torque"] == {"x": 0.0, "y": 0.0, "z": 0.0}
                assert msg["header"]["frame_id"] == "drill_tip" and msg["header"]["stamp"]["secs"] > 0
                assert TipForce.decode(tips[-1]).calibration == art.id
                feeder.stop()
                assert proc.poll() is None, log_path.read_text()
            finally:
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
