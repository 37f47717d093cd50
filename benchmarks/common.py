"""Small helpers shared by the benchmark scripts (run them from the repository root)."""

from __future__ import annotations

import os
import socket
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A loopback port nobody is using right now (fsd_common/ports.py: below the ephemeral range)."""
    from fsd_common.ports import free_port as pick

    return pick(kind)


def paced(rate: float, seconds: float, send: Callable[[int], None]) -> int:
    """Call `send(n)` for n = 1, 2, ... at `rate` per second for `seconds` (catching up in a burst
    after a late wake-up, as a sender with its own clock does); returns how many were sent. The
    senders of the benchmarks' child processes use it (run with PYTHONPATH at the repository)."""
    t0 = time.monotonic()
    n = 0
    while True:
        now = time.monotonic()
        if now - t0 >= seconds:
            return n
        for _ in range(int((now - t0) * rate) + 1 - n):
            n += 1
            send(n)
        time.sleep(max(0.0, t0 + n / rate - time.monotonic()))


def child_env() -> dict[str, str]:
    """The environment of a benchmark's child process: unbuffered, with the repository importable."""
    return dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(ROOT))


def _stat_seconds(stat: Path) -> float:
    """User + system CPU time in a /proc .../stat file (after the name in parentheses)."""
    fields = stat.read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far, from /proc (all of its threads)."""
    return _stat_seconds(Path(f"/proc/{pid}/stat"))


def thread_cpu_seconds(pid: int) -> dict[str, float]:
    """CPU time of a process's threads so far, summed by thread name (Python's threads are all
    named after the interpreter; zenoh names its own, e.g. rx-0, tx-0, app-0)."""
    out: dict[str, float] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            name, seconds = (task / "comm").read_text().strip(), _stat_seconds(task / "stat")
        except OSError:  # the thread ended meanwhile
            continue
        out[name] = out.get(name, 0.0) + seconds
    return out


def machine_busy() -> tuple[float, float]:
    """(busy, total) CPU seconds of the whole machine so far, from /proc/stat: a difference of two
    readings says how saturated it was in between."""
    ticks = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    idle = ticks[3] + ticks[4]  # idle + iowait
    hz = os.sysconf("SC_CLK_TCK")
    return (sum(ticks[:8]) - idle) / hz, sum(ticks[:8]) / hz


def stop_processes(procs: list[subprocess.Popen[bytes]] | list[subprocess.Popen[str]], timeout_s: float = 5.0) -> None:
    """Terminate the processes, newest first, and wait for each; one that does not go is killed."""
    for p in reversed(procs):
        p.terminate()
    for p in procs:
        try:
            p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
