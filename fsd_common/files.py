"""Files written in one piece: what a crash or a second writer leaves is the old file or the new
one, never half of either."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path


def write_atomic(path: Path | str, data: bytes, *, replace: bool = True, sync_dir: bool = False) -> Path:
    """Write `data` to `path` through a temporary file in the same directory (fsync, then rename).

    `replace=False` never overwrites: an existing `path` raises FileExistsError and is left alone
    (the new file is linked into place, which fails on an existing name). `sync_dir` also syncs the
    directory, so the new name itself survives a power cut."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if replace:
            os.replace(tmp, path)
        else:
            os.link(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)
    if sync_dir:
        fsync_dir(path.parent)
    return path


def fsync_dir(directory: Path | str) -> None:
    """Sync a directory's entries to disk (quietly a no-op where the filesystem does not allow it)."""
    with contextlib.suppress(OSError):
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
