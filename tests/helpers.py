"""Test helpers: free ports, deadline waits, in-process services."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable
from typing import Any

from fsd_common import ports


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    return ports.free_port(kind)  # below the ephemeral range (fsd_common/ports.py)


def wait_until(pred: Callable[[], Any], timeout: float = 5.0, interval: float = 0.01, what: str = "") -> Any:
    """Poll `pred` until it returns something truthy; fail the test with `what` after `timeout`."""
    deadline = time.monotonic() + timeout
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what or pred}")
        time.sleep(interval)


class ServiceThread:
    """Run a service's `run(cfg, name, stop)` in a thread; re-raise its error in the test on stop()."""

    def __init__(self, run: Callable[..., None], cfg: Any, name: str) -> None:
        self.stop_event = threading.Event()
        self.error: BaseException | None = None

        def target() -> None:
            try:
                run(cfg, name, self.stop_event)
            except BaseException as exc:  # re-raised in the test thread
                self.error = exc

        self.thread = threading.Thread(target=target, name=f"svc-{name}", daemon=True)

    def start(self) -> ServiceThread:
        self.thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        self.stop_event.set()
        self.thread.join(timeout)
        assert not self.thread.is_alive(), "service did not stop in time"
        if self.error is not None:
            raise self.error


class RobotWatch:
    """Collects measured_js and the robot bridge's health from Zenoh (robot adapter tests)."""

    def __init__(self, session: Any, keys: Any) -> None:
        from fsd_common.messages import Health, JointState

        self._js_cls, self._health_cls = JointState, Health
        self.js: list[Any] = []
        self.health: list[Any] = []
        self.lock = threading.Lock()
        session.declare_subscriber(keys.measured_js, self._on_js)
        session.declare_subscriber(keys.health("robot-bridge", "robot-bridge"), self._on_health)

    def _on_js(self, sample: Any) -> None:
        with self.lock:
            self.js.append(self._js_cls.decode(sample.payload.to_bytes()))

    def _on_health(self, sample: Any) -> None:
        with self.lock:
            self.health.append(self._health_cls.decode(sample.payload.to_bytes()))

    def last_js(self) -> Any:
        with self.lock:
            return self.js[-1] if self.js else None

    def count(self) -> int:
        with self.lock:
            return len(self.js)

    def last_health(self) -> Any:
        with self.lock:
            return self.health[-1] if self.health else None

    def health_where(self, pred: Callable[[Any], bool]) -> Any:
        h = self.last_health()
        return h if h is not None and pred(h) else None


def run_slices(steps: Any) -> tuple[int, Any]:
    """Run a generator of slices (fsd_common.steps) to the end: how many times it yielded, and its value."""
    n = 0
    while True:
        try:
            next(steps)
        except StopIteration as done:
            return n, done.value
        n += 1
