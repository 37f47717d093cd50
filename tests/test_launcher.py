"""`fsd up`: every service its own process, crash restart, clean stop with no orphans."""

from __future__ import annotations

import os
import signal
import time

from fsd_common.messages import WrenchSample
from fsd_common.zsession import open_session
from services.launcher import Launcher, plan
from tests.helpers import wait_until

EXTRA = "simulator:\n  boxes:\n    drill: {wrench: [0, 0, 1, 0, 0, 0]}\n"


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is dead for our purposes
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def test_plan_follows_the_sections(make_session):
    cfg = make_session(sensors=("drill", "wrist"), robot=True, extra=EXTRA)
    assert [s.label for s in plan(cfg)] == ["router", "simulator", "netft-bridge/drill", "netft-bridge/wrist",
                                             "robot-bridge"]


def test_up_streams_restarts_a_crash_and_stops_everything(make_session, tmp_path):
    cfg = make_session(sensors=("drill",), robot=True, extra=EXTRA)
    lines: list[str] = []

    class Out:
        def write(self, s: str) -> None:
            lines.append(s)

        def flush(self) -> None:
            pass

    launcher = Launcher(cfg.path, out=Out())  # type: ignore[arg-type]
    launcher.start()
    try:
        launcher.wait_alive(timeout=30)
        got: list[WrenchSample] = []
        with open_session(cfg) as s:
            s.declare_subscriber("fsd/t/drill/measured_cf", lambda m: got.append(WrenchSample.decode(m.payload.to_bytes())))
            wait_until(lambda: len(got) >= 10, timeout=10, what="drill samples through the launched session")
        assert any(line.startswith("[netft-bridge/drill] ") for line in lines), "logs merged with a prefix"

        bridge = next(c for c in launcher.children if c.spec.label == "netft-bridge/drill")
        old_pid = bridge.proc.pid
        os.killpg(old_pid, signal.SIGKILL)
        wait_until(lambda: bridge.proc is not None and bridge.proc.pid != old_pid, timeout=10, what="restart")
        assert launcher.restarts()["netft-bridge/drill"] == 1
        got.clear()
        with open_session(cfg) as s:
            s.declare_subscriber("fsd/t/drill/measured_cf", lambda m: got.append(1))
            wait_until(lambda: len(got) >= 10, timeout=15, what="samples after the restart")
        pids = launcher.pids()
    finally:
        t0 = time.monotonic()
        launcher.stop()
        took = time.monotonic() - t0
    assert took < 2.5, f"stop took {took:.2f} s"
    assert not [p for p in pids if alive(p)], "no process left behind"


def test_a_service_that_stopped_but_exits_slowly_is_not_killed_a_hung_one_is(make_session):
    """Issue 29: "did not stop in time; killing it" only for a service that really hangs. One that
    has said "<service>/<name> stopped" (its runtime's last line) and is slow to leave the process
    (a loaded machine) gets EXITING_GRACE_S more; one that never stops is killed at the budget."""
    import io
    import sys

    from services.launcher import EXITING_GRACE_S, STOP_BUDGET_S, ProcSpec

    exiting = ("import signal, sys, time\n"
               "def term(*a):\n"
               "    print('... fsd_common.service: netft-bridge/drill stopped', flush=True)\n"
               "    time.sleep(%r); sys.exit(0)\n"
               "signal.signal(signal.SIGTERM, term)\n"
               "print('ready', flush=True)\n"
               "while True: time.sleep(1)\n") % (STOP_BUDGET_S + 0.5)
    hung = "import signal, time\nsignal.signal(signal.SIGTERM, signal.SIG_IGN)\nprint('ready', flush=True)\ntime.sleep(60)\n"

    class Fakes(Launcher):
        def command(self, spec: ProcSpec) -> list[str]:
            if spec.service == "netft-bridge":
                return [sys.executable, "-c", exiting]
            if spec.service == "simulator":
                return [sys.executable, "-c", hung]
            return super().command(spec)

    cfg = make_session(sensors=("drill",), extra=EXTRA)
    out = io.StringIO()
    up = Fakes(cfg.path, out=out)
    up.start()
    try:
        wait_until(lambda: all(any("ready" in x for x in c.last_lines) for c in up.children
                               if c.spec.service != "router"), timeout=20, what="fakes ready")
    finally:
        t0 = time.monotonic()
        up.stop()
    took = time.monotonic() - t0
    text = out.getvalue()
    assert "simulator did not stop in time; killing it" in text, text
    assert "netft-bridge/drill did not stop" not in text and "netft-bridge/drill stopped but" not in text, text
    exits = {c.spec.label: c.proc.returncode for c in up.children if c.proc is not None}
    assert exits["netft-bridge/drill"] == 0, exits  # it left by itself
    assert exits["simulator"] == -9, exits
    assert took < STOP_BUDGET_S + EXITING_GRACE_S + 1.0, took
    assert not [c for c in up.children if c.proc is not None and c.proc.poll() is None]
