"""Acquisition benchmark: a simulated Net F/T box at 7000 Hz -> netft-bridge -> router -> subscriber.

Measures, in one run on this machine:
  - records the box sent vs records published, lost (goal: 0 lost)
  - bridge CPU time per record (from /proc of the bridge process)
  - latency from the bridge's UDP receive stamp to a Zenoh subscriber: p50 / p99 / max
  - the same latency for a bare zenoh-python put/subscribe loop over the same router hop, at the
    same rate (baseline), and the ratio

    python benchmarks/acquisition.py [--rate 7000] [--seconds 10] [--buffer K]

--buffer K runs the box and the bridge in RDT buffered mode, K records per datagram (the box's
"RDT buffer size"); the latency then starts at each record's own time, so it includes the up to
K-1 periods a record waits in the box for its datagram to fill.
"""

from __future__ import annotations

import argparse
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

from benchmarks.common import child_env, cpu_seconds, free_port  # noqa: E402
from fsd_common.config import load_config  # noqa: E402
from fsd_common.messages import Health, WrenchSample  # noqa: E402
from fsd_common.zsession import open_session  # noqa: E402
from services.simulator.boxes import SimNetFTBox  # noqa: E402
from services.simulator.scene import ConstantScene  # noqa: E402

BARE = r"""
import sys, time, zenoh, msgpack
from fsd_common.config import load_config
from fsd_common.zsession import open_session
cfg = load_config(sys.argv[1]); rate = float(sys.argv[2]); seconds = float(sys.argv[3])
from benchmarks.common import paced
with open_session(cfg) as s:
    pub = s.declare_publisher("bench/bare", congestion_control=zenoh.CongestionControl.BLOCK)
    time.sleep(0.5)
    pad = b"x" * 80
    paced(rate, seconds, lambda n: pub.put(msgpack.packb([time.time_ns(), n, pad])))
    pub.put(msgpack.packb([0, -1, b""]))
    time.sleep(0.3)
"""






def pct(a: np.ndarray) -> str:
    if a.size == 0:
        return "n/a"
    return f"p50 {np.percentile(a, 50) / 1e3:7.1f} µs  p99 {np.percentile(a, 99) / 1e3:7.1f} µs  max {a.max() / 1e3:8.1f} µs"


def measure(rate: float, seconds: float, buffer: int = 1) -> dict[str, Any]:
    """One run: the fsd path and the bare zenoh baseline at `rate` (what `main` prints)."""
    tmp = Path(tempfile.mkdtemp(prefix="fsd-bench-"))
    udp, http = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    cfg_path = tmp / "bench.yaml"
    cfg_path.write_text(
        f"session: bench\nzenoh:\n  router: tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}\n"
        f"sensors:\n  drill:\n    address: 127.0.0.1:{udp}\n    http_port: {http}\n    rate_hz: {rate}\n"
        f"    rdt_buffer_size: {buffer}\n"
    )
    cfg = load_config(cfg_path)
    env = child_env()
    run = [sys.executable, "-m", "fsd_common.cli", "--log-level", "WARNING", "run"]
    procs = [subprocess.Popen([*run, "router", "--config", str(cfg_path)], env=env)]
    time.sleep(0.8)
    box = SimNetFTBox("drill", ConstantScene({"drill": (0.1, 0.2, 0.3, 0.001, 0.002, 0.003)}),
                      port=udp, http_port=http, rate_hz=rate, rdt_buffer_size=buffer).start()
    lat: list[int] = []
    got = [0]
    done = threading.Event()
    try:
        with open_session(cfg, timeout_s=5) as s:
            def on_sample(sample) -> None:  # cheap: decode + one subtraction
                now = time.time_ns()
                for m in WrenchSample.decode_many(sample.payload.to_bytes()):  # a batch in buffered mode
                    lat.append(now - m.stamp)
                    got[0] += 1

            s.declare_subscriber("fsd/bench/drill/measured_cf", on_sample)
            health: list[dict[str, int]] = [{}]  # the bridge's latest health counters

            def on_health(sample) -> None:
                health[0] = Health.decode(sample.payload.to_bytes()).counters

            s.declare_subscriber("fsd/bench/health/netft-bridge/drill", on_health)
            bridge = subprocess.Popen([*run, "netft-bridge", "--config", str(cfg_path), "--name", "drill"], env=env)
            procs.append(bridge)
            deadline = time.monotonic() + 10
            while got[0] == 0 and time.monotonic() < deadline:
                time.sleep(0.01)
            print(f"bridge streaming; measuring {seconds:g} s at {rate:g} Hz ...", flush=True)
            lat.clear()
            got0, cpu0 = got[0], cpu_seconds(bridge.pid)
            time.sleep(seconds)
            box.silence(3600)
            time.sleep(0.5)
            cpu = cpu_seconds(bridge.pid) - cpu0
            window = got[0] - got0
            fsd_lat = np.array(lat[:window], dtype=np.int64)
            # every record the box ever sent went to this bridge, and this subscriber saw all it published
            sent, received = box.counters.sent, got[0]

            # baseline: bare zenoh put/subscribe over the same router, same rate, separate process
            import msgpack

            bare_lat: list[int] = []

            def on_bare(sample) -> None:
                stamp, n, _ = msgpack.unpackb(sample.payload.to_bytes())
                if n < 0:
                    done.set()
                else:
                    bare_lat.append(time.time_ns() - stamp)

            s.declare_subscriber("bench/bare", on_bare)
            bare_proc = subprocess.Popen([sys.executable, "-c", BARE, str(cfg_path), str(rate), str(seconds)], env=env)
            time.sleep(0.6)  # its session is open and its publisher declared (BARE waits 0.5 s)
            bare_cpu0 = cpu_seconds(bare_proc.pid)
            bare_cpu = bare_cpu0
            while bare_proc.poll() is None:
                try:
                    bare_cpu = cpu_seconds(bare_proc.pid)
                except (FileNotFoundError, ProcessLookupError, IndexError):
                    break
                time.sleep(0.05)
            bare_proc.wait(timeout=seconds + 30)
            done.wait(5)
            bare_arr = np.array(bare_lat, dtype=np.int64)
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            p.wait(timeout=5)
        box.close()
    assert bare_proc.returncode == 0
    return {"sent": sent, "received": received, "window": window, "bridge_cpu_s": cpu, "fsd_lat": fsd_lat,
            "bare_lat": bare_arr, "bare_cpu_s": bare_cpu - bare_cpu0,
            "gc": {k: v for k, v in health[0].items() if k.startswith("gc_")}}


def main(rate: float, seconds: float, buffer: int) -> int:
    r = measure(rate, seconds, buffer)
    fsd_lat, bare_arr, window, cpu = r["fsd_lat"], r["bare_lat"], r["window"], r["bridge_cpu_s"]
    sent, received = r["sent"], r["received"]
    print()
    print(f"records sent by the box      {sent}")
    print(f"records at the subscriber    {received}   lost {sent - received}")
    print(f"bridge CPU per record        {cpu / max(window, 1) * 1e6:.1f} µs  ({cpu / seconds * 100:.0f} % of one core)")
    # in buffered mode a record's stamp is when the box made it (back-dated from the datagram's arrival)
    print(f"latency {'UDP rx' if buffer == 1 else 'record'} -> subscriber {pct(fsd_lat)}")
    print(f"bare zenoh put -> subscriber {pct(bare_arr)}  ({bare_arr.size} messages)")
    if fsd_lat.size and bare_arr.size:
        print(f"ratio fsd / bare             p50 {np.percentile(fsd_lat, 50) / np.percentile(bare_arr, 50):.2f}  "
              f"p99 {np.percentile(fsd_lat, 99) / np.percentile(bare_arr, 99):.2f}")
    if r["gc"]:
        g = r["gc"]
        print(f"bridge garbage collections   {g['gc_collections']} ({g['gc_full_collections']} full), "
              f"longest {g['gc_pause_max_us']} µs, all {g['gc_pause_total_us']} µs since its start")
    return 0 if sent == received else 1


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rate", type=float, default=7000.0)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--buffer", type=int, default=1, help="RDT buffer size: records per datagram (1 = real-time mode)")
    a = ap.parse_args()
    sys.exit(main(a.rate, a.seconds, a.buffer))
