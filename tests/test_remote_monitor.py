"""`fsd monitor`: one JSON snapshot for scripts, the live terminal view in a real pty, and keeping up
with a fast stream while redrawing at a steady rate."""

from __future__ import annotations

import json
import os
import pty
import select
import subprocess
import time

from tests.test_remote_fakerig import FakeRig, fsd_cmd, stop_proc, sub_env


def _connect_args(cfg) -> list[str]:
    return ["--connect", cfg.router, "--session", cfg.session]


def test_once_json_snapshot(make_session, router):
    cfg = make_session()
    router(cfg)
    rig = FakeRig(cfg, rate_hz=200).start()
    try:
        out = subprocess.run(fsd_cmd("monitor", *_connect_args(cfg), "--once", "--json", "--wait", "1.5"),
                             capture_output=True, text=True, timeout=30, env=sub_env())
    finally:
        rig.stop()
    assert out.returncode == 0, out.stderr
    snap = json.loads(out.stdout)
    assert snap["session"] == "t" and snap["connected"] is True
    drill = snap["services"]["netft-bridge/drill"]
    assert drill["alive"] is True and drill["state"] == "ok"
    assert drill["losses"] == {"lost": 3}
    streams = snap["streams"]
    assert set(streams) >= {"/drill/measured_cf", "/wrist/measured_cf", "/tip/measured_cf"}
    assert 100 < streams["/drill/measured_cf"]["rate_hz"] < 300
    assert streams["/drill/measured_cf"]["latest"]["frame"] == "drill"
    assert len(streams["/drill/measured_cf"]["latest"]["force"]) == 3
    tip = snap["tip"]
    assert tip["magnitude"] is not None and tip["sparkline"]
    assert tip["alarm"]["state"] in ("ok", "warn") and tip["alarm"]["limit_level"] == 3.0
    assert snap["calibration"]["id"] == FakeRig.CALIBRATION
    assert snap["trial"]["state"] == "recording" and snap["trial"]["trial"] == "T0007"
    assert snap["trial"]["elapsed_s"] > 0


def _read_pty(fd: int, seconds: float, until: bytes | None = None) -> bytes:
    buf = b""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        r, _, _ = select.select([fd], [], [], 0.1)
        if r:
            try:
                chunk = os.read(fd, 65536)
            except OSError:
                break
            if not chunk:
                break
            buf += chunk
            if until is not None and until in buf:
                break
    return buf


def test_terminal_dashboard_in_a_pty(make_session, router):
    cfg = make_session()
    router(cfg)
    rig = FakeRig(cfg, rate_hz=200).start()
    master, slave = pty.openpty()
    p = subprocess.Popen(fsd_cmd("monitor", *_connect_args(cfg), "--rate", "10"), stdin=slave, stdout=slave,
                         stderr=subprocess.DEVNULL, env=sub_env(TERM="xterm", COLUMNS="120", LINES="40"),
                         close_fds=True)
    os.close(slave)
    try:
        out = _read_pty(master, 20.0, until=b"T0007")
        out += _read_pty(master, 1.5)  # more frames: it keeps redrawing
        text = out.decode("utf-8", errors="replace")
        assert "\x1b[?1049h" in text, "uses the alternate screen"
        for want in ("netft-bridge/drill", "/drill/measured_cf", "/tip/measured_cf", "TIP |F|",
                     FakeRig.CALIBRATION, "recording", "T0007", "lost=3"):
            assert want in text, f"{want!r} not on screen"
        assert any(ch in text for ch in "▁▂▃▄▅▆▇█"), "tip sparkline drawn"
        assert text.count("fsd monitor  session t") >= 5, "redraws repeatedly"
        os.write(master, b"q")
        assert p.wait(10) == 0
        rest = _read_pty(master, 0.5)
        assert b"\x1b[?1049l" in out + rest, "restores the screen on exit"
    finally:
        stop_proc(p)
        os.close(master)
        rig.stop()


def test_keeps_up_with_a_fast_stream_at_a_steady_redraw_rate(make_session, router):
    """JSON-lines mode at 10 Hz while the drill stream runs as fast as this machine publishes
    (aimed at 7 kHz): lines keep coming at the redraw rate, the shown rate follows the sender's
    and the newest sample stays fresh (no backlog)."""
    cfg = make_session()
    router(cfg)
    rig = FakeRig(cfg, rate_hz=7000).start()
    p = subprocess.Popen(fsd_cmd("monitor", *_connect_args(cfg), "--json", "--rate", "10"),
                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=sub_env())
    try:
        lines: list[tuple[float, dict]] = []
        t_end = time.monotonic() + 25
        while time.monotonic() < t_end and len(lines) < 25:
            line = p.stdout.readline()
            if not line:
                break
            lines.append((time.monotonic(), json.loads(line)))
        sent0, t0 = rig.sent, time.monotonic()
        time.sleep(1.0)
        sender_hz = (rig.sent - sent0) / (time.monotonic() - t0)
    finally:
        stop_proc(p)
        rig.stop()
    assert len(lines) >= 25, f"only {len(lines)} lines"
    last = [snap for _, snap in lines[-15:]]
    times = [t for t, _ in lines[-15:]]
    span = times[-1] - times[0]
    assert 14 / span > 6.0, f"redraw rate fell to {14 / span:.1f} Hz"
    drill = [s["streams"]["/drill/measured_cf"] for s in last if "/drill/measured_cf" in s["streams"]]
    assert drill, "drill stream shown"
    assert max(d["age_s"] for d in drill) < 0.5, "the view fell behind the stream"
    shown = drill[-1]["rate_hz"]
    assert sender_hz > 500, f"this machine published only {sender_hz:.0f} Hz"
    assert 0.5 * sender_hz < shown < 1.5 * sender_hz, f"shown {shown} Hz, sender {sender_hz:.0f} Hz"
