"""The recorder as a real process: kill -9 mid-trial and recover on restart; the disk reserve on a tmpfs."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from fsd_common.catalog import Catalog
from fsd_common.control import call
from fsd_common.errors import ControlError
from fsd_common.keys import Keys
from fsd_common.trialfile import read_trial
from fsd_common.zsession import open_session
from services.recorder.testing import Feeder
from tests.helpers import wait_until

ROOT = Path(__file__).resolve().parents[1]


def _try(s, keys, command, args=None):
    try:
        return call(s, keys, "recorder", command, args or {}, timeout_s=1.0)
    except ControlError:
        return None


def _spawn(cfg, *prefix: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([*prefix, sys.executable, "-m", "fsd_common.cli", "--log-level", "WARNING",
                             "run", "recorder", "-c", cfg.path], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _end(p: subprocess.Popen) -> str:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
    try:
        out, _ = p.communicate(timeout=15)
    except subprocess.TimeoutExpired:
        p.kill()
        out, _ = p.communicate(timeout=5)
    return out or ""


def _ready(s, keys, what="recorder process up", timeout=40.0):
    return wait_until(lambda: _try(s, keys, "status"), timeout=timeout, interval=0.1, what=what)


def test_kill_9_recovers_on_restart(make_session, router):
    cfg = make_session("recorder:\n  pretrigger_s: 0.5\n  reserve_mb: 1\n  flush_s: 0.5\n",
                       sensors=("drill",), rates={"drill": 500})
    router(cfg)
    feeder = Feeder(cfg, {"drill": 500}).start()
    keys = Keys(cfg.session)
    p1 = _spawn(cfg)
    p2 = None
    try:
        with open_session(cfg) as s:
            _ready(s, keys)
            wait_until(lambda: _try(s, keys, "status")["streams"].get("/drill/measured_cf", {}).get("received", 0)
                       > 300, timeout=10, what="drill in the recorder")
            r = call(s, keys, "recorder", "start", {"label": "egg-path", "operator": "kim"})
            wait_until(lambda: (_try(s, keys, "status") or {}).get("elapsed_s", 0) > 2.0, timeout=10,
                       what="2 s of trial")
            killed_ns = time.time_ns()
            p1.send_signal(signal.SIGKILL)
            p1.wait(5)
            part = Path(r["part"])
            assert part.exists() and not Path(r["path"]).exists()
            p2 = _spawn(cfg)
            st = _ready(s, keys, "restarted recorder")
            # it says so: in the status and in its log
            assert [x["path"] for x in st["recovered"]] == [r["path"]]
            assert st["state"] == "idle"
            # and a new trial does not overwrite the recovered one
            wait_until(lambda: _try(s, keys, "status")["streams"].get("/drill/measured_cf", {}).get("rate_hz", 0)
                       > 400, timeout=10, what="drill at rate in the restarted recorder")
            r2 = call(s, keys, "recorder", "start", {"label": "egg-path"})
            assert r2["path"].endswith("egg-path-002.mcap")
            call(s, keys, "recorder", "stop", {})
            wait_until(lambda: (_try(s, keys, "status") or {}).get("state") == "idle", timeout=10, what="stopped")
    finally:
        feeder.close()
        out1 = _end(p1)
        out2 = _end(p2) if p2 is not None else ""
    assert "recovered" in out2, out2
    assert not part.exists()
    t = read_trial(r["path"])
    assert t.complete and "recovery" in t.metadata
    assert t.metadata["trial"]["operator"] == "kim" and t.metadata["trial_end"]["status"] == "incomplete"
    lt = t.arrays("/drill/measured_cf")["log_time"]
    start_ns = int(t.metadata["trial"]["start_ns"])
    # everything up to about a second (flush_s 0.5) before the kill is there, in order
    assert lt.max() > killed_ns - 1.2e9, (killed_ns - lt.max()) / 1e9
    expected = (lt.max() - (start_ns - 0.5e9)) / 1e9 * 500
    assert abs(len(lt) - expected) <= 0.02 * expected + 5
    with Catalog(cfg.data_dir) as cat:
        row = cat.get(r["trial"])
        assert row["status"] == "incomplete" and "recovered" in row["reason"]
        assert cat.get(r2["trial"])["status"] == "complete"
    assert out1 is not None


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("unshare") is None, reason="needs root and unshare")
def test_disk_reserve_stops_trial_cleanly(make_session, router, tmp_path):
    cfg = make_session("recorder:\n  pretrigger_s: 0.2\n  reserve_mb: 4\n  flush_s: 0.2\n",
                       sensors=("drill",), rates={"drill": 200})
    data = cfg.data_dir
    data.mkdir(parents=True, exist_ok=True)
    out = tmp_path / "out"
    fill = tmp_path / "fill"
    # the recorder runs in its own mount namespace on an 8 MB tmpfs; a filler file appears on request,
    # and on exit the data dir is copied out (the tmpfs dies with the namespace)
    script = textwrap.dedent(f"""
        import shutil, signal, subprocess, sys, threading, time
        subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", {str(data)!r}], check=True)
        from fsd_common.config import load_config
        from services import recorder
        stop = threading.Event()
        signal.signal(signal.SIGTERM, lambda *a: stop.set())
        def filler():
            while not stop.wait(0.05):
                import os
                if os.path.exists({str(fill)!r}):
                    with open({str(data / 'filler.bin')!r}, "wb") as f:
                        f.write(b"x" * 5_000_000)
                    return
        threading.Thread(target=filler, daemon=True).start()
        try:
            recorder.run(load_config({cfg.path!r}), "recorder", stop)
        finally:
            shutil.copytree({str(data)!r}, {str(out)!r}, ignore=shutil.ignore_patterns("filler.bin"))
    """)
    router(cfg)
    feeder = Feeder(cfg, {"drill": 200}).start()
    keys = Keys(cfg.session)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.Popen(["unshare", "-m", "--propagation", "private", sys.executable, "-c", script], cwd=ROOT,
                         env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        with open_session(cfg) as s:
            st = _ready(s, keys)
            assert 7 < st["free_mb"] <= 8.5  # it writes on the tmpfs, not the host disk
            wait_until(lambda: _try(s, keys, "status")["streams"].get("/drill/measured_cf", {}).get("rate_hz", 0)
                       > 180, timeout=10, what="drill in the recorder")
            r = call(s, keys, "recorder", "start", {"label": "egg-point"})
            wait_until(lambda: (_try(s, keys, "status") or {}).get("messages", 0) > 100, timeout=10,
                       what="recording")
            fill.touch()
            st = wait_until(lambda: (x := _try(s, keys, "status")) and x["state"] == "idle" and x, timeout=10,
                            what="trial stopped at the reserve")
            assert st["last"]["status"] == "stopped-disk" and "reserve" in st["last"]["reason"]
            with pytest.raises(ControlError, match="below the reserve"):
                call(s, keys, "recorder", "start", {"label": "egg-point"})
            # nothing else stops: the recorder keeps serving and the streams keep flowing into it
            n = _try(s, keys, "status")["streams"]["/drill/measured_cf"]["received"]
            wait_until(lambda: _try(s, keys, "status")["streams"]["/drill/measured_cf"]["received"] > n + 50,
                       timeout=5, what="streams still received")
    finally:
        feeder.close()
        log = _end(p)
    assert p.returncode == 0, log
    files = list(out.rglob("egg-point-001.mcap"))
    assert files, log
    t = read_trial(files[0])
    end = t.metadata["trial_end"]
    assert end["status"] == "stopped-disk" and "reserve" in end["reason"]
    assert any(e.event == "stop" and "stopped-disk" in e.text for e in t.events())
    assert len(t.messages("/drill/measured_cf")) > 100
    with Catalog(out) as cat:
        row = cat.get(r["trial"])
    assert row["status"] == "stopped-disk" and "reserve" in row["reason"]
    assert json.loads(end["streams"])["/drill/measured_cf"]["lost"] == 0
