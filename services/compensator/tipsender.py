"""`robot.send_tip: true`: the newest tip force and its alarm state to the robot controller.

Two transports (`compensator.send_tip_transport`, auto = the robot adapter's):

- `udp` (fsd's own controller protocol, the simulated controller): `offer` sends one feedback
  datagram (fsd_common/robot_udp.py, docs/robot.md §2) at once from the worker thread: a
  non-blocking sendto of 76 bytes, a few µs. While no tip comes, a keepalive datagram goes at
  `alarm_rate_hz` carrying the newest state (`stale` once no tip came for `alarm_stale_s`), so the
  controller can tell silence from "no force". A tip older than `max_age_s` when offered goes as
  `stale` (a stale force must not steer the robot) and counts `tip_too_old`.
- `rosbridge` (the REMS): the worker only stores the newest (stamp, force, state) in `latest` (one
  reference assignment); this thread sends it at `send_tip_rate_hz` as geometry_msgs/WrenchStamped on
  `<robot.namespace>/<send_tip_topic>`, and the alarm state as std_msgs/String on
  `<robot.namespace>/<send_tip_alarm_topic>` (every period, `stale` while no fresh tip comes).
  Nothing is sent while disconnected (roslibpy would queue and burst it on reconnect: a burst of old
  forces is worse than none) and no wrench older than `max_age_s` is sent. Twisted's reactor is one
  per process, so `close()` closes this connection and never terminates the reactor (another Ros in
  the process would die with it).

The alarm state is computed here with the compensator's own levels (`warn_n`, `limit_n`,
`hysteresis_n`: services/compensator/alarm.py ForceAlarm), so the robot's wall and the surgeon's
alarm agree.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from typing import Any

from fsd_common import robot_udp
from fsd_common.config import parse_host_port
from services.compensator.alarm import STALE, ForceAlarm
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
        self.transport = s.send_tip_transport
        self.host = str(robot.get("host", "127.0.0.1"))
        self.port = int(robot.get("port", 9090))
        ns = str(robot.get("namespace", "")).rstrip("/")
        self.topic_name = f"{ns}/{s.send_tip_topic.lstrip('/')}"
        self.alarm_topic_name = f"{ns}/{s.send_tip_alarm_topic.lstrip('/')}" if s.send_tip_alarm_topic else ""
        self.period = 1.0 / s.send_tip_rate_hz
        self.max_age_ns = int(max_age_s * 1e9)
        self.frame_id = frame_id
        self.stop = stop
        self.alarm = ForceAlarm(s.warn_n, s.limit_n, s.hysteresis_n)
        self.alarm_period = 1.0 / s.alarm_rate_hz
        self.alarm_stale_ns = s.alarm_stale_ns
        self.latest: tuple[int, tuple[float, float, float], float, str] | None = None
        self.sent = 0
        self.keepalives = 0
        self.send_errors = 0
        self.skipped_disconnected = 0
        self.too_old = 0  # tips older than max_age_s when their turn came (a drill host clock behind ours?)
        self._ros: Any = None
        self._sock: socket.socket | None = None
        self._dest: tuple[str, int] = ("127.0.0.1", 0)
        self._seq = 0
        self._last_tx = 0.0          # monotonic s of the last datagram (udp)
        self._last_tip_ns = 0        # host clock when the newest tip was offered (udp)
        self._lock = threading.Lock()
        if self.transport == "udp":
            self._dest = parse_host_port(s.send_tip_address)
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.setblocking(False)
            self._sock = sock
        target = self._run_udp if self.transport == "udp" else self._run
        self._thread = threading.Thread(target=target, name="compensator-send-tip", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def offer(self, stamp_ns: int, force: tuple[float, float, float], magnitude: float,
              flags: list[str]) -> None:
        """The worker's newest tip (called on the worker thread for every tip or batch: keep it cheap)."""
        state = self.alarm.update(magnitude, flags)
        if self._sock is None:
            self.latest = (stamp_ns, force, magnitude, state)
            return
        now = time.time_ns()
        if now - stamp_ns > self.max_age_ns:  # sent, but as stale: the controller must not act on it
            self.too_old += 1
            state = STALE
            if self.too_old == 1:
                log.warning("send_tip: a tip %.0f ms old went as stale (max %.0f ms): is the drill bridge "
                            "host's clock behind this one's?", (now - stamp_ns) / 1e6, self.max_age_ns / 1e6)
        self.latest = (stamp_ns, force, magnitude, state)
        self._last_tip_ns = now
        self._send(stamp_ns, force, magnitude, state, keepalive=False, now=now)

    def counters(self) -> dict[str, int]:
        out = {"tip_sent": self.sent, "tip_not_connected": self.skipped_disconnected, "tip_too_old": self.too_old}
        if self.transport == "udp":
            out |= {"tip_keepalives": self.keepalives, "tip_send_errors": self.send_errors}
        return out

    # --- udp --------------------------------------------------------------------------------------

    def _send(self, stamp_ns: int, force: tuple[float, float, float], magnitude: float, state: str, *,
              keepalive: bool, now: int) -> None:
        sock = self._sock
        if sock is None:
            return
        with self._lock:
            self._seq += 1
            data = robot_udp.encode_feedback(robot_udp.Feedback(
                self._seq, stamp_ns, now, state, force, magnitude, self.alarm.warn_n, self.alarm.limit_n,
                keepalive=keepalive))
            try:
                sock.sendto(data, self._dest)
            except OSError as exc:  # full buffer, refused (no controller yet): counted, never raised
                self.send_errors += 1
                if self.send_errors == 1:
                    log.warning("send_tip: feedback to %s:%d: %s", *self._dest, exc.strerror or exc)
                return
            self._last_tx = time.monotonic()
            if keepalive:
                self.keepalives += 1
            else:
                self.sent += 1

    def _run_udp(self) -> None:
        """Keepalive: the newest state at the alarm rate while no tip comes (stale once none came for
        alarm_stale_s, or none ever), so the controller can tell silence from "no force"."""
        wait = self.alarm_period
        while not self.stop.wait(wait):
            idle = time.monotonic() - self._last_tx
            if idle < self.alarm_period:  # a datagram went meanwhile: wake when its period is up
                wait = max(self.alarm_period - idle, 0.001)
                continue
            wait = self.alarm_period
            now = time.time_ns()
            latest = self.latest
            if latest is None or now - self._last_tip_ns > self.alarm_stale_ns:
                stamp, force, mag = (latest[0], latest[1], latest[2]) if latest else (0, (0.0, 0.0, 0.0), 0.0)
                self._send(stamp, force, mag, STALE, keepalive=True, now=now)
            else:
                self._send(latest[0], latest[1], latest[2], latest[3], keepalive=True, now=now)

    # --- rosbridge --------------------------------------------------------------------------------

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
        alarm_topic = roslibpy.Topic(ros, self.alarm_topic_name, "std_msgs/String") if self.alarm_topic_name else None
        advertised = False
        last_stamp = 0
        seq = 0
        next_t = time.monotonic()
        while not self.stop.is_set():
            next_t += self.period
            latest = self.latest
            connected = ros.is_connected
            if not connected:
                advertised = False
            elif not advertised:
                topic.advertise()
                if alarm_topic is not None:
                    alarm_topic.advertise()
                advertised = True
            fresh = latest is not None and time.time_ns() - latest[0] <= self.max_age_ns
            if latest is not None and latest[0] != last_stamp:
                if not connected:
                    self.skipped_disconnected += 1
                elif fresh:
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
            if alarm_topic is not None and connected:  # every period: silence on it means failure
                alarm_topic.publish(roslibpy.Message({"data": latest[3] if latest is not None and fresh else STALE}))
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
        if self._sock is not None:
            self._sock.close()
