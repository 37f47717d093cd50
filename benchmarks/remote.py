"""Remote benchmark: tip-force latency at a subscriber on another "machine" vs bare zenoh, same link.

Two network namespaces joined by a veth pair, as in tests/test_netns_remote.py:
  rig:    router (deploy/router/router-acl.json5: user/password + ACL), simulator, netft-bridge
          (drill), compensator -> fsd/<s>/tip/measured_cf; plus a bare zenoh publisher (service
          role) sending 100-byte payloads at the same rate on the same router.
  remote: one subscriber process (monitor role) receiving both over the veth link.

Reported, in one run:
  - tip end to end: remote receive time - tip.stamp (the drill sample's host receive stamp), i.e.
    bridge + compensator + router + link;
  - tip router hop: the same minus the compensator's own latency_ns field (publish -> remote);
  - bare zenoh put -> remote subscriber over the same router and link, concurrently, same rate.
Both hosts share one kernel clock (CLOCK_REALTIME), so the differences are real latencies.

    sudo .venv/bin/python benchmarks/remote.py [--rate 1000] [--seconds 8]

Needs root (ip netns). Namespaces are named after this process and removed at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

BARE_PUB = r"""
import sys, time, msgpack, zenoh
from fsd_common.zsession import open_session
endpoint, creds, rate, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4])
with open_session(None, connect=endpoint, credentials=creds, timeout_s=10) as s:
    pub = s.declare_publisher("fsd/bench/bare/measured_cf", congestion_control=zenoh.CongestionControl.BLOCK)
    time.sleep(1.0)
    t0 = time.monotonic(); n = 0; pad = b"x" * 80
    while time.monotonic() - t0 < seconds:
        n += 1
        pub.put(msgpack.packb([time.time_ns(), n, pad]))
        time.sleep(max(0.0, t0 + n / rate - time.monotonic()))
"""

REMOTE_SUB = r"""
import json, sys, threading, time, msgpack
from fsd_common.zsession import open_session
endpoint, creds, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
tip, hop, bare = [], [], []
def on_tip(s):
    now = time.time_ns(); d = msgpack.unpackb(s.payload.to_bytes())
    tip.append(now - d["stamp"]); hop.append(now - d["stamp"] - d["latency_ns"])
def on_bare(s):
    now = time.time_ns(); stamp, n, _ = msgpack.unpackb(s.payload.to_bytes())
    bare.append(now - stamp)
with open_session(None, connect=endpoint, credentials=creds, timeout_s=10) as s:
    s.declare_subscriber("fsd/bench/tip/measured_cf", on_tip)
    s.declare_subscriber("fsd/bench/bare/measured_cf", on_bare)
    print("ready", flush=True)
    deadline = time.monotonic() + 30
    while not (tip and bare) and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(1.0)  # warm-up
    tip.clear(); hop.clear(); bare.clear()
    time.sleep(seconds)
    out = {"tip": list(tip), "hop": list(hop), "bare": list(bare)}
print(json.dumps(out), flush=True)
"""


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


def pct(values: list[int]) -> str:
    if not values:
        return "n/a"
    v = sorted(values)

    def q(p: float) -> float:
        return v[min(len(v) - 1, int(p * (len(v) - 1) + 0.5))] / 1e6

    return f"p50 {q(0.50):6.3f} ms  p99 {q(0.99):6.3f} ms  max {v[-1] / 1e6:7.3f} ms  (n={len(v)})"


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main(rate: float, seconds: float, count_denied: bool = True) -> int:
    if shutil.which("ip") is None or os.geteuid() != 0:
        print("needs root and iproute2 (ip netns)", file=sys.stderr)
        return 2
    pid = os.getpid()
    rig, remote = f"fsdbr{pid}", f"fsdbm{pid}"
    a, b = 100 + pid % 100, (pid // 100) % 250
    rig_ip = f"10.{a}.{b}.1"
    tmp = Path(tempfile.mkdtemp(prefix="fsd-bench-remote-"))
    made: list[str] = []
    procs: list[subprocess.Popen[bytes]] = []
    env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
    env.pop("FSD_CREDENTIALS", None)
    env["FSD_ROUTER_COUNT_DENIED"] = "1" if count_denied else "0"
    try:
        for ns in (rig, remote):
            ip("netns", "add", ns)
            made.append(ns)
            ip("-n", ns, "link", "set", "lo", "up")
        ip("link", "add", f"br{pid}"[:15], "netns", rig, "type", "veth", "peer", "name", f"bm{pid}"[:15],
           "netns", remote)
        ip("-n", rig, "addr", "add", f"{rig_ip}/30", "dev", f"br{pid}"[:15])
        ip("-n", remote, "addr", "add", f"10.{a}.{b}.2/30", "dev", f"bm{pid}"[:15])
        ip("-n", rig, "link", "set", f"br{pid}"[:15], "up")
        ip("-n", remote, "link", "set", f"bm{pid}"[:15], "up")

        shutil.copy(REPO / "deploy" / "router" / "router-acl.json5", tmp / "router-acl.json5")
        (tmp / "users.txt").write_text("fsd-service:bench-svc\nfsd-monitor:bench-mon\n")
        (tmp / "service.yaml").write_text("user: fsd-service\npassword: bench-svc\n")
        (tmp / "monitor.yaml").write_text("user: fsd-monitor\npassword: bench-mon\n")
        port = free_port()
        (tmp / "rig.yaml").write_text(
            f"session: bench\ndata_dir: {tmp / 'data'}\nzenoh:\n  router: tcp/127.0.0.1:{port}\n"
            f"  listen: [tcp/{rig_ip}:{port}]\n  lease_ms: 1000\n  router_config: router-acl.json5\n"
            f"  credentials: service.yaml\nsensors:\n  drill: {{address: 127.0.0.1:{free_port(socket.SOCK_DGRAM)}, "
            f"http_port: {free_port()}, rate_hz: {rate}}}\nsimulator:\n  seed: 1\n")
        endpoint = f"tcp/{rig_ip}:{port}"

        def run_in(ns: str, *cmd: str, **kw: object) -> subprocess.Popen[bytes]:
            p = subprocess.Popen(["ip", "netns", "exec", ns, *cmd], env=env, cwd=tmp, **kw)  # type: ignore[call-overload]
            procs.append(p)
            return p

        fsd = [sys.executable, "-m", "fsd_common.cli", "--log-level", "WARNING", "run"]
        log = open(tmp / "rig.log", "wb")  # noqa: SIM115 (closed below)
        router = run_in(rig, *fsd, "router", "-c", "rig.yaml", stdout=log, stderr=log)
        time.sleep(1.0)
        for svc in (("simulator",), ("netft-bridge", "--name", "drill"), ("compensator",)):
            run_in(rig, *fsd, *svc, "-c", "rig.yaml", stdout=log, stderr=log)
        sub = run_in(remote, sys.executable, "-c", REMOTE_SUB, endpoint, str(tmp / "monitor.yaml"), str(seconds),
                     stdout=subprocess.PIPE)
        assert sub.stdout is not None
        if sub.stdout.readline().strip() != b"ready":
            print("remote subscriber did not start", file=sys.stderr)
            return 1
        run_in(rig, sys.executable, "-c", BARE_PUB, f"tcp/127.0.0.1:{port}", str(tmp / "service.yaml"), str(rate),
               str(seconds + 40))
        print(f"measuring {seconds:g} s at {rate:g} Hz over veth {rig} <-> {remote} "
              f"(router counts denials: {count_denied}) ...", flush=True)
        time.sleep(2.0)
        cpu0, t0 = cpu_seconds(router.pid), time.monotonic()
        line = sub.stdout.readline()
        router_cpu = (cpu_seconds(router.pid) - cpu0) / (time.monotonic() - t0)
        sub.wait(30)
        res = json.loads(line)
        print(f"tip end to end (drill stamp -> remote): {pct(res['tip'])}")
        print(f"tip router hop (publish -> remote):     {pct(res['hop'])}")
        print(f"bare zenoh put -> remote, same link:    {pct(res['bare'])}")
        print(f"router CPU: {router_cpu * 100:.0f} % of a core")
        log.close()
        return 0
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(5)
                except subprocess.TimeoutExpired:
                    p.kill()
        for ns in reversed(made):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rate", type=float, default=1000.0, help="drill (and bare) rate, Hz")
    ap.add_argument("--seconds", type=float, default=8.0, help="measurement window")
    ap.add_argument("--no-count-denied", action="store_true", help="router without ACL-denial counting")
    a = ap.parse_args()
    sys.exit(main(a.rate, a.seconds, not a.no_count_denied))
