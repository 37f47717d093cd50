"""A minimal blocking WebSocket client (RFC 6455), stdlib only.

Enough to probe `fsd foxglove` (subscribe, read binary message frames) and to drive headless
Chromium over its DevTools protocol in tests, without adding a dependency. Not a general client:
no extensions, no TLS, one connection per object.
"""

from __future__ import annotations

import base64
import contextlib
import hashlib
import json
import os
import socket
import struct
from typing import Any

_GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"

TEXT, BINARY, CLOSE, PING, PONG = 0x1, 0x2, 0x8, 0x9, 0xA


class WebSocketError(Exception):
    pass


class WebSocket:
    def __init__(self, url: str, *, subprotocols: tuple[str, ...] = (), timeout: float = 5.0) -> None:
        if not url.startswith("ws://"):
            raise WebSocketError(f"only ws:// URLs: {url!r}")
        hostport, _, path = url[5:].partition("/")
        host, _, port = hostport.partition(":")
        self.sock = socket.create_connection((host, int(port or 80)), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        lines = [f"GET /{path} HTTP/1.1", f"Host: {hostport}", "Upgrade: websocket", "Connection: Upgrade",
                 f"Sec-WebSocket-Key: {key}", "Sec-WebSocket-Version: 13"]
        if subprotocols:
            lines.append(f"Sec-WebSocket-Protocol: {', '.join(subprotocols)}")
        try:
            self._handshake(lines, key)
        except BaseException:
            self.sock.close()  # a refused handshake must not leak the socket
            raise

    def _handshake(self, lines: list[str], key: str) -> None:
        self.sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise WebSocketError("connection closed during the handshake")
            head += chunk
        head, _, self._buf = head.partition(b"\r\n\r\n")
        status, *headers = head.decode("latin-1").split("\r\n")
        if " 101 " not in status + " ":
            raise WebSocketError(f"handshake refused: {status}")
        hdr = {k.strip().lower(): v.strip() for k, _, v in (h.partition(":") for h in headers)}
        want = base64.b64encode(hashlib.sha1((key + _GUID).encode()).digest()).decode()
        if hdr.get("sec-websocket-accept") != want:
            raise WebSocketError("bad Sec-WebSocket-Accept")
        self.subprotocol = hdr.get("sec-websocket-protocol", "")

    def _read(self, n: int) -> bytes:
        while len(self._buf) < n:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise WebSocketError("connection closed")
            self._buf += chunk
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def _send(self, opcode: int, payload: bytes) -> None:
        head = bytes([0x80 | opcode])
        n = len(payload)
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 65536:
            head += bytes([0x80 | 126]) + struct.pack("!H", n)
        else:
            head += bytes([0x80 | 127]) + struct.pack("!Q", n)
        mask = os.urandom(4)
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        self.sock.sendall(head + mask + masked)

    def send_text(self, text: str) -> None:
        self._send(TEXT, text.encode())

    def send_json(self, obj: Any) -> None:
        self.send_text(json.dumps(obj))

    def recv(self) -> tuple[int, bytes]:
        """The next data message as (opcode, payload); answers pings; raises on close."""
        parts: list[bytes] = []
        opcode = 0
        while True:
            b0, b1 = self._read(2)
            op, fin = b0 & 0x0F, bool(b0 & 0x80)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack("!H", self._read(2))[0]
            elif n == 127:
                n = struct.unpack("!Q", self._read(8))[0]
            mask = self._read(4) if b1 & 0x80 else b""
            data = self._read(n)
            if mask:
                data = bytes(b ^ mask[i % 4] for i, b in enumerate(data))
            if op == PING:
                self._send(PONG, data)
                continue
            if op == PONG:
                continue
            if op == CLOSE:
                raise WebSocketError(f"closed by peer: {data[2:].decode(errors='replace')}")
            if op != 0:
                opcode = op
            parts.append(data)
            if fin:
                return opcode, b"".join(parts)

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self._send(CLOSE, struct.pack("!H", 1000))
        self.sock.close()

    def __enter__(self) -> WebSocket:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
