"""`router` service: the session's Zenoh router, in Python, bound to `zenoh.router` (plus `zenoh.listen`).

Every service and tool is a client of it, so it is the single way into a session from another
machine and the one place where authentication and access control hold
(`zenoh.router_config`: a zenoh JSON5 file, see deploy/router/ and docs/remote.md).

Denied messages. Zenoh drops a message its ACL denies without telling the sender, and the Python
wheel is built without zenoh's `stats` feature, so no counter for it exists in the admin space.
The only trace of a denial is a TRACE line of `zenoh::net::routing::interceptor::access_control`
("... Username(fsd-monitor) ... is unauthorized to Put (ingress) on fsd/lab/drill/measured_cf").
When the router config enables access control, this service turns that one log target on,
points zenoh's log output (which zenoh writes to fd 1) into a pipe and counts the denial lines:
health counters `denied_put`, `denied_query`, `denied_other`, and one warning per (user, kind, key)
in the log. Every other zenoh log line is passed on to stderr. `FSD_ROUTER_COUNT_DENIED=0` turns
counting off (the redirect is process-wide, so it is done only in the process that runs the
router: `fsd run router`).
"""

from __future__ import annotations

import logging
import os
import re
import sys
import threading
from collections import Counter
from typing import IO

import zenoh

from fsd_common.config import SessionConfig
from fsd_common.service import HealthSnapshot, ServiceRuntime
from fsd_common.zsession import open_session, router_security, zenoh_config

log = logging.getLogger(__name__)

ACL_TARGET = "zenoh::net::routing::interceptor::access_control"
COUNT_ENV = "FSD_ROUTER_COUNT_DENIED"

_DECISION = re.compile(
    rb"ThreadId\((?P<thread>\d+)\).*?access_control: (?P<cached>Using cached result: )?(?P<zid>[0-9a-f]+)"
    rb"(?: on \S*?Username\((?P<user>[^)]*)\)\S*)? is (?P<denied>un)?authorized to (?P<what>[A-Za-z/ ]+?)"
    rb" \((?P<flow>ingress|egress)\) on (?P<key>\S+)"
)
_CACHING = re.compile(rb"ThreadId\((?P<thread>\d+)\).*?(?:ACL \((?P<flow>ingress|egress)\): )?"
                      rb"caching permissions for `(?P<key>[^`]+)`")
_USER = re.compile(rb"access_control: (?P<zid>[0-9a-f]+) on \S*?Username\((?P<user>[^)]*)\)")
_ANSI = re.compile(rb"\x1b\[[0-9;]*m")


class DenialCounter:
    """Counts ACL denials from zenoh's access-control log lines (see the module docstring).

    `start()` must run before the router session opens: it sets RUST_LOG for the ACL target,
    moves fd 1 to a pipe and starts zenoh's logger. Lines are read in a thread; counting is a
    regex per line of the ACL target only (allowed messages log a short cached-result line).
    """

    def __init__(self, passthrough: IO[bytes] | None = None) -> None:
        self.counts: Counter[str] = Counter()
        self._seen: set[tuple[str, str, str]] = set()
        # thread id -> the permission-cache fill it is logging: key, flow (None: not said), the zid it
        # is for (None until its first line), the message kinds it has logged
        self._filling: dict[bytes, tuple[bytes, bytes | None, bytes | None, frozenset[bytes]]] = {}
        self._users: dict[bytes, bytes] = {}  # zid -> user name
        self._lock = threading.Lock()
        self._passthrough = passthrough
        self._thread: threading.Thread | None = None
        self._saved_fd: int | None = None
        self._read_fd: int | None = None

    def start(self) -> None:
        level = os.environ.get("RUST_LOG", "warn")
        os.environ["RUST_LOG"] = f"{level},{ACL_TARGET}=trace"
        sys.stdout.flush()
        read_fd, write_fd = os.pipe()
        self._saved_fd = os.dup(1)
        os.dup2(write_fd, 1)
        os.close(write_fd)
        self._read_fd = read_fd
        # Python's own print() must still reach the real stdout
        sys.stdout = os.fdopen(os.dup(self._saved_fd), "w", buffering=1)
        if self._passthrough is None:
            self._passthrough = os.fdopen(os.dup(2), "wb", buffering=0)
        try:
            zenoh.init_log_from_env_or("warn")
        except Exception as exc:  # a logger was already set up in this process: nothing to count
            log.warning("cannot count ACL denials: zenoh logging already initialised (%s)", exc)
        self._thread = threading.Thread(target=self._read, name="router-acl-log", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        assert self._read_fd is not None
        target = ACL_TARGET.encode()
        buf = b""
        while True:
            try:
                chunk = os.read(self._read_fd, 65536)
            except OSError:
                return
            if not chunk:
                return
            buf += chunk
            end = buf.rfind(b"\n") + 1
            if not end:
                continue
            data, buf = buf[:end], buf[end:]
            # fast path: a run of allowed-message lines (the bulk at high rates) needs no parsing,
            # unless a permission-cache fill is being logged (its allowed lines end or extend it)
            if (not self._filling and b"unauthorized" not in data and b"caching permissions" not in data
                    and data.count(b"\n") == data.count(target)):
                continue
            self.feed_chunk(data[:-1].split(b"\n"))

    def feed_chunk(self, lines: list[bytes]) -> None:
        target = ACL_TARGET.encode()
        for line in lines:
            self.feed(line, target)

    def feed(self, line: bytes, target: bytes = ACL_TARGET.encode()) -> None:
        """Count one zenoh log line; anything that is not an ACL line goes to stderr.

        Zenoh logs two kinds of "unauthorized" lines: real decisions (one per denied message:
        `<zid> on ...Username(u)... is unauthorized to Put (ingress) on K`, or, for a declared
        key, `Using cached result: <zid> is unauthorized ...`), and the evaluation of every
        message kind when it fills its per-key cache (after `ACL (flow): caching permissions for
        `K``: the same thread, flow, key and zid, each message kind once). Only the first kind is
        counted. A fill ends at the first line of that thread that is not one of it: another key,
        flow or zid, a cached result, or a message kind it has logged already (a message of that
        zid's own). Without
        that end, a fill for one session's subscriber hid every later denied put of another
        session on the same thread and key.
        """
        if target not in line:
            if self._passthrough is not None and line.strip():
                self._passthrough.write(line + b"\n")
            return
        if b"unauthorized" not in line and b"caching permissions" not in line:
            if b"Username(" in line:
                self._learn_user(line)
            if not self._filling:  # an allowed message: nothing to count, no fill to extend or end
                return
        line = _ANSI.sub(b"", line)
        m = _CACHING.search(line)
        if m is not None:
            self._filling[m.group("thread")] = (m.group("key"), m.group("flow"), None, frozenset())
            return
        m = _DECISION.search(line)
        if m is None:
            return
        thread, key, zid = m.group("thread"), m.group("key"), m.group("zid")
        if m.group("user") is not None:
            self._users[zid] = m.group("user")
        fill = self._filling.pop(thread, None)
        if fill is not None and m.group("cached") is None:
            fill_key, fill_flow, fill_zid, logged = fill
            what_b, flow_b = m.group("what"), m.group("flow")
            if key == fill_key and fill_flow in (None, flow_b) and fill_zid in (None, zid) and what_b not in logged:
                self._filling[thread] = (key, fill_flow, zid, logged | {what_b})
                return  # a line of the fill, not a message
        if m.group("denied") is None:
            return
        what = m.group("what").decode(errors="replace").strip().lower()
        flow = m.group("flow").decode()
        kind = "other" if flow != "ingress" else "put" if what == "put" else "query" if what == "query" else "other"
        user = self._users.get(m.group("zid"), b"?").decode(errors="replace")
        key_s = key.decode(errors="replace")
        with self._lock:
            self.counts[f"denied_{kind}"] += 1
            first = (user, what, key_s) not in self._seen
            if first and len(self._seen) < 10_000:
                self._seen.add((user, what, key_s))
        if first:
            log.warning("access control denied %s (%s) by user %r on %s", what, flow, user, key_s)

    def _learn_user(self, line: bytes) -> None:
        m = _USER.search(_ANSI.sub(b"", line))
        if m is not None and len(self._users) < 10_000:
            self._users[m.group("zid")] = m.group("user")

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            out = {k: self.counts.get(k, 0) for k in ("denied_put", "denied_query", "denied_other")}
        out["denied_total"] = sum(out.values())
        return out

    def stop(self) -> None:
        if self._saved_fd is not None:
            sys.stdout.flush()
            os.dup2(self._saved_fd, 1)  # zenoh's logger writes to the real stdout again
            os.close(self._saved_fd)
            self._saved_fd = None
        if self._thread is not None:
            self._thread.join(timeout=0.5)


def _want_counter(cfg: SessionConfig) -> bool:
    if os.environ.get(COUNT_ENV, "1") == "0" or not cfg.zenoh.get("router_config"):
        return False
    return bool(router_security(zenoh_config(cfg, mode="router"))["acl"])


def run(cfg: SessionConfig, name: str = "router", stop: threading.Event | None = None) -> None:
    stop = stop or threading.Event()
    counter = DenialCounter() if _want_counter(cfg) else None
    if counter is not None:
        counter.start()
    try:
        session = open_session(cfg, mode="router")
        try:
            sec = router_security(zenoh_config(cfg, mode="router"))
            log.info("router for session %r listening on %s (auth=%s tls=%s mtls=%s acl=%s%s)", cfg.session,
                     ", ".join([cfg.router, *(cfg.zenoh.get("listen") or [])]), sec["auth"], sec["tls"],
                     sec["mtls"], sec["acl"], f" default={sec['acl_default']} roles={sec['acl_subjects']}"
                     if sec["acl"] else "")

            def health() -> HealthSnapshot:
                counters = counter.snapshot() if counter is not None else {}
                return HealthSnapshot(state="ok", counters=counters)

            with ServiceRuntime(cfg, "router", name, stop, session=session) as rt:
                rt.start_health(health)
                stop.wait()
        finally:
            session.close()
    finally:
        if counter is not None:
            counter.stop()
