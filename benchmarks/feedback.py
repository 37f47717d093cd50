"""Feedback-loop benchmark (issue 27): box sample -> tip -> the robot controller hears it, beside a
bare relay of the drill record over the same hops in the same run.

Per rate, one setup of separate processes on this machine:

    SimNetFTBox (this process, UDP) -> netft-bridge -> router -+-> compensator --robot.send_tip, udp--> controller socket A
                                                               +-> relay       --one datagram per record--> controller socket B
    aux process: wrist and robot state (200 Hz) -> router -> compensator

The compensator runs as in a session (`fsd run compensator`, `robot.send_tip: true` with the udp
adapter): its tip sender sends one feedback datagram (fsd_common/robot_udp.py, 76 bytes) per tip,
or per batch when it catches up. The relay is the baseline: a zenoh subscriber whose ring channel is
read by one thread (the compensator's intake) that decodes the drill record and sends a feedback
datagram of the same size for it, with nothing in between. Both datagrams land on UDP sockets in
this process (the controller side), read by a thread each; latency is the receive time there minus
the drill bridge's UDP receive stamp (the drill sample's `stamp`, which the datagram carries), for
both. "loop minus relay, same drill sample" pairs each feedback datagram with the relay's copy of
the same sample: what the compensator adds, with the noise both paths share cancelled.

    python benchmarks/feedback.py [--rates 100 1000] [--seconds 10]
    python benchmarks/feedback.py --demo fsd-demo      # the demo's approach false force, live stream

`--demo DIR`: for the egg-point and egg-path trials a `fsd demo` recorded under DIR, the largest live
tip force (the recorded /tip/measured_cf, as the robot heard it) from each scenario's start to its
first contact and wherever the simulator's truth has no contact, with the session's `pose_wait_s`
(0: causal).
"""

from __future__ import annotations

import argparse
import contextlib
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import child_env, free_port, machine_busy, stop_processes  # noqa: E402
from fsd_common import robot_udp  # noqa: E402
from fsd_common.calibration.artifact import save_artifact  # noqa: E402
from fsd_common.cli import set_from_signal  # noqa: E402
from fsd_common.config import load_config  # noqa: E402
from fsd_common.errors import ProtocolError  # noqa: E402
from fsd_common.messages import WrenchSample  # noqa: E402
from fsd_common.realtime import below_io  # noqa: E402


def role_relay(cfg_path: str, port: int) -> None:
    """Baseline: subscribe drill (a recovering subscriber into a ring channel, read by one thread, as
    the compensator's intake), send one feedback-sized datagram per drill record to 127.0.0.1:port."""
    import signal

    import zenoh

    from fsd_common.service import ServiceRuntime, recovering_subscriber

    cfg = load_config(cfg_path)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: set_from_signal(stop))
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setblocking(False)
    dest = ("127.0.0.1", port)
    with ServiceRuntime(cfg, "bench-relay", "relay", stop) as rt:
        sub = recovering_subscriber(rt.session, rt.keys.measured_cf("drill"), zenoh.handlers.RingChannel(20_000))
        rx = sub.handler

        def relay() -> None:
            below_io()  # as the compensator's worker is scheduled
            seq = 0
            with contextlib.suppress(zenoh.ZError):  # undeclared: stopping
                while True:
                    for w in WrenchSample.decode_many(rx.recv().payload.to_bytes()):
                        seq += 1
                        with contextlib.suppress(OSError):
                            sock.sendto(robot_udp.encode_feedback(robot_udp.Feedback(
                                seq, w.stamp, time.time_ns(), "ok", w.force, 0.0, 1.0, 2.0)), dest)

        t = threading.Thread(target=relay, daemon=True)
        t.start()
        stop.wait()
        sub.undeclare()
        t.join(timeout=1.0)
    sock.close()


class Listener:
    """A controller-side UDP socket: (receive ns, drill stamp) of every tip feedback datagram."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.rows: list[tuple[int, int]] = []
        self.keepalives = 0
        self.bad = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(256)
            except TimeoutError:
                continue
            except OSError:
                return
            rx = time.time_ns()
            try:
                fb = robot_udp.decode_feedback(data)
            except ProtocolError:
                self.bad += 1
                continue
            if fb.keepalive:
                self.keepalives += 1
            else:
                self.rows.append((rx, fb.stamp))

    def close(self) -> None:
        self._stop.set()
        self._t.join(1.0)
        self.sock.close()


def stats(a: np.ndarray) -> str:
    if a.size == 0:
        return "n/a"
    return (f"p50 {np.percentile(a, 50) / 1e3:7.0f} µs  p99 {np.percentile(a, 99) / 1e3:7.0f} µs  "
            f"max {a.max() / 1e3:8.0f} µs  (n={a.size})")


def run_rate(rate: float, seconds: float, tmp: Path) -> dict[str, Any]:
    from benchmarks.compensator import bench_artifact
    from services.simulator.boxes import SimNetFTBox
    from services.simulator.scene import ConstantScene

    loop, relay_rx = Listener(), Listener()
    udp, http = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    art_path = tmp / f"current-{int(rate)}.fsdcal"
    save_artifact(bench_artifact(1), art_path)
    cfg_path = tmp / f"feedback-{int(rate)}.yaml"
    cfg_path.write_text(
        f"session: bench\nzenoh:\n  router: tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}\nsensors:\n"
        f"  drill:\n    address: 127.0.0.1:{udp}\n    http_port: {http}\n    rate_hz: {rate}\n"
        "    counts_per_force: 1000000\n    counts_per_torque: 1000000\n"
        f"robot:\n  adapter: udp\n  address: 127.0.0.1:{loop.port}\n  send_tip: true\n"
        f"compensator:\n  artifact: {art_path}\n  watch_period_s: 0.5\n")
    env = child_env()
    run = [sys.executable, "-m", "fsd_common.cli", "--log-level", "WARNING", "run"]
    me = [sys.executable, str(Path(__file__).resolve())]
    procs: list[subprocess.Popen[bytes]] = [subprocess.Popen([*run, "router", "--config", str(cfg_path)], env=env)]
    time.sleep(0.8)
    scene = ConstantScene({"drill": (0.5, -1.0, -2.5, 0.01, 0.02, 0.0)})
    box = SimNetFTBox("drill", scene, port=udp, http_port=http, rate_hz=rate).start()
    try:
        procs += [subprocess.Popen([*run, "compensator", "--config", str(cfg_path)], env=env),
                  subprocess.Popen([*me, "--role", "relay", "--config", str(cfg_path), "--port", str(relay_rx.port)],
                                   env=env),
                  subprocess.Popen([sys.executable, str(Path(__file__).resolve().parent / "compensator.py"), "--role",
                                    "aux", "--config", str(cfg_path)], env=env),
                  subprocess.Popen([*run, "netft-bridge", "--config", str(cfg_path), "--name", "drill"], env=env)]
        deadline = time.monotonic() + 30
        while (not loop.rows or not relay_rx.rows) and time.monotonic() < deadline:
            time.sleep(0.05)
        if not loop.rows or not relay_rx.rows:
            raise RuntimeError("no feedback from the compensator or the relay")
        time.sleep(1.0)  # warm-up
        loop.rows.clear()
        relay_rx.rows.clear()
        busy0, t0 = machine_busy(), time.monotonic()
        time.sleep(seconds)
        elapsed, busy1 = time.monotonic() - t0, machine_busy()
        rows_loop, rows_relay = list(loop.rows), list(relay_rx.rows)
    finally:
        stop_processes(procs)
        box.close()
        loop.close()
        relay_rx.close()
    ll = np.array([rx - st for rx, st in rows_loop], float)
    rl = np.array([rx - st for rx, st in rows_relay], float)
    ls, rs = np.array([st for _, st in rows_loop]), np.array([st for _, st in rows_relay])
    _, il, ir = np.intersect1d(ls, rs, return_indices=True)
    return {"rate": rate, "elapsed": elapsed, "loop": ll, "relay": rl, "added": ll[il] - rl[ir],
            "keepalives": loop.keepalives, "busy": (busy1[0] - busy0[0]) / max(busy1[1] - busy0[1], 1e-9)}


def demo_approach(data: Path) -> int:
    """The largest live tip force on each drilling trial's approach and wherever there is no contact."""
    from fsd_common.trialfile import read_trial

    cfg = load_config(data / "demo-session.yaml")
    wait = (cfg.section("compensator") or {}).get("pose_wait_s", 0.0)
    print(f"demo under {data}: compensator.pose_wait_s {wait:g} s ({'causal' if not wait else 'waited'}); live "
          "tip force (/tip/measured_cf), mN")
    print(f"  {'trial':24s} {'approach samples':>16s} {'approach max':>12s} {'no-contact samples':>18s} "
          f"{'no-contact max':>14s} {'no-contact p99':>14s} {'latency p50/p99 ms':>19s}")
    for label in ("egg-point", "egg-path"):
        for path in sorted((data / "demo").glob(f"*/{label}-[0-9]*.mcap")):  # not egg-point-limited
            t = read_trial(path)
            tip, truth, drill = (t.arrays(x, times=False) for x in ("/tip/measured_cf", "/sim/truth",
                                                                     "/drill/measured_cf"))
            rdt = dict(zip(drill["seq"].tolist(), drill["rdt_seq"].tolist(), strict=True))
            at = {q: i for i, q in enumerate(truth["rdt_seq"].tolist())}
            final = str(tip["calibration"][-1])  # the pushed artifact's samples only
            rows = [(j, at[rdt[s]]) for j, s in enumerate(tip["seq"].tolist())
                    if str(tip["calibration"][j]) == final and rdt.get(s, -1) in at]
            mag = np.array([float(tip["magnitude"][j]) for j, _ in rows])
            contact = np.array([bool(truth["contact"][i]) for _, i in rows])
            inside = np.array([str(truth["scenario"][i]) == label for _, i in rows])
            start, first = int(np.argmax(inside)), int(np.argmax(inside & contact))
            free = mag[~contact]
            lat = np.percentile(np.asarray(tip["latency_ns"], float) / 1e6, [50, 99])
            print(f"  {path.name:24s} {first - start:16d} {mag[start:first].max() * 1e3:12.0f} {free.size:18d} "
                  f"{free.max() * 1e3:14.0f} {np.percentile(free, 99) * 1e3:14.0f} {lat[0]:9.1f}/{lat[1]:.1f}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rates", type=float, nargs="+", default=[100.0, 1000.0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--demo", type=Path, help="report a demo's approach false force instead (its data directory)")
    ap.add_argument("--role", choices=["relay"], help=argparse.SUPPRESS)
    ap.add_argument("--config", help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.role == "relay":
        role_relay(a.config, a.port)
        return 0
    if a.demo is not None:
        return demo_approach(a.demo)
    print(f"feedback loop, box sample (bridge receive stamp) -> controller-side UDP receive; "
          f"{a.seconds:g} s per rate, {len(__import__('os').sched_getaffinity(0))} cores")
    with tempfile.TemporaryDirectory() as td:
        for rate in a.rates:
            r = run_rate(rate, a.seconds, Path(td))
            print(f"\n{rate:g} Hz ({r['elapsed']:.1f} s, machine {r['busy']:.0%} busy; keepalives {r['keepalives']}):")
            print(f"  loop   bridge rx -> compensator -> feedback datagram   {stats(r['loop'])}")
            print(f"  relay  bridge rx -> relay -> datagram                  {stats(r['relay'])}")
            print(f"  loop minus relay, same drill sample                   {stats(r['added'])}")
            if r["loop"].size and r["relay"].size:
                p50 = np.percentile(r["loop"], 50) / np.percentile(r["relay"], 50)
                p99 = np.percentile(r["loop"], 99) / np.percentile(r["relay"], 99)
                print(f"  ratio loop / relay   p50 {p50:.2f}   p99 {p99:.2f}   (goal p99 <= 1.5)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
