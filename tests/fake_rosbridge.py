"""A fake rosbridge v2 server (ROS 1 Noetic flavour) on loopback, for testing the robot bridge.

It speaks the rosbridge JSON protocol over a small RFC 6455 WebSocket server written on asyncio
streams (no WebSocket library: autobahn's asyncio flavour would bind txaio to asyncio in the test
process, which would then refuse roslibpy's Twisted transport). What it does, like a ROS 1
`rosbridge_server` with `rosapi`:

- `subscribe` / `unsubscribe`: data flows only when the client's `type` equals the topic's real type
  (a wrong or missing type gives no data and no `status` frame — exactly the ROS 1 trap);
- `advertise` / `publish`: every client publish is recorded (`published`, `advertised`) and relayed
  to the subscribers of that topic (so a test can read back e.g. `measured_cf` sent to the robot);
- `call_service` `/rosapi/topic_type` answers `{"type": ...}` ("" for an unknown topic), unless
  `rosapi=False`, when every service call fails with `result: false` like a missing service;
- the robot side: `measured_cp` (geometry_msgs/PoseStamped or TransformStamped, position in mm), and
  optionally `measured_js` (sensor_msgs/JointState) and `operating_state` (crtk_msgs/OperatingState
  or the older crtk_msgs/operating_state) under a namespace, at `rate_hz`;
- `stop()` closes every connection and the listening socket; `start()` again binds the same port
  (reconnect tests); `inject()` sends one raw frame (malformed-message tests);
- time: `header.stamp` is the robot's clock, `clock_offset_s` away from the host's (`header_stamps=False`:
  zero, as publishers that never fill it send); `hold(s)` keeps the messages it makes for `s` seconds and
  then sends them at once (a stalled network or rosbridge); `ramp_mm` moves x by that much per message,
  so a test can tell which message a state came from, and `joint_ramp_rad` every joint (measured_js,
  whose header.stamp is `js_lag_s` behind the pose's); `made_ns[seq]` is the host time each was made.

Usage:  with FakeRosbridge(rate_hz=100) as fake: ... fake.port ...; fake.set_pose(...)
Standalone:  python -m tests.fake_rosbridge --port 9090
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import contextlib
import hashlib
import json
import math
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Any

WS_GUID = b"258EAFA5-E914-47DA-95CA-C5AB0DC85B11"
POSE_STAMPED = "geometry_msgs/PoseStamped"
TRANSFORM_STAMPED = "geometry_msgs/TransformStamped"
JOINT_STATE = "sensor_msgs/JointState"
OPERATING_STATE = "crtk_msgs/OperatingState"
OPERATING_STATE_OLD = "crtk_msgs/operating_state"


@dataclass
class _Client:
    writer: asyncio.StreamWriter
    subs: dict[str, dict[str, str]] = field(default_factory=dict)  # topic -> {sub id: type}


class _Closed(Exception):
    pass


class FakeRosbridge:
    """See the module docstring. Thread-safe setters; the server runs on its own asyncio loop thread."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0, *, namespace: str = "/REMS/Research",
                 rate_hz: float = 100.0, pose_type: str = POSE_STAMPED, joint_names: tuple[str, ...] | None = None,
                 state_type: str | None = OPERATING_STATE, rosapi: bool = True, frame_id: str = "base",
                 clock_offset_s: float = 0.0, header_stamps: bool = True, ramp_mm: float = 0.0,
                 joint_ramp_rad: float = 0.0, js_lag_s: float = 0.0) -> None:
        self.host, self.port = host, port
        self.ns = namespace.rstrip("/")
        self.rate_hz = rate_hz
        self.rosapi = rosapi
        self.frame_id = frame_id
        self.clock_offset_ns = round(clock_offset_s * 1e9)
        self.header_stamps = header_stamps
        self.ramp_mm = ramp_mm
        self.joint_ramp_rad = joint_ramp_rad
        self.js_lag_ns = round(js_lag_s * 1e9)
        self._hold_until = 0.0  # time.monotonic() until which made messages are kept back
        self._held: list[tuple[str, Any]] = []
        self.made_ns: dict[int, int] = {}  # seq -> host time.time_ns() when the message was made
        self.topics: dict[str, str] = {self.topic("measured_cp"): pose_type}
        if joint_names is not None:
            self.topics[self.topic("measured_js")] = JOINT_STATE
        if state_type is not None:
            self.topics[self.topic("operating_state")] = state_type
        self.joint_names = tuple(joint_names or ())
        self._lock = threading.Lock()
        self._position_mm = (0.0, 0.0, 0.0)
        self._quat = (0.0, 0.0, 0.0, 1.0)
        self._joints = tuple(0.0 for _ in self.joint_names)
        self._state = "ENABLED"
        self._streaming = True
        self._seq = 0
        # observations, for tests
        self.published: list[tuple[str, Any]] = []  # (topic, msg) published by clients
        self.advertised: dict[str, str] = {}  # topic -> type advertised by clients
        self.subscribe_log: list[tuple[str, str | None]] = []  # (topic, type) of every subscribe
        self.service_calls: list[tuple[str, Any]] = []
        self.connections = 0  # WebSocket handshakes completed since construction
        self.sent: dict[str, int] = {}  # topic -> messages sent to clients
        self._clients: list[_Client] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._server: asyncio.base_events.Server | None = None
        self._started = threading.Event()
        self._start_error: BaseException | None = None

    # --- control (any thread) --------------------------------------------------------------------

    def topic(self, rel: str) -> str:
        return f"{self.ns}/{rel}"

    def set_pose(self, position_mm: tuple[float, float, float], quat_xyzw: tuple[float, float, float, float]) -> None:
        with self._lock:
            self._position_mm, self._quat = tuple(position_mm), tuple(quat_xyzw)  # type: ignore[assignment]

    def set_joints(self, positions: tuple[float, ...]) -> None:
        with self._lock:
            self._joints = tuple(positions)

    def set_state(self, state: str) -> None:
        with self._lock:
            self._state = state

    def set_streaming(self, on: bool) -> None:
        """Pause/resume the robot's topics while keeping connections open (staleness without a close)."""
        with self._lock:
            self._streaming = on

    def hold(self, seconds: float) -> None:
        """Keep back every message made in the next `seconds`, then send them together."""
        with self._lock:
            self._hold_until = time.monotonic() + seconds

    def inject(self, frame: str | dict[str, Any]) -> None:
        """Send one raw frame (text, or a dict to JSON-encode) to every connected client."""
        text = frame if isinstance(frame, str) else json.dumps(frame)
        self._call(lambda: self._broadcast_raw(text))

    def inject_msg(self, rel_topic: str, msg: Any) -> None:
        """Send one `publish` of `msg` on a robot topic to its subscribers (whatever type they asked)."""
        topic = self.topic(rel_topic)
        self._call(lambda: self._send_topic(topic, msg, check_type=False))

    def subscribers(self, rel_topic: str) -> list[str]:
        """Types the connected clients subscribed `rel_topic` with."""
        topic = self.topic(rel_topic)
        with self._lock:
            return [t for c in self._clients for t in c.subs.get(topic, {}).values()]

    def published_on(self, topic: str) -> list[Any]:
        """Messages clients published on `topic` (absolute, or relative to the namespace), oldest first."""
        name = topic if topic.startswith("/") else self.topic(topic)
        with self._lock:
            return [m for t, m in self.published if t == name]

    @property
    def client_count(self) -> int:
        with self._lock:
            return len(self._clients)

    # --- lifecycle -------------------------------------------------------------------------------

    def start(self) -> FakeRosbridge:
        if self._thread is not None:
            raise RuntimeError("already running")
        self._started.clear()
        self._start_error = None
        self._thread = threading.Thread(target=self._thread_main, name="fake-rosbridge", daemon=True)
        self._thread.start()
        if not self._started.wait(5.0):
            raise RuntimeError("fake rosbridge did not start")
        if self._start_error is not None:
            self._thread.join(1.0)
            self._thread = None
            raise self._start_error
        return self

    def stop(self) -> None:
        """Close every connection (abruptly, like a killed rosbridge) and the listening socket."""
        if self._thread is None or self._loop is None:
            return
        loop = self._loop
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(self._shutdown)
        self._thread.join(5.0)
        self._thread = None
        self._loop = None

    def restart(self) -> FakeRosbridge:
        self.stop()
        return self.start()

    def __enter__(self) -> FakeRosbridge:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    # --- the server (its own thread and asyncio loop) --------------------------------------------

    def _thread_main(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._serve())
        finally:
            loop.close()

    async def _serve(self) -> None:
        self._stopping = asyncio.Event()
        try:
            self._server = await asyncio.start_server(self._handle, self.host, self.port, reuse_address=True)
        except OSError as exc:
            self._start_error = exc
            self._started.set()
            return
        self.port = self._server.sockets[0].getsockname()[1]
        self._started.set()
        ticker = asyncio.ensure_future(self._tick())
        await self._stopping.wait()
        ticker.cancel()
        self._server.close()
        with self._lock:
            clients, self._clients = list(self._clients), []
        for c in clients:
            c.writer.transport.abort()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(self._server.wait_closed(), 1.0)
        tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)

    def _shutdown(self) -> None:
        self._stopping.set()

    def _call(self, fn: Any) -> None:
        loop = self._loop
        if loop is None:
            raise RuntimeError("fake rosbridge is not running")
        done = threading.Event()

        def run() -> None:
            try:
                fn()
            finally:
                done.set()

        loop.call_soon_threadsafe(run)
        done.wait(2.0)

    async def _tick(self) -> None:
        period = 1.0 / self.rate_hz
        next_due = time.monotonic()
        while True:
            next_due += period
            now = time.monotonic()
            if next_due < now - 0.2:
                next_due = now
            await asyncio.sleep(max(0.0, next_due - now))
            with self._lock:
                if not self._streaming:
                    continue
                self._seq += 1
                pos, quat, joints, state = self._position_mm, self._quat, self._joints, self._state
                seq = self._seq
                holding = time.monotonic() < self._hold_until
            if self.ramp_mm:
                pos = (pos[0] + self.ramp_mm * seq, pos[1], pos[2])
            header = self._header(seq)
            batch: list[tuple[str, Any]] = []
            for topic, typ in self.topics.items():
                if topic.endswith("/measured_cp"):
                    msg = self._pose_msg(typ, header, pos, quat)
                elif topic.endswith("/measured_js"):
                    msg = {"header": self._lagged(header, self.js_lag_ns), "name": list(self.joint_names),
                           "position": [q + self.joint_ramp_rad * seq for q in joints], "velocity": [], "effort": []}
                else:
                    msg = {"header": header, "state": state, "is_homed": True, "is_busy": False}
                batch.append((topic, msg))
            if holding:
                self._held += batch
                continue
            batch, self._held = self._held + batch, []
            for topic, msg in batch:
                self._send_topic(topic, msg)

    def _header(self, seq: int) -> dict[str, Any]:
        ns = time.time_ns()
        self.made_ns[seq] = ns
        ns = ns + self.clock_offset_ns if self.header_stamps else 0
        return {"seq": seq, "stamp": {"secs": ns // 1_000_000_000, "nsecs": ns % 1_000_000_000},
                "frame_id": self.frame_id}

    @staticmethod
    def _lagged(header: dict[str, Any], lag_ns: int) -> dict[str, Any]:
        st = header["stamp"]
        ns = st["secs"] * 1_000_000_000 + st["nsecs"]
        if not lag_ns or not ns:
            return header
        ns -= lag_ns
        return header | {"stamp": {"secs": ns // 1_000_000_000, "nsecs": ns % 1_000_000_000}}

    @staticmethod
    def _pose_msg(typ: str, header: dict[str, Any], pos: tuple[float, ...], quat: tuple[float, ...]) -> dict[str, Any]:
        p = dict(zip("xyz", (_json_float(v) for v in pos), strict=True))
        q = dict(zip("xyzw", (_json_float(v) for v in quat), strict=True))
        if typ == TRANSFORM_STAMPED:
            return {"header": header, "child_frame_id": "tool", "transform": {"translation": p, "rotation": q}}
        return {"header": header, "pose": {"position": p, "orientation": q}}

    def _send_topic(self, topic: str, msg: Any, check_type: bool = True) -> None:
        real = self.topics.get(topic) or self.advertised.get(topic)
        text = json.dumps({"op": "publish", "topic": topic, "msg": msg})
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            types = c.subs.get(topic, {}).values()
            if any((not check_type) or t == real for t in types):
                self._write(c, text)
                self.sent[topic] = self.sent.get(topic, 0) + 1

    def _broadcast_raw(self, text: str) -> None:
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            self._write(c, text)

    @staticmethod
    def _write(c: _Client, text: str) -> None:
        if not c.writer.is_closing():
            c.writer.write(_frame(0x1, text.encode()))

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        client = _Client(writer)
        try:
            if not await self._handshake(reader, writer):
                return
            with self._lock:
                self._clients.append(client)
                self.connections += 1
            async for text in _messages(reader, writer):
                self._on_text(client, text)
        except (_Closed, ConnectionError, asyncio.IncompleteReadError):
            pass
        finally:
            with self._lock:
                if client in self._clients:
                    self._clients.remove(client)
            writer.transport.abort()

    async def _handshake(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> bool:
        head = await reader.readuntil(b"\r\n\r\n")
        lines = head.decode("latin-1").split("\r\n")
        headers = {k.strip().lower(): v.strip() for k, _, v in (ln.partition(":") for ln in lines[1:] if ln)}
        key = headers.get("sec-websocket-key")
        if not lines[0].startswith("GET ") or key is None or "websocket" not in headers.get("upgrade", "").lower():
            writer.write(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n")
            return False
        accept = base64.b64encode(hashlib.sha1(key.encode() + WS_GUID).digest()).decode()
        writer.write(("HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                      f"Sec-WebSocket-Accept: {accept}\r\n\r\n").encode())
        await writer.drain()
        return True

    def _on_text(self, c: _Client, text: str) -> None:
        try:
            m = json.loads(text)
            op = m["op"]
        except (ValueError, KeyError, TypeError):
            return  # rosbridge logs and ignores
        topic = m.get("topic", "")
        if op == "subscribe":
            with self._lock:
                c.subs.setdefault(topic, {})[str(m.get("id", ""))] = m.get("type")
                self.subscribe_log.append((topic, m.get("type")))
        elif op == "unsubscribe":
            with self._lock:
                subs = c.subs.get(topic, {})
                if m.get("id") is None:
                    subs.clear()
                else:
                    subs.pop(str(m["id"]), None)
        elif op == "advertise":
            self.advertised[topic] = str(m.get("type"))
        elif op == "publish":
            with self._lock:
                self.published.append((topic, m.get("msg")))
            self._send_topic(topic, m.get("msg"))
        elif op == "call_service":
            self._on_service(c, m)

    def _on_service(self, c: _Client, m: dict[str, Any]) -> None:
        service = m.get("service", "")
        args = m.get("args") or {}
        self.service_calls.append((service, args))
        reply: dict[str, Any] = {"op": "service_response", "service": service}
        if "id" in m:
            reply["id"] = m["id"]
        if self.rosapi and service == "/rosapi/topic_type":
            topic = args.get("topic", "")
            reply |= {"values": {"type": self.topics.get(topic) or self.advertised.get(topic, "")}, "result": True}
        else:
            reply |= {"values": f"Service {service} does not exist", "result": False}
        self._write(c, json.dumps(reply))


def _json_float(v: float) -> float | None:
    """rosbridge sends NaN and ±Inf as null."""
    return v if math.isfinite(v) else None


def _frame(opcode: int, payload: bytes) -> bytes:
    n = len(payload)
    if n < 126:
        head = struct.pack(">BB", 0x80 | opcode, n)
    elif n < 1 << 16:
        head = struct.pack(">BBH", 0x80 | opcode, 126, n)
    else:
        head = struct.pack(">BBQ", 0x80 | opcode, 127, n)
    return head + payload


async def _messages(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> Any:
    """Yield text messages (reassembling fragments); answer pings; stop on close."""
    parts: list[bytes] = []
    while True:
        b0, b1 = await reader.readexactly(2)
        fin, opcode, masked, n = b0 & 0x80, b0 & 0x0F, b1 & 0x80, b1 & 0x7F
        if n == 126:
            (n,) = struct.unpack(">H", await reader.readexactly(2))
        elif n == 127:
            (n,) = struct.unpack(">Q", await reader.readexactly(8))
        mask = await reader.readexactly(4) if masked else b""
        data = await reader.readexactly(n)
        if masked:
            data = bytes(b ^ mask[i % 4] for i, b in enumerate(data))
        if opcode == 0x8:  # close: echo it and hang up
            writer.write(_frame(0x8, data[:2]))
            raise _Closed
        if opcode == 0x9:
            writer.write(_frame(0xA, data))
            continue
        if opcode == 0xA:
            continue
        parts.append(data)
        if fin:
            text, parts = b"".join(parts), []
            yield text.decode("utf-8", errors="replace")


def main() -> None:
    ap = argparse.ArgumentParser(description="fake ROS 1 rosbridge publishing a REMS-like robot")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=9090)
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--joint-state", action="store_true", help="also publish measured_js (roll, tilt)")
    args = ap.parse_args()
    fake = FakeRosbridge(args.host, args.port, rate_hz=args.rate,
                         joint_names=("roll", "tilt") if args.joint_state else None).start()
    print(f"fake rosbridge at {fake.url}; Ctrl-C to stop", flush=True)
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        fake.stop()


if __name__ == "__main__":
    main()
