"""The router's denial counter (services.router.DenialCounter) on zenoh's access-control log lines.

The lines are written as zenoh 1.x writes them (captured from `fsd run router` with
deploy/router/router-acl.json5: ANSI colours, thread ids, the per-key permission-cache fill that
evaluates every message kind after `caching permissions for ...`). A denied message is counted
once; a fill's evaluations are not messages and are never counted, whichever session's they are.
"""

from __future__ import annotations

import io
import logging

from hypothesis import given, settings
from hypothesis import strategies as st

from services.router import DenialCounter

TARGET = "zenoh::net::routing::interceptor::access_control"
# what a fill evaluates, per flow, in zenoh's order
KINDS = ("Query", "Reply", "Put", "Delete", "Declare/Undeclare Subscriber", "Declare/Undeclare Queryable",
         "Declare/Undeclare Liveliness Token", "Liveliness Query", "Declare Liveliness Subscriber")
USERS = {"a" * 32: "fsd-service", "b" * 32: "fsd-monitor", "c" * 32: "fsd-operator"}
KEYS = ("fsd/t/drill/measured_cf", "fsd/t/recorder/control")


def line(thread: int, text: str) -> bytes:
    return (f"\x1b[2m2026-12-22T05:28:28.418195Z\x1b[0m \x1b[35mTRACE\x1b[0m \x1b[2mrx-{thread % 2}\x1b[0m "
            f"\x1b[2mThreadId({thread:02d})\x1b[0m \x1b[2m{TARGET}\x1b[0m\x1b[2m:\x1b[0m {text}").encode()


def decision(thread: int, zid: str, what: str, key: str, denied: bool, cached: bool = False, flow: str = "ingress") -> bytes:
    verdict = "unauthorized" if denied else "authorized"
    if cached:
        return line(thread, f"Using cached result: {zid} is {verdict} to {what} ({flow}) on {key}")
    return line(thread, f"{zid} on Interface(lo)+Username({USERS[zid]})+Transport(Tcp)+{zid} is {verdict} to {what} "
                        f"({flow}) on {key}")


def fill(thread: int, zid: str, key: str, denied: set[str]) -> list[bytes]:
    """A permission-cache fill, ingress then egress, with `denied` the kinds the user may not."""
    out = []
    for flow in ("ingress", "egress"):
        out.append(line(thread, f"ACL ({flow}): caching permissions for `{key}` ..."))
        out += [decision(thread, zid, what, key, what in denied, flow=flow) for what in KINDS]
    return out


def counter() -> DenialCounter:
    return DenialCounter(passthrough=io.BytesIO())


def feed(c: DenialCounter, lines: list[bytes]) -> None:
    c.feed_chunk(lines)


def test_a_fill_for_one_session_does_not_hide_the_denied_puts_of_another(caplog):
    """The netns test's flake: the service's subscriber on the drill key filled the permission cache
    on a thread, then the monitor's undeclared puts on that key were decided on the same thread."""
    c = counter()
    key = KEYS[0]
    feed(c, fill(9, "a" * 32, key, denied={"Query", "Declare/Undeclare Queryable"}))
    with caplog.at_level(logging.WARNING, logger="services.router"):
        feed(c, [decision(9, "b" * 32, "Put", key, denied=True) for _ in range(20)])
    assert c.snapshot()["denied_put"] == 20
    assert "denied put (ingress) by user 'fsd-monitor' on fsd/t/drill/measured_cf" in caplog.text


def test_a_fills_own_evaluations_are_not_counted_and_its_later_messages_are():
    c = counter()
    key = KEYS[0]
    monitor = "b" * 32
    feed(c, fill(8, monitor, key, denied={"Query", "Reply", "Put", "Delete"}))
    assert c.snapshot()["denied_total"] == 0
    feed(c, [decision(8, monitor, "Put", key, denied=True, cached=True) for _ in range(3)])
    feed(c, [decision(8, monitor, "Put", key, denied=True) for _ in range(2)])  # undeclared puts of its own
    assert c.snapshot()["denied_put"] == 5


@settings(max_examples=200, deadline=None)
@given(events=st.lists(st.tuples(st.sampled_from(["fill", "put", "cached put", "query", "allowed"]),
                                 st.sampled_from([8, 9]), st.sampled_from(sorted(USERS)), st.sampled_from(KEYS),
                                 st.sets(st.sampled_from(KINDS))), max_size=30),
       other=st.lists(st.integers(0, 3), max_size=30))
def test_every_denied_message_is_counted_once_and_no_fill_line_is(events, other):
    """Fills and messages of three users on two threads, each thread's lines in its own order and the
    two threads interleaved: the counts are the denied messages, nothing of the fills."""
    streams: dict[int, list[bytes]] = {8: [], 9: []}
    want = {"put": 0, "query": 0}
    for kind, thread, zid, key, denied in events:
        if kind == "fill":
            streams[thread] += fill(thread, zid, key, denied)
        elif kind == "allowed":
            streams[thread].append(decision(thread, zid, "Put", key, denied=False, cached=True))
        else:
            what = "Query" if kind == "query" else "Put"
            streams[thread].append(decision(thread, zid, what, key, denied=True, cached=kind == "cached put"))
            want["query" if kind == "query" else "put"] += 1
    lines: list[bytes] = []
    a, b = streams[8], streams[9]
    for k in other:  # interleave: take k lines of thread 8, then one of thread 9, ...
        lines += a[:k]
        del a[:k]
        lines += b[:1]
        del b[:1]
    lines += a + b
    c = counter()
    feed(c, lines)
    got = c.snapshot()
    assert (got["denied_put"], got["denied_query"], got["denied_other"]) == (want["put"], want["query"], 0)
