"""The cyclic garbage collector in a latency-critical service: start-up objects frozen, pauses counted.

A collection stops every Python thread of the process while it runs, and a full one walks every
tracked object. A service with numpy, zenoh and a calibration loaded has tens of thousands of them
from start-up alone: in the compensator's worker at 7 kHz a full collection took 22-26 ms, and
every tip of that time was as late (docs/benchmarks.md, "Garbage collection"). `gc.freeze()`
moves what exists at the end of start-up to a permanent generation that no collection walks again;
what the service creates later (histories, reloaded artifacts) is collected as before.

`GcWatch` also counts the collections that run while it is entered and their longest pause, for
the service's status counters.
"""

from __future__ import annotations

import gc
import time
from types import TracebackType
from typing import Any


class GcWatch:
    """`with GcWatch() as watch:` around a service's run, entered once its start-up is done: the
    objects of start-up collected once and then frozen, every later collection counted."""

    def __init__(self) -> None:
        self.collections = [0, 0, 0]  # per generation
        self.pause_max_ns = 0
        self.pause_total_ns = 0
        self.frozen = 0  # objects moved to the permanent generation on entry
        self._start = 0

    def __enter__(self) -> GcWatch:
        gc.collect()  # what is garbage now is freed, not frozen for the process's lifetime
        gc.freeze()
        self.frozen = gc.get_freeze_count()
        gc.callbacks.append(self._on_gc)
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        gc.callbacks.remove(self._on_gc)
        gc.unfreeze()  # an in-process service (tests) leaves the collector as it found it

    def _on_gc(self, phase: str, info: dict[str, Any]) -> None:
        # collections never overlap (the collector holds the GIL): one start, then its stop
        if phase == "start":
            self._start = time.perf_counter_ns()
            return
        pause = time.perf_counter_ns() - self._start
        self.collections[info["generation"]] += 1
        self.pause_total_ns += pause
        self.pause_max_ns = max(self.pause_max_ns, pause)

    def counters(self) -> dict[str, int]:
        """For status and health: collections since entry (all generations, and full ones), and the
        longest and total pause in µs."""
        return {"gc_collections": sum(self.collections), "gc_full_collections": self.collections[2],
                "gc_pause_max_us": self.pause_max_ns // 1000, "gc_pause_total_us": self.pause_total_ns // 1000}
