"""`recorder` service: synchronized, labelled MCAP trials of every stream of the session.

One recovering zenoh-ext AdvancedSubscriber on `fsd/<session>/**` hands every sample (receive time,
sample) to a bounded deque from its callback and nothing else (`Intake`); the service's main thread
owns all state: it keeps a pre-trigger ring of raw samples, writes trials, answers
`recorder/control` commands handed over from the runtime's control thread, flushes a chunk about
once a second, watches the disk reserve and publishes `recorder/status`. See docs/recorder.md.

The parts, each with its own state and error path (this module wires them and owns the loop):

    commands.py   command arguments and the control-thread -> main-loop hand-over (CommandDesk)
    streams.py    stream registration and message classes (StreamTable), per-trial accounting
    trial.py      the active trial: its file, samples in, events, clock rounds, its summary
    preflight.py  required streams: pre-flight before a start, gaps after the stop
    sources.py    what other services tell the trial: bridge losses, the calibration in force
    clock.py      clock-offset measurement on its own thread (ClockMeter)
    storage.py    session directory, catalog, free space, the floor set aside during a trial
    recovery.py   `.part` files a crash left behind
    status.py     recorder/status and health
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import zenoh
import zenoh.ext

from fsd_common.config import SessionConfig, validate
from fsd_common.keys import Keys, Topics
from fsd_common.messages import Message, TrialEvent, batch_len
from fsd_common.service import HealthSnapshot, Publisher, RateMeter, ServiceRuntime, recovering_subscriber
from services.recorder.clock import ClockMeter
from services.recorder.commands import (
    COMMAND_ARGS,
    CONTROL_WAIT_S,
    CommandDesk,
    check_args,
    check_label,
    check_text,
)
from services.recorder.config import SECTION
from services.recorder.preflight import REQUIRED_GAP_S, Requirements
from services.recorder.recovery import recover_leftovers
from services.recorder.sources import BridgeLosses, CalibrationInForce
from services.recorder.status import ErrorNote, Intake, health, recorder_status, status_message
from services.recorder.storage import Storage
from services.recorder.streams import GAP_NS, StreamTable, class_for_topic
from services.recorder.trial import (
    OWN_MARK,
    REPLAY_MARK,
    ActiveTrial,
    Entry,
    Totals,
    WriteRules,
)
from services.recorder.trials import TrialKeeper

__all__ = ["COMMAND_ARGS", "CONTROL_WAIT_S", "GAP_NS", "OWN_MARK", "REPLAY_MARK", "REQUIRED_GAP_S", "SERVICE",
           "Recorder", "check_args", "check_label", "check_text", "run", "settings"]

log = logging.getLogger(__name__)

SERVICE = "recorder"


def settings(cfg: SessionConfig) -> dict[str, Any]:
    """The recorder section with defaults (also when the session has none)."""
    return cfg.section("recorder") or validate(SECTION, {}, cfg.path, "recorder")


def _class_for_topic(topic: str) -> type[Message] | None:
    """The message class the recorder writes `topic` with (tests check the Foxglove layout with it)."""
    return class_for_topic(topic)


class Recorder:
    def __init__(self, cfg: SessionConfig, name: str, stop: threading.Event) -> None:
        self.cfg = cfg
        self.name = name
        self.stop = stop
        self.s = settings(cfg)
        self.keys = Keys(cfg.session)
        self.session_dir = cfg.session_dir()
        self.pre_ns = int(self.s["pretrigger_s"] * 1e9)
        self.reserve_bytes = int(self.s["reserve_mb"] * 1e6)
        self.intake = Intake(int(self.s["queue_max"]))
        self._ring: deque[Entry] = deque()  # raw samples of the last pre-trigger window (and a bit)
        self.commands = CommandDesk(stop)
        self.streams = StreamTable(self.keys, self.s["ignore"], ignored_keys=(self.keys.status(SERVICE),))
        self.required = Requirements(cfg, self.s["required"], self.s["rate_tolerance"])
        self.storage = Storage(cfg.data_dir, self.session_dir)
        self.bridges = BridgeLosses(self.keys.health("netft-bridge", ""))
        self.calibration = CalibrationInForce(class_for_topic(Topics.status("compensator")))
        self._compensator_status = self.keys.status("compensator")
        self.totals = Totals()
        self.errors = ErrorNote()
        self.rules = WriteRules(cfg, bool(self.s["record_replayed"]), int(self.s["max_stamp_skew_s"] * 1e9),
                                self.pre_ns, self.streams.infer)
        self.recovered: list[dict[str, Any]] = []
        self.clock: ClockMeter | None = None
        self.event_pub: Publisher | None = None
        self.status_pub: Publisher | None = None
        self._rx_rate = RateMeter()
        self.trials = TrialKeeper(cfg, self.s, self.keys, storage=self.storage, streams=self.streams,
                                  intake=self.intake, required=self.required, bridges=self.bridges,
                                  calibration=self.calibration, clock=lambda: self.clock, rules=self.rules,
                                  totals=self.totals, ring=self._ring, publish_event=self._put_event,
                                  note_error=self._note_error, on_finished=self._publish_status,
                                  open_storage=self.open_storage)

    # --- lifecycle ------------------------------------------------------------------------------

    def open_storage(self) -> str:
        """Open the session directory and catalog (recovering leftovers the first time); the problem
        as text, or "" when usable."""
        if self.storage.open():
            assert self.storage.catalog is not None
            try:
                self.recovered += recover_leftovers(self.session_dir, self.storage.catalog)
            except Exception as exc:  # leftovers stay where they are; recording goes on
                self._note_error(f"crash recovery: {type(exc).__name__}: {exc}")
        return self.storage.error

    def run(self) -> None:
        if self.open_storage():
            log.error("recorder: %s; recording is refused until it is fixed", self.storage.error)
        try:
            with ServiceRuntime(self.cfg, SERVICE, self.name, self.stop) as rt:
                self.status_pub = rt.publisher(self.keys.status(SERVICE))
                self.event_pub = rt.publisher(self.keys.trial_event, rate_hz=10)
                history = None
                if self.s["history_s"] > 0:
                    history = zenoh.ext.HistoryConfig(detect_late_publishers=True, max_age=self.s["history_s"])
                sub = recovering_subscriber(rt.session, self.keys.all, self.intake.on_sample, history=history)
                miss = sub.sample_miss_listener(self.intake.on_miss)
                self.clock = ClockMeter(rt.session, self.keys, period_s=self.s["clock_period_s"],
                                        exchanges=self.s["clock_exchanges"], stop=self.stop)
                try:
                    # the handler waits for the main loop (CONTROL_WAIT_S) on the runtime's control
                    # thread; the runtime's deadline only backs that wait up, so its own reply wins
                    rt.control(self.commands.on_control, deadline_s=CONTROL_WAIT_S + 1.0)
                    rt.start_health(self._health)
                    self.clock.start()
                    log.info("recording session %r into %s (pre-trigger %.1f s, post-roll %.1f s, reserve %.0f MB)",
                             self.cfg.session, self.session_dir, self.s["pretrigger_s"], self.s["postroll_s"],
                             self.s["reserve_mb"])
                    self._loop()
                finally:
                    self.stop.set()  # (ServiceRuntime sets it on exit anyway) ends the clock thread
                    if self.trials.trial is not None:
                        self._drain(len(self.intake.queue))  # what arrived before the stop belongs in the file
                    if self.trials.trial is not None:
                        if self.trials.trial.state == "recording":
                            self.trials.event("stop", "recorder stopped")
                        self.trials.finish("complete", reason="recorder stopped")
                    self.commands.refuse_all("the recorder is stopping")
                    for closer in (miss.undeclare, sub.undeclare):
                        with contextlib.suppress(zenoh.ZError):
                            closer()
                    self.clock.join(timeout=2.0)
        finally:
            self.storage.close()

    def _loop(self) -> None:
        next_tick = 0.0
        next_status = 0.0
        period = self.s["status_period_s"]
        assert self.clock is not None
        rounds = self.clock.rounds
        while not self.stop.is_set():
            # drain before commands: after a slow step (finishing a file) the backlog must be counted
            # before a start's pre-flight measures stream rates, or they read low and the start is refused
            n = self._drain(2000)
            self.commands.serve(self._command, self._unheard, self._publish_status)
            t = self.trials.trial
            if t is not None:
                try:
                    t.writer.maybe_flush()
                except OSError as exc:
                    self.trials.disk_failure(exc)
                    t = None
                if t is not None and self._postroll_over(t):
                    self.trials.finish("complete")  # everything received inside the post-roll is written
            while rounds:
                self.trials.write_clock(rounds.popleft())
            now = time.monotonic()
            if now >= next_tick:
                next_tick = now + 0.5
                self._tick()
            if now >= next_status:
                next_status = now + period
                self._publish_status()
            if n == 0:
                self.stop.wait(0.005)

    def _tick(self) -> None:
        self.streams.snapshot(time.time_ns())
        self._rx_rate.update(self.totals.received)
        free = self.storage.measure_free()
        t = self.trials.trial
        if t is not None and free < self.reserve_bytes:
            reason = (f"free space {free / 1e6:.1f} MB below the reserve "
                      f"{self.reserve_bytes / 1e6:.1f} MB")
            log.error("%s: stopping the trial: %s", t.trial_id, reason)
            self.trials.event("stop", f"stopped-disk: {reason}")
            self.trials.finish("stopped-disk", reason=reason)

    # --- main thread: ingest --------------------------------------------------------------------

    def _drain(self, max_n: int) -> int:
        q = self.intake.queue
        n = min(len(q), max_n)
        popleft = q.popleft
        for _ in range(n):
            try:
                self._ingest(*popleft())
            except OSError as exc:
                self.trials.disk_failure(exc)
            except Exception as exc:  # never die on input
                self.totals.malformed += 1
                self._note_error(f"ingest: {type(exc).__name__}: {exc}")
        return n

    def _ingest(self, recv_ns: int, key: str, payload: bytes, att: bytes | None, ts: Any) -> None:
        n = batch_len(payload)  # messages, not payloads: a buffered-mode bridge sends batches
        self.totals.received += n
        st = self.streams.by_key.get(key) or self.streams.get(key)
        st.received += n
        if st.first_recv_ns == 0:
            st.first_recv_ns = recv_ns
        st.last_recv_ns = recv_ns
        if st.ignored:
            return
        if key == self._compensator_status:
            self.calibration.note(payload)
        elif key.startswith(self.bridges.prefix):
            self.bridges.note(key, payload)
        entry = (recv_ns, payload, att, ts, st)
        t = self.trials.trial
        if t is not None:
            if t.state == "stopping" and recv_ns > t.stop_deadline_ns:
                self.trials.finish("complete")  # the post-roll is over: this sample is after the window
            else:
                t.write(entry)
        # always kept (during a trial too) as the raw pre-trigger buffer, decoded only if a trial
        # claims it: a trial that follows another still gets its full pre-trigger
        ring = self._ring
        ring.append(entry)
        limit = recv_ns - self.pre_ns - 200_000_000
        while ring[0][0] < limit:
            ring.popleft()

    # --- commands (main thread) -----------------------------------------------------------------

    def _command(self, command: str, args: dict[str, Any]) -> tuple[dict[str, Any], Callable[[], None] | None]:
        if command == "start":
            self._finish_postroll()
            return self.trials.start(args), self.trials.write_pretrigger
        if command == "stop":
            return self.trials.stop(args), None
        if command == "mark":
            return self.trials.mark(args), None
        return self.status_dict(), None

    def _finish_postroll(self) -> None:
        """A start while the last trial runs its post-roll: the post-roll ends by itself within
        postroll_s, so it is run out here (drained and finished, as the loop would) and the start
        follows, rather than refused with 'stop it first' for a trial already stopped."""
        t = self.trials.trial
        while t is not None and t.state == "stopping" and not self.stop.is_set():
            self._drain(2000)
            if self._postroll_over(t):
                self.trials.finish("complete")
                return
            self.stop.wait(0.005)

    def _postroll_over(self, t: ActiveTrial) -> bool:
        """A stopping trial's post-roll has run out and nothing received inside it is still queued."""
        q = self.intake.queue
        return t.state == "stopping" and time.time_ns() >= t.stop_deadline_ns and (
            not q or q[0][0] > t.stop_deadline_ns)

    def _unheard(self, command: str) -> None:
        if command == "start":
            self.trials.undo_start("the start was not answered in time")

    def _put_event(self, ev: TrialEvent) -> None:
        if self.event_pub is not None:
            self.event_pub.put(ev, attachment=OWN_MARK)

    def _note_error(self, text: str) -> None:
        self.errors.note(text)
        log.warning("%s", text)

    # --- status, health ---------------------------------------------------------------------------

    def status_dict(self) -> dict[str, Any]:
        return recorder_status(self.trials.trial_dict(), cfg=self.cfg, intake=self.intake, totals=self.totals,
                               free_bytes=self.storage.free, reserve_bytes=self.reserve_bytes,
                               last_trial=self.trials.last, recovered=self.recovered,
                               streams=self.streams.live(time.time_ns()),
                               last_error=self.storage.error or self.errors.text)

    def _publish_status(self) -> None:
        if self.status_pub is None:
            return
        msg = status_message(self.trials.trial, self.trials.last, intake=self.intake, totals=self.totals,
                             free_bytes=self.storage.free, last_error=self.errors.text)
        try:
            self.status_pub.put(msg)
        except zenoh.ZError as exc:
            log.debug("status: %s", exc)

    def _health(self) -> HealthSnapshot:
        return health(self.errors, intake=self.intake, totals=self.totals, free_bytes=self.storage.free,
                      reserve_bytes=self.reserve_bytes, storage_error=self.storage.error,
                      rate_hz=self._rx_rate.rate_hz, trials=self.trials.started, recovered=len(self.recovered),
                      replay_skipped=self.streams.replay_skipped(),
                      clock_refused=self.clock.refused if self.clock is not None else 0)


def run(cfg: SessionConfig, name: str = "recorder", stop: threading.Event | None = None) -> None:
    Recorder(cfg, name, stop or threading.Event()).run()
