"""The trial catalog: one SQLite file in data_dir (`<data_dir>/catalog.sqlite`) indexing every trial.

The files are the truth; the catalog is an index that `reindex()` rebuilds from them (keeping the
exclusions and analysis metrics it already had). The rows and queries are `fsd_common.catalogdb`;
this module adds what needs the trial-file reader (reindex, `row_from_file`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from fsd_common.catalogdb import CATALOG_NAME, STATUSES, CatalogDB, CatalogError, parse_since
from fsd_common.trialfile import trial_summary

__all__ = ["CATALOG_NAME", "STATUSES", "Catalog", "CatalogError", "parse_since", "row_from_file"]


class Catalog(CatalogDB):
    """`with Catalog(data_dir) as cat: cat.list(label="egg-point")`. Safe across processes (SQLite)."""

    # --- rebuild from files ---------------------------------------------------------------------

    def reindex(self) -> dict[str, int]:
        """Rebuild every row from the trial files under data_dir (exclusions and metrics are kept)."""
        keep = {r["id"]: r for r in self.list()}
        found = 0
        bad = 0
        seen: set[str] = set()
        for path in sorted(self.data_dir.rglob("*.mcap")):
            try:
                row = row_from_file(path)
            except Exception:
                bad += 1
                continue
            old = keep.get(row["id"])
            if old is not None:
                row["excluded"] = old["excluded"]
                row["exclude_reason"] = old["exclude_reason"]
                row["metrics"] = {**old["metrics"], **row.get("metrics", {})}
            self.upsert(row)
            seen.add(row["id"])
            found += 1
        removed = 0
        for tid, old in keep.items():
            if tid not in seen and not self.abspath(old).exists():
                self.delete(tid)
                removed += 1
        return {"indexed": found, "unreadable": bad, "removed": removed}


def row_from_file(path: Path | str) -> dict[str, Any]:
    """A catalog row from a trial file's metadata records (trial, trial_end, recovery)."""
    path = Path(path)
    meta, counts = trial_summary(path)
    trial = meta.get("trial", {})
    end = meta.get("trial_end", {})
    rec = meta.get("recovery")
    tid = trial.get("trial") or path.stem
    start = int(trial.get("start_ns", "0") or 0)
    stop = int(end.get("stop_ns", "0") or 0)
    if rec is not None:
        status = "incomplete"
        stop = stop or int(rec.get("last_log_ns", "0") or 0)
    else:
        status = end.get("status") or ("complete" if end else "incomplete")
    lost = 0
    try:
        streams = json.loads(end.get("streams", "{}"))
        lost = sum(int(s.get("lost", 0)) + int(s.get("source_lost", 0)) for s in streams.values())
    except (ValueError, AttributeError):
        pass
    return {
        "id": tid, "session": trial.get("session", ""), "label": trial.get("label", ""),
        "seq": int(trial.get("seq", "0") or 0), "path": str(path), "start_ns": start, "stop_ns": stop,
        "duration_s": max(0.0, (stop - start) / 1e9) if stop else 0.0, "status": status,
        "outcome": end.get("outcome", ""), "reason": end.get("reason", rec.get("reason", "") if rec else ""),
        "operator": trial.get("operator", ""), "specimen": trial.get("specimen", ""),
        "notes": trial.get("notes", ""), "calibration": trial.get("calibration", ""),
        "messages": sum(counts.values()), "counts": counts, "lost": lost,
        "size_bytes": path.stat().st_size,
    }
