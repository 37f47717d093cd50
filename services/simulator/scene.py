"""The simulated world: one clock for every simulated box and the robot controller.

`ConstantScene` is the backbone's stand-in: a constant wrench per sensor and a fixed pose; the
simulated boxes add count noise and quantisation. `RigScene` is the rig: the physics of
services/simulator/physics.py driven by the scenario plans of services/simulator/scenarios.py, on one
clock (wall time live, a virtual clock in `fsd sim record`).
"""

from __future__ import annotations

import bisect
import logging
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fsd_common.messages import SimTruth
from fsd_common.robot_udp import JOINT_NAMES
from services.simulator.forcelimit import STIFFNESS_N_M, ForceLimit
from services.simulator.physics import (
    HYST_ELEMENTS,
    RigModel,
    hysteresis_relaxed,
    hysteresis_run,
    hysteresis_step,
)
from services.simulator.scenarios import HOME, Plan, brake_plan, build_plan

Wrench = tuple[float, float, float, float, float, float]


class ConstantScene:
    """Constant wrenches and a fixed pose. With `velocity` (joint velocities, robot_udp.JOINT_NAMES
    order) the robot moves at that admittance velocity instead, and with `limit` it is force limited
    (tests of the controller's wall): the velocity scaled by the controller's scale (the tool axis is
    z at this scene's home orientation), zero while the controller holds still."""

    def __init__(self, wrenches: dict[str, Wrench] | None = None, pose: dict[str, float] | None = None,
                 clock: Callable[[], int] = time.time_ns, *, velocity: tuple[float, ...] | None = None,
                 limit: ForceLimit | None = None) -> None:
        self.wrenches = dict(wrenches or {})
        self.pose = {n: 0.0 for n in JOINT_NAMES} | dict(pose or {})
        self.enabled = True
        self._clock = clock
        self.records: dict[str, int] = {}
        self.velocity = tuple(velocity) if velocity is not None else None
        self.limit = limit
        self.scale, self.held = 1.0, False
        self._lock = threading.Lock()
        self._q = [self.pose[n] for n in JOINT_NAMES]
        self._t = clock()

    def now_ns(self) -> int:
        return self._clock()

    def wrench(self, sensor: str, t_ns: int) -> Wrench:
        return self.wrenches.get(sensor, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0))

    def _vel(self) -> tuple[float, ...]:
        v = self.velocity or (0.0,) * len(JOINT_NAMES)
        if self.held:
            return (0.0,) * len(v)
        return tuple(x * self.scale if i == 2 else x for i, x in enumerate(v))  # z: the tool axis here

    def _advance(self, t_ns: int) -> None:
        if t_ns > self._t:
            dt = (t_ns - self._t) / 1e9
            self._q = [q + v * dt for q, v in zip(self._q, self._vel(), strict=True)]
            self._t = t_ns

    def robot_state(self, t_ns: int) -> tuple[bool, tuple[float, ...], tuple[float, ...]]:
        if self.velocity is None:
            return self.enabled, tuple(self.pose[n] for n in JOINT_NAMES), tuple(0.0 for _ in JOINT_NAMES)
        with self._lock:
            self._advance(t_ns)
            return self.enabled, tuple(self._q), self._vel()

    def force_limit(self, t_ns: int) -> ForceLimit | None:
        return self.limit

    def feedback(self, t_ns: int, scale: float, hold: bool) -> None:
        with self._lock:
            self._advance(t_ns)
            self.scale, self.held = scale, hold

    def on_record(self, sensor: str, rdt_seq: int, ft_seq: int, t_ns: int) -> None:
        self.records[sensor] = self.records.get(sensor, 0) + 1


DRILLING = ("egg-point", "egg-path", "phantom")  # scenarios run with the drill motor on


def _unit_hash(t_ns: int, seed: int) -> float:
    """A reproducible number in [0, 1) for one instant (the jitter of one robot report)."""
    x = (t_ns // 1000 * 0x9E3779B97F4A7C15 + seed * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF
    x ^= x >> 31
    x = (x * 0x94D049BB133111EB) & 0xFFFFFFFFFFFFFFFF
    return (x >> 11) / float(1 << 53)


# --- the rig scene ------------------------------------------------------------------------------------

TICK_HZ = 7000   # physics is evaluated on the boxes' internal 7 kHz sample clock
log = logging.getLogger(__name__)

BLOCK = 1024     # ticks evaluated at once (vectorised) and cached (146 ms)
HYST_CHECKPOINTS = 256  # hysteresis states kept at block starts (37 s of history to re-evaluate from)


def _tick_of(t_ns: np.ndarray) -> np.ndarray:
    """The last 7 kHz tick at or before t_ns (int64 arrays; no overflow at today's epoch times)."""
    return (t_ns // 1_000_000_000) * TICK_HZ + (t_ns % 1_000_000_000) * TICK_HZ // 1_000_000_000


def _tick_time(ticks: np.ndarray) -> np.ndarray:
    return (ticks // TICK_HZ) * 1_000_000_000 + (ticks % TICK_HZ) * 1_000_000_000 // TICK_HZ


HOLD_OPEN = 1 << 62  # the end of a hold that has not ended


@dataclass
class Run:
    """One scenario run on the scene's timeline; `end_ns` shrinks when another run supersedes it."""

    run: int
    name: str
    plan: Plan
    start_ns: int
    end_ns: int
    requested: bool           # started by a request (config or control), not the idle loop
    aborted: bool = False
    limit: ForceLimit | None = None  # force-limited drilling in this run (the `force_limit` option)
    # [start, end) ns of the times the controller held still: the plan's clock stood still there
    # (HOLD_OPEN: still holding); the run ends that much later
    holds: list[list[int]] = field(default_factory=list)

    @property
    def planned_end_ns(self) -> int:
        return self.start_ns + int(round(self.plan.duration * 1e9)) + sum(min(b, HOLD_OPEN) - a for a, b in self.holds)

    @property
    def holding(self) -> bool:
        return bool(self.holds) and self.holds[-1][1] == HOLD_OPEN

    def rel(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(plan time in s, frozen) at scene times t_ns: the plan's clock stands still during a hold."""
        rel = t_ns - self.start_ns
        frozen = np.zeros(t_ns.shape, bool)
        for a, b in self.holds:
            rel = rel - np.clip(t_ns - a, 0, b - a)
            frozen |= (t_ns >= a) & (t_ns < b)
        return rel / 1e9, frozen


@dataclass
class Sample:
    """The scene at N instants: sensor loads include the bias (the boxes add noise and counts)."""

    t_ns: np.ndarray
    pose: np.ndarray          # (N, 5) x, y, z, roll, tilt
    vel: np.ndarray           # (N, 5)
    enabled: np.ndarray       # (N,)
    drill: np.ndarray         # (N, 6) true load + bias
    wrist: np.ndarray
    phantom: np.ndarray
    tool_weight: np.ndarray   # (N, 6) on the drill sensor
    leakage: np.ndarray       # (N, 6) on the drill sensor
    tip_force: np.ndarray     # (N, 3) drill sensor axes
    hand: np.ndarray          # (N, 6) W axes
    contact: np.ndarray       # (N,)
    step: np.ndarray          # (N,)
    run: np.ndarray           # (N,) run number
    names: dict[int, str]     # run number -> scenario
    # the tip force's share of each sensor's load and the planned normal force (force limiting
    # scales them at emission time, RigScene.wrench)
    tip_drill: np.ndarray | None = None    # (N, 6)
    tip_wrist: np.ndarray | None = None    # (N, 6)
    tip_phantom: np.ndarray | None = None  # (N, 6)
    normal: np.ndarray | None = None       # (N,) N

    def scenario(self, i: int) -> str:
        return self.names[int(self.run[i])]

    def normal_at(self, i: int) -> float:
        """The planned normal force at row i (0 outside a force-limited run)."""
        return float(self.normal[i]) if self.normal is not None else 0.0

    def sensor(self, name: str) -> np.ndarray:
        return {"drill": self.drill, "wrist": self.wrist, "phantom": self.phantom}[name]

    def rows(self, name: str) -> list[list[float]]:
        """`getattr(self, name).tolist()`, converted once (the boxes read one row per record)."""
        cache = self.__dict__.setdefault("_rows", {})
        r = cache.get(name)
        if r is None:
            r = cache[name] = getattr(self, name).tolist()
        return r


class RigScene:
    """The rig: one model, one clock, a timeline of scenario runs; implements the boxes' Scene protocol.

    Thread-safe (boxes and the robot controller call it from their threads). `truth_sink`, when
    given, receives a SimTruth for every drill record (keep it quick: a queue put).
    """

    def __init__(self, model: RigModel, *, clock: Callable[[], int] = time.time_ns, scenario: str = "idle",
                 options: Mapping[str, Mapping[str, Any]] | None = None, start_pose: tuple[float, ...] = HOME,
                 truth_sink: Callable[[SimTruth], None] | None = None, epoch_ns: int | None = None,
                 prefetch: bool = False, force_limit: Any = None) -> None:
        """`force_limit`: simulator.force_limit, the wall of every drilling run that does not set its
        own `force_limit` option (services/simulator/forcelimit.py)."""
        self.model = model
        self.force_limit_default = force_limit
        ForceLimit.from_options(force_limit)  # refused here, not at the first drilling run
        # force-limited drilling (docs/simulator.md): the held-back force h of the limited run in
        # force, advanced in time order as the scene is read (`_held`), and its history
        self._lim_run = -1
        self._lim_t = 0
        self._lim_h = 0.0
        self._lim_fp = 0.0
        self._lim_scale = 1.0
        self._lim_hist: tuple[list[int], list[float]] = ([], [])
        self._served = 0  # the latest time any box or the controller read: the past is never rewritten
        self.prefetch = prefetch  # compute the next block ahead (real time only: faster than real time it is duplicate work)
        self.options = {k: dict(v) for k, v in (options or {}).items()}
        self.truth_sink = truth_sink
        self._clock = clock
        self.epoch_ns = clock() if epoch_ns is None else epoch_ns
        self._lock = threading.RLock()
        self._runs: list[Run] = []
        self._next_run = 1
        self._cache: dict[int, Sample] = {}
        # the next block is computed ahead, outside the lock, so the boxes and the robot controller
        # do not all wait ~20 ms (a stall every 146 ms, in every stream) when a block runs out;
        # `_gen` changes with the timeline, and a block computed for an older one is dropped
        self._gen = 0
        self._prefetching = False
        self._changed = threading.Condition(self._lock)
        self.truth_count = 0
        self._start_pose = np.asarray(start_pose, float)
        # hysteresis (RigParams.hysteresis): the operator runs along the 7 kHz tick grid from the
        # epoch, relaxed there; its state at block starts is kept, so any block (re)evaluates the same
        self._hyst_epoch_block = int(_tick_of(np.array([self.epoch_ns]))[0]) // BLOCK
        self._hyst_ckpt: dict[int, np.ndarray] = {}
        self._hyst_cache: dict[int, np.ndarray] = {}
        self._hyst_pruned = 0  # checkpoints of blocks below this were dropped (the chain is broken there)
        self.start(scenario, t_ns=self.epoch_ns)

    # --- the timeline -------------------------------------------------------------------------------

    def now_ns(self) -> int:
        return self._clock()

    def start(self, name: str, options: Mapping[str, Any] | None = None, *, t_ns: int | None = None,
              requested: bool = True) -> Run:
        """Start scenario `name` at t_ns (default now), superseding whatever runs then."""
        t = self.now_ns() if t_ns is None else int(t_ns)
        opts = self.options.get(name, {}) | dict(options or {})
        # force-limited drilling is the controller's, not the plan's: per run (`force_limit` option)
        # or for every drilling run (simulator.force_limit)
        limit = ForceLimit.from_options(opts.pop("force_limit", self.force_limit_default if name in DRILLING
                                                 else None))
        with self._lock:
            pose = self._start_pose
            keep: list[Run] = []
            brake: Plan | None = None
            if self._runs:
                self._extend(t)
                covered = False
                for r in self._runs:
                    if r.holding:  # a held run superseded: its hold ends here
                        r.holds[-1][1] = max(t, r.holds[-1][0])
                    if r.start_ns >= t:  # not begun yet: superseded
                        r.aborted = r.aborted or r.requested
                        r.end_ns = r.start_ns
                        continue
                    if r.end_ns > t:
                        pose, covered = self._plan_pose(r, t), True
                        brake = self._brake(r, t, pose)
                        r.aborted = r.aborted or (r.requested and t < r.planned_end_ns)
                        r.end_ns = t
                    keep.append(r)
                if not covered and keep:
                    pose = self._plan_pose(keep[-1], keep[-1].end_ns)
            if brake is not None:  # the robot was moving: brought to rest first, then the scenario
                t_brake = t + int(round(brake.duration * 1e9))
                keep.append(Run(self._next_run, "idle", brake, t, t_brake, False))
                self._next_run += 1
                pose, t = brake.end_pose(), t_brake
            plan = build_plan(name, self.model, pose, options=opts, run=self._next_run)
            run = Run(self._next_run, name, plan, t, t + int(round(plan.duration * 1e9)), requested, limit=limit)
            self._next_run += 1
            self._runs = keep[-8:] + [run]
            self._gen += 1
            self._cache.clear()
            self._hyst_cache.clear()
            # a block's start state depends on the ticks before it: those before t are unchanged
            for b in [b for b in self._hyst_ckpt if int(_tick_time(np.array([b * BLOCK - 1]))[0]) >= t]:
                del self._hyst_ckpt[b]
            self._changed.notify_all()
            return run

    def stop(self, t_ns: int | None = None) -> Run:
        """End the current run now; the idle loop takes over."""
        return self.start("idle", t_ns=t_ns, requested=False)

    def _brake(self, r: Run, t_ns: int, pose: np.ndarray) -> Plan | None:
        """A brake from run r's motion at t_ns, or None when the robot is (nearly) at rest there."""
        h = 1e-3
        rel, frozen = r.rel(np.array([t_ns], np.int64))
        if frozen[0]:  # held still
            return None
        tr = float(rel[0])
        q = r.plan.robot_pose(np.array([tr - h, tr, tr + h]))
        v, a = (q[2] - q[0]) / (2 * h), (q[2] - 2 * q[1] + q[0]) / (h * h)
        if np.abs(v).max() < 1e-4 and np.abs(a).max() < 1e-3:
            return None
        return brake_plan(self.model, pose, v, a)

    def _plan_pose(self, r: Run, t_ns: int) -> np.ndarray:
        return r.plan.robot_pose(r.rel(np.array([t_ns], np.int64))[0])[0]

    def _extend(self, t_ns: int) -> None:
        """Make the timeline cover t_ns: when a run ends, the idle loop follows (lock held)."""
        while self._runs[-1].end_ns <= t_ns:
            last = self._runs[-1]
            pose = self._plan_pose(last, last.end_ns)
            plan = build_plan("idle", self.model, pose, options=self.options.get("idle", {}), run=self._next_run)
            self._runs.append(Run(self._next_run, "idle", plan, last.end_ns,
                                  last.end_ns + int(round(plan.duration * 1e9)), False))
            self._next_run += 1
            self._runs = self._runs[-8:]

    def run_info(self, run: int) -> Run | None:
        with self._lock:
            return next((r for r in self._runs if r.run == run), None)

    def current(self, t_ns: int | None = None) -> Run:
        t = self.now_ns() if t_ns is None else t_ns
        with self._lock:
            self._extend(t)
            for r in reversed(self._runs):
                if r.start_ns <= t < r.end_ns:
                    return r
            return self._runs[-1]

    def status(self, t_ns: int | None = None) -> dict[str, Any]:
        t = self.now_ns() if t_ns is None else t_ns
        r = self.current(t)
        s, i = self._row(t)
        return {"scenario": r.name, "run": r.run, "step": int(s.step[i]), "started_ns": r.start_ns,
                "ends_ns": r.end_ns, "elapsed_s": float(r.rel(np.array([t], np.int64))[0][0]),
                "duration_s": r.plan.duration,
                "requested": r.requested, "contact": bool(s.contact[i]), "enabled": bool(s.enabled[i]),
                "seed": self.model.seed}

    # --- evaluation ---------------------------------------------------------------------------------

    @staticmethod
    def _by_run(t_ns: np.ndarray, runs: list[Run]) -> Iterator[tuple[Run, np.ndarray]]:
        """(run, selection) covering t_ns, newest run first; times older than the kept timeline go to
        the oldest run (clamped)."""
        todo = np.ones(t_ns.size, bool)
        for r in reversed(runs):
            sel = todo & (t_ns >= r.start_ns) & (t_ns < r.end_ns)
            if r is runs[0]:
                sel = todo.copy()
            if not sel.any():
                continue
            todo &= ~sel
            yield r, sel
            if not todo.any():
                break

    def sample(self, t_ns: np.ndarray) -> Sample:
        """The scene at arbitrary times (vectorised, no cache); extends the idle loop as needed."""
        t_ns = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        n = t_ns.size
        m = self.model
        with self._lock:
            self._extend(int(t_ns.max()))
            runs = list(self._runs)
            hyst = self._hysteresis(t_ns, runs) if m.params.hysteresis else None
        out = {k: np.zeros((n, w)) for k, w in (("pose", 5), ("vel", 5), ("drill", 6), ("wrist", 6), ("phantom", 6),
                                                 ("tool_weight", 6), ("leakage", 6), ("tip_force", 3), ("hand", 6),
                                                 ("tip_drill", 6), ("tip_wrist", 6), ("tip_phantom", 6))}
        normal = np.zeros(n)
        enabled = np.ones(n, bool)
        contact = np.zeros(n, bool)
        step = np.zeros(n, np.int64)
        run_no = np.zeros(n, np.int64)
        names: dict[int, str] = {}
        for r, sel in self._by_run(t_ns, runs):
            tt = t_ns[sel]
            rel, frozen = r.rel(tt)
            x = r.plan.inputs(rel, (tt - self.epoch_ns) / 1e9)
            if frozen.any():  # the controller holds still: the plan's instant, the robot at rest
                x.vel[frozen] = 0.0
                if x.acc is not None:
                    x.acc[frozen] = 0.0
            loads = m.loads(x.pose[:, 3], x.pose[:, 4], x.hand_w, x.f_tip_world, x.tip_world, x.mounted,
                            acc_world=x.acc[:, :3] if x.acc is not None else None, pos=x.pose[:, :3],
                            hysteresis=hyst[sel] if hyst is not None else None)
            ts = (tt - self.epoch_ns) / 1e9
            out["pose"][sel] = x.pose
            out["vel"][sel] = x.vel
            out["drill"][sel] = loads.drill + m.bias("drill", ts)
            if m.params.motor_vibration > 0 and r.name in DRILLING:  # the motor runs through the scenario
                out["drill"][sel] += m.motor_vibration(ts)
            out["wrist"][sel] = loads.wrist + m.bias("wrist", ts)
            out["phantom"][sel] = loads.phantom + m.bias("phantom", ts)
            out["tool_weight"][sel] = loads.tool_weight
            out["leakage"][sel] = loads.leakage
            Rd = m.drill_to_world(x.drill_rt[:, 0], x.drill_rt[:, 1])
            out["tip_force"][sel] = np.einsum("nji,nj->ni", Rd, x.f_tip_world)
            out["hand"][sel] = x.hand_w
            if r.limit is not None:
                out["tip_drill"][sel] = loads.tip_wrench
                out["tip_wrist"][sel] = loads.tip_wrench @ m.Ad_wd.T
                out["tip_phantom"][sel] = m.phantom_reaction(x.f_tip_world, x.tip_world)
                if x.normal is not None:
                    normal[sel] = x.normal * x.mounted
            enabled[sel] = x.enabled
            contact[sel] = x.contact
            step[sel] = x.step
            run_no[sel] = r.run
            names[r.run] = r.name
        return Sample(t_ns=t_ns, enabled=enabled, contact=contact, step=step, run=run_no, names=names, normal=normal,
                      **out)

    # --- hysteresis along the timeline (lock held) ------------------------------------------------

    def _robot_rt(self, t_ns: np.ndarray, runs: list[Run]) -> np.ndarray:
        """The robot's true (roll, tilt) at t_ns, (N, 2)."""
        out = np.zeros((t_ns.size, 2))
        for r, sel in self._by_run(t_ns, runs):
            out[sel] = r.plan.robot_pose(r.rel(t_ns[sel])[0])[:, 3:5]
        return out

    def _hyst_block(self, block: int, runs: list[Run]) -> np.ndarray:
        """The operator's state after each tick of `block`, (BLOCK, 2, K). It starts relaxed at the
        epoch's first block and is carried from block to block through checkpoints at block starts,
        so a block gives the same whatever order blocks are asked for, and again after the sample
        cache forgot it. A block before the epoch, or older than the kept checkpoints, starts relaxed."""
        states = self._hyst_cache.get(block)
        if states is not None:
            return states
        span = self.model.params.hysteresis_span
        epoch = self._hyst_epoch_block
        earlier = [b for b in self._hyst_ckpt if b <= block]
        if block >= epoch and not earlier and self._hyst_pruned <= epoch:  # the chain starts here
            earlier = [epoch]
        chain = bool(earlier)
        b = max(earlier) if chain else block
        while True:
            ticks = np.arange(b * BLOCK, (b + 1) * BLOCK, dtype=np.int64)
            x = self._robot_rt(_tick_time(ticks), runs)
            state = self._hyst_ckpt.get(b) if chain else None
            if state is None:  # no history: relaxed at the block's first tick
                state = hysteresis_relaxed(x[0, 0], x[0, 1])
                if chain:
                    self._hyst_ckpt[b] = state
            states, _ = hysteresis_run(x, state, span)
            if chain:
                self._hyst_ckpt[b + 1] = states[-1].copy()
            if b == block:
                break
            b += 1
        if len(self._hyst_ckpt) > HYST_CHECKPOINTS:
            for k in sorted(self._hyst_ckpt)[:-HYST_CHECKPOINTS]:
                del self._hyst_ckpt[k]
                self._hyst_pruned = max(self._hyst_pruned, k + 1)
        if len(self._hyst_cache) > 16:
            for k in sorted(self._hyst_cache)[:-8]:
                del self._hyst_cache[k]
        self._hyst_cache[block] = states
        return states

    def _hysteresis(self, t_ns: np.ndarray, runs: list[Run]) -> np.ndarray:
        """The operator's output (N, 2) at arbitrary times: the state after the last tick at or before
        each time, stepped once more with the pose at that time (on a tick: the tick's own output)."""
        ticks = _tick_of(t_ns)
        blocks = ticks // BLOCK
        state = np.empty((t_ns.size, 2, HYST_ELEMENTS))
        for b in np.unique(blocks):
            sel = blocks == b
            state[sel] = self._hyst_block(int(b), runs)[ticks[sel] - b * BLOCK]
        return hysteresis_step(self._robot_rt(t_ns, runs), state, self.model.params.hysteresis_span)

    def _row(self, t_ns: int) -> tuple[Sample, int]:
        tick = t_ns * TICK_HZ // 1_000_000_000
        block = tick // BLOCK
        ahead = False
        with self._lock:
            s = self._cache.get(block)
            if s is None:
                s = self._block(block)
                self._keep(block, s)
            # only inside the planned timeline: extending the idle loop is left to the on-demand path,
            # so the timeline (run numbers, plans) never depends on a thread's timing
            if (self.prefetch and tick - block * BLOCK >= BLOCK // 4 and block + 1 not in self._cache
                    and not self._prefetching
                    and self._runs and self._runs[-1].end_ns > int(_tick_time(np.array([(block + 2) * BLOCK]))[0])):
                self._prefetching = ahead = True
                gen = self._gen
        if ahead:
            threading.Thread(target=self._prefetch, args=(block + 1, gen), name="scene-prefetch", daemon=True).start()
        return s, int(tick - block * BLOCK)

    def _block(self, block: int) -> Sample:
        ticks = np.arange(block * BLOCK, (block + 1) * BLOCK, dtype=np.int64)
        return self.sample(_tick_time(ticks))  # (ticks * 1e9 would overflow int64 at epoch times)

    def _keep(self, block: int, s: Sample) -> None:
        if len(self._cache) > 16:
            for k in sorted(self._cache)[:-8]:
                del self._cache[k]
        self._cache[block] = s

    def _prefetch(self, block: int, gen: int) -> None:
        try:
            s = self._block(block)  # takes the lock only for the timeline and hysteresis parts
            with self._lock:
                if self._gen == gen and block not in self._cache:
                    self._keep(block, s)
        except Exception:  # a block it could not compute is computed on demand (and fails there, loudly)
            log.exception("scene: computing block %d ahead failed", block)
        finally:
            self._prefetching = False

    # --- force-limited drilling (docs/simulator.md) ---------------------------------------------------

    def force_limit(self, t_ns: int) -> ForceLimit | None:
        """The wall of the run at t_ns (None: no limiting). The controller asks every loop, so this
        takes no lock (a block being computed holds it for ms): a look at the kept runs, and a time
        past them is the idle loop's, which has none."""
        for r in reversed(list(self._runs)):
            if r.start_ns <= t_ns < r.end_ns:
                return r.limit
        return None

    def feedback(self, t_ns: int, scale: float, hold: bool) -> None:
        """The controller's admittance scale along the tool axis and hold-still, from t_ns (or the
        latest time already read, whichever is later: what a box has sent stays true). A hold stops
        the plan's clock: the robot stands still at the plan's instant, the hand keeps pushing as it
        did (the wrist sees it), and the run ends that much later."""
        with self._lock:
            t = max(int(t_ns), self._served + 1)
            r = self.current(t)
            if r.limit is None:
                self._lim_scale = scale
                return
            s, i = self._row(t)
            self._held(r.run, t, s.normal_at(i))  # advanced with the scale in force until now
            self._lim_scale = scale
            if hold and not r.holding:
                r.holds.append([t, HOLD_OPEN])
                if r.end_ns > t:
                    r.end_ns = HOLD_OPEN
                self._runs = [x for x in self._runs if x.start_ns < t or x is r]  # the idle loop after it: later
                self._invalidate(t)
            elif not hold and r.holding:
                r.holds[-1][1] = t
                if r.end_ns == HOLD_OPEN:
                    r.end_ns = r.planned_end_ns
                self._invalidate(t)

    def _invalidate(self, t_ns: int) -> None:
        """The timeline changed from t_ns on: blocks and hysteresis states from there are recomputed."""
        b0 = int(_tick_of(np.array([t_ns]))[0]) // BLOCK
        self._gen += 1
        for b in [b for b in self._cache if b >= b0]:
            del self._cache[b]
        for b in [b for b in self._hyst_cache if b >= b0]:
            del self._hyst_cache[b]
        for b in [b for b in self._hyst_ckpt if int(_tick_time(np.array([b * BLOCK - 1]))[0]) >= t_ns]:
            del self._hyst_ckpt[b]
        self._changed.notify_all()

    def _held(self, run: int, t_ns: int, fp: float) -> float:
        """The force the wall holds back at t_ns, N (lock held): the planned normal force `fp` minus
        what the specimen pushes back. Advanced in time order: the planned force's rise times
        (1 - scale) is held back, and it is never more than the planned force (the tool off the
        specimen: it relaxes with the contact). Times already passed are read from the history."""
        if run != self._lim_run:  # a new limited run: nothing held back yet
            self._lim_run, self._lim_t, self._lim_h, self._lim_fp = run, 0, 0.0, 0.0
            self._lim_hist = ([], [])
        if t_ns > self._lim_t:
            d = fp - self._lim_fp
            h = self._lim_h + (1.0 - self._lim_scale) * d if d > 0 else self._lim_h
            h = min(max(h, 0.0), fp)
            ts, hs = self._lim_hist
            ts.append(t_ns)
            hs.append(h)
            if len(ts) > 8192:
                del ts[:4096], hs[:4096]
            self._lim_t, self._lim_h, self._lim_fp = t_ns, h, fp
            return h
        ts, hs = self._lim_hist
        k = bisect.bisect_right(ts, t_ns) - 1
        return hs[k] if k >= 0 else 0.0

    def _held_at(self, s: Sample, i: int, t_ns: int) -> tuple[float, float]:
        """(held-back force, planned normal force) at row i of s, time t_ns; (0, 0) out of a limited contact."""
        fp = s.normal_at(i)
        if not fp > 0:
            return 0.0, 0.0
        with self._lock:
            return self._held(int(s.run[i]), t_ns, fp), fp

    # --- the Scene protocol ---------------------------------------------------------------------------

    def wrench(self, sensor: str, t_ns: int) -> Wrench:
        if sensor not in ("drill", "wrist", "phantom"):
            return (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        s, i = self._row(t_ns)
        if t_ns > self._served:
            self._served = t_ns
        row = s.rows(sensor)[i]
        h, fp = self._held_at(s, i, t_ns)
        if h > 0:  # the specimen pushes back only fp - h: the tip's share of the load shrinks
            a = h / fp
            row = [w - a * x for w, x in zip(row, s.rows("tip_" + sensor)[i], strict=True)]
        return tuple(row)  # type: ignore[return-value]

    def stall_end(self, t_ns: int) -> int | None:
        """When the link lets a state sent at t_ns through, if it stalls then (RigParams.stall_end)."""
        return self.model.params.stall_end(t_ns, self.model.seed)

    def robot_state(self, t_ns: int) -> tuple[bool, tuple[float, ...], tuple[float, ...]]:
        """What the robot controller reports at t_ns: with `pose_latency_s`/`pose_jitter_s` the state
        it had a little earlier (a REMS-like controller and link), so a stamp-paired pose lags.
        Force-limited, the tool is held back along its axis by (held-back force) / STIFFNESS_N_M."""
        p = self.model.params
        if p.pose_latency_s > 0 or p.pose_jitter_s > 0:
            t_ns -= int((p.pose_latency_s + p.pose_jitter_s * _unit_hash(t_ns, self.model.seed)) * 1e9)
        s, i = self._row(t_ns)
        pose, vel = s.rows("pose")[i], s.rows("vel")[i]
        h, _ = self._held_at(s, i, t_ns)
        if h > 0:
            dt = 5_000_000
            s0, i0 = self._row(t_ns - dt)
            h0, _ = self._held_at(s0, i0, t_ns - dt)
            axis = self.model.drill_to_world(np.array([pose[3]]), np.array([pose[4]]))[0][:, 2]
            e, de = h / STIFFNESS_N_M, (h - h0) / STIFFNESS_N_M / (dt / 1e9)
            pose = [q - e * a for q, a in zip(pose[:3], axis, strict=True)] + list(pose[3:])
            vel = [v - de * a for v, a in zip(vel[:3], axis, strict=True)] + list(vel[3:])
        return bool(s.enabled[i]), tuple(pose), tuple(vel)

    def truth(self, rdt_seq: int, ft_seq: int, t_ns: int) -> SimTruth:
        s, i = self._row(t_ns)
        h, fp = self._held_at(s, i, t_ns)
        k = 1.0 - h / fp if h > 0 else 1.0
        return SimTruth(stamp=int(t_ns), rdt_seq=int(rdt_seq), ft_seq=int(ft_seq),
                        tip_force=tuple(k * float(v) for v in s.tip_force[i]),  # type: ignore[arg-type]
                        tool_weight=tuple(float(v) for v in s.tool_weight[i]),  # type: ignore[arg-type]
                        leakage=tuple(float(v) for v in s.leakage[i]),  # type: ignore[arg-type]
                        hand_force=tuple(float(v) for v in s.hand[i]),  # type: ignore[arg-type]
                        contact=bool(s.contact[i]), scenario=s.scenario(i), step=int(s.step[i]))

    def on_record(self, sensor: str, rdt_seq: int, ft_seq: int, t_ns: int) -> None:
        if sensor == "drill" and self.truth_sink is not None:
            self.truth_sink(self.truth(rdt_seq, ft_seq, t_ns))
            self.truth_count += 1
