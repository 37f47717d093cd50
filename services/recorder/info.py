"""`fsd info FILE|ID`: what a trial file holds, like `ros2 bag info` — on any MCAP file.

Per topic: messages, rate (from the acquisition times: `fsd_common.timebase`; for topics of schemas
fsd does not know, from the log times), schema, first and last log time (the file's own timeline,
as any MCAP reader shows it), gaps and losses (from the recorder's
`trial_end` record when the file has one). Trial fields (label, operator, specimen, start/end,
calibration, outcome) come from the `trial` and `trial_end` metadata; a file without them (not
written by fsd's recorder) shows its channels only.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from fsd_common.table import format_table
from fsd_common.trialfile import read_trial
from services.recorder import GAP_NS  # the recorder's gap threshold in trial_end: meaningful above 5 Hz


def trial_info(path: Path | str) -> dict[str, Any]:
    """The summary `fsd info` prints (and `--json` gives), of an MCAP file (TrialFileError otherwise)."""
    t = read_trial(path)
    meta = t.metadata.get("trial", {})
    end = t.metadata.get("trial_end", {})
    streams = _json(end.get("streams", "")) or {}
    start = _int(meta.get("start_ns"))
    stop = _int(end.get("stop_ns"))
    known = set(t.fsd_topics)
    topics: dict[str, Any] = {}
    first_all, last_all = [], []
    for topic in t.topics:
        n = t.counts.get(topic, 0)
        # the file's own timeline (what any MCAP reader shows) is log time; rates come from the
        # acquisition times, which do not carry the receive path's jitter
        logs = np.sort(np.fromiter((m.log_time for m in t.raw(topic)), dtype=np.int64)) if n else np.zeros(0)
        if topic in known and n:
            acq = t.acquisition_time(topic)
            times, clock = np.sort(acq.ns), acq.method
        else:
            times, clock = logs, "receive"
        span = (int(times[-1]) - int(times[0])) / 1e9 if times.size > 1 else 0.0
        rec = streams.get(topic, {})
        rate = (times.size - 1) / span if span > 0 else None
        if rate is not None and rate < 1e9 / GAP_NS:  # a 1 Hz status stream is not "gapped" every second
            rec = {k: v for k, v in rec.items() if k not in ("gap_count", "gap_max_s")}
        if logs.size:
            first_all.append(int(logs[0]))
            last_all.append(int(logs[-1]))
        topics[topic] = {
            "messages": n, "schema": t.schema_names.get(topic, ""),
            "rate_hz": round(rate, 3) if rate is not None else None,
            "first_ns": int(logs[0]) if logs.size else None, "last_ns": int(logs[-1]) if logs.size else None,
            "span_s": round(span, 3), "time": clock,
            "gaps": rec.get("gap_count"), "gap_max_s": rec.get("gap_max_s"),
            "lost": (int(rec.get("lost", 0)) + int(rec.get("source_lost", 0))) if rec else None,
            "malformed": rec.get("malformed"),
        }
    first = min(first_all) if first_all else None
    last = max(last_all) if last_all else None
    return {
        "path": str(t.path), "complete": t.complete, "error": t.error, "size_bytes": t.path.stat().st_size,
        "fsd_trial": bool(meta),
        "trial": meta.get("trial", ""), "label": meta.get("label", ""), "session": meta.get("session", ""),
        "operator": meta.get("operator", ""), "specimen": meta.get("specimen", ""), "notes": meta.get("notes", ""),
        "calibration": meta.get("calibration", ""),
        "status": end.get("status", "") or ("incomplete" if meta and not end else ""),
        "outcome": end.get("outcome", ""), "reason": end.get("reason", ""),
        "start_ns": start or None, "stop_ns": stop or None,
        "duration_s": round((stop - start) / 1e9, 3) if start and stop else None,
        "pretrigger_s": _float(meta.get("pretrigger_s")),
        "pretrigger_recorded_s": _float(end.get("pretrigger_recorded_s")),
        "postroll_s": _float(meta.get("postroll_s")),
        "first_ns": first, "last_ns": last,
        "file_span_s": round((last - first) / 1e9, 3) if first is not None and last is not None else None,
        "messages": sum(t.counts.values()),
        "topics": topics,
    }


def format_info(info: dict[str, Any]) -> str:
    """`trial_info` as text for a terminal."""
    lines = []

    def row(name: str, value: Any) -> None:
        if value not in (None, ""):
            lines.append(f"{name + ':':<15}{value}")

    row("File", info["path"] + ("" if info["complete"] else f"  (cut short: {info['error']})"))
    row("Size", _size(info["size_bytes"]))
    if info["fsd_trial"]:
        row("Trial", info["trial"])
        row("Label", info["label"])
        row("Session", info["session"])
        row("Operator", info["operator"])
        row("Specimen", info["specimen"])
        row("Notes", info["notes"])
        row("Status", info["status"] + (f" ({info['reason']})" if info["reason"] else ""))
        row("Outcome", info["outcome"])
        row("Calibration", info["calibration"] or "none")
        row("Start", _when(info["start_ns"]))
        row("End", _when(info["stop_ns"]))
        row("Duration", f"{info['duration_s']:.3f} s" if info["duration_s"] is not None else None)
        if info["pretrigger_s"] is not None:
            got = info["pretrigger_recorded_s"]
            row("Pre-trigger", f"{info['pretrigger_s']:g} s configured"
                + (f", {got:.3f} s recorded" if got is not None else ""))
        row("Post-roll", f"{info['postroll_s']:g} s" if info["postroll_s"] is not None else None)
    else:
        row("Note", "not an fsd trial (no trial metadata): channels only")
    if info["file_span_s"] is not None:
        row("File span", f"{_when(info['first_ns'])} .. {_when(info['last_ns'])} ({info['file_span_s']:.3f} s)")
    row("Messages", info["messages"])
    rows = []
    for topic, s in info["topics"].items():
        rows.append([topic, s["messages"], s["rate_hz"] if s["rate_hz"] is not None else "",
                     s["schema"], s["gaps"] if s["gaps"] is not None else "",
                     s["lost"] if s["lost"] is not None else ""])
    lines.append("Topics:")
    lines.append(format_table(["topic", "messages", "rate Hz", "schema", "gaps", "lost"], rows, indent="  "))
    return "\n".join(lines)


def _when(ns: int | None) -> str | None:
    if not ns:
        return None
    frac = f"{(ns % 1_000_000_000) / 1e9:.3f}"[1:]
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(ns / 1e9)) + frac


def _size(n: int) -> str:
    x = float(n)
    for unit in ("B", "KB", "MB", "GB"):
        if x < 1000 or unit == "GB":
            return f"{x:.0f} {unit}" if unit == "B" else f"{x:.1f} {unit}"
        x /= 1000
    return f"{x} B"


def _json(text: str) -> Any:
    try:
        return json.loads(text) if text else None
    except ValueError:
        return None


def _int(text: Any) -> int:
    try:
        return int(text or 0)
    except (TypeError, ValueError):
        return 0


def _float(text: Any) -> float | None:
    try:
        v = float(text)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None

