"""The recorder's intake counters, its status (`recorder/status`, the `status` command) and health:
built from what the parts hand over, nothing kept here but the last error."""

from __future__ import annotations

import time
from collections import deque
from typing import Any

import zenoh

from fsd_common.config import SessionConfig
from fsd_common.service import HealthSnapshot
from services.recorder.messages import RecorderStatus
from services.recorder.trial import ActiveTrial, Totals


class Intake:
    """The receive path (Zenoh threads: quick): every sample into a bounded deque, nothing else."""

    def __init__(self, queue_max: int) -> None:
        self.queue_max = queue_max
        self.queue: deque[tuple[int, str, bytes, bytes | None, Any]] = deque()
        self.overflow = 0
        self.overflow_by_key: dict[str, int] = {}
        self.missed = 0

    def on_sample(self, sample: zenoh.Sample) -> None:
        # copy out of zenoh's buffers at once: a Sample held for long pins the receive batch it came
        # in, and zenoh stops reading (the publishers then block) once enough of them are pinned
        q = self.queue
        if len(q) < self.queue_max:
            att = sample.attachment
            q.append((time.time_ns(), str(sample.key_expr), sample.payload.to_bytes(),
                      att.to_bytes() if att is not None else None, sample.timestamp))
        else:
            self.overflow += 1
            k = str(sample.key_expr)
            self.overflow_by_key[k] = self.overflow_by_key.get(k, 0) + 1

    def on_miss(self, miss: Any) -> None:
        self.missed += int(miss.nb)

    def overflow_snapshot(self) -> dict[str, int]:
        for _ in range(10):  # zenoh threads may add a key while we copy
            try:
                return dict(self.overflow_by_key)
            except RuntimeError:
                continue
        return {}


class ErrorNote:
    """The last problem and when it happened (health is degraded for 10 s after one)."""

    def __init__(self) -> None:
        self.text = ""
        self.at = 0.0

    def note(self, text: str) -> None:
        self.text = text
        self.at = time.monotonic()

    def recent(self) -> bool:
        return self.at > 0 and time.monotonic() - self.at < 10


def status_dict(t: ActiveTrial | None, last_trial: dict[str, Any], settings: dict[str, Any]) -> dict[str, Any]:
    """The trial part of a status (and every command's reply)."""
    if t is None:
        return {"state": "idle", **{k: last_trial.get(k, "") for k in ("trial", "label", "path")},
                "elapsed_s": 0.0, "last": dict(last_trial)}
    return {"state": t.state, "trial": t.trial_id, "label": t.label, "path": str(t.path),
            "part": str(t.writer.part), "start_ns": t.start_ns,
            "elapsed_s": round(time.monotonic() - t.t0_mono, 3), "messages": t.messages,
            "pretrigger_s": settings["pretrigger_s"], "postroll_s": settings["postroll_s"]}


def recorder_status(trial: dict[str, Any], *, cfg: SessionConfig, intake: Intake, totals: Totals, free_bytes: int,
                    reserve_bytes: int, last_trial: dict[str, Any], recovered: list[dict[str, Any]],
                    streams: dict[str, dict[str, Any]], last_error: str) -> dict[str, Any]:
    """What the `status` command answers."""
    d = dict(trial)
    d.update({
        "session": cfg.session, "data_dir": str(cfg.data_dir), "queue": len(intake.queue),
        "overflow": intake.overflow, "malformed": totals.malformed, "received": totals.received,
        "written": totals.written, "zenoh_missed": intake.missed, "free_mb": round(free_bytes / 1e6, 1),
        "reserve_mb": reserve_bytes / 1e6, "last": dict(last_trial), "recovered": list(recovered),
        "streams": streams, "last_error": last_error,
    })
    return d


def status_message(t: ActiveTrial | None, last_trial: dict[str, Any], *, intake: Intake, totals: Totals,
                   free_bytes: int, last_error: str) -> RecorderStatus:
    """What `recorder/status` publishes."""
    return RecorderStatus(
        stamp=time.time_ns(), state=t.state if t else "idle",
        trial=t.trial_id if t else last_trial.get("trial", ""),
        label=t.label if t else last_trial.get("label", ""),
        path=str(t.path) if t else last_trial.get("path", ""),
        elapsed_s=float(time.monotonic() - t.t0_mono) if t else 0.0, messages=t.messages if t else 0,
        queue=len(intake.queue), overflow=intake.overflow, malformed=totals.malformed,
        free_mb=float(free_bytes / 1e6), last_status=last_trial.get("status", ""),
        last_error=last_error)


def health(errors: ErrorNote, *, intake: Intake, totals: Totals, free_bytes: int, reserve_bytes: int,
           storage_error: str, rate_hz: float, trials: int, recovered: int, replay_skipped: int,
           clock_refused: int) -> HealthSnapshot:
    low_disk = 0 < free_bytes < reserve_bytes
    state = "degraded" if errors.recent() or low_disk or len(intake.queue) > intake.queue_max // 2 else "ok"
    if storage_error:
        state = "error"
    # the recorder's input lag (written minus stamp) is measured while it records: outside a trial it
    # decodes nothing; the age of the oldest queued sample says how far behind it is at any time
    try:
        queue_age_ms = max(0, (time.time_ns() - intake.queue[0][0]) // 1_000_000) if intake.queue else 0
    except IndexError:  # emptied by the main loop meanwhile
        queue_age_ms = 0
    return HealthSnapshot(state=state, rate_hz=rate_hz, lag=totals.lag, counters={
        "received": totals.received, "written": totals.written, "overflow": intake.overflow,
        "malformed": totals.malformed, "zenoh_missed": intake.missed, "trials": trials,
        "implausible_stamp": totals.implausible_stamp,
        "recovered": recovered, "queue": len(intake.queue),
        "replay_skipped": replay_skipped, "clock_refused": clock_refused, "queue_age_ms": queue_age_ms},
        last_error=storage_error or errors.text)
