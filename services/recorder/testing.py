"""Test and benchmark helpers: a feeder publishing wrench and joint streams like the live bridges."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

from fsd_common.config import SessionConfig
from fsd_common.messages import JointState, WrenchSample
from fsd_common.service import ServiceRuntime


@dataclass
class Feeder:
    """Publish `sensors` (name -> Hz) as WrenchSample and optionally the robot as JointState, with
    advanced publishers (cache + heartbeat) exactly as the bridges do, from a thread of its own."""

    cfg: SessionConfig
    sensors: dict[str, float]
    robot_hz: float = 0.0
    name: str = "feeder"
    batch_s: float = 0.0  # publish what is due at most this often (0: as each sample falls due)
    counts: dict[str, int] = field(default_factory=dict)
    stop: threading.Event = field(default_factory=threading.Event)
    ready: threading.Event = field(default_factory=threading.Event)
    error: BaseException | None = None

    def start(self) -> Feeder:
        self._thread = threading.Thread(target=self._run, name=f"feeder-{self.name}", daemon=True)
        self._thread.start()
        if not self.ready.wait(10):
            raise RuntimeError("feeder did not connect")
        return self

    def close(self) -> None:
        self.stop.set()
        self._thread.join(5)
        if self.error is not None:
            raise self.error

    def _run(self) -> None:
        try:
            with ServiceRuntime(self.cfg, "feeder", self.name, self.stop) as rt:
                streams = []
                for s, hz in self.sensors.items():
                    streams.append((s, hz, rt.publisher(rt.keys.measured_cf(s), rate_hz=hz)))
                if self.robot_hz > 0:
                    streams.append(("robot", self.robot_hz, rt.publisher(rt.keys.measured_js, rate_hz=self.robot_hz)))
                for s, _, _ in streams:
                    self.counts[s] = 0
                self.ready.set()
                t0 = time.monotonic()
                while not self.stop.is_set():
                    now = time.monotonic()
                    nxt = now + 1.0
                    for s, hz, pub in streams:
                        due = int((now - t0) * hz) + 1
                        while self.counts[s] < due:
                            n = self.counts[s] + 1
                            stamp = time.time_ns()
                            if s == "robot":
                                pub.put(JointState(stamp=stamp, seq=n, name=["x", "y", "z", "roll", "tilt"],
                                                   position=[0.1, 0.2, 0.3, 0.01 * (n % 100), 0.02],
                                                   velocity=[], enabled=True))
                            else:
                                pub.put(WrenchSample(stamp=stamp, seq=n, rdt_seq=n, ft_seq=n, status=0,
                                                     force=(1.0, 2.0, float(n % 1000)), torque=(0.1, 0.2, 0.3),
                                                     frame=s))
                            self.counts[s] = n
                        nxt = min(nxt, t0 + (self.counts[s]) / hz)
                    delay = max(nxt - time.monotonic(), self.batch_s)
                    if delay > 0:
                        self.stop.wait(min(delay, 0.05))
        except BaseException as exc:  # reported by close()
            self.error = exc
            self.ready.set()
