"""Crash recovery: `.part` files a crash left behind become valid files, marked incomplete in the
catalog. A `.part` locked by a live recorder is never taken."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

from fsd_common.catalog import Catalog, row_from_file
from fsd_common.trialfile import Recovery, part_in_use, recover_part

log = logging.getLogger(__name__)

REASON = "the recorder stopped before finishing the file (crash, kill or power loss); recovered"


def recover_leftovers(session_dir: Path, catalog: Catalog) -> list[dict[str, Any]]:
    """Recover every unlocked `.part` under `session_dir`; what was recovered (path, messages, ...)."""
    recovered = []
    for stale in session_dir.rglob("*.mcap.recovering"):
        stale.unlink(missing_ok=True)
    for part in sorted(session_dir.rglob("*.mcap.part")):
        if part_in_use(part):  # another recorder is writing it right now
            log.warning("%s is being written by a live recorder (locked): not recovering it", part)
            continue
        try:
            info = recover_one(part)
        except Exception as exc:
            log.error("cannot recover %s: %s (left in place)", part, exc)
            continue
        row = row_from_file(info["path"])
        row["status"] = "incomplete"
        row["reason"] = info["reason"]
        catalog.upsert(row)
        recovered.append(info)
        log.warning("recovered %s after a crash: %d messages from the chunks complete on disk; "
                    "marked incomplete in the catalog", info["path"], info["messages"])
    return recovered


def recover_one(part: Path) -> dict[str, Any]:
    now = time.time_ns()

    def records(rec: Recovery) -> dict[str, dict[str, str]]:
        last = max(rec.last_log.values(), default=0)
        trial = rec.metadata.get("trial", {})
        streams = {t: {"count": n, "first_log": rec.first_log.get(t, 0), "last_log": rec.last_log.get(t, 0)}
                   for t, n in rec.counts.items()}
        return {
            "recovery": {"reason": REASON, "recovered_ns": str(now), "messages": str(rec.messages),
                         "tail": rec.error or "clean", "last_log_ns": str(last)},
            "trial_end": {"trial": trial.get("trial", ""), "stop_ns": str(last), "status": "incomplete",
                          "outcome": "", "reason": REASON, "messages": str(rec.messages),
                          "streams": json.dumps(streams, sort_keys=True)},
        }

    rec = recover_part(part, extra_metadata=records)
    return {"path": str(rec.path), "messages": rec.messages, "reason": REASON, "tail": rec.error,
            "trial": rec.metadata.get("trial", {}).get("trial", "")}
