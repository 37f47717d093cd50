"""`fsd dashboard`: a read-only web page with live plots, fed from Zenoh, served by fsd itself.

- `GET /` the page, `GET /app.js` its script, `GET /vendor/uplot/uPlot.iife.min.js` and
  `/vendor/uplot/uPlot.min.css` the plotting library (uPlot, vendored in static/vendor/uplot/ with
  its licence and version): all shipped in this package, no CDN, works offline in an OR;
- `GET /events` a Server-Sent Events stream: one JSON frame per push (>= 10 Hz, default 20 Hz)
  with the newest value of every stream, services, alarm, calibration and trial state, plus the
  push's plot `point`, the tip's warn/limit `levels` and the trial `marks` of the plotted window;
- `GET /history.json` the last `history_s` (30 s) of plot points and trial marks, so a page that
  (re)loads shows the recent past at once, then continues with /events;
- `GET /snapshot.json` one full monitor snapshot.
Anything but GET/HEAD is refused (405): the page cannot change the session, and the process is a
Zenoh client that only subscribes (router role `monitor` is enough).

One poller thread drains the Zenoh rings and encodes each frame once; every browser connection
(a thread of the HTTP server) just waits for the next frame, so N browsers cost N socket writes.
The history ring is filled by the same thread (one point per push: the newest sample of each
stream, `null` where a stream is silent) and encoded only when a page asks for it.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import deque
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any

from fsd_common.errors import FsdError
from fsd_common.keys import Topics
from services.monitor.core import SessionWatch, sender_time

log = logging.getLogger(__name__)

SENSOR_TOPICS = Topics.SENSORS
TIP_TOPIC = Topics.TIP
HISTORY_S = 30.0  # what a page load shows at once
STALE_S = 1.0  # a stream whose newest sample is older than this is plotted as a gap, not a flat line
STATIC = {  # URL path -> (file under static/, content type); nothing else is served from disk
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/app.js": ("app.js", "text/javascript; charset=utf-8"),
    "/vendor/uplot/uPlot.iife.min.js": ("vendor/uplot/uPlot.iife.min.js", "text/javascript; charset=utf-8"),
    "/vendor/uplot/uPlot.min.css": ("vendor/uplot/uPlot.min.css", "text/css; charset=utf-8"),
}


def _fresh(st: dict[str, Any] | None) -> bool:
    return st is not None and isinstance(st.get("age_s"), (int, float)) and st["age_s"] <= STALE_S


def _r(v: Any) -> float | None:
    return round(float(v), 4) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) \
        else None


def point(snap: dict[str, Any], seq: int) -> dict[str, Any]:
    """One plot point per push: wall time (s), tip |F| and each sensor's force (N), None when silent."""
    streams = snap["streams"]
    p: dict[str, Any] = {"seq": seq, "t": round(snap["stamp"] / 1e9, 3)}
    tip = streams.get(TIP_TOPIC)
    p["tip"] = _r((tip.get("latest") or {}).get("magnitude")) if tip is not None and _fresh(tip) else None
    for topic in SENSOR_TOPICS:
        st = streams.get(topic)
        force = (st.get("latest") or {}).get("force") if st is not None and _fresh(st) else None
        vec = [_r(x) for x in force[:3]] if isinstance(force, list) and len(force) >= 3 else None
        p[topic.split("/")[1]] = vec if vec is not None and None not in vec else None
    return p


def config_levels(cfg: Any) -> dict[str, float] | None:
    """warn_n/limit_n of the session config's compensator section (its defaults when absent)."""
    if cfg is None:
        return None
    try:
        from services.compensator.config import Settings

        st = Settings.from_config(cfg)
    except Exception as exc:  # a view must not die of a config it only reads for two numbers
        log.warning("dashboard: no warn/limit levels from the session config: %s", exc)
        return None
    return {"warn": float(st.warn_n), "limit": float(st.limit_n)}


def levels(snap: dict[str, Any], fallback: dict[str, float] | None) -> dict[str, Any]:
    """The tip's warn and limit levels (N): the compensator's own (tip/alarm), else the config's."""
    alarm = snap["tip"].get("alarm") or {}
    warn, limit = _r(alarm.get("warn_level")), _r(alarm.get("limit_level"))
    if warn is not None and limit is not None:
        return {"warn": warn, "limit": limit, "source": "tip/alarm"}
    if fallback is not None:
        return {**fallback, "source": "session config"}
    return {"warn": None, "limit": None, "source": None}


def mark(ev: dict[str, Any], mark_id: int) -> dict[str, Any]:
    """A trial event as a plot mark: at the sender's stamp unless that clock is far off this host's."""
    rx = ev["rx_ns"]
    stamp = sender_time(ev.get("stamp"), rx)
    return {"id": mark_id, "t": round((rx if stamp is None else stamp) / 1e9, 3),
            "clock": "receipt" if stamp is None else "sender",
            "event": str(ev.get("event") or "event"), "trial": str(ev.get("trial") or ""),
            "label": str(ev.get("label") or ""), "text": str(ev.get("text") or "")[:200]}


class History:
    """The last `window_s` of plot points (also bounded by count) and the trial marks in it."""

    def __init__(self, window_s: float, push_hz: float, max_marks: int = 200) -> None:
        self.window_s = window_s
        self.push_hz = push_hz
        self._points: deque[dict[str, Any]] = deque(maxlen=math.ceil(window_s * push_hz) + 2)
        self._marks: deque[dict[str, Any]] = deque(maxlen=max_marks)
        self._lock = threading.Lock()
        self._n_marks = 0
        self.levels: dict[str, Any] = {"warn": None, "limit": None, "source": None}

    def add(self, p: dict[str, Any], lv: dict[str, Any], events: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """Append one point and the new events; returns the marks inside the window (for the frame)."""
        t0 = p["t"] - self.window_s
        with self._lock:
            self.levels = lv
            self._points.append(p)
            while self._points and self._points[0]["t"] < t0:
                self._points.popleft()
            for ev in events:
                self._n_marks += 1
                self._marks.append(mark(ev, self._n_marks))
            if any(m["t"] < t0 for m in self._marks):  # not in time order: a clock may be off
                self._marks = deque((m for m in self._marks if m["t"] >= t0), maxlen=self._marks.maxlen)
            return list(self._marks)

    def encode(self, session: str, boot: str) -> bytes:
        with self._lock:
            points, marks, lv = list(self._points), list(self._marks), dict(self.levels)
        return json.dumps({"session": session, "boot": boot, "window_s": self.window_s, "push_hz": self.push_hz,
                           "levels": lv, "points": points, "marks": marks},
                          allow_nan=False, separators=(",", ":")).encode()


def frame(snap: dict[str, Any], seq: int) -> dict[str, Any]:
    """The small per-push message the page plots (the full snapshot is at /snapshot.json)."""
    streams = {}
    for topic, st in snap["streams"].items():
        latest = st.get("latest") or {}
        streams[topic] = {"rate_hz": st["rate_hz"], "age_s": st["age_s"], "force": latest.get("force"),
                          "magnitude": latest.get("magnitude")}
    tip = snap["tip"]
    return {
        "seq": seq, "stamp": snap["stamp"], "session": snap["session"], "connected": snap["connected"],
        "streams": streams,
        "tip": {"magnitude": tip.get("magnitude"), "force": tip.get("force"), "flags": tip.get("flags"),
                "alarm": tip.get("alarm")},
        "services": {k: {"alive": v.get("alive"), "state": v.get("state"), "rate_hz": v.get("rate_hz"),
                         "losses": {n: c for n, c in (v.get("losses") or {}).items() if c},
                         "last_error": v.get("last_error", ""),
                         "load": v.get("load"), "overloaded": v.get("overloaded", "")}
                     for k, v in snap["services"].items()},
        "calibration": snap["calibration"],
        "trial": {k: v for k, v in snap["trial"].items() if k != "last_event"},
        "overload": snap.get("overload") or [],
    }


class Broadcaster:
    """The newest encoded frame and a condition to wait for the next one."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self.seq = 0
        self.data = b""
        self.snapshot = b"{}"
        self.closed = False

    def publish(self, data: bytes, snapshot: bytes) -> None:
        with self._cond:
            self.seq += 1
            self.data, self.snapshot = data, snapshot
            self._cond.notify_all()

    def wait_next(self, seq: int, timeout: float) -> tuple[int, bytes]:
        with self._cond:
            self._cond.wait_for(lambda: self.seq != seq or self.closed, timeout)
            return self.seq, self.data

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()


def _static(name: str) -> bytes:
    return resources.files("services.monitor").joinpath("static", *name.split("/")).read_bytes()


def make_handler(bc: Broadcaster, pages: dict[str, tuple[str, bytes]],
                 history: Any = None) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        server_version = "fsd-dashboard"
        protocol_version = "HTTP/1.1"

        def log_message(self, fmt: str, *args: Any) -> None:
            log.debug("%s " + fmt, self.address_string(), *args)

        def _send(self, code: int, ctype: str, body: bytes, head: bool = False) -> None:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.send_header("X-Content-Type-Options", "nosniff")
            self.send_header("Content-Security-Policy", "default-src 'self'; style-src 'self' 'unsafe-inline'")
            self.end_headers()
            if not head:
                self.wfile.write(body)

        def do_HEAD(self) -> None:  # noqa: N802 (http.server naming)
            self.do_GET(head=True)

        def do_GET(self, head: bool = False) -> None:  # noqa: N802
            path = self.path.split("?", 1)[0]
            if path in pages:
                ctype, body = pages[path]
                self._send(200, ctype, body, head)
            elif path == "/snapshot.json":
                self._send(200, "application/json", bc.snapshot, head)
            elif path == "/history.json" and history is not None:
                self._send(200, "application/json", history(), head)
            elif path == "/events" and not head:
                self._events()
            else:
                self._send(404, "text/plain", b"not found\n", head)

        def _refuse(self) -> None:
            self.send_response(HTTPStatus.METHOD_NOT_ALLOWED)
            self.send_header("Allow", "GET, HEAD")
            self.send_header("Content-Length", "0")
            self.end_headers()

        do_POST = do_PUT = do_DELETE = do_PATCH = _refuse  # noqa: N815 (read-only dashboard)

        def _events(self) -> None:
            self.send_response(200)
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("Cache-Control", "no-store")
            self.send_header("Connection", "close")
            self.end_headers()
            self.close_connection = True
            seq = -1
            try:
                self.wfile.write(b"retry: 1000\n\n")
                while not bc.closed:
                    new_seq, data = bc.wait_next(seq, 5.0)
                    if new_seq == seq:
                        self.wfile.write(b": keep-alive\n\n")
                    else:
                        seq = new_seq
                        self.wfile.write(b"data: " + data + b"\n\n")
                    self.wfile.flush()
            except (BrokenPipeError, ConnectionResetError, TimeoutError):
                return

    return Handler


def serve_dashboard(target: Any, *, host: str, port: int, push_hz: float, stop: threading.Event,
                    ready: threading.Event | None = None, history_s: float = HISTORY_S) -> None:
    """Serve until `stop` is set. The Zenoh session is opened here and closed on the way out."""
    pages = {path: (ctype, _static(name)) for path, (name, ctype) in STATIC.items()}
    bc = Broadcaster()
    hist = History(history_s, push_hz)
    boot = str(time.time_ns())  # tells a page that the server (and its point numbering) restarted
    fallback = config_levels(getattr(target, "cfg", None))
    handler = make_handler(bc, pages, lambda: hist.encode(target.keys.session, boot))
    try:
        server = ThreadingHTTPServer((host, port), handler)
    except OSError as exc:
        raise FsdError(f"dashboard: cannot listen on {host}:{port}: {exc.strerror or exc}") from None
    server.daemon_threads = True
    http_thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2},
                                   name="dashboard-http", daemon=True)
    period = 1.0 / push_hz
    try:
        with target.open() as session:
            watch = SessionWatch(session, target.keys)
            try:
                http_thread.start()
                log.info("dashboard of session %r on http://%s:%d/ (%.0f Hz pushes, %.0f s history)",
                         target.keys.session, host, server.server_address[1], push_hz, history_s)
                if ready is not None:
                    ready.set()
                n = 0
                next_t = time.monotonic()
                failing = ""
                while not stop.is_set():
                    try:
                        watch.poll()
                        snap = watch.snapshot()  # JSON-ready whatever peers sent (tests/test_monitor_hostile.py)
                        n += 1
                        f = frame(snap, n)
                        f["boot"], f["window_s"], f["point"] = boot, history_s, point(snap, n)
                        f["levels"] = levels(snap, fallback)
                        f["marks"] = hist.add(f["point"], f["levels"], watch.take_trial_events())
                        bc.publish(json.dumps(f, allow_nan=False, separators=(",", ":")).encode(),
                                   json.dumps(snap, allow_nan=False).encode())
                        failing = ""
                    except Exception as exc:  # the page keeps its last push; this server goes on
                        if str(exc) != failing:
                            log.exception("dashboard: push %d not made", n)
                        failing = str(exc)
                    next_t += period
                    now = time.monotonic()
                    if next_t < now:
                        next_t = now + period
                    stop.wait(next_t - now)
            finally:
                watch.close()
    finally:
        bc.close()
        if http_thread.is_alive():
            server.shutdown()
        server.server_close()
