"""Shared fixtures: a session config on free loopback ports and an in-process router per test."""

from __future__ import annotations

import socket
import textwrap
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from fsd_common.config import SessionConfig, load_config
from tests.helpers import ServiceThread, free_port


@pytest.fixture
def make_session(tmp_path: Path) -> Callable[..., SessionConfig]:
    """Write a session YAML (router on a free port, given extra YAML) and load it."""

    def make(extra: str = "", *, name: str = "t", sensors: tuple[str, ...] = (), robot: bool = False,
             rates: dict[str, float] | None = None, sensor_keys: dict[str, object] | None = None) -> SessionConfig:
        rates = rates or {}
        lines = [f"session: {name}", f"data_dir: {tmp_path / 'data'}",
                 "zenoh:", f"  router: tcp/127.0.0.1:{free_port()}", "  lease_ms: 1000"]
        if sensors:
            lines.append("sensors:")
            for s in sensors:
                lines += [f"  {s}:", f"    address: 127.0.0.1:{free_port(socket.SOCK_DGRAM)}",
                          f"    http_port: {free_port()}", f"    rate_hz: {rates.get(s, 100)}"]
                lines += [f"    {k}: {v}" for k, v in (sensor_keys or {}).items()]
        if robot:
            lines += ["robot:", "  adapter: udp", f"  address: 127.0.0.1:{free_port(socket.SOCK_DGRAM)}",
                      f"  rate_hz: {rates.get('robot', 200)}"]
        text = "\n".join(lines) + "\n" + textwrap.dedent(extra)
        path = tmp_path / f"{name}.yaml"
        path.write_text(text)
        return load_config(path)

    return make


@pytest.fixture
def router() -> Iterator[Callable[[SessionConfig], ServiceThread]]:
    """Start the session's router in-process: `router(cfg)`; stopped at teardown."""
    from services.router import run

    started: list[ServiceThread] = []

    def start(cfg: SessionConfig) -> ServiceThread:
        svc = ServiceThread(run, cfg, "router").start()
        started.append(svc)
        _wait_port(cfg.router)
        return svc

    yield start
    for svc in reversed(started):
        svc.stop()


def _wait_port(endpoint: str, timeout: float = 5.0) -> None:
    import time

    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host, int(port)), timeout=0.2):
                return
        except OSError:
            time.sleep(0.02)
    raise AssertionError(f"router at {endpoint} did not come up")
