"""The one place that turns a session config into a Zenoh session.

Every service and CLI tool is a Zenoh *client* of the session's router: traffic and access control
go through one process, multicast scouting is off (a lab network must not join sessions by
accident), and the lease is set explicitly so link loss is detected in a known time.

Security (docs/remote.md): the router loads `zenoh.router_config` (auth, ACL, TLS; file paths in it
relative to it); clients present the user/password (and TLS settings) of a credentials file given by
`--credentials`, the session's `zenoh.credentials`, or `FSD_CREDENTIALS`, in that order. Remote
tools run in client mode so that the router's ACL applies to them.

Traps this module exists for (see docs/zenoh.md): a session with callbacks must be closed or the
process never exits (use `with open_session(...)`); a client with no router fails at once unless
a connect timeout is set, so services retry in a loop that still answers Ctrl-C; sessions are never
opened before a fork.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
import zenoh

from fsd_common.config import SessionConfig
from fsd_common.errors import ConfigError, FsdError

log = logging.getLogger(__name__)

MSGPACK = zenoh.Encoding("application/msgpack")

# a credentials file for remote tools when neither --credentials nor zenoh.credentials gives one
CREDENTIALS_ENV = "FSD_CREDENTIALS"
DEFAULT_LEASE_MS = 3000  # zenoh.lease_ms's default in the session spec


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
        zc = load_router_config(cfg, router_conf)  # type: ignore[arg-type]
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
    # the lease bounds link-loss detection; a remote tool without a session file uses fsd's default
    _put(zc, "transport/link/tx/lease", cfg.zenoh["lease_ms"] if cfg is not None else DEFAULT_LEASE_MS)
    if cfg is not None:
        for key, value in (cfg.zenoh.get("config") or {}).items():
            try:
                _put(zc, key, value)
            except Exception as exc:
                raise ConfigError(cfg.path, f"zenoh.config.{key}", f"zenoh rejects it: {exc}") from None
    # --credentials, then the session file's zenoh.credentials (the services' own account), then
    # FSD_CREDENTIALS (a remote user's shell)
    cred = credentials or (cfg.zenoh.get("credentials") if cfg is not None else None) or os.environ.get(CREDENTIALS_ENV)
    if cred and mode != "router":
        sec = load_client_security(cred, cfg)
        _put(zc, "transport/auth/usrpwd/user", sec.user)
        _put(zc, "transport/auth/usrpwd/password", sec.password)
        for key, value in sec.tls.items():
            _put(zc, f"transport/link/tls/{key}", value)
    return zc


# --- router: security config from a JSON5 file ----------------------------------------------------

# zenoh config paths whose value is a file: resolved against the directory of the file naming them
_ROUTER_FILE_KEYS = (
    "transport/auth/usrpwd/dictionary_file",
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/listen_private_key",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/connect_private_key",
    "transport/link/tls/connect_certificate",
)


def load_router_config(cfg: SessionConfig, router_conf: str) -> zenoh.Config:
    """The router's zenoh.Config from `zenoh.router_config` (auth, ACL, TLS).

    Relative file paths inside it (users file, certificates) are taken relative to the JSON5 file,
    not to the working directory, so `fsd run router` works from anywhere. Missing files are a
    ConfigError naming the key, not a zenoh error at startup.
    """
    path = _resolve(cfg, router_conf)
    try:
        zc = zenoh.Config.from_file(str(path))
    except Exception as exc:
        raise ConfigError(cfg.path, "zenoh.router_config", f"cannot load {path}: {_short(exc)}") from None
    for key in _ROUTER_FILE_KEYS:
        value = json.loads(zc.get_json(key))
        if not value:
            continue
        file = Path(value).expanduser()
        if not file.is_absolute():
            file = path.parent / file
        if not file.is_file():
            raise ConfigError(str(path), key, f"file {file} does not exist")
        _put(zc, key, str(file))
    return zc


def router_security(zc: zenoh.Config) -> dict[str, Any]:
    """What a router config enforces, for its startup log line (never the secrets themselves)."""
    acl = json.loads(zc.get_json("access_control"))
    return {
        "auth": bool(json.loads(zc.get_json("transport/auth/usrpwd/dictionary_file"))),
        "tls": bool(json.loads(zc.get_json("transport/link/tls/listen_certificate"))),
        "mtls": bool(json.loads(zc.get_json("transport/link/tls/enable_mtls"))),
        "acl": bool(acl.get("enabled")),
        "acl_default": acl.get("default_permission"),
        "acl_subjects": [s.get("id") for s in acl.get("subjects") or []],
    }


# --- clients: credentials and TLS from their own file ----------------------------------------------


@dataclass(frozen=True)
class ClientSecurity:
    """A remote tool's identity: user/password, plus TLS client settings (paths already resolved)."""

    user: str
    password: str = field(repr=False)
    tls: dict[str, Any] = field(default_factory=dict)


_TLS_KEYS = {"root_ca_certificate": str, "connect_certificate": str, "connect_private_key": str,
             "enable_mtls": bool, "verify_name_on_connect": bool}
_TLS_FILES = ("root_ca_certificate", "connect_certificate", "connect_private_key")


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
    sec = load_client_security(path, cfg)
    return sec.user, sec.password


def load_client_security(path: str, cfg: SessionConfig | None = None) -> ClientSecurity:
    """A credentials YAML file: `user`, `password` and optionally a `tls:` mapping.

        user: fsd-monitor
        password: ...
        tls:                                  # only for a tls/HOST:PORT router endpoint
          root_ca_certificate: ca.pem         # relative to this file
          enable_mtls: true                   # mTLS: also present a client certificate
          connect_certificate: monitor.pem
          connect_private_key: monitor.key

    The password never appears in an error message or a repr.
    """
    file = _resolve(cfg, path)
    try:
        doc = yaml.safe_load(file.read_text())
    except OSError as exc:
        raise ConfigError(str(file), "", f"cannot read credentials: {exc.strerror or exc}") from None
    except yaml.YAMLError:
        raise ConfigError(str(file), "", "credentials file is not valid YAML") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("user"), str) or not isinstance(doc.get("password"), str):
        raise ConfigError(str(file), "user/password", "credentials file needs string keys user and password")
    unknown = sorted(set(doc) - {"user", "password", "tls"})
    if unknown:
        raise ConfigError(str(file), unknown[0], "unknown key (known here: user, password, tls)")
    tls_doc = doc.get("tls") or {}
    if not isinstance(tls_doc, dict):
        raise ConfigError(str(file), "tls", "expected a mapping")
    tls: dict[str, Any] = {}
    for key, value in tls_doc.items():
        want = _TLS_KEYS.get(key)
        if want is None:
            raise ConfigError(str(file), f"tls.{key}", f"unknown key (known here: {', '.join(_TLS_KEYS)})")
        if not isinstance(value, want):
            raise ConfigError(str(file), f"tls.{key}", f"expected {'a string' if want is str else 'true or false'}")
        if key in _TLS_FILES:
            f = Path(str(value)).expanduser()  # a string: checked against _TLS_KEYS above
            f = f if f.is_absolute() else file.parent / f
            if not f.is_file():
                raise ConfigError(str(file), f"tls.{key}", f"file {f} does not exist")
            value = str(f)
        tls[key] = value
    return ClientSecurity(doc["user"], doc["password"], tls)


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
