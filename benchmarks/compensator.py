"""Compensator benchmark: per-sample cost, latency and throughput at 1 kHz and 7 kHz, with hot reloads,
next to a bare relay over the same hops in the same run.

Per rate, one setup of separate processes on this machine:

    SimNetFTBox (in this process, UDP) -> netft-bridge -> router -+-> compensator -> router -> subscriber
                                                                  +-> relay       -> router -> subscriber
    aux process: wrist (200 Hz) and robot state (200 Hz) -> router -> compensator

The relay is the baseline: a zenoh subscriber whose ring channel is read by one thread that
republishes the same bytes with the same kind of publisher (the compensator's own intake and
output, with nothing in between). Latency is the subscriber's receive time minus
the drill bridge's UDP receive stamp, for both. During the run, calibration artifacts (Bernstein
degree-4 tool weight for both sensors + an MLP 6-32-32-6 hand-force model) are pushed every
`--reload-every` s through compensator/control, and once by atomic file replace; the latency of the
samples within 100 ms after each reload is reported separately. "tip minus relay, same drill
sample" pairs each tip with the relay's copy of the same drill sample: what the compensator adds,
with the noise both paths share (the bridge, the router, this process) cancelled.

    python benchmarks/compensator.py [--rates 1000 7000] [--seconds 5] [--reload-every 0.5] [--realtime 10]
                                     [--buffer K] [--sensors 1|3]

`--buffer K` runs the boxes and bridges in RDT buffered mode (K records a datagram, one batch payload
each: the compensator then compensates and publishes a batch at a time, and the relay relays the
batch); by default K is what docs/compensator.md tells a lab to set, per rate: 1 (real-time mode)
up to 1 kHz, 40 above. The wrist and phantom boxes stream at the drill's rate too, as in the lab
(`--sensors 1`: the drill box alone, the wrist from the aux process at 200 Hz).

`--realtime N` runs the compensator with `compensator.realtime_priority: N` (SCHED_FIFO) and the
relay with the same policy, so the baseline is scheduled as the process it is compared with.

`--oracle` instead runs the done-when comparison over trial FILES: `fsd sim record` style trials
(tool-weight-sweep x2, hand-force x6, egg-point, egg-path) from deploy/sessions/sim.yaml's rig,
`fsd calibrate tool-weight` and `hand-force` on them, then the egg trials re-scored through the
compensator's pipeline with the fitted artifact and with the oracle (the simulator's true
parameters), RMSE of the tip force against /sim/truth (minutes on 2 cores).

    python benchmarks/compensator.py --oracle [--quick]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import cpu_seconds, free_port, machine_busy, stop_processes, thread_cpu_seconds  # noqa: E402
from fsd_common.calibration.artifact import Artifact, save_artifact  # noqa: E402
from fsd_common.cli import set_from_signal  # noqa: E402
from fsd_common.config import load_config  # noqa: E402
from fsd_common.control import call  # noqa: E402
from fsd_common.errors import ControlError  # noqa: E402
from fsd_common.keys import Keys  # noqa: E402
from fsd_common.messages import TipForce, WrenchSample  # noqa: E402
from fsd_common.realtime import below_io, describe, set_fifo  # noqa: E402
from fsd_common.zsession import open_session  # noqa: E402
from services.compensator.oracle import synthetic_artifact  # noqa: E402

RELAY_KEY = "bench/relay"
SEEDS = (1, 2, 3)  # the artifacts pushed in turn
NAMES = ("x", "y", "z", "roll", "tilt")


# --- a realistic artifact ----------------------------------------------------------------------------


def bench_artifact(seed: int, kind: str = "synthetic") -> Artifact:
    """synthetic: Bernstein degree 4 + MLP 6-32-32-6 (realistic cost); physics: rigid-body tool
    weight + linear leakage (cheap models, and batch evaluators that agree with the per-sample ones)."""
    if kind == "physics":
        from services.compensator.oracle import LinearHand, RigidTool, physics_artifact

        return physics_artifact(RigidTool.of(0.3 + 0.01 * seed, (0.001, 0.0, 0.04)), tip_offset_m=0.12,
                                wrist=RigidTool.of(0.6, (0.0, 0.0, 0.03)), hand=LinearHand(W=np.eye(6) * 0.02),
                                note=f"benchmark seed {seed}")
    return synthetic_artifact(seed)


# --- per-sample cost ---------------------------------------------------------------------------------


def per_sample_cost(art: Artifact, n: int = 20000) -> dict[str, np.ndarray]:
    from fsd_common.compensation.pipeline import compensate
    from fsd_common.compensation.tracks import PoseTrack, WristTrack

    poses = PoseTrack(50_000_000, 0.05, 0.005)
    wrists = WristTrack(20_000_000)
    t0 = time.time_ns()
    for i in range(400):
        poses.add(t0 + i * 5_000_000, NAMES, (0.0, 0.0, 0.0, 0.1, -0.1), (0.0,) * 5)
        wrists.add(t0 + i * 5_000_000, (1.0, 2.0, 3.0, 0.1, 0.1, 0.1))
    drill = WrenchSample(stamp=t0 + 1_000_000_000, seq=1, rdt_seq=1, ft_seq=1, status=0,
                         force=(0.5, -1.0, -2.5), torque=(0.01, 0.02, 0.0), frame="drill").encode()
    wrist = (1.0, 2.0, 3.0, 0.1, 0.1, 0.1)
    out: dict[str, list[float]] = {"tool_weight (artifact)": [], "hand_force (artifact)": [],
                                   "compensate()": [], "decode + lookups + compensate + encode": []}
    pc = time.perf_counter_ns

    def whole_path() -> None:  # what the service does per drill sample, minus the zenoh put
        w = WrenchSample.decode(drill)
        pose = poses.at(w.stamp)
        res = compensate(w.force + w.torque, pose.roll, pose.tilt, wrists.at(w.stamp), art, stale=pose.stale,
                         moving=pose.moving)
        TipForce(stamp=w.stamp, seq=w.seq, force=res.force, magnitude=res.magnitude, wrench=res.wrench,
                 tool_weight=res.tool_weight, hand_force=res.hand_force, calibration=res.calibration,
                 flags=res.flags, latency_ns=0).encode()

    # the same whole path after 1 ms asleep, as each sample of a 1 kHz stream meets it: on a VM the
    # caches are cold again after an idle millisecond and the path costs several times more
    idle: list[float] = []
    for _ in range(min(n, 1000)):
        time.sleep(0.001)
        a = pc()
        whole_path()
        idle.append((pc() - a) / 1e3)
    for _ in range(n):
        a = pc()
        art.tool_weight("drill", 0.1, -0.1)
        b = pc()
        art.hand_force(wrist, (0.0,) * 6, 0.1, -0.1)
        c = pc()
        compensate((0.5, -1.0, -2.5, 0.01, 0.02, 0.0), 0.1, -0.1, wrist, art)
        d = pc()
        whole_path()
        e = pc()
        for k, v in zip(out, (b - a, c - b, d - c, e - d), strict=True):
            out[k].append(v / 1e3)
    out["the same, after 1 ms idle (as at 1 kHz)"] = idle
    return {k: np.array(v) for k, v in out.items()}


def batch_and_reload_cost(art: Artifact, n: int = 300) -> dict[str, np.ndarray]:
    """A backlog of 8 and 32 samples as one batch and one by one (the choice behind BATCH_MIN), and
    what a hot reload prepares (the load, the checks), each run whole in process."""
    from fsd_common.calibration.artifact import load_artifact
    from fsd_common.compensation.pipeline import batch_consistent, check_artifact, compensate, compensate_many

    rng = np.random.default_rng(0)
    wrist = (1.0, 2.0, 3.0, 0.1, 0.1, 0.1)
    jobs = {}
    for k in (8, 32):
        drill = [tuple(x) for x in rng.normal(0.0, 1.0, (k, 6)) * [1, 1, 1, 0.02, 0.02, 0.02]]
        jobs[f"compensate_many, {k} samples (whole batch)"] = (
            lambda d=drill, k=k: compensate_many(d, [0.1] * k, [-0.1] * k, [wrist] * k, art))
        jobs[f"compensate() x {k}, one by one"] = (
            lambda d=drill: [compensate(x, 0.1, -0.1, wrist, art) for x in d])
    jobs["reload: load_artifact"] = lambda: load_artifact(art.raw)
    jobs["reload: check_artifact"] = lambda: check_artifact(art)
    jobs["reload: batch_consistent"] = lambda: batch_consistent(art)
    out = {}
    pc = time.perf_counter_ns
    for name, job in jobs.items():
        for _ in range(20):
            job()
        times = []
        for _ in range(n):
            a = pc()
            job()
            times.append((pc() - a) / 1e3)
        out[name] = np.array(times)
    return out


# --- helper processes --------------------------------------------------------------------------------


def role_relay(cfg_path: str) -> None:
    """Baseline: subscribe drill, republish the same bytes: the compensator's intake (a ring channel
    read by one thread) and publisher, without the compensation."""
    import signal

    import zenoh

    from fsd_common.service import ServiceRuntime, recovering_subscriber

    cfg = load_config(cfg_path)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: set_from_signal(stop))
    prio = (cfg.section("compensator") or {}).get("realtime_priority", 0)
    if prio:  # scheduled as the compensator is, or the comparison would not be fair
        print(f"relay scheduling: {set_fifo(prio)}", flush=True)
    with ServiceRuntime(cfg, "bench-relay", "relay", stop) as rt:
        rate = cfg.sensors["drill"].rate_hz
        pub = rt.publisher(f"fsd/{cfg.session}/{RELAY_KEY}", rate_hz=rate)
        # the compensator's own intake: a recovering subscriber into a ring channel
        sub = recovering_subscriber(rt.session, rt.keys.measured_cf("drill"), zenoh.handlers.RingChannel(20_000))
        rx = sub.handler

        def relay() -> None:
            below_io()  # as the compensator's worker is scheduled
            with contextlib.suppress(zenoh.ZError):  # undeclared: stopping
                while True:
                    pub.put(rx.recv().payload.to_bytes())

        t = threading.Thread(target=relay, daemon=True)
        t.start()
        stop.wait()
        sub.undeclare()
        t.join(timeout=1.0)


def role_reloader(cfg_path: str, seconds: float, reload_every: float, kind: str, seeds: list[int],
                  art_file: str) -> None:
    """Hot reloads every `reload_every` s for `seconds`: pushes through compensator/control, and once
    (half-way) an atomic replace of the watched file. Prints `reload <time_ns>` per reload."""
    cfg = load_config(cfg_path)
    keys = Keys(cfg.session)
    arts = [bench_artifact(seed, kind) for seed in seeds]
    with open_session(cfg, timeout_s=5) as s:
        print("ready", flush=True)
        sys.stdin.readline()
        t_start = time.monotonic()
        k, filed = 1, False
        if reload_every <= 0:  # the steady stream, no reload to prepare
            time.sleep(seconds)
        while reload_every > 0 and time.monotonic() - t_start < seconds:
            time.sleep(reload_every)
            art = arts[k % len(arts)]
            print(f"reload {time.time_ns()}", flush=True)
            if not filed and time.monotonic() - t_start > seconds / 2:
                save_artifact(art, Path(art_file))  # one reload by atomic file replace
                filed = True
            else:
                try:
                    call(s, keys, "compensator", "push", data=art.raw, timeout_s=5)
                except ControlError as exc:
                    print(f"failed {exc}", flush=True)
            k += 1


def role_aux(cfg_path: str, wrist: bool = True) -> None:
    """Robot state and (unless a wrist box streams) the wrist wrench at 200 Hz (what the compensator
    needs besides the drill)."""
    import signal

    from fsd_common.messages import JointState
    from fsd_common.service import ServiceRuntime

    cfg = load_config(cfg_path)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: set_from_signal(stop))
    with ServiceRuntime(cfg, "bench-aux", "aux", stop) as rt:
        wp = rt.publisher(rt.keys.measured_cf("wrist"))
        rp = rt.publisher(rt.keys.measured_js)
        t0, n = time.monotonic(), 0
        while not stop.is_set():
            n += 1
            now = time.time_ns()
            if wrist:
                wp.put(WrenchSample(stamp=now, seq=n, rdt_seq=n, ft_seq=n, status=0, force=(1.0, 2.0, 3.0),
                                    torque=(0.1, 0.1, 0.1), frame="wrist"))
            rp.put(JointState(stamp=now, seq=n, name=NAMES, position=(0.0, 0.0, 0.0, 0.1, -0.1),
                              velocity=(0.0,) * 5, enabled=True))
            stop.wait(max(0.0, t0 + n / 200.0 - time.monotonic()))


# --- measurement -------------------------------------------------------------------------------------






def _after_reloads(stamps: np.ndarray, reloads: list[int], window_ns: int = 100_000_000) -> np.ndarray:
    """Which stamps fall within `window_ns` after a reload."""
    near = np.zeros(len(stamps), dtype=bool)
    for r in reloads:
        near |= (stamps >= r) & (stamps < r + window_ns)
    return near


def stats(a: np.ndarray, unit: float = 1e3, name: str = "µs") -> str:
    if a.size == 0:
        return "n/a"
    return (f"p50 {np.percentile(a, 50) / unit:7.1f} {name}  p99 {np.percentile(a, 99) / unit:7.1f} {name}  "
            f"max {a.max() / unit:8.1f} {name}  (n={a.size})")


def run_rate(rate: float, seconds: float, reload_every: float, kind: str, tmp: Path,
             realtime: int = 0, buffer: int = 1, sensors: int = 1) -> dict[str, Any]:
    from services.simulator.boxes import SimNetFTBox
    from services.simulator.scene import ConstantScene

    names = ("drill", "wrist", "phantom")[:sensors]
    ports = {n: (free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)) for n in names}
    art_path = tmp / f"current-{int(rate)}.fsdcal"
    save_artifact(bench_artifact(SEEDS[0], kind), art_path)
    cfg_path = tmp / f"bench-{int(rate)}.yaml"
    cfg_path.write_text(
        f"session: bench\nzenoh:\n  router: tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}\nsensors:\n"
        # the simulated boxes' calibration (1e6 counts per N, 1e3 per N·mm): the bridge takes counts per N·m
        + "".join(f"  {n}:\n    address: 127.0.0.1:{udp}\n    http_port: {http}\n    rate_hz: {rate}\n"
                  f"    counts_per_force: 1000000\n    counts_per_torque: 1000000\n    rdt_buffer_size: {buffer}\n"
                  for n, (udp, http) in ports.items())
        + f"compensator:\n  artifact: {art_path}\n  watch_period_s: 0.1\n"
        + (f"  realtime_priority: {realtime}\n" if realtime else ""))
    cfg = load_config(cfg_path)
    keys = Keys(cfg.session)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    run = [sys.executable, "-m", "fsd_common.cli", "--log-level", "WARNING", "run"]
    me = [sys.executable, str(Path(__file__).resolve())]
    procs: list[subprocess.Popen[bytes]] = [subprocess.Popen([*run, "router", "--config", str(cfg_path)], env=env)]
    time.sleep(0.8)
    scene = ConstantScene({"drill": (0.5, -1.0, -2.5, 0.01, 0.02, 0.0), "wrist": (1.0, 2.0, 3.0, 0.1, 0.1, 0.1),
                           "phantom": (0.0, 0.0, 1.0, 0.0, 0.0, 0.0)})
    boxes = [SimNetFTBox(n, scene, port=udp, http_port=http, rate_hz=rate, rdt_buffer_size=buffer).start()
             for n, (udp, http) in ports.items()]
    tips: list[tuple[int, bytes]] = []
    relays: list[tuple[int, bytes]] = []
    reloads: list[int] = []
    failed = 0
    try:
        with open_session(cfg, timeout_s=5) as s:
            s.declare_subscriber(keys.tip, lambda x: tips.append((time.time_ns(), x.payload.to_bytes())))
            s.declare_subscriber(f"fsd/bench/{RELAY_KEY}",
                                 lambda x: relays.append((time.time_ns(), x.payload.to_bytes())))
            comp = subprocess.Popen([*run, "compensator", "--config", str(cfg_path)], env=env)
            relay = subprocess.Popen([*me, "--role", "relay", "--config", str(cfg_path)], env=env)
            aux = subprocess.Popen([*me, "--role", "aux", "--config", str(cfg_path),
                                    *(["--no-wrist"] if "wrist" in names else [])], env=env)
            bridges = [subprocess.Popen([*run, "netft-bridge", "--config", str(cfg_path), "--name", n], env=env)
                       for n in names]
            procs += [comp, relay, aux, *bridges]
            # the reloads come from a process of their own (pushing 18 kB from this one would stall the
            # subscriber callbacks that take the receive stamps); it builds its artifacts first, then
            # waits for "go"
            reloader = subprocess.Popen([*me, "--role", "reloader", "--config", str(cfg_path), "--seconds",
                                         str(seconds), "--reload-every", str(reload_every), "--artifact", kind,
                                         "--seeds", ",".join(map(str, SEEDS)), "--file", str(art_path)],
                                        env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            procs.append(reloader)
            deadline = time.monotonic() + 20
            while (not tips or not relays) and time.monotonic() < deadline:
                time.sleep(0.05)
            if not tips or not relays:
                raise RuntimeError("no output from the compensator or the relay")
            for line in reloader.stdout:  # type: ignore[union-attr]
                if line.startswith("ready"):
                    break
            time.sleep(1.0)  # warm-up
            tips.clear()
            relays.clear()
            sched = {name: describe(p.pid) for name, p in (("compensator", comp), ("relay", relay))}
            # where the machine's CPU goes during the run: every process of the setup (this one runs
            # the simulated boxes and the subscriber), the compensator's threads, the whole machine
            roles = {"this process (boxes, subscriber)": os.getpid(), "compensator": comp.pid, "router": procs[0].pid,
                     "relay": relay.pid, "aux": aux.pid, **{f"bridge {n}": b.pid for n, b in zip(names, bridges, strict=True)}}
            role0 = {k: cpu_seconds(pid) for k, pid in roles.items()}
            threads0 = thread_cpu_seconds(comp.pid)
            busy0 = machine_busy()
            t_start = time.monotonic()
            reloader.stdin.write("go\n")  # type: ignore[union-attr]
            reloader.stdin.flush()  # type: ignore[union-attr]
            out, _ = reloader.communicate(timeout=seconds + 60)
            for line in out.splitlines():
                kind_, _, value = line.partition(" ")
                if kind_ == "reload":
                    reloads.append(int(value))
                elif kind_ == "failed":
                    failed += 1
                    print(f"  push failed: {value}", flush=True)
            elapsed = time.monotonic() - t_start
            busy1 = machine_busy()
            role_cpu = {k: cpu_seconds(pid) - role0[k] for k, pid in roles.items()}
            role_cores = {k: v / elapsed for k, v in role_cpu.items()}
            threads1 = thread_cpu_seconds(comp.pid)
            thread_cores = {k: (v - threads0.get(k, 0.0)) / elapsed for k, v in threads1.items()}
            machine = (busy1[0] - busy0[0]) / max(busy1[1] - busy0[1], 1e-9)
            # the collector's pauses in the compensator (its status counters, fsd_common.gcwatch)
            try:
                status = call(s, keys, "compensator", "status")["counters"]
            except ControlError as exc:  # a figure less, not a run less
                print(f"  compensator status: {exc}", flush=True)
                status = {}
            gc_counts = {k: v for k, v in status.items() if k.startswith("gc_")}
            for box in boxes:
                box.silence(3600)
            time.sleep(0.5)
            tip_lat, tip_pub, tip_stamp, seqs, ids = [], [], [], [], []
            flags: Counter[tuple[str, ...]] = Counter()
            for recv, b in list(tips):
                for m in TipForce.decode_many(b):  # batches when the drill comes in batches (--buffer)
                    flags[m.flags] += 1
                    tip_lat.append(recv - m.stamp)
                    tip_pub.append(m.latency_ns)
                    tip_stamp.append(m.stamp)
                    seqs.append(m.seq)
                    ids.append(m.calibration)
            relay_stamp, relay_lat = [], []
            for recv, b in list(relays):
                for w in WrenchSample.decode_many(b):
                    relay_stamp.append(w.stamp)
                    relay_lat.append(recv - w.stamp)
            n_tip, n_relay = len(tip_lat), len(relay_lat)
    finally:
        stop_processes(procs)
        for box in boxes:
            box.close()
    tl, rl, ts = np.array(tip_lat), np.array(relay_lat), np.array(tip_stamp)
    rs = np.array(relay_stamp)
    near, near_relay = _after_reloads(ts, reloads), _after_reloads(rs, reloads)
    gaps = int(np.sum(np.diff(seqs) != 1)) if len(seqs) > 1 else 0
    # the same drill sample through both paths: what the compensator adds, the transport's noise cancelled
    both, it, ir = np.intersect1d(ts, rs, return_indices=True)
    added = tl[it] - rl[ir]
    near_both = _after_reloads(both, reloads)
    return {"rate": rate, "elapsed": elapsed, "failed": failed, "sched": sched, "tip": tl, "tip_pub": np.array(tip_pub), "tip_stamp": ts, "relay_stamp": np.array(relay_stamp),
            "reload_ns": np.array(reloads),
            "relay": rl, "tip_reload": tl[near], "relay_reload": rl[near_relay],
            "added": added, "added_reload": added[near_both], "n_tip": n_tip,
            "n_relay": n_relay, "gaps": gaps, "reloads": len(reloads), "ids": len(set(ids)),
            "cpu_comp_us": role_cpu["compensator"] / max(n_tip, 1) * 1e6,
            "cpu_relay_us": role_cpu["relay"] / max(n_relay, 1) * 1e6,
            "role_cores": role_cores, "thread_cores": thread_cores, "machine_busy": machine, "flags": flags,
            "gc": gc_counts}


def buffer_for(rate: float) -> int:
    """The RDT buffer size docs/compensator.md recommends at `rate`: real-time mode up to 1 kHz, 40
    records a datagram above (what keeps the bridge and the compensator within their CPU at 7 kHz)."""
    return 1 if rate <= 1000 else 40


def main(rates: list[float], seconds: float, reload_every: float, kind: str = "synthetic", realtime: int = 0,
         buffer: int | None = None, sensors: int = 3) -> int:
    from fsd_common.compensation.pipeline import batch_consistent

    arts = [bench_artifact(seed, kind) for seed in SEEDS]
    what = "Bernstein deg 4 + MLP 6-32-32-6" if kind == "synthetic" else "rigid-body tool weight + linear leakage"
    print(f"per-sample cost, in process ({what} artifact; batch evaluators used for a backlog: "
          f"{batch_consistent(arts[0])}):")
    for name, v in (per_sample_cost(arts[0]) | batch_and_reload_cost(arts[0])).items():
        print(f"  {name:40s} mean {v.mean():6.1f} µs  p50 {np.percentile(v, 50):6.1f} µs  p99 {np.percentile(v, 99):6.1f} µs")
    tmp = Path(tempfile.mkdtemp(prefix="fsd-bench-comp-"))
    ok = True
    for rate in rates:
        k = buffer if buffer is not None else buffer_for(rate)
        r = run_rate(rate, seconds, reload_every, kind, tmp, realtime, k, sensors)
        print(f"\n{rate:g} Hz drill stream ({sensors} sensor{'s' if sensors > 1 else ''} at this rate, "
              f"{k} record{'s' if k > 1 else ''} per datagram), {r['elapsed']:.1f} s, {r['reloads']} hot reloads, {r['failed']} failed "
              f"({r['ids']} artifacts seen); scheduling compensator {r['sched']['compensator']}, "
              f"relay {r['sched']['relay']}:")
        print(f"  throughput  tip {r['n_tip'] / r['elapsed']:8.0f} /s   relay {r['n_relay'] / r['elapsed']:8.0f} /s   "
              f"seq gaps in tip {r['gaps']}")
        # the boxes stream a constant, modest wrench at a calibrated pose: a flag on most tips means the
        # setup is wrong (e.g. a counts-per-torque mismatch reads overload), and the figures are of the
        # fallback path, not of the usual one
        total = sum(r["flags"].values())
        print("  tip flags  " + ", ".join(f"{'+'.join(k) or 'none'} {v / max(total, 1):.1%}"
                                          for k, v in r["flags"].most_common()))
        print(f"  CPU per sample  compensator {r['cpu_comp_us']:.1f} µs   relay {r['cpu_relay_us']:.1f} µs")
        gcc = r["gc"]
        if gcc:
            print(f"  compensator garbage collections {gcc['gc_collections']} ({gcc['gc_full_collections']} full), "
                  f"longest {gcc['gc_pause_max_us']} µs, all {gcc['gc_pause_total_us']} µs since its start")
        print(f"  machine {r['machine_busy']:.0%} busy; cores used: "
              + ", ".join(f"{k} {v:.2f}" for k, v in sorted(r["role_cores"].items(), key=lambda kv: -kv[1])))
        print("  compensator threads, cores: "
              + ", ".join(f"{k} {v:.2f}" for k, v in sorted(r["thread_cores"].items(), key=lambda kv: -kv[1]) if v >= 0.005))
        print(f"  latency bridge rx -> tip at subscriber    {stats(r['tip'])}")
        print(f"    of which bridge rx -> tip published     {stats(r['tip_pub'])}")
        print(f"  latency bridge rx -> relay at subscriber  {stats(r['relay'])}")
        print(f"  tip latency within 100 ms after a reload  {stats(r['tip_reload'])}")
        print(f"  relay latency, the same windows           {stats(r['relay_reload'])}")
        print(f"  tip minus relay, same drill sample    {stats(r['added'])}")
        print(f"    the same, within 100 ms after a reload  {stats(r['added_reload'])}")
        if r["tip"].size and r["relay"].size:
            p50 = np.percentile(r["tip"], 50) / np.percentile(r["relay"], 50)
            p99 = np.percentile(r["tip"], 99) / np.percentile(r["relay"], 99)
            print(f"  ratio tip / relay   p50 {p50:.2f}   p99 {p99:.2f}   (goal <= 1.3)")
            if r["tip_reload"].size and r["relay_reload"].size:
                p50 = np.percentile(r["tip_reload"], 50) / np.percentile(r["relay_reload"], 50)
                p99 = np.percentile(r["tip_reload"], 99) / np.percentile(r["relay_reload"], 99)
                print(f"  ratio within 100 ms after a reload   p50 {p50:.2f}   p99 {p99:.2f}")
            ok = ok and r["gaps"] == 0
    return 0 if ok else 1


def oracle_report(quick: bool) -> int:
    """Recorded trials -> `fsd calibrate` -> egg-point/egg-path tip-force RMSE, fitted vs oracle."""
    import services.calibration.cli as calibration_cli
    from fsd_common.calibration.artifact import load_artifact
    from fsd_common.trialfile import read_trial
    from services.analysis.trials import _truth_at_tip, recompute_tip
    from services.compensator.oracle import SimOracle
    from services.simulator import build_model
    from services.simulator.physics import RigModel
    from services.simulator.record import record_trial

    tmp = Path(tempfile.mkdtemp(prefix="fsd-bench-oracle-"))
    text = (Path(__file__).resolve().parent.parent / "deploy/sessions/sim.yaml").read_text()
    (tmp / "sim.yaml").write_text(text.replace("./fsd-data", str(tmp / "data")))
    cfg = load_config(tmp / "sim.yaml")
    files: dict[str, list[str]] = {}
    t0 = time.monotonic()
    # six hand-force runs, as tests/test_compensator_oracle.py: with three, the f_z leakage fit is
    # data-limited and egg-point sits near 1.6x the oracle
    hands = [("hand-force", seed) for seed in (1, 2, 3, 6, 7, 8)]
    for scenario, seed in (("tool-weight-sweep", 1), ("tool-weight-sweep", 2), *hands, ("egg-point", 4), ("egg-path", 5)):
        r = record_trial(cfg, scenario, tmp / f"{scenario}-{seed}.mcap", seed=seed)
        files.setdefault(scenario, []).append(str(r.path))
        print(f"recorded {scenario} seed {seed}: {r.sim_s:.0f} s simulated in {r.wall_s:.0f} s", flush=True)
    model = build_model(cfg)
    tip = float(model.r_tip[2])
    p = argparse.ArgumentParser(prog="fsd")
    calibration_cli.register(p.add_subparsers(dest="command", required=True))
    tw, hf = tmp / "tool-weight.fsdcal", tmp / "hand-force.fsdcal"
    for argv in (["calibrate", "tool-weight", *files["tool-weight-sweep"], "-o", str(tw), "--tip-offset", str(tip),
                  "--no-figures"],
                 ["calibrate", "hand-force", *files["hand-force"], "--tool-weight", str(tw), "-o", str(hf),
                  "--no-figures", *(["--quick"] if quick else [])]):
        a = p.parse_args(argv)
        with contextlib.redirect_stdout(open(os.devnull, "w")):  # noqa: SIM115 (the reports are on disk)
            a.func(a)
        print(f"{' '.join(argv[:2])}: done at {time.monotonic() - t0:.0f} s", flush=True)
    art = load_artifact(hf)
    print(f"\ntip-force RMSE against /sim/truth (vector, mN); artifact {art.id} ({art.hand_variant})")
    print("scored over contact samples, as the paper and `fsd analyze` score; all samples alongside")
    print(f"{'trial':14s} {'fitted':>8s} {'oracle':>8s} {'ratio':>6s}   {'all: fitted':>11s} {'oracle':>7s} {'ratio':>6s}")
    ok = True
    for scenario in ("egg-point", "egg-path"):
        trial = read_trial(files[scenario][0])
        oracle = SimOracle(RigModel(model.params, seed=int(trial.metadata["sim"]["seed"])))
        rmse: dict[str, tuple[float, float]] = {}
        for name, a in (("fitted", art), ("oracle", oracle)):
            t = recompute_tip(trial, a)
            truth = _truth_at_tip(trial, t)
            contact = _truth_at_tip(trial, t, "contact")
            keep = np.isfinite(truth).all(axis=1)
            e2 = ((t.force - truth) ** 2).sum(axis=1)
            touching = keep & (contact[:, 0] > 0.5)
            rmse[name] = (float(np.sqrt(e2[touching].mean())), float(np.sqrt(e2[keep].mean())))
        ratio = rmse["fitted"][0] / rmse["oracle"][0]
        ratio_all = rmse["fitted"][1] / rmse["oracle"][1]
        ok = ok and ratio <= 1.5
        print(f"{scenario:14s} {rmse['fitted'][0] * 1e3:8.1f} {rmse['oracle'][0] * 1e3:8.1f} {ratio:6.2f}   "
              f"{rmse['fitted'][1] * 1e3:11.1f} {rmse['oracle'][1] * 1e3:7.1f} {ratio_all:6.2f}")
    print(f"(goal: fitted within 1.5x of the oracle; {'met' if ok else 'NOT met'}; files in {tmp})")
    return 0 if ok else 1


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rates", type=float, nargs="+", default=[1000.0, 7000.0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--reload-every", type=float, default=0.5, metavar="S",
                    help="seconds between hot reloads during the run (0: none, the steady stream)")
    ap.add_argument("--artifact", choices=["synthetic", "physics"], default="synthetic",
                    help="models of the pushed artifacts (default: Bernstein + MLP, the realistic cost)")
    ap.add_argument("--realtime", type=int, default=0, metavar="PRIORITY",
                    help="run the compensator (compensator.realtime_priority) and, for a fair baseline, the relay "
                         "with SCHED_FIFO at this priority (needs root or LimitRTPRIO)")
    ap.add_argument("--buffer", type=int, default=None, metavar="K",
                    help="RDT buffered mode: K records per datagram, published as one batch (default: "
                         "buffer_for(rate), 1 up to 1 kHz, 40 above)")
    ap.add_argument("--sensors", type=int, choices=[1, 3], default=3,
                    help="3 (default): the wrist and phantom boxes stream at the drill's rate too, through their "
                         "own bridges; 1: the drill box alone")
    ap.add_argument("--no-wrist", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--oracle", action="store_true", help="the fitted-vs-oracle RMSE report over trial files")
    ap.add_argument("--quick", action="store_true", help="--oracle: quick hand-force grid")
    ap.add_argument("--role", choices=["relay", "aux", "reloader"], help=argparse.SUPPRESS)
    ap.add_argument("--config", help=argparse.SUPPRESS)
    ap.add_argument("--seeds", help=argparse.SUPPRESS)
    ap.add_argument("--file", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.role == "relay":
        role_relay(a.config)
    elif a.role == "aux":
        role_aux(a.config, wrist=not a.no_wrist)
    elif a.role == "reloader":
        role_reloader(a.config, a.seconds, a.reload_every, a.artifact, [int(x) for x in a.seeds.split(",")], a.file)
    elif a.oracle:
        sys.exit(oracle_report(a.quick))
    else:
        sys.exit(main(a.rates, a.seconds, a.reload_every, a.artifact, a.realtime, a.buffer, a.sensors))
