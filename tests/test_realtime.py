"""compensator.realtime_priority: SCHED_FIFO for every thread of the process, or a stated refusal.

Each case runs in a process of its own (a real `fsd run compensator`, or a child interpreter):
making the test process itself SCHED_FIFO would let a busy test starve the machine.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from fsd_common.config import load_config
from fsd_common.control import call
from fsd_common.errors import ConfigError
from fsd_common.keys import Keys
from fsd_common.zsession import open_session
from services.compensator.config import Settings
from tests.helpers import wait_until

REPO = Path(__file__).resolve().parent.parent

CHILD = r"""
import json, os, resource, sys, threading
from fsd_common import realtime
if sys.argv[1] == "unprivileged":  # as an ordinary user with no real-time allowance
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    if os.geteuid() == 0:
        os.setgid(65534)
        os.setuid(65534)
early = threading.Thread(target=threading.Event().wait, daemon=True)  # exists before the call
early.start()
result = realtime.set_fifo(3)
late = threading.Thread(target=lambda: print(json.dumps({"late": realtime.describe()}), flush=True))
late.start()
late.join()
below = threading.Thread(target=lambda: print(json.dumps({"below": realtime.below_io()}), flush=True))
below.start()
below.join()
threads, priorities = [], []
for t in map(int, os.listdir("/proc/self/task")):
    try:
        threads.append(os.sched_getscheduler(t))
        priorities.append(os.sched_getparam(t).sched_priority)
    except ProcessLookupError:  # `late`, just ended
        pass
print(json.dumps({"result": result, "threads": threads, "priorities": priorities}))
"""


def _child(mode: str) -> dict:
    r = subprocess.run([sys.executable, "-c", CHILD, mode], cwd=REPO, capture_output=True, text=True, timeout=30,
                       env={**os.environ, "PYTHONPATH": str(REPO)})
    assert r.returncode == 0, r.stderr
    out: dict = {}
    for line in r.stdout.splitlines():
        out |= json.loads(line)
    return out


def _may_use_fifo() -> bool:
    r = subprocess.run([sys.executable, "-c", "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"],
                       capture_output=True)
    return r.returncode == 0


def test_set_fifo_covers_every_thread_and_the_ones_started_later():
    out = _child("as-is")
    if not _may_use_fifo():  # this machine refuses real-time scheduling: the reason is reported
        assert out["result"].startswith("other (fifo:3 refused:")
        assert all(p == os.SCHED_OTHER for p in out["threads"])
        pytest.skip("no real-time scheduling allowed here; checked that the refusal is reported")
    assert out["result"] == "fifo:3"
    assert len(out["threads"]) >= 2 and all(p == os.SCHED_FIFO for p in out["threads"])
    assert set(out["priorities"]) == {3}
    assert out["late"] == "fifo:3"  # a thread started after the call inherits it
    assert out["below"] == "fifo:2"  # a compute thread one below the process's I/O threads


def test_set_fifo_refused_names_the_remedy_and_changes_nothing():
    out = _child("unprivileged")
    assert out["result"].startswith("other (fifo:3 refused:") and "LimitRTPRIO" in out["result"]
    assert all(p == os.SCHED_OTHER for p in out["threads"])
    assert out["late"] == "other" and out["below"] == "other"


def test_realtime_priority_is_checked_in_the_config(make_session):
    with pytest.raises(ConfigError, match="compensator.realtime_priority: must be between 0 and 99"):
        make_session("compensator:\n  realtime_priority: 100\n")
    assert Settings.from_config(make_session()).realtime_priority == 0  # off unless asked for


def test_the_compensator_reports_its_scheduling(make_session, router, tmp_path):
    """A real compensator process with realtime_priority: 2 says in its status what it got, and when
    it got it, every one of its threads (zenoh's too) runs SCHED_FIFO, the worker one below."""
    cfg = make_session(f"compensator:\n  artifact: {tmp_path / 'none.fsdcal'}\n  realtime_priority: 2\n")
    router(cfg)
    log = tmp_path / "compensator.log"
    with open(log, "wb") as logf:
        proc = subprocess.Popen([sys.executable, "-m", "fsd_common.cli", "run", "compensator", "--config", cfg.path],
                                cwd=REPO, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    try:
        keys = Keys(load_config(cfg.path).session)
        with open_session(cfg) as s:
            def status() -> dict | None:
                try:
                    return call(s, keys, "compensator", "status", timeout_s=1)
                except Exception:
                    return None

            st = wait_until(status, timeout=20, what=f"compensator status ({log.read_text(errors='replace')})")
        threads, policies, priorities = [], set(), []
        for t in map(int, os.listdir(f"/proc/{proc.pid}/task")):
            try:
                policies.add(os.sched_getscheduler(t))
                priorities.append(os.sched_getparam(t).sched_priority)
                threads.append(t)
            except ProcessLookupError:  # a thread that just ended
                pass
        if _may_use_fifo():
            assert st["scheduling"] == "fifo:2"
            assert policies == {os.SCHED_FIFO} and len(threads) > 4
            assert priorities.count(1) == 1 and set(priorities) == {1, 2}  # the worker, below zenoh's I/O
        else:
            assert st["scheduling"].startswith("other (fifo:2 refused:")
            assert policies == {os.SCHED_OTHER}
            assert "realtime_priority" in log.read_text()
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
