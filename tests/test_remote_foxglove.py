"""`fsd foxglove`: a WebSocket client subscribes over Foxglove's protocol and decodes a live tip
message, with the topic names, json encoding and JSON schemas of the trial files."""

from __future__ import annotations

import contextlib
import json
import struct
import threading
import time
from collections.abc import Iterator

import pytest

from fsd_common.cli import Target
from fsd_common.keys import Keys
from fsd_common.messages import TipForce, WrenchSample
from fsd_common.trialfile import file_schema_for
from fsd_common.zsession import open_session
from services.monitor.foxglove_bridge import serve_foxglove
from services.monitor.wsclient import TEXT, WebSocket, WebSocketError
from tests.helpers import free_port
from tests.test_remote_fakerig import FakeRig


@contextlib.contextmanager
def _served(cfg, *, max_rate: float) -> Iterator[int]:
    """A fake rig streaming into the session and `fsd foxglove` serving it: the server's port."""
    rig = FakeRig(cfg, rate_hz=100).start()
    port = free_port()
    stop, ready = threading.Event(), threading.Event()
    t = threading.Thread(target=serve_foxglove, args=(Target(cfg, Keys(cfg.session), None, None),),
                         kwargs={"host": "127.0.0.1", "port": port, "max_rate": max_rate, "stop": stop, "ready": ready},
                         daemon=True)
    t.start()
    try:
        assert ready.wait(10)
        yield port
    finally:
        stop.set()
        t.join(10)
        rig.stop()
    assert not t.is_alive()


def _next(ws: WebSocket, channels: dict[str, dict]) -> tuple[int | None, bytes, dict | None]:
    """The next frame (None on a timeout) and, for a text frame, its JSON; the channels it
    advertises are added to `channels`."""
    try:
        op, data = ws.recv()
    except TimeoutError:
        return None, b"", None
    if op != TEXT:
        return op, data, None
    msg = json.loads(data)
    for ch in msg.get("channels", []) if msg.get("op") == "advertise" else []:
        channels[ch["topic"]] = ch
    return op, data, msg


def test_foxglove_client_decodes_a_live_tip_message(make_session, router):
    cfg = make_session()
    router(cfg)
    with _served(cfg, max_rate=0.0) as port:
        channels: dict[str, dict] = {}
        tip_msg = None
        with WebSocket(f"ws://127.0.0.1:{port}/", subprotocols=("foxglove.sdk.v1",)) as ws:
            assert ws.subprotocol == "foxglove.sdk.v1"
            ws.sock.settimeout(1.0)
            sub_id = 0
            deadline = time.monotonic() + 15
            while time.monotonic() < deadline and tip_msg is None:
                op, data, msg = _next(ws, channels)
                if msg is not None:
                    if msg.get("op") == "serverInfo":
                        assert "clientPublish" not in msg.get("capabilities", []), "read-only: no client publish"
                    if msg.get("op") != "status" and sub_id:
                        continue
                elif op is not None:
                    assert data[0] == 0x01, "message data frame"
                    got_id, log_time = struct.unpack_from("<IQ", data, 1)
                    if got_id == sub_id:
                        tip_msg = (log_time, json.loads(data[13:]))
                    continue
                # nothing yet, or a status (foxglove-sdk 0.30 race: a subscribe sent right after the
                # advertise can reach the server before the channel is registered): (re)subscribe
                if "/tip/measured_cf" in channels:
                    if sub_id:
                        ws.send_json({"op": "unsubscribe", "subscriptionIds": [sub_id]})
                    sub_id += 1
                    ws.send_json({"op": "subscribe",
                                  "subscriptions": [{"id": sub_id, "channelId": channels["/tip/measured_cf"]["id"]}]})
        assert tip_msg is not None, f"no tip message; advertised {sorted(channels)}"
        tip = channels["/tip/measured_cf"]
        assert tip["encoding"] == "json" and tip["schemaEncoding"] == "jsonschema"
        assert tip["schemaName"] == TipForce.SCHEMA_NAME
        assert json.loads(tip["schema"]) == file_schema_for(TipForce)  # what trial files carry
        drill = channels.get("/drill/measured_cf")
        assert drill is not None and drill["schemaName"] == WrenchSample.SCHEMA_NAME
        log_time, body = tip_msg
        header = body.pop("header")  # the files' header.stamp, for "header stamp" plots
        decoded = TipForce.from_dict(body)  # the trial files' json: every field, right types
        assert decoded.calibration == FakeRig.CALIBRATION and len(decoded.force) == 3
        assert log_time == decoded.stamp == header["stamp"]["sec"] * 1_000_000_000 + header["stamp"]["nsec"]
        # only foxglove.sdk.v1 is spoken (docs/remote.md): an old client is told so at the handshake
        with pytest.raises(WebSocketError, match="400"):
            WebSocket(f"ws://127.0.0.1:{port}/", subprotocols=("foxglove.websocket.v1",)).close()


def test_one_far_future_stamp_does_not_silence_a_throttled_topic(make_session, router):
    """With --max-rate the bridge drops messages closer than 1/rate apart. It measured that on the
    senders' stamps: after one stamped 2**63 - 1 the topic stayed silent for good. On this host's
    clock it goes on at the rate asked for, and the forged stamp is plotted at receipt."""
    cfg = make_session()
    router(cfg)
    with _served(cfg, max_rate=20.0) as port:
        with WebSocket(f"ws://127.0.0.1:{port}/", subprotocols=("foxglove.sdk.v1",)) as ws, \
                open_session(cfg) as peer:
            ws.sock.settimeout(0.2)
            channels: dict[str, dict] = {}
            sub_id, times = 0, []
            forged_at = None
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline:
                op, data, msg = _next(ws, channels)
                if msg is None and op is not None:
                    got_id, log_time = struct.unpack_from("<IQ", data, 1)
                    if got_id == sub_id:
                        times.append((time.monotonic(), log_time))
                if not times and "/tip/measured_cf" in channels and (op != TEXT or sub_id == 0):
                    sub_id += 1  # (re)subscribe until data comes (see the test above)
                    ws.send_json({"op": "subscribe",
                                  "subscriptions": [{"id": sub_id, "channelId": channels["/tip/measured_cf"]["id"]}]})
                if times and forged_at is None:
                    forged_at = time.monotonic()
                    peer.put(Keys(cfg.session).tip, TipForce(
                        stamp=2**63 - 1, seq=10**9, force=(0.0, 0.0, 1.0), magnitude=1.0, wrench=(0.0, 0.0, 1.0, 0, 0, 0),
                        tool_weight=(0.0,) * 6, hand_force=(0.0,) * 6, calibration="x", flags=[], latency_ns=0).encode())
                if forged_at is not None and time.monotonic() > forged_at + 2.0:
                    break
        assert forged_at is not None, f"no tip message; advertised {sorted(channels)}"
        after = [lt for m, lt in times if m > forged_at + 0.5]
        assert len(after) >= 15, f"{len(after)} tip messages in the 1.5 s after the forged stamp (20/s asked)"
        assert len(after) <= 40, f"{len(after)} tip messages in 1.5 s: the 20/s throttle does not hold"
        assert all(abs(lt - time.time_ns()) < 60e9 for _, lt in times), "a forged stamp was plotted as sent"


def test_trial_log_is_advertised_live_and_carries_a_mark(make_session, router, capsys):
    """`/trial/log` (foxglove.Log, the trial files' copy of the events) is advertised from the
    start, so the layout's Log panel works live, and `fsd trial mark` shows up on it."""
    from fsd_common.cli import main as fsd_main
    from services import recorder
    from services.recorder.conventions import LOG_SCHEMA
    from tests.helpers import ServiceThread, wait_until

    cfg = make_session("recorder:\n  pretrigger_s: 0.2\n  postroll_s: 0.1\n  reserve_mb: 1\n")
    router(cfg)
    rec = ServiceThread(recorder.run, cfg, "recorder").start()
    port = free_port()
    stop, ready = threading.Event(), threading.Event()
    t = threading.Thread(target=serve_foxglove, args=(Target(cfg, Keys(cfg.session), None, None),),
                         kwargs={"host": "127.0.0.1", "port": port, "max_rate": 0.0, "stop": stop, "ready": ready},
                         daemon=True)
    t.start()
    cli = ["--config", cfg.path]
    logs: list[dict] = []
    try:
        assert ready.wait(10)
        wait_until(lambda: fsd_main(["trial", "status", *cli]) == 0, timeout=15, what="recorder control")
        with WebSocket(f"ws://127.0.0.1:{port}/", subprotocols=("foxglove.sdk.v1",)) as ws:
            ws.sock.settimeout(0.2)
            channels: dict[str, dict] = {}
            deadline = time.monotonic() + 10
            while "/trial/log" not in channels and time.monotonic() < deadline:
                _next(ws, channels)  # advertised before any event: no trial runs yet
            ch = channels.get("/trial/log")
            assert ch is not None, f"/trial/log not advertised; advertised {sorted(channels)}"
            assert ch["schemaName"] == "foxglove.Log" and ch["encoding"] == "json"
            assert json.loads(ch["schema"]) == LOG_SCHEMA  # what trial files carry
            sub_id, marked, started = 0, 0.0, False
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and not any(x["message"].startswith("mark") for x in logs):
                op, data, msg = _next(ws, channels)
                if msg is None and op is not None and data[0] == 0x01:
                    got_id, _log_time = struct.unpack_from("<IQ", data, 1)
                    if got_id == sub_id:
                        logs.append(json.loads(data[13:]))
                    continue
                if sub_id == 0 or (msg is not None and msg.get("op") == "status"):  # (re)subscribe (see above)
                    sub_id += 1
                    ws.send_json({"op": "subscribe", "subscriptions": [{"id": sub_id, "channelId": ch["id"]}]})
                    continue
                if not started:
                    assert fsd_main(["trial", "start", "egg-point", "--force", *cli]) == 0
                    started = True
                if time.monotonic() - marked > 1.0:  # again, should the subscription have come too late
                    assert fsd_main(["trial", "mark", "burr touches", *cli]) == 0
                    marked = time.monotonic()
        if started:
            assert fsd_main(["trial", "stop", *cli]) == 0
    finally:
        stop.set()
        t.join(10)
        rec.stop()
    capsys.readouterr()
    mark = next((x for x in logs if x["message"].startswith("mark")), None)
    assert mark is not None, f"no mark on /trial/log; got {logs}"
    assert mark["message"] == "mark egg-point: burr touches" and mark["level"] == 2
    assert mark["name"].endswith("egg-point-001") and set(mark["timestamp"]) == {"sec", "nsec"}
    assert abs(mark["timestamp"]["sec"] - time.time()) < 60
