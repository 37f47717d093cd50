"""The recorder and its storage when storage misbehaves: a locked catalog, an unusable or read-only
data_dir, a disk that fills. A trial either fully happens or not at all, and the catalog tells the
truth. Real SQLite locks, real filesystems (a tmpfs mounted by the test where it may mount)."""

from __future__ import annotations

import contextlib
import sqlite3
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from fsd_common.catalog import Catalog
from fsd_common.control import call
from fsd_common.errors import ControlError
from fsd_common.keys import Keys
from fsd_common.messages import Health
from fsd_common.trialfile import read_trial
from fsd_common.zsession import open_session
from services import recorder
from services.recorder.testing import Feeder
from tests.helpers import ServiceThread, wait_until

RECORDER = "recorder:\n  pretrigger_s: 0\n  postroll_s: 0.2\n  reserve_mb: 0\n  required: {default: []}\n"


def _status(s, keys):
    try:
        return call(s, keys, "recorder", "status", timeout_s=1.0)
    except ControlError:
        return None


def _at(cfg, data: Path):
    """The same session with its data_dir at `data`."""
    from fsd_common.config import load_config

    path = Path(cfg.path)
    path.write_text("".join(f"data_dir: {data}\n" if line.startswith("data_dir:") else line
                            for line in path.read_text().splitlines(keepends=True)))
    return load_config(path)


def _files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.name.endswith((".mcap", ".mcap.part")))


@contextlib.contextmanager
def tmpfs(path: Path, options: str) -> Iterator[Path]:
    path.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip()}); CI runs as root and can")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


@contextlib.contextmanager
def _live(cfg, router, *, drill_hz: float) -> Iterator[tuple]:
    """Router, recorder and a drill stream for `cfg`; yields (session, keys) once the recorder answers."""
    router(cfg)
    rec = ServiceThread(recorder.run, cfg, "recorder").start()
    keys = Keys(cfg.session)
    feeder = Feeder(cfg, {"drill": drill_hz}).start()
    try:
        with open_session(cfg) as s:
            wait_until(lambda: _status(s, keys), timeout=10, what="recorder control")
            yield s, keys
    finally:
        feeder.close()
        rec.stop()


def test_a_start_the_catalog_blocks_is_undone_never_half_done(make_session, router, tmp_path):
    """Seen on c0a5c7e: with the catalog locked, `trial start` "did not answer within 5 s" (exit 1),
    yet the trial recorded for 22 s and never entered the catalog."""
    cfg = make_session(RECORDER, sensors=("drill",))
    with _live(cfg, router, drill_hz=100) as (s, keys):
        lock = sqlite3.connect(Catalog(cfg.data_dir).path, isolation_level=None, check_same_thread=False)
        lock.execute("BEGIN EXCLUSIVE")  # another process holds the catalog
        release = threading.Timer(7.0, lambda: lock.execute("COMMIT"))
        release.start()
        t0 = time.monotonic()
        with pytest.raises(ControlError, match="did not answer"):
            call(s, keys, "recorder", "start", {"label": "egg-point", "force": True}, timeout_s=9.0)
        release.join()
        # the recorder gets the lock at ~7 s, finishes the start, finds nobody waiting: undoes it
        wait_until(lambda: (st := _status(s, keys)) and st["state"] == "idle" and time.monotonic() - t0 > 8,
                   timeout=10, what="the recorder idle again")
        assert _files(cfg.session_dir()) == []
        assert Catalog(cfg.data_dir).list() == []
        # and the next start is a whole one
        r = call(s, keys, "recorder", "start", {"label": "egg-point", "force": True}, timeout_s=9.0)
        time.sleep(0.3)
        call(s, keys, "recorder", "stop", {})
        wait_until(lambda: (st := _status(s, keys)) and st["state"] == "idle", timeout=5, what="idle")
        lock.close()
    assert [row["status"] for row in Catalog(cfg.data_dir).list()] == ["complete"]
    assert read_trial(r["path"]).messages("/drill/measured_cf")


@pytest.mark.parametrize("kind", ["under-a-file", "read-only"])
def test_an_unusable_data_dir_is_reported_and_refused_not_a_crash_loop(make_session, router, tmp_path, kind):
    """Seen on c0a5c7e: a fresh read-only data_dir crash-looped the recorder and `trial start` only
    said "is the recorder running"."""
    if kind == "under-a-file":
        (tmp_path / "a-file").write_text("not a directory")
        data = tmp_path / "a-file" / "data"
        ctx: contextlib.AbstractContextManager[Path] = contextlib.nullcontext(data)
    else:
        ctx = tmpfs(tmp_path / "ro", "ro,size=1m")
    with ctx as data:
        cfg = _at(make_session(RECORDER, sensors=("drill",)), data)
        router(cfg)
        rec = ServiceThread(recorder.run, cfg, "recorder").start()
        keys = Keys(cfg.session)
        health: list[Health] = []
        try:
            with open_session(cfg) as s:
                s.declare_subscriber(keys.health("recorder", "recorder"),
                                     lambda smp: health.append(Health.decode(smp.payload.to_bytes())))
                wait_until(lambda: _status(s, keys), timeout=10, what="the recorder answering (no crash)")
                with pytest.raises(ControlError, match="not usable"):
                    call(s, keys, "recorder", "start", {"label": "egg-point", "force": True})
                wait_until(lambda: health and health[-1].state == "error" and "not usable" in health[-1].last_error,
                           timeout=5, what="health naming the problem")
                assert rec.thread.is_alive()
        finally:
            rec.stop()


def test_a_disk_that_fills_leaves_a_valid_file_and_a_true_catalog(make_session, router, tmp_path):
    """Seen on c0a5c7e: on a truly full disk the file stayed .part and the catalog said `recording`."""
    with tmpfs(tmp_path / "small", "size=6m") as data:
        cfg = _at(make_session(RECORDER + "  flush_s: 0.1\n", sensors=("drill",)), data)
        with _live(cfg, router, drill_hz=1000) as (s, keys):
            r = call(s, keys, "recorder", "start", {"label": "egg-point", "force": True})
            time.sleep(0.5)
            filler = data / "filler"
            with open(filler, "wb") as f, contextlib.suppress(OSError):  # fill the disk to the last byte
                while True:
                    f.write(b"\0" * 65536)
                    f.flush()
            wait_until(lambda: (st := _status(s, keys)) and st["state"] == "idle", timeout=15,
                       what="the trial stopped by the full disk")
        (row,) = Catalog(data).list()
        assert row["status"] == "stopped-disk" and "space" in row["reason"].lower()
        path = Path(row["path"]) if Path(row["path"]).is_absolute() else data / row["path"]
        assert path.name.endswith(".mcap") and path.exists() and not path.with_name(path.name + ".part").exists()
        assert read_trial(path).messages("/drill/measured_cf"), "a valid, closed file that reads back"
        assert path.resolve() == Path(r["path"]).resolve()
