"""`robot.send_tip`'s transports (issue 27): which one a session gets, and the rosbridge alarm topic
beside the tip wrench (a real `fsd run compensator` subprocess: roslibpy's reactor is one per
process; a fake rosbridge that speaks the real protocol)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from fsd_common.calibration.artifact import save_artifact
from fsd_common.errors import ConfigError
from fsd_common.service import ServiceRuntime
from services.compensator.config import Settings
from tests.fake_rosbridge import FakeRosbridge
from tests.helpers import free_port, wait_until
from tests.test_compensator_service import Feeder, make_art, reading

REPO = Path(__file__).resolve().parents[1]


def test_send_tip_transport_follows_the_robot_adapter(make_session):
    udp = Settings.from_config(make_session("robot:\n  adapter: udp\n  address: 127.0.0.1:4000\n  send_tip: true\n"))
    assert (udp.send_tip, udp.send_tip_transport, udp.send_tip_address) == (True, "udp", "127.0.0.1:4000")
    ros = Settings.from_config(make_session("robot:\n  adapter: rosbridge\n  send_tip: true\n", name="r"))
    assert ros.send_tip_transport == "rosbridge"
    both = Settings.from_config(make_session(
        "robot:\n  adapter: rosbridge\n  send_tip: true\ncompensator:\n  send_tip_transport: udp\n"
        "  send_tip_address: 10.0.0.2:5005\n", name="b"))
    assert (both.send_tip_transport, both.send_tip_address) == ("udp", "10.0.0.2:5005")
    with pytest.raises(ConfigError, match="send_tip_address"):
        Settings.from_config(make_session("robot:\n  adapter: rosbridge\n  send_tip: true\ncompensator:\n"
                                          "  send_tip_transport: udp\n", name="n"))
    with pytest.raises(ConfigError, match="send_tip_transport"):
        make_session("compensator:\n  send_tip_transport: carrier-pigeon\n", name="x")


def test_send_tip_over_rosbridge_also_publishes_the_alarm(make_session, router, tmp_path):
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
  warn_n: 0.2
  limit_n: 0.4
  hysteresis_n: 0.02
""")
        router(cfg)
        with open(log_path, "wb") as logf, ServiceRuntime(cfg, "test-feeder", "feeder") as rt:
            proc = subprocess.Popen([sys.executable, "-m", "fsd_common.cli", "run", "compensator", "--config",
                                     cfg.path], cwd=REPO, stdout=logf, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, env={**os.environ, "PYTHONUNBUFFERED": "1"})
            feeder = Feeder(rt, rate_hz=500)
            alarm = "/REMS/Research/tip/alarm"
            states = lambda: [m["data"] for t, m in list(fake.published) if t == alarm]  # noqa: E731
            try:
                feeder.start()
                feeder.drill = reading(art, (0.0, 0.0, 0.3))
                wait_until(lambda: states() and states()[-1] == "warn", timeout=15, what="warn on tip/alarm")
                assert fake.advertised[alarm] == "std_msgs/String"
                feeder.drill = reading(art, (0.0, 0.0, 0.5))
                wait_until(lambda: states()[-1] == "limit", timeout=5, what="limit on tip/alarm")
                feeder.drill_on.clear()  # no fresh tip: stale, every period
                wait_until(lambda: states()[-3:] == ["stale"] * 3, timeout=5, what="stale on tip/alarm")
                assert proc.poll() is None, log_path.read_text()
            finally:
                feeder.stop()
                if proc.poll() is None:
                    proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout=8)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
    finally:
        fake.stop()
