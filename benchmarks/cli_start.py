"""CLI start time (issue 29 item 8): `fsd --help`, `fsd trial start`, `fsd info FILE`, each a fresh
process as a user types it, next to a bare `python -c pass` of the same interpreter in the same run.

    python benchmarks/cli_start.py [--runs 7] [--importtime]

- `fsd --help`: build every command's parser and print the help.
- `fsd trial start`: the whole command against a running session (a router and a recorder on free
  ports, started here), up to the recorder's answer: a refusal, since its pre-flight wants a drill
  stream that nobody sends (so no trial file is made). CLI start, a Zenoh session, one query.
- `fsd info FILE`: a 2-point egg-point trial written by `fsd sim record` first.

Each is run once untimed (so Python writes its bytecode caches, as on any install; with
PYTHONDONTWRITEBYTECODE set, as in some sandboxes, every run would compile fsd's sources again),
then `--runs` times; the median and the minimum wall time are printed, the ratio of the median to
the bare interpreter's, and how busy the machine was meanwhile (the goal, <= 0.5 s, is for an
idle machine). `--importtime` adds, per command, the packages that cost most to import
(`python -X importtime`, cumulative, top level).
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.common import ROOT, free_port, machine_busy, stop_processes  # noqa: E402

PY = sys.executable
FSD = [PY, "-m", "services.main"]
GOAL_S = 0.5


def env() -> dict[str, str]:
    e = dict(os.environ, PYTHONPATH=str(ROOT), FSD_LOG_LEVEL="WARNING")
    e.pop("PYTHONDONTWRITEBYTECODE", None)  # a user's install caches bytecode
    return e


def session_file(d: Path) -> Path:
    p = d / "bench.yaml"
    p.write_text(f"""session: clibench
data_dir: {d / 'data'}
zenoh:
  router: tcp/127.0.0.1:{free_port()}
recorder:
  reserve_mb: 1
  required:
    default: [drill]
""")
    return p


def timed(argv: list[str], runs: int, ok: tuple[int, ...] = (0,)) -> list[float]:
    subprocess.run(argv, capture_output=True, env=env(), cwd=ROOT, timeout=120)  # warm: bytecode caches
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        r = subprocess.run(argv, capture_output=True, text=True, env=env(), cwd=ROOT, timeout=120)
        out.append(time.perf_counter() - t0)
        if r.returncode not in ok:
            raise SystemExit(f"{' '.join(argv)} exited {r.returncode}: {r.stderr.strip()[-300:]}")
    return out


HEAVY = ("numpy", "zenoh", "sklearn", "matplotlib", "pandas", "scipy", "pyarrow", "mcap", "msgspec", "yaml",
         "foxglove", "rosbags")


def import_costs(argv: list[str], top: int = 8) -> tuple[list[tuple[str, float]], list[tuple[str, float]]]:
    """One run under `python -X importtime`: the fsd modules with the largest cumulative import
    time (ms; each the first import of it, whoever asked) and the heavy libraries it loaded."""
    r = subprocess.run([PY, "-X", "importtime", *argv[1:]], capture_output=True, text=True, env=env(), cwd=ROOT,
                       timeout=120)
    ours: dict[str, float] = {}
    libs: dict[str, float] = {}
    for line in r.stderr.splitlines():
        m = re.match(r"import time:\s+\d+ \|\s+(\d+) \| ( *)(\S+)", line)
        if not m:
            continue
        name, ms = m.group(3), int(m.group(1)) / 1e3
        if name.count(".") == 1 and name.split(".")[0] in ("fsd_common", "services"):
            ours[name] = max(ours.get(name, 0.0), ms)
        elif name in HEAVY:
            libs[name] = max(libs.get(name, 0.0), ms)
    return (sorted(ours.items(), key=lambda kv: -kv[1])[:top], sorted(libs.items(), key=lambda kv: -kv[1]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--importtime", action="store_true", help="also the costliest imports per command")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="fsd-clibench-") as tmp:
        d = Path(tmp)
        cfg = session_file(d)
        trial = d / "egg-point-001.mcap"
        subprocess.run([*FSD, "sim", "record", "egg-point", "-o", str(trial), "--seed", "1", "--set", "points=2"],
                       check=True, capture_output=True, env=env(), cwd=ROOT, timeout=300)
        procs = [subprocess.Popen([*FSD, "run", "router", "--config", str(cfg)], env=env(), cwd=ROOT,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
        time.sleep(1.0)
        procs.append(subprocess.Popen([*FSD, "run", "recorder", "--config", str(cfg)], env=env(), cwd=ROOT,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        try:
            deadline = time.monotonic() + 60
            while True:  # until the recorder answers (its refusal names the missing drill stream)
                r = subprocess.run([*FSD, "trial", "start", "egg-point", "--config", str(cfg)], capture_output=True,
                                   text=True, env=env(), cwd=ROOT, timeout=60)
                if "drill" in r.stderr or time.monotonic() > deadline:
                    break
                time.sleep(0.5)
            if "drill" not in r.stderr:
                raise SystemExit(f"the recorder did not answer: {r.stderr.strip()}")
            cases = [
                ("python -c pass", [PY, "-c", "pass"], (0,)),
                ("fsd --help", [*FSD, "--help"], (0,)),
                ("fsd trial start (refused by the recorder)", [*FSD, "trial", "start", "egg-point", "--config",
                                                               str(cfg)], (1,)),
                ("fsd info FILE", [*FSD, "info", str(trial)], (0,)),
            ]
            busy0, total0 = machine_busy()
            rows = [(name, timed(argv, a.runs, ok)) for name, argv, ok in cases]
            busy1, total1 = machine_busy()
            costs = {name: import_costs(argv) for name, argv, _ in cases[1:]} if a.importtime else {}
        finally:
            stop_processes(procs)
    base = statistics.median(rows[0][1])
    load = os.getloadavg()[0]
    print(f"CLI start, {a.runs} runs each ({PY}, {os.cpu_count()} cores; machine busy "
          f"{100 * (busy1 - busy0) / max(total1 - total0, 1e-9):.0f} % meanwhile, load average {load:.2f})")
    print(f"{'command':<44} {'median s':>9} {'min s':>7} {'x python -c pass':>17} {'goal':>8}")
    for name, ts in rows:
        med = statistics.median(ts)
        goal = "" if name.startswith("python") else ("ok" if med <= GOAL_S else f"> {GOAL_S:g} s")
        print(f"{name:<44} {med:9.3f} {min(ts):7.3f} {med / base:17.1f} {goal:>8}")
    for name, (ours, libs) in costs.items():
        print(f"\n{name}: costliest imports, cumulative ms (-X importtime, one run)")
        print("  fsd: " + ", ".join(f"{m} {ms:.0f}" for m, ms in ours))
        print("  libraries loaded: " + (", ".join(f"{m} {ms:.0f}" for m, ms in libs) or "none of " + ", ".join(HEAVY)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
