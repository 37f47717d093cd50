"""A synthetic session publisher for the remote-view tests, plus helpers they share.

`FakeRig` publishes, from one thread and one Zenoh client session, what the monitor, dashboard and
Foxglove bridge show: drill/wrist wrenches, tip force, the tip alarm, health with counters, a
liveliness token, and compensator/recorder status maps (plain msgpack maps with the fields those
services publish, so these tests do not depend on their classes).
"""

from __future__ import annotations

import math
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import msgpack

from fsd_common.keys import Keys
from fsd_common.messages import Health, TipAlarm, TipForce, WrenchSample
from fsd_common.zsession import MSGPACK, open_session
from tests.helpers import wait_until

REPO = Path(__file__).resolve().parent.parent


def fsd_cmd(*args: str) -> list[str]:
    """The `fsd` command line run by this interpreter (exec'd, never forked after a session)."""
    return [sys.executable, "-m", "fsd_common.cli", *args]


def sub_env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env.pop("FSD_CREDENTIALS", None)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["PYTHONUNBUFFERED"] = "1"
    env.update(extra)
    return env


def wait_tcp(host: str, port: int, timeout: float = 15.0, proc: subprocess.Popen[Any] | None = None) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"process exited with {proc.returncode} before {host}:{port} was up")
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise AssertionError(f"nothing listening on {host}:{port} after {timeout} s")


def stop_proc(p: subprocess.Popen[Any], timeout: float = 5.0) -> int:
    """Terminate (then kill) one process we started, and close its pipes."""
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(2)
    for f in (p.stdin, p.stdout, p.stderr):
        if f is not None:
            f.close()
    return p.returncode


def chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


class RigThread:
    """A thread that publishes into a session until stop(): `_publish(session)` is the rig, and it
    sets `_ready` once its publishers exist; an error in it is shown by start()."""

    name = "rig"

    def __init__(self) -> None:
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
        self.error: BaseException | None = None

    def start(self) -> Any:
        self._thread.start()
        assert self._ready.wait(10), f"{self.name} did not start: {self.error}"
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(10)
        assert not self._thread.is_alive()

    def _open(self) -> Any:
        return open_session(self.cfg)  # type: ignore[attr-defined]

    def _run(self) -> None:
        try:
            with self._open() as s:
                self._publish(s)
        except BaseException as exc:  # shown by start()
            self.error = exc
            self._ready.set()

    def _publish(self, s: Any) -> None:
        raise NotImplementedError


class FakeRig(RigThread):
    """Publish a plausible live session at `rate_hz` until stop()."""

    CALIBRATION = "cal-test-0042"
    name = "fake-rig"

    def __init__(self, cfg: Any = None, *, connect: str | None = None, session: str = "t",
                 credentials: str | None = None, rate_hz: float = 200.0) -> None:
        self.keys = Keys(cfg.session if cfg is not None else session)
        self.cfg, self.connect, self.credentials = cfg, connect, credentials
        self.rate_hz = rate_hz
        self.sent = 0
        super().__init__()

    def _open(self) -> Any:
        return open_session(self.cfg, connect=self.connect, credentials=self.credentials)

    def _publish(self, s: Any) -> None:
        k = self.keys
        pubs = {name: s.declare_publisher(key, encoding=MSGPACK) for name, key in (
            ("drill", k.measured_cf("drill")), ("wrist", k.measured_cf("wrist")), ("tip", k.tip),
            ("alarm", k.tip_alarm), ("health", k.health("netft-bridge", "drill")),
            ("comp", k.status("compensator")), ("rec", k.status("recorder")))}
        token = s.liveliness().declare_token(k.alive("netft-bridge", "drill"))
        t_start = time.monotonic()
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        slow_due = 0.0
        seq = 0
        self._ready.set()
        try:
            while not self._stop.is_set():
                seq += 1
                now_ns = time.time_ns()
                phase = (time.monotonic() - t_start) * 2 * math.pi
                f = (0.1 * math.sin(phase), 0.0, 1.5 + math.sin(phase))
                w = WrenchSample(stamp=now_ns, seq=seq, rdt_seq=seq, ft_seq=seq * 7, status=0,
                                 force=f, torque=(0.0, 0.01, 0.0), frame="drill")
                pubs["drill"].put(w.encode())
                pubs["wrist"].put(WrenchSample(stamp=now_ns, seq=seq, rdt_seq=seq, ft_seq=seq, status=0,
                                               force=(2.0, 0.0, 0.0), torque=(0.0, 0.0, 0.0),
                                               frame="wrist").encode())
                mag = math.sqrt(sum(x * x for x in f))
                pubs["tip"].put(TipForce(stamp=now_ns, seq=seq, force=f, magnitude=mag, wrench=(*f, 0.0, 0.0, 0.0),
                                         tool_weight=(0.0,) * 6, hand_force=(0.0,) * 6,
                                         calibration=self.CALIBRATION, flags=[], latency_ns=1000).encode())
                self.sent = seq
                now = time.monotonic()
                if now >= slow_due:
                    slow_due = now + 0.1
                    pubs["alarm"].put(TipAlarm(stamp=now_ns, state="warn" if mag > 2.0 else "ok", magnitude=mag,
                                               warn_level=2.0, limit_level=3.0, flags=[]).encode())
                    pubs["health"].put(Health(stamp=now_ns, service="netft-bridge", name="drill", state="ok",
                                              rate_hz=self.rate_hz, counters={"samples": seq, "lost": 3},
                                              last_error="").encode())
                    pubs["comp"].put(msgpack.packb({"stamp": now_ns, "name": "compensator", "state": "ok",
                                                    "calibration": self.CALIBRATION, "counters": {}}))
                    pubs["rec"].put(msgpack.packb({"stamp": now_ns, "state": "recording", "trial": "T0007",
                                                   "label": "egg-point", "elapsed_s": round(now - t_start, 2),
                                                   "messages": seq}))
                next_t += period
                delay = next_t - time.monotonic()
                if delay > 0:
                    self._stop.wait(delay)
                else:
                    next_t = time.monotonic()
        finally:
            token.undeclare()
            for p in pubs.values():
                p.undeclare()


def test_fake_rig_publishes(make_session, router):
    cfg = make_session()
    router(cfg)
    got: list[str] = []
    rig = FakeRig(cfg, rate_hz=100).start()
    try:
        with open_session(cfg) as s:
            s.declare_subscriber("fsd/t/tip/measured_cf", lambda sample: got.append(str(sample.key_expr)))
            wait_until(lambda: len(got) >= 5, what="tip messages from the fake rig")
    finally:
        rig.stop()
