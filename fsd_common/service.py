"""What every service gets: one Zenoh session, presence, a clock, health, typed publishers, a stop flag.

A service's `run(config, name)` does:

    with ServiceRuntime(cfg, "netft-bridge", "drill", stop) as rt:
        pub = rt.publisher(rt.keys.measured_cf("drill"), rate_hz=100)
        rt.start_health(lambda: HealthSnapshot(...))
        while not rt.stop.is_set(): ...

Leaving the `with` block closes everything in reverse order (the Zenoh exit-hang trap), so a
service stops within its 2 s budget on SIGTERM.
"""

from __future__ import annotations

import contextlib
import logging
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any

import zenoh
import zenoh.ext

from fsd_common.config import SessionConfig
from fsd_common.errors import CodecError
from fsd_common.keys import Keys
from fsd_common.messages import ClockReply, ControlReply, ControlRequest, Health, Message
from fsd_common.zsession import MSGPACK, open_session

log = logging.getLogger(__name__)

HOST = socket.gethostname()


@dataclass
class HealthSnapshot:
    """What a service reports once a second: state, measured rate, counters, last problem."""

    state: str = "ok"
    rate_hz: float = 0.0
    counters: dict[str, int] = field(default_factory=dict)
    last_error: str = ""


def recovering_subscriber(session: zenoh.Session, key: str, handler: Any, *,
                          history: zenoh.ext.HistoryConfig | None = None) -> Any:
    """The other half of `Publisher`: a zenoh-ext advanced subscriber with heartbeat recovery, so
    what an advanced publisher cached while the router was away arrives late and in order instead
    of missing. `handler` is a callback or a channel; `.sample_miss_listener(cb)` reports what no
    cache could give back."""
    return zenoh.ext.declare_advanced_subscriber(session, key, handler, history=history,
                                                 recovery=zenoh.ext.RecoveryConfig(heartbeat=True))


class Publisher:
    """A typed publisher. Data streams use zenoh-ext advanced publishers: a cache sized for an outage
    and heartbeat miss detection, so a recovering subscriber (the recorder) loses nothing across a
    router restart or a short link cut. Congestion control is BLOCK (DROP loses samples under load)."""

    def __init__(self, session: zenoh.Session, key: str, *, cache_samples: int = 0,
                 priority: zenoh.Priority = zenoh.Priority.DATA) -> None:
        self.key = key
        if cache_samples > 0:
            self._pub: Any = zenoh.ext.declare_advanced_publisher(
                session, key, encoding=MSGPACK, congestion_control=zenoh.CongestionControl.BLOCK,
                priority=priority, cache=zenoh.ext.CacheConfig(cache_samples),
                sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=0.5, sporadic_heartbeat=None),
                publisher_detection=True,
            )
        else:
            self._pub = session.declare_publisher(
                key, encoding=MSGPACK, congestion_control=zenoh.CongestionControl.BLOCK, priority=priority
            )
        self.count = 0

    def put(self, msg: Message | bytes, attachment: bytes | None = None) -> None:
        payload = msg if isinstance(msg, bytes) else msg.encode()
        if attachment is None:
            self._pub.put(payload)
        else:
            self._pub.put(payload, attachment=attachment)
        self.count += 1

    def undeclare(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._pub.undeclare()


class ServiceRuntime:
    """Session, liveliness token, clock queryable and health publisher of one running service."""

    def __init__(self, cfg: SessionConfig, service: str, name: str, stop: threading.Event | None = None,
                 *, session: zenoh.Session | None = None, cache_s: float = 10.0) -> None:
        self.cfg = cfg
        self.service = service
        self.name = name
        self.keys = Keys(cfg.session)
        self.stop = stop or threading.Event()
        self.cache_s = cache_s
        self._own_session = session is None
        self._session = session
        self._closers: list[Callable[[], None]] = []
        self._health_thread: threading.Thread | None = None

    # --- lifecycle --------------------------------------------------------------------------------

    def __enter__(self) -> ServiceRuntime:
        if self._session is None:
            self._session = open_session(self.cfg, wait=self.stop)
        s = self._session
        token = s.liveliness().declare_token(self.keys.alive(self.service, self.name))
        self._closers.append(token.undeclare)
        q = s.declare_queryable(self.keys.clock(self.service, self.name), self._answer_clock)
        self._closers.append(q.undeclare)
        self._health_pub = Publisher(s, self.keys.health(self.service, self.name))
        self._closers.append(self._health_pub.undeclare)
        log.info("%s/%s up in session %r via %s", self.service, self.name, self.cfg.session, self.cfg.router)
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.stop.set()
        if self._health_thread is not None:
            self._health_thread.join(timeout=1.5)
        for close in reversed(self._closers):
            try:
                close()
            except Exception as exc:  # closing must go on whatever one part says
                log.debug("close: %s", exc)
        if self._own_session and self._session is not None:
            self._session.close()
        log.info("%s/%s stopped", self.service, self.name)

    @property
    def session(self) -> zenoh.Session:
        assert self._session is not None, "use ServiceRuntime as a context manager"
        return self._session

    # --- parts ------------------------------------------------------------------------------------

    def publisher(self, key: str, *, rate_hz: float = 0.0, priority: zenoh.Priority = zenoh.Priority.DATA) -> Publisher:
        """A BLOCK publisher; with rate_hz, an advanced one caching `cache_s` seconds of samples."""
        cache = int(rate_hz * self.cache_s) if rate_hz > 0 else 0
        pub = Publisher(self.session, key, cache_samples=cache, priority=priority)
        self._closers.append(pub.undeclare)
        return pub

    def control(self, handler: Callable[[ControlRequest], ControlReply]) -> None:
        """Serve `<service>/control` with `handler`; bad requests get a refusal, never a crash.

        The handler runs on a Zenoh thread: it must be quick (hand long work to the main loop).
        """
        key = self.keys.control(self.service)

        def answer(query: zenoh.Query) -> None:
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                req = ControlRequest.decode(payload)
            except CodecError as exc:
                reply = ControlReply(ok=False, error=f"bad request: {exc}", result={})
            else:
                try:
                    reply = handler(req)
                except Exception as exc:  # a service never dies on a request
                    log.exception("control %s failed", req.command)
                    reply = ControlReply(ok=False, error=f"{type(exc).__name__}: {exc}", result={})
            query.reply(key, reply.encode(), encoding=MSGPACK)

        q = self.session.declare_queryable(key, answer)
        self._closers.append(q.undeclare)

    def start_health(self, snapshot: Callable[[], HealthSnapshot], period_s: float = 1.0) -> None:
        """Publish health at 1 Hz and whenever the state changes (checked every 100 ms)."""

        def loop() -> None:
            last_state = None
            next_due = time.monotonic()
            while not self.stop.is_set():
                try:
                    snap = snapshot()
                except Exception as exc:
                    snap = HealthSnapshot(state="error", last_error=f"health: {exc}")
                now = time.monotonic()
                if snap.state != last_state or now >= next_due:
                    self.publish_health(snap)
                    last_state = snap.state
                    next_due = now + period_s
                self.stop.wait(0.1)

        self._health_thread = threading.Thread(target=loop, name=f"health-{self.name}", daemon=True)
        self._health_thread.start()

    def publish_health(self, snap: HealthSnapshot) -> None:
        self._health_pub.put(Health(stamp=time.time_ns(), service=self.service, name=self.name,
                                    state=snap.state, rate_hz=float(snap.rate_hz),
                                    counters=dict(snap.counters), last_error=snap.last_error))

    def _answer_clock(self, query: zenoh.Query) -> None:
        recv = time.time_ns()
        reply = ClockReply(recv_ns=recv, send_ns=time.time_ns(), host=HOST, service=self.service, name=self.name)
        query.reply(query.key_expr, reply.encode(), encoding=MSGPACK)


class RateMeter:
    """Rate over a sliding one-second window, from a monotonic counter (cheap: two reads a second)."""

    def __init__(self) -> None:
        self._t = time.monotonic()
        self._n = 0
        self.rate_hz = 0.0

    def update(self, count: int) -> float:
        now = time.monotonic()
        dt = now - self._t
        if dt >= 0.5:
            self.rate_hz = (count - self._n) / dt
            self._t, self._n = now, count
        return self.rate_hz
