"""Pose-aware re-zero: the mean compensated wrench of the next N still, fresh drill samples becomes
the offset removed after tool weight and hand force (thermal drift), recorded as a trial event.

The control thread asks (`request`); the worker feeds every tip sample to `accumulate` while one
runs and puts the new offset in force through `set_offset`; a calibration swap cancels a running
re-zero (`cancel`), since its samples were compensated with the old calibration.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from fsd_common.compensation.pipeline import Vec6
from fsd_common.messages import ControlReply
from services.compensator.config import Settings
from services.compensator.state import Counters


@dataclass
class _Rezero:
    samples: int
    calibration: str
    done: threading.Event = field(default_factory=threading.Event)
    cancelled: bool = False
    sums: list[float] = field(default_factory=lambda: [0.0] * 8)
    n: int = 0
    error: str = ""
    result: dict[str, Any] = field(default_factory=dict)


class Rezeroer:
    """One re-zero at a time. `lock` is the worker's (a request starts between two samples);
    `in_force()` gives (calibration id, tip offset m, current offset); `set_offset(offset, stamp,
    pose)` puts a new one in force (on the worker)."""

    def __init__(self, settings: Settings, counters: Counters, lock: threading.Lock,
                 in_force: Callable[[], tuple[str, float, Vec6]],
                 set_offset: Callable[[Vec6, int, tuple[float, float]], None],
                 event: Callable[[str, str], None], publish_status: Callable[[], None]) -> None:
        self.s = settings
        self.counters = counters
        self._lock = lock
        self._in_force = in_force
        self._set_offset = set_offset
        self._event = event
        self._publish_status = publish_status
        self.running: _Rezero | None = None  # read by the worker per sample

    def request(self, args: dict[str, Any]) -> ControlReply:
        """The control thread's `rezero` (waits for the samples or its timeout)."""
        # every argument is checked before anything acts: a bad one refuses the request whole
        unknown = sorted(set(args) - {"samples", "timeout_s"})
        if unknown:
            return ControlReply(ok=False, error=f"unknown rezero argument(s) {unknown} (samples, timeout_s)",
                                result={})
        n = args.get("samples", self.s.rezero_samples)
        if type(n) is not int or not 1 <= n <= 100_000:
            return ControlReply(ok=False, error="samples must be an integer from 1 to 100000", result={})
        timeout = args.get("timeout_s", self.s.rezero_timeout_s)
        if type(timeout) not in (int, float) or not 0 < timeout <= 600:
            return ControlReply(ok=False, error="timeout_s must be a number of seconds, > 0 and <= 600", result={})
        timeout = float(timeout)
        rz = _Rezero(samples=n, calibration="")
        with self._lock:  # the samples after this one are averaged
            if self.running is not None:
                rz.error = "a re-zero is already running"
                rz.done.set()
            else:
                rz.calibration = self._in_force()[0]
                self.running = rz
        if not rz.done.wait(timeout):
            rz.cancelled = True
            return ControlReply(ok=False, error=f"only {rz.n} of {n} drill samples arrived in {timeout:g} s",
                                result={})
        if rz.error:
            return ControlReply(ok=False, error=rz.error, result={})
        return ControlReply(ok=True, error="", result=rz.result)

    def cancel(self, reason: str) -> None:
        """End a running re-zero with `reason` (on the worker, e.g. at a calibration swap)."""
        rz = self.running
        if rz is not None:
            rz.error = reason
            self._finish(rz)

    def accumulate(self, w: Vec6, roll: float, tilt: float, flags: tuple[str, ...]) -> None:
        """One tip sample's compensated wrench and pose (on the worker, while a re-zero runs)."""
        rz = self.running
        if rz is None:
            return
        if rz.cancelled:
            self.running = None
            return
        bad = [f for f in flags if f in ("stale", "moving", "overload")]
        if bad:
            rz.error = f"a sample was flagged {', '.join(bad)}: re-zero needs a still robot and fresh data"
            self._finish(rz)
            return
        s = rz.sums
        for i in range(6):
            s[i] += w[i]
        s[6] += roll
        s[7] += tilt
        rz.n += 1
        if rz.n < rz.samples:
            return
        mean = [x / rz.n for x in s]
        calibration, d, current = self._in_force()
        f = (mean[4] / d, -mean[3] / d, mean[2])
        mag = (f[0] ** 2 + f[1] ** 2 + f[2] ** 2) ** 0.5
        if mag > self.s.rezero_max_n:
            rz.error = (f"tip force {mag:.3f} N before re-zero exceeds rezero_max_n {self.s.rezero_max_n:g} N: "
                        "is the burr touching something?")
            self._finish(rz)
            return
        o = [current[i] + mean[i] for i in range(6)]
        offset: Vec6 = (o[0], o[1], o[2], o[3], o[4], o[5])
        self._set_offset(offset, time.time_ns(), (mean[6], mean[7]))
        self.counters.rezeros += 1
        rz.result = {"calibration": calibration, "samples": rz.n, "offset": list(offset),
                     "delta": mean[:6], "roll": mean[6], "tilt": mean[7], "tip_force_before": mag}
        self._event("rezero", json.dumps(rz.result, separators=(",", ":")))
        self._finish(rz)
        self._publish_status()

    def _finish(self, rz: _Rezero) -> None:
        self.running = None
        rz.done.set()
