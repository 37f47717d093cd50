"""Clock measurement: NTP-style exchanges with every service's `clock` queryable, on a thread of
its own (zenoh gets never run on the recorder's main thread). Each round's samples wait in
`rounds` for the main thread, which writes them into the running trial (/recorder/clock)."""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Any

import zenoh

from fsd_common.errors import CodecError
from fsd_common.keys import Keys
from fsd_common.messages import ClockReply
from services.recorder.messages import ClockSample

log = logging.getLogger(__name__)


class ClockMeter:
    def __init__(self, session: zenoh.Session, keys: Keys, *, period_s: float, exchanges: int,
                 stop: threading.Event) -> None:
        self.session = session
        self.keys = keys
        self.period_s = period_s
        self.exchanges = exchanges
        self.stop = stop
        self.rounds: deque[list[ClockSample]] = deque(maxlen=16)  # measured, not yet taken by the main thread
        self.best: dict[str, dict[str, Any]] = {}  # "<service>/<name>" -> the least-delayed exchange so far
        self.refused = 0  # replies whose times cannot be (a negative round trip)
        self._thread = threading.Thread(target=self._loop, name="recorder-clock", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def join(self, timeout: float) -> None:
        if self._thread.is_alive():
            self._thread.join(timeout=timeout)

    def _loop(self) -> None:
        wait = min(0.5, self.period_s)
        while not self.stop.wait(wait):
            wait = self.period_s
            try:
                samples = self.measure()
            except Exception as exc:
                log.debug("clock: %s", exc)
                continue
            if samples:
                self.rounds.append(samples)

    def measure(self) -> list[ClockSample]:
        raw: list[ClockSample] = []
        key = self.keys.clock()
        for _ in range(self.exchanges):
            if self.stop.is_set():
                break
            t0 = time.time_ns()
            for r in self.session.get(key, timeout=1.0, target=zenoh.QueryTarget.ALL,
                                      consolidation=zenoh.ConsolidationMode.NONE):
                t3 = time.time_ns()
                if r.ok is None:
                    continue
                try:
                    c = ClockReply.decode(r.ok.payload.to_bytes())
                except CodecError:
                    continue
                off = ((c.recv_ns - t0) + (c.send_ns - t3)) // 2
                rtt = (t3 - t0) - (c.send_ns - c.recv_ns)
                if rtt < 0:  # it says it held the query longer than the whole exchange took: not a clock
                    self.refused += 1  # (as the least-delayed exchange it would set the offset)
                    continue
                raw.append(ClockSample(stamp=t0, host=c.host, service=c.service, name=c.name, t0=t0,
                                       t1=c.recv_ns, t2=c.send_ns, t3=t3, offset_ns=off, rtt_ns=rtt, best=False))
        best: dict[tuple[str, str], int] = {}
        for i, cs in enumerate(raw):
            k = (cs.service, cs.name)
            if k not in best or cs.rtt_ns < raw[best[k]].rtt_ns:
                best[k] = i
        out = []
        for i, cs in enumerate(raw):
            if best.get((cs.service, cs.name)) == i:
                cs = ClockSample(**{**cs.to_dict(), "best": True})
                self.best[f"{cs.service}/{cs.name}"] = {"host": cs.host, "offset_ns": cs.offset_ns,
                                                        "rtt_ns": cs.rtt_ns, "stamp": cs.stamp}
            out.append(cs)
        return out
