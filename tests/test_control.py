"""ServiceRuntime's one control path: requests are served off the Zenoh threads, in order, and a
request whose handler overruns its deadline gets an error reply instead of silence."""

from __future__ import annotations

import threading
import time

import pytest

from fsd_common.control import call
from fsd_common.errors import ControlError
from fsd_common.messages import ClockReply, ControlReply, WrenchSample
from fsd_common.service import ServiceRuntime
from fsd_common.zsession import open_session
from tests.helpers import wait_until


def _wrench(seq: int) -> WrenchSample:
    return WrenchSample(stamp=time.time_ns(), seq=seq, rdt_seq=seq, ft_seq=seq, status=0,
                        force=(0.0, 0.0, 1.0), torque=(0.0, 0.0, 0.0), frame="drill")


def test_a_slow_handler_blocks_no_zenoh_callback_and_overruns_into_an_error_reply(make_session, router):
    cfg = make_session()
    router(cfg)
    release = threading.Event()
    started = threading.Event()
    handled: list[str] = []

    def handler(req):
        handled.append(req.command)
        if req.command == "slow":
            started.set()
            release.wait(10)
            return ControlReply(ok=True, error="", result={"late": True})
        return ControlReply(ok=True, error="", result={"echo": req.command})

    got: list[int] = []
    with ServiceRuntime(cfg, "svc", "svc") as rt, open_session(cfg) as client:
        rt.control(handler, deadline_s=0.6)
        sub = rt.session.declare_subscriber(rt.keys.measured_cf("drill"),
                                            lambda s: got.append(WrenchSample.decode(s.payload.to_bytes()).seq))
        pub = client.declare_publisher(rt.keys.measured_cf("drill"))
        try:
            assert call(client, rt.keys, "svc", "quick", timeout_s=5.0) == {"echo": "quick"}

            errors: list[str] = []
            elapsed: list[float] = []

            def ask(command: str) -> None:
                t0 = time.monotonic()
                try:
                    call(client, rt.keys, "svc", command, timeout_s=5.0)
                except ControlError as exc:
                    errors.append(str(exc))
                elapsed.append(time.monotonic() - t0)

            asker = threading.Thread(target=ask, args=("slow",))
            asker.start()
            assert started.wait(5)
            # the handler is stuck: subscriber callbacks and the clock queryable still run
            for i in range(20):
                pub.put(_wrench(i).encode())
            wait_until(lambda: len(got) >= 20, timeout=2.0, what="samples while the handler is stuck")
            t0 = time.monotonic()
            clock = ClockReply.decode(next(iter(client.get(rt.keys.clock("svc", "svc"), timeout=2.0))).ok.payload.to_bytes())
            assert clock.service == "svc" and time.monotonic() - t0 < 1.0
            # one more request queues behind the stuck one: it is answered by its deadline too
            queued = threading.Thread(target=ask, args=("queued",))
            queued.start()
            asker.join(5)
            queued.join(5)
            assert not asker.is_alive() and not queued.is_alive()
            assert len(errors) == 2 and all("not answered within 0.6 s" in e for e in errors), errors
            assert max(elapsed) < 2.5, elapsed  # answered at the deadline, not at the client's 5 s timeout
            assert not release.is_set()  # ... while the handler was still running
        finally:
            release.set()
        # once the handler is free again, requests are served as before; the queued one was skipped
        wait_until(lambda: call(client, rt.keys, "svc", "after", timeout_s=5.0) == {"echo": "after"}, timeout=5.0)
        assert "queued" not in handled
        sub.undeclare()
        pub.undeclare()


def test_a_deferred_answer_and_a_bad_request(make_session, router):
    cfg = make_session()
    router(cfg)
    calls = []

    def handler(c):
        if c.request.command == "later":
            calls.append(c)
            return None  # answered from another thread below
        return ControlReply(ok=False, error="no such command", result={})

    with ServiceRuntime(cfg, "svc", "svc") as rt, open_session(cfg) as client:
        server = rt.control_calls(handler, name="other", deadline_s=lambda req: None if req.command == "later" else 1.0)

        def routed() -> bool:
            # a query sent before the router knows the new queryable gets no answer at all (seen
            # once in CI on a loaded machine): wait until a plain request is answered
            try:
                call(client, rt.keys, "other", "nope", timeout_s=1.0)
            except ControlError as exc:
                return "no such command" in str(exc)
            return False

        wait_until(routed, timeout=10.0, what="the control queryable reachable through the router")
        result: list[dict] = []
        t = threading.Thread(target=lambda: result.append(call(client, rt.keys, "other", "later", timeout_s=8.0)))
        t.start()
        wait_until(lambda: calls, timeout=5.0, what="the deferred call")
        time.sleep(1.2)  # past the default deadline: a deferred call without one waits for its answer
        assert calls[0].answer(ControlReply(ok=True, error="", result={"done": 1}))
        assert not calls[0].answer(ControlReply(ok=True, error="", result={"done": 2}))  # only the first counts
        t.join(5)
        assert result == [{"done": 1}]
        with pytest.raises(ControlError, match="no such command"):
            call(client, rt.keys, "other", "nope", timeout_s=5.0)
        replies = list(client.get(rt.keys.control("other"), payload=b"\xc1not msgpack", timeout=5.0))
        assert replies and ControlReply.decode(replies[0].ok.payload.to_bytes()).error.startswith("bad request")
        assert server.bad == 1


# requests no fsd client sends, but a peer may: each is answered, and the server goes on serving
HOSTILE_REQUESTS = [
    b"",
    b"\xc1",  # a byte msgpack never writes
    b"\x93\x01\x02\x03",  # an array, not a map
    # a valid request plus unknown keys under msgpack bin and str types (sorting them raised TypeError)
    b"\x85\xa7command\xa6status\xa4args\x80\xa4data\xc4\x00\xc4\x01x\x01\xa1y\x02",
    b"\x83\xa7command\xc4\x04echo\xa4args\x80\xa4data\xc4\x00",  # command as bytes
    b"\x83\xa7command\xa4echo\xa4args\x92\x01\x02\xa4data\xc4\x00",  # args an array
    b"\x83\xa7command\xa4echo\xa4args\x81\xc4\x01k\x01\xa4data\xc4\x00",  # an args key as bytes
    b"\x81" * 2000 + b"\xc0",  # maps nested 2000 deep
]


def test_no_request_and_no_reply_ends_the_control_thread(make_session, router):
    """A control thread serves every later request of its service (the recorder's start/stop): a
    payload it cannot read gets 'bad request', a reply it cannot encode an error reply, and the next
    request is served as before."""
    import numpy as np

    cfg = make_session()
    router(cfg)

    def handler(req):
        if req.command == "numpy":
            return ControlReply(ok=True, error="", result={"v": np.float32(1.0)})  # msgpack cannot write it
        if req.command == "surrogate":
            return ControlReply(ok=True, error="", result={"v": "\udc80"})  # JSON can decode it, UTF-8 not
        return ControlReply(ok=True, error="", result={"echo": req.command})

    with ServiceRuntime(cfg, "svc", "svc") as rt, open_session(cfg) as client:
        rt.control(handler, deadline_s=2.0)
        wait_until(lambda: _answers(client, rt, "first"), timeout=10.0, what="the control queryable")
        for payload in HOSTILE_REQUESTS:
            replies = list(client.get(rt.keys.control("svc"), payload=payload, timeout=5.0))
            assert replies and replies[0].ok is not None, payload[:40]
            reply = ControlReply.decode(replies[0].ok.payload.to_bytes())
            assert not reply.ok and reply.error, (payload[:40], reply)
            assert _answers(client, rt, "after"), f"no answer after {payload[:40]!r}"
        for command in ("numpy", "surrogate"):
            with pytest.raises(ControlError, match="could not be encoded"):
                call(client, rt.keys, "svc", command, timeout_s=5.0)
            assert _answers(client, rt, "after"), f"no answer after {command}"


def _answers(client, rt, command: str) -> bool:
    try:
        return call(client, rt.keys, "svc", command, timeout_s=3.0) == {"echo": command}
    except ControlError:
        return False


def test_health_keeps_coming_when_last_error_quotes_what_a_peer_sent(make_session, router):
    """last_error often quotes a peer's message; a lone surrogate (rosbridge JSON can carry one)
    cannot be UTF-8 encoded. The health is published with it escaped, and the next ones still come."""
    from fsd_common.messages import Health
    from fsd_common.service import HealthSnapshot

    cfg = make_session()
    router(cfg)
    got: list[Health] = []
    with ServiceRuntime(cfg, "svc", "svc") as rt, open_session(cfg) as client:
        sub = client.declare_subscriber(rt.keys.health("svc", "svc"), lambda s: got.append(Health.decode(s.payload.to_bytes())))
        rt.start_health(lambda: HealthSnapshot(state="degraded", last_error="topic type '\udc80x' unknown"),
                        period_s=0.2)
        wait_until(lambda: len(got) >= 3, timeout=10.0, what="three health messages")
        sub.undeclare()
    assert got[0].last_error == "topic type '\\udc80x' unknown" and got[-1].state == "degraded"
