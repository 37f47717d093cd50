"""One session, one set of services: `fsd up` as a user runs it, from a shell, killed every way a
terminal, an ssh drop or a second user kills it. Real processes, real ports, real files."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from fsd_common.catalog import Catalog
from tests.helpers import wait_until
from tests.test_launcher import EXTRA, alive

FSD = [sys.executable, "-m", "fsd_common.cli"]
RECORDER = EXTRA + "recorder:\n  pretrigger_s: 0.2\n  postroll_s: 0.2\n  reserve_mb: 1\n"


def services_of(cfg_path: str) -> list[int]:
    """PIDs of every `fsd run ... --config cfg_path` process on the machine."""
    out = subprocess.run(["pgrep", "-f", "--", f"--config {cfg_path}"], capture_output=True, text=True).stdout
    return [int(p) for p in out.split()]


def start_up(cfg_path: str) -> tuple[subprocess.Popen[str], list[str]]:
    proc = subprocess.Popen([*FSD, "up", cfg_path, "--status-every", "0"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    out: list[str] = []
    deadline = time.monotonic() + 40
    for line in proc.stdout:  # type: ignore[union-attr]
        out.append(line)
        if "all services alive" in line or time.monotonic() > deadline:
            break
    assert any("all services alive" in x for x in out), "".join(out)
    return proc, out


def stop_up(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)
    if proc.stdout is not None:
        proc.stdout.close()


def fsd(*args: str, timeout: float = 30) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*FSD, *args], capture_output=True, text=True, timeout=timeout)


def test_second_up_refuses_and_the_first_trial_is_untouched(make_session):
    """Seen on c0a5c7e: the second launcher's recorder "recovered" and deleted the first's .part."""
    cfg = make_session(sensors=("drill",), extra=RECORDER)
    first, _ = start_up(cfg.path)
    try:
        started = fsd("trial", "start", "egg-point", "--force", "--config", cfg.path)  # needs drill only here
        assert started.returncode == 0, started.stdout + started.stderr
        parts = list(Path(cfg.session_dir()).rglob("*.mcap.part"))
        assert len(parts) == 1
        before = services_of(cfg.path)

        second = subprocess.run([*FSD, "up", cfg.path, "--status-every", "0"], capture_output=True, text=True,
                                timeout=30)
        assert second.returncode == 1
        assert "already up" in second.stderr and f"launcher pid {first.pid}" in second.stderr, second.stderr
        assert sorted(services_of(cfg.path)) == sorted(before), "the second fsd up started nothing"

        time.sleep(0.5)
        assert parts[0].exists(), "the running trial's file is still being written"
        stopped = fsd("trial", "stop", "--config", cfg.path)
        assert stopped.returncode == 0, stopped.stdout + stopped.stderr
    finally:
        stop_up(first)
    rows = Catalog(cfg.data_dir).list()
    assert [r["status"] for r in rows] == ["complete"]
    assert rows[0]["messages"] > 0


def test_kill_9_of_the_launcher_leaves_no_service_within_2_s(make_session):
    cfg = make_session(sensors=("drill",), robot=True, extra=RECORDER)
    proc, _ = start_up(cfg.path)
    children = services_of(cfg.path)
    assert len(children) == 5  # router, simulator, bridge, robot bridge, recorder
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=5)
    t0 = time.monotonic()
    wait_until(lambda: not [p for p in children if alive(p)], timeout=2.0, what="every service gone")
    assert time.monotonic() - t0 <= 2.0
    proc.stdout.close()  # type: ignore[union-attr]
    # and the session can be brought up again at once: the lock died with its holder
    again, _ = start_up(cfg.path)
    stop_up(again)


def test_sigterm_to_fsd_up_leaves_no_process(make_session):
    cfg = make_session(sensors=("drill",), extra=EXTRA)
    proc, _ = start_up(cfg.path)
    children = services_of(cfg.path)
    assert len(children) == 3  # router, simulator, bridge
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=10) == 0
    assert time.monotonic() - t0 < 3.0
    proc.stdout.close()  # type: ignore[union-attr]
    wait_until(lambda: not [p for p in children if alive(p)], timeout=2, what="children gone")


def test_sighup_stops_everything_cleanly(make_session):
    cfg = make_session(sensors=("drill",), extra=EXTRA)
    proc, _ = start_up(cfg.path)
    children = services_of(cfg.path)
    proc.send_signal(signal.SIGHUP)
    assert proc.wait(timeout=10) == 0
    proc.stdout.close()  # type: ignore[union-attr]
    wait_until(lambda: not [p for p in children if alive(p)], timeout=2, what="children gone")


def test_a_closed_stdout_stops_everything(make_session):
    """Seen on c0a5c7e: `fsd up | head -1` hung with every service running and ignored SIGTERM."""
    cfg = make_session(sensors=("drill",), extra=EXTRA)
    cmd = " ".join([*FSD, "up", cfg.path, "--status-every", "1"]) + " | head -1"
    seen: set[int] = set()
    pipeline = subprocess.Popen(cmd, shell=True, stdout=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 30
    while pipeline.poll() is None and time.monotonic() < deadline:
        seen.update(services_of(cfg.path))
        time.sleep(0.1)
    assert pipeline.poll() is not None, "fsd up | head -1 did not end"
    assert pipeline.stdout is not None and pipeline.stdout.read().startswith("fsd up: session")
    pipeline.stdout.close()
    wait_until(lambda: not services_of(cfg.path), timeout=3, what="no service left")
    assert not [p for p in seen if alive(p)]


def test_a_service_that_always_fails_makes_up_exit_nonzero_with_its_error(make_session):
    cfg = make_session(sensors=("drill",), extra=EXTRA)
    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind((cfg.sensors["drill"].host, cfg.sensors["drill"].port))  # the simulated box's port
    try:
        t0 = time.monotonic()
        done = subprocess.run([*FSD, "up", cfg.path, "--status-every", "0"], capture_output=True, text=True,
                              timeout=60)
    finally:
        taken.close()
    assert done.returncode == 1
    assert "simulator exited with status" in done.stderr and "in use" in done.stderr, done.stderr
    assert time.monotonic() - t0 < 40
    wait_until(lambda: not services_of(cfg.path), timeout=3, what="no service left")


def test_a_foreign_process_on_the_router_port_is_refused_before_anything_starts(make_session):
    cfg = make_session(sensors=("drill",), extra=EXTRA)
    host, port = cfg.router.split("/", 1)[1].rsplit(":", 1)
    with socket.socket() as srv:
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind((host, int(port)))
        srv.listen()
        done = subprocess.run([*FSD, "up", cfg.path], capture_output=True, text=True, timeout=30)
    assert done.returncode == 1 and "already listens" in done.stderr, done.stderr
    assert not services_of(cfg.path)


def test_a_pushed_artifact_is_the_one_in_use_after_fsd_up_restarts(make_session, tmp_path):
    """`fsd calibrate push` to a running session, `fsd up` stopped and started again: the compensator
    comes back with the pushed artifact, and `fsd calibrate current` says installed and live agree."""
    from fsd_common.calibration.artifact import save_artifact
    from services.compensator.oracle import RigidTool, physics_artifact

    cfg = make_session(sensors=("drill",), extra=EXTRA + "compensator:\n  watch_period_s: 0.1\n")
    art = physics_artifact(RigidTool.of(0.3, (0.001, 0.0, 0.04)), tip_offset_m=0.12, note="pushed")
    path = tmp_path / "pushed.fsdcal"
    save_artifact(art, path)

    def live_id() -> str:
        r = fsd("calibrate", "current", "--config", cfg.path, "--timeout", "5")
        assert r.returncode == 0, r.stdout + r.stderr
        return r.stdout

    up, _ = start_up(cfg.path)
    try:
        wait_until(lambda: "compensator uses" in live_id(), timeout=20, interval=0.5, what="the compensator")
        assert art.id not in live_id()
        pushed = fsd("calibrate", "push", str(path), "--config", cfg.path)
        assert pushed.returncode == 0, pushed.stdout + pushed.stderr
    finally:
        stop_up(up)
    up, _ = start_up(cfg.path)  # the next session: nothing pushed this time
    try:
        out = wait_until(lambda: (o := live_id()) and f"compensator uses {art.id}" in o and o, timeout=20,
                         interval=0.5, what="the compensator with the pushed artifact")
        assert f"calibration {art.id}" in out  # installed
        assert "agree" in out, out
    finally:
        stop_up(up)


STOP_LOOP = """
import sys, threading
from fsd_common.cli import install_stop_handlers
stop = threading.Event()
install_stop_handlers(stop)
print("ready", flush=True)
while not stop.is_set():
    stop.wait(0)  # holds the Event's lock most of the time, as a busy replay loop does
print("stopped", flush=True)
"""


def test_a_stop_signal_never_deadlocks_a_loop_waiting_on_the_stop_event():
    """`stop.set()` in a signal handler waits for the Event's lock, which the interrupted main thread
    may hold inside `stop.wait()`: it hung for ever (13 of 20 runs of this loop; `fsd replay` 1 in
    ~10 SIGTERMs). Every stop must end the loop."""
    for _ in range(8):
        proc = subprocess.Popen([sys.executable, "-c", STOP_LOOP], stdout=subprocess.PIPE, text=True)
        try:
            assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
            time.sleep(0.05)
            proc.send_signal(signal.SIGTERM)
            out, _ = proc.communicate(timeout=3)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
            raise AssertionError("SIGTERM did not end a loop waiting on the stop event") from None
        assert out.strip() == "stopped" and proc.returncode == 0


def test_ctrl_c_of_a_full_session_stops_every_service_in_its_grace_period(make_session):
    """Issue 29: on every stop each service logged "did not stop in time; killing it" (the stop
    handlers could deadlock on the stop event, fixed in fsd_common.cli.set_from_signal). Every
    service of a sim.yaml-like session, busy for a while, then SIGINT (Ctrl-C) to `fsd up`: each
    says it stopped, none is killed, and `fsd up` is done within the 2 s budget."""
    extra = ("simulator:\n  scenario: idle\ncompensator: {}\n"
             "recorder:\n  pretrigger_s: 0.5\n  postroll_s: 0.2\n  reserve_mb: 1\n")
    cfg = make_session(sensors=("drill", "wrist", "phantom"), robot=True, extra=extra)
    proc, out = start_up(cfg.path)
    children = services_of(cfg.path)
    assert len(children) == 8, children  # router, simulator, 3 bridges, robot bridge, compensator, recorder
    time.sleep(2.0)  # streaming, the recorder's pre-trigger ring filling
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    rest, _ = proc.communicate(timeout=15)
    took = time.monotonic() - t0
    log = "".join(out) + rest
    assert proc.returncode == 0, log
    assert "did not stop in time" not in log and "survived SIGKILL" not in log, log
    for label in ("router", "simulator", "netft-bridge/drill", "netft-bridge/wrist", "netft-bridge/phantom",
                  "robot-bridge", "compensator", "recorder"):
        assert any(line.startswith(f"[{label}]") and " stopped" in line for line in rest.splitlines()), (label, rest)
    assert took < 3.0, (took, rest)
    wait_until(lambda: not [p for p in children if alive(p)], timeout=2, what="children gone")
