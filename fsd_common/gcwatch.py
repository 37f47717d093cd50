"""The cyclic garbage collector in a latency-critical service: start-up objects frozen, pauses counted.

A collection stops every Python thread of the process while it runs, and a full one walks every
tracked object. A service with numpy, zenoh and a calibration loaded has tens of thousands of them
from start-up alone: in the compensator's worker at 7 kHz a full collection took 22-26 ms, and
every tip of that time was as late (docs/benchmarks.md, "Garbage collection"). `gc.freeze()`
moves what exists when the service has started to a permanent generation that no collection walks
again; what the service creates later (histories, reloaded artifacts) is collected as before.

`GcWatch` also counts the collections of this process while it is entered, and their longest
pause, for the service's status counters. A service runs in a process of its own, so these are the
service's; in a process that runs several (the tests), they are the process's.
"""

from __future__ import annotations

import gc
import threading
import time
from types import TracebackType
from typing import Any

# the freeze is the process's: made when the first watch is entered, undone when the last one exits
_freeze_lock = threading.Lock()
_freeze_depth = 0


class GcWatch:
    """`with GcWatch() as watch:` around a service's run, entered once it has started: the objects
    that exist then frozen, every later collection counted."""

    def __init__(self) -> None:
        self.collections = [0, 0, 0]  # per generation
        self.pause_max_ns = 0
        self.pause_total_ns = 0
        self.frozen = 0  # objects in the permanent generation after entry
        self._start = 0  # perf_counter_ns of the collection under way, 0: none seen starting

    def __enter__(self) -> GcWatch:
        global _freeze_depth
        with _freeze_lock:
            if _freeze_depth == 0:
                # No collection first: in the compensator at this point one finds nothing to free (0
                # unreachable of ~116 000 objects, 54 ms), and in a process that runs several services
                # (the tests) it would stop them all while it walks the whole heap (a 1 kHz test's
                # tips then came from a backlog). The freeze itself only moves a list.
                gc.freeze()
            _freeze_depth += 1
        self.frozen = gc.get_freeze_count()
        gc.callbacks.append(self._on_gc)
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        global _freeze_depth
        gc.callbacks.remove(self._on_gc)
        with _freeze_lock:
            _freeze_depth -= 1
            if _freeze_depth == 0:
                gc.unfreeze()  # an in-process service (tests) leaves the collector as it found it

    def _on_gc(self, phase: str, info: dict[str, Any]) -> None:
        # one collection at a time, each a start then a stop; a stop whose start this watch did not
        # see (it was entered during that collection) is not counted
        if phase == "start":
            self._start = time.perf_counter_ns()
            return
        if not self._start:
            return
        pause = time.perf_counter_ns() - self._start
        self._start = 0
        self.collections[info["generation"]] += 1
        self.pause_total_ns += pause
        self.pause_max_ns = max(self.pause_max_ns, pause)

    def counters(self) -> dict[str, int]:
        """For status and health: collections since entry (all generations, and full ones), and the
        longest and total pause in µs."""
        return {"gc_collections": sum(self.collections), "gc_full_collections": self.collections[2],
                "gc_pause_max_us": self.pause_max_ns // 1000, "gc_pause_total_us": self.pause_total_ns // 1000}
