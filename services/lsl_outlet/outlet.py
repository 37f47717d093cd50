"""The running outlet: Zenoh payloads in, LSL chunks out, health.

- The Zenoh callbacks (one recovering subscriber per input key) only put (source, payload) on a
  bounded queue; a full queue drops the payload and counts it (`overflow`).
- One worker thread (`LslOutlet.serve`, the service's main thread) takes what is queued, in arrival
  order, decodes it, dates every sample on its acquisition time and pushes one chunk per stream:
  sensors through their own `CounterClock` (the box's 7000 Hz counter pinned by the least-delayed
  records, as the compensator dates them), tips by joining their (seq, stamp) to the drill record
  they were computed from. A tip may come here before its record does (the compensator makes it
  from that record, but zenoh-ext's advanced subscribers do not keep the order *between* keys: in
  a burst about half the tips arrived first), so a tip waits up to TIP_WAIT_S for its record, in
  order; one whose record never comes is dated on its stamp (`tip_unjoined`).
- Anything that does not decode, or a tip whose redundant fields disagree, is counted `malformed`
  and dropped: the service never dies on its input.
"""

from __future__ import annotations

import logging
import queue
import time
from collections import deque
from typing import Any

import zenoh

from fsd_common.errors import CodecError
from fsd_common.messages import TipForce, WrenchSample, tip_disagreement
from fsd_common.service import HealthSnapshot, RateMeter, ServiceRuntime, recovering_subscriber
from fsd_common.timebase import CounterClock
from services.lsl_outlet.config import TIP, Settings, Source
from services.lsl_outlet.streams import LslClock, stream_info

log = logging.getLogger(__name__)

BATCH_MAX = 4096  # payloads taken off the queue per pass (each stream gets one chunk per pass)
RECENT_ERROR_S = 5.0  # a problem this recent makes health degraded
JOIN_S = 10.0  # drill records kept for dating tips (a tip comes within ms of its record)
TIP_WAIT_S = 0.25  # a tip waits this long for its drill record to arrive (then: its stamp)


class LslOutlet:
    """One LSL outlet per source, fed from Zenoh by one worker (see the module docstring)."""

    def __init__(self, rt: ServiceRuntime, s: Settings, lsl: Any) -> None:
        self.rt = rt
        self.s = s
        self.lsl = lsl
        self.clock = LslClock(lsl.local_clock)
        self.queue: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize=s.queue_max)
        self.sources: dict[str, Source] = {src.name: src for src in s.sources}
        self.outlets: dict[str, Any] = {}
        self.samples = dict.fromkeys(self.sources, 0)
        self.counter_clocks: dict[str, CounterClock] = {}
        self.malformed = 0
        self.errors = 0
        self.overflow = 0
        self.missed = 0
        self.tip_unjoined = 0  # tips dated on their stamp: no drill record of theirs was seen
        self._drill_acq: dict[tuple[int, int], int] = {}  # (seq, stamp) of a drill record -> its acquisition ns
        self._drill_order: deque[tuple[int, int]] = deque()
        self._tips: deque[tuple[float, Any]] = deque()  # (arrival, monotonic s; tip) waiting for their record
        tip = next((src for src in s.sources if src.is_tip), None)  # at the drill rate
        self._join_max = max(1000, int((tip.rate_hz if tip is not None else 0) * JOIN_S))
        self._last_error = ""
        self._last_error_mono = -RECENT_ERROR_S
        self.rate = RateMeter()
        self._closers: list[Any] = []

    # --- start -----------------------------------------------------------------------------------

    def inputs(self) -> dict[str, str]:
        """Input name -> key: every sensor stream served, and the drill sensor when the tip is
        (its records date the tips, whether or not the drill is a stream of its own)."""
        keys = self.rt.keys
        out = {n: keys.measured_cf(n) for n, src in self.sources.items() if not src.is_tip}
        if TIP in self.sources:
            out.setdefault(self.s.drill_sensor, keys.measured_cf(self.s.drill_sensor))
            out[TIP] = keys.tip
        return out

    def open(self) -> None:
        """Every stream's outlet first (an inlet can connect before data flows), then the inputs."""
        inputs = self.inputs()
        for name, src in self.sources.items():
            self.outlets[name] = self.lsl.StreamOutlet(stream_info(self.lsl, self.s, src, inputs[name]))
        for name, key in inputs.items():
            if name != TIP:
                self.counter_clocks[name] = CounterClock()
            sub = recovering_subscriber(self.rt.session, key, self._on_sample(name))
            miss = sub.sample_miss_listener(self._on_miss)
            self._closers += [miss.undeclare, sub.undeclare]

    def _on_sample(self, name: str) -> Any:
        put = self.queue.put_nowait

        def on_sample(sample: zenoh.Sample) -> None:  # a zenoh thread: enqueue, nothing else
            try:
                put((name, sample.payload.to_bytes()))
            except queue.Full:
                self.overflow += 1

        return on_sample

    def _on_miss(self, miss: Any) -> None:
        """Samples a publisher's cache could no longer give back (zenoh thread): counted, never hidden."""
        self.missed += int(miss.nb)

    # --- the worker ------------------------------------------------------------------------------

    def serve(self) -> None:
        """Until stop: take what is queued, push it, keep the clock offset fresh."""
        stop, q = self.rt.stop, self.queue
        while not stop.is_set():
            self.clock.refresh()
            try:
                batch = [q.get(timeout=0.05 if self._tips else 0.1)]
            except queue.Empty:
                if self._tips:  # their records may never come: date them on their stamps when due
                    self.handle([])
                continue
            while len(batch) < BATCH_MAX:
                try:
                    batch.append(q.get_nowait())
                except queue.Empty:
                    break
            self.handle(batch)

    def handle(self, batch: list[tuple[str, bytes]]) -> None:
        """One pass: every payload decoded and dated in arrival order (tips once their drill record
        is here, or when they have waited TIP_WAIT_S), then one chunk per stream."""
        chunks: dict[str, tuple[list[list[float]], list[float]]] = {}
        for name, payload in batch:
            try:
                if name == TIP:
                    self._tip(payload)
                else:
                    self._wrench(name, payload, chunks)
            except (CodecError, ValueError) as exc:
                self.malformed += 1
                self._error(f"{name}: {exc}", first=self.malformed == 1)
            except Exception as exc:  # a service never dies on its input
                self.errors += 1
                self._error(f"{name}: {type(exc).__name__}: {exc}", first=self.errors <= 3, trace=True)
        if self._tips:
            self._date_tips(chunks)
        for name, (values, stamps) in chunks.items():
            try:
                self.outlets[name].push_chunk(values, stamps)
            except Exception as exc:
                self.errors += 1
                self._error(f"{name}: LSL push failed: {type(exc).__name__}: {exc}", first=self.errors <= 3,
                            trace=True)
            else:
                self.samples[name] += len(values)

    def _wrench(self, name: str, payload: bytes, chunks: dict[str, tuple[list[list[float]], list[float]]]) -> None:
        views = WrenchSample.decode_views(payload)  # one record, or a buffered-mode batch
        acq = self.counter_clocks[name].many([w.ft_seq for w in views], [w.stamp for w in views])
        if name == self.s.drill_sensor and TIP in self.sources:
            self._remember(views, acq)
        if name not in self.outlets:
            return
        values, stamps = chunks.setdefault(name, ([], []))
        lsl_time = self.clock.lsl_time
        for w, t in zip(views, acq, strict=True):
            values.append([*w.force, *w.torque])
            stamps.append(lsl_time(t))

    def _remember(self, views: list[Any], acq: list[int]) -> None:
        """The drill records' acquisition times, for the tips computed from them."""
        known, order = self._drill_acq, self._drill_order
        for w, t in zip(views, acq, strict=True):
            k = (w.seq, w.stamp)
            if k not in known:
                order.append(k)
            known[k] = t
        while len(order) > self._join_max:
            known.pop(order.popleft(), None)

    def _tip(self, payload: bytes) -> None:
        views = TipForce.decode_views(payload)
        for t in views:  # schema-valid but self-contradictory: a force nobody measured
            why = tip_disagreement(t.magnitude, t.force, t.wrench)
            if why:
                raise CodecError(f"TipForce: {why}")
        now = time.monotonic()
        self._tips.extend((now, t) for t in views)

    def _date_tips(self, chunks: dict[str, tuple[list[list[float]], list[float]]]) -> None:
        """The waiting tips, oldest first, that have their drill record's time, or have waited long
        enough; the rest keep waiting (LSL gets a stream's samples in order)."""
        values, stamps = chunks.setdefault(TIP, ([], []))
        known, lsl_time, tips = self._drill_acq, self.clock.lsl_time, self._tips
        due = time.monotonic() - TIP_WAIT_S
        while tips:
            arrived, t = tips[0]
            acq = known.get((t.seq, t.stamp))
            if acq is None:
                if arrived > due:
                    break
                self.tip_unjoined += 1  # its drill record never came here: its stamp is the best left
                acq = t.stamp
            tips.popleft()
            values.append([*t.force, t.magnitude])
            stamps.append(lsl_time(acq))
        if not values:
            del chunks[TIP]

    def _error(self, text: str, *, first: bool, trace: bool = False) -> None:
        self._last_error = text
        self._last_error_mono = time.monotonic()
        if first:
            if trace:
                log.exception("lsl-outlet: %s", text)
            else:
                log.warning("lsl-outlet: a payload was dropped: %s", text)

    # --- stop ------------------------------------------------------------------------------------

    def close(self) -> None:
        self.rt.stop.set()
        for close in reversed(self._closers):
            try:
                close()
            except zenoh.ZError as exc:
                log.debug("undeclare: %s", exc)
        self._closers.clear()
        self.outlets.clear()  # pylsl destroys an outlet with its last reference: inlets see it go

    # --- health ----------------------------------------------------------------------------------

    def health(self) -> HealthSnapshot:
        clocks = list(self.counter_clocks.values())
        counters = {
            **{f"{name}_samples": n for name, n in self.samples.items()},
            "malformed": self.malformed, "errors": self.errors, "overflow": self.overflow, "missed": self.missed,
            "tip_unjoined": self.tip_unjoined,
            "receive_stamped": sum(c.untrusted for c in clocks),
            "counter_restarts": sum(c.restarts for c in clocks),
            "clock_steps": self.clock.steps,
            "consumers": sum(1 for o in list(self.outlets.values()) if o.have_consumers()),
            "queued": self.queue.qsize(),
        }
        recent = time.monotonic() - self._last_error_mono < RECENT_ERROR_S
        return HealthSnapshot(state="degraded" if recent else "ok", rate_hz=self.rate.update(sum(self.samples.values())),
                              counters=counters, last_error=self._last_error if recent else "")
