"""`fsd demo --quick` end to end (the README's main command), and Ctrl-C in the middle of it."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.timeout(280)


def _processes_using(path: Path) -> list[str]:
    """Command lines of live processes that mention `path` (the demo's session file)."""
    out = []
    needle = str(path).encode()
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes()
            state = (d / "stat").read_text().split(") ", 1)[1][:1]
        except OSError:
            continue
        if needle in cmd and state != "Z":
            out.append(cmd.replace(b"\0", b" ").decode(errors="replace"))
    return out


def _leftovers(data: Path) -> list[Path]:
    return [p for pat in ("**/*.part", "**/*.tmp", "**/*.recovering") for p in data.glob(pat)]


def _demo(data: Path, *extra: str) -> subprocess.Popen[str]:
    # its own lock directory: a demo session up elsewhere on the machine (a soak run, a user's demo)
    # would refuse this one, rightly, before it starts
    env = dict(os.environ, PYTHONUNBUFFERED="1", XDG_RUNTIME_DIR=str(data.parent / "run"))
    return subprocess.Popen([sys.executable, "-m", "fsd_common.cli", "demo", "--quick", "--data-dir", str(data),
                             *extra], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)


def test_demo_quick_prints_the_table_of_the_files_it_recorded(tmp_path: Path) -> None:
    data = tmp_path / "fsd-demo"
    t0 = time.monotonic()
    p = _demo(data)
    out, _ = p.communicate(timeout=270)
    elapsed = time.monotonic() - t0
    print(out)
    assert p.returncode == 0, out
    assert elapsed < 300
    # progress throughout
    for step in ("starting the session", "recording calib-tool-weight", "fitting the tool-weight",
                 "recording calib-hand-force", "fitting the hand-force", "hot reload", "recording egg-point",
                 "recording egg-path", "recording phantom", "recording freehand", "analysing"):
        assert step in out, step
    # the table next to the paper's numbers, from the files just recorded
    results = json.loads((data / "report" / "results.json").read_text())
    recorded = {p.resolve() for p in (data / "demo").glob("*/*.mcap")}
    assert {Path(t["path"]).resolve() for t in results["trials"]} <= recorded
    labels = {s["label"]: s for s in results["labels"]}
    assert {"egg-point", "egg-path", "phantom", "freehand"} <= set(labels)
    for label, paper in (("egg-point", "41.7 ± 12.2"), ("egg-path", "48.3 ± 13.7"), ("phantom", "76.6 ± 11.4")):
        s = labels[label]["rmse"]
        row = next(line for line in out.splitlines() if line.startswith(label + " "))
        shown = f"{s['mean'] * 1e3:.1f}" + (f" ± {s['sd'] * 1e3:.1f}" if s["n"] > 1 else "")
        assert shown in row and paper in row, row
    for t in results["trials"]:
        assert t["events"] >= 1, t
        if t["label"] != "freehand":
            assert t["calibration"], t  # the pushed artifact produced the tip stream
    m = re.search(r"report: (\S+report\.md)", out)
    assert m and Path(m.group(1)).exists()
    # the table says what it is compared with, and how far the fitted calibration is from the oracle
    assert "simulator's own Gamma model" in out
    ratios = re.findall(r"(egg-point|egg-path|phantom) [\d.]+ / [\d.]+ mN \(([\d.]+)x\)", out)
    assert {k for k, _ in ratios} == {"egg-point", "egg-path", "phantom"}, out
    # (a plausibility check, not the accuracy target: benchmarks/accuracy.py measures that; on a
    # loaded machine the quick demo's calibration has given 3.4x on egg-path)
    assert all(0.5 < float(x) < 6.0 for _, x in ratios), ratios
    # no false force on the approach (issue 15): over each drilling scenario's approach (its start
    # to its first contact, by the simulator's truth) no tip sample above 50 mN (the fast approaches
    # used to read 1.6-2 N, then 60-170 mN while the hand-force model was linear); over every sample
    # without contact, far from that 1.6 N. The hand-force model must also cover the drilling
    # wrenches and poses: before the scenario spread its poses every drilling sample was outside
    # its domain, and before the mirrored, axis-cycling pushes 22-76 % of a phantom approach.
    from fsd_common.calibration.artifact import load_artifact
    from fsd_common.trialfile import read_trial

    # which hand-force model the demo chose: said with any failure below (once, 1 in 5 clean-clone
    # runs, the phantom scenario was 82 % outside its domain and its approach read 110 mN)
    hand = load_artifact(data / "demo" / "calibration" / "current.fsdcal").info()["models"].get("hand_force")
    print(f"hand-force model in force: {hand}")
    for label in ("egg-point", "egg-path", "phantom"):
        t = read_trial(sorted((data / "demo").glob(f"*/{label}-001.mcap"))[0])
        tip, truth, drill = (t.arrays(x, times=False) for x in ("/tip/measured_cf", "/sim/truth", "/drill/measured_cf"))
        rdt = dict(zip(drill["seq"].tolist(), drill["rdt_seq"].tolist(), strict=True))
        at = {r: i for i, r in enumerate(truth["rdt_seq"].tolist())}
        final = str(tip["calibration"][-1])
        rows = [(j, at[rdt[s]]) for j, s in enumerate(tip["seq"].tolist())
                if str(tip["calibration"][j]) == final and rdt.get(s, -1) in at]
        mag = np.array([float(tip["magnitude"][j]) for j, _ in rows])
        contact = np.array([bool(truth["contact"][i]) for _, i in rows])
        inside = np.array([str(truth["scenario"][i]) == label for _, i in rows])
        start, first = int(np.argmax(inside)), int(np.argmax(inside & contact))
        outside = np.array(["hand-outside-domain" in list(tip["flags"][j]) for j, _ in rows])
        free = mag[~contact]
        print(f"{label}: largest tip force on the approach {mag[start:first].max() * 1e3:.0f} mN over "
              f"{first - start} samples, without contact {free.max() * 1e3:.0f} mN over {free.size}; "
              f"hand outside the domain in {outside[inside].mean():.0%} of the scenario")
        assert first - start > 50 and free.size > 50
        assert mag[start:first].max() <= 0.050, (label, mag[start:first].max(), outside[inside].mean(), hand)
        assert free.max() < 0.8, (label, free.max(), hand)
        assert outside[inside].mean() < 0.5, (label, outside[inside].mean(), hand)
    # force-limited drilling (issue 27): egg-point with the limit off and on side by side; with the
    # limit on, the top-100 force (phantom sensor) stays below limit_n and the true tip force is held
    from services.analysis.demo import FORCE_LIMIT, LIMITED

    assert "force-limited drilling, egg-point" in out, out
    table = {m.group(1): tuple(float(x) for x in m.group(2, 3, 4, 5)) for m in re.finditer(
        r"^  (limit off|limit on \([\d.]+ N\))\s+(\d+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)$", out, re.M)}
    on_row = f"limit on ({FORCE_LIMIT['limit_n']:.2f} N)"
    assert set(table) == {"limit off", on_row}, out
    _, top_on, max_on, true_on = table[on_row]
    _, top_off, max_off, true_off = table["limit off"]
    assert top_on < FORCE_LIMIT["limit_n"], table
    assert top_off > FORCE_LIMIT["limit_n"], table  # the wall bites on this seed's egg points
    assert true_on < true_off and max_on < max_off, table
    assert sorted((data / "demo").glob(f"*/{LIMITED}-001.mcap"))
    # `fsd info` on a demo trial: the configured rates within 1 % and the trial's true duration
    egg = sorted((data / "demo").glob("*/egg-point-001.mcap"))[0]
    info_run = subprocess.run([sys.executable, "-m", "fsd_common.cli", "info", str(egg), "--json"],
                              capture_output=True, text=True, timeout=60)
    assert info_run.returncode == 0, info_run.stderr
    info = json.loads(info_run.stdout)
    import yaml

    session = yaml.safe_load((data / "demo-session.yaml").read_text())
    for sensor, spec in session["sensors"].items():
        rate = info["topics"][f"/{sensor}/measured_cf"]["rate_hz"]
        assert abs(rate - spec["rate_hz"]) <= 0.01 * spec["rate_hz"], (sensor, rate)
    assert abs(info["topics"]["/robot/measured_js"]["rate_hz"] - session["robot"]["rate_hz"]) <= \
        0.01 * session["robot"]["rate_hz"]
    assert info["duration_s"] == pytest.approx((info["stop_ns"] - info["start_ns"]) / 1e9, abs=1e-3)
    pre, post = float(session["recorder"]["pretrigger_s"]), float(session["recorder"]["postroll_s"])
    # the file spans the pre-trigger, the trial and the post-roll: no stale clock round before it
    assert info["first_ns"] >= info["start_ns"] - int(pre * 1e9)  # integers: ns since 1970 overflow float precision
    assert info["file_span_s"] <= info["duration_s"] + pre + post + 0.1
    assert not _leftovers(data)
    assert not _processes_using(data / "demo-session.yaml")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_demo_interrupted_leaves_no_process_and_no_partial_file(tmp_path: Path, sig: int) -> None:
    data = tmp_path / "fsd-demo"
    p = _demo(data)
    lines: list[str] = []
    assert p.stdout is not None
    deadline = time.monotonic() + 120
    for line in p.stdout:
        lines.append(line)
        if "recording calib-tool-weight 1/" in line:
            break
        assert time.monotonic() < deadline, "".join(lines)
    time.sleep(1.5)  # inside the trial and the scenario
    p.send_signal(sig)
    rest, _ = p.communicate(timeout=60)
    out = "".join(lines) + rest
    assert p.returncode == 130, out
    assert "interrupted" in out
    assert not _processes_using(data / "demo-session.yaml"), out
    assert not _leftovers(data), out


def test_an_interrupt_lost_in_a_finalizer_still_stops_the_demo(tmp_path: Path, monkeypatch) -> None:
    """Seen once in a full test run: Ctrl-C 1.5 s into a trial and the demo recorded on. Python drops
    a KeyboardInterrupt raised while it runs a finalizer (reported as unraisable); the handler also
    sets the demo's flag, which its loops look at."""
    import gc
    import os

    from services.analysis.demo import Demo, _signals_as_interrupt

    demo = Demo(tmp_path, quick=True, seed=1, out=sys.stdout)
    previous = _signals_as_interrupt(demo.interrupted)
    try:
        class Finalized:
            def __del__(self) -> None:
                os.kill(os.getpid(), signal.SIGINT)  # the handler runs here, inside the finalizer
                time.sleep(0.01)

        dropped: list[type] = []
        monkeypatch.setattr(sys, "unraisablehook", lambda u: dropped.append(u.exc_type))
        x = Finalized()
        x.self = x  # collected by the GC, not by refcounting  # type: ignore[attr-defined]
        del x
        gc.collect()
        assert dropped == [KeyboardInterrupt]  # Python did drop it: what the flag is there for
        assert demo.interrupted.is_set()
        with pytest.raises(KeyboardInterrupt):
            demo.check_interrupt()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def test_a_second_demo_of_a_session_already_up_is_refused_before_anything_starts(tmp_path: Path) -> None:
    """Issue 29: the refusal comes first, exit 1, before "starting the session" and before the
    running demo's session file could be touched; `--session` gives the second demo its own."""
    from services.launcher import release_session_lock, session_lock_path, take_session_lock

    env = dict(os.environ, PYTHONUNBUFFERED="1", XDG_RUNTIME_DIR=str(tmp_path / "run"))
    old = os.environ.get("XDG_RUNTIME_DIR")
    os.environ["XDG_RUNTIME_DIR"] = env["XDG_RUNTIME_DIR"]
    try:
        lock = take_session_lock("twin", "the first demo")  # what a running `fsd demo --session twin` holds
        assert session_lock_path("twin").parent == tmp_path / "run" / "fsd"
    finally:
        if old is None:
            os.environ.pop("XDG_RUNTIME_DIR")
        else:
            os.environ["XDG_RUNTIME_DIR"] = old
    data = tmp_path / "second"
    try:
        p = subprocess.run([sys.executable, "-m", "fsd_common.cli", "demo", "--quick", "--session", "twin",
                            "--data-dir", str(data)], capture_output=True, text=True, env=env, timeout=60)
    finally:
        release_session_lock(lock)
    assert p.returncode == 1, p.stdout + p.stderr
    assert "refused" in p.stderr and "'twin' is already up" in p.stderr and "the first demo" in p.stderr, p.stderr
    assert "starting" not in p.stdout + p.stderr
    assert not (data / "twin-session.yaml").exists()
    bad = subprocess.run([sys.executable, "-m", "fsd_common.cli", "demo", "--session", "no/slash"],
                         capture_output=True, text=True, env=env, timeout=60)
    assert bad.returncode == 2 and "--session" in bad.stderr, bad.stderr


def test_demo_session_flag_names_the_session_everything_uses(tmp_path: Path, monkeypatch) -> None:
    """`fsd demo --session NAME`: the session file, the lock and the data directory are NAME's; the
    lock is held from before the session file is written until the launcher stops."""
    import io

    import yaml

    import services.launcher as launcher
    from fsd_common.errors import FsdError
    from services.analysis.demo import run_demo

    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "run"))
    seen: dict[str, object] = {}

    class FakeLauncher:  # stands in for the session's processes: the test is about names
        def __init__(self, config: str, *, quiet: bool = False, lock: object = None) -> None:
            seen["session"] = yaml.safe_load(Path(config).read_text())["session"]
            seen["config"] = Path(config)
            seen["lock"] = lock
            with pytest.raises(FsdError, match="'lab-b' is already up"):
                launcher.take_session_lock("lab-b")

        def start(self) -> None:
            raise FsdError("fake launcher: not starting")

        def stop(self) -> None:
            launcher.release_session_lock(seen["lock"])  # type: ignore[arg-type]

    monkeypatch.setattr(launcher, "Launcher", FakeLauncher)
    out = io.StringIO()
    with pytest.raises(FsdError, match="fake launcher"):
        run_demo(tmp_path / "d", quick=True, session="lab-b", out=out)
    assert seen["session"] == "lab-b" and seen["lock"] is not None
    assert seen["config"] == (tmp_path / "d" / "lab-b-session.yaml").resolve()
    cfg = yaml.safe_load(Path(seen["config"]).read_text())  # type: ignore[arg-type]
    assert Path(cfg["compensator"]["artifact"]).parent.parent == (tmp_path / "d" / "lab-b").resolve()
    assert "session 'lab-b'" in out.getvalue()
    launcher.release_session_lock(launcher.take_session_lock("lab-b"))  # free again
