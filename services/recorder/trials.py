"""The trial lifecycle: start (pre-flight, file, catalog row), stop with its post-roll, marks,
the recorder's own events and clock rounds in the file, finish, and undoing a start nobody heard.

`TrialKeeper` owns the active trial and the last one; it gets what it needs from the other parts
explicitly (storage, streams, intake, sources) and reports back through callbacks (publish an
event, note an error, status changed), never through the service's state."""

from __future__ import annotations

import contextlib
import logging
import time
from collections import deque
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import Any

import zenoh

from fsd_common.catalog import row_from_file
from fsd_common.config import SessionConfig
from fsd_common.keys import Keys
from fsd_common.messages import TrialEvent
from services.recorder.clock import ClockMeter
from services.recorder.commands import Refused, check_label
from services.recorder.conventions import channel_metadata
from services.recorder.messages import ClockSample
from services.recorder.preflight import Requirements
from services.recorder.sources import BridgeLosses, CalibrationInForce
from services.recorder.status import Intake, status_dict
from services.recorder.storage import FLOOR_BYTES, Storage, discard, next_seq
from services.recorder.streams import StreamTable, class_for_topic, overload_problems
from services.recorder.trial import ActiveTrial, Entry, Totals, WriteRules, create_writer

log = logging.getLogger("services.recorder")


class TrialKeeper:
    def __init__(self, cfg: SessionConfig, settings: dict[str, Any], keys: Keys, *, storage: Storage,
                 streams: StreamTable, intake: Intake, required: Requirements, bridges: BridgeLosses,
                 calibration: CalibrationInForce, clock: Callable[[], ClockMeter | None], rules: WriteRules,
                 totals: Totals, ring: deque[Entry], publish_event: Callable[[TrialEvent], None],
                 note_error: Callable[[str], None], on_finished: Callable[[], None],
                 open_storage: Callable[[], str]) -> None:
        self.cfg = cfg
        self.s = settings
        self.keys = keys
        self.session_dir: Path = storage.session_dir
        self.pre_ns = rules.pre_ns
        self.post_ns = int(settings["postroll_s"] * 1e9)
        self.reserve_bytes = int(settings["reserve_mb"] * 1e6)
        self.storage = storage
        self.streams = streams
        self.intake = intake
        self.required = required
        self.bridges = bridges
        self.calibration = calibration
        self._clock = clock
        self.rules = rules
        self.totals = totals
        self._ring = ring  # the service's pre-trigger ring: read at a start, never changed here
        self._publish_event = publish_event
        self._note_error = note_error
        self._on_finished = on_finished
        self._open_storage = open_storage  # "" when trials can be written (it retries a data_dir that failed)
        self.trial: ActiveTrial | None = None
        self.last: dict[str, Any] = {}  # the last finished trial (status)
        self.started = 0
        self._last_clock: list[ClockSample] = []

    def start(self, args: dict[str, Any]) -> dict[str, Any]:
        """Start a trial (arguments checked by commands.check_args) or raise Refused saying why."""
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
        if self._open_storage():
            raise Refused(f"{self.storage.error}: no trial can be recorded (check the path and its permissions)")
        free = self.storage.measure_free()
        if free < self.reserve_bytes:
            raise Refused(f"only {free / 1e6:.1f} MB free in {self.session_dir}, below the reserve "
                          f"of {self.reserve_bytes / 1e6:.1f} MB (recorder.reserve_mb): free space first")
        problems = self.required.preflight(label, self.streams, time.time_ns())
        if problems and not force:
            raise Refused(f"pre-flight for {label!r} failed: " + "; ".join(problems)
                          + " (use --force to start anyway)")
        start_ns = time.time_ns()
        day = datetime.fromtimestamp(start_ns / 1e9)
        day_dir = self.session_dir / day.strftime("%Y-%m-%d")
        day_dir.mkdir(parents=True, exist_ok=True)
        seq = next_seq(day_dir, label)
        path = day_dir / f"{label}-{seq:03d}.mcap"
        trial_id = f"{self.cfg.session}-{day.strftime('%Y%m%d')}-{label}-{seq:03d}"
        cal_id = self.calibration.calibration
        writer = create_writer(self.cfg, self.s, path, trial_id=trial_id, label=label, seq=seq, meta=meta,
                               start_ns=start_ns, calibration=cal_id, artifact=self.calibration.artifact(),
                               problems=problems, forced=force, include_replay=include_replay)
        try:
            self.storage.hold_floor()
        except OSError as exc:
            discard(writer)
            raise Refused(f"cannot set aside {FLOOR_BYTES // 1_000_000} MB in {self.session_dir} for the "
                          f"trial's summary and catalog: {exc.strerror or exc}: free space first") from None
        # the catalog row first: a start either fully happens (row, file, event, reply) or not at all
        catalog = self.storage.catalog
        assert catalog is not None
        try:
            catalog.upsert({"id": trial_id, "session": self.cfg.session, "label": label, "seq": seq,
                            "path": str(path), "start_ns": start_ns, "status": "recording",
                            "operator": meta["operator"], "specimen": meta["specimen"],
                            "notes": meta["notes"], "calibration": cal_id})
        except Exception as exc:
            discard(writer)
            self.storage.release_floor()
            raise Refused(f"the catalog ({catalog.path}) could not be written: {exc}; "
                          "no trial was started") from None
        t = self.trial = ActiveTrial(trial_id, label, seq, path, writer, start_ns, meta, include_replay,
                                     self.rules, self.totals, overflow0=self.intake.overflow,
                                     overflow_by_key0=self.intake.overflow_snapshot(), missed0=self.intake.missed,
                                     bridge0=self.bridges.snapshot())
        cutoff = start_ns - self.pre_ns
        t.pretrigger = [e for e in self._ring if e[0] >= cutoff]
        if t.pretrigger:
            t.first_ns = t.pretrigger[0][0]
        self.started += 1
        self.event("start", meta["notes"])
        if self._last_clock:
            self.write_clock(self._last_clock)
        log.info("trial %s started -> %s%s", trial_id, path, " (forced: " + "; ".join(problems) + ")"
                 if problems and force else "")
        result = self.trial_dict()
        result["warnings"] = problems
        return result

    def undo_start(self, why: str) -> None:
        """Take back a start nobody heard about: no file, no catalog row, no trial."""
        t = self.trial
        if t is None:
            return
        self.trial = None
        self.started -= 1
        discard(t.writer)
        self.storage.release_floor()
        with contextlib.suppress(Exception):
            assert self.storage.catalog is not None
            self.storage.catalog.delete(t.trial_id)
        log.warning("trial %s undone: %s", t.trial_id, why)

    def write_pretrigger(self) -> None:
        """Write the ring's samples of the pre-trigger window (the ring itself stays: a later trial
        may need them too). Everything received since the start was written directly."""
        t = self.trial
        if t is None:
            return
        try:
            t.write_pretrigger(self._note_error)
        except OSError as exc:
            self.disk_failure(exc)

    def stop(self, args: dict[str, Any]) -> dict[str, Any]:
        t = self.trial
        if t is None or t.state != "recording":
            raise Refused("no trial is running" if t is None else f"trial {t.trial_id} is already stopping")
        outcome = args.get("outcome", "")
        t.state = "stopping"
        t.stop_ns = time.time_ns()
        t.stop_deadline_ns = t.stop_ns + self.post_ns
        t.outcome = outcome
        self.event("stop", outcome)
        log.info("trial %s stopping (post-roll %.1f s)", t.trial_id, self.post_ns / 1e9)
        return self.trial_dict()

    def mark(self, args: dict[str, Any]) -> dict[str, Any]:
        t = self.trial
        if t is None or t.state != "recording":
            raise Refused("no trial is running: marks go inside a trial (fsd trial start LABEL)")
        text = args.get("text", "")
        if not text:
            raise Refused("a mark needs text")
        ev = self.event("mark", text)
        out = self.trial_dict()
        out["stamp"] = ev.stamp
        return out

    # --- events, clock, finish --------------------------------------------------------------------

    def event(self, kind: str, text: str) -> TrialEvent:
        t = self.trial
        ev = TrialEvent(stamp=time.time_ns(), session=self.cfg.session, trial=t.trial_id if t else "",
                        label=t.label if t else "", event=kind, text=text)
        try:
            self._publish_event(ev)
        except zenoh.ZError as exc:
            self._note_error(f"trial event: {exc}")
        if t is not None:
            try:
                t.write_event(ev, self.keys.trial_event)
            except OSError as exc:
                self.disk_failure(exc)
        return ev

    def write_clock(self, samples: list[ClockSample]) -> None:
        self._last_clock = samples
        t = self.trial
        if t is None:
            return
        try:
            t.write_clock(samples)
        except OSError as exc:
            self.disk_failure(exc)

    def finish(self, status: str, reason: str = "") -> None:
        t = self.trial
        if t is None:
            return
        self.trial = None
        self.storage.release_floor()  # the room set aside for exactly this: the summary and the catalog
        done = t.finish(status, reason, overflow_by_key=self.intake.overflow_by_key, overflow=self.intake.overflow,
                        missed=self.intake.missed, source=self.bridges.since(t.bridge0),
                        clock_offsets=self._best_offsets(),
                        gaps=self.required.gaps, overload=self.overload)
        if done.error:
            self._note_error(done.error)
        self.last = {"trial": t.trial_id, "label": t.label, "path": str(done.path), "status": done.status,
                           "reason": done.reason, "outcome": t.outcome, "messages": t.messages}
        try:
            assert self.storage.catalog is not None
            row = row_from_file(done.path) if done.complete_file else {}
            row.update({"id": t.trial_id, "path": str(done.path), "status": done.status, "reason": done.reason,
                        "outcome": t.outcome, "stop_ns": done.stop_ns, "start_ns": t.start_ns,
                        "duration_s": (done.stop_ns - t.start_ns) / 1e9})
            self.storage.catalog.upsert(row)
        except Exception as exc:
            self._note_error(f"catalog: {exc}")
        log.info("trial %s %s: %s (%d messages)%s", t.trial_id, done.status, done.path, t.messages,
                 f" — {done.reason}" if done.reason else "")
        self._on_finished()

    def overload(self, label: str, summaries: dict[str, dict[str, Any]], load: dict[str, Any]) -> list[str]:
        """The required streams of `label` past the overload rule, with their figures (docs/overload.md);
        each stream's source is the service whose clock stamps it (`stamp_clock`)."""
        required = []
        for name in self.required.streams(label):
            topic, rate = self.required.topic(name)
            cls = class_for_topic(topic)
            source = channel_metadata(self.cfg, topic, cls)["stamp_clock"] if cls is not None else ""
            required.append((topic, rate, source))
        return overload_problems(required, summaries, load)

    def disk_failure(self, exc: OSError) -> None:
        t = self.trial
        self._note_error(f"write failed: {exc}")
        if t is not None:
            log.error("%s: write failed (%s): stopping the trial", t.trial_id, exc)
            self.finish("stopped-disk", reason=f"write failed: {exc.strerror or exc}")

    def _best_offsets(self) -> dict[str, Any]:
        meter = self._clock()
        return meter.best if meter is not None else {}

    def trial_dict(self) -> dict[str, Any]:
        return status_dict(self.trial, self.last, self.s)
