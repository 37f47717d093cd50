"""Export speed (issue 29 item 10): `fsd export` of a 10 s trial to csv, parquet and .mat, next to
a bare baseline that writes the same tables with the library alone.

    python benchmarks/export.py [--trial FILE] [--seconds 10] [--runs 5]

Without --trial it records one: the session `fsd demo` uses (the simulated rig on free loopback
ports, every service its own process, services.analysis.demo.session_yaml), one trial of
`--seconds` while the egg-path scenario runs, so the file has what a lab trial has (three Net F/T
streams, robot, tip, alarm, health, clock samples, events).

Per format, each run is a fresh `fsd export TRIAL --format F --out DIR` process (what a user
waits for: start, imports, reading the trial, the tables, the files). The baseline is a fresh
process that imports only the writing library and writes the tables fsd exported (read back
beforehand, untimed) the plainest way: pyarrow `pq.write_table` per table, scipy `savemat` of the
same dict, pandas `to_csv` per table. Printed: median and minimum seconds, the baseline's, their
ratio, and how busy the machine was (the goal, <= 2 s for parquet and .mat, is for an idle one).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import ROOT, machine_busy  # noqa: E402

PY = sys.executable
GOAL_S = {"parquet": 2.0, "mat": 2.0}

BARE = r'''
import json, sys, time
t0 = time.perf_counter()
fmt, files, out = sys.argv[1], json.loads(sys.argv[2]), sys.argv[3]
if fmt == "parquet":
    import pyarrow.parquet as pq
    t1 = time.perf_counter()
    tables = [pq.read_table(f) for f in files]
    t2 = time.perf_counter()
    for i, t in enumerate(tables):
        pq.write_table(t, f"{out}/{i}.parquet")
elif fmt == "mat":
    from scipy.io import loadmat, savemat
    t1 = time.perf_counter()
    doc = {k: v for k, v in loadmat(files[0]).items() if not k.startswith("__")}
    t2 = time.perf_counter()
    savemat(f"{out}/bare.mat", doc, long_field_names=True, do_compression=True)
else:
    import pandas as pd
    t1 = time.perf_counter()
    frames = [pd.read_csv(f) for f in files]
    t2 = time.perf_counter()
    for i, f in enumerate(frames):
        f.to_csv(f"{out}/{i}.csv", index=False)
t3 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "write_s": t3 - t2}))
'''


def env() -> dict[str, str]:
    e = dict(os.environ, PYTHONPATH=str(ROOT), FSD_PROGRESS="0")
    e.pop("PYTHONDONTWRITEBYTECODE", None)  # as installed: bytecode cached
    return e


def record_trial(d: Path, seconds: float) -> Path:
    from fsd_common.config import load_config
    from fsd_common.control import call
    from fsd_common.keys import Keys
    from fsd_common.zsession import open_session
    from services.analysis.demo import session_yaml
    from services.launcher import Launcher

    cfg_path = d / "bench-session.yaml"
    cfg_path.write_text(session_yaml(d, 1, "exportbench"))
    cfg = load_config(cfg_path)
    keys = Keys(cfg.session)
    with Launcher(str(cfg_path), quiet=True) as up:
        up.wait_alive(timeout=60)
        with open_session(cfg, timeout_s=5.0) as s:
            deadline = time.monotonic() + 30
            while True:  # the pre-flight wants every stream at rate
                try:
                    r = call(s, keys, "recorder", "start", {"label": "egg-path"}, timeout_s=8.0)
                    break
                except Exception:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.5)
            call(s, keys, "sim", "scenario", {"name": "egg-path", "options": {"path_s": seconds}, "wait": False},
                 timeout_s=10.0)
            time.sleep(seconds)
            call(s, keys, "recorder", "stop", {}, timeout_s=8.0)
            path = Path(r["path"])
            deadline = time.monotonic() + 20
            while not path.exists() and time.monotonic() < deadline:
                time.sleep(0.1)
    if not path.exists():
        raise SystemExit(f"the recorder did not finish {path}")
    return path


def run_export(trial: Path, fmt: str, out: Path) -> tuple[float, list[str]]:
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    r = subprocess.run([PY, "-m", "services.main", "export", str(trial), "--format", fmt, "--out", str(out)],
                       capture_output=True, text=True, env=env(), cwd=ROOT, timeout=300)
    took = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"fsd export --format {fmt}: {r.stderr.strip()}")
    return took, [ln for ln in r.stdout.split() if ln]


def run_bare(fmt: str, files: list[str], out: Path) -> float:
    """Wall time a bare process needs: interpreter start + the library's import + the writes."""
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    t0 = time.perf_counter()
    subprocess.run([PY, "-c", "pass"], env=env(), check=True)
    start = time.perf_counter() - t0
    if fmt == "csv":
        files = [f for f in files if not f.endswith(".columns.csv")]
    r = subprocess.run([PY, "-c", BARE, fmt, json.dumps(files), str(out)], capture_output=True, text=True, env=env(),
                       check=True, timeout=300)
    got = json.loads(r.stdout)
    return start + got["import_s"] + got["write_s"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trial", type=Path, default=None, help="an existing trial file (default: record one)")
    ap.add_argument("--seconds", type=float, default=10.0, help="length of the recorded trial")
    ap.add_argument("--runs", type=int, default=5)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="fsd-exportbench-") as tmp:
        d = Path(tmp)
        trial = a.trial or record_trial(d, a.seconds)
        from fsd_common.trialfile import read_trial

        t = read_trial(trial)
        span = (t.metadata.get("trial_end", {}).get("end_ns", 0) or 0)
        print(f"trial {trial.name}: {sum(t.counts.values())} messages on {len(t.counts)} topics, "
              f"{os.path.getsize(trial) / 1e6:.1f} MB" + (f", {(int(span) - t.start_ns) / 1e9:.1f} s" if span else ""))
        run_export(trial, "csv", d / "warm")  # bytecode caches, page cache
        busy0, total0 = machine_busy()
        rows = []
        for fmt in ("csv", "parquet", "mat"):
            times, files = [], []
            for _ in range(a.runs):
                took, files = run_export(trial, fmt, d / f"out-{fmt}")
                times.append(took)
            bare = [run_bare(fmt, files, d / f"bare-{fmt}") for _ in range(a.runs)]
            rows.append((fmt, times, bare, len(files)))
        busy1, total1 = machine_busy()
    print(f"{a.runs} runs each ({os.cpu_count()} cores; machine busy {100 * (busy1 - busy0) / max(total1 - total0, 1e-9):.0f} % "
          f"meanwhile, load average {os.getloadavg()[0]:.2f})")
    print(f"{'format':<8} {'files':>5} {'fsd export s':>13} {'min s':>7} {'bare s':>8} {'fsd/bare':>9} {'goal':>8}")
    for fmt, times, bare, n in rows:
        med, b = statistics.median(times), statistics.median(bare)
        goal = GOAL_S.get(fmt)
        verdict = "" if goal is None else ("ok" if med <= goal else f"> {goal:g} s")
        print(f"{fmt:<8} {n:>5} {med:13.2f} {min(times):7.2f} {b:8.2f} {med / b:9.1f} {verdict:>8}")
    print("(bare: a fresh process importing only pyarrow / scipy.io / pandas and writing the same tables, "
          "no trial reading, no resampling, no units)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
