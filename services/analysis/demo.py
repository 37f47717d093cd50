"""`fsd demo`: the paper's experiments end to end on the simulated rig, in one command.

1. write a demo session (`<data_dir>/demo-session.yaml`: simulator, bridges, robot bridge,
   compensator and recorder, every port a free one, so it never collides with `fsd up`);
2. bring it up (`services.launcher.Launcher`: every service its own process);
3. record tool-weight sweeps, fit (`fsd calibrate tool-weight`); record hand-force trials, fit
   (`fsd calibrate hand-force`); push the artifact to the running compensator (hot reload);
4. record egg-point, egg-path, phantom and freehand trials, and egg-point once more with the
   simulated robot's force limit on (the compensator's tip fed back over the udp robot protocol);
5. analyse the files just recorded and print the accuracy table next to the paper's numbers, and
   the egg-point forces with the limit off and on side by side.

Every step goes through the same commands a user types (`fsd trial start`, `fsd sim scenario`,
`fsd trial stop`, `fsd calibrate ...`), run in-process. A command that this installation does not
have yet is skipped with a message saying what is missing, and the rest goes on where it can.

Ctrl-C: the running trial is stopped, every service process is stopped (the launcher sends SIGTERM,
then SIGKILL after 2 s), and half-written files (`*.part`, `*.tmp`) under the data dir are removed.
"""

from __future__ import annotations

import contextlib
import io
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from fsd_common.cli import set_from_signal
from fsd_common.keys import Topics
from fsd_common.ports import free_port

SESSION = "demo"  # the default session name (`fsd demo --session NAME`)
LIMITED = "egg-point-limited"  # the label of the force-limited egg-point trial
# The wall of the force-limited run. The egg's contact levels are drawn from 0.05-0.35 N per point
# (services/simulator/scenarios.py), so with the wall at 0.20 N about half the points push into it
# (at 0.25 N a short run's few points were often all below it); the ramp starts at 0.10 N, so the
# robot slows over 0.1 N of force before it stops: room for the feedback's latency (with
# pose_wait_s the tip is p50 31, p99 97 ms old when the controller hears it; the controller
# extrapolates over that age). The limited run goes at speed 1: at speed 2 the egg's force rises at
# up to 3 N/s, 0.1-0.3 N within that latency, and the top-100 force overshot the wall (0.255 N
# against 0.20 in a quick demo); at speed 1, 0.17-0.18 N in a simulation with those latencies.
# silence_s: a stall of the compensator's host longer than this holds the robot (docs/simulator.md).
FORCE_LIMIT = {"limit_n": 0.20, "warn_n": 0.10, "silence_s": 0.1}


@dataclass(frozen=True)
class Step:
    """Record `count` trials of `label` running simulator scenario `scenario` with `options`."""

    label: str
    scenario: str
    count: int
    options: dict[str, Any] = field(default_factory=dict)


def plan_steps(quick: bool) -> dict[str, list[Step]]:
    """The trials of the demo, grouped by phase. Quick: enough for every figure, in CI time."""
    if quick:
        return {
            "tool-weight": [Step("calib-tool-weight", "tool-weight-sweep", 2, {"grid": 4, "speed": 1.5})],
            "hand-force": [Step("calib-hand-force", "hand-force", 3, {"trials": 1, "pushes": 8, "speed": 2})],
            "drilling": [Step("egg-point", "egg-point", 1, {"points": 9, "speed": 2}),
                         Step(LIMITED, "egg-point", 1, {"points": 4, "speed": 1, "force_limit": FORCE_LIMIT}),
                         Step("egg-path", "egg-path", 1, {"path_s": 6, "speed": 1.5}),
                         Step("phantom", "phantom", 1, {"strokes": 4, "speed": 1.5}),
                         Step("freehand", "freehand", 1, {"points": 4, "speed": 2})],
        }
    return {
        "tool-weight": [Step("calib-tool-weight", "tool-weight-sweep", 2, {"grid": 6, "speed": 2})],
        "hand-force": [Step("calib-hand-force", "hand-force", 3, {"trials": 1, "pushes": 8, "speed": 2})],
        "drilling": [Step("egg-point", "egg-point", 3, {"speed": 1.5}),
                     Step(LIMITED, "egg-point", 1, {"points": 4, "speed": 1, "force_limit": FORCE_LIMIT}),
                     Step("egg-path", "egg-path", 3, {"path_s": 8}),
                     Step("phantom", "phantom", 2, {"strokes": 6, "speed": 1.5}),
                     Step("freehand", "freehand", 2, {"points": 6, "speed": 1.5})],
    }


# --- the session ------------------------------------------------------------------------------------


def session_yaml(data_dir: Path, seed: int, session: str = SESSION) -> str:
    """The demo session: the simulated rig on loopback, every port free, recorder and compensator on."""
    udp = socket.SOCK_DGRAM
    art = data_dir / session / "calibration" / "current.fsdcal"
    return f"""\
# written by `fsd demo`: the simulated rig on free loopback ports (never the defaults of sim.yaml)
session: {session}
data_dir: {data_dir}

zenoh:
  router: tcp/127.0.0.1:{free_port()}
  lease_ms: 3000

sensors:
  drill:
    address: 127.0.0.1:{free_port(udp)}
    http_port: {free_port()}
    rate_hz: 100
  wrist:
    address: 127.0.0.1:{free_port(udp)}
    http_port: {free_port()}
    rate_hz: 200
  phantom:
    address: 127.0.0.1:{free_port(udp)}
    http_port: {free_port()}
    rate_hz: 100

robot:
  adapter: udp
  address: 127.0.0.1:{free_port(udp)}
  rate_hz: 200
  send_tip: true                 # each tip and its alarm to the controller (feedback datagram, docs/robot.md)

simulator:
  seed: {seed}
  scenario: idle
  robot_rate_hz: 200
  profile: realistic             # inertia, drift, burr radius, motor vibration, pose latency (docs/simulator.md)

compensator:
  artifact: {art}
  pose_wait_s: 0.1               # each tip waits (~30 ms) for the robot states around it: no extrapolated approach
                                 # spike, also when a loaded host stalls the robot states 50-80 ms (docs/compensator.md);
                                 # predict_motion (experimental, off) would make it causal once its model holds
  alarm_stale_s: 0.2             # above pose_wait_s: a tip held for its states is late, not missing

recorder:
  pretrigger_s: 1.0
  postroll_s: 0.3
  reserve_mb: 50

{_rig_section()}"""


def _rig_section() -> str:
    """The lab's view of the simulated rig: nominal CAD, 1.5 mm and 1.5 deg off its truth."""
    from services.simulator.cad import nominal_rig, rig_yaml
    from services.simulator.physics import RigParams

    return rig_yaml(nominal_rig(RigParams()))


# --- running commands ----------------------------------------------------------------------------


class StepFailed(Exception):
    """A demo command failed; the message says which and why."""


def available_commands() -> set[str]:
    """Every `fsd` command and `group sub` pair this installation has."""
    import argparse

    from fsd_common.cli import build_parser

    out: set[str] = set()
    for a in build_parser()._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, p in a.choices.items():
                out.add(name)
                for b in p._actions:
                    if isinstance(b, argparse._SubParsersAction):
                        out.update(f"{name} {sub}" for sub in b.choices)
    return out


class _Relay(io.StringIO):
    """A command's stderr, kept (for the error of a failed step) and passed on line by line to
    `to`, indented under the demo's own line: the progress of a minutes-long fit is seen as it runs."""

    def __init__(self, to: IO[str]) -> None:
        super().__init__()
        self.to = to
        self._line = ""

    def write(self, text: str) -> int:
        n = super().write(text)
        self._line += text
        *done, self._line = self._line.split("\n")
        for ln in done:
            with contextlib.suppress(OSError, ValueError):
                print("  " + ln.lstrip("\r"), file=self.to, flush=True)
        return n


class Demo:
    def __init__(self, data_dir: Path, *, quick: bool, seed: int, out: IO[str], session: str = SESSION) -> None:
        self.data_dir = data_dir.resolve()
        self.session = session
        self.lock: IO[str] | None = None  # the session's lock until the launcher takes it over
        self.quick = quick
        self.seed = seed
        self.out = out
        self.t0 = time.monotonic()
        self.config = self.data_dir / f"{session}-session.yaml"  # demo-session.yaml by default
        self.have = available_commands()
        self.recording: str | None = None
        self.missing: list[str] = []
        self.trials: dict[str, list[Path]] = {}
        # set by the Ctrl-C/SIGTERM handler as well as raising KeyboardInterrupt: an interrupt raised
        # while Python runs a finalizer is reported and dropped, not propagated (seen once in a full
        # test run: the demo recorded on), so the loops also look at the flag (`check_interrupt`)
        self.interrupted = threading.Event()

    def check_interrupt(self) -> None:
        if self.interrupted.is_set():
            raise KeyboardInterrupt

    # output
    def say(self, text: str) -> None:
        print(f"[{time.monotonic() - self.t0:6.1f} s] {text}", file=self.out, flush=True)

    def fsd(self, *argv: str, what: str = "", live: bool = False) -> str:
        """Run one `fsd` command in-process; returns its stdout; raises StepFailed on failure.
        `live`: its stderr (a fit's progress lines) is shown as it comes, not only kept for the error."""
        from fsd_common.cli import main

        buf = io.StringIO()
        err: io.StringIO = _Relay(sys.stderr) if live else io.StringIO()
        with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(err):
            try:
                rc = main(["--log-level", "WARNING", *argv])
            except SystemExit as exc:  # argparse: a flag this installation does not know
                rc = int(exc.code or 2)
        if rc == 130:
            raise KeyboardInterrupt
        if rc != 0:
            detail = (err.getvalue().strip() or buf.getvalue().strip()).splitlines()
            raise StepFailed(f"`fsd {' '.join(argv)}` failed ({rc}): {detail[-1] if detail else 'no output'}")
        return buf.getvalue()

    def need(self, command: str, why: str) -> bool:
        if command in self.have:
            return True
        msg = f"`fsd {command}` is not available in this installation: {why}"
        self.missing.append(msg)
        self.say("SKIPPED: " + msg)
        return False

    # trials
    def record(self, step: Step, i: int, key: str | None = None) -> Path | None:
        cfg = str(self.config)
        self.check_interrupt()
        self.say(f"recording {step.label} {i + 1}/{step.count} (scenario {step.scenario})")
        before = self._files(step.label)
        self.start_trial(step.label)
        self.recording = step.label
        try:
            self.scenario(step)
        finally:
            self.recording = None
            self.fsd("trial", "stop", "--config", cfg)
        new = sorted(set(self._files(step.label)) - set(before))
        if not new:
            raise StepFailed(f"the recorder wrote no {step.label} file")
        self.say(f"  -> {new[-1].relative_to(self.data_dir)}")
        self.trials.setdefault(key or step.label, []).append(new[-1])
        return new[-1]

    def start_trial(self, label: str, retry_s: float = 8.0) -> None:
        """`fsd trial start`. Right after the previous trial the recorder's pre-flight can measure a
        stream "below rate" (its rate window spans the file finish); that refusal is retried for a
        few seconds, then the trial is started with --force and the reason shown."""
        cfg = str(self.config)
        deadline = time.monotonic() + retry_s
        while True:
            try:
                self.fsd("trial", "start", label, "--config", cfg, "--operator", "fsd-demo")
                return
            except StepFailed as exc:
                if "below rate" not in str(exc):
                    raise
                if time.monotonic() > deadline:
                    self.say(f"  pre-flight still refuses after {retry_s:g} s ({str(exc).split('failed: ')[-1]}); "
                             "starting with --force")
                    self.fsd("trial", "start", label, "--config", cfg, "--operator", "fsd-demo", "--force",
                             "--notes", "fsd demo: forced past a below-rate pre-flight")
                    return
            time.sleep(0.3)

    def scenario(self, step: Step) -> None:
        """Run a simulator scenario to its end through the simulator's control queryable
        (`fsd/<session>/sim/control`, the one `fsd sim scenario` uses): started without waiting,
        then followed by polling, so Ctrl-C is never stuck inside a long Zenoh query."""
        from fsd_common.config import load_config
        from fsd_common.control import call
        from fsd_common.errors import ControlError
        from fsd_common.keys import Keys
        from fsd_common.progress import Progress
        from fsd_common.zsession import open_session

        cfg = load_config(self.config)
        keys = Keys(cfg.session)
        try:
            with open_session(cfg, timeout_s=5.0) as s:
                r = call(s, keys, "sim", "scenario",
                         {"name": step.scenario, "options": dict(step.options), "wait": False}, timeout_s=10.0)
                run, end_ns = int(r["run"]), int(r["ended_ns"])
                length_s = (end_ns - int(r["started_ns"])) / 1e9
                with Progress(f"  scenario {step.scenario}", delay_s=2.0, prefix="") as line:
                    while time.time_ns() < end_ns:
                        self.check_interrupt()
                        line.update(detail=f"{length_s - (end_ns - time.time_ns()) / 1e9:.0f} of {length_s:.0f} s")
                        time.sleep(min(0.2, max(0.0, (end_ns - time.time_ns()) / 1e9)))
                # a force-limited run's plan stands still while the robot holds (a stale or silent
                # tip stream, e.g. on a loaded host): its end moves with the holds (`ends_ns`), up to
                # HOLD_BUDGET_S in all; past that, or 10 s after the end, the step fails
                planned_end = end_ns
                while True:
                    self.check_interrupt()
                    st = call(s, keys, "sim", "status", timeout_s=5.0)
                    if int(st.get("run", -1)) != run or st.get("elapsed_s", 0.0) >= st.get("duration_s", 0.0):
                        break
                    ends = int(st.get("ends_ns", end_ns))
                    # holding now: its end is not known yet (the simulator says 2^62), so it moves along
                    end_ns = max(end_ns, time.time_ns() if ends >= HOLDING_NS else ends)
                    held_s = (end_ns - planned_end) / 1e9
                    if held_s > HOLD_BUDGET_S:
                        raise StepFailed(f"scenario {step.scenario}: the robot held still for {held_s:.0f} s "
                                         "(the tip stream stale or silent: a host too loaded?)")
                    if time.time_ns() > end_ns + 10_000_000_000:
                        raise StepFailed(f"scenario {step.scenario} did not end on time")
                    time.sleep(0.1)
                if end_ns > planned_end:
                    self.say(f"  scenario {step.scenario}: the robot held still for {(end_ns - planned_end) / 1e9:.1f} s "
                             "(stale or silent tips)")
        except ControlError as exc:
            raise StepFailed(f"scenario {step.scenario}: {exc}") from None
        self.say(f"  scenario {step.scenario} ran {(int(r['ended_ns']) - int(r['started_ns'])) / 1e9:.1f} s")

    def wait_streams(self, timeout_s: float = 30.0) -> None:
        """Until the recorder sees every sensor and the robot at rate (its pre-flight would refuse)."""
        import json

        want = {*(Topics.measured_cf(s) for s in ("drill", "wrist", "phantom")), Topics.MEASURED_JS}
        deadline = time.monotonic() + timeout_s
        last: dict[str, Any] = {}
        while time.monotonic() < deadline:
            self.check_interrupt()
            try:
                st = json.loads(self.fsd("trial", "status", "--json", "--config", str(self.config)))
            except (StepFailed, ValueError):
                st = {}
            last = st.get("streams") or {}
            ok = {t for t, v in last.items() if v.get("age_s", 9.0) < 0.5 and v.get("rate_hz", 0.0) > 20}
            if want <= ok:
                self.say("streams: " + ", ".join(f"{t} {last[t]['rate_hz']:.0f} Hz" for t in sorted(want)))
                return
            time.sleep(0.3)
        raise StepFailed(f"streams not flowing after {timeout_s:g} s: have {sorted(last)}")

    def _files(self, label: str) -> list[Path]:
        return sorted((self.data_dir / self.session).glob(f"*/{label}-*.mcap"))

    def stop_recording(self) -> None:
        if self.recording is None:
            return
        with contextlib.suppress(Exception):
            self.fsd("trial", "stop", "--config", str(self.config), "--outcome", "interrupted")
        self.recording = None

    def cleanup_partial(self) -> list[Path]:
        removed = []
        for pat in ("**/*.part", "**/*.tmp", "**/*.recovering"):
            for p in self.data_dir.glob(pat):
                with contextlib.suppress(OSError):
                    p.unlink()
                    removed.append(p)
        return removed


# --- the demo ---------------------------------------------------------------------------------------


def run_demo(data_dir: Path, *, quick: bool = False, seed: int = 1, out: IO[str] | None = None,
             session: str = SESSION) -> int:
    """The demo (module doc). A session of that name already up (another demo, an `fsd up`) is
    refused first, exit 1, before anything is written or said to have started: its session file
    and data under `data_dir` stay as they were."""
    from fsd_common.cli import setup_logging
    from fsd_common.errors import FsdError
    from services.launcher import release_session_lock, take_session_lock

    setup_logging("WARNING")
    out = out or sys.stdout
    try:
        lock = take_session_lock(session, f"fsd demo pid {os.getpid()}, data under {data_dir.resolve()}")
    except FsdError as exc:
        print(f"fsd demo: refused: {exc}", file=sys.stderr, flush=True)
        return 1
    try:
        demo = Demo(data_dir, quick=quick, seed=seed, out=out, session=session)
    except BaseException:
        release_session_lock(lock)
        raise
    demo.lock = lock
    try:
        demo.data_dir.mkdir(parents=True, exist_ok=True)
        demo.config.write_text(session_yaml(demo.data_dir, seed, session))
    except BaseException:
        release_session_lock(lock)
        raise
    demo.say(f"fsd demo{' --quick' if quick else ''}: simulated rig, data under {demo.data_dir}")
    demo.say(f"session {session!r}: {demo.config} (free ports; router {_router_of(demo.config)})")
    previous = _signals_as_interrupt(demo.interrupted)
    try:
        return _run(demo)
    except StepFailed as exc:
        demo.say(f"FAILED: {exc}")
        return 1
    except KeyboardInterrupt:
        demo.say("interrupted: stopping the trial and every service")
        return 130
    finally:
        if demo.lock is not None:  # not handed to a launcher (which releases it when it stops)
            release_session_lock(demo.lock)
            demo.lock = None
        removed = demo.cleanup_partial()
        if removed:
            demo.say("removed half-written file(s): " + ", ".join(str(p.relative_to(demo.data_dir)) for p in removed))
        for sig, handler in previous.items():
            signal.signal(sig, handler if handler is not None else signal.SIG_DFL)


HOLD_BUDGET_S = 60.0  # how long a force-limited scenario may be held up in all before the demo gives up
HOLDING_NS = 1 << 62  # a run's end while its robot holds (services.simulator.scene.HOLD_OPEN)


def _signals_as_interrupt(interrupted: threading.Event) -> dict[int, Any]:
    """Ctrl-C and SIGTERM (a CI timeout, `kill`) set `interrupted` and raise KeyboardInterrupt, so
    both clean up alike: the services run in their own process groups and would otherwise outlive
    the demo. Returns the previous handlers (none off the main thread, where none can be set)."""
    if threading.current_thread() is not threading.main_thread():
        return {}

    def handler(signum: int, frame: Any) -> None:
        set_from_signal(interrupted)
        raise KeyboardInterrupt

    return {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}


def _router_of(config: Path) -> str:
    for line in config.read_text().splitlines():
        if line.strip().startswith("router:"):
            return line.split(":", 1)[1].strip()
    return "?"


def _run(demo: Demo) -> int:
    from services.launcher import Launcher

    steps = plan_steps(demo.quick)
    if not demo.need("trial start", "no recorder CLI"):
        return _finish(demo)
    demo.say("starting the session: router, simulator, 3 Net F/T bridges, robot bridge, compensator, recorder")
    up = Launcher(str(demo.config), quiet=True, lock=demo.lock)
    demo.lock = None  # the launcher's now: released by its stop
    try:
        up.start()
        try:
            up.wait_alive(timeout=45.0)
        except Exception as exc:
            raise StepFailed(f"the session did not come up: {exc}") from None
        demo.say("all services alive; waiting for the sensor and robot streams")
        demo.wait_streams()
        try:
            _calibrate(demo, steps)
            demo.say("recording the drilling validation trials")
            for step in steps["drilling"]:
                for i in range(step.count):
                    demo.record(step, i)
        except StepFailed as exc:
            demo.stop_recording()
            demo.say(f"FAILED: {exc}")
            demo.missing.append(str(exc))
    except BaseException:
        demo.stop_recording()
        raise
    finally:
        demo.say("stopping the session")
        _stop(up)
    return _finish(demo)


def _stop(up: Any) -> None:
    """Stop every service; on a loaded machine a killed process may take more than the launcher's
    own budget to be reaped, so wait for the stragglers rather than leave them behind."""
    import subprocess

    with contextlib.suppress(subprocess.TimeoutExpired):
        up.stop()
    for c in getattr(up, "children", []):
        proc = getattr(c, "proc", None)
        if proc is not None and proc.poll() is None:
            with contextlib.suppress(Exception):
                proc.kill()
                proc.wait(timeout=10.0)


def _calibrate(demo: Demo, steps: dict[str, list[Step]]) -> None:
    cal_dir = demo.data_dir / demo.session / "calibration"
    cal_dir.mkdir(parents=True, exist_ok=True)
    demo.say("tool-weight calibration: the robot sweeps roll and tilt, no contact, no hand")
    for step in steps["tool-weight"]:
        for i in range(step.count):
            demo.record(step, i)
    tw = cal_dir / "demo-tool-weight.fsdcal"
    hf = cal_dir / "demo-hand-force.fsdcal"
    artifact: Path | None = None
    if demo.need("calibrate tool-weight", "no tool-weight fit; the drilling trials run uncalibrated"):
        d = _tip_offset_m(demo.config)
        demo.say(f"fitting the tool-weight models (physics and Bernstein, both sensors; tip offset {d * 1e3:.1f} mm "
                 "from the session's rig: section, CAD)")
        extra = ["--no-figures"] if demo.quick else []
        if _fit(demo, "calibrate", "tool-weight", *map(str, demo.trials["calib-tool-weight"]), "-o", str(tw),
                *extra):
            demo.say(f"  -> {tw.relative_to(demo.data_dir)}")
            artifact = tw
    demo.say("hand-force calibration: actuators disabled, the hand pushes in varied directions")
    for step in steps["hand-force"]:
        for i in range(step.count):
            demo.record(step, i)
    if artifact is not None and demo.need("calibrate hand-force", "no hand-force fit; tool weight only"):
        grid = "quick" if demo.quick else "reduced"
        demo.say("fitting the hand-force models (linear, forest, MLP; "
                 + ("one candidate each" if demo.quick else "two candidates each, the reduced grid") + ", grouped CV)")
        extra = ["--no-figures"] if demo.quick else []
        if _fit(demo, "calibrate", "hand-force", *map(str, demo.trials["calib-hand-force"]), "--tool-weight",
                str(tw), "-o", str(hf), "--grid", grid, "--jobs", "2", *extra):  # the lab PC's two cores
            demo.say(f"  -> {hf.relative_to(demo.data_dir)}")
            artifact = hf
    if artifact is not None and demo.need("calibrate push", "the compensator keeps running uncalibrated"):
        try:
            out = demo.fsd("calibrate", "push", str(artifact), "--config", str(demo.config))
        except StepFailed as exc:
            demo.say(f"FAILED: {exc}; the drilling trials run uncalibrated")
            demo.missing.append(str(exc))
            return
        demo.say("pushed to the running compensator (hot reload): " + (out.strip().splitlines() or ["ok"])[-1])
        time.sleep(1.5)  # let the recorder's pre-trigger buffer fill with tip samples of the new artifact
        demo.say("validation sweep: tool-weight residual of the live, calibrated tip stream vs orientation")
        check = steps["tool-weight"][0]
        # no shuttle: this sweep checks the tool weight at rest; at speed 3 the shuttle's 8 m/s² moves
        # would put a newton of inertia into the next trial's pre-trigger
        demo.record(Step(check.label, check.scenario, 1, {"grid": 4, "speed": 3, "shuttle": 0}), 0, key="validation")


def _tip_offset_m(config: Path) -> float:
    """The burr tip's distance along the drill sensor's z axis as the lab knows it (the session's
    rig: section, which the recorder writes into every trial and `fsd calibrate` reads from there)."""
    from fsd_common.config import load_config

    rig = load_config(config).rig or {}
    return float(rig.get("tip_offset_m") or 0.0)


def _fit(demo: Demo, *argv: str) -> bool:
    """A calibration fit; a failure is reported and the demo goes on with what it has. Its progress
    lines (stage, elapsed time) show on stderr while it runs."""
    try:
        out = demo.fsd(*argv, live=True)
    except StepFailed as exc:
        demo.say(f"FAILED: {exc}")
        demo.missing.append(str(exc))
        return False
    lines = [ln for ln in out.strip().splitlines() if ln.strip()]
    if lines:
        demo.say("  " + lines[-1])
    return True


def _finish(demo: Demo) -> int:
    from services.analysis.batch import analyze_paths, write_catalog
    from services.analysis.report import plain_table
    from services.analysis.results import summarize_labels

    paths: list[Path] = []
    for label in ("validation", "egg-point", "egg-path", "phantom", "freehand"):
        paths += demo.trials.get(label, [])
    if not any(label in demo.trials for label in ("egg-point", "egg-path", "phantom", "freehand")):
        demo.say("no drilling trials were recorded: nothing to analyse")
        _missing(demo)
        return 1
    demo.say(f"analysing {len(paths)} trial file(s) just recorded")
    out_dir = demo.data_dir / "report"
    # no lag fitted on the trials being scored: acquisition times (box counters) already put drill and
    # phantom on one timeline, and a lag fitted on the evaluation data flatters the result
    results, residuals, files, skipped = analyze_paths(paths, out_dir=out_dir, correct_lag=False)
    for s in skipped:
        demo.say("skipped " + s)
    write_catalog(results, demo.data_dir)
    oracle = _oracle_rmse(demo, results)
    print("", file=demo.out)
    print("Tip-force accuracy against the phantom sensor, next to the paper (mN; top-100 in N).", file=demo.out)
    print("Simulated rig: the 'phantom' is the simulator's own Gamma model, so these figures say how close the\n"
          "fitted calibration gets on this simulator, not what a lab will measure:", file=demo.out)
    print(plain_table(summarize_labels(results)), file=demo.out)
    scored = [r for r in results if r.rmse is not None]
    if scored:
        by: dict[str, list[Any]] = {}
        for r in scored:
            by.setdefault(r.label, []).append(r)

        def mean_mn(rs: list[Any], attr: str) -> str:
            vals = [getattr(r, attr) for r in rs if getattr(r, attr) is not None]
            return f"{1e3 * sum(vals) / len(vals):+.1f}" if vals else "–"

        print("signed bias over contact / RMSE over the whole trial (approach included), mN: " + ", ".join(
            f"{k} {mean_mn(v, 'bias')} / {mean_mn(v, 'rmse_whole').lstrip('+')}" for k, v in by.items()),
            file=demo.out)
    lags = [r.lag_s * 1e3 for r in results if r.lag_s is not None]
    if lags:
        print(f"residual drill-phantom lag (measured, not corrected): {min(lags):+.1f} .. {max(lags):+.1f} ms",
              file=demo.out)
    if oracle:
        print("fitted / oracle RMSE, both recomputed from the raw streams (the oracle compensates with the "
              "simulator's true parameters; same trials, same scoring): " + ", ".join(f"{k} {f:.1f} / {o:.1f} mN ({f / o:.2f}x)" for k, (f, o) in oracle.items()
                                            if o > 0), file=demo.out)
    sims = [r for r in results if r.rmse_truth is not None]
    if sims:
        truth_mn: dict[str, list[float]] = {}
        for r in sims:
            truth_mn.setdefault(r.label, []).append((r.rmse_truth or 0.0) * 1e3)  # all sims: not None
        print("vs the simulator's true tip force: " + ", ".join(
            f"{k} {sum(v) / len(v):.1f} mN" for k, v in truth_mn.items()), file=demo.out)
    robot = [r for r in results if r.label in ("egg-point", "egg-path")]
    free = [r for r in results if r.label == "freehand"]
    if robot and free:
        from services.analysis.metrics import summarize

        def pm(rs: list[Any], attr: str) -> str:
            s = summarize([getattr(r, attr) for r in rs if getattr(r, attr) is not None])
            return f"{s.mean:.2f}" + (f" ± {s.sd:.2f}" if s.n > 1 else "")

        print(f"robot-assisted vs freehand egg drilling (phantom sensor in contact): mean force "
              f"{pm(robot, 'mean_force')} vs {pm(free, 'mean_force')} N, top-100 mean "
              f"{pm(robot, 'top100_mean')} vs {pm(free, 'top100_mean')} N", file=demo.out)
    _force_limit_table(demo)
    for tw in residuals:
        fr, tr = tw.rms()
        print(f"tool-weight residual {tw.trial}: {fr * 1e3:.1f} mN, {tr * 1e3:.2f} N·mm RMS", file=demo.out)
    print("", file=demo.out)
    demo.say(f"report: {files['report']}")
    _missing(demo)
    return 0 if not demo.missing else 1


def _limit_row(path: Path) -> tuple[float, float, float] | None:
    """(top-100 mean, max) of the phantom sensor's contact force and the true tip force's max, N,
    over the trial itself: its pre-trigger holds the end of the trial before (the limit-off run's
    contacts, which once showed as the limited run's maximum)."""
    import numpy as np

    from fsd_common.trialfile import read_trial
    from services.analysis.trials import AnalysisOptions, analyze_trial

    trial = read_trial(path)
    r = analyze_trial(path, options=AnalysisOptions(correct_lag=False), trial=trial)
    if r.series is None:
        return None
    t = np.asarray(r.series.t, float)
    inside = np.zeros(t.size, bool)
    for a, b in r.series.intervals:
        inside |= (t >= max(a, 0.0)) & (t <= b)
    forces = np.asarray(r.series.truth, float)[inside]
    if not forces.size:
        return None
    rate = 1.0 / float(np.median(np.diff(t))) if t.size > 1 else 100.0
    top = np.sort(forces)[-max(1, round(rate)):]  # the top 1 s: 100 samples at 100 Hz
    truth = trial.arrays("/sim/truth") if trial.counts.get("/sim/truth") else {}
    tip = np.asarray(truth.get("tip_force", np.zeros((0, 3))), float)
    own = np.asarray(truth.get("t", np.zeros(0)), float) >= 0.0
    true_max = float(np.linalg.norm(tip[own], axis=1).max()) if own.any() else float("nan")
    return float(top.mean()), float(forces.max()), true_max


def _force_limit_table(demo: Demo) -> None:
    """Egg-point with the robot's force limit off and on, side by side (issue 27)."""
    off, on = demo.trials.get("egg-point", []), demo.trials.get(LIMITED, [])
    if not on:
        return
    rows: list[tuple[str, int, tuple[float, float, float]]] = []
    for name, paths in (("limit off", off), (f"limit on ({FORCE_LIMIT['limit_n']:.2f} N)", on)):
        got = []
        for p in paths:
            try:
                row = _limit_row(p)
            except Exception as exc:  # the comparison is extra: never fail the demo on it
                demo.say(f"no force-limit figures for {p.name}: {exc}")
                continue
            if row is not None:
                got.append(row)
        if got:
            rows.append((name, len(got), (max(r[0] for r in got), max(r[1] for r in got), max(r[2] for r in got))))
    print(f"force-limited drilling, egg-point (the simulated controller scales its admittance velocity along the "
          f"tool axis to 0 from {FORCE_LIMIT['warn_n']:.2f} to {FORCE_LIMIT['limit_n']:.2f} N on the compensator's "
          "tip, fed back over udp; N, the largest over the trials):", file=demo.out)
    print(f"  {'egg-point':<20} {'trials':>6} {'top-100 (phantom)':>18} {'max (phantom)':>14} {'max (true tip)':>15}",
          file=demo.out)
    for name, n, (top, mx, true_max) in rows:
        print(f"  {name:<20} {n:>6} {top:>18.3f} {mx:>14.3f} {true_max:>15.3f}", file=demo.out)


def _oracle_rmse(demo: Demo, results: list[Any]) -> dict[str, tuple[float, float]]:
    """Per label, the mean contact RMSE (mN) of the drilling trials with the pushed calibration and
    with the oracle, both recomputed from the raw streams through the same pipeline (so the ratio
    compares calibrations, not the live compensator with an offline one). The oracle is the only
    reader of the simulator's truth (services.compensator.oracle.SimOracle)."""
    from fsd_common.config import load_config
    from fsd_common.progress import Progress
    from fsd_common.trialfile import read_trial
    from services.analysis.trials import AnalysisError, AnalysisOptions, analyze_trial, attached_artifact
    from services.compensator.oracle import SimOracle
    from services.simulator import build_model

    try:
        oracle = SimOracle(build_model(load_config(demo.config)))
    except Exception as exc:  # the comparison is extra: never fail the demo on it
        demo.say(f"no oracle comparison: {exc}")
        return {}

    opt = AnalysisOptions(correct_lag=False)
    by: dict[str, tuple[list[float], list[float]]] = {}
    todo = [r for r in results
            if r.label in ("egg-point", "egg-path", "phantom") and r.rmse is not None and r.calibration]
    line = Progress("recomputing the tip force with the fitted calibration and with the oracle", total=len(todo))
    for i, r in enumerate(todo):
        line.update(i, r.trial)
        try:
            trial = read_trial(r.path)
            fitted = attached_artifact(trial, r.calibration)
            if fitted is None:
                continue
            f = analyze_trial(r.path, artifact=fitted, options=opt, trial=trial)
            o = analyze_trial(r.path, artifact=oracle, options=opt, trial=trial)
        except (AnalysisError, OSError) as exc:
            demo.say(f"no oracle score for {r.trial}: {exc}")
            continue
        if f.rmse is not None and o.rmse is not None:
            f_list, o_list = by.setdefault(r.label, ([], []))
            f_list.append(f.rmse * 1e3)
            o_list.append(o.rmse * 1e3)
    line.update(len(todo), "")
    line.close()
    return {k: (sum(f) / len(f), sum(o) / len(o)) for k, (f, o) in by.items()}


def _missing(demo: Demo) -> None:
    if demo.missing:
        print("Not done in this run:", file=demo.out)
        for m in demo.missing:
            print(f"  - {m}", file=demo.out)


def main(argv: Sequence[str] | None = None) -> int:  # python -m services.analysis.demo
    import argparse

    p = argparse.ArgumentParser(prog="fsd demo")
    p.add_argument("--data-dir", default="fsd-demo")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--session", default=SESSION)
    a = p.parse_args(argv)
    return run_demo(Path(a.data_dir), quick=a.quick, seed=a.seed, session=a.session)


if __name__ == "__main__":
    sys.exit(main())
