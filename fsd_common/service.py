"""What every service gets: one Zenoh session, presence, a clock, health, typed publishers, a stop flag.

A service's `run(config, name)` does:

    with ServiceRuntime(cfg, "netft-bridge", "drill", stop) as rt:
        pub = rt.publisher(rt.keys.measured_cf("drill"), rate_hz=100)
        rt.start_health(lambda: HealthSnapshot(...))
        while not rt.stop.is_set(): ...

Leaving the `with` block closes everything in reverse order (the Zenoh exit-hang trap), so a
service stops within its 2 s budget on SIGTERM.

Control requests (`rt.control(handler)`, `rt.control_calls(handler)`) are served by `ControlServer`:
the Zenoh callback only enqueues; one handler thread per service runs the handlers in arrival
order; a deadline thread answers any request not answered by its deadline with an error reply, so
a slow or stuck handler costs its caller a clear error, never silence, and never holds up a Zenoh
thread.
"""

from __future__ import annotations

import contextlib
import logging
import queue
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
from fsd_common.load import LagWindow, LoadMeter
from fsd_common.messages import ClockReply, ControlReply, ControlRequest, Health, Message
from fsd_common.zsession import MSGPACK, open_session

log = logging.getLogger(__name__)

HOST = socket.gethostname()

CONTROL_DEADLINE_S = 5.0  # what a control request may take by default, from its arrival (fsd_common.control.call waits 5 s)


@dataclass
class HealthSnapshot:
    """What a service reports once a second: state, measured rate, counters, last problem. The
    runtime adds its load figures to the counters (`fsd_common.load`: CPU share, input lag, stalls);
    `lag`: the service's own lag window for them, instead of the runtime's `rt.load.lag`."""

    state: str = "ok"
    rate_hz: float = 0.0
    counters: dict[str, int] = field(default_factory=dict)
    last_error: str = ""
    lag: LagWindow | None = None


def recovering_subscriber(session: zenoh.Session, key: str, handler: Any, *,
                          history: zenoh.ext.HistoryConfig | None = None) -> Any:
    """The other half of `Publisher`: a zenoh-ext advanced subscriber with heartbeat recovery, so
    what an advanced publisher cached while the router was away arrives late and in order instead
    of missing. `handler` is a callback or a channel; `.sample_miss_listener(cb)` reports what no
    cache could give back."""
    return zenoh.ext.declare_advanced_subscriber(session, key, handler, history=history,
                                                 recovery=zenoh.ext.RecoveryConfig(periodic_queries=None, heartbeat=True))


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



class ControlCall:
    """One control request being served: the request (None until decoded) and its one answer.

    Whoever answers first wins (the handler, a service thread answering a deferred request, or the
    deadline); later answers are dropped and `answer` returns False, which tells a handler that
    acted that nobody waits for the result any more (e.g. undo what it did)."""

    def __init__(self, query: zenoh.Query, key: str, arrived: float, deadline: float | None) -> None:
        self.query = query
        self.key = key
        self.arrived = arrived  # time.monotonic()
        self.deadline = deadline  # monotonic; None: no deadline (the service answers it, e.g. at the end of a run)
        self.request: ControlRequest | None = None
        self._lock = threading.Lock()
        self._answered = False

    @property
    def answered(self) -> bool:
        return self._answered

    def answer(self, reply: ControlReply) -> bool:
        """Send `reply`; False when this call was already answered (and `reply` is dropped)."""
        with self._lock:
            if self._answered:
                return False
            self._answered = True
        try:
            try:
                payload = reply.encode()
            except CodecError as exc:  # e.g. a numpy value in `result`: the asker still gets an answer
                log.error("control reply on %s cannot be encoded: %s", self.key, exc)
                payload = ControlReply(ok=False, error=f"the reply could not be encoded: {exc}", result={}).encode()
            self.query.reply(self.key, payload, encoding=MSGPACK)
        except zenoh.ZError as exc:  # the asker is gone, or the session is closing
            log.debug("control reply on %s: %s", self.key, exc)
        finally:
            self.query.drop()  # ends the reply stream now (Python would drop the query only at GC)
        return True


ControlDeadline = float | Callable[[ControlRequest], float | None]


class ControlServer:
    """Serves one `<name>/control` queryable off the Zenoh threads (see the module docstring).

    `handler(call)` returns the reply, or None to answer later with `call.answer(...)`. `deadline_s`
    is seconds from arrival, or a function of the request (None: no deadline); until a request is
    decoded it has the default deadline, so a queue behind a stuck handler is answered too."""

    def __init__(self, session: zenoh.Session, key: str, handler: Callable[[ControlCall], ControlReply | None],
                 *, what: str, deadline_s: ControlDeadline = CONTROL_DEADLINE_S) -> None:
        self.key = key
        self.what = what  # the service named in error replies
        self._handler = handler
        self._deadline_s = deadline_s
        self._queue: queue.SimpleQueue[ControlCall | None] = queue.SimpleQueue()
        self._open: list[ControlCall] = []  # not yet answered, for the deadline thread
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._closing = False
        self.overrun = 0  # requests answered by their deadline: counters for health
        self.bad = 0
        self._threads = [threading.Thread(target=self._serve, name=f"control-{what}", daemon=True),
                         threading.Thread(target=self._watch, name=f"control-deadline-{what}", daemon=True)]
        for t in self._threads:
            t.start()
        self._queryable = session.declare_queryable(key, self._on_query)

    # --- the Zenoh callback: enqueue, nothing else ----------------------------------------------

    def _on_query(self, query: zenoh.Query) -> None:
        now = time.monotonic()
        default = self._deadline_s if isinstance(self._deadline_s, (int, float)) else CONTROL_DEADLINE_S
        call = ControlCall(query, self.key, now, now + default)
        with self._lock:
            self._open.append(call)
            self._wake.notify()
        self._queue.put(call)

    # --- the handler thread ---------------------------------------------------------------------

    def _serve(self) -> None:
        while True:
            call = self._queue.get()
            if call is None:
                return
            if call.answered:  # its deadline passed while it waited in the queue
                continue
            try:
                self._serve_one(call)
            except Exception:  # this thread serves every later request: it must outlive any one
                log.exception("%s: control request on %s", self.what, call.key)
                call.answer(ControlReply(ok=False, error="internal error (see the service's log)", result={}))

    def _serve_one(self, call: ControlCall) -> None:
        try:
            payload = call.query.payload.to_bytes() if call.query.payload is not None else b""
            call.request = ControlRequest.decode(payload)
        except CodecError as exc:
            self.bad += 1
            call.answer(ControlReply(ok=False, error=f"bad request: {exc}", result={}))
            return
        self._set_deadline(call, call.request)
        try:
            reply = self._handler(call)
        except Exception as exc:  # a service never dies on a request
            log.exception("%s: control %s failed", self.what, call.request.command)
            reply = ControlReply(ok=False, error=f"{type(exc).__name__}: {exc}", result={})
        if reply is not None and not call.answer(reply):
            log.warning("%s: %r finished %.1f s after it arrived, past its deadline; its reply was dropped",
                        self.what, call.request.command, time.monotonic() - call.arrived)

    def _set_deadline(self, call: ControlCall, req: ControlRequest) -> None:
        if isinstance(self._deadline_s, (int, float)):
            return
        try:
            d = self._deadline_s(req)
        except Exception as exc:
            log.warning("%s: deadline of %r: %s (keeping the default)", self.what, req.command, exc)
            return
        with self._lock:
            call.deadline = None if d is None else call.arrived + float(d)
            self._wake.notify()

    # --- the deadline thread --------------------------------------------------------------------

    def _watch(self) -> None:
        while True:
            expired: list[ControlCall] = []
            with self._lock:
                if self._closing:
                    return
                now = time.monotonic()
                self._open = [c for c in self._open if not c.answered]
                for c in self._open:
                    if c.deadline is not None and now >= c.deadline:
                        expired.append(c)
                waits = [c.deadline - now for c in self._open if c.deadline is not None and c not in expired]
                if not expired:
                    self._wake.wait(timeout=min([0.5, *waits]))
                    continue
            for c in expired:
                command = c.request.command if c.request is not None else "request"
                allowed = (c.deadline or c.arrived) - c.arrived
                if c.answer(ControlReply(ok=False, result={}, error=(
                        f"{self.what}: {command!r} not answered within {allowed:g} s "
                        "(still busy with this or an earlier request: retry, or see the service's log)"))):
                    self.overrun += 1

    # --- closing --------------------------------------------------------------------------------

    def close(self) -> None:
        """No new requests; every open one is answered with an error rather than left to time out."""
        with contextlib.suppress(zenoh.ZError):
            self._queryable.undeclare()
        self._queue.put(None)
        with self._lock:
            self._closing = True
            self._wake.notify()
            still_open = list(self._open)
        for t in self._threads:
            t.join(timeout=0.5)  # a handler stuck past this stays behind (daemon), answered below
        for c in still_open:
            c.answer(ControlReply(ok=False, error=f"{self.what} is stopping", result={}))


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
        # CPU share, stalls and (fed by the service: `rt.load.lag.add(ns)`) input lag, in every health
        self.load = LoadMeter(self.stop)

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
        self.load.start()
        log.info("%s/%s up in session %r via %s", self.service, self.name, self.cfg.session, self.cfg.router)
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.stop.set()
        if self._health_thread is not None:
            self._health_thread.join(timeout=1.5)
        self.load.join(timeout=0.5)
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

    def control(self, handler: Callable[[ControlRequest], ControlReply], *, name: str | None = None,
                deadline_s: ControlDeadline = CONTROL_DEADLINE_S) -> ControlServer:
        """Serve `<name>/control` (default: the service's name) with `handler(request) -> reply` on
        the runtime's control thread; a bad request gets a refusal, a handler past `deadline_s`
        (seconds from arrival, or a function of the request) an error reply."""
        return self.control_calls(lambda call: handler(call.request), name=name, deadline_s=deadline_s)  # type: ignore[arg-type]

    def control_calls(self, handler: Callable[[ControlCall], ControlReply | None], *, name: str | None = None,
                      deadline_s: ControlDeadline = CONTROL_DEADLINE_S) -> ControlServer:
        """Like `control`, for a handler that may answer later: it gets the `ControlCall` and returns
        its reply, or None and calls `call.answer(reply)` itself (from any thread) by the deadline."""
        server = ControlServer(self.session, self.keys.control(name or self.service), handler,
                               what=name or self.service, deadline_s=deadline_s)
        self._closers.append(server.close)
        return server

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
                    try:
                        self.publish_health(snap)
                    except Exception:  # health must keep coming whatever one snapshot holds
                        log.exception("%s: health not published", self.name)
                    last_state = snap.state
                    next_due = now + period_s
                self.stop.wait(0.1)

        self._health_thread = threading.Thread(target=loop, name=f"health-{self.name}", daemon=True)
        self._health_thread.start()

    def publish_health(self, snap: HealthSnapshot) -> None:
        # last_error often quotes what a peer sent (a lone surrogate from JSON cannot be UTF-8 encoded)
        last_error = str(snap.last_error).encode("utf-8", "backslashreplace").decode("utf-8")
        counters = snap.counters | self.load.figures(snap.lag)  # the period since the last health
        self._health_pub.put(Health(stamp=time.time_ns(), service=self.service, name=self.name,
                                    state=snap.state, rate_hz=float(snap.rate_hz),
                                    counters=counters, last_error=last_error))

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
