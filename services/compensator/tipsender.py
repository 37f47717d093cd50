"""`robot.send_tip: true`: the newest tip wrench to the robot as a CRTK measured_cf over rosbridge.

The worker only stores the newest (stamp, force) in `latest` (one reference assignment); this
thread sends it at `send_tip_rate_hz` as geometry_msgs/WrenchStamped on
`<robot.namespace>/<send_tip_topic>`. Nothing is sent while disconnected (roslibpy would queue and
burst it on reconnect: a burst of old forces is worse than none) and nothing older than
`max_age_s` is sent. Twisted's reactor is one per process, so `close()` closes this connection and
never terminates the reactor (another Ros in the process would die with it).
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

from services.compensator.config import Settings

log = logging.getLogger(__name__)


def wrench_stamped(stamp_ns: int, seq: int, force: tuple[float, float, float], frame_id: str) -> dict[str, Any]:
    """A ROS 1 geometry_msgs/WrenchStamped as rosbridge JSON (a point force: zero torque at the tip)."""
    return {
        "header": {"seq": seq, "stamp": {"secs": stamp_ns // 1_000_000_000, "nsecs": stamp_ns % 1_000_000_000},
                   "frame_id": frame_id},
        "wrench": {"force": {"x": force[0], "y": force[1], "z": force[2]},
                   "torque": {"x": 0.0, "y": 0.0, "z": 0.0}},
    }


class TipSender:
    def __init__(self, s: Settings, stop: threading.Event, *, max_age_s: float = 0.1,
                 frame_id: str = "drill_tip") -> None:
        robot = s.robot
        self.host = str(robot.get("host", "127.0.0.1"))
        self.port = int(robot.get("port", 9090))
        ns = str(robot.get("namespace", "")).rstrip("/")
        self.topic_name = f"{ns}/{s.send_tip_topic.lstrip('/')}"
        self.period = 1.0 / s.send_tip_rate_hz
        self.max_age_ns = int(max_age_s * 1e9)
        self.frame_id = frame_id
        self.stop = stop
        self.latest: tuple[int, tuple[float, float, float]] | None = None
        self.sent = 0
        self.skipped_disconnected = 0
        self.too_old = 0  # tips older than max_age_s when their turn came (a drill host clock behind ours?)
        self._ros: Any = None
        self._thread = threading.Thread(target=self._run, name="compensator-send-tip", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def offer(self, stamp_ns: int, force: tuple[float, float, float], magnitude: float,
              flags: list[str]) -> None:
        """The worker's newest tip (called on the worker thread for every tip or batch: keep it cheap)."""
        self.latest = (stamp_ns, force)

    def counters(self) -> dict[str, int]:
        return {"tip_sent": self.sent, "tip_not_connected": self.skipped_disconnected, "tip_too_old": self.too_old}

    def _run(self) -> None:
        import roslibpy
        from roslibpy.comm import select_factory  # no stubs: Any (pyproject [tool.mypy])

        factory_cls = select_factory("twisted")
        factory_cls.set_initial_delay(0.5)
        factory_cls.set_max_delay(2.0)
        ros = roslibpy.Ros(self.host, self.port, transport="twisted")
        ros.factory.noisy = False
        self._ros = ros
        try:
            ros.run(timeout=2.0)
        except Exception as exc:  # keeps retrying in the background
            log.warning("send_tip: rosbridge at %s:%d not reachable yet (%s)", self.host, self.port, exc)
        topic = roslibpy.Topic(ros, self.topic_name, "geometry_msgs/WrenchStamped")
        advertised = False
        last_stamp = 0
        seq = 0
        next_t = time.monotonic()
        while not self.stop.is_set():
            next_t += self.period
            latest = self.latest
            if latest is not None and latest[0] != last_stamp:
                if not ros.is_connected:
                    self.skipped_disconnected += 1
                    advertised = False
                elif time.time_ns() - latest[0] <= self.max_age_ns:
                    if not advertised:
                        topic.advertise()
                        advertised = True
                    seq += 1
                    topic.publish(roslibpy.Message(wrench_stamped(latest[0], seq, latest[1], self.frame_id)))
                    self.sent += 1
                    last_stamp = latest[0]
                else:  # never sent: a stale force must not steer the robot; counted once per tip
                    self.too_old += 1
                    last_stamp = latest[0]
                    if self.too_old == 1:
                        log.warning("send_tip: a tip %.0f ms old was not sent (max %.0f ms): is the drill bridge "
                                    "host's clock behind this one's?", (time.time_ns() - latest[0]) / 1e6,
                                    self.max_age_ns / 1e6)
            delay = next_t - time.monotonic()
            if delay < 0:
                next_t = time.monotonic()
                delay = 0.0
            self.stop.wait(delay)

    def close(self) -> None:
        self._thread.join(timeout=1.0)
        ros = self._ros
        if ros is not None:
            try:
                ros.close()
            except Exception as exc:
                log.debug("send_tip close: %s", exc)
