"""The compensator service on real Zenoh: a test session publishes drill, wrist and robot streams,
a router and the compensator run in-process, a subscriber checks tip force, alarm, status, events.

The expected tip force of every output sample is computed with the artifact the sample names,
so a sample from a half-loaded artifact (offset of one, tool model of the other) matches neither.
"""

from __future__ import annotations

import gc
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fsd_common.calibration.artifact import save_artifact
from fsd_common.compensation.pipeline import TipResult, compensate
from fsd_common.compensation.tracks import PoseTrack, WristTrack
from fsd_common.control import call
from fsd_common.errors import CalibrationError, ControlError
from fsd_common.messages import (
    Health,
    JointState,
    TipAlarm,
    TipForce,
    TrialEvent,
    WrenchSample,
    batch_len,
    pack_batch,
    packer,
)
from fsd_common.service import ServiceRuntime
from fsd_common.zsession import open_session
from services import compensator
from services.compensator.config import Settings
from services.compensator.messages import CompensatorStatus
from services.compensator.oracle import LinearHand, RigidTool, physics_artifact
from tests.helpers import ServiceThread, wait_until

POSE = (0.1, -0.15)
NAMES = ("x", "y", "z", "roll", "tilt")


def make_art(mass: float, d: float, bias_z: float = 0.0, hand: bool = False):
    wrist = RigidTool.of(0.5, (0.0, 0.0, 0.03)) if hand else None
    return physics_artifact(RigidTool.of(mass, (0.001, 0.0, 0.04), (0.0, 0.0, bias_z, 0.0, 0.0, 0.0)),
                            tip_offset_m=d, wrist=wrist,
                            hand=LinearHand(W=np.eye(6) * 0.02) if hand else None, note=f"m={mass} d={d}")


def reading(art, f: tuple[float, float, float], pose=POSE, drift=(0.0,) * 6) -> tuple[float, ...]:
    """The raw drill reading for tip force f under artifact art's model (no hand)."""
    tw, _ = art.tool_weight("drill", *pose)
    d = art.tip_offset_m
    tip = np.concatenate([f, np.cross((0.0, 0.0, d), f)])
    return tuple((tw + tip + np.asarray(drift)).tolist())


class Feeder:
    """Drill (and wrist) at `rate_hz`, robot at `robot_hz`, from a thread, paced by elapsed time."""

    def __init__(self, rt: ServiceRuntime, rate_hz: float = 1000.0, robot_hz: float = 200.0) -> None:
        k = rt.keys
        self.drill_pub = rt.publisher(k.measured_cf("drill"))
        self.wrist_pub = rt.publisher(k.measured_cf("wrist"))
        self.robot_pub = rt.publisher(k.measured_js)
        self.rate_hz, self.robot_hz = rate_hz, robot_hz
        self.drill: tuple[float, ...] = (0.0,) * 6
        self.wrist: tuple[float, ...] | None = (0.0,) * 6
        self.pose = POSE
        self.velocity = 0.0
        self.robot_on = threading.Event()
        self.robot_on.set()
        self.drill_on = threading.Event()
        self.drill_on.set()
        self.seq = 0
        self.sensor_clock_behind_ns = 0  # the Net F/T bridges' host clock behind this one's by this much
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def start(self) -> Feeder:
        self._t.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._t.join(2.0)

    def _run(self) -> None:
        t0 = time.monotonic()
        sent_d = sent_r = 0
        rseq = 0
        while not self._stop.is_set():
            el = time.monotonic() - t0
            while sent_r < int(el * self.robot_hz):
                sent_r += 1
                if self.robot_on.is_set():
                    rseq += 1
                    v = self.velocity
                    self.robot_pub.put(JointState(stamp=time.time_ns(), seq=rseq, name=NAMES,
                                                  position=(0.0, 0.0, 0.0, *self.pose),
                                                  velocity=(0.0, 0.0, 0.0, v, 0.0), enabled=True))
            while sent_d < int(el * self.rate_hz):
                sent_d += 1
                if not self.drill_on.is_set():
                    continue
                now = time.time_ns() - self.sensor_clock_behind_ns
                if self.wrist is not None:
                    w = self.wrist
                    self.wrist_pub.put(WrenchSample(stamp=now, seq=sent_d, rdt_seq=sent_d, ft_seq=sent_d, status=0,
                                                    force=w[:3], torque=w[3:], frame="wrist"))
                self.seq += 1
                d = self.drill
                self.drill_pub.put(WrenchSample(stamp=now, seq=self.seq, rdt_seq=self.seq, ft_seq=self.seq, status=0,
                                                force=d[:3], torque=d[3:], frame="drill"))
            self._stop.wait(0.0005)


@dataclass
class Rig:
    cfg: Any
    path: Path
    feeder: Feeder
    session: Any
    raw: dict[str, list[bytes]] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def tips(self) -> list[TipForce]:
        with self.lock:
            data = list(self.raw["tip"])
        return [t for b in data for t in TipForce.decode_many(b)]

    def alarms(self) -> list[TipAlarm]:
        with self.lock:
            data = list(self.raw["alarm"])
        return [TipAlarm.decode(b) for b in data]

    def events(self) -> list[TrialEvent]:
        with self.lock:
            data = list(self.raw["event"])
        return [TrialEvent.decode(b) for b in data]

    def count(self, what: str = "tip") -> int:
        with self.lock:
            return len(self.raw[what])

    def control(self, command: str, args: dict | None = None, data: bytes = b"") -> dict:
        return call(self.session, self.cfg and _keys(self.cfg), "compensator", command, args, data=data,
                    timeout_s=8.0)

    def status(self) -> CompensatorStatus:
        return CompensatorStatus.from_dict(self.control("status"))

    def wait_tips(self, n: int, timeout: float = 5.0) -> None:
        target = self.count() + n
        wait_until(lambda: self.count() >= target, timeout=timeout, what=f"{n} more tip samples")

    def resume(self, drill: tuple[float, ...]) -> TipForce:
        """Restart the drill stream with `drill` and return the first tip computed from it."""
        self.feeder.drill = drill
        resume = self.feeder.seq
        self.feeder.drill_on.set()
        wait_until(lambda: self.tips()[-1].seq > resume, what="tips after the pause")
        return next(t for t in self.tips() if t.seq > resume)

    def drain(self) -> None:
        """Stop the drill stream and wait until every drill sample sent has come back as a tip."""
        self.feeder.drill_on.clear()
        wait_until(lambda: self.tips() and self.tips()[-1].seq >= self.feeder.seq, timeout=5.0,
                   what="the compensator to catch up")


def _keys(cfg):
    from fsd_common.keys import Keys

    return Keys(cfg.session)


@pytest.fixture
def rig(make_session, router, tmp_path) -> Iterator[Callable[..., Rig]]:
    started: list[Any] = []

    def start(extra: str = "", *, artifact=None, rate_hz: float = 1000.0) -> Rig:
        path = tmp_path / "cal" / "current.fsdcal"
        if artifact is not None:
            save_artifact(artifact, path)
        # `extra` (indented compensator keys) overrides these defaults: a key given twice is refused
        defaults = {"artifact": str(path), "watch_period_s": "0.05", "alarm_rate_hz": "100",
                    "alarm_stale_s": "0.1", "rezero_samples": "50"}
        given = {line.split(":", 1)[0].strip() for line in extra.splitlines() if line.startswith("  ")}
        base = "".join(f"  {k}: {v}\n" for k, v in defaults.items() if k not in given)
        cfg = make_session(f"compensator:\n{base}{extra}")
        router(cfg)
        svc = ServiceThread(compensator.run, cfg, "compensator").start()
        rt = ServiceRuntime(cfg, "test-feeder", "feeder").__enter__()
        started.append(lambda: rt.__exit__(None, None, None))
        feeder = Feeder(rt, rate_hz=rate_hz).start()
        started.append(svc.stop)
        started.append(feeder.stop)
        s = open_session(cfg)
        started.append(s.close)
        r = Rig(cfg, path, feeder, s, raw={"tip": [], "alarm": [], "event": []})
        k = _keys(cfg)
        for name, key in (("tip", k.tip), ("alarm", k.tip_alarm), ("event", k.trial_event)):
            def on(sample, name=name):
                b = sample.payload.to_bytes()
                with r.lock:
                    r.raw[name].append(b)
            s.declare_subscriber(key, on)
        wait_until(lambda: r.count() > 20, timeout=10.0, what="tip samples from the compensator")
        return r

    yield start
    for close in reversed(started):
        close()


def test_tip_force_end_to_end_names_the_artifact(rig):
    art = make_art(0.3, 0.12, hand=True)
    r = rig(artifact=art)
    f = (0.1, -0.2, 0.4)
    hand = np.array([2.0, -1.0, 3.0, 0.1, 0.0, -0.05])
    wrist_base, _ = art.tool_weight("wrist", *POSE)
    r.feeder.wrist = tuple((wrist_base + hand).tolist())
    r.feeder.drill = tuple((np.asarray(reading(art, f)) + 0.02 * hand).tolist())
    r.wait_tips(50)
    t = r.tips()[-1]
    assert t.calibration == art.id
    assert t.force == pytest.approx(f, abs=1e-6)
    assert t.hand_force == pytest.approx(tuple(0.02 * hand), abs=1e-9)
    assert t.flags == ()
    assert 0 < t.latency_ns < 1_000_000_000
    st = r.status()
    assert st.calibration == art.id and st.state == "ok" and st.source.startswith("file:")
    # the collector's pauses are in the status (fsd_common.gcwatch): a full one stalls every tip. The
    # compensator runs in this process here, so a collection made here is one it counts
    before = st.counters["gc_full_collections"]
    gc.collect()
    after = r.status().counters
    assert after["gc_full_collections"] > before and after["gc_collections"] > before
    assert after["gc_pause_total_us"] >= after["gc_pause_max_us"] >= 0


def test_status_reports_the_compensators_own_latency_percentiles(rig):
    """compensator/status.latency: percentiles of the recent tips' latencies. Its stamp_* figures are
    those of the tips' own latency_ns as a subscriber receives them; compute_* (taken from the ring ->
    published) is at most that. With pose_wait_s and a robot gone silent, every sample waits its
    pose_wait_s out: the compute latency says so."""
    r = rig(artifact=make_art(0.3, 0.12))
    r.wait_tips(300)
    lat = r.status().latency
    assert set(lat) == {f"{k}_{p}" for k in ("stamp", "compute") for p in ("p50", "p99", "max")}
    got = sorted(t.latency_ns / 1e6 for t in r.tips()[-1000:])
    assert lat["stamp_p50"] == pytest.approx(got[len(got) // 2], abs=0.5)
    assert 0 <= lat["compute_p50"] <= lat["compute_p99"] <= lat["compute_max"]
    assert lat["compute_p50"] <= lat["stamp_p50"] and lat["stamp_p50"] <= lat["stamp_p99"] <= lat["stamp_max"]
    assert lat["stamp_p50"] < 50.0
    # and its health (fsd_common.load, docs/overload.md): the same drill stamp -> tip lags
    health: list[Health] = []
    sub = r.session.declare_subscriber(_keys(r.cfg).health("compensator", "compensator"),
                                       lambda smp: health.append(Health.decode(smp.payload.to_bytes())))
    wait_until(lambda: any(h.counters.get("lag_n", 0) > 100 for h in health), timeout=5.0, what="health with lags")
    sub.undeclare()
    c = next(h.counters for h in health if h.counters.get("lag_n", 0) > 100)
    assert 0 < c["lag_p50_us"] <= c["lag_p99_us"] <= c["lag_max_us"] < 1_000_000

    r2 = rig("  pose_wait_s: 0.05\n  alarm_stale_s: 0.2\n", artifact=make_art(0.3, 0.12))
    r2.feeder.robot_on.clear()  # no state comes: each drill sample waits pose_wait_s for one in vain
    wait_until(lambda: r2.status().latency.get("compute_p50", 0.0) >= 45.0, timeout=20.0,
               what="the waited samples' compute latency")
    assert r2.status().counters["pose_wait_expired"] > 0


def test_stale_and_moving_flags_and_alarm_stale(rig):
    art = make_art(0.3, 0.12)
    r = rig(artifact=art)
    r.feeder.drill = reading(art, (0.0, 0.0, 0.2))
    r.feeder.velocity = 0.2
    wait_until(lambda: "moving" in r.tips()[-1].flags, what="moving flag")
    r.feeder.velocity = 0.0
    wait_until(lambda: r.tips()[-1].flags == (), what="flags cleared")
    r.feeder.robot_on.clear()
    wait_until(lambda: "stale" in r.tips()[-1].flags, what="stale flag")
    wait_until(lambda: r.alarms()[-1].state == "stale", what="alarm stale while the robot is silent")
    r.feeder.robot_on.set()
    wait_until(lambda: r.tips()[-1].flags == () and r.alarms()[-1].state == "ok", what="recovery")


def test_pose_wait_compensates_each_sample_with_the_states_around_it(rig):
    """pose_wait_s: a drill sample waits for the robot states after it and is compensated with the
    pose interpolated between them. The robot here turns at 0.5 rad/s but reports no velocity, so a
    causal lookup (extrapolating the newest state) would be off by up to 2.5 ms of turning. When the
    states stop, the samples still held come out once their wait is over (counted)."""
    art = make_art(0.3, 0.12)
    r = rig("  pose_wait_s: 0.1\n  stale_after_s: 0.2\n", artifact=art)
    fd = r.feeder
    # The feeder's drill stops first and its robot states go on until its last samples are covered
    # (none of them expires), then its states stop and this test's take over at once: a pause in the
    # states would lengthen the robot period the track measures (the mean interval) and with it how
    # long each sample waits for its acceleration estimate.
    fd.drill_on.clear()
    time.sleep(0.15)
    expired_before = r.status().counters["pose_wait_expired"]
    fd.robot_on.clear()
    t0 = time.time_ns()

    def tilt(t: int) -> float:
        return POSE[1] + 0.5 * (t - t0) / 1e9

    sent: dict[int, int] = {}
    drill = reading(art, (0.0, 0.0, 0.2))
    for k in range(60):  # states at 200 Hz, a drill sample half-way between each two
        now = time.time_ns()
        fd.robot_pub.put(JointState(stamp=now, seq=10**6 + k, name=NAMES, position=(0.0, 0.0, 0.0, POSE[0], tilt(now)),
                                    velocity=(0.0,) * 5, enabled=True))
        time.sleep(0.0025)
        now = time.time_ns()
        seq = 10**7 + k
        sent[seq] = now
        fd.drill_pub.put(WrenchSample(stamp=now, seq=seq, rdt_seq=seq, ft_seq=seq, status=0, force=drill[:3],
                                      torque=drill[3:], frame="drill"))
        time.sleep(0.0025)
    wait_until(lambda: sum(1 for t in r.tips() if t.seq >= 10**7) == 60, timeout=3, what="every sample's tip")
    tips = {t.seq: t for t in r.tips() if t.seq >= 10**7}
    for seq in sorted(sent)[:-3]:  # the last ones have no states after them: they waited in vain
        tw, _ = art.tool_weight("drill", POSE[0], tilt(sent[seq]))
        assert tips[seq].tool_weight == pytest.approx(tuple(tw), abs=1e-9), seq
    assert 1 <= r.status().counters["pose_wait_expired"] - expired_before <= 3


def test_a_stalled_bridges_burst_is_paired_on_the_box_counter_not_on_its_receive_stamps(rig):
    """Seen in the demo on a loaded 2-core host (issue 15): the drill bridge stalled for 30-40 ms,
    then delivered the backlog in a burst, every record stamped with the burst's receive time. Paired
    on those stamps, a moving tool read the pose 30 ms ahead: 40-120 mN of false tip force during an
    approach. Here the box's counter (ft_seq, 7000 Hz) says when each record was sampled; the robot
    states come on time. Every 0.5 s the drill stream stalls for 40 ms and bursts; once the counter
    has proved itself (4 s), each tip's removed tool weight is the one at its sampling time's pose."""
    art = make_art(0.3, 0.12)
    r = rig("  pose_wait_s: 0.1\n  stale_after_s: 0.2\n", artifact=art)
    fd = r.feeder
    fd.drill_on.clear()
    time.sleep(0.15)
    fd.robot_on.clear()
    base = time.time_ns()

    def tilt(t: int) -> tuple[float, float]:  # position and velocity: a 0.5 Hz swing of ±0.2 rad
        w = 2 * math.pi * 0.5
        x = (t - base) / 1e9
        return POSE[1] + 0.2 * math.sin(w * x), 0.2 * w * math.cos(w * x)

    drill = reading(art, (0.0, 0.0, 0.0))
    sampled: dict[int, int] = {}  # seq -> when the box sampled it
    late: dict[int, int] = {}  # seq -> how late its receive stamp was
    backlog: list[tuple[int, int]] = []
    period = 5_000_000
    for k in range(1300):  # 6.5 s at 200 Hz: robot state and drill sample each period
        due = base + k * period
        while time.time_ns() < due:
            time.sleep(0.0002)
        pos, vel = tilt(due)
        fd.robot_pub.put(JointState(stamp=due, seq=10**6 + k, name=NAMES, position=(0.0, 0.0, 0.0, POSE[0], pos),
                                    velocity=(0.0, 0.0, 0.0, 0.0, vel), enabled=True))
        seq = 10**7 + k
        sampled[seq] = due
        backlog.append((seq, (due - base) * 7000 // 10**9))
        if k % 100 < 92 or k % 100 == 99:  # stalled for 8 periods of every 100, then the burst
            for q, ft in backlog:
                now = time.time_ns()
                late[q] = now - sampled[q]
                fd.drill_pub.put(WrenchSample(stamp=now, seq=q, rdt_seq=q, ft_seq=ft, status=0, force=drill[:3],
                                              torque=drill[3:], frame="drill"))
            backlog.clear()
    wait_until(lambda: r.tips()[-1].seq >= 10**7 + 1290, timeout=3, what="the tips of the last samples")
    tips = {t.seq: t for t in r.tips() if t.seq >= 10**7}
    checked = bursts = 0
    for seq, t_ns in sampled.items():
        if t_ns - base < 4.5e9 or seq not in tips or seq > 10**7 + 1290:
            continue
        tw, _ = art.tool_weight("drill", POSE[0], tilt(t_ns)[0])
        assert tips[seq].tool_weight == pytest.approx(tuple(tw), abs=2e-3), (seq, late[seq] / 1e6)
        checked += 1
        bursts += late[seq] > 20e6
    assert checked > 300 and bursts >= 6  # the stalls happened, and their samples were checked
    # paired on receive stamps while each counter proved itself: the feeder's (a record count, never
    # proven) and this test's, which started again from 0 (a restarted box)
    c = r.status().counters
    assert c["receive_stamped"] > 0 and c["counter_restarts"] >= 1


def test_a_robot_state_stamped_a_day_ahead_is_dropped_and_stales_nothing(rig):
    """Seen on c0a5c7e: one robot state stamped +1 day made every later tip sample `stale` and kept
    tip/alarm stale until a restart."""
    art = make_art(0.3, 0.12)
    r = rig(artifact=art)
    r.feeder.drill = reading(art, (0.0, 0.0, 0.2))
    wait_until(lambda: r.tips()[-1].flags == () and r.alarms()[-1].state == "ok", what="a clean stream")
    day = 86_400 * 10**9
    r.feeder.robot_pub.put(JointState(stamp=time.time_ns() + day, seq=10**6, name=NAMES,
                                      position=(0.0, 0.0, 0.0, *POSE), velocity=(0.0,) * 5, enabled=True))
    wait_until(lambda: r.status().counters["implausible_stamp"] >= 1, what="the future state counted")
    n = r.count()
    r.wait_tips(100)
    assert all(t.flags == () for t in r.tips()[n:]), "no tip sample went stale"
    assert r.alarms()[-1].state == "ok"


def test_hot_reload_under_1khz_drops_nothing_and_never_mixes_artifacts(rig):
    a, b, c = make_art(0.3, 0.12), make_art(0.35, 0.10, bias_z=0.05), make_art(0.25, 0.14, bias_z=-0.03)
    r = rig(artifact=a)
    drill = reading(a, (0.1, 0.05, 0.3))
    r.feeder.drill = drill
    s0 = r.feeder.seq  # every later drill sample carries `drill`
    expected = {x.id: compensate(drill, *POSE, (0.0,) * 6, x).force for x in (a, b, c)}
    r.wait_tips(200)
    save_artifact(b, r.path)  # atomic replace: the watcher picks it up
    wait_until(lambda: r.tips()[-1].calibration == b.id, what="file reload")
    r.wait_tips(200)
    with pytest.raises(ControlError, match="refused"):
        r.control("push", data=b"FSDCAL\n" + b"\0" * 60)  # a broken artifact: refused with a reason
    with pytest.raises(ControlError, match="tampered|truncated|malformed"):
        r.control("push", data=c.raw[:-1] + bytes([c.raw[-1] ^ 1]))
    r.wait_tips(100)
    assert r.tips()[-1].calibration == b.id  # the old one kept working
    slices0 = r.status().counters["reload_slices"]
    res = r.control("push", data=c.raw)
    assert res["calibration"] == c.id
    # prepared on the worker between samples (the control thread takes over only after a 20 ms gap)
    assert r.status().counters["reload_slices"] - slices0 >= 1
    r.wait_tips(200)
    r.drain()
    tips = r.tips()
    seqs = [t.seq for t in tips]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "a gap in seq"
    ids = [t.calibration for t in tips]
    order = [x for i, x in enumerate(ids) if i == 0 or ids[i - 1] != x]
    assert order == [a.id, b.id, c.id]
    for t in tips:
        if t.seq > s0:
            assert t.force == pytest.approx(expected[t.calibration], abs=1e-9), t.seq
    st = r.status()
    assert st.calibration == c.id and st.source == "push"
    assert Path(st.artifact_path).read_bytes() == c.raw  # what the recorder attaches to a trial
    assert st.watch_path == str(r.path)
    assert st.counters["refused"] == 2 and "content hash" in st.last_refusal
    events = [e for e in r.events() if e.event == "calibration"]
    assert [e.text.split()[1] for e in events] == [b.id, c.id]


def test_bad_file_is_refused_and_output_continues(rig):
    a = make_art(0.3, 0.12)
    r = rig(artifact=a)
    r.feeder.drill = reading(a, (0.0, 0.0, 0.1))
    tmp = r.path.with_suffix(".tmp")
    tmp.write_bytes(a.raw[: len(a.raw) // 2])
    tmp.replace(r.path)
    wait_until(lambda: r.status().last_refusal, what="the refusal")
    st = r.status()
    assert "truncated" in st.last_refusal and st.calibration == a.id
    assert Path(st.artifact_path).read_bytes() == a.raw  # not the refused bytes now in the watched file
    r.wait_tips(100)
    assert {t.calibration for t in r.tips()[-100:]} == {a.id}


def test_rezero_zeroes_the_compensated_wrench_and_is_recorded(rig):
    a = make_art(0.3, 0.12)
    r = rig(artifact=a)
    drift = (0.05, -0.04, 0.03, 0.002, -0.001, 0.0005)
    r.feeder.drill = reading(a, (0.0, 0.0, 0.0), drift=drift)
    r.wait_tips(20)
    assert r.tips()[-1].magnitude > 0.02
    res = r.control("rezero")
    assert res["samples"] == 50 and res["offset"] == pytest.approx(drift, abs=1e-9)
    r.wait_tips(20)
    assert r.tips()[-1].wrench == pytest.approx((0.0,) * 6, abs=1e-9)
    wait_until(lambda: any(e.event == "rezero" for e in r.events()), what="the rezero event")
    st = r.status()
    assert st.offset == pytest.approx(drift, abs=1e-9) and st.rezero_pose == pytest.approx(POSE)
    # a request with a bad argument is refused whole, before anything acts (seen on c0a5c7e: no
    # reply, yet the re-zero happened)
    rezeros = r.status().counters["rezeros"]
    for bad in ({"timeout_s": "abc"}, {"samples": 0}, {"timeout_s": 1e9}, {"sample": 5}):
        with pytest.raises(ControlError, match="timeout_s|samples|unknown"):
            r.control("rezero", bad)
    r.wait_tips(60)
    assert r.status().counters["rezeros"] == rezeros
    # with contact the re-zero is refused and the offset kept
    r.feeder.drill = reading(a, (0.0, 0.0, 1.5), drift=drift)
    with pytest.raises(ControlError, match="touching"):
        r.control("rezero")
    assert r.status().offset == pytest.approx(drift, abs=1e-9)


def test_alarm_is_periodic_with_hysteresis_and_goes_stale_when_the_drill_stops(rig):
    a = make_art(0.3, 0.12)
    # generous staleness limits: this test is about hysteresis, not about a loaded machine's scheduling
    r = rig("  warn_n: 1.0\n  limit_n: 2.0\n  hysteresis_n: 0.2\n  stale_after_s: 1.0\n  alarm_stale_s: 0.3\n", artifact=a)
    for fz, want in ((0.5, "ok"), (1.2, "warn"), (0.9, "warn"), (2.2, "limit"), (1.85, "limit"), (1.7, "warn"),
                     (0.7, "ok")):
        r.feeder.drill = reading(a, (0.0, 0.0, fz))
        wait_until(lambda fz=fz: abs(r.tips()[-1].magnitude - fz) < 1e-6, what=f"magnitude {fz}")
        wait_until(lambda fz=fz: r.alarms()[-1].magnitude == pytest.approx(fz, abs=1e-6), what="alarm update")
        assert r.alarms()[-1].state == want, fz
    n0, t0 = r.count("alarm"), time.monotonic()
    wait_until(lambda: time.monotonic() - t0 > 0.5, what="half a second")
    rate = (r.count("alarm") - n0) / (time.monotonic() - t0)
    assert rate >= 50, f"alarm at {rate:.0f} Hz"
    r.feeder.drill_on.clear()
    wait_until(lambda: r.alarms()[-1].state == "stale", timeout=2.0, what="alarm stale when drill stops")
    n1 = r.count("alarm")
    wait_until(lambda: r.count("alarm") > n1 + 5, what="still periodic while stale")


def test_malformed_input_is_counted_and_dropped(rig):
    a = make_art(0.3, 0.12)
    r = rig(artifact=a)
    k = _keys(r.cfg)
    no_roll_tilt = JointState(stamp=time.time_ns(), seq=1, name=("a",), position=(0.0,), velocity=(),
                              enabled=True).encode()
    inputs = ((k.measured_cf("drill"), b"\x93junk"), (k.measured_js, b"\x93junk"),
              (k.measured_cf("wrist"), b"\x93junk"), (k.measured_js, no_roll_tilt))
    for key, payload in inputs:  # one at a time, so each input's count is its own
        before = r.status().counters["malformed"]
        # put again if it does not show within a second: the wrist and robot inputs are rings that keep
        # the newest, so a worker stalled on a loaded machine may drop the oldest, which the test put
        for _ in range(5):
            r.session.put(key, payload)
            deadline = time.monotonic() + 1.0
            while r.status().counters["malformed"] == before and time.monotonic() < deadline:
                time.sleep(0.01)
            if r.status().counters["malformed"] > before:
                break
        else:
            raise AssertionError(f"{payload!r} on {key} never counted as malformed: {r.status().counters}")
    assert r.status().state == "degraded"  # the last problem shows in the status for a while
    r.wait_tips(50)  # and the service goes on


def test_wrist_and_robot_samples_that_never_arrive_are_counted(rig):
    """The wrist and robot inputs are rings that keep the newest: what a stalled worker lost there, or
    the transport lost, shows as gaps in the publisher's seq (`wrist_overflow`, `robot_overflow`),
    as the drill's do in `overflow`; a smaller seq is a restarted publisher, not a loss."""
    r = rig(artifact=make_art(0.3, 0.12))
    fd, k = r.feeder, _keys(r.cfg)
    fd.wrist = None
    fd.robot_on.clear()
    time.sleep(0.1)  # the feeder's last wrist and robot samples are in
    c0 = r.status().counters

    def wrist(seq: int) -> bytes:
        return WrenchSample(stamp=time.time_ns(), seq=seq, rdt_seq=seq, ft_seq=seq, status=0, force=(0.0,) * 3,
                            torque=(0.0,) * 3, frame="wrist").encode()

    def robot(seq: int) -> bytes:
        return JointState(stamp=time.time_ns(), seq=seq, name=NAMES, position=(0.0, 0.0, 0.0, *POSE),
                          velocity=(0.0,) * 5, enabled=True).encode()

    # restarted at 1 (not a loss), 6..9 of the wrist and 4 of the robot never sent
    wrist_seqs, robot_seqs = [*range(1, 6), *range(10, 13)], [1, 2, 3, 5, 6]
    for seq in wrist_seqs:
        r.session.put(k.measured_cf("wrist"), wrist(seq))
        time.sleep(0.002)
    for seq in robot_seqs:
        r.session.put(k.measured_js, robot(seq))
        time.sleep(0.002)
    wait_until(lambda: r.status().counters["wrist"] - c0["wrist"] >= len(wrist_seqs)
               and r.status().counters["robot"] - c0["robot"] >= len(robot_seqs), what="every sample in")
    c = r.status().counters
    assert c["wrist_overflow"] - c0["wrist_overflow"] == 4
    assert c["robot_overflow"] - c0["robot_overflow"] == 1
    assert c["overflow"] == c0["overflow"]  # the drill's own count is the drill's


def test_no_artifact_means_no_calibration_until_one_arrives(rig):
    r = rig()
    r.feeder.drill = (0.0, 0.0, 0.3, 0.0, 0.0, 0.0)
    r.wait_tips(10)
    t = r.tips()[-1]
    assert t.flags == ("no-calibration",) and t.calibration == ""
    assert r.alarms()[-1].state == "stale"
    assert r.status().state == "no-calibration"
    a = make_art(0.3, 0.12)
    save_artifact(a, r.path)
    wait_until(lambda: r.tips()[-1].calibration == a.id, what="first artifact")


def test_a_backlog_is_compensated_in_batches_with_the_per_sample_results(rig):
    """A burst of drill samples (a stall upstream) reaches the worker as a backlog: it is compensated
    with compensate_many, and every output equals what compensate gives for that sample."""
    a = make_art(0.3, 0.12, hand=True)
    r = rig(artifact=a)
    wrist_base, _ = a.tool_weight("wrist", *POSE)
    hand = np.array([1.0, -2.0, 0.5, 0.05, 0.0, 0.02])
    wrist = tuple((wrist_base + hand).tolist())
    r.feeder.wrist = wrist  # the feeder keeps wrist and robot fresh around the burst
    r.wait_tips(20)
    batched0 = r.status().counters["batched"]
    pub = r.feeder.drill_pub
    rng = np.random.default_rng(5)
    now = time.time_ns()
    sent = {}
    for i in range(600):
        f = tuple(rng.normal(0.0, 0.3, 3).tolist())
        d = tuple((np.asarray(reading(a, f)) + 0.02 * hand).tolist())
        seq = 10_000_000 + i
        sent[seq] = (d, f)
        pub.put(WrenchSample(stamp=now, seq=seq, rdt_seq=seq, ft_seq=seq, status=0, force=d[:3], torque=d[3:],
                             frame="drill"))
    wait_until(lambda: sum(1 for t in r.tips() if t.seq >= 10_000_000) >= 600, what="the burst")
    burst = [t for t in r.tips() if t.seq >= 10_000_000]
    assert sorted(t.seq for t in burst) == sorted(sent)
    st = r.status()
    assert st.counters["malformed"] == 0
    assert st.counters["batched"] > batched0  # the burst did go through compensate_many
    for t in burst:
        d, f = sent[t.seq]
        assert_tip_is(t, compensate(d, *POSE, wrist, a))
        assert t.calibration == a.id and t.force == pytest.approx(f, abs=1e-6)


def assert_tip_is(t: TipForce, one: TipResult) -> None:
    """Every field the pipeline gives, as compensate gives it for that one sample."""
    for name in ("force", "wrench", "tool_weight", "hand_force"):
        assert getattr(t, name) == pytest.approx(getattr(one, name), abs=1e-9), (t.seq, name)
    assert t.magnitude == pytest.approx(one.magnitude, abs=1e-9)
    assert (t.flags, t.calibration) == (one.flags, one.calibration), t.seq


def test_a_batch_payload_gives_one_batch_of_tips_with_the_per_sample_results(rig):
    """A drill bridge in RDT buffered mode sends 10 records as one payload: the compensator answers
    with one payload of their 10 tips, in order, each what compensate gives for its sample."""
    a = make_art(0.3, 0.12, hand=True)
    r = rig(artifact=a)
    wrist_base, _ = a.tool_weight("wrist", *POSE)
    hand = np.array([1.0, -2.0, 0.5, 0.05, 0.0, 0.02])
    wrist = tuple((wrist_base + hand).tolist())
    r.feeder.wrist = wrist
    r.wait_tips(20)  # the feeder's drill goes on (and with it the wrist): its tips may share our batches
    rng = np.random.default_rng(6)
    sent = {}
    for b in range(30):
        now = time.time_ns()
        batch = []
        for i in range(10):
            f = tuple(rng.normal(0.0, 0.3, 3).tolist())
            d = tuple((np.asarray(reading(a, f)) + 0.02 * hand).tolist())
            seq = 20_000_000 + 10 * b + i
            sent[seq] = (d, f)
            batch.append(WrenchSample(stamp=now, seq=seq, rdt_seq=seq, ft_seq=seq, status=0, force=d[:3],
                                      torque=d[3:], frame="drill").encode())
        r.feeder.drill_pub.put(pack_batch(batch))
        time.sleep(0.002)
    wait_until(lambda: sum(1 for t in r.tips() if t.seq >= 20_000_000) >= 300, what="the batches' tips")
    with r.lock:
        raw = list(r.raw["tip"])
    batches = [TipForce.decode_many(p) for p in raw if batch_len(p) > 1]
    ours = [[t.seq for t in tb if t.seq >= 20_000_000] for tb in batches]
    assert all(seqs == sorted(seqs) for seqs in ours), "in order"
    assert sorted(q for seqs in ours for q in seqs) == sorted(sent), "every sample's tip came in a batch"
    for t in (t for t in r.tips() if t.seq >= 20_000_000):
        d, f = sent[t.seq]
        assert_tip_is(t, compensate(d, *POSE, wrist, a))
        assert t.calibration == a.id and t.force == pytest.approx(f, abs=1e-6)


def test_tip_results_carry_the_tip_message_fields_in_order():
    """The compensator encodes TipResult's fields straight into TipForce's (messages.packer)."""
    names = [n for n, _ in TipForce._fields]
    assert list(TipResult._fields) == names[2:-1]
    res = compensate((0.5, -1.0, -2.5, 0.01, 0.02, 0.0), 0.1, -0.1, None, make_art(0.3, 0.12))
    msg = TipForce(1, 2, *res, 3)
    assert packer(TipForce)(1, 2, *res, 3) == msg.encode()


def test_drill_samples_missing_at_the_input_are_counted_as_overflow(rig):
    """The drill ring drops the oldest samples when the worker falls too far behind; what never
    reached the worker shows as a gap in the bridge's seq and is counted (here: gaps sent on purpose)."""
    a = make_art(0.3, 0.12)
    r = rig(artifact=a)
    r.drain()
    before = r.status().counters["overflow"]
    base = r.feeder.seq
    d = reading(a, (0.0, 0.0, 0.2))
    now = time.time_ns()
    sent = [base + i for i in range(1, 11)] + [base + i for i in range(21, 26)]  # 11..20 never sent
    for k, seq in enumerate(sent):
        r.feeder.drill_pub.put(WrenchSample(stamp=now + k, seq=seq, rdt_seq=seq, ft_seq=seq, status=0,
                                            force=d[:3], torque=d[3:], frame="drill"))
    wait_until(lambda: r.tips()[-1].seq == sent[-1], what="the samples after the gap")
    assert r.status().counters["overflow"] - before == 10


def test_a_push_lands_at_once_while_no_drill_sample_comes(rig):
    """The worker waits on the drill stream; a push with the stream silent is swapped in by the
    control thread under the worker's lock, not left waiting for the next sample."""
    a, b = make_art(0.3, 0.12), make_art(0.32, 0.12)
    r = rig(artifact=a)
    r.drain()
    slices0 = r.status().counters["reload_slices"]
    t0 = time.monotonic()
    result = r.control("push", data=b.raw)
    assert result["calibration"] == b.id
    assert time.monotonic() - t0 < 2.0
    st = r.status()
    assert st.calibration == b.id
    assert st.counters["reload_slices"] == slices0  # no worker to wait for: loaded by the control thread
    first = r.resume(reading(b, (0.0, 0.0, 0.3)))
    assert first.calibration == b.id and first.force == pytest.approx((0.0, 0.0, 0.3), abs=1e-9)


def test_robot_states_are_taken_in_while_the_drill_is_silent(rig):
    """No drill sample wakes the worker, so the ticker drains the robot ring: the pose history (and
    its counter) stay current and the first drill sample after a pause sees the robot's latest pose."""
    a = make_art(0.3, 0.12)
    r = rig(artifact=a)
    r.drain()
    n0 = r.status().counters["robot"]
    wait_until(lambda: r.status().counters["robot"] > n0 + 20, what="robot states counted with the drill silent")
    r.feeder.pose = (0.2, 0.1)
    time.sleep(0.1)
    first = r.resume(reading(a, (0.0, 0.0, 0.1), pose=(0.2, 0.1)))
    assert first.force == pytest.approx((0.0, 0.0, 0.1), abs=1e-9)


def test_a_push_under_a_slow_stream_is_finished_by_whoever_is_free(rig):
    """At 20 Hz the worker may run a slice of a reload after a sample and then sleeps 50 ms; the
    installing thread runs the slices once no tip came for 20 ms. Whoever runs them, never both at
    once (the generator would raise, refusing the push), and the push lands complete."""
    a, b = make_art(0.3, 0.12), make_art(0.32, 0.11)
    r = rig(artifact=a, rate_hz=20.0)
    r.feeder.drill = reading(a, (0.0, 0.0, 0.2))
    r.wait_tips(3)
    slices0 = r.status().counters["reload_slices"]
    result = r.control("push", data=b.raw)
    assert result["calibration"] == b.id
    assert r.status().counters["reload_slices"] - slices0 < 10  # mostly the control thread's
    r.feeder.drill = reading(b, (0.0, 0.0, 0.2))  # a reading b compensates to 0.2 N along z
    s0 = r.feeder.seq  # every later drill sample carries it
    last = wait_until(lambda: (t := r.tips()[-1]).seq > s0 and t, what="a sample of the new reading")
    assert last.calibration == b.id and last.force == pytest.approx((0.0, 0.0, 0.2), abs=1e-9)


def _bare_reloader(published: int = 0):
    """The compensator's reloader without a session (its slicing and loading logic alone)."""
    from pathlib import Path

    from fsd_common.compensation.pipeline import NANO43
    from services.compensator.reload import Reloader
    from services.compensator.state import Counters

    def never(*_args: object) -> None:
        raise AssertionError("not reached here")

    return Reloader(artifact_path=Path("/nonexistent/current.fsdcal"), drill_sensor="drill", limits=NANO43,
                    loader=None, stop=threading.Event(), counters=Counters(published=published),
                    current_id=lambda: "", hand_over=never, swap_now=never, announce=never, refused_status=never)


def test_two_threads_take_turns_on_one_job_and_errors_refuse_it():
    from services.compensator.reload import _Job

    inside, release = threading.Event(), threading.Event()

    def steps():
        inside.set()
        release.wait(5)  # a slow slice
        yield
        raise CalibrationError("bad in a late slice")

    rl = _bare_reloader()
    job = _Job(steps())
    first = threading.Thread(target=rl.run_slice, args=(job, True))
    first.start()
    assert inside.wait(5)
    second = threading.Thread(target=rl.run_slice, args=(job, False))
    second.start()
    second.join(0.2)
    assert second.is_alive()  # waits for the slice in progress instead of entering the generator
    release.set()
    first.join(5)
    second.join(5)
    assert job.done.is_set() and isinstance(job.error, CalibrationError) and "late slice" in str(job.error)
    assert rl.counters.reload_slices == 1  # the worker's slice; the other ran on the installing thread
    rl.run_slice(job, True)  # a finished job: nothing more happens
    assert rl.counters.reload_slices == 1


def test_a_load_that_never_finishes_times_out_and_clears_the_job():
    def forever():
        while True:
            yield

    rl = _bare_reloader()
    rl.steps_for = lambda data: forever()  # type: ignore[method-assign]
    # tips keep coming (the counter moves), so the slices are left to a worker that never runs one
    ticker = threading.Event()

    def publish():
        while not ticker.is_set():
            rl.counters.published += 1
            time.sleep(0.002)

    t = threading.Thread(target=publish, daemon=True)
    t.start()
    try:
        with pytest.raises(CalibrationError, match="longer than 0.2 s"):
            rl.load(b"x", timeout_s=0.2)
    finally:
        ticker.set()
        t.join()
    assert rl.job is None
    rl.stop.set()
    with pytest.raises(CalibrationError, match="stopping"):
        rl.load(b"x", timeout_s=5)


def test_a_hand_wrench_outside_the_domain_is_flagged_counted_and_never_a_limit(rig):
    """A hand wrench beyond the hand-force model's training domain: the tip samples say so, the
    status's in_domain share falls, and the alarm calls a large estimate stale, not limit (it may be
    the fallback's error) and not ok; back inside, a real force above the limit is a limit."""
    art = make_art(0.3, 0.12, hand=True)
    r = rig(artifact=art)
    wrist_base, _ = art.tool_weight("wrist", *POSE)
    r.wait_tips(50)
    assert r.status().in_domain == 1.0
    hand = np.array([80.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # LinearHand's domain ends at 50 N
    r.feeder.wrist = tuple((wrist_base + hand).tolist())
    r.feeder.drill = reading(art, (0.0, 0.0, 3.0))  # 3 N on the tip, above the 2 N limit
    wait_until(lambda: "hand-outside-domain" in r.tips()[-1].flags, what="the outside-domain flag")
    wait_until(lambda: r.alarms()[-1].state == "stale", what="alarm stale on an estimate it cannot vouch for")
    assert r.status().in_domain < 1.0
    assert r.status().counters["hand_outside_domain"] > 0
    r.feeder.wrist = tuple(wrist_base.tolist())
    wait_until(lambda: r.alarms()[-1].state == "limit", what="a real force above the limit is a limit")


def test_a_batch_moves_the_alarm_as_its_samples_one_by_one_would(make_session, router, monkeypatch):
    """Reporter.note_tips (the batch path's one update per batch) against note_tip per sample: the
    same alarm messages (state, magnitude, flags, when), state and domain counters, over random
    magnitudes around the warn and limit levels with random flags, cut into random batches. The
    cases the shortcut must get right are counted, so the inputs cannot miss them."""
    from services.compensator.report import Reporter
    from services.compensator.state import Active, Counters

    monkeypatch.setattr("services.compensator.report.DOMAIN_WINDOW", 16)  # a window the samples overflow
    cfg = make_session("compensator:\n  warn_n: 1.0\n  limit_n: 2.0\n  hysteresis_n: 0.2\n  alarm_rate_hz: 100\n")
    router(cfg)
    settings_ = Settings.from_config(cfg)

    def reporter(rt: ServiceRuntime) -> tuple[Reporter, list[tuple]]:
        rep = Reporter(rt, "compensator", settings_, Counters(), lambda: Active(None), None, None,  # type: ignore[arg-type]
                       PoseTrack(50_000_000, 0.05, 0.005), WristTrack(20_000_000))
        sent: list[tuple] = []
        # what would go on the wire, not the wire itself: both reporters share one session
        rep.publish_alarm = lambda now: (sent.append((now, rep.alarm.state, rep.alarm.magnitude, rep.alarm.flags)),  # type: ignore[method-assign]
                                         setattr(rep, "_last_alarm_ns", now))
        return rep, sent

    flag_sets = [("moving",), ("stale",), ("overload",), ("hand-outside-domain",), ("extrapolated", "hand-outside-domain")]
    near = [0.1, 0.79, 0.81, 0.99, 1.0, 1.01, 1.79, 1.81, 1.99, 2.0, 2.5]  # both sides of each level (less hysteresis)
    rng = np.random.default_rng(11)
    seen = {"limit held by the shortcut": 0, "limit left for ok by the shortcut": 0,
            "shortcut published a batch of several": 0, "warn held below warn, within the hysteresis": 0,
            "shortcut pushed an outside sample out of the window": 0}
    with ServiceRuntime(cfg, "compensator", "compensator") as rt:
        for _ in range(300):
            one, sent_one = reporter(rt)
            many, sent_many = reporter(rt)
            now = 1_000_000_000
            for _ in range(int(rng.integers(1, 15))):
                kind = rng.random()
                quiet = kind < 0.4  # batches the shortcut takes (ok, limit); one that must not take it
                loud = 0.4 <= kind < 0.55
                hover = 0.55 <= kind < 0.7  # though unflagged and below warn (warn stays warn within the
                k = int(rng.integers(1, 12))  # hysteresis); any other
                if quiet:
                    batch = [(float(rng.uniform(0.0, 0.79)), ()) for _ in range(k)]
                elif loud:
                    batch = [(float(rng.uniform(2.0, 3.0)), ()) for _ in range(k)]
                elif hover:
                    batch = [(float(rng.uniform(0.8, 0.99)), ()) for _ in range(k)]
                else:
                    batch = [(float(rng.choice(near)) if rng.random() < 0.5 else float(rng.uniform(0.0, 3.0)),
                              flag_sets[rng.integers(len(flag_sets))] if rng.random() < 0.4 else ()) for _ in range(k)]
                now += int(rng.choice([1, 5, 20])) * 1_000_000
                before = (len(sent_one), one.alarm.state, list(one._domain))
                for m, fl in batch:
                    one.note_tip(now, m, fl, "hand-outside-domain" in fl)
                many.note_tips(now, [m for m, _ in batch], [fl for _, fl in batch])
                assert (many.alarm.state, many.alarm.magnitude, many.alarm.flags) == \
                    (one.alarm.state, one.alarm.magnitude, one.alarm.flags)
                assert sent_many == sent_one
                assert many._outside_recent == one._outside_recent and list(many._domain) == list(one._domain)
                assert many.counters.hand_outside_domain == one.counters.hand_outside_domain
                seen["warn held below warn, within the hysteresis"] += hover and before[1] == "warn"
                seen["limit held by the shortcut"] += loud and before[1] == "limit" and len(sent_one) > before[0]
                seen["limit left for ok by the shortcut"] += quiet and before[1] == "limit"
                if quiet or loud:
                    seen["shortcut published a batch of several"] += k > 1 and len(sent_one) > before[0]
                    dropped = before[2][:max(0, len(before[2]) + k - 16)]
                    seen["shortcut pushed an outside sample out of the window"] += any(dropped)
    assert all(seen.values()), seen


def test_a_sample_stamped_ahead_holds_the_others_no_longer_than_pose_wait(rig):
    """pose_wait_s holds samples in order until the robot states around them arrive. One drill
    sample stamped 4 s ahead (inside max_stamp_skew_s) waited for states 4 s in the future and held
    every sample behind it as long; it waits pose_wait_s from its arrival at most."""
    art = make_art(0.3, 0.12)
    r = rig("  pose_wait_s: 0.1\n", artifact=art)
    fd = r.feeder
    fd.drill_on.clear()  # the test's own drill samples; the feeder's robot states go on at 200 Hz
    time.sleep(0.15)
    drill = reading(art, (0.0, 0.0, 0.2))

    def put(seq: int, stamp: int) -> None:
        fd.drill_pub.put(WrenchSample(stamp=stamp, seq=seq, rdt_seq=seq, ft_seq=seq, status=0, force=drill[:3],
                                      torque=drill[3:], frame="drill"))

    t0 = time.monotonic()
    put(10**7, time.time_ns() + 4 * 10**9)
    for k in range(1, 21):
        time.sleep(0.005)
        put(10**7 + k, time.time_ns())
    wait_until(lambda: sum(1 for t in r.tips() if t.seq > 10**7) == 20, timeout=2.0,
               what="the tips of the 20 samples behind the one stamped ahead")
    assert time.monotonic() - t0 < 1.5
