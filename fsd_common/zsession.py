"""The one place that turns a session config into a Zenoh session.

Every service and CLI tool is a Zenoh *client* of the session's router: traffic and access control
go through one process, multicast scouting is off (a lab network must not join sessions by
accident), and the lease is set explicitly so link loss is detected in a known time.

Traps this module exists for (see docs/zenoh.md): a session with callbacks must be closed or the
process never exits (use `with open_session(...)`); a client with no router fails at once unless
a connect timeout is set, so services retry in a loop that still answers Ctrl-C; sessions are never
opened before a fork.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path
from typing import Any

import yaml
import zenoh

from fsd_common.config import SessionConfig
from fsd_common.errors import ConfigError, FsdError

log = logging.getLogger(__name__)

MSGPACK = zenoh.Encoding("application/msgpack")


def zenoh_config(
    cfg: SessionConfig | None = None,
    *,
    mode: str = "client",
    connect: str | None = None,
    listen: list[str] | None = None,
    timeout_ms: int = 2000,
    credentials: str | None = None,
) -> zenoh.Config:
    """A zenoh.Config for this session: `connect` overrides the router endpoint of `cfg`."""
    zc = zenoh.Config()
    router_conf = (cfg.zenoh.get("router_config") if cfg is not None else None) if mode == "router" else None
    if router_conf:
        path = _resolve(cfg, router_conf)  # type: ignore[arg-type]
        try:
            zc = zenoh.Config.from_file(str(path))
        except Exception as exc:
            raise ConfigError(cfg.path, "zenoh.router_config", f"cannot load {path}: {exc}") from None  # type: ignore[union-attr]
    endpoint = connect or (cfg.router if cfg is not None else None)
    _put(zc, "mode", mode)
    _put(zc, "scouting/multicast/enabled", False)
    _put(zc, "scouting/gossip/enabled", mode != "client")
    if mode == "router":
        eps = [endpoint] if endpoint else []
        eps += list(listen or []) + list((cfg.zenoh.get("listen") or []) if cfg is not None else [])
        _put(zc, "listen/endpoints", eps)
        _put(zc, "connect/endpoints", [])
    else:
        if not endpoint:
            raise FsdError("no router endpoint: give --config SESSION.yaml or --connect ENDPOINT")
        _put(zc, "connect/endpoints", [endpoint])
        _put(zc, "connect/timeout_ms", timeout_ms)
        _put(zc, "connect/exit_on_failure", True)
        # a client never listens: nothing on this host can be reached except through the router
        _put(zc, "listen/endpoints", [])
    if cfg is not None:
        _put(zc, "transport/link/tx/lease", cfg.zenoh["lease_ms"])
        for key, value in (cfg.zenoh.get("config") or {}).items():
            try:
                _put(zc, key, value)
            except Exception as exc:
                raise ConfigError(cfg.path, f"zenoh.config.{key}", f"zenoh rejects it: {exc}") from None
    cred = credentials or (cfg.zenoh.get("credentials") if cfg is not None else None)
    if cred and mode != "router":
        user, password = load_credentials(cred, cfg)
        _put(zc, "transport/auth/usrpwd/user", user)
        _put(zc, "transport/auth/usrpwd/password", password)
    return zc


def _put(zc: zenoh.Config, key: str, value: Any) -> None:
    zc.insert_json5(key, json.dumps(value))


def _resolve(cfg: SessionConfig | None, p: str) -> Path:
    path = Path(p).expanduser()
    if not path.is_absolute() and cfg is not None and not path.exists():
        candidate = Path(cfg.path).parent / path
        if candidate.exists():
            return candidate
    return path


def load_credentials(path: str, cfg: SessionConfig | None = None) -> tuple[str, str]:
    """`user` and `password` from a credentials YAML file (kept out of session files and logs)."""
    file = _resolve(cfg, path)
    try:
        doc = yaml.safe_load(file.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(str(file), "", f"cannot read credentials: {exc}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("user"), str) or not isinstance(doc.get("password"), str):
        raise ConfigError(str(file), "user/password", "credentials file needs string keys user and password")
    return doc["user"], doc["password"]


def open_session(
    cfg: SessionConfig | None = None,
    *,
    connect: str | None = None,
    mode: str = "client",
    wait: threading.Event | None = None,
    timeout_s: float = 3.0,
    credentials: str | None = None,
) -> zenoh.Session:
    """Open a Zenoh session. With `wait` (a stop event), retry until the router answers or stop is set.

    Without `wait` (CLI tools) a missing router is an FsdError after `timeout_s`.
    """
    if mode == "router":
        return zenoh.open(zenoh_config(cfg, mode="router", connect=connect))
    zc_timeout = int(min(timeout_s, 1.0) * 1000) if wait is not None else int(timeout_s * 1000)
    endpoint = connect or (cfg.router if cfg is not None else "?")
    warned = False
    while True:
        try:
            return zenoh.open(zenoh_config(cfg, mode=mode, connect=connect, timeout_ms=zc_timeout,
                                           credentials=credentials))
        except zenoh.ZError as exc:
            if wait is None:
                raise FsdError(
                    f"cannot reach the session router at {endpoint} ({_short(exc)}); "
                    "is the session up (fsd up), and are the credentials right?"
                ) from None
            if not warned:
                log.warning("waiting for the router at %s ...", endpoint)
                warned = True
            if wait.wait(0.2):
                raise FsdError("stopped while waiting for the router") from None
            time.sleep(0.0)


def _short(exc: Exception) -> str:
    return str(exc).split(" at /")[0]
