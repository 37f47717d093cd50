"""`fsd dashboard`: a read-only web page with live plots, fed from Zenoh, served by fsd itself.

- `GET /` the page, `GET /app.js` its script (both shipped in this package: no CDN, works offline
  in an OR);
- `GET /events` a Server-Sent Events stream: one JSON frame per push (>= 10 Hz, default 20 Hz)
  with the newest value of every stream, services, alarm, calibration and trial state;
- `GET /snapshot.json` one full monitor snapshot.
Anything but GET/HEAD is refused (405): the page cannot change the session, and the process is a
Zenoh client that only subscribes (router role `monitor` is enough).

One poller thread drains the Zenoh rings and encodes each frame once; every browser connection
(a thread of the HTTP server) just waits for the next frame, so N browsers cost N socket writes.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any

from fsd_common.errors import FsdError
from services.monitor.core import SessionWatch

log = logging.getLogger(__name__)

SENSOR_TOPICS = ("/drill/measured_cf", "/wrist/measured_cf", "/phantom/measured_cf")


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
                         "last_error": v.get("last_error", "")}
                     for k, v in snap["services"].items()},
        "calibration": snap["calibration"],
        "trial": {k: v for k, v in snap["trial"].items() if k != "last_event"},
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
    return resources.files("services.monitor").joinpath("static", name).read_bytes()


def make_handler(bc: Broadcaster, pages: dict[str, tuple[str, bytes]]) -> type[BaseHTTPRequestHandler]:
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
                    ready: threading.Event | None = None) -> None:
    """Serve until `stop` is set. The Zenoh session is opened here and closed on the way out."""
    pages = {"/": ("text/html; charset=utf-8", _static("index.html")),
             "/index.html": ("text/html; charset=utf-8", _static("index.html")),
             "/app.js": ("text/javascript; charset=utf-8", _static("app.js"))}
    bc = Broadcaster()
    try:
        server = ThreadingHTTPServer((host, port), make_handler(bc, pages))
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
                log.info("dashboard of session %r on http://%s:%d/ (%.0f Hz pushes)",
                         target.keys.session, host, server.server_address[1], push_hz)
                if ready is not None:
                    ready.set()
                n = 0
                next_t = time.monotonic()
                while not stop.is_set():
                    watch.poll()
                    snap = watch.snapshot()
                    n += 1
                    bc.publish(json.dumps(frame(snap, n), allow_nan=False, separators=(",", ":")).encode(),
                               json.dumps(snap, allow_nan=False).encode())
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
