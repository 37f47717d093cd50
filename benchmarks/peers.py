"""fsd's hop next to its peers: the same box -> subscriber path for fsd, a bare zenoh put over the
same router topology, and a Lab Streaming Layer outlet -> inlet, in one run, at 100 Hz, 1 kHz and
7 kHz (issue 17).

Per rate and path: p50 / p99 / max latency and the sender's CPU per record.
- fsd: simulated Net F/T box (UDP) -> netft-bridge (its own process) -> router -> subscriber here;
  latency from the bridge's UDP receive stamp; CPU of the bridge process (benchmarks/acquisition.py).
- bare zenoh: a separate process puts msgpack'd stamps through the same router to a subscriber
  here; CPU of the publishing process.
- LSL: a separate process pushes 7-channel float64 samples (stamp, 6 values) through a pylsl
  outlet; an inlet here pulls them as they come; CPU of the outlet process. pylsl is an optional,
  benchmark-only dependency (`pip install pylsl`, or `.[bench]`); without it the LSL rows say so.

    python benchmarks/peers.py [--rates 100 1000 7000] [--seconds 5]
"""

from __future__ import annotations

import argparse
import contextlib
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.acquisition import measure  # noqa: E402
from benchmarks.common import child_env, cpu_seconds  # noqa: E402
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
        print(f"{rate:g} Hz: LSL outlet -> inlet ...", file=sys.stderr, flush=True)
        r = lsl(rate, args.seconds)
        if isinstance(r, str):
            rows.append([f"{rate:g}", f"LSL: {r}", "-", "-", "-", "-"])
            continue
        rows.append(row("LSL outlet -> inlet", rate, r["lat"], r["cpu_s"], r["n"]))
        if z["fsd_lat"].size and r["lat"].size:
            f, b, q = z["fsd_lat"], z["bare_lat"], r["lat"]
            ratios.append([f"{rate:g}", f"{np.percentile(f, 50) / np.percentile(q, 50):.2f}",
                           f"{np.percentile(f, 99) / np.percentile(q, 99):.2f}",
                           f"{np.percentile(b, 50) / np.percentile(q, 50):.2f}",
                           f"{np.percentile(b, 99) / np.percentile(q, 99):.2f}"])
    print(format_table(["rate Hz", "path", "p50 µs", "p99 µs", "max µs", "sender CPU µs/record"], rows))
    if ratios:
        print()
        print(format_table(["rate Hz", "fsd/LSL p50", "fsd/LSL p99", "bare zenoh/LSL p50", "bare zenoh/LSL p99"], ratios))
        print("(issue 17's goal at 1 kHz: fsd/LSL <= 1.0 at p50 and <= 1.5 at p99)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
