"""`udp` adapter: asks the controller to stream (fsd_common/robot_udp.py) and keeps it alive."""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from typing import Any

from fsd_common import robot_udp
from fsd_common.config import parse_host_port
from fsd_common.errors import ProtocolError
from fsd_common.timebase import ClockPin


class Adapter:
    def __init__(self, robot: dict[str, Any], sink: Any, stop: threading.Event) -> None:
        self.host, self.port = parse_host_port(robot["address"])
        self.sink = sink
        self.stop = stop
        sink.counters.extra.update(clock_resets=0, unstamped=0)

    def _outage_check(self, now: float, last_rx: float, outage: bool) -> None:
        """Count one outage (more than 1 s without state) in `reconnects`."""
        if now - last_rx > 1.0 and not outage:
            self.sink.counters.reconnects += 1

    def run(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.connect((self.host, self.port))
        sock.settimeout(0.1)
        c = self.sink.counters
        last_start = 0.0
        last_rx = time.monotonic()
        outage = False
        pin = ClockPin()
        try:
            while not self.stop.is_set():
                now = time.monotonic()
                if now - last_start >= robot_udp.KEEPALIVE_S:
                    try:
                        sock.send(robot_udp.encode_request(robot_udp.CMD_START))
                    except OSError as exc:
                        c.last_error = f"send to {self.host}:{self.port}: {exc.strerror or exc}"
                    last_start = now
                try:
                    data = sock.recv(2048)
                except TimeoutError:
                    self._outage_check(now, last_rx, outage)
                    outage = outage or now - last_rx > 1.0
                    continue
                except OSError as exc:  # refused / host unreachable while the controller is down
                    c.last_error = f"{self.host}:{self.port}: {exc.strerror or exc}"
                    self._outage_check(now, last_rx, outage)
                    outage = outage or now - last_rx > 1.0
                    self.stop.wait(0.05)
                    continue
                try:
                    st = robot_udp.decode_state(data)
                    if len(st.position) != len(robot_udp.JOINT_NAMES):  # the compensator needs all five
                        raise ProtocolError(f"robot state with {len(st.position)} joints: expected "
                                            f"{len(robot_udp.JOINT_NAMES)} ({', '.join(robot_udp.JOINT_NAMES)})")
                except ProtocolError as exc:
                    c.malformed += 1
                    c.last_error = str(exc)
                    continue
                last_rx, outage = time.monotonic(), False
                c.last_error = ""
                # the controller's own sample time on the host clock: after a host stall the burst of
                # states keeps its spacing (receive times would bunch it, and poses pair wrongly);
                # a stamp of 0 or one that does not move is no clock: receipt, counted `unstamped`
                stamp = pin.stamp(st.stamp, time.time_ns())
                c.extra["clock_resets"], c.extra["unstamped"] = pin.resets, pin.unstamped
                self.sink(robot_udp.JOINT_NAMES, st.position, st.velocity, st.enabled, stamp=stamp)
        finally:
            with contextlib.suppress(OSError):
                sock.send(robot_udp.encode_request(robot_udp.CMD_STOP))
            sock.close()
