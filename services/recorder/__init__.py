"""`recorder` service: synchronized, labelled MCAP trials of every stream of the session.

One recovering zenoh-ext AdvancedSubscriber on `fsd/<session>/**` hands every sample (receive time,
sample) to a bounded deque from its callback and nothing else; the service's main thread owns all
state: it keeps a pre-trigger ring of raw samples, writes trials through `fsd_common.trialfile`,
answers `recorder/control` commands handed over from the queryable, flushes a chunk about once a
second, watches the disk reserve and publishes `recorder/status`. A clock thread measures each
service's clock offset through the `clock` queryables. On start it recovers `.part` files a crash
left behind. See docs/recorder.md.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import queue
import re
import shutil
import socket
import sqlite3
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import msgpack
import zenoh
import zenoh.ext

from fsd_common import __version__
from fsd_common.catalog import Catalog, row_from_file
from fsd_common.config import SessionConfig, redacted_text, validate
from fsd_common.errors import CodecError
from fsd_common.messages import (
    ClockReply,
    ControlReply,
    ControlRequest,
    Health,
    JointState,
    Message,
    SimTruth,
    TipAlarm,
    TipForce,
    TrialEvent,
    WrenchSample,
    all_message_types,
)
from fsd_common.rig import rig_metadata
from fsd_common.service import HealthSnapshot, RateMeter, ServiceRuntime, recovering_subscriber
from fsd_common.trialfile import (
    Recovery,
    TrialWriter,
    encode_json,
    json_encoder_for,
    part_in_use,
    recover_part,
)
from services.recorder.config import SECTION
from services.recorder.conventions import (
    LOG_SCHEMA,
    LOG_SCHEMA_NAME,
    LOG_TOPIC,
    channel_metadata,
    foxglove_log,
)
from services.recorder.messages import ClockSample, RecorderStatus

log = logging.getLogger(__name__)

SERVICE = "recorder"
LABEL_RE = re.compile(r"[a-z0-9][a-z0-9-]*")
REPLAY_MARK = b"fsd-replay"  # attachment of every sample `fsd replay` publishes
OWN_MARK = b"fsd-recorder"  # attachment of the recorder's own trial events (written directly)
CLOCK_TOPIC = "/recorder/clock"
EVENT_TOPIC = "/trial/event"
HOST = socket.gethostname()


def settings(cfg: SessionConfig) -> dict[str, Any]:
    """The recorder section with defaults (also when the session has none)."""
    return cfg.section("recorder") or validate(SECTION, {}, cfg.path, "recorder")


LABEL_MAX = 64
TEXT_MAX_BYTES = 4096  # operator, specimen, notes, a mark: a trial's words, not its data


def check_label(label: Any) -> str:
    if isinstance(label, str) and len(label) > LABEL_MAX:
        raise ValueError(f"label is {len(label)} characters long: at most {LABEL_MAX}")
    if not isinstance(label, str) or not LABEL_RE.fullmatch(label):
        raise ValueError(f"bad label {label!r}: labels match [a-z0-9][a-z0-9-]* (e.g. egg-point, freehand)")
    return label


# every control command's arguments and their types: anything else is refused before it acts
COMMAND_ARGS: dict[str, dict[str, type]] = {
    "start": {"label": str, "operator": str, "specimen": str, "notes": str, "force": bool, "include_replay": bool},
    "stop": {"outcome": str},
    "mark": {"text": str},
    "status": {},
}


def check_args(command: str, args: dict[str, Any]) -> None:
    """Raise Refused naming the first unknown or mistyped argument of `command`."""
    spec = COMMAND_ARGS[command]
    for key, value in args.items():
        want = spec.get(key)
        if want is None:
            known = ", ".join(spec) or "none"
            raise Refused(f"{command}: unknown argument {str(key)[:40]!r} (known: {known})")
        if type(value) is not want:
            raise Refused(f"{command}: {key} must be {'true or false' if want is bool else 'text'}")
        if want is str:
            try:
                check_text(f"{command} {key}", value)
            except ValueError as exc:
                raise Refused(str(exc)) from None


def check_text(name: str, value: Any) -> str:
    if not isinstance(value, str):
        raise ValueError(f"{name} must be text")
    size = len(value.encode("utf-8", "surrogatepass"))
    if size > TEXT_MAX_BYTES:
        raise ValueError(f"{name} is {size} bytes: at most {TEXT_MAX_BYTES} (put long notes in a file "
                         "and attach its name)")
    return value


# --- streams ---------------------------------------------------------------------------------------


@dataclass
class Stream:
    """What the recorder knows about one key: its topic, message class and live counters."""

    key: str
    topic: str
    cls: type[Message] | None
    ignored: bool = False
    fields: frozenset[str] = frozenset()
    slow: bool = False  # class has bytes fields: encode through the dataclass
    enc: Callable[[dict[str, Any]], bytes] | None = None
    received: int = 0
    first_recv_ns: int = 0
    last_recv_ns: int = 0
    snaps: deque[tuple[int, int]] = field(default_factory=lambda: deque(maxlen=6))  # (ns, received)
    replay_skipped: int = 0
    malformed: int = 0

    def snapshot(self, now_ns: int) -> None:
        self.snaps.append((now_ns, self.received))

    def rate_hz(self, now_ns: int) -> float:
        """Receive rate over the last ~1-2 s (from snapshots taken every 0.5 s, or since the first sample)."""
        if self.received == 0 or now_ns - self.last_recv_ns > 1_000_000_000:
            return 0.0
        base = None
        for t, n in self.snaps:
            if now_ns - t <= 2_500_000_000 and now_ns - t >= 400_000_000:
                base = (t, n)
                break
        if base is None:
            span = (self.last_recv_ns - self.first_recv_ns) / 1e9
            return (self.received - 1) / span if span > 0.05 else 0.0
        return (self.received - base[1]) / ((now_ns - base[0]) / 1e9)

    def set_class(self, cls: type[Message]) -> None:
        self.cls = cls
        self.fields = frozenset(n for n, _ in cls._fields)
        self.slow = any(v.get("contentEncoding") == "base64"
                        for v in _schema_props(cls).values())
        self.enc = json_encoder_for(cls)


def _schema_props(cls: type[Message]) -> dict[str, Any]:
    from fsd_common.messages import schema_for

    return schema_for(cls)["properties"]


GAP_NS = 200_000_000        # consecutive stamps further apart than this are a gap in trial_end
GAPS_KEPT = 50              # gaps listed per stream (all are counted)
REQUIRED_GAP_S = 0.5        # a required stream without data this long makes the trial `gaps`
BRIDGE_LOSS = ("lost", "suspect", "implausible", "malformed")  # netft-bridge counters a trial reports


@dataclass
class TrialStream:
    """Per-stream accounting inside one trial (the `trial_end` record)."""

    key: str
    schema: str
    count: int = 0
    first_stamp: int = 0
    last_stamp: int = 0
    seq_min: int | None = None
    seq_max: int | None = None
    malformed: int = 0
    replayed: int = 0
    overflow0: int = 0
    gaps: list[tuple[int, int]] = field(default_factory=list)  # (start ns, length ns) without data
    gap_count: int = 0
    implausible_stamp: int = 0  # samples stamped further than max_stamp_skew_s from their arrival

    def stamped(self, stamp: int) -> None:
        """Account one written message's acquisition stamp (span and gaps)."""
        if self.count == 0:
            self.first_stamp = self.last_stamp = stamp
            return
        if stamp - self.last_stamp > GAP_NS:
            self.gap_count += 1
            if len(self.gaps) < GAPS_KEPT:
                self.gaps.append((self.last_stamp, stamp - self.last_stamp))
        self.last_stamp = max(self.last_stamp, stamp)

    def summary(self, overflow_now: int, source: dict[str, int] | None = None) -> dict[str, Any]:
        """The stream's `trial_end` record: counts, its gaps and what its bridge lost before the wire
        (`source_lost`, `source_dropped`: the bridge's own counters over the trial)."""
        span = (self.last_stamp - self.first_stamp) / 1e9
        rate = (self.count - 1) / span if self.count > 1 and span > 0 else 0.0
        lost = 0
        if self.seq_min is not None and self.seq_max is not None:
            lost = max(0, self.seq_max - self.seq_min + 1 - self.count)
        out = {"key": self.key, "schema": self.schema, "count": self.count, "first_stamp": self.first_stamp,
               "last_stamp": self.last_stamp, "rate_hz": round(rate, 3), "lost": lost,
               "malformed": self.malformed, "overflow": overflow_now - self.overflow0,
               "replayed": self.replayed, "gap_count": self.gap_count, "implausible_stamp": self.implausible_stamp,
               "gaps": [[start, round(length / 1e9, 3)] for start, length in self.gaps],
               "gap_max_s": round(max((g for _, g in self.gaps), default=0) / 1e9, 3)}
        if source is not None:
            out.update(source)
        return out


@dataclass
class ActiveTrial:
    trial_id: str
    label: str
    seq: int
    path: Path
    writer: TrialWriter
    start_ns: int
    args: dict[str, Any]
    include_replay: bool
    state: str = "recording"  # recording | stopping
    stop_ns: int = 0
    stop_deadline_ns: int = 0
    outcome: str = ""
    streams: dict[str, TrialStream] = field(default_factory=dict)
    malformed: int = 0
    overflow0: int = 0
    overflow_by_key0: dict[str, int] = field(default_factory=dict)
    missed0: int = 0
    bridge0: dict[str, dict[str, int]] = field(default_factory=dict)  # bridge loss counters at start
    t0_mono: float = field(default_factory=time.monotonic)
    pretrigger: list[tuple[int, bytes, bytes | None, Any, Stream]] = field(default_factory=list)
    first_ns: int = 0  # receive time of the first sample written (the pre-trigger's true start)

    @property
    def messages(self) -> int:
        return sum(s.count for s in self.streams.values())


@dataclass
class Pending:
    """A control command handed from the queryable thread to the main loop."""

    command: str
    args: dict[str, Any]
    done: threading.Event = field(default_factory=threading.Event)
    ok: bool = False
    error: str = ""
    result: dict[str, Any] = field(default_factory=dict)
    abandoned: bool = False  # the asker stopped waiting: what the command did must be undone
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def reply(self, result: dict[str, Any]) -> bool:
        """Deliver the answer; False when nobody waits for it any more (undo what was done)."""
        with self._lock:
            self.ok, self.result = True, result
            self.done.set()
            return not self.abandoned

    def refuse(self, error: str) -> None:
        self.ok, self.error = False, error
        self.done.set()

    def wait(self, timeout: float) -> bool:
        """The asker's side: True with an answer; False (and abandoned) after `timeout`."""
        if self.done.wait(timeout):
            return True
        with self._lock:
            if self.done.is_set():  # answered just now
                return True
            self.abandoned = True
            return False


FLOOR_NAME = ".fsd-floor"
FLOOR_BYTES = 2_000_000  # set aside during a trial: the file's summary and the catalog fit in it
CONTROL_WAIT_S = 5.0  # how long a control request waits for the main loop


class Refused(Exception):
    """A command that changes nothing, with the reason the user sees."""


# --- the service -----------------------------------------------------------------------------------


class Recorder:
    def __init__(self, cfg: SessionConfig, name: str, stop: threading.Event) -> None:
        self.cfg = cfg
        self.name = name
        self.stop = stop
        self.s = settings(cfg)
        self.session_dir = cfg.session_dir()
        self.pre_ns = int(self.s["pretrigger_s"] * 1e9)
        self.post_ns = int(self.s["postroll_s"] * 1e9)
        self.reserve_bytes = int(self.s["reserve_mb"] * 1e6)
        self.qmax = int(self.s["queue_max"])
        self._q: deque[tuple[int, str, bytes, bytes | None, Any]] = deque()
        self._ring: deque[tuple[int, bytes, bytes | None, Any, Stream]] = deque()
        self._cmds: queue.Queue[Pending] = queue.Queue()
        self._clock_out: deque[list[ClockSample]] = deque(maxlen=16)
        self._streams: dict[str, Stream] = {}
        self._types: dict[str, type[Message]] = {}
        self.trial: ActiveTrial | None = None
        self.last_trial: dict[str, Any] = {}
        self.received = 0
        self.written = 0
        self.overflow = 0
        self.overflow_by_key: dict[str, int] = {}
        self.malformed = 0
        self.missed = 0
        self.trials = 0
        self.recovered: list[dict[str, Any]] = []
        self.last_error = ""
        self.free_bytes = 0
        self.calibration: dict[str, Any] = {}
        self.clock_best: dict[str, dict[str, Any]] = {}
        self._last_clock: list[ClockSample] = []
        self._rx_rate = RateMeter()
        self._error_at = 0.0
        self.keys_prefix = f"fsd/{cfg.session}"
        self._status_key = f"{self.keys_prefix}/{SERVICE}/status"
        self._comp_status_key = f"{self.keys_prefix}/compensator/status"
        self._bridge_health_prefix = f"{self.keys_prefix}/health/netft-bridge/"
        self.bridge_counters: dict[str, dict[str, int]] = {}  # sensor -> latest BRIDGE_LOSS counters
        self.catalog: Catalog | None = None
        self.storage_error = ""  # why data_dir cannot be used, "" when it can
        self.max_skew_ns = int(self.s["max_stamp_skew_s"] * 1e9)
        self.implausible_stamp = 0
        self._floor = self.session_dir / FLOOR_NAME

    # --- lifecycle ------------------------------------------------------------------------------

    def open_storage(self) -> str:
        """Make the session directory and open the catalog; the problem as text, or "" when usable.

        A missing, read-only or unusable data_dir is not a crash (a restart loop cannot fix it):
        the recorder runs, says why in health and status, refuses starts with the reason, and
        tries again at every start (a disk mounted later is taken)."""
        if self.catalog is not None:
            return ""
        try:
            self.session_dir.mkdir(parents=True, exist_ok=True)
            probe = self.session_dir / f".write-test-{os.getpid()}"
            probe.write_bytes(b"")
            probe.unlink()
            self.catalog = Catalog(self.cfg.data_dir)
        except (OSError, sqlite3.Error) as exc:
            self.storage_error = f"data_dir {self.cfg.data_dir} is not usable: {exc}"
            return self.storage_error
        self.storage_error = ""
        try:
            self.recover_leftovers()
        except Exception as exc:  # leftovers stay where they are; recording goes on
            self._note_error(f"crash recovery: {type(exc).__name__}: {exc}")
        return ""

    def run(self) -> None:
        if self.open_storage():
            log.error("recorder: %s; recording is refused until it is fixed", self.storage_error)
        try:
            with ServiceRuntime(self.cfg, SERVICE, self.name, self.stop) as rt:
                self.rt = rt
                self.status_pub = rt.publisher(self._status_key)
                self.event_pub = rt.publisher(rt.keys.trial_event, rate_hz=10)
                history = None
                if self.s["history_s"] > 0:
                    history = zenoh.ext.HistoryConfig(detect_late_publishers=True, max_age=self.s["history_s"])
                sub = recovering_subscriber(rt.session, rt.keys.all, self._on_sample, history=history)
                miss = sub.sample_miss_listener(self._on_miss)
                clock = threading.Thread(target=self._clock_loop, name="recorder-clock", daemon=True)
                try:
                    # the handler waits for the main loop (CONTROL_WAIT_S) on the runtime's control
                    # thread; the runtime's deadline only backs that wait up, so its own reply wins
                    rt.control(self._on_control, deadline_s=CONTROL_WAIT_S + 1.0)
                    rt.start_health(self._health)
                    clock.start()
                    log.info("recording session %r into %s (pre-trigger %.1f s, post-roll %.1f s, reserve %.0f MB)",
                             self.cfg.session, self.session_dir, self.s["pretrigger_s"], self.s["postroll_s"],
                             self.s["reserve_mb"])
                    self._loop()
                finally:
                    self.stop.set()  # (ServiceRuntime sets it on exit anyway) ends the clock thread
                    if self.trial is not None:
                        self._drain(len(self._q))  # what arrived before the stop belongs in the file
                    if self.trial is not None:
                        if self.trial.state == "recording":
                            self._event("stop", "recorder stopped")
                        self._finish_trial("complete", reason="recorder stopped")
                    self._refuse_pending("the recorder is stopping")
                    for closer in (miss.undeclare, sub.undeclare):
                        with contextlib.suppress(zenoh.ZError):
                            closer()
                    clock.join(timeout=2.0)
        finally:
            if self.catalog is not None:
                self.catalog.close()

    def _loop(self) -> None:
        next_tick = 0.0
        next_status = 0.0
        period = self.s["status_period_s"]
        while not self.stop.is_set():
            # drain before commands: after a slow step (finishing a file) the backlog must be counted
            # before a start's pre-flight measures stream rates, or they read low and the start is refused
            n = self._drain(2000)
            self._handle_commands()
            t = self.trial
            if t is not None:
                try:
                    t.writer.maybe_flush()
                except OSError as exc:
                    self._disk_failure(exc)
                    t = None
                if t is not None and t.state == "stopping" and time.time_ns() >= t.stop_deadline_ns and (
                        not self._q or self._q[0][0] > t.stop_deadline_ns):
                    self._finish_trial("complete")  # everything received inside the post-roll is written
            while self._clock_out:
                self._write_clock(self._clock_out.popleft())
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
        now_ns = time.time_ns()
        for st in self._streams.values():
            st.snapshot(now_ns)
        self._rx_rate.update(self.received)
        self.free_bytes = _free_bytes(self.session_dir)
        t = self.trial
        if t is not None and self.free_bytes < self.reserve_bytes:
            reason = (f"free space {self.free_bytes / 1e6:.1f} MB below the reserve "
                      f"{self.reserve_bytes / 1e6:.1f} MB")
            log.error("%s: stopping the trial: %s", t.trial_id, reason)
            self._event("stop", f"stopped-disk: {reason}")
            self._finish_trial("stopped-disk", reason=reason)

    # --- receive path (Zenoh threads: quick) ----------------------------------------------------

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # copy out of zenoh's buffers at once: a Sample held for long pins the receive batch it came
        # in, and zenoh stops reading (the publishers then block) once enough of them are pinned
        q = self._q
        if len(q) < self.qmax:
            att = sample.attachment
            q.append((time.time_ns(), str(sample.key_expr), sample.payload.to_bytes(),
                      att.to_bytes() if att is not None else None, sample.timestamp))
        else:
            self.overflow += 1
            k = str(sample.key_expr)
            self.overflow_by_key[k] = self.overflow_by_key.get(k, 0) + 1

    def _overflow_snapshot(self) -> dict[str, int]:
        for _ in range(10):  # zenoh threads may add a key while we copy
            try:
                return dict(self.overflow_by_key)
            except RuntimeError:
                continue
        return {}

    def _on_miss(self, miss: Any) -> None:
        self.missed += int(miss.nb)

    # --- main thread: ingest --------------------------------------------------------------------

    def _drain(self, max_n: int) -> int:
        q = self._q
        n = min(len(q), max_n)
        popleft = q.popleft
        for _ in range(n):
            try:
                self._ingest(*popleft())
            except OSError as exc:
                self._disk_failure(exc)
            except Exception as exc:  # never die on input
                self.malformed += 1
                self._note_error(f"ingest: {type(exc).__name__}: {exc}")
        return n

    def _stream(self, key: str) -> Stream:
        st = self._streams.get(key)
        if st is None:
            try:
                topic = key[len(self.keys_prefix):] if key.startswith(self.keys_prefix + "/") else "/" + key
            except Exception:
                topic = "/" + key
            st = Stream(key=key, topic=topic, cls=None)
            st.ignored = key == self._status_key or any(
                topic == p or (p.endswith("/") and topic.startswith(p)) for p in self.s["ignore"])
            cls = _class_for_topic(topic)
            if cls is not None:
                st.set_class(cls)
            self._streams[key] = st
        return st

    def _ingest(self, recv_ns: int, key: str, payload: bytes, att: bytes | None, ts: Any) -> None:
        self.received += 1
        st = self._streams.get(key) or self._stream(key)
        st.received += 1
        if st.first_recv_ns == 0:
            st.first_recv_ns = recv_ns
        st.last_recv_ns = recv_ns
        if st.ignored:
            return
        if key == self._comp_status_key:
            self._note_calibration(payload)
        elif key.startswith(self._bridge_health_prefix):
            self._note_bridge_health(key, payload)
        entry = (recv_ns, payload, att, ts, st)
        t = self.trial
        if t is not None:
            if t.state == "stopping" and recv_ns > t.stop_deadline_ns:
                self._finish_trial("complete")  # the post-roll is over: this sample is after the window
            else:
                self._write(entry)
        # always kept (during a trial too) as the raw pre-trigger buffer, decoded only if a trial
        # claims it: a trial that follows another still gets its full pre-trigger
        ring = self._ring
        ring.append(entry)
        limit = recv_ns - self.pre_ns - 200_000_000
        while ring[0][0] < limit:
            ring.popleft()

    def _write(self, entry: tuple[int, bytes, bytes | None, Any, Stream]) -> None:
        t = self.trial
        assert t is not None
        recv_ns, payload, att, ts, st = entry
        if att is not None:
            if att == OWN_MARK:
                return
            if att.startswith(REPLAY_MARK) and not (self.s["record_replayed"] or t.include_replay):
                st.replay_skipped += 1
                return
        pub_ns = ts.get_time_as_ntp64().as_nanos() if ts is not None else recv_ns
        try:
            d = msgpack.unpackb(payload)
        except Exception:
            self._malformed(st, t)
            return
        if type(d) is not dict:
            self._malformed(st, t)
            return
        if st.cls is None or d.keys() != st.fields:
            cls = st.cls or self._infer(d)
            if cls is None or st.cls is not None:
                self._malformed(st, t)
                return
            st.set_class(cls)
        cls = st.cls
        assert cls is not None
        try:  # both paths check the wire contract (types, finite numbers, int64) before anything is written
            data = encode_json(cls.from_dict(d)) if st.slow else st.enc(d)  # type: ignore[misc]
        except (ValueError, TypeError, CodecError):
            self._malformed(st, t)
            return
        ts = t.streams.get(st.topic)
        if ts is None:
            ts = t.streams[st.topic] = TrialStream(st.key, cls.SCHEMA_NAME,
                                                   overflow0=t.overflow_by_key0.get(st.key, 0))
            t.writer.channel_id(st.topic, cls, channel_metadata(self.cfg, st.topic, cls))
        stamp = d.get("stamp")
        if type(stamp) is int:
            # a stamp a day off (a sender's wrong clock, a forged sample) would put the sample where
            # no reader looks for it; replayed trials carry their old stamps on purpose
            if abs(stamp - recv_ns) > self.max_skew_ns and not (att is not None and att.startswith(REPLAY_MARK)):
                ts.implausible_stamp += 1
                self.implausible_stamp += 1
                return
            ts.stamped(stamp)
        seq = d.get("seq")
        if type(seq) is int:
            if ts.seq_min is None or seq < ts.seq_min:
                ts.seq_min = seq
            if ts.seq_max is None or seq > ts.seq_max:
                ts.seq_max = seq
        else:
            seq = None
        t.writer.write_json(st.topic, cls, data, recv_ns, pub_ns, seq)
        ts.count += 1
        self.written += 1

    def _infer(self, d: dict[str, Any]) -> type[Message] | None:
        if not self._types:
            self._types = all_message_types()
        keys = d.keys()
        for cls in self._types.values():
            if keys == {n for n, _ in cls._fields}:
                try:
                    cls.from_dict(d)
                except CodecError:
                    continue
                return cls
        return None

    def _malformed(self, st: Stream, t: ActiveTrial) -> None:
        st.malformed += 1
        self.malformed += 1
        t.malformed += 1
        ts = t.streams.get(st.topic)
        if ts is None:
            ts = t.streams[st.topic] = TrialStream(st.key, st.cls.SCHEMA_NAME if st.cls else "",
                                                   overflow0=t.overflow_by_key0.get(st.key, 0))
        ts.malformed += 1

    def _note_bridge_health(self, key: str, payload: bytes) -> None:
        """The latest loss counters of each Net F/T bridge: losses before the wire reach the trial."""
        try:
            h = Health.decode(payload)
        except CodecError:
            return
        self.bridge_counters[key[len(self._bridge_health_prefix):]] = {
            k: int(h.counters.get(k, 0)) for k in BRIDGE_LOSS}

    def _source_losses(self, t: ActiveTrial) -> dict[str, dict[str, int]]:
        """Per topic: what its bridge lost and dropped during the trial (from its health counters)."""
        out = {}
        zero = dict.fromkeys(BRIDGE_LOSS, 0)
        for sensor, now in self.bridge_counters.items():
            then = t.bridge0.get(sensor, zero)  # a bridge first heard during the trial: all of it counts
            out[f"/{sensor}/measured_cf"] = {
                "source_lost": max(0, now["lost"] - then["lost"]),
                "source_dropped": max(0, sum(now[k] - then[k] for k in BRIDGE_LOSS if k != "lost"))}
        return out

    def _required_gaps(self, t: ActiveTrial, streams: dict[str, dict[str, Any]], stop_ns: int) -> list[str]:
        """Required streams with no data for longer than REQUIRED_GAP_S inside the trial window."""
        problems = []
        for name in self.required_streams(t.label):
            topic, _ = self.stream_topic(name)
            st = streams.get(topic)
            if st is None or st["count"] == 0:
                problems.append(f"{topic}: no data")
                continue
            worst = st["gap_max_s"]
            tail = (stop_ns - st["last_stamp"]) / 1e9
            if tail > worst:
                worst = tail
            if worst > REQUIRED_GAP_S:
                problems.append(f"{topic}: {worst:.1f} s without data ({st['gap_count']} gap(s))")
        return problems

    def _note_calibration(self, payload: bytes) -> None:
        try:
            d = msgpack.unpackb(payload)
        except Exception:
            return
        if isinstance(d, dict):
            self.calibration = d

    # --- commands -------------------------------------------------------------------------------

    def _on_control(self, req: ControlRequest) -> ControlReply:
        """Control thread: hand the command to the main loop and wait (briefly) for its answer."""
        if req.command not in COMMAND_ARGS:
            return ControlReply(ok=False, error=f"unknown command {req.command!r} (start, stop, mark, status)",
                                result={})
        if self.stop.is_set():
            return ControlReply(ok=False, error="the recorder is stopping", result={})
        p = Pending(req.command, dict(req.args))
        self._cmds.put(p)
        if not p.wait(CONTROL_WAIT_S):
            what = " (a start is undone if it completes later)" if req.command == "start" else ""
            return ControlReply(ok=False, error=f"the recorder did not answer within {CONTROL_WAIT_S:g} s "
                                f"(overloaded, or the catalog is locked?){what}", result={})
        return ControlReply(ok=p.ok, error=p.error, result=p.result)

    def _handle_commands(self) -> None:
        while True:
            try:
                p = self._cmds.get_nowait()
            except queue.Empty:
                return
            after: Callable[[], None] | None = None
            if p.abandoned:  # the asker gave up before we got to it: do nothing
                continue
            try:
                check_args(p.command, p.args)
                handler = getattr(self, f"_cmd_{p.command}")
                result, after = handler(p.args)
                if not p.reply(result):
                    after = None
                    if p.command == "start":
                        self._undo_start("the start was not answered in time")
            except Refused as exc:
                p.refuse(str(exc))
            except Exception as exc:
                log.exception("command %s failed", p.command)
                p.refuse(f"{type(exc).__name__}: {exc}")
            if after is not None:
                after()
            self._publish_status()

    def _refuse_pending(self, why: str) -> None:
        while True:
            try:
                self._cmds.get_nowait().refuse(why)
            except queue.Empty:
                return

    def _cmd_status(self, args: dict[str, Any]) -> tuple[dict[str, Any], None]:
        return self.status_dict(), None

    def _cmd_start(self, args: dict[str, Any]) -> tuple[dict[str, Any], Callable[[], None]]:
        if self.trial is not None:
            t = self.trial
            what = "is stopping" if t.state == "stopping" else "is running"
            raise Refused(f"trial {t.trial_id} ({t.label}) {what}; stop it first (fsd trial stop)")
        try:
            label = check_label(args.get("label"))
        except ValueError as exc:
            raise Refused(str(exc)) from None
        meta = {k: args.get(k, "") for k in ("operator", "specimen", "notes")}  # checked by check_args
        force = args.get("force", False)
        include_replay = args.get("include_replay", False)
        if self.open_storage():
            raise Refused(f"{self.storage_error}: no trial can be recorded (check the path and its permissions)")
        self.free_bytes = _free_bytes(self.session_dir)
        if self.free_bytes < self.reserve_bytes:
            raise Refused(f"only {self.free_bytes / 1e6:.1f} MB free in {self.session_dir}, below the reserve "
                          f"of {self.reserve_bytes / 1e6:.1f} MB (recorder.reserve_mb): free space first")
        problems = self.preflight(label)
        if problems and not force:
            raise Refused(f"pre-flight for {label!r} failed: " + "; ".join(problems)
                          + " (use --force to start anyway)")
        start_ns = time.time_ns()
        day = datetime.fromtimestamp(start_ns / 1e9)
        day_dir = self.session_dir / day.strftime("%Y-%m-%d")
        day_dir.mkdir(parents=True, exist_ok=True)
        seq = _next_seq(day_dir, label)
        path = day_dir / f"{label}-{seq:03d}.mcap"
        trial_id = f"{self.cfg.session}-{day.strftime('%Y%m%d')}-{label}-{seq:03d}"
        writer = TrialWriter(path, session=self.cfg.session, chunk_size=int(self.s["chunk_mb"] * 1e6),
                             flush_interval_s=self.s["flush_s"], fsync=self.s["fsync"])
        cal_id = _calibration_id(self.calibration)
        writer.add_metadata("trial", {
            "label": label, "trial": trial_id, "seq": str(seq), "session": self.cfg.session,
            "operator": meta["operator"], "specimen": meta["specimen"], "notes": meta["notes"],
            "start_ns": str(start_ns), "pretrigger_s": str(self.s["pretrigger_s"]),
            "postroll_s": str(self.s["postroll_s"]), "host": HOST, "fsd_version": __version__,
            "config_hash": self.cfg.config_hash, "config_path": str(self.cfg.path), "calibration": cal_id,
            "forced": "true" if force and problems else "false", "preflight": "; ".join(problems),
            "replay": "true" if include_replay else "false",
        })
        rig = rig_metadata(self.cfg.rig)
        if rig:  # the lab's geometry and conventions, for `fsd calibrate` (fsd_common/rig.py)
            writer.add_metadata("rig", rig)
        writer.add_attachment("session.yaml", "application/yaml", redacted_text(self.cfg).encode(),
                              log_time_ns=start_ns)
        art = _calibration_artifact(self.calibration)
        if art is not None:
            writer.add_attachment(art[0], "application/octet-stream", art[1], log_time_ns=start_ns)
        try:
            self._hold_floor()
        except OSError as exc:
            _discard(writer)
            raise Refused(f"cannot set aside {FLOOR_BYTES // 1_000_000} MB in {self.session_dir} for the "
                          f"trial's summary and catalog: {exc.strerror or exc}: free space first") from None
        # the catalog row first: a start either fully happens (row, file, event, reply) or not at all
        assert self.catalog is not None
        try:
            self.catalog.upsert({"id": trial_id, "session": self.cfg.session, "label": label, "seq": seq,
                                 "path": str(path), "start_ns": start_ns, "status": "recording",
                                 "operator": meta["operator"], "specimen": meta["specimen"],
                                 "notes": meta["notes"], "calibration": cal_id})
        except Exception as exc:
            _discard(writer)
            self._release_floor()
            raise Refused(f"the catalog ({self.catalog.path}) could not be written: {exc}; "
                          "no trial was started") from None
        self.trial = ActiveTrial(trial_id, label, seq, path, writer, start_ns, meta, include_replay,
                                 overflow0=self.overflow, overflow_by_key0=self._overflow_snapshot(),
                                 missed0=self.missed, bridge0={k: dict(v) for k, v in self.bridge_counters.items()})
        cutoff = start_ns - self.pre_ns
        self.trial.pretrigger = [e for e in self._ring if e[0] >= cutoff]
        if self.trial.pretrigger:
            self.trial.first_ns = self.trial.pretrigger[0][0]
        self.trials += 1
        self._event("start", meta["notes"])
        if self._last_clock:
            self._write_clock(self._last_clock)
        log.info("trial %s started -> %s%s", trial_id, path, " (forced: " + "; ".join(problems) + ")"
                 if problems and force else "")
        result = self._trial_dict()
        result["warnings"] = problems
        return result, self._write_pretrigger

    def _hold_floor(self) -> None:
        """Set FLOOR_BYTES aside while a trial records: a disk that fills under it still leaves room
        to end the file with its summary and to write the catalog's true state."""
        with open(self._floor, "wb") as f:
            os.posix_fallocate(f.fileno(), 0, FLOOR_BYTES)

    def _release_floor(self) -> None:
        with contextlib.suppress(OSError):
            self._floor.unlink(missing_ok=True)

    def _undo_start(self, why: str) -> None:
        """Take back a start nobody heard about: no file, no catalog row, no trial."""
        t = self.trial
        if t is None:
            return
        self.trial = None
        self.trials -= 1
        _discard(t.writer)
        self._release_floor()
        with contextlib.suppress(Exception):
            assert self.catalog is not None
            self.catalog.delete(t.trial_id)
        log.warning("trial %s undone: %s", t.trial_id, why)

    def _write_pretrigger(self) -> None:
        """Write the ring's samples of the pre-trigger window (the ring itself stays: a later trial
        may need them too). Everything received since the start was written directly."""
        t = self.trial
        if t is None:
            return
        for entry in t.pretrigger:
            try:
                self._write(entry)
            except OSError as exc:
                self._disk_failure(exc)
                return
            except Exception as exc:
                self._note_error(f"pre-trigger: {exc}")
        t.pretrigger = []

    def _cmd_stop(self, args: dict[str, Any]) -> tuple[dict[str, Any], None]:
        t = self.trial
        if t is None or t.state != "recording":
            raise Refused("no trial is running" if t is None else f"trial {t.trial_id} is already stopping")
        outcome = args.get("outcome", "")
        t.state = "stopping"
        t.stop_ns = time.time_ns()
        t.stop_deadline_ns = t.stop_ns + self.post_ns
        t.outcome = outcome
        self._event("stop", outcome)
        log.info("trial %s stopping (post-roll %.1f s)", t.trial_id, self.post_ns / 1e9)
        return self._trial_dict(), None

    def _cmd_mark(self, args: dict[str, Any]) -> tuple[dict[str, Any], None]:
        t = self.trial
        if t is None or t.state != "recording":
            raise Refused("no trial is running: marks go inside a trial (fsd trial start LABEL)")
        text = args.get("text", "")
        if not text:
            raise Refused("a mark needs text")
        ev = self._event("mark", text)
        out = self._trial_dict()
        out["stamp"] = ev.stamp
        return out, None

    # --- pre-flight -----------------------------------------------------------------------------

    def required_streams(self, label: str) -> list[str]:
        req = self.s["required"]
        if label in req:
            names = list(req[label])
        elif "default" in req:
            names = list(req["default"])
        elif label == "freehand":
            names = ["phantom"]
        else:
            names = list(self.cfg.sensors)
            if self.cfg.robot is not None:
                names.append("robot")
        return names

    def stream_topic(self, name: str) -> tuple[str, float | None]:
        """A required stream name -> (topic, expected rate or None)."""
        if name.startswith("/"):
            return name, None
        if name in self.cfg.sensors:
            return f"/{name}/measured_cf", self.cfg.sensors[name].rate_hz
        if name == "robot":
            rate = self.cfg.robot["rate_hz"] if self.cfg.robot is not None else None
            return "/robot/measured_js", rate
        if name == "tip":
            return "/tip/measured_cf", self.cfg.sensors["drill"].rate_hz if "drill" in self.cfg.sensors else None
        return f"/{name}/measured_cf", None

    def preflight(self, label: str) -> list[str]:
        """Problems with the streams `label` needs (empty when all are alive and at rate)."""
        problems = []
        now = time.time_ns()
        tol = self.s["rate_tolerance"]
        for name in self.required_streams(label):
            topic, rate = self.stream_topic(name)
            st = self._streams.get(self.keys_prefix + topic)
            if st is None or st.received == 0:
                problems.append(f"{name} ({topic}) missing: no data received")
                continue
            age = (now - st.last_recv_ns) / 1e9
            if age > 1.0:
                problems.append(f"{name} ({topic}) missing: silent for {age:.1f} s")
                continue
            measured = st.rate_hz(now)
            if rate is not None and measured < tol * rate:
                problems.append(f"{name} ({topic}) below rate: {measured:.0f} Hz < {tol:g} x {rate:g} Hz")
        return problems

    # --- events, clock, finish --------------------------------------------------------------------

    def _event(self, kind: str, text: str) -> TrialEvent:
        t = self.trial
        ev = TrialEvent(stamp=time.time_ns(), session=self.cfg.session, trial=t.trial_id if t else "",
                        label=t.label if t else "", event=kind, text=text)
        try:
            self.event_pub.put(ev, attachment=OWN_MARK)
        except zenoh.ZError as exc:
            self._note_error(f"trial event: {exc}")
        if t is not None:
            try:
                if EVENT_TOPIC not in t.streams:
                    t.writer.channel_id(EVENT_TOPIC, TrialEvent, channel_metadata(self.cfg, EVENT_TOPIC, TrialEvent))
                t.writer.write(EVENT_TOPIC, ev, ev.stamp)
                t.writer.write_foreign(LOG_TOPIC, LOG_SCHEMA_NAME, LOG_SCHEMA, foxglove_log(ev), ev.stamp)
                t.streams.setdefault(EVENT_TOPIC, TrialStream(self.rt.keys.trial_event, TrialEvent.SCHEMA_NAME))
                ts = t.streams[EVENT_TOPIC]
                ts.first_stamp = ts.first_stamp or ev.stamp
                ts.last_stamp = ev.stamp
                ts.count += 1
            except OSError as exc:
                self._disk_failure(exc)
        return ev

    def _write_clock(self, samples: list[ClockSample]) -> None:
        self._last_clock = samples
        t = self.trial
        if t is None:
            return
        # the last round may be up to clock_period_s old: log it no earlier than the pre-trigger
        # window, so a file's first message lies inside it (the message keeps its true stamps)
        floor = t.start_ns - self.pre_ns
        try:
            for cs in samples:
                t.writer.write(CLOCK_TOPIC, cs, max(cs.t3, floor))
        except OSError as exc:
            self._disk_failure(exc)

    def _finish_trial(self, status: str, reason: str = "") -> None:
        t = self.trial
        if t is None:
            return
        self.trial = None
        self._release_floor()  # the room set aside for exactly this: the summary and the catalog
        stop_ns = t.stop_ns or time.time_ns()
        source = self._source_losses(t)
        streams = {topic: ts.summary(self.overflow_by_key.get(ts.key, 0), source.get(topic))
                   for topic, ts in sorted(t.streams.items())}
        if status == "complete":
            problems = self._required_gaps(t, streams, stop_ns)
            if problems:
                status, reason = "gaps", "required stream(s) with gaps: " + "; ".join(problems)
        final: Path | None = None
        try:
            t.writer.add_metadata("streams", {topic: json.dumps(s, sort_keys=True) for topic, s in streams.items()})
            t.writer.add_metadata("trial_end", {
                "trial": t.trial_id, "stop_ns": str(stop_ns), "end_ns": str(time.time_ns()),
                "outcome": t.outcome, "status": status, "reason": reason,
                "messages": str(t.messages), "overflow": str(self.overflow - t.overflow0),
                "malformed": str(t.malformed), "zenoh_missed": str(self.missed - t.missed0),
                "streams": json.dumps(streams, sort_keys=True),
                "clock_offsets": json.dumps(self.clock_best, sort_keys=True),
                # the configured pre-trigger is what was asked; this is what the ring held
                "pretrigger_recorded_s": f"{max(0, t.start_ns - t.first_ns) / 1e9:.3f}" if t.first_ns else "0",
            })
            final = t.writer.finish()
        except OSError as exc:
            self._note_error(f"{t.trial_id}: could not finish the file: {exc}")
            with contextlib.suppress(OSError):
                t.writer.abort()
            if status == "complete":
                status = "incomplete"
            reason = reason or f"could not finish the file: {exc}"
        path = final or t.writer.part
        self.last_trial = {"trial": t.trial_id, "label": t.label, "path": str(path), "status": status,
                           "reason": reason, "outcome": t.outcome, "messages": t.messages}
        try:
            assert self.catalog is not None
            row = row_from_file(path) if final is not None else {}
            row.update({"id": t.trial_id, "path": str(path), "status": status, "reason": reason,
                        "outcome": t.outcome, "stop_ns": stop_ns, "start_ns": t.start_ns,
                        "duration_s": (stop_ns - t.start_ns) / 1e9})
            self.catalog.upsert(row)
        except Exception as exc:
            self._note_error(f"catalog: {exc}")
        log.info("trial %s %s: %s (%d messages)%s", t.trial_id, status, path, t.messages,
                 f" — {reason}" if reason else "")
        self._publish_status()

    def _disk_failure(self, exc: OSError) -> None:
        t = self.trial
        self._note_error(f"write failed: {exc}")
        if t is not None:
            log.error("%s: write failed (%s): stopping the trial", t.trial_id, exc)
            self._finish_trial("stopped-disk", reason=f"write failed: {exc.strerror or exc}")

    def _note_error(self, text: str) -> None:
        self.last_error = text
        self._error_at = time.monotonic()
        log.warning("%s", text)

    # --- clock offsets (own thread: zenoh gets) ---------------------------------------------------

    def _clock_loop(self) -> None:
        period = self.s["clock_period_s"]
        wait = min(0.5, period)
        while not self.stop.wait(wait):
            wait = period
            try:
                samples = self.measure_clocks()
            except Exception as exc:
                log.debug("clock: %s", exc)
                continue
            if samples:
                self._clock_out.append(samples)

    def measure_clocks(self) -> list[ClockSample]:
        raw: list[ClockSample] = []
        key = self.rt.keys.clock()
        for _ in range(self.s["clock_exchanges"]):
            if self.stop.is_set():
                break
            t0 = time.time_ns()
            for r in self.rt.session.get(key, timeout=1.0, target=zenoh.QueryTarget.ALL,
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
                self.clock_best[f"{cs.service}/{cs.name}"] = {"host": cs.host, "offset_ns": cs.offset_ns,
                                                              "rtt_ns": cs.rtt_ns, "stamp": cs.stamp}
            out.append(cs)
        return out

    # --- status, health ---------------------------------------------------------------------------

    def _trial_dict(self) -> dict[str, Any]:
        t = self.trial
        if t is None:
            return {"state": "idle", **{k: self.last_trial.get(k, "") for k in ("trial", "label", "path")},
                    "elapsed_s": 0.0, "last": dict(self.last_trial)}
        return {"state": t.state, "trial": t.trial_id, "label": t.label, "path": str(t.path),
                "part": str(t.writer.part), "start_ns": t.start_ns,
                "elapsed_s": round(time.monotonic() - t.t0_mono, 3), "messages": t.messages,
                "pretrigger_s": self.s["pretrigger_s"], "postroll_s": self.s["postroll_s"]}

    def status_dict(self) -> dict[str, Any]:
        d = self._trial_dict()
        now = time.time_ns()
        d.update({
            "session": self.cfg.session, "data_dir": str(self.cfg.data_dir), "queue": len(self._q),
            "overflow": self.overflow, "malformed": self.malformed, "received": self.received,
            "written": self.written, "zenoh_missed": self.missed, "free_mb": round(self.free_bytes / 1e6, 1),
            "reserve_mb": self.reserve_bytes / 1e6, "last": dict(self.last_trial), "recovered": list(self.recovered),
            "streams": {st.topic: {"rate_hz": round(st.rate_hz(now), 1), "received": st.received,
                                   "age_s": round((now - st.last_recv_ns) / 1e9, 2)}
                        for st in self._streams.values() if not st.ignored},
            "last_error": self.storage_error or self.last_error,
        })
        return d

    def _publish_status(self) -> None:
        t = self.trial
        st = RecorderStatus(
            stamp=time.time_ns(), state=t.state if t else "idle",
            trial=t.trial_id if t else self.last_trial.get("trial", ""),
            label=t.label if t else self.last_trial.get("label", ""),
            path=str(t.path) if t else self.last_trial.get("path", ""),
            elapsed_s=float(time.monotonic() - t.t0_mono) if t else 0.0, messages=t.messages if t else 0,
            queue=len(self._q), overflow=self.overflow, malformed=self.malformed,
            free_mb=float(self.free_bytes / 1e6), last_status=self.last_trial.get("status", ""),
            last_error=self.last_error)
        try:
            self.status_pub.put(st)
        except zenoh.ZError as exc:
            log.debug("status: %s", exc)

    def _health(self) -> HealthSnapshot:
        recent = time.monotonic() - self._error_at < 10 and self._error_at > 0
        low_disk = 0 < self.free_bytes < self.reserve_bytes
        state = "degraded" if recent or low_disk or len(self._q) > self.qmax // 2 else "ok"
        if self.storage_error:
            state = "error"
        return HealthSnapshot(state=state, rate_hz=self._rx_rate.rate_hz, counters={
            "received": self.received, "written": self.written, "overflow": self.overflow,
            "malformed": self.malformed, "zenoh_missed": self.missed, "trials": self.trials,
            "implausible_stamp": self.implausible_stamp,
            "recovered": len(self.recovered), "queue": len(self._q),
            "replay_skipped": sum(s.replay_skipped for s in self._streams.values())},
            last_error=self.storage_error or self.last_error)

    # --- crash recovery ---------------------------------------------------------------------------

    def recover_leftovers(self) -> list[dict[str, Any]]:
        """Turn `.part` files a crash left behind into valid files marked incomplete in the catalog."""
        assert self.catalog is not None
        for stale in self.session_dir.rglob("*.mcap.recovering"):
            stale.unlink(missing_ok=True)
        for part in sorted(self.session_dir.rglob("*.mcap.part")):
            if part_in_use(part):  # another recorder is writing it right now
                log.warning("%s is being written by a live recorder (locked): not recovering it", part)
                continue
            try:
                info = _recover_one(part)
            except Exception as exc:
                log.error("cannot recover %s: %s (left in place)", part, exc)
                continue
            row = row_from_file(info["path"])
            row["status"] = "incomplete"
            row["reason"] = info["reason"]
            self.catalog.upsert(row)
            self.recovered.append(info)
            log.warning("recovered %s after a crash: %d messages from the chunks complete on disk; "
                        "marked incomplete in the catalog", info["path"], info["messages"])
        return self.recovered


def _discard(writer: TrialWriter) -> None:
    """Close a trial file that must not exist and remove it."""
    with contextlib.suppress(OSError):
        writer.abort().unlink(missing_ok=True)


def _recover_one(part: Path) -> dict[str, Any]:
    reason = "the recorder stopped before finishing the file (crash, kill or power loss); recovered"
    now = time.time_ns()

    def records(rec: Recovery) -> dict[str, dict[str, str]]:
        last = max(rec.last_log.values(), default=0)
        trial = rec.metadata.get("trial", {})
        streams = {t: {"count": n, "first_log": rec.first_log.get(t, 0), "last_log": rec.last_log.get(t, 0)}
                   for t, n in rec.counts.items()}
        return {
            "recovery": {"reason": reason, "recovered_ns": str(now), "messages": str(rec.messages),
                         "tail": rec.error or "clean", "last_log_ns": str(last)},
            "trial_end": {"trial": trial.get("trial", ""), "stop_ns": str(last), "status": "incomplete",
                          "outcome": "", "reason": reason, "messages": str(rec.messages),
                          "streams": json.dumps(streams, sort_keys=True)},
        }

    rec = recover_part(part, extra_metadata=records)
    return {"path": str(rec.path), "messages": rec.messages, "reason": reason, "tail": rec.error,
            "trial": rec.metadata.get("trial", {}).get("trial", "")}


# --- helpers ---------------------------------------------------------------------------------------


def _class_for_topic(topic: str) -> type[Message] | None:
    if topic == "/tip/measured_cf":
        return TipForce
    if topic.endswith("/measured_cf"):
        return WrenchSample
    if topic.endswith("/measured_js"):
        return JointState
    if topic.startswith("/health/"):
        return Health
    if topic == EVENT_TOPIC:
        return TrialEvent
    if topic == "/sim/truth":
        return SimTruth
    if topic == "/tip/alarm":
        return TipAlarm
    return None


def _next_seq(day_dir: Path, label: str) -> int:
    pat = re.compile(rf"^{re.escape(label)}-(\d+)\.mcap(\.part|\.recovering)?$")
    seqs = [int(m.group(1)) for p in day_dir.iterdir() if (m := pat.match(p.name))]
    return max(seqs, default=0) + 1


def _free_bytes(path: Path) -> int:
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    try:
        return shutil.disk_usage(p).free
    except OSError:
        return 0


def _calibration_id(status: dict[str, Any]) -> str:
    for k in ("artifact_id", "calibration", "artifact", "id"):
        v = status.get(k)
        if isinstance(v, str):
            return v
    return ""


def _calibration_artifact(status: dict[str, Any]) -> tuple[str, bytes] | None:
    """The artifact in force: inline bytes in the compensator status, or its file when readable here."""
    for k in ("artifact_bytes", "artifact_data", "data"):
        v = status.get(k)
        if isinstance(v, bytes) and v:
            return f"calibration/{_calibration_id(status) or 'artifact'}.fsdcal", v
    for k in ("artifact_path", "path"):
        v = status.get(k)
        if isinstance(v, str) and v:
            p = Path(v)
            try:
                return f"calibration/{p.name}", p.read_bytes()
            except OSError:
                return None
    return None


def run(cfg: SessionConfig, name: str = "recorder", stop: threading.Event | None = None) -> None:
    Recorder(cfg, name, stop or threading.Event()).run()
