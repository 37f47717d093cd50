"""The trial catalog's SQLite index (`<data_dir>/catalog.sqlite`), without the reading of trial files.

`fsd_common.catalog.Catalog` adds `reindex()` (rebuilding rows from the files, which needs the file
reader); this part is what the file reader itself needs to resolve a catalog id
(`trialfile.resolve_trial`), so trialfile and catalog do not import each other. Rows hold the trial id, label, path (relative to
data_dir), times, status (complete | gaps | overloaded | incomplete | stopped-disk | recording), outcome, excluded flag
and reason, operator, specimen, calibration id, per-stream counts and analysis metrics (JSON).
"""

from __future__ import annotations

import json
import sqlite3
import time
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import Any, Self

from fsd_common.errors import FsdError

CATALOG_NAME = "catalog.sqlite"

STATUSES = ("recording", "complete", "gaps", "overloaded", "incomplete", "stopped-disk")

_COLUMNS = {
    "id": "TEXT PRIMARY KEY",
    "session": "TEXT NOT NULL DEFAULT ''",
    "label": "TEXT NOT NULL DEFAULT ''",
    "seq": "INTEGER NOT NULL DEFAULT 0",
    "path": "TEXT NOT NULL DEFAULT ''",
    "start_ns": "INTEGER NOT NULL DEFAULT 0",
    "stop_ns": "INTEGER NOT NULL DEFAULT 0",
    "duration_s": "REAL NOT NULL DEFAULT 0",
    "status": "TEXT NOT NULL DEFAULT 'recording'",
    "outcome": "TEXT NOT NULL DEFAULT ''",
    "reason": "TEXT NOT NULL DEFAULT ''",
    "excluded": "INTEGER NOT NULL DEFAULT 0",
    "exclude_reason": "TEXT NOT NULL DEFAULT ''",
    "operator": "TEXT NOT NULL DEFAULT ''",
    "specimen": "TEXT NOT NULL DEFAULT ''",
    "notes": "TEXT NOT NULL DEFAULT ''",
    "calibration": "TEXT NOT NULL DEFAULT ''",
    "messages": "INTEGER NOT NULL DEFAULT 0",
    "counts": "TEXT NOT NULL DEFAULT '{}'",
    "lost": "INTEGER NOT NULL DEFAULT 0",
    "size_bytes": "INTEGER NOT NULL DEFAULT 0",
    "metrics": "TEXT NOT NULL DEFAULT '{}'",
    "updated_ns": "INTEGER NOT NULL DEFAULT 0",
}
_JSON_COLUMNS = ("counts", "metrics")


class CatalogError(FsdError):
    pass


def parse_since(text: str) -> int:
    """`2026-12-13` or an ISO time (UTC unless it says otherwise) -> ns since the epoch."""
    try:
        dt = datetime.fromisoformat(text)
    except ValueError:
        raise CatalogError(f"--since {text!r}: expected a date like 2026-12-13 or 2026-12-13T10:00") from None
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=UTC)
    return int(dt.timestamp() * 1e9)


class CatalogDB:
    """The rows of the catalog: `with CatalogDB(data_dir) as db: db.find("egg-point-001")`. Safe across
    processes (SQLite)."""

    def __init__(self, data_dir: Path | str) -> None:
        self.data_dir = Path(data_dir)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.data_dir / CATALOG_NAME
        try:
            self._db = sqlite3.connect(self.path, timeout=10.0, isolation_level=None)
        except sqlite3.DatabaseError as exc:  # e.g. a directory of that name
            raise FsdError(f"{self.path}: cannot open the trial catalog: {exc}") from None
        try:
            self._db.row_factory = sqlite3.Row
            self._db.execute("PRAGMA busy_timeout=10000")
            cols = ", ".join(f"{k} {v}" for k, v in _COLUMNS.items())
            self._db.execute(f"CREATE TABLE IF NOT EXISTS trials ({cols})")
            have = {r["name"] for r in self._db.execute("PRAGMA table_info(trials)")}
            for k, v in _COLUMNS.items():
                if k not in have:
                    self._db.execute(f"ALTER TABLE trials ADD COLUMN {k} {v.replace('PRIMARY KEY', '')}")
            self._db.execute("CREATE INDEX IF NOT EXISTS trials_label ON trials(label, start_ns)")
        except sqlite3.DatabaseError as exc:  # not a database, or one that cannot be written
            self._db.close()
            raise FsdError(f"{self.path}: not a usable trial catalog ({exc}); the trial files are the truth: "
                           "move it aside and run `fsd trials reindex` to rebuild it") from None

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    # --- rows -----------------------------------------------------------------------------------

    def _row(self, r: sqlite3.Row | None) -> dict[str, Any] | None:
        if r is None:
            return None
        d = dict(r)
        for k in _JSON_COLUMNS:
            try:
                d[k] = json.loads(d.get(k) or "{}")
            except ValueError:
                d[k] = {}
        d["excluded"] = bool(d["excluded"])
        return d

    def upsert(self, row: dict[str, Any]) -> None:
        """Insert or update the trial `row["id"]` (only the columns given change)."""
        if not row.get("id"):
            raise CatalogError("a catalog row needs an id")
        data = {k: v for k, v in row.items() if k in _COLUMNS}
        for k in _JSON_COLUMNS:
            if k in data and not isinstance(data[k], str):
                data[k] = json.dumps(data[k], sort_keys=True)
        if "path" in data:
            data["path"] = self.relpath(data["path"])
        if "excluded" in data:
            data["excluded"] = int(bool(data["excluded"]))
        data["updated_ns"] = time.time_ns()
        cols = list(data)
        sets = ", ".join(f"{c}=excluded.{c}" for c in cols if c != "id")
        self._db.execute(
            f"INSERT INTO trials ({', '.join(cols)}) VALUES ({', '.join('?' for _ in cols)}) "
            f"ON CONFLICT(id) DO UPDATE SET {sets}",
            [data[c] for c in cols],
        )

    def relpath(self, p: str | Path) -> str:
        path = Path(p)
        try:
            return str(path.resolve().relative_to(self.data_dir.resolve()))
        except ValueError:
            return str(path)

    def abspath(self, row: dict[str, Any]) -> Path:
        p = Path(row["path"])
        return p if p.is_absolute() else self.data_dir / p

    def get(self, trial_id: str) -> dict[str, Any] | None:
        return self._row(self._db.execute("SELECT rowid, * FROM trials WHERE id=?", (trial_id,)).fetchone())

    def find(self, ref: str) -> dict[str, Any] | None:
        """A trial by id, row number, path, or a unique suffix or part of its id (e.g. `egg-point-001`)."""
        row = self.get(ref)
        if row is not None:
            return row
        if ref.isdigit():
            row = self._row(self._db.execute("SELECT rowid, * FROM trials WHERE rowid=?", (int(ref),)).fetchone())
            if row is not None:
                return row
        rel = self.relpath(ref)
        row = self._row(self._db.execute("SELECT rowid, * FROM trials WHERE path=?", (rel,)).fetchone())
        if row is not None:
            return row
        like = ref.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_")
        for pattern in (f"%{like}", f"%{like}%"):  # a unique suffix (egg-point-001), then a unique part
            rows = self._db.execute("SELECT rowid, * FROM trials WHERE id LIKE ? ESCAPE '\\' ORDER BY start_ns DESC",
                                    (pattern,)).fetchall()
            if len(rows) == 1:
                return self._row(rows[0])
            if len(rows) > 1:
                ids = ", ".join(r["id"] for r in rows[:5])
                raise CatalogError(f"{ref!r} is ambiguous: {ids}{' ...' if len(rows) > 5 else ''}")
        return None

    def list(self, *, label: str | None = None, since_ns: int | None = None, status: str | None = None,
             session: str | None = None, include_excluded: bool = True) -> list[dict[str, Any]]:
        q = "SELECT rowid, * FROM trials WHERE 1=1"
        args: list[Any] = []
        if label:
            q += " AND label=?"
            args.append(label)
        if since_ns is not None:
            q += " AND start_ns>=?"
            args.append(since_ns)
        if status:
            q += " AND status=?"
            args.append(status)
        if session:
            q += " AND session=?"
            args.append(session)
        if not include_excluded:
            q += " AND excluded=0"
        q += " ORDER BY start_ns, id"
        return [r for r in (self._row(x) for x in self._db.execute(q, args)) if r is not None]

    def exclude(self, trial_id: str, reason: str, excluded: bool = True) -> dict[str, Any]:
        row = self.find(trial_id)
        if row is None:
            raise CatalogError(f"no trial {trial_id!r} in the catalog {self.path}")
        if excluded and not reason.strip():
            raise CatalogError("excluding a trial needs a reason")
        self.upsert({"id": row["id"], "excluded": excluded, "exclude_reason": reason if excluded else ""})
        out = self.get(row["id"])
        assert out is not None
        return out

    def set_metrics(self, trial_id: str, metrics: dict[str, Any]) -> None:
        """Merge analysis metrics into a trial's row (for the analysis tools)."""
        row = self.find(trial_id)
        if row is None:
            raise CatalogError(f"no trial {trial_id!r} in the catalog {self.path}")
        merged = {**row["metrics"], **metrics}
        self.upsert({"id": row["id"], "metrics": merged})

    def delete(self, trial_id: str) -> None:
        self._db.execute("DELETE FROM trials WHERE id=?", (trial_id,))
