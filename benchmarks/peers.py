"""fsd's hop next to its peers: the same box -> subscriber path for fsd, a bare zenoh put over the
same router topology, and a Lab Streaming Layer outlet -> inlet, in one run, at 100 Hz, 1 kHz and
7 kHz (issue 17).

Per rate and path: p50 / p99 / max latency and the sender's CPU per record.
- fsd: simulated Net F/T box (UDP) -> netft-bridge (its own process) -> router -> subscriber here;
  latency from the bridge's UDP receive stamp; CPU of the bridge process (benchmarks/acquisition.py).
- bare zenoh: a separate process puts msgpack'd stamps through the same router to a subscriber
  here; CPU of the publishing process.
- bare zenoh peer to peer: the same put from a peer-mode process straight to a peer-mode
  subscriber here, no router: what a local peer link could at best give (zenoh's floor).
- raw TCP: the same stamps over a plain loopback TCP socket between two Python processes: the
  floor of any Python sender and receiver on this machine.
- LSL: a separate process pushes 7-channel float64 samples (stamp, 6 values) through a pylsl
  outlet; an inlet here pulls them as they come; CPU of the outlet process. pylsl is an optional,
  benchmark-only dependency (`pip install pylsl`, or `.[bench]`); without it the LSL rows say so.

    python benchmarks/peers.py [--rates 100 1000 7000] [--seconds 5]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.acquisition import measure  # noqa: E402
from benchmarks.common import child_env, cpu_seconds, free_port  # noqa: E402
from fsd_common.table import format_table  # noqa: E402

OUTLET = r"""
import sys, time, pylsl
rate = float(sys.argv[1]); seconds = float(sys.argv[2]); name = sys.argv[3]
info = pylsl.StreamInfo(name, "Force", 7, rate, pylsl.cf_double64, name)
out = pylsl.StreamOutlet(info, chunk_size=1, max_buffered=60)
deadline = time.monotonic() + 10
while not out.have_consumers() and time.monotonic() < deadline:
    time.sleep(0.01)
time.sleep(0.3)
print("ready", flush=True)
from benchmarks.common import paced
paced(rate, seconds, lambda n: out.push_sample([time.time_ns() * 1e-9, 0.1, 0.2, 0.3, 0.001, 0.002, float(n)]))
out.push_sample([0.0] * 6 + [-1.0])
time.sleep(0.5)
"""


PEER = r"""
import json, sys, time, zenoh, msgpack
endpoint = sys.argv[1]; rate = float(sys.argv[2]); seconds = float(sys.argv[3])
c = zenoh.Config()
c.insert_json5("mode", '"peer"')
c.insert_json5("listen/endpoints", json.dumps([endpoint]))
c.insert_json5("scouting/multicast/enabled", "false")
from benchmarks.common import paced
with zenoh.open(c) as s:
    pub = s.declare_publisher("bench/peer", congestion_control=zenoh.CongestionControl.BLOCK)
    print("ready", flush=True)
    sys.stdin.readline()  # the subscriber is connected
    time.sleep(0.3)
    pad = b"x" * 80
    paced(rate, seconds, lambda n: pub.put(msgpack.packb([time.time_ns(), n, pad])))
    pub.put(msgpack.packb([0, -1, b""]))
    time.sleep(0.3)
"""

TCP = r"""
import socket, struct, sys, time
port = int(sys.argv[1]); rate = float(sys.argv[2]); seconds = float(sys.argv[3])
s = socket.create_connection(("127.0.0.1", port))
s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
frame = struct.Struct("<qq80x")
from benchmarks.common import paced
time.sleep(0.3)
paced(rate, seconds, lambda n: s.sendall(frame.pack(time.time_ns(), n)))
s.sendall(frame.pack(0, -1))
time.sleep(0.3)
"""


def _sender_cpu(proc: subprocess.Popen[str], done: Any) -> float:
    """CPU seconds the sender used until `done()` (sampled every 50 ms, as it may exit first)."""
    cpu0 = cpu_seconds(proc.pid)
    cpu = cpu0
    while not done() and proc.poll() is None:
        with contextlib.suppress(FileNotFoundError, ProcessLookupError, IndexError):
            cpu = cpu_seconds(proc.pid)
        time.sleep(0.05)
    return cpu - cpu0


def zenoh_peer(rate: float, seconds: float) -> dict[str, Any]:
    """A zenoh put from one peer straight to a subscribing peer: no router between them (zenoh's own
    floor from Python on this machine)."""
    import threading

    import msgpack
    import zenoh

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen([sys.executable, "-c", PEER, endpoint, str(rate), str(seconds)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, env=child_env())
    assert proc.stdout is not None and proc.stdin is not None
    proc.stdout.readline()
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    c.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{free_port()}"]))
    c.insert_json5("scouting/multicast/enabled", "false")
    lat: list[int] = []
    end = threading.Event()

    def on(sample: Any) -> None:
        stamp, n, _ = msgpack.unpackb(sample.payload.to_bytes())
        if n < 0:
            end.set()
        else:
            lat.append(time.time_ns() - stamp)

    with zenoh.open(c) as s:
        s.declare_subscriber("bench/peer", on)
        time.sleep(0.5)
        proc.stdin.write("go\n")
        proc.stdin.flush()
        cpu = _sender_cpu(proc, end.is_set)
        end.wait(seconds + 10)
    proc.wait(timeout=10)
    return {"lat": np.array(lat, dtype=np.int64), "cpu_s": cpu, "n": len(lat)}


def raw_tcp(rate: float, seconds: float) -> dict[str, Any]:
    """The same stamps over a plain loopback TCP socket between two Python processes: the floor of
    any Python sender and receiver here, whatever middleware sits between them."""
    import socket
    import struct

    srv = socket.create_server(("127.0.0.1", 0))
    proc = subprocess.Popen([sys.executable, "-c", TCP, str(srv.getsockname()[1]), str(rate), str(seconds)],
                            text=True, env=child_env())
    conn, _ = srv.accept()
    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    frame = struct.Struct("<qq80x")
    lat: list[int] = []
    buf = b""
    cpu0 = cpu_seconds(proc.pid)
    cpu = cpu0
    while True:
        data = conn.recv(65536)
        if not data:
            break
        now = time.time_ns()
        buf += data
        stop = False
        while len(buf) >= frame.size:
            stamp, n = frame.unpack_from(buf)
            buf = buf[frame.size:]
            if n < 0:
                stop = True
                break
            lat.append(now - stamp)
        if len(lat) % 100 == 0:
            with contextlib.suppress(FileNotFoundError, ProcessLookupError, IndexError):
                cpu = cpu_seconds(proc.pid)
        if stop:
            with contextlib.suppress(FileNotFoundError, ProcessLookupError, IndexError):
                cpu = cpu_seconds(proc.pid)
            break
    conn.close()
    srv.close()
    proc.wait(timeout=10)
    return {"lat": np.array(lat, dtype=np.int64), "cpu_s": cpu - cpu0, "n": len(lat)}


def lsl(rate: float, seconds: float) -> dict[str, Any] | str:
    """The LSL path, or why it could not run."""
    try:
        import pylsl
    except ImportError as exc:
        return f"pylsl not installed ({exc})"
    name = f"fsd-peers-{rate:g}-{time.time_ns()}"
    proc = subprocess.Popen([sys.executable, "-c", OUTLET, str(rate), str(seconds), name], stdout=subprocess.PIPE,
                            text=True, env=child_env())
    try:
        streams = pylsl.resolve_byprop("source_id", name, timeout=10)
        if not streams:
            return "no LSL stream found (multicast/loopback discovery failed)"
        inlet = pylsl.StreamInlet(streams[0], max_buflen=60, max_chunklen=1)
        inlet.open_stream(timeout=10)
        assert proc.stdout is not None
        proc.stdout.readline()  # "ready": it saw the consumer
        cpu0 = cpu_seconds(proc.pid)
        lat: list[int] = []
        cpu = cpu0
        while True:
            sample, _ = inlet.pull_sample(timeout=5.0)
            if sample is None:
                break
            if sample[6] < 0:
                break
            lat.append(time.time_ns() - int(sample[0] * 1e9))
            if len(lat) % 100 == 0:
                with contextlib.suppress(FileNotFoundError, ProcessLookupError, IndexError):
                    cpu = cpu_seconds(proc.pid)
        return {"lat": np.array(lat, dtype=np.int64), "cpu_s": cpu - cpu0, "n": len(lat)}
    finally:
        proc.wait(timeout=seconds + 30)


def row(path: str, rate: float, lat: np.ndarray, cpu_s: float, n: int) -> list[str]:
    if lat.size == 0:
        return [f"{rate:g}", path, "-", "-", "-", "-"]
    p50, p99, mx = (np.percentile(lat, 50) / 1e3, np.percentile(lat, 99) / 1e3, lat.max() / 1e3)
    return [f"{rate:g}", path, f"{p50:.0f}", f"{p99:.0f}", f"{mx:.0f}", f"{cpu_s / max(n, 1) * 1e6:.1f}"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rates", type=float, nargs="+", default=[100.0, 1000.0, 7000.0])
    ap.add_argument("--seconds", type=float, default=5.0)
    args = ap.parse_args()
    rows: list[list[str]] = []
    ratios: list[list[str]] = []
    for rate in args.rates:
        print(f"{rate:g} Hz: fsd and bare zenoh ...", file=sys.stderr, flush=True)
        z = measure(rate, args.seconds)
        rows.append(row("fsd: box -> bridge -> router -> subscriber", rate, z["fsd_lat"], z["bridge_cpu_s"], z["window"]))
        rows.append(row("bare zenoh put -> router -> subscriber", rate, z["bare_lat"], z["bare_cpu_s"], z["bare_lat"].size))
        print(f"{rate:g} Hz: zenoh peer to peer, raw TCP ...", file=sys.stderr, flush=True)
        p = zenoh_peer(rate, args.seconds)
        rows.append(row("bare zenoh put, peer -> peer (no router)", rate, p["lat"], p["cpu_s"], p["n"]))
        t = raw_tcp(rate, args.seconds)
        rows.append(row("raw TCP socket, Python -> Python", rate, t["lat"], t["cpu_s"], t["n"]))
        print(f"{rate:g} Hz: LSL outlet -> inlet ...", file=sys.stderr, flush=True)
        r = lsl(rate, args.seconds)
        if isinstance(r, str):
            rows.append([f"{rate:g}", f"LSL: {r}", "-", "-", "-", "-"])
            continue
        rows.append(row("LSL outlet -> inlet", rate, r["lat"], r["cpu_s"], r["n"]))
        if z["fsd_lat"].size and r["lat"].size:
            f, b, q = z["fsd_lat"], z["bare_lat"], r["lat"]
            pp = p["lat"]
            ratios.append([f"{rate:g}", f"{np.percentile(f, 50) / np.percentile(q, 50):.2f}",
                           f"{np.percentile(f, 99) / np.percentile(q, 99):.2f}",
                           f"{np.percentile(b, 50) / np.percentile(q, 50):.2f}",
                           f"{np.percentile(b, 99) / np.percentile(q, 99):.2f}",
                           f"{np.percentile(pp, 50) / np.percentile(q, 50):.2f}" if pp.size else "-",
                           f"{np.percentile(pp, 99) / np.percentile(q, 99):.2f}" if pp.size else "-"])
    print(format_table(["rate Hz", "path", "p50 µs", "p99 µs", "max µs", "sender CPU µs/record"], rows))
    if ratios:
        print()
        print(format_table(["rate Hz", "fsd/LSL p50", "fsd/LSL p99", "bare zenoh/LSL p50", "bare zenoh/LSL p99",
                            "peer zenoh/LSL p50", "peer zenoh/LSL p99"], ratios))
        print("(issue 17's goal at 1 kHz: fsd/LSL <= 1.0 at p50 and <= 1.5 at p99)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
