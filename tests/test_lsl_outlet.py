"""lsl-outlet: the sensors and the tip force as LSL streams (docs/lsl.md).

End to end with real Zenoh on loopback and a real pylsl StreamInlet: known wrenches and tips are
published with box counters and receive stamps that are late by a few ms (as a loaded host's are);
the inlet gets every stream with its labels, units and the session's rate, every value as sent, and
every sample stamped with its *acquisition* time (the counter's, not the receive stamp) mapped to
`local_clock()`. LSL discovery stays on this host: liblsl reads the config this module writes
(`LSLAPICFG`: resolve scope `machine`, 127.0.0.1 only, IPv6 off, a session id of its own, so no
query leaves the host and no other LSL stream on it is seen).
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from fsd_common.cli import main as cli_main
from fsd_common.config import SessionConfig, parse_config
from fsd_common.errors import ConfigError
from fsd_common.keys import Keys
from fsd_common.messages import Health, TipForce, WrenchSample, pack_batch
from fsd_common.service import Publisher
from fsd_common.zsession import open_session
from services.lsl_outlet import run
from services.lsl_outlet.config import settings
from services.lsl_outlet.streams import TIP_CHANNELS, WRENCH_CHANNELS, LslClock
from services.registry import REGISTRY
from tests.helpers import ServiceThread, wait_until

pylsl = pytest.importorskip("pylsl", reason="pylsl is not installed (pip install -e '.[test]' or '.[lsl]')")

REPO = Path(__file__).resolve().parents[1]
LSL_SESSION_ID = f"fsd-test-{os.getpid()}-{uuid.uuid4().hex[:8]}"
LSL_API_CFG = f"""\
[ports]
IPv6 = disable
[multicast]
ResolveScope = machine
ListenAddress = 127.0.0.1
Interfaces = {{127.0.0.1}}
[lab]
SessionID = {LSL_SESSION_ID}
KnownPeers = {{}}
[log]
level = -3
"""
TOLERANCE_S = 0.0005  # LSL time vs the acquisition time mapped to local_clock() here


@pytest.fixture(scope="module", autouse=True)
def lsl_on_loopback(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """liblsl reads its config once, at its first outlet or resolver: before any in this module."""
    path = tmp_path_factory.mktemp("lsl") / "lsl_api.cfg"
    path.write_text(LSL_API_CFG)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("LSLAPICFG", str(path))
        yield path


# --- what the test publishes -----------------------------------------------------------------------


@dataclass
class Stream:
    """Records of one sensor as a box makes them and a host receives them."""

    rate_hz: int
    values: list[list[float]] = field(default_factory=list)
    true_ns: list[int] = field(default_factory=list)  # when the box sampled (the counter's time)
    stamp_ns: list[int] = field(default_factory=list)  # when the host received it (late by 0..8 ms)
    msgs: list[WrenchSample] = field(default_factory=list)


def make_stream(rate_hz: int, n: int, t0_ns: int, rng: np.random.Generator) -> Stream:
    period = 1_000_000_000 // rate_hz
    ticks = 7000 // rate_hz  # the box's 7000 Hz counter per record
    st = Stream(rate_hz)
    for i in range(n):
        true = t0_ns + i * period
        # every 5th record on time (they pin the counter to the host clock), the others 30-80 % of a
        # period late: receive stamps stay in order, and differ from the acquisition time by ms
        delay = 0 if i % 5 == 0 else int(rng.uniform(0.3, 0.8) * period)
        v = [float(x) for x in rng.normal(0.0, 2.0, 6)]
        st.values.append(v)
        st.true_ns.append(true)
        st.stamp_ns.append(true + delay)
        st.msgs.append(WrenchSample(stamp=true + delay, seq=i + 1, rdt_seq=i + 1, ft_seq=10_000 + i * ticks,
                                    status=0, force=(v[0], v[1], v[2]), torque=(v[3], v[4], v[5]), frame="s"))
    return st


def tip_for(w: WrenchSample, rng: np.random.Generator) -> TipForce:
    f = (float(rng.normal()), float(rng.normal()), float(rng.normal()))
    wrench = (0.1, 0.2, f[2], 0.01, 0.02, 0.03)
    return TipForce(stamp=w.stamp, seq=w.seq, force=f, magnitude=math.hypot(*f), wrench=wrench,
                    tool_weight=(0.0,) * 6, hand_force=(0.0,) * 6, calibration="", flags=[], latency_ns=1000)


class HealthWatch:
    def __init__(self, session: Any, keys: Keys) -> None:
        self.last: Health | None = None
        self._sub = session.declare_subscriber(keys.health("lsl-outlet", "lsl-outlet"), self._on)

    def _on(self, sample: Any) -> None:
        self.last = Health.decode(sample.payload.to_bytes())

    def counter(self, name: str) -> int:
        return self.last.counters.get(name, 0) if self.last is not None else 0


# --- what an LSL client sees ---------------------------------------------------------------------------


def resolve(session: str, names: set[str], timeout: float = 10.0) -> dict[str, Any]:
    """The session's streams by source (the part of the source_id after fsd/<session>/)."""
    prefix = f"fsd/{session}/"
    found: dict[str, Any] = {}

    def all_found() -> bool:
        for info in pylsl.resolve_bypred(f"starts-with(source_id,'{prefix}')", minimum=len(names), timeout=1.0):
            found[info.source_id()[len(prefix):]] = info
        return names <= set(found)

    wait_until(all_found, timeout=timeout, interval=0.05, what=f"LSL streams {sorted(names)}")
    return found


def channel_meta(info: Any) -> list[tuple[str, str, str]]:
    out = []
    ch = info.desc().child("channels").child("channel")
    while not ch.empty():
        out.append((ch.child_value("label"), ch.child_value("unit"), ch.child_value("type")))
        ch = ch.next_sibling()
    return out


class Pulled:
    """Everything an inlet has delivered so far."""

    def __init__(self, inlet: Any) -> None:
        self.inlet = inlet
        self.values: list[list[float]] = []
        self.stamps: list[float] = []

    def pull(self) -> int:
        values, stamps = self.inlet.pull_chunk(timeout=0.0, max_samples=4096)
        self.values += values
        self.stamps += stamps
        return len(self.values)


def open_inlets(infos: dict[str, Any]) -> dict[str, Pulled]:
    out = {}
    for name, info in infos.items():
        inlet = pylsl.StreamInlet(info, max_buflen=60, recover=False)
        inlet.open_stream(timeout=5.0)  # connected before anything is pushed: an inlet gets what comes after
        out[name] = Pulled(inlet)
    return out


def local_offset() -> float:
    """local_clock() - wall clock, s, as the test measures it."""
    a = pylsl.local_clock()
    wall = time.time_ns()
    b = pylsl.local_clock()
    return (a + b) / 2 - wall * 1e-9


# --- end to end ---------------------------------------------------------------------------------------


def test_an_inlet_gets_every_stream_at_its_rate_with_labels_units_values_and_acquisition_times(
        make_session, router):
    cfg = make_session("compensator: {}\nlsl: {}\n", name=f"lsl{os.getpid()}",
                       sensors=("drill", "wrist", "phantom"), rates={"drill": 100, "wrist": 200, "phantom": 100})
    router(cfg)
    keys = Keys(cfg.session)
    rng = np.random.default_rng(29)
    t0 = time.time_ns() - 10_000_000_000
    n = 400  # 4 s of box time: the counter proves itself after 2 s, so both sides of that are seen
    streams = {"drill": make_stream(100, n, t0, rng), "wrist": make_stream(200, 2 * n, t0, rng),
               "phantom": make_stream(100, n, t0, rng)}
    tips = [tip_for(w, rng) for w in streams["drill"].msgs]
    with open_session(cfg) as session:
        health = HealthWatch(session, keys)
        svc = ServiceThread(run, cfg, "lsl-outlet").start()
        try:
            infos = resolve(cfg.session, {"drill", "wrist", "phantom", "tip"})
            inlets = open_inlets(infos)
            # the stream declarations: names, types, rates, format, labels and units
            for name, p in inlets.items():
                info = p.inlet.info(timeout=5.0)
                assert info.name() == f"fsd-{name}" and info.source_id() == f"fsd/{cfg.session}/{name}"
                assert info.type() == ("Force" if name == "tip" else "Wrench")
                assert info.nominal_srate() == (200.0 if name == "wrist" else 100.0)
                assert info.channel_format() == pylsl.cf_double64
                want = TIP_CHANNELS if name == "tip" else WRENCH_CHANNELS
                assert channel_meta(info) == [(c.label, c.unit, c.type) for c in want]
                assert info.channel_count() == len(want)
                fsd = info.desc().child("fsd")
                assert fsd.child_value("session") == cfg.session and fsd.child_value("source") == name
                assert fsd.child_value("key") == (keys.tip if name == "tip" else keys.measured_cf(name))
                assert "acquisition time" in fsd.child_value("time")
            # (a resolved StreamInfo has no description: the inlet fetches it from the outlet)
            assert channel_meta(inlets["drill"].inlet.info())[3] == ("torque_x", "N·m", "Torque")
            pubs = {name: Publisher(session, keys.measured_cf(name)) for name in streams}
            tip_pub = Publisher(session, keys.tip)
            for i in range(n):  # as the rig sends them: each drill record before the tip made from it
                pubs["drill"].put(streams["drill"].msgs[i])
                pubs["phantom"].put(streams["phantom"].msgs[i])
                pubs["wrist"].put(streams["wrist"].msgs[2 * i])
                pubs["wrist"].put(streams["wrist"].msgs[2 * i + 1])
                tip_pub.put(tips[i])
            counts = {"drill": n, "wrist": 2 * n, "phantom": n, "tip": n}
            wait_until(lambda: all(inlets[k].pull() >= c for k, c in counts.items()), timeout=15,
                       what="every sample through LSL")
            offset = local_offset()
            assert abs(inlets["drill"].inlet.time_correction(timeout=5.0)) < 0.001  # one host: one clock
            h = wait_until(lambda: health.last if health.counter("tip_samples") >= n else None, timeout=5,
                           what="health with every tip")
        finally:
            svc.stop()
    assert svc.error is None
    c = h.counters
    assert (c["drill_samples"], c["wrist_samples"], c["phantom_samples"], c["tip_samples"]) == (n, 2 * n, n, n)
    assert c["malformed"] == c["errors"] == c["overflow"] == c["tip_unjoined"] == 0 and c["consumers"] == 4, sorted(c.items())
    assert h.state == "ok", h
    for name, st in streams.items():
        got = inlets[name]
        assert len(got.values) == len(st.values), name  # nothing more, nothing less
        assert got.values == st.values, name  # double64: every bit as published
        lsl = np.array(got.stamps)
        acq = np.array(st.true_ns) * 1e-9 + offset
        rx = np.array(st.stamp_ns) * 1e-9 + offset
        late = len(st.values) * 5 // 8  # 2.5 s in: the counter has proven itself (it takes 2 s)
        # the acquisition time, not the receive stamp: those are late by 30-80 % of a period
        assert np.abs(lsl[late:] - acq[late:]).max() < TOLERANCE_S, name
        assert np.abs(lsl[late:] - rx[late:]).max() > 0.3 / st.rate_hz, name
        # before that, each sample has one of the two (the receive stamp until the counter is trusted)
        assert (np.minimum(np.abs(lsl - acq), np.abs(lsl - rx)) < TOLERANCE_S).all(), name
        # the session's rate, in the stamps too
        assert np.median(np.diff(lsl[late:])) == pytest.approx(1 / st.rate_hz, rel=1e-6), name
        assert (len(lsl) - 1) / (lsl[-1] - lsl[0]) == pytest.approx(st.rate_hz, rel=0.01), name
        assert np.all(np.diff(lsl) > 0), name
    tip = inlets["tip"]
    assert tip.values == [[*t.force, t.magnitude] for t in tips]
    # a tip has its drill record's acquisition time (mapped a few ms later: the offset may have moved by ns)
    assert tip.stamps == pytest.approx(inlets["drill"].stamps, abs=1e-6)


def test_malformed_payloads_are_counted_and_dropped_and_the_service_goes_on(make_session, router):
    cfg = make_session("compensator: {}\nlsl: {name_prefix: 'rig-'}\n", name=f"lslbad{os.getpid()}",
                       sensors=("drill",))
    router(cfg)
    keys = Keys(cfg.session)
    rng = np.random.default_rng(7)
    good = make_stream(100, 6, time.time_ns(), rng)
    tips = [tip_for(w, rng) for w in good.msgs]
    fields = good.msgs[0].to_dict()
    bad_drill = [
        b"\x00 not msgpack at all",
        msgpack.packb({"stamp": 1}),  # fields missing
        msgpack.packb({**fields, "force": [float("nan"), 0.0, 0.0]}),  # NaN
        msgpack.packb({**fields, "ft_seq": 2 ** 64 - 1}),  # beyond int64
        pack_batch([good.msgs[0].encode(), b"\xc1"]),  # a batch with one bad record: all of it dropped
    ]
    t = tips[0]
    bad_tip = [TipForce(stamp=t.stamp, seq=t.seq, force=t.force, magnitude=t.magnitude + 1.0, wrench=t.wrench,
                        tool_weight=t.tool_weight, hand_force=t.hand_force, calibration="", flags=[],
                        latency_ns=0).encode(),  # magnitude is not |force|
               b"\xff\xff"]
    with open_session(cfg) as session:
        health = HealthWatch(session, keys)
        svc = ServiceThread(run, cfg, "lsl-outlet").start()
        try:
            inlets = open_inlets(resolve(cfg.session, {"drill", "tip"}))
            assert inlets["drill"].inlet.info().name() == "rig-drill"
            drill, tip = Publisher(session, keys.measured_cf("drill")), Publisher(session, keys.tip)
            for p in bad_drill:
                drill.put(p)
            for p in bad_tip:
                tip.put(p)
            for w, tp in zip(good.msgs, tips, strict=True):
                drill.put(w)
                tip.put(tp)
            wait_until(lambda: inlets["drill"].pull() >= 6 and inlets["tip"].pull() >= 6, timeout=10,
                       what="the good samples after the bad ones")
            h = wait_until(lambda: health.last if health.counter("malformed") >= 7 and
                           health.counter("tip_samples") >= 6 else None, timeout=5, what="malformed counted")
            assert svc.thread.is_alive()
        finally:
            svc.stop()
    assert h.counters["malformed"] == 7 and h.counters["errors"] == 0, h.counters
    assert h.state == "degraded" and h.last_error, h
    assert inlets["drill"].values == good.values  # only the good ones, each once
    assert inlets["tip"].values == [[*x.force, x.magnitude] for x in tips]


def test_fsd_run_lsl_outlet_serves_until_sigterm(make_session, router, lsl_on_loopback):
    """`fsd run lsl-outlet` as `fsd up` runs it: a process whose stream an inlet here resolves; SIGTERM
    stops it cleanly (exit 0) and the stream goes away."""
    cfg = make_session("lsl: {sources: [phantom], source_id: lab-rig-3}\n", name=f"lslcli{os.getpid()}",
                       sensors=("drill", "phantom"))
    router(cfg)
    proc = subprocess.Popen([sys.executable, "-m", "services.main", "run", "lsl-outlet", "--config", cfg.path],
                            cwd=REPO, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            env={**os.environ, "PYTHONUNBUFFERED": "1", "LSLAPICFG": str(lsl_on_loopback)})
    try:
        def found() -> list[Any]:
            return pylsl.resolve_byprop("source_id", "lab-rig-3/phantom", minimum=1, timeout=1.0)

        infos = wait_until(found, timeout=20, interval=0.05, what="the subprocess's stream")
        assert [i.name() for i in infos] == ["fsd-phantom"] and infos[0].nominal_srate() == 100.0
        assert not pylsl.resolve_byprop("source_id", "lab-rig-3/drill", minimum=1, timeout=0.5)
    finally:
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=10)
    assert proc.returncode == 0, out.decode()
    assert "lsl-outlet: fsd-phantom (100 Hz, source_id lab-rig-3/phantom)" in out.decode()


def test_without_pylsl_fsd_run_exits_2_saying_what_to_install(make_session, capsys, monkeypatch):
    cfg = make_session("lsl: {}\n", sensors=("drill",))
    monkeypatch.setitem(sys.modules, "pylsl", None)  # import fails, as without the extra
    assert cli_main(["run", "lsl-outlet", "-c", cfg.path], REGISTRY) == 2
    err = capsys.readouterr().err
    assert "pylsl is not installed" in err and "pip install 'fsd[lsl]'" in err


# --- the section and the clock map ------------------------------------------------------------------


def parse(extra: str, sensors: str = "") -> SessionConfig:
    return parse_config(f"session: s1\nzenoh: {{router: tcp/127.0.0.1:7447}}\n{sensors}{extra}\n", "s.yaml",
                        REGISTRY.sections)


SENSORS = """sensors:
  drill: {address: 127.0.0.1:49152, rate_hz: 500}
  wrist: {address: 127.0.0.1:49153, rate_hz: 200}
"""


def test_defaults_every_sensor_and_the_tip_at_the_sessions_rates():
    s = settings(parse("compensator: {}\nlsl: {}", SENSORS))
    assert [(x.name, x.rate_hz) for x in s.sources] == [("drill", 500.0), ("wrist", 200.0), ("tip", 500.0)]
    assert [s.stream_name(x) for x in s.sources] == ["fsd-drill", "fsd-wrist", "fsd-tip"]
    assert [s.stream_source_id(x) for x in s.sources] == ["fsd/s1/drill", "fsd/s1/wrist", "fsd/s1/tip"]
    no_comp = settings(parse("lsl: {}", SENSORS))  # no compensator: no tip stream unless asked for
    assert [x.name for x in no_comp.sources] == ["drill", "wrist"]
    # the tip's rate is its drill sensor's (compensator.drill_sensor)
    other = settings(parse("compensator: {drill_sensor: wrist}\nlsl: {sources: [tip]}", SENSORS))
    assert [(x.name, x.rate_hz) for x in other.sources] == [("tip", 200.0)] and other.drill_sensor == "wrist"


@pytest.mark.parametrize(("yaml", "key"), [
    ("lsl: {sources: drill}", "lsl.sources"),
    ("lsl: {sources: []}", "lsl.sources"),
    ("lsl: {sources: [drill, drill]}", "lsl.sources"),
    ("lsl: {sources: [1]}", "lsl.sources"),
    ("lsl: {sources: ['a b']}", "lsl.sources"),
    ("lsl: {queue_max: 5}", "lsl.queue_max"),
    ("lsl: {name_prefix: ' x'}", "lsl.name_prefix"),
    ("lsl: {rate: 100}", "lsl.rate"),
])
def test_a_bad_section_names_its_key(yaml, key):
    with pytest.raises(ConfigError) as e:
        parse(yaml, SENSORS)
    assert e.value.key == key and "s.yaml" in str(e.value)


def test_a_source_the_session_does_not_have_is_a_config_error():
    with pytest.raises(ConfigError) as e:
        settings(parse("lsl: {sources: [drill, phantom]}", SENSORS))
    assert e.value.key == "lsl.sources" and "'phantom'" in str(e.value) and "known: drill, wrist, tip" in str(e.value)


def test_fsd_up_starts_it_only_with_its_section():
    from services.launcher import plan

    base = "session: t\nzenoh: {router: tcp/127.0.0.1:7447}\ncompensator: {}\n"
    assert "lsl-outlet" not in [p.service for p in plan(parse_config(base, "a.yaml", REGISTRY.sections))]
    order = [p.service for p in plan(parse_config(base + "lsl: {}\n", "b.yaml", REGISTRY.sections))]
    assert order.count("lsl-outlet") == 1 and order.index("lsl-outlet") > order.index("compensator")
    assert "lsl" in REGISTRY.sections


class FakeClock:
    """A local_clock() like LSL's (seconds from an arbitrary origin, here 5000 s before the test)
    that runs with the wall clock, shifted by what the test chooses."""

    def __init__(self) -> None:
        self.base_ns = time.time_ns()
        self.shift_s = 0.0

    def __call__(self) -> float:
        return (time.time_ns() - self.base_ns) * 1e-9 + 5000.0 + self.shift_s

    def expected(self, ns: int) -> float:
        return (ns - self.base_ns) * 1e-9 + 5000.0 + self.shift_s


def test_the_clock_map_follows_a_step_at_once_and_smooths_small_changes():
    fake = FakeClock()
    clock = LslClock(fake)
    now = time.time_ns()
    assert clock.lsl_time(now) == pytest.approx(fake.expected(now), abs=2e-5)
    fake.shift_s += 0.0004  # read noise or drift: followed a quarter per refresh
    clock.refresh(force=True)
    assert clock.lsl_time(now) == pytest.approx(fake.expected(now) - 0.0003, abs=2e-5)
    assert clock.steps == 0
    clock.refresh()  # not due yet (every refresh_s): nothing moves
    assert clock.lsl_time(now) == pytest.approx(fake.expected(now) - 0.0003, abs=2e-5)
    fake.shift_s -= 2.0  # the wall clock stepped forward 2 s (NTP, an admin): followed at once
    clock.refresh(force=True)
    assert clock.steps == 1 and clock.lsl_time(now) == pytest.approx(fake.expected(now), abs=2e-5)
    # relative to its start, nanoseconds stay resolved (a plain 1.8e9 s float would lose them)
    assert clock.lsl_time(now + 1_000) - clock.lsl_time(now) == pytest.approx(1e-6, abs=1e-9)
