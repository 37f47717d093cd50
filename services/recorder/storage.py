"""Where trials go: the session directory, the catalog, free space and the floor set aside while a
trial records. A data_dir that cannot be used is a state with a reason, not a crash."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import sqlite3
from pathlib import Path

from fsd_common.catalog import Catalog
from fsd_common.trialfile import TrialWriter

FLOOR_NAME = ".fsd-floor"
FLOOR_BYTES = 2_000_000  # set aside during a trial: the file's summary and the catalog fit in it


class Storage:
    def __init__(self, data_dir: Path, session_dir: Path) -> None:
        self.data_dir = data_dir
        self.session_dir = session_dir
        self.catalog: Catalog | None = None
        self.error = ""  # why data_dir cannot be used, "" when it can
        self.free = 0  # free bytes at the last measure_free()
        self._floor = session_dir / FLOOR_NAME

    def open(self) -> bool:
        """Make the session directory and open the catalog: True when it was opened just now (the
        caller then recovers leftovers), False when it was open already or is unusable (`error`).

        A missing, read-only or unusable data_dir is not a crash (a restart loop cannot fix it):
        the recorder runs, says why in health and status, refuses starts with the reason, and
        tries again at every start (a disk mounted later is taken)."""
        if self.catalog is not None:
            return False
        try:
            self.session_dir.mkdir(parents=True, exist_ok=True)
            probe = self.session_dir / f".write-test-{os.getpid()}"
            probe.write_bytes(b"")
            probe.unlink()
            self.catalog = Catalog(self.data_dir)
        except (OSError, sqlite3.Error) as exc:
            self.error = f"data_dir {self.data_dir} is not usable: {exc}"
            return False
        self.error = ""
        return True

    def close(self) -> None:
        if self.catalog is not None:
            self.catalog.close()

    def measure_free(self) -> int:
        """Free bytes where the trials go (0 when that cannot be told), kept as `free`."""
        p = self.session_dir
        while not p.exists() and p != p.parent:
            p = p.parent
        try:
            self.free = shutil.disk_usage(p).free
        except OSError:
            self.free = 0
        return self.free

    def hold_floor(self) -> None:
        """Set FLOOR_BYTES aside while a trial records: a disk that fills under it still leaves room
        to end the file with its summary and to write the catalog's true state."""
        with open(self._floor, "wb") as f:
            os.posix_fallocate(f.fileno(), 0, FLOOR_BYTES)

    def release_floor(self) -> None:
        with contextlib.suppress(OSError):
            self._floor.unlink(missing_ok=True)


def next_seq(day_dir: Path, label: str) -> int:
    pat = re.compile(rf"^{re.escape(label)}-(\d+)\.mcap(\.part|\.recovering)?$")
    seqs = [int(m.group(1)) for p in day_dir.iterdir() if (m := pat.match(p.name))]
    return max(seqs, default=0) + 1


def discard(writer: TrialWriter) -> None:
    """Close a trial file that must not exist and remove it."""
    with contextlib.suppress(OSError):
        writer.abort().unlink(missing_ok=True)
