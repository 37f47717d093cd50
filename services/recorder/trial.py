"""One trial being recorded: its file, the accounting of each stream in it, and its summary.

The recorder's main thread owns an `ActiveTrial` while a trial runs and calls it with each sample;
file errors (OSError) go back to the caller, which stops the trial (`stopped-disk`)."""

from __future__ import annotations

import contextlib
import json
import os
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fsd_common import __version__
from fsd_common.config import SessionConfig, redacted_text
from fsd_common.errors import CodecError
from fsd_common.keys import Topics
from fsd_common.load import LagWindow
from fsd_common.messages import Health, Message, TipForce, TrialEvent, decode_fields, tip_disagreement
from fsd_common.rig import rig_metadata
from fsd_common.trialfile import TrialWriter, encode_json
from services.recorder.conventions import (
    LOG_SCHEMA,
    LOG_SCHEMA_NAME,
    LOG_TOPIC,
    channel_metadata,
    foxglove_log,
)
from services.recorder.messages import ClockSample
from services.recorder.streams import Stream, TrialStream

HOST = socket.gethostname()
REPLAY_MARK = b"fsd-replay"  # attachment of every sample `fsd replay` publishes
OWN_MARK = b"fsd-recorder"  # attachment of the recorder's own trial events (written directly)

# (receive ns, payload, attachment, zenoh timestamp, stream): one sample as the recorder keeps it
Entry = tuple[int, bytes, "bytes | None", Any, Stream]


@dataclass
class Totals:
    """Recorder-wide counters a trial adds to (status and health read them)."""

    received: int = 0
    written: int = 0
    malformed: int = 0
    implausible_stamp: int = 0
    lag: LagWindow = field(default_factory=LagWindow)  # the recorder's input lag (health): written - stamp


@dataclass(frozen=True)
class WriteRules:
    """What decides whether and how a sample enters a file."""

    cfg: SessionConfig  # for channel metadata (which clock each channel's stamps are on)
    record_replayed: bool  # recorder.record_replayed
    max_skew_ns: int  # recorder.max_stamp_skew_s
    pre_ns: int  # recorder.pretrigger_s
    infer: Callable[[dict[str, Any]], type[Message] | None]  # the class of a payload on an unknown topic


def create_writer(cfg: SessionConfig, settings: dict[str, Any], path: Path, *, trial_id: str, label: str,
                  seq: int, meta: dict[str, str], start_ns: int, calibration: str,
                  artifact: tuple[str, bytes] | None, problems: list[str], forced: bool,
                  include_replay: bool) -> TrialWriter:
    """A new trial file with its `trial` (and `rig`) metadata and attachments: the session file
    (credentials redacted) and the calibration artifact in force."""
    # the acquisition times are written in by a child process once the file is in place: in the
    # recorder the rewrite would hold up the next start (fsd_common.trialfile.times_in_background)
    writer = TrialWriter(path, session=cfg.session, chunk_size=int(settings["chunk_mb"] * 1e6),
                         flush_interval_s=settings["flush_s"], fsync=settings["fsync"], acq_times="background")
    writer.add_metadata("trial", {
        "label": label, "trial": trial_id, "seq": str(seq), "session": cfg.session,
        "operator": meta["operator"], "specimen": meta["specimen"], "notes": meta["notes"],
        "start_ns": str(start_ns), "pretrigger_s": str(settings["pretrigger_s"]),
        "postroll_s": str(settings["postroll_s"]), "host": HOST, "fsd_version": __version__,
        "config_hash": cfg.config_hash, "config_path": str(cfg.path), "calibration": calibration,
        "forced": "true" if forced and problems else "false", "preflight": "; ".join(problems),
        "replay": "true" if include_replay else "false",
    })
    rig = rig_metadata(cfg.rig)
    if rig:  # the lab's geometry and conventions, for `fsd calibrate` (fsd_common/rig.py)
        writer.add_metadata("rig", rig)
    writer.add_attachment("session.yaml", "application/yaml", redacted_text(cfg).encode(), log_time_ns=start_ns)
    if artifact is not None:
        writer.add_attachment(artifact[0], "application/octet-stream", artifact[1], log_time_ns=start_ns)
    return writer


@dataclass
class FinishedFile:
    """What closing a trial's file gave: where it is, its final status and why."""

    path: Path
    complete_file: bool  # False: the file could not be finished (its .part is what there is)
    status: str
    reason: str
    stop_ns: int
    error: str = ""  # why finishing failed, "" when it did not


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
    rules: WriteRules
    totals: Totals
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
    pretrigger: list[Entry] = field(default_factory=list)
    first_ns: int = 0  # receive time of the first sample written (the pre-trigger's true start)
    load: dict[str, dict[str, int]] = field(default_factory=dict)  # service/name -> its load over the trial
    live: bool = True  # False while the pre-trigger is written (those samples waited in the ring on purpose)

    @property
    def messages(self) -> int:
        return sum(s.count for s in self.streams.values())

    # --- samples --------------------------------------------------------------------------------

    def write(self, entry: Entry) -> None:
        recv_ns, payload, att, ts, st = entry
        now_ns = time.time_ns()
        if att is not None:
            if att == OWN_MARK:
                return
            if att.startswith(REPLAY_MARK) and not (self.rules.record_replayed or self.include_replay):
                st.replay_skipped += 1
                return
        pub_ns = ts.get_time_as_ntp64().as_nanos() if ts is not None else recv_ns
        if st.cls is None:  # a topic fsd_common.keys does not name: the first payload tells its class
            try:
                cls = self.rules.infer(decode_fields(payload))
            except CodecError:
                cls = None
            if cls is None:
                self.count_malformed(st)
                return
            st.set_class(cls)
        cls = st.cls
        assert cls is not None
        try:  # the shared codec checks the wire contract (fields, types, finite numbers, int64)
            msgs = cls.decode_many(payload)  # one message, or a batch (RDT buffered mode)
        except CodecError:
            self.count_malformed(st)
            return
        for msg in msgs:  # each its own MCAP message: files never hold batches
            if cls is TipForce and tip_disagreement(msg.magnitude, msg.force, msg.wrench):  # type: ignore[attr-defined]
                self.count_malformed(st)  # schema-valid but self-contradictory: no file holds it
                continue
            self._write_one(st, cls, msg, recv_ns, pub_ns, att, now_ns)

    def _write_one(self, st: Stream, cls: type[Message], msg: Message, recv_ns: int, pub_ns: int,
                   att: bytes | None, now_ns: int) -> None:
        data = encode_json(msg, checked=True)  # decode refused non-finite numbers
        tst = self.streams.get(st.topic)
        if tst is None:
            tst = self.streams[st.topic] = TrialStream(st.key, cls.SCHEMA_NAME,
                                                       overflow0=self.overflow_by_key0.get(st.key, 0))
            self.writer.channel_id(st.topic, cls, channel_metadata(self.rules.cfg, st.topic, cls))
        stamp = getattr(msg, "stamp", None)
        if type(stamp) is int:
            # a stamp a day off (a sender's wrong clock, a forged sample) would put the sample where
            # no reader looks for it; replayed trials carry their old stamps on purpose
            replayed = att is not None and att.startswith(REPLAY_MARK)
            if abs(stamp - recv_ns) > self.rules.max_skew_ns and not replayed:
                tst.implausible_stamp += 1
                self.totals.implausible_stamp += 1
                return
            tst.stamped(stamp)
            if not replayed:  # a replayed sample's stamp is from the day it was recorded
                tst.lag.add(recv_ns - stamp)  # what the senders and the network made of it
                if self.live:
                    self.totals.lag.add(now_ns - stamp)  # ... and the recorder's own queue
        if cls is Health:
            self._note_load(msg)  # type: ignore[arg-type]
        seq = getattr(msg, "seq", None)
        if type(seq) is int:
            tst.sequenced(seq)
        else:
            seq = None
        self.writer.write_json(st.topic, cls, data, recv_ns, pub_ns, seq)
        tst.count += 1
        self.totals.written += 1

    def _note_load(self, h: Health) -> None:
        """A service's load figures (fsd_common.load) from its health, over the trial: the first and
        last stall count, the largest CPU share, lag p99 and stall."""
        c = h.counters
        if "cpu_permille" not in c:  # a service of an fsd without load figures
            return
        who = f"{h.service}/{h.name}"
        acc = self.load.get(who)
        if acc is None:
            acc = self.load[who] = {"n": 0, "cpu_sum": 0, "cpu_max": 0, "lag_p99_max_us": 0, "stall_max_ms": 0,
                                    "lag_n": 0, "lag_late": 0, "stalls0": c.get("stalls", 0),
                                    "stalls": c.get("stalls", 0)}
        acc["n"] += 1
        acc["cpu_sum"] += c["cpu_permille"]
        acc["cpu_max"] = max(acc["cpu_max"], c["cpu_permille"])
        acc["lag_n"] += c.get("lag_n", 0)
        acc["lag_late"] += c.get("lag_late", 0)
        acc["lag_p99_max_us"] = max(acc["lag_p99_max_us"], c.get("lag_p99_us", 0))
        acc["stall_max_ms"] = max(acc["stall_max_ms"], c.get("stall_max_ms", 0))
        acc["stalls"] = c.get("stalls", 0)

    def load_summary(self) -> dict[str, Any]:
        """trial_end's `load`: per service its CPU share (% of one core, mean and max of its health
        periods), its input lag (samples measured, the share later than OVERLOAD_LAG_P99_S, the
        largest period p99 in ms), the longest stall (ms) and the stalls during the trial; the host's
        load average and cores."""
        out: dict[str, Any] = {}
        for who, a in sorted(self.load.items()):
            out[who] = {"cpu_mean_pct": round(a["cpu_sum"] / a["n"] / 10, 1), "cpu_max_pct": round(a["cpu_max"] / 10, 1),
                        "lag_n": a["lag_n"], "lag_late_pct": round(100 * a["lag_late"] / a["lag_n"], 2) if a["lag_n"] else 0.0,
                        "lag_p99_max_ms": round(a["lag_p99_max_us"] / 1e3, 1), "stall_max_ms": a["stall_max_ms"],
                        "stalls": max(0, a["stalls"] - a["stalls0"])}
        try:
            load1 = os.getloadavg()[0]
        except OSError:
            load1 = -1.0
        return {"services": out, "host_load1": round(load1, 2), "host_cores": os.cpu_count() or 0}

    def count_malformed(self, st: Stream) -> None:
        st.malformed += 1
        self.totals.malformed += 1
        self.malformed += 1
        tst = self.streams.get(st.topic)
        if tst is None:
            tst = self.streams[st.topic] = TrialStream(st.key, st.cls.SCHEMA_NAME if st.cls else "",
                                                       overflow0=self.overflow_by_key0.get(st.key, 0))
        tst.malformed += 1

    def write_pretrigger(self, note_error: Callable[[str], None]) -> None:
        """Write the ring's samples of the pre-trigger window (taken at the start). A file error
        propagates; anything else is noted and the next sample is tried."""
        self.live = False
        try:
            for entry in self.pretrigger:
                try:
                    self.write(entry)
                except OSError:
                    raise
                except Exception as exc:
                    note_error(f"pre-trigger: {exc}")
        finally:
            self.live = True
        self.pretrigger = []

    # --- the recorder's own records -------------------------------------------------------------

    def write_event(self, ev: TrialEvent, key: str) -> None:
        """A trial event into the file, with its foxglove.Log copy."""
        topic = Topics.TRIAL_EVENT
        if topic not in self.streams:
            self.writer.channel_id(topic, TrialEvent, channel_metadata(self.rules.cfg, topic, TrialEvent))
        self.writer.write(topic, ev, ev.stamp)
        self.writer.write_foreign(LOG_TOPIC, LOG_SCHEMA_NAME, LOG_SCHEMA, foxglove_log(ev), ev.stamp)
        self.streams.setdefault(topic, TrialStream(key, TrialEvent.SCHEMA_NAME))
        tst = self.streams[topic]
        tst.first_stamp = tst.first_stamp or ev.stamp
        tst.last_stamp = ev.stamp
        tst.count += 1

    def write_clock(self, samples: list[ClockSample]) -> None:
        # the last round may be up to clock_period_s old: log it no earlier than the pre-trigger
        # window, so a file's first message lies inside it (the message keeps its true stamps)
        floor = self.start_ns - self.rules.pre_ns
        for cs in samples:
            self.writer.write(Topics.RECORDER_CLOCK, cs, max(cs.t3, floor))

    # --- the end --------------------------------------------------------------------------------

    def finish(self, status: str, reason: str, *, overflow_by_key: dict[str, int], overflow: int, missed: int,
               source: dict[str, dict[str, int]], clock_offsets: dict[str, Any],
               gaps: Callable[[str, dict[str, dict[str, Any]], int], list[str]],
               overload: Callable[[str, dict[str, dict[str, Any]], dict[str, Any]], list[str]] | None = None,
               ) -> FinishedFile:
        """Write the summary (`streams`, `trial_end`) and close the file. `gaps(label, summaries,
        stop_ns)` names required streams with gaps: a complete trial with any is `gaps`.
        `overload(label, summaries, load)` names required streams past the overload rule
        (streams.overload_problems): a complete trial with any is `overloaded`; a `gaps` one keeps
        its status and says it in its reason too (docs/overload.md)."""
        stop_ns = self.stop_ns or time.time_ns()
        streams = {topic: tst.summary(overflow_by_key.get(tst.key, 0), source.get(topic))
                   for topic, tst in sorted(self.streams.items())}
        load = self.load_summary()
        if status == "complete":
            problems = gaps(self.label, streams, stop_ns)
            if problems:
                status, reason = "gaps", "required stream(s) with gaps: " + "; ".join(problems)
            slow = overload(self.label, streams, load) if overload is not None else []
            if slow:
                figures = "; ".join(slow) + "; " + load_text(load)
                if status == "complete":
                    status, reason = "overloaded", "required stream(s) overloaded: " + figures
                else:
                    reason += "; also overloaded: " + figures
        try:
            self.writer.add_metadata("streams", {topic: json.dumps(s, sort_keys=True) for topic, s in streams.items()})
            self.writer.add_metadata("trial_end", {
                "trial": self.trial_id, "stop_ns": str(stop_ns), "end_ns": str(time.time_ns()),
                "outcome": self.outcome, "status": status, "reason": reason,
                "messages": str(self.messages), "overflow": str(overflow - self.overflow0),
                "malformed": str(self.malformed), "zenoh_missed": str(missed - self.missed0),
                "streams": json.dumps(streams, sort_keys=True),
                "clock_offsets": json.dumps(clock_offsets, sort_keys=True),
                "load": json.dumps(load, sort_keys=True),
                # the configured pre-trigger is what was asked; this is what the ring held
                "pretrigger_recorded_s": f"{max(0, self.start_ns - self.first_ns) / 1e9:.3f}" if self.first_ns else "0",
            })
            return FinishedFile(self.writer.finish(), True, status, reason, stop_ns)
        except OSError as exc:
            with contextlib.suppress(OSError):
                self.writer.abort()
            if status == "complete":
                status = "incomplete"
            return FinishedFile(self.writer.part, False, status, reason or f"could not finish the file: {exc}",
                                stop_ns, error=f"{self.trial_id}: could not finish the file: {exc}")


def load_text(load: dict[str, Any], most: int = 4) -> str:
    """The services' load over a trial in one line (for an `overloaded` reason): the busiest first,
    with their stalls, then the host's load average."""
    services = load.get("services", {})
    ranked = sorted(services.items(), key=lambda kv: (-kv[1]["stalls"], -kv[1]["cpu_mean_pct"]))[:most]
    parts = [f"{who} cpu {v['cpu_mean_pct']:.0f}% (max {v['cpu_max_pct']:.0f}%), {v['stalls']} stall(s)"
             + (f" up to {v['stall_max_ms']} ms" if v["stalls"] else "") for who, v in ranked]
    host = f"host load {load.get('host_load1', -1):.1f} on {load.get('host_cores', 0)} cores"
    return ", ".join(parts + [host]) if parts else host
