"""Fault injection into the Net F/T path: a scripted box (tests/rdt_fault_box.py, written from the
protocol alone) sends genuine records mixed with every fault a network or a broken box produces.
Every genuine record must come out exactly once, nothing injected may come out, and the counters
must say exactly what was injected."""

from __future__ import annotations

import random
import socket
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fsd_common import netft
from fsd_common.messages import Health, WrenchSample
from fsd_common.zsession import open_session
from services import netft_bridge
from tests.helpers import ServiceThread, wait_until
from tests.rdt_fault_box import AWAIT_START, Pause, ScriptedBox, record

RATE_HZ = 1000
FT_STEP = 7  # 7000 Hz box clock / 1000 Hz
RANGE = 20_000  # counts; the rated range the client is given (so x1.5 = 30 000 is the limit)
CAL = netft.Calibration(1000.0, 1000.0, "N", "Nm", rated=(RANGE / 1000.0,) * 6)
STATUS_WORD = 0x80020000

OPS = ["ok"] * 8 + ["drop", "dup", "swap", "status", "implausible"]
INSERTS = ["none"] * 6 + ["junk", "truncated", "multi", "far_ahead", "far_back"]


@dataclass
class Script:
    datagrams: list[bytes] = field(default_factory=list)
    genuine: list[tuple[int, tuple[int, ...]]] = field(default_factory=list)  # (rdt, counts) to come out
    expect: Counter[str] = field(default_factory=Counter)


def build_script(ops: list[str], inserts: list[str], rng: random.Random, start_rdt: int,
                 ft0: int) -> Script:
    """Genuine records start_rdt, start_rdt+1, ... with the given fault at each one and the given
    datagram inserted before it. The first and last records are clean so both ends are settled."""
    ops = ["ok"] * 4 + ops + ["ok"] * 40
    inserts = ["none"] * 4 + inserts + ["none"] * (len(ops) - 4 - len(inserts))
    sc = Script()
    # junk is random bytes from a seeded PRNG: hypothesis shrinks the seed, not the bytes, so its
    # minimal "junk" is not a structured record (all zeros reads as a stale duplicate of record 0)
    noise = random.Random(rng.getrandbits(64))
    later: dict[int, list[bytes]] = {}
    i = 0

    def rdt(k: int) -> int:
        return (start_rdt + k) & 0xFFFFFFFF

    def genuine(k: int, status: int = 0, counts: tuple[int, ...] | None = None) -> bytes:
        counts = counts or tuple(rng.randint(-RANGE, RANGE) for _ in range(6))
        return record(start_rdt + k, ft0 + FT_STEP * k, counts, status)

    def counts_of(dgram: bytes) -> tuple[int, ...]:
        return tuple(int.from_bytes(dgram[12 + 4 * j:16 + 4 * j], "big", signed=True) for j in range(6))

    while i < len(ops):
        ins = inserts[i]
        if ins == "junk":
            sc.datagrams.append(noise.randbytes(36))
            sc.expect["suspect"] += 1
        elif ins == "truncated":
            sc.datagrams.append(noise.randbytes(rng.choice([0, 1, 8, 20, 35, 37, 40, 100])))
            sc.expect["malformed"] += 1
        elif ins == "multi":  # two records in one datagram: buffered mode, which fsd never requests
            sc.datagrams.append(genuine(i) + genuine(i + 1))
            sc.expect["malformed"] += 1
        elif ins in ("far_ahead", "far_back"):
            jump = rng.randint(1000, 2**31 - 1) * (1 if ins == "far_ahead" else -1)
            sc.datagrams.append(record(start_rdt + i + jump, ft0 + FT_STEP * i, (1, 2, 3, 4, 5, 6)))
            sc.expect["suspect"] += 1
        op = ops[i]
        nxt = ops[i + 1] if i + 1 < len(ops) else None
        if op == "swap" and nxt == "ok" and inserts[i + 1] == "none":
            a, b = genuine(i), genuine(i + 1)
            sc.datagrams += [b, a]
            sc.genuine += [(rdt(i + 1), counts_of(b)), (rdt(i), counts_of(a))]
            sc.expect["out_of_order"] += 1
            i += 1
            sc.datagrams += later.pop(i, [])
        elif op == "drop":
            sc.expect["lost"] += 1
        elif op == "implausible":
            sc.datagrams.append(genuine(i, counts=(0, 0, 40_000 * rng.choice([-1, 1]), 0, 0, 0)))
            sc.expect["implausible"] += 1
        else:
            status = STATUS_WORD if op == "status" else 0
            d = genuine(i, status)
            sc.datagrams.append(d)
            sc.genuine.append((rdt(i), counts_of(d)))
            sc.expect["status_errors"] += bool(status)
            if op == "dup":
                later.setdefault(i + rng.randint(1, 8), []).append(d)
                sc.expect["duplicates"] += 1
        i += 1
        sc.datagrams += later.pop(i, [])
    sc.expect["samples"] = len(sc.genuine)
    return sc


class Received:
    def __init__(self) -> None:
        self.records: list[tuple[int, tuple[int, ...], int]] = []  # (rdt, counts, status)
        self.lock = threading.Lock()

    def __call__(self, batch: netft.Batch) -> None:
        with self.lock:
            self.records.extend((rec.rdt_sequence, rec.counts, rec.status) for rec, _ in batch)


COUNTED = ("samples", "lost", "malformed", "duplicates", "out_of_order", "suspect", "implausible",
           "status_errors")


def run_client(script: list[object], *, stall_timeout_s: float = 5.0) -> tuple[netft.RdtClient, Received, ScriptedBox]:
    got = Received()
    with ScriptedBox(script) as box:
        client = netft.RdtClient("127.0.0.1", box.port, CAL, got, rate_hz=RATE_HZ, stall_timeout_s=stall_timeout_s)
        t = threading.Thread(target=client.run, daemon=True)
        t.start()
        try:
            assert box.done.wait(5), f"the box did not finish its script (commands {box.commands})"
            # the client has drained its socket once the counters stop moving
            last, still_since = None, time.monotonic()
            while time.monotonic() - still_since < 0.15:
                now = client.counters.as_dict()
                if now != last:
                    last, still_since = now, time.monotonic()
                time.sleep(0.01)
        finally:
            client.stop()
            t.join(2)
    return client, got, box


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ops=st.lists(st.sampled_from(OPS), min_size=10, max_size=120),
       inserts=st.lists(st.sampled_from(INSERTS), max_size=120),
       start_rdt=st.sampled_from([1, 2**32 - 60, 123_456]),
       ft0=st.integers(0, 2**32 - 1),
       rng=st.randoms(use_true_random=False))
def test_every_genuine_record_once_nothing_injected_exact_counters(ops, inserts, start_rdt, ft0, rng):
    sc = build_script(ops, inserts[: len(ops)], rng, start_rdt & 0xFFFFFFFF, ft0)
    client, got, _ = run_client(list(sc.datagrams))
    out = [(rdt, counts) for rdt, counts, _ in got.records]
    assert Counter(out) == Counter(sc.genuine), "published exactly the genuine records, each once"
    assert all(abs(c) <= RANGE for _, counts in out for c in counts), "no injected value came out"
    counters = client.counters.as_dict()
    assert {k: counters[k] for k in COUNTED} == {k: sc.expect[k] for k in COUNTED}
    assert sum(1 for *_, s in got.records if s) == sc.expect["status_errors"]


class Stamped:
    """on_records collector keeping each record's stamp."""

    def __init__(self) -> None:
        self.records: list[tuple[int, int]] = []  # (rdt, stamp)
        self.lock = threading.Lock()

    def __call__(self, batch: netft.Batch) -> None:
        with self.lock:
            self.records.extend((rec.rdt_sequence, t) for rec, t in batch)


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(sizes=st.lists(st.integers(1, netft.MAX_BUFFER), min_size=3, max_size=40),
       fates=st.lists(st.sampled_from(["sent"] * 6 + ["dropped", "torn", "junk", "junk_records"]), max_size=40),
       start_rdt=st.sampled_from([1, 2**32 - 60, 123_456]),
       ft0=st.integers(0, 2**32 - 1),
       rng=st.randoms(use_true_random=False))
def test_buffered_datagrams_every_record_once_at_its_own_time(sizes, fates, start_rdt, ft0, rng):
    """Buffered mode: datagrams of 1..40 records, some lost whole, some torn (not whole records),
    random datagrams between them. Every record of an intact datagram comes out once, stamped one
    box period after the one before it in its datagram; the counters say exactly what happened."""
    noise = random.Random(rng.getrandbits(64))
    sizes = [4] + sizes + [40]  # clean at both ends, so every fault in between is settled
    fates = ["sent"] + fates[: len(sizes) - 2] + ["sent"] * (len(sizes) - 1 - len(fates[: len(sizes) - 2]))
    script: list[object] = []
    groups: list[list[int]] = []  # rdt of the records of each intact datagram
    expect = Counter[str]()
    k = 0
    for size, fate in zip(sizes, fates, strict=True):
        recs = [record(start_rdt + k + j, ft0 + FT_STEP * (k + j), (j, 1, 2, 3, 4, 5)) for j in range(size)]
        rdts = [(start_rdt + k + j) & 0xFFFFFFFF for j in range(size)]
        k += size
        if fate == "junk":  # a random datagram that is not whole records, before this one
            script.append(noise.randbytes(noise.choice([0, 1, 35, 37, 100, 36 * 41])))
            expect["malformed"] += 1
        elif fate == "junk_records":  # random bytes that do split into two records: never published
            script.append(noise.randbytes(72))
            expect["suspect"] += 2
        if fate == "dropped":
            expect["lost"] += size
        elif fate == "torn":
            script.append(b"".join(recs)[: 36 * size - noise.randint(1, 35)])
            expect["malformed"] += 1
            expect["lost"] += size
        else:
            script.append(b"".join(recs))
            groups.append(rdts)
    got = Stamped()
    t0 = time.time_ns()
    with ScriptedBox(script) as box:
        client = netft.RdtClient("127.0.0.1", box.port, CAL, got, rate_hz=RATE_HZ, buffer_size=10,
                                 stall_timeout_s=5.0)
        t = threading.Thread(target=client.run, daemon=True)
        t.start()
        try:
            assert box.done.wait(5)
            wait_until(lambda: len(got.records) == sum(map(len, groups)), timeout=3, what="every record")
            time.sleep(0.1)
        finally:
            client.stop()
            t.join(2)
    assert box.commands[0] == netft.CMD_START_BUFFERED
    assert [r for r, _ in got.records] == [r for g in groups for r in g], "every intact record once, in order"
    stamp = dict(got.records)
    for g in groups:
        assert [stamp[b] - stamp[a] for a, b in zip(g, g[1:], strict=False)] == [1_000_000] * (len(g) - 1)
        assert t0 - 40_000_000 < stamp[g[0]] and stamp[g[-1]] <= time.time_ns()
    counters = client.counters.as_dict()
    expect["samples"] = len(got.records)
    assert {k: counters[k] for k in COUNTED} == {k: expect[k] for k in COUNTED}


def clean(n: int, start: int, ft0: int, *, first_index: int = 0) -> list[bytes]:
    return [record(start + k, ft0 + FT_STEP * (first_index + k), (k, -k, 2 * k, 0, 1, -1))
            for k in range(n)]


def test_one_far_jump_does_not_stall_the_stream():
    """Seen on c0a5c7e: one record at rdt+1e9 made every later genuine record out_of_order."""
    script: list[object] = clean(50, 1, 100)
    script.append(record(50 + 1_000_000_000, 100 + FT_STEP * 50, (9_999_999,) * 6))
    script += clean(200, 51, 100 + FT_STEP * 50)
    client, got, _ = run_client(script)
    assert [r for r, *_ in got.records] == list(range(1, 251))
    c = client.counters
    assert (c.lost, c.suspect, c.out_of_order) == (0, 1, 0)


def test_random_datagrams_of_two_records_are_malformed_not_published():
    """Seen on c0a5c7e: 72 random bytes decoded as two records, one published as |F| = 1.6 kN."""
    rng = random.Random(7)
    script: list[object] = []
    for k in range(300):
        script.append(record(1 + k, FT_STEP * k, (10, 20, 30, 1, 2, 3)))
        if k % 10 == 5:
            script.append(rng.randbytes(72))
    client, got, _ = run_client(script)
    assert len(got.records) == 300 and {c for _, c, _ in got.records} == {(10, 20, 30, 1, 2, 3)}
    assert client.counters.malformed == 30 and client.counters.lost == 0


def test_box_that_keeps_counting_across_a_re_request():
    """The box stops sending (cable pulled), the client re-requests, the box resumes where it was:
    its records are new data (the ft clock moved on), none is dropped or counted lost."""
    script: list[object] = clean(100, 1, 0)
    script += [Pause(0.5), AWAIT_START]
    script += clean(100, 101, 7000, first_index=0)  # rdt goes on at 101, ft jumped ~1 s
    client, got, box = run_client(script, stall_timeout_s=0.2)
    assert box.commands.count(netft.CMD_START_REALTIME) >= 2
    assert [r for r, *_ in got.records] == list(range(1, 201))
    assert (client.counters.lost, client.counters.suspect) == (0, 0)
    assert client.counters.reconnects >= 1


def test_box_that_restarts_at_one_after_a_re_request():
    script: list[object] = clean(100, 1, 0)
    script += [Pause(0.5), AWAIT_START]
    script += clean(100, 1, 50_000)  # a real box restarts rdt_sequence at 1 on every start request
    client, got, _ = run_client(script, stall_timeout_s=0.2)
    assert [r for r, *_ in got.records] == list(range(1, 101)) * 2
    assert (client.counters.lost, client.counters.suspect) == (0, 0)


def test_junk_flood_re_requests_the_stream():
    """Only refused datagrams for longer than the stall timeout: the client asks for the stream again."""
    rng = random.Random(3)
    script: list[object] = clean(20, 1, 0)
    script += [rng.randbytes(36) for _ in range(400)] + [Pause(0.3)]
    script += clean(20, 21, FT_STEP * 20 + 7000)
    client, got, box = run_client(script, stall_timeout_s=0.1)
    assert box.commands.count(netft.CMD_START_REALTIME) >= 2
    assert len(got.records) == 40 and client.counters.suspect == 400


def test_lost_never_exceeds_what_the_box_clock_allows():
    """After the stream goes quiet, a run 5000 records ahead whose ft clock says only 11 records'
    time passed becomes the new stream, with at most 10 counted lost, not 4999."""
    script: list[object] = clean(20, 1, 0)
    script += [Pause(0.2)]
    script += clean(30, 20 + 5000, FT_STEP * 30)
    client, got, _ = run_client(script)
    assert len(got.records) == 50
    assert client.counters.lost <= 10


def test_a_run_that_contradicts_the_live_stream_is_refused():
    """While genuine records keep coming, a consistent run that jumped further than the box's clock
    allows (another sender, a replay) is never published, however long it is."""
    script: list[object] = []
    for k in range(200):
        script.append(record(1 + k, FT_STEP * k, (1, 1, 1, 0, 0, 0)))
        script.append(record(1 + k + 50_000, FT_STEP * k, (9, 9, 9, 0, 0, 0)))
    client, got, _ = run_client(script)
    assert [r for r, *_ in got.records] == list(range(1, 201))
    assert client.counters.suspect + client.guard.pending == 200 and client.counters.lost == 0


def test_injected_values_never_reach_the_bus(make_session, router):
    """End to end: the bridge service, a router and a subscriber; 1 kHz with a record dropped every
    50 and junk every 100 datagrams (the issue's emulator run): every genuine record arrives once,
    with its values, and the bridge's health counts what was injected."""
    rng = random.Random(11)
    script: list[object] = []
    genuine: dict[int, tuple[int, ...]] = {}
    junk = Counter[int]()
    for k in range(3040):  # the last 40 clean, so every fault before them is settled
        if k % 100 == 99 and k < 3000:
            size = rng.choice([36, 72])
            script.append(rng.randbytes(size))
            junk[size] += 1
        if k % 50 == 49 and k < 3000:
            continue
        counts = tuple(rng.randint(-RANGE, RANGE) for _ in range(6))
        script.append(record(1 + k, FT_STEP * k, counts))
        genuine[1 + k] = counts
    box = ScriptedBox(script)
    cfg = make_session(f"""
        sensors:
          drill:
            address: 127.0.0.1:{box.port}
            rate_hz: {RATE_HZ}
            counts_per_force: 1000
            counts_per_torque: 1000
            rated_range: [20, 20, 20, 20, 20, 20]
        """)
    router(cfg)
    seen: list[WrenchSample] = []
    health: list[Health] = []
    session = open_session(cfg)
    session.declare_subscriber(f"fsd/{cfg.session}/drill/measured_cf",
                               lambda smp: seen.append(WrenchSample.decode(smp.payload.to_bytes())))
    session.declare_subscriber(f"fsd/{cfg.session}/health/netft-bridge/drill",
                               lambda smp: health.append(Health.decode(smp.payload.to_bytes())))
    with box:
        bridge = ServiceThread(netft_bridge.run, cfg, "drill").start()
        try:
            assert box.done.wait(20)
            wait_until(lambda: len(seen) >= len(genuine), timeout=10, what="every genuine record")
            wait_until(lambda: health and health[-1].counters["samples"] == len(genuine), timeout=5,
                       what="health to count every record")
        finally:
            bridge.stop()
            session.close()
    assert sorted(m.rdt_seq for m in seen) == sorted(genuine)
    for m in seen:
        want = genuine[m.rdt_seq]
        assert m.force == pytest.approx([c / 1000 for c in want[:3]], rel=1e-12, abs=1e-12)
        assert m.torque == pytest.approx([c / 1000 for c in want[3:]], rel=1e-12, abs=1e-12)
    c = health[-1].counters
    assert c["lost"] == 3000 // 50
    assert (c["malformed"], c["suspect"], c["out_of_order"]) == (junk[72], junk[36], 0)


class StallingReceiver:
    """Keeps (rdt, stamp) of every record, and holds the receive thread for `stall_s` on the first
    batch: what a garbage-collector pause, a descheduled thread or a slow publish does to it."""

    def __init__(self, stall_s: float) -> None:
        self.stall_s = stall_s
        self.stamps: list[tuple[int, int]] = []

    def __call__(self, batch: netft.Batch) -> None:
        first = not self.stamps
        self.stamps.extend((rec.rdt_sequence, t) for rec, t in batch)
        if first:
            time.sleep(self.stall_s)


def _kernel_stamps_here() -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        return netft.enable_kernel_stamps(s)


@pytest.mark.skipif(not _kernel_stamps_here(),
                    reason="no kernel receive stamps on this platform (the loop stamps when it reads)")
def test_a_record_that_waited_in_the_socket_keeps_the_time_it_arrived():
    """Records that came in while the receive thread was held are stamped when the kernel received
    them, not when the loop got round to reading them: each stamp lies within its datagram's send
    (loopback delivers inside the sender's call). A loop that stamps on reading gives every record
    of the stall the time of the read, up to 0.3 s late."""
    n = 400
    script: list[object] = [Pause(0.05)]  # the kernel's stamping is switched on asynchronously
    for k, dgram in enumerate(clean(n, 1, 100)):
        script += [dgram, Pause(0.001)] if k % 2 else [dgram]
    got = StallingReceiver(stall_s=0.3)
    with ScriptedBox(script, burst=10**9) as box:
        client = netft.RdtClient("127.0.0.1", box.port, CAL, got, rate_hz=RATE_HZ, stall_timeout_s=5.0)
        t = threading.Thread(target=client.run, daemon=True)
        t.start()
        try:
            assert box.done.wait(10), f"the box did not finish its script (commands {box.commands})"
            wait_until(lambda: len(got.stamps) == n, timeout=5, what="every record")
        finally:
            client.stop()
            t.join(2)
    assert client.kernel_stamps
    assert [r for r, _ in got.stamps] == list(range(1, n + 1))
    # the stall covered most of the script (about 0.2 s of sending): those records were read late
    first_read_done = box.sent_ns[0][1] + int(0.3e9)
    held = [k for k, (before, _) in enumerate(box.sent_ns) if before < first_read_done and k > 0]
    assert len(held) > n / 4, "the test must hold records in the socket"
    late = [(k + 1, stamp - box.sent_ns[k][1]) for k, (_, stamp) in enumerate(got.stamps)
            if not box.sent_ns[k][0] <= stamp <= box.sent_ns[k][1] + 1_000_000]
    assert not late, f"records stamped outside their send (rdt, ns after it): {late[:5]}"
