"""Soak benchmark: the whole session recording trials back to back for H simulated hours.

    python benchmarks/soak.py --hours 4 --speed 8 [--trial-s 20] [--gap-s 5] [--out DIR] [--json]

It brings up the session `fsd demo` uses (simulated rig on free loopback ports: router,
simulator, three Net F/T bridges, robot bridge, compensator with a calibration artifact in force,
recorder) through the launcher, plus `fsd dashboard` as its own process, and records `egg-point`
trials (every sensor and the robot required) back to back through the recorder's control
queryable, as `fsd trial start --force` / `fsd trial stop` do (forced: on a loaded host the
pre-flight may find a stream below rate; the trial is recorded anyway and its status says how it
went, and the script counts those starts). Every simulated hour it
prints, per service process, RSS (/proc/PID/status VmRSS) and open file handles (/proc/PID/fd);
the catalog (rows, bytes); the tip latency p99 of that hour (the compensator's own `latency_ns`,
publish time minus the drill stamp, of every tip this script received); and the trials of the
hour by status with their lost records (the catalog's `lost`: sequence gaps in the files plus what
the bridges themselves lost).

What is accelerated, and what is not (be careful quoting it):
- The rig cannot run faster than real time: every stream runs at its real rate all the time.
- `--speed S` shortens the trials and the pauses between them: a trial is `trial_s / S` seconds
  and the pause `gap_s / S`, so a simulated hour (3600 s of 20 s trials 5 s apart = 144 trials)
  takes 3600 / S s of wall time and has the real hour's number of trials, files, catalog rows,
  starts and stops, each S times shorter. What scales with the number of trials (files opened and
  closed, catalog rows, per-trial state, file handles) is a real hour's; what scales with the data
  (bytes written, messages through the services) is 1/S of a real hour's, wall time for wall time
  it is the real rate. So "4 simulated hours at speed 8" = 576 trials of 2.5 s in 30 min of wall
  time, with 30 min of real-rate streaming.
- Tip latency and RSS are measured over wall time; a memory growth per message would show S times
  less per simulated hour than in a real one (per wall hour it is the real growth).

It ends with the hour-1 to last-hour comparison the issue asks for (RSS within +10 %, 0 lost,
tip latency p99 within 1.2x) and exits 1 when one fails.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import child_env, free_port, machine_busy, stop_processes  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
LABEL = "egg-point"  # requires every sensor and the robot (the pre-flight and the gaps/overload rules)


def proc_figures(pid: int) -> tuple[int, int]:
    """(RSS in kB, open file descriptors) of a process; (-1, -1) when it is gone."""
    try:
        rss = next(int(line.split()[1]) for line in Path(f"/proc/{pid}/status").read_text().splitlines()
                   if line.startswith("VmRSS:"))
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except (OSError, StopIteration, ValueError):
        return -1, -1
    return rss, fds


def p99(values: list[int]) -> float:
    if not values:
        return float("nan")
    v = sorted(values)
    return v[min(len(v) - 1, int(0.99 * len(v)))] / 1e6


class TipLatency:
    """Every tip's `latency_ns` (publish minus drill stamp) since the last take."""

    def __init__(self, session: Any, key: str) -> None:
        from fsd_common.messages import TipForce

        self._cls = TipForce
        self._lock = threading.Lock()
        self._vals: list[int] = []
        self.n = 0
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: Any) -> None:
        try:
            msgs = self._cls.decode_many(sample.payload.to_bytes())
        except Exception:
            return
        with self._lock:
            self._vals.extend(m.latency_ns for m in msgs)
            self.n += len(msgs)

    def take(self) -> list[int]:
        with self._lock:
            out, self._vals = self._vals, []
        return out

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._sub.undeclare()


def write_session(data_dir: Path, seed: int) -> Path:
    from fsd_common.calibration.artifact import Artifact, save_artifact
    from services.analysis.demo import SESSION, session_yaml
    from services.calibration.synthetic import toy_artifact

    config = data_dir / "soak-session.yaml"
    config.write_text(session_yaml(data_dir, seed))
    art, _ = toy_artifact(hand="mlp", seed=seed)  # a full pipeline in force (tool weight + hand model)
    assert isinstance(art, Artifact)
    target = data_dir / SESSION / "calibration" / "current.fsdcal"
    target.parent.mkdir(parents=True, exist_ok=True)
    save_artifact(art, target)
    return config


def catalog_figures(data_dir: Path, since_ns: int) -> dict[str, Any]:
    from fsd_common.catalog import Catalog

    db = data_dir / "catalog.sqlite"
    with Catalog(data_dir) as cat:
        rows = cat.list()
    hour = [r for r in rows if r["start_ns"] >= since_ns]
    by_status: dict[str, int] = {}
    for r in hour:
        by_status[r["status"]] = by_status.get(r["status"], 0) + 1
    return {"rows": len(rows), "bytes": db.stat().st_size if db.exists() else 0,
            "hour_trials": len(hour), "hour_status": by_status, "hour_lost": sum(int(r["lost"]) for r in hour),
            "hour_messages": sum(int(r["messages"]) for r in hour),
            "hour_overloaded_reasons": [r["reason"] for r in hour if r["status"] == "overloaded"][:3]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--hours", type=float, default=4.0, help="simulated hours (default 4)")
    ap.add_argument("--speed", type=float, default=8.0, help="trials and pauses this many times shorter (default 8)")
    ap.add_argument("--trial-s", type=float, default=20.0, help="a real trial's length (default 20 s)")
    ap.add_argument("--gap-s", type=float, default=5.0, help="a real pause between trials (default 5 s)")
    ap.add_argument("--out", type=Path, default=None, help="data directory (default: a temporary one, removed)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None, help="also write the figures to this file")
    ap.add_argument("--trials", type=int, default=0,
                    help="record this many trials instead of --hours, printing each one's status and reason")
    ap.add_argument("--hogs", type=int, default=0,
                    help="run this many CPU hogs (python -c 'while True: pass') beside the session")
    args = ap.parse_args(argv)

    from fsd_common.config import load_config
    from fsd_common.control import call
    from fsd_common.errors import ControlError
    from fsd_common.keys import Keys
    from fsd_common.zsession import open_session
    from services.analysis.demo import _stop
    from services.launcher import Launcher

    tmp = None
    if args.out is None:
        tmp = tempfile.TemporaryDirectory(prefix="fsd-soak-")
        data_dir = Path(tmp.name)
    else:
        data_dir = args.out.resolve()
        data_dir.mkdir(parents=True, exist_ok=True)
    config = write_session(data_dir, args.seed)
    cfg = load_config(config)
    keys = Keys(cfg.session)
    trial_wall = args.trial_s / args.speed
    gap_wall = args.gap_s / args.speed
    hour_wall = 3600.0 / args.speed
    print(f"soak: {args.hours:g} simulated h at speed {args.speed:g}: trials of {trial_wall:.2f} s every "
          f"{trial_wall + gap_wall:.2f} s ({3600 / (args.trial_s + args.gap_s):.0f} per simulated hour), "
          f"{args.hours * hour_wall / 60:.1f} min of wall time; data in {data_dir}", flush=True)

    stopping = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stopping.set())

    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.hogs)]
    if hogs:
        print(f"soak: {len(hogs)} CPU hog(s) running beside the session (pids {[h.pid for h in hogs]})", flush=True)
    up = Launcher(str(config), quiet=True)
    dash_port = free_port()
    dash: subprocess.Popen[bytes] | None = None
    hours: list[dict[str, Any]] = []
    failures: list[str] = []
    try:
        up.start()
        up.wait_alive(timeout=60.0)
        dash = subprocess.Popen([sys.executable, "-m", "services.main", "dashboard", "--config", str(config),
                                 "--port", str(dash_port)], cwd=ROOT, env=child_env(),
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        with open_session(cfg) as zs:
            tips = TipLatency(zs, keys.tip)
            # the streams at rate (the pre-flight would refuse a start before)
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                try:
                    call(zs, keys, "recorder", "start", {"label": LABEL}, timeout_s=8.0)
                    call(zs, keys, "recorder", "stop", {"outcome": "warm-up"}, timeout_s=8.0)
                    break
                except ControlError:
                    time.sleep(1.0)
            else:
                raise SystemExit("soak: the recorder refused every start for 60 s (streams not up?)")
            time.sleep(2.0)
            tips.take()
            t0 = time.monotonic()
            n_trials = 0
            refused = 0
            forced = 0  # starts whose pre-flight failed (a stream below rate): recorded anyway, as a lab would

            def finished() -> dict[str, Any]:
                """The last trial's outcome, once the recorder is idle again (post-roll over)."""
                end = time.monotonic() + 15
                st: dict[str, Any] = {}
                while time.monotonic() < end:
                    st = call(zs, keys, "recorder", "status", timeout_s=8.0)
                    if st.get("state") == "idle":
                        break
                    time.sleep(0.05)
                return st.get("last") or {}

            for i in range(args.trials):
                if stopping.is_set():
                    break
                r = call(zs, keys, "recorder", "start", {"label": LABEL, "operator": "soak", "force": True},
                         timeout_s=8.0)
                for w in r.get("warnings") or []:
                    print(f"soak: pre-flight (forced): {w}", flush=True)
                stopping.wait(trial_wall)
                call(zs, keys, "recorder", "stop", {"outcome": "ok"}, timeout_s=8.0)
                last = finished()
                print(f"trial {i + 1}: {last.get('trial')} {last.get('status')}"
                      + (f" ({last.get('reason')})" if last.get("reason") else ""), flush=True)
                n_trials += 1
                stopping.wait(gap_wall)
            busy0 = machine_busy()
            for h in range(1, 0 if args.trials else int(round(args.hours)) + 1):
                hour_start_ns = time.time_ns()
                hour_end = t0 + h * hour_wall
                while time.monotonic() < hour_end and not stopping.is_set():
                    try:
                        r = call(zs, keys, "recorder", "start", {"label": LABEL, "operator": "soak", "force": True},
                                 timeout_s=8.0)
                        forced += bool(r.get("warnings"))
                    except ControlError as exc:
                        refused += 1
                        print(f"soak: start refused: {exc}", flush=True)
                        time.sleep(gap_wall)
                        continue
                    stopping.wait(trial_wall)
                    try:
                        call(zs, keys, "recorder", "stop", {"outcome": "ok"}, timeout_s=8.0)
                    except ControlError as exc:
                        print(f"soak: stop: {exc}", flush=True)
                    n_trials += 1
                    stopping.wait(gap_wall)
                if stopping.is_set():
                    break
                finished()  # the hour's last trial finished and in the catalog
                lat = tips.take()
                busy1 = machine_busy()  # how busy the whole host was this hour (the session and all else)
                host_busy = (busy1[0] - busy0[0]) / max(1e-9, busy1[1] - busy0[1])
                busy0 = busy1
                procs = {c.spec.label: c.proc.pid for c in up.children if c.proc is not None}
                if dash is not None:
                    procs["dashboard"] = dash.pid
                per = {name: proc_figures(pid) for name, pid in procs.items()}
                cat = catalog_figures(data_dir, hour_start_ns)
                row = {"hour": h, "wall_s": round(time.monotonic() - t0, 1), "trials_total": n_trials,
                       "refused": refused, "forced": forced, "tip_n": len(lat),
                       "host_busy_pct": round(100 * host_busy, 1), "host_load1": round(os.getloadavg()[0], 2), "tip_latency_p99_ms": round(p99(lat), 2),
                       "rss_kb": {k: v[0] for k, v in per.items()}, "fds": {k: v[1] for k, v in per.items()},
                       "restarts": up.restarts(), **cat}
                hours.append(row)
                print(f"\n== simulated hour {h} (wall {row['wall_s']:.0f} s): {cat['hour_trials']} trials "
                      f"{cat['hour_status']}, lost {cat['hour_lost']}, catalog {cat['rows']} rows "
                      f"{cat['bytes'] / 1e3:.0f} kB, tip latency p99 {row['tip_latency_p99_ms']:.1f} ms "
                      f"({len(lat)} tips), forced starts {forced}, refused {refused}; host {row['host_busy_pct']:.0f} % busy, "
                      f"load {row['host_load1']:.1f}", flush=True)
                for name in sorted(per):
                    print(f"   {name:24} RSS {per[name][0] / 1024:7.1f} MB   fds {per[name][1]:4d}", flush=True)
                for reason in cat["hour_overloaded_reasons"]:
                    print(f"   overloaded: {reason}", flush=True)
            tips.close()
    finally:
        if dash is not None:
            stop_processes([dash])
        _stop(up)
        stop_processes(hogs)

    if len(hours) >= 2:
        first, last = hours[0], hours[-1]
        print(f"\nhour 1 -> hour {last['hour']}:")
        for name in sorted(first["rss_kb"]):
            a, b = first["rss_kb"][name], last["rss_kb"].get(name, -1)
            ratio = b / a if a > 0 and b > 0 else float("nan")
            fa, fb = first["fds"][name], last["fds"].get(name, -1)
            print(f"   {name:24} RSS {a / 1024:7.1f} -> {b / 1024:7.1f} MB ({(ratio - 1) * 100:+.1f} %)  "
                  f"fds {fa} -> {fb}")
            if not ratio <= 1.10:
                failures.append(f"{name} RSS {(ratio - 1) * 100:+.1f} % (> +10 %)")
        lat_ratio = last["tip_latency_p99_ms"] / first["tip_latency_p99_ms"]
        print(f"   tip latency p99 {first['tip_latency_p99_ms']:.1f} -> {last['tip_latency_p99_ms']:.1f} ms "
              f"({lat_ratio:.2f}x)")
        if not lat_ratio <= 1.2:
            failures.append(f"tip latency p99 {lat_ratio:.2f}x hour 1 (> 1.2x)")
    lost = sum(h["hour_lost"] for h in hours)
    print(f"   lost records over the run: {lost}; trials {sum(h['hour_trials'] for h in hours)}")
    if lost:
        failures.append(f"{lost} lost records")
    if args.json is not None:
        args.json.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "hours": hours,
                                         "failures": failures}, indent=1))
    if tmp is not None:
        tmp.cleanup()
    print("PASS" if not failures else "FAIL: " + "; ".join(failures))
    return 0 if not failures else 1


if __name__ == "__main__":
    raise SystemExit(main())
