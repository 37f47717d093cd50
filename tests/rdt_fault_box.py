"""A scripted ATI Net F/T box for fault injection, written from the RDT protocol alone.

It shares no code with fsd (struct and socket only, from the Net F/T manual's layout: request
`>HHI` 0x1234/command/count, record `>III6i`), so a test driven by it would catch a bridge written
by someone else just as well as ours. The box answers one client: after a start request (0x0002) it
sends its script, one datagram per item, and records every command it received.

Script items: `bytes` (a datagram, sent as is), `Pause(s)` (send nothing for s seconds), or
`AWAIT_START` (wait until a start request has come in since the last datagram sent, e.g. a bridge
re-requesting after silence). A buffered-mode start (0x0003) is a start too: the script's datagrams
then carry as many records as the test packs into them.
"""

from __future__ import annotations

import socket
import struct
import threading
import time
from dataclasses import dataclass

REQUEST = struct.Struct(">HHI")
RECORD = struct.Struct(">III6i")
START_REALTIME = 0x0002
START_BUFFERED = 0x0003  # k records per datagram; the script's datagrams say how many
STOP = 0x0000


def record(rdt: int, ft: int, counts: tuple[int, ...], status: int = 0) -> bytes:
    return RECORD.pack(rdt & 0xFFFFFFFF, ft & 0xFFFFFFFF, status, *counts)


@dataclass(frozen=True)
class Pause:
    seconds: float


AWAIT_START = object()


class ScriptedBox:
    def __init__(self, script: list[object], *, burst: int = 20) -> None:
        self.script = script
        self.burst = burst  # datagrams between short sleeps, so a reader is never flooded past its buffer
        self.commands: list[int] = []
        self.sent_ns: list[tuple[int, int]] = []  # per datagram sent: time.time_ns() before and after
        self.done = threading.Event()
        self._starts = threading.Condition()
        self.start_requests = 0
        self._client: tuple[str, int] | None = None
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1", 0))
        self._sock.settimeout(0.05)
        self.port = self._sock.getsockname()[1]
        self._closing = threading.Event()
        self._rx = threading.Thread(target=self._receive, daemon=True)
        self._tx = threading.Thread(target=self._send, daemon=True)

    def __enter__(self) -> ScriptedBox:
        self._rx.start()
        self._tx.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._closing.set()
        with self._starts:
            self._starts.notify_all()
        self._rx.join(2)
        self._tx.join(2)
        self._sock.close()

    def _receive(self) -> None:
        while not self._closing.is_set():
            try:
                data, addr = self._sock.recvfrom(64)
            except (TimeoutError, OSError):
                continue
            if len(data) != REQUEST.size:
                continue
            header, command, _count = REQUEST.unpack(data)
            if header != 0x1234:
                continue
            self.commands.append(command)
            if command in (START_REALTIME, START_BUFFERED):
                with self._starts:
                    self._client = addr
                    self.start_requests += 1
                    self._starts.notify_all()

    def _await_start(self, seen: int) -> None:
        with self._starts:
            self._starts.wait_for(lambda: self.start_requests > seen or self._closing.is_set())

    def _send(self) -> None:
        self._await_start(0)
        sent = 0
        starts_at_last_send = self.start_requests
        for item in self.script:
            if self._closing.is_set():
                return
            if item is AWAIT_START:
                self._await_start(starts_at_last_send)
            elif isinstance(item, Pause):
                time.sleep(item.seconds)
            else:
                assert self._client is not None
                before = time.time_ns()
                self._sock.sendto(item, self._client)  # type: ignore[arg-type]
                self.sent_ns.append((before, time.time_ns()))
                starts_at_last_send = self.start_requests
                sent += 1
                if sent % self.burst == 0:
                    time.sleep(0.001)
        self.done.set()
