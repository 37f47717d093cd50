"""Free loopback ports for sessions written on the fly (`fsd demo`, the tests, the benchmarks).

A port-0 bind gets its port from the kernel's ephemeral range, which is also where every outgoing
connection (zenoh's clients, HTTP requests) takes its local port; so a port picked that way and
released can be taken again before the service binds it ("Address already in use", seen in CI).
These picks come from below that range instead, at random, checked free, and never the same one
twice in a process.
"""

from __future__ import annotations

import random
import socket
from pathlib import Path

_LOWEST = 10_000
_given: set[int] = set()  # ports this process handed out (a second pick must not return one again)
_rng = random.SystemRandom()


def _ephemeral_low() -> int:
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A loopback port (TCP or UDP, `kind`) nothing is bound to now, outside the ephemeral range."""
    high = _ephemeral_low() - 1
    for _ in range(200):
        port = _rng.randint(_LOWEST, high) if high > _LOWEST else 0
        if port in _given:
            continue
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            port = int(s.getsockname()[1])
        _given.add(port)
        return port
    raise OSError("no free loopback port found below the ephemeral range")
