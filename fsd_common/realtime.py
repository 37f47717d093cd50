"""Real-time scheduling for a latency-critical service (SCHED_FIFO for every thread of the process).

Why: on a machine whose cores are all busy (the 2-core development VM at a 7 kHz drill stream runs
the box, the bridge, the router and the compensator at 100 % CPU), the kernel's fair scheduler
makes the process that needs the most CPU wait the longest, and a sample waits behind whoever
holds the core. A SCHED_FIFO thread runs as soon as it is runnable. docs/compensator.md ("Speed")
has the measurements.

`set_fifo` applies the policy to every thread the process has (zenoh's included) and, because new
threads inherit the policy of the thread that creates them, to every thread started later. It needs
CAP_SYS_NICE or an RLIMIT_RTPRIO of at least the priority (systemd: `LimitRTPRIO=`, see
deploy/systemd/). When the kernel refuses, the process keeps its normal scheduling and the caller
gets the reason: a service must not die for want of a priority.

The kernel's RT throttling (/proc/sys/kernel/sched_rt_runtime_us, 95 % by default) keeps a runaway
FIFO process from locking the machine up.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

MAX_PRIORITY = 99


def _threads() -> list[int]:
    try:
        return sorted(int(p.name) for p in Path("/proc/self/task").iterdir())
    except OSError:  # no /proc: the calling thread only
        return [0]


def set_fifo(priority: int) -> str:
    """SCHED_FIFO at `priority` (1..99) for every thread of this process.

    Returns what the process now runs with, e.g. "fifo:10", or "other (fifo:10 refused: <reason>)".
    """
    if not 1 <= priority <= MAX_PRIORITY:
        raise ValueError(f"real-time priority {priority} not in 1..{MAX_PRIORITY}")
    if not hasattr(os, "sched_setscheduler"):
        return f"other (fifo:{priority} refused: this platform has no sched_setscheduler)"
    param = os.sched_param(priority)
    done: list[int] = []
    for tid in _threads():
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, param)
        except ProcessLookupError:  # the thread ended meanwhile
            continue
        except OSError as exc:
            _undo(done)  # all or nothing: what the caller is told is what every thread runs with
            if isinstance(exc, PermissionError):
                return (f"other (fifo:{priority} refused: needs CAP_SYS_NICE or RLIMIT_RTPRIO >= {priority}; "
                        "systemd: LimitRTPRIO=)")
            return f"other (fifo:{priority} refused: {exc.strerror or exc})"
        done.append(tid)
    return f"fifo:{priority}"


def below_io() -> str:
    """Put the calling thread one SCHED_FIFO priority below the rest of the process (nothing when
    the process is not FIFO): a compute thread that runs to completion then never keeps the
    process's own I/O threads (zenoh's receive and transmit) from moving samples in and out. With
    all at one priority, a FIFO thread runs until it blocks, and the I/O waited behind the worker
    (docs/compensator.md, Speed). Returns what the thread now runs with."""
    if not hasattr(os, "sched_getscheduler") or os.sched_getscheduler(0) != os.SCHED_FIFO:
        return describe()
    prio = os.sched_getparam(0).sched_priority
    if prio > 1:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio - 1))
    return describe()


def _undo(tids: list[int]) -> None:
    for tid in tids:
        with contextlib.suppress(OSError):  # ended meanwhile
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))


def describe(tid: int = 0) -> str:
    """A thread's policy as set_fifo names it: "fifo:10", "rr:10" or "other" (tid 0 = the caller;
    a process id names its main thread)."""
    if not hasattr(os, "sched_getscheduler"):
        return "other"
    policy = os.sched_getscheduler(tid)
    if policy == os.SCHED_FIFO:
        return f"fifo:{os.sched_getparam(tid).sched_priority}"
    if policy == getattr(os, "SCHED_RR", -1):
        return f"rr:{os.sched_getparam(tid).sched_priority}"
    return "other"
