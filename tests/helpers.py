"""Test helpers: free ports, deadline waits, in-process services."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable
from typing import Any


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
