"""Recorder benchmark: three F/T sensors at 7000 Hz plus the robot at 1 kHz into one trial.

One run on this machine measures:
  - lost records per stream (seq gaps in the file + queue overflow; goal 0)
  - bytes per sample in the trial file
  - recorder CPU share (utime+stime of the recorder process / wall time, while recording)
  - the same messages through a bare mcap Writer loop (json payloads, zstd, 1 s chunks) in this
    process: CPU per message and bytes per sample, and the recorder/bare ratios

The router and the recorder run as their own processes (`fsd run ...`); the streams come from
advanced publishers in this process, exactly as the bridges publish them.

    python benchmarks/recorder.py [--seconds 60] [--rate 7000] [--robot-rate 1000]
"""

from __future__ import annotations

import argparse
import io
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import cpu_seconds, free_port  # noqa: E402
from fsd_common.config import load_config  # noqa: E402
from fsd_common.control import call  # noqa: E402
from fsd_common.errors import ControlError  # noqa: E402
from fsd_common.keys import Keys  # noqa: E402
from fsd_common.trialfile import trial_summary  # noqa: E402
from fsd_common.zsession import open_session  # noqa: E402
from services.recorder.testing import Feeder  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SENSORS = ("drill", "wrist", "phantom")






def wait_for(pred, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(0.05)
    raise SystemExit(f"timed out waiting for {what}")


def spawn(args: list[str]) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-m", "fsd_common.cli", "--log-level", "WARNING", *args],
                            cwd=ROOT, env=env)


def bare_writer(trial_path: Path, total: int) -> dict[str, float]:
    """The same kind of messages through a bare mcap Writer loop (json.dumps + add_message, zstd, 1 s
    chunks): the first 100k messages of the trial, decoded to dicts up front and cycled up to
    `total`, so memory stays bounded; only the loop's CPU time is counted."""
    from mcap.records import Channel, Schema
    from mcap.records import Message as McapMessage
    from mcap.writer import CompressionType, Writer

    from fsd_common.trialfile import iter_records

    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    rows: list[tuple[int, int, dict]] = []
    for rec in iter_records(trial_path):
        if isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            channels[rec.id] = rec
        elif isinstance(rec, McapMessage):
            rows.append((rec.channel_id, rec.log_time, json.loads(rec.data)))
            if len(rows) >= 100_000:
                break
    buf = io.BytesIO()
    w = Writer(buf, compression=CompressionType.ZSTD)
    w.start("fsd", "bare")
    sid = {i: w.register_schema(sc.name, sc.encoding, sc.data) for i, sc in schemas.items()}
    cid = {i: w.register_channel(ch.topic, ch.message_encoding, sid[ch.schema_id]) for i, ch in channels.items()}
    dumps = json.JSONEncoder(separators=(",", ":"), allow_nan=False).encode
    span = rows[-1][1] - rows[0][1] + 1
    c0 = time.process_time()
    n = 0
    next_flush = rows[0][1] + 1_000_000_000
    while n < total:
        shift = (n // len(rows)) * span
        for ch, lt, d in rows:
            t = lt + shift
            w.add_message(cid[ch], t, dumps(d).encode(), t)
            if t >= next_flush:
                w.flush()
                next_flush = t + 1_000_000_000
            n += 1
            if n >= total:
                break
    w.finish()
    cpu = time.process_time() - c0
    return {"messages": n, "cpu_s": cpu, "us_per_msg": cpu / max(1, n) * 1e6,
            "bytes_per_sample": len(buf.getvalue()) / max(1, n)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=7000.0, help="F/T rate per sensor, Hz")
    ap.add_argument("--robot-rate", type=float, default=1000.0)
    ap.add_argument("--keep", action="store_true", help="keep the data directory")
    a = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="fsd-bench-rec-"))
    lines = ["session: bench", f"data_dir: {tmp / 'data'}", "zenoh:", f"  router: tcp/127.0.0.1:{free_port()}",
             "  lease_ms: 3000", "sensors:"]
    for s in SENSORS:
        lines += [f"  {s}:", f"    address: 127.0.0.1:{free_port()}", f"    rate_hz: {a.rate}"]
    lines += ["robot:", "  adapter: udp", f"  address: 127.0.0.1:{free_port()}", f"  rate_hz: {a.robot_rate}",
              "recorder:", "  pretrigger_s: 2.0", "  postroll_s: 0.5", "  reserve_mb: 100"]
    cfg_path = tmp / "bench.yaml"
    cfg_path.write_text("\n".join(lines) + "\n")
    cfg = load_config(cfg_path)
    keys = Keys(cfg.session)
    procs = [spawn(["run", "router", "-c", str(cfg_path)])]
    feeder = None
    try:
        time.sleep(0.5)
        procs.append(spawn(["run", "recorder", "-c", str(cfg_path)]))
        rec_pid = procs[-1].pid
        feeder = Feeder(cfg, {s: a.rate for s in SENSORS}, robot_hz=a.robot_rate, name="bench",
                        batch_s=0.001).start()
        with open_session(cfg) as s:
            def status():
                try:
                    return call(s, keys, "recorder", "status", timeout_s=2.0)
                except ControlError:
                    return None
            wait_for(status, 60, "the recorder")
            wait_for(lambda: (st := status()) and all(
                st["streams"].get(f"/{n}/measured_cf", {}).get("received", 0) > 3 * a.rate for n in SENSORS),
                60, "streams flowing for the pre-trigger")
            idle_c0, idle_t0 = cpu_seconds(rec_pid), time.monotonic()
            time.sleep(1.0)
            idle_share = (cpu_seconds(rec_pid) - idle_c0) / (time.monotonic() - idle_t0)
            call(s, keys, "recorder", "start", {"label": "bench", "force": True})
            c0, t0 = cpu_seconds(rec_pid), time.monotonic()
            fed0 = dict(feeder.counts)
            time.sleep(a.seconds)
            fed1 = dict(feeder.counts)
            call(s, keys, "recorder", "stop", {"outcome": "benchmark"})
            st = wait_for(lambda: (x := status()) and x["state"] == "idle" and x, 120, "the trial to finish")
            c1, t1 = cpu_seconds(rec_pid), time.monotonic()
        path = Path(st["last"]["path"])
    finally:
        if feeder is not None:
            feeder.close()
        for p in reversed(procs):
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()

    meta, counts = trial_summary(path)
    end = meta["trial_end"]
    streams = json.loads(end["streams"])
    size = path.stat().st_size
    data_msgs = sum(counts[f"/{n}/measured_cf"] for n in SENSORS) + counts["/robot/measured_js"]
    total_msgs = sum(counts.values())
    share = (c1 - c0) / (t1 - t0)
    print(f"recorder benchmark: {len(SENSORS)} sensors x {a.rate:g} Hz + robot {a.robot_rate:g} Hz, "
          f"{a.seconds:g} s trial (+2 s pre-trigger, 0.5 s post-roll)")
    print(f"  trial file: {path} ({size / 1e6:.2f} MB, {total_msgs} messages, status {st['last']['status']})")
    lost_total = 0
    for n in [*SENSORS, "robot"]:
        topic = f"/{n}/measured_cf" if n != "robot" else "/robot/measured_js"
        sm = streams[topic]
        published = fed1[n] - fed0[n]
        lost_total += sm["lost"] + sm["overflow"]
        print(f"  {topic:22s} recorded {sm['count']:8d}  rate {sm['rate_hz']:8.1f} Hz  lost {sm['lost']}  "
              f"overflow {sm['overflow']}  malformed {sm['malformed']}  (published {published} in the "
              f"{a.seconds:g} s window)")
    print(f"  lost records: {lost_total} (queue overflow total {end['overflow']}, zenoh misses "
          f"{end['zenoh_missed']})")
    print(f"  bytes per sample: {size / total_msgs:.1f} (data streams only: {size / data_msgs:.1f})")
    print(f"  recorder CPU share while recording: {share * 100:.1f} % of one core "
          f"({(c1 - c0) / total_msgs * 1e6:.1f} us per message; idle with live streams {idle_share * 100:.1f} %)")
    bare = bare_writer(path, total_msgs)
    print(f"  bare mcap writer loop (same {bare['messages']} messages, json + zstd, 1 s chunks): "
          f"{bare['us_per_msg']:.1f} us per message, {bare['bytes_per_sample']:.1f} bytes per sample; "
          f"its CPU share at this rate would be "
          f"{bare['us_per_msg'] * total_msgs / (t1 - t0) / 1e4:.1f} %")
    print(f"  ratios recorder/bare: CPU per message {((c1 - c0) / total_msgs * 1e6) / bare['us_per_msg']:.2f}x, "
          f"bytes per sample {(size / total_msgs) / bare['bytes_per_sample']:.2f}x")
    if not a.keep:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
    return 0 if lost_total == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
