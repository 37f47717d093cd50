"""fsd_common.ports: free loopback ports that a port-0 pick's race cannot take away."""

from __future__ import annotations

import socket

from fsd_common import ports


def test_ports_are_free_distinct_and_below_the_ephemeral_range():
    low = ports._ephemeral_low()
    picked = [ports.free_port(kind) for kind in (socket.SOCK_STREAM, socket.SOCK_DGRAM) * 50]
    assert len(set(picked)) == len(picked), "never the same port twice in a process"
    assert all(10_000 <= p < low for p in picked), (low, min(picked), max(picked))
    for p in picked[:10]:  # still free: a service can bind it
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", p))


def test_a_port_in_use_is_never_handed_out(monkeypatch):
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as busy:
        busy.bind(("127.0.0.1", 0))
        taken = busy.getsockname()[1]
        draws = iter([taken, taken, 20_001])
        monkeypatch.setattr(ports._rng, "randint", lambda a, b: next(draws))
        monkeypatch.setattr(ports, "_ephemeral_low", lambda: 65_000)
        ports._given.discard(20_001)
        assert ports.free_port() == 20_001
