"""The paper's experiments as deterministic, vectorised plans: what the robot, the hand and the burr do.

A plan is built once when its scenario starts (from the current robot pose, the model and a seeded
generator) and then evaluated at any array of times: `plan.inputs(t_rel, t_abs) -> Inputs`. Plans are
pure: the same (scenario, seed, start pose, options) gives the same inputs at the same times.

| scenario | robot | hand | contact |
|---|---|---|---|
| tool-weight-sweep | moves itself over a roll × tilt grid, dwelling at each pose | none | none |
| hand-force | visits `poses` orientations spread over the range, actuators disabled at each | pushes/twists in varied directions | none |
| egg-point | hand guided | admittance + tremor | nine point contacts, 0.05-0.35 N |
| egg-path | hand guided | admittance + tremor | one circular path of fine contact |
| phantom | hand guided | admittance + tremor | coarse strokes on a bone phantom, 1-2.3 N |
| freehand | holds still, drill taken off | none on the robot | egg points with a hand-held drill |
| idle | hand guided wander | admittance + tremor | none |
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fsd_common.config import Section
from services.simulator.config import SCENARIO_OPTIONS
from services.simulator.physics import RigModel, RigParams, rotation_batch

SCENARIOS = ("tool-weight-sweep", "hand-force", "egg-point", "egg-path", "phantom", "freehand", "idle")
HOME = (0.0, 0.0, 0.0, 0.0, 0.0)

PoseFn = Callable[[np.ndarray], np.ndarray]  # s in [0, 1] (N,) -> (N, 5)


@dataclass
class Inputs:
    """What happens at N instants. Poses are (x, y, z, roll, tilt); forces in N, world axes."""

    t: np.ndarray            # s since the plan started
    pose: np.ndarray         # (N, 5) robot joints
    vel: np.ndarray          # (N, 5)
    enabled: np.ndarray      # (N,) actuators enabled
    hand_w: np.ndarray       # (N, 6) hand wrench on the sleeve, W axes, about the W origin
    f_tip_world: np.ndarray  # (N, 3) force ON the burr, world axes
    tip_world: np.ndarray    # (N, 3) burr tip position
    drill_rt: np.ndarray     # (N, 2) roll, tilt of the drill (the robot's unless freehand)
    contact: np.ndarray      # (N,) bool
    mounted: np.ndarray      # (N,) bool: drill on the robot
    step: np.ndarray         # (N,) int
    acc: np.ndarray | None = None  # (N, 5) robot joint accelerations
    normal: np.ndarray | None = None  # (N,) the planned normal force of the contact, N (force limiting)


def _mj(s: np.ndarray) -> np.ndarray:
    """Minimum-jerk blend 0 -> 1."""
    s = np.clip(s, 0.0, 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


def _blend(a: np.ndarray, b: np.ndarray, detour: np.ndarray | None = None) -> PoseFn:
    """Minimum-jerk from pose a to pose b over s in [0, 1], bulging by `detour` (sin²) mid-way if given."""
    def fn(s: np.ndarray) -> np.ndarray:
        out = a + (b - a) * _mj(s)[:, None]
        return out if detour is None else out + detour * np.sin(np.pi * s)[:, None] ** 2
    return fn


def _window(t: np.ndarray, t0: float, t1: float, ramp: float) -> np.ndarray:
    """0 outside [t0, t1], raised-cosine ramps of `ramp` s, 1 in between."""
    up = np.clip((t - t0) / ramp, 0.0, 1.0)
    down = np.clip((t1 - t) / ramp, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * np.minimum(up, down))


@dataclass
class Path:
    """Piecewise pose path: segments (t0, t1, fn(s)); before/after it holds the ends."""

    start: np.ndarray
    segments: list[tuple[float, float, PoseFn]] = field(default_factory=list)

    @property
    def end_time(self) -> float:
        return self.segments[-1][1] if self.segments else 0.0

    def last(self) -> np.ndarray:
        return self.segments[-1][2](np.ones(1))[0] if self.segments else self.start

    def move(self, to: np.ndarray, duration: float) -> Path:
        a = self.last().copy()
        b = np.asarray(to, float)
        t0 = self.end_time
        self.segments.append((t0, t0 + duration, _blend(a, b)))
        return self

    def hold(self, duration: float) -> Path:
        return self.move(self.last(), duration)

    def add(self, fn: PoseFn, duration: float) -> Path:
        t0 = self.end_time
        self.segments.append((t0, t0 + duration, fn))
        return self

    def __call__(self, t: np.ndarray) -> np.ndarray:
        out = np.broadcast_to(self.start, (t.size, 5)).copy()
        if not self.segments:
            return out
        starts = np.array([s[0] for s in self.segments])
        idx = np.searchsorted(starts, t, side="right") - 1
        for i in np.unique(idx[idx >= 0]):
            t0, t1, fn = self.segments[i]
            m = idx == i
            out[m] = fn(np.clip((t[m] - t0) / max(t1 - t0, 1e-9), 0.0, 1.0))
        return out


@dataclass
class Contact:
    t0: float
    t1: float
    level: float          # N, normal force plateau
    ramp: float
    mu: float             # tangential / normal
    lateral: np.ndarray   # fallback friction direction (world) when the tip does not slide
    phases: np.ndarray    # fluctuation phases (4,)
    fluct: float = 0.15   # relative fluctuation amplitude
    step: int = 0


@dataclass
class Push:
    t0: float
    t1: float
    force: np.ndarray     # world, N, at the grip
    torque: np.ndarray    # world, N·m
    ramp: float


@dataclass
class Plan:
    """One scenario run. `inputs(t_rel, t_abs)`: vectorised; `duration` in s."""

    name: str
    model: RigModel
    duration: float
    path: Path
    space: str = "joint"          # "joint": path gives robot joints; "tip": tip xyz + roll, tilt
    guided: bool = False          # hand = admittance wrench - tip load + tremor
    contacts: list[Contact] = field(default_factory=list)
    pushes: list[Push] = field(default_factory=list)
    hold_force: np.ndarray = field(default_factory=lambda: np.zeros(3))
    disabled: list[tuple[float, float]] = field(default_factory=list)
    steps: list[tuple[float, int]] = field(default_factory=list)
    specimen: str = "egg"
    freehand: Path | None = None  # tip-space path of the hand-held drill (robot path is `path`)
    tremor: float = 0.0
    tremor_phases: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    info: dict[str, Any] = field(default_factory=dict)

    def end_pose(self) -> np.ndarray:
        return self.robot_pose(np.array([self.duration]))[0]

    def robot_pose(self, t: np.ndarray) -> np.ndarray:
        q = self.path(t)
        if self.space == "tip":
            q = q.copy()
            q[:, :3] = self.model.ee_for_tip(q[:, :3], q[:, 3], q[:, 4])
        return q

    def inputs(self, t: np.ndarray, t_abs: np.ndarray | None = None) -> Inputs:
        m = self.model
        p = m.params
        t = np.atleast_1d(np.asarray(t, float))
        t_abs = t if t_abs is None else np.atleast_1d(np.asarray(t_abs, float))
        n = t.size
        h = 1e-3
        q3 = self.path(np.concatenate([t, t + h, t - h]))  # one evaluation for value and derivative
        pose3 = q3.copy()
        if self.space == "tip":
            pose3[:, :3] = m.ee_for_tip(q3[:, :3], q3[:, 3], q3[:, 4])
        pose, vel = pose3[:n], (pose3[n:2 * n] - pose3[2 * n:]) / (2 * h)
        acc = (pose3[n:2 * n] - 2.0 * pose + pose3[2 * n:]) / (h * h)
        enabled = np.ones(n, bool)
        for a, b in self.disabled:
            enabled &= ~((t >= a) & (t < b))
        vel[~enabled] = 0.0
        acc[~enabled] = 0.0
        follows_wrist = self.guided and p.admittance_filter_s > 0
        if follows_wrist:
            # the controller turns the wrist's wrench into v = A · LPF(W)(t - delay): the robot
            # follows the plan plus its filtered response to the hand's tremor (which the wrist feels)
            d_pos, d_vel, d_acc = (x * enabled[:, None] for x in self._tremor_motion(t_abs))
            plan_vel, plan_acc = vel.copy(), acc.copy()
            pose[:, :3] += d_pos
            vel[:, :3] += d_vel
            acc[:, :3] += d_acc
        mounted = np.full(n, self.freehand is None)
        if self.freehand is None:
            if self.space == "tip":
                tip, tip_vel = q3[:n, :3], (q3[n:2 * n, :3] - q3[2 * n:, :3]) / (2 * h)
            else:
                tip, tip_vel = m.tip_world(pose[:, :3], pose[:, 3], pose[:, 4]), vel[:, :3]
            drill_rt = pose[:, 3:5]
        else:
            f3 = self.freehand(np.concatenate([t, t + h, t - h]))
            tip, tip_vel = f3[:n, :3], (f3[n:2 * n, :3] - f3[2 * n:, :3]) / (2 * h)
            drill_rt = f3[:n, 3:5]
        # tip force: normal reaction of the specimen + friction against sliding + burr vibration
        normal_mag = np.zeros(n)
        f_tip = np.zeros((n, 3))
        step = np.zeros(n, int)
        if self.steps:
            st = np.array([s[0] for s in self.steps])
            idx = np.searchsorted(st, t, side="right") - 1
            step = np.where(idx >= 0, np.array([s[1] for s in self.steps])[np.maximum(idx, 0)], 0)
        if self.contacts:
            nrm = self._normal(tip)
            v_t = tip_vel - np.sum(tip_vel * nrm, -1, keepdims=True) * nrm
            speed = np.linalg.norm(v_t, axis=-1, keepdims=True)
            t_lo, t_hi = float(t.min()), float(t.max())
            for c in self.contacts:
                if t_hi < c.t0 or t_lo > c.t1:
                    continue
                w = _window(t, c.t0, c.t1, c.ramp)
                if not w.any():
                    continue
                tt = t - c.t0
                fl = (np.sin(2 * np.pi * 0.7 * tt + c.phases[0]) * 0.45 + np.sin(2 * np.pi * 1.9 * tt + c.phases[1]) * 0.3
                      + np.sin(2 * np.pi * 4.3 * tt + c.phases[2]) * 0.17 + np.sin(2 * np.pi * 9.1 * tt + c.phases[3]) * 0.08)
                mag = c.level * w * (1.0 + c.fluct * fl)
                still = c.lateral - (nrm @ c.lateral)[:, None] * nrm  # fallback drag, tangent to the surface
                still /= np.maximum(np.linalg.norm(still, axis=-1, keepdims=True), 1e-12)
                lat = np.where(speed > 5e-4, -v_t / np.maximum(speed, 1e-12), still)
                f_tip += mag[:, None] * (nrm + c.mu * lat)
                normal_mag += mag
        contact = normal_mag > 1e-4
        if contact.any() and p.vibration > 0:
            Rd = m.drill_to_world(drill_rt[:, 0], drill_rt[:, 1])
            ph = 2 * np.pi * p.burr_rpm / 60.0 * t_abs + 1.5 * np.sin(2 * np.pi * 0.31 * t_abs)
            amp = p.vibration * np.linalg.norm(f_tip, axis=-1)
            vib_d = np.stack([np.cos(ph), np.sin(ph), 0.3 * np.sin(2 * ph + 0.4)], -1) * amp[:, None]
            f_tip += np.einsum("nij,nj->ni", Rd, vib_d)
        f_tip[~contact] = 0.0
        # the hand on the sleeve
        hand = np.zeros((n, 6))
        tremor = self._tremor(t_abs)
        if self.guided:
            R = rotation_batch(pose[:, 3], pose[:, 4], p.roll_tilt_convention)
            v_adm = vel
            if follows_wrist:  # the wrench whose filtered, delayed response is the plan's motion
                v_adm = self._admittance_velocity(t, plan_vel, plan_acc)
            f_adm = v_adm[:, :3] / p.admittance
            cr, sr = np.cos(pose[:, 3]), np.sin(pose[:, 3])
            omega = np.stack([v_adm[:, 3], v_adm[:, 4] * cr, v_adm[:, 4] * sr], -1) / p.admittance_rot
            # the admittance law moves the robot with the external wrench at the wrist: hand + tip load
            adm_w = np.concatenate([np.einsum("nji,nj->ni", R, f_adm), np.einsum("nji,nj->ni", R, omega)], -1)
            adm_w[:, :3] = adm_w[:, :3] @ m.R_wrist
            adm_w[:, 3:] = adm_w[:, 3:] @ m.R_wrist
            Rd = m.drill_to_world(pose[:, 3], pose[:, 4])
            tip_load_w = m.tip_wrench(np.einsum("nji,nj->ni", Rd, f_tip)) @ m.Ad_wd.T
            hand = adm_w - tip_load_w * mounted[:, None] + m.hand_at_grip(pose[:, 3], pose[:, 4], tremor, np.zeros((n, 3)))
            if follows_wrist and p.inertia:  # the hand also pushes what accelerates the tool: the wrist
                hand = hand - m.inertial_loads(pose[:, 3], pose[:, 4], acc[:, :3], mounted)[1]  # reads W
        elif self.pushes or self.hold_force.any():
            fw = np.broadcast_to(self.hold_force, (n, 3)).copy() + tremor
            tw = np.zeros((n, 3))
            t_lo, t_hi = float(t.min()), float(t.max())
            for ps in self.pushes:
                if t_hi < ps.t0 or t_lo > ps.t1:
                    continue
                w = _window(t, ps.t0, ps.t1, ps.ramp)
                fw += w[:, None] * ps.force
                tw += w[:, None] * ps.torque
            hand = m.hand_at_grip(pose[:, 3], pose[:, 4], fw, tw)
        if self.freehand is not None:
            f_tip = f_tip * (1.0 + 0.04 * tremor[:, :1] / max(p.tremor, 1e-9))  # the free hand shakes more
            f_tip[~contact] = 0.0
        return Inputs(t=t, pose=pose, vel=vel, enabled=enabled, hand_w=hand, f_tip_world=f_tip, tip_world=tip,
                      drill_rt=drill_rt, contact=contact, mounted=mounted, step=step, acc=acc, normal=normal_mag)

    def _normal(self, tip: np.ndarray) -> np.ndarray:
        """Outward unit normal of the specimen (world axes) at (near) the tip."""
        m = self.model
        if self.specimen == "bone":
            return np.broadcast_to(m.R_phantom[:, 2], tip.shape)
        p = m.params
        local = (tip - m.p_phantom) @ m.R_phantom - np.asarray(p.egg_center)
        g = local / np.asarray(p.egg_axes) ** 2
        g /= np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), 1e-12)
        return g @ m.R_phantom.T

    def _admittance_velocity(self, t: np.ndarray, vel: np.ndarray, acc: np.ndarray) -> np.ndarray:
        """(v + τ·a)(t + delay): the velocity whose filtered (τ), delayed response is the plan's
        velocity at t, i.e. A times the wrist wrench that moves the robot along the plan (N, 5)."""
        p = self.model.params
        tau, delay = p.admittance_filter_s, p.admittance_delay_s
        if delay > 0:
            h = 1e-3
            n = t.size
            q3 = self.robot_pose(np.concatenate([t + delay, t + delay + h, t + delay - h]))
            vel = (q3[n:2 * n] - q3[2 * n:]) / (2 * h)
            acc = (q3[n:2 * n] - 2.0 * q3[:n] + q3[2 * n:]) / (h * h)
        return vel + tau * acc

    def _tremor_motion(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The robot's response to the hand's tremor force (world axes, `_tremor`) through the
        admittance: each sinusoid filtered (gain 1/√(1+(ωτ)²), phase -atan(ωτ)) and delayed; its
        position, velocity and acceleration (N, 3) each. A few µm: it is the tool's inertial load
        that the wrist's tremor predicts, not the contact (the tip's sliding uses the plan's speed)."""
        n = t.size
        z = np.zeros((n, 3))
        p = self.model.params
        if self.tremor <= 0:
            return z, z.copy(), z.copy()
        f = np.array([8.3, 9.7, 11.1])
        w = 2 * np.pi * f
        gain = 1.0 / np.sqrt(1.0 + (w * p.admittance_filter_s) ** 2)
        lag = np.arctan(w * p.admittance_filter_s)
        amp = p.admittance * self.tremor / np.sqrt(3) / np.sqrt(1.5) * gain
        pos, vel, acc = z.copy(), z.copy(), z.copy()
        td = t - p.admittance_delay_s
        for k in range(3):
            ph = w[None, :] * td[:, None] + self.tremor_phases[k][None, :] - lag[None, :]
            vel[:, k] = np.sum(amp * np.sin(ph), -1)
            pos[:, k] = np.sum(-amp / w * np.cos(ph), -1)
            acc[:, k] = np.sum(amp * w * np.cos(ph), -1)
        return pos, vel, acc

    def _tremor(self, t: np.ndarray) -> np.ndarray:
        if self.tremor <= 0:
            return np.zeros((t.size, 3))
        f = np.array([8.3, 9.7, 11.1])
        ph = self.tremor_phases
        return self.tremor / np.sqrt(3) * np.stack(
            [np.sum(np.sin(2 * np.pi * f[None, :] * t[:, None] + ph[k][None, :]), -1) / np.sqrt(1.5) for k in range(3)], -1)


# --- builders -----------------------------------------------------------------------------------------


def build_plan(name: str, model: RigModel, start_pose: np.ndarray | tuple[float, ...] = HOME, *,
               options: Mapping[str, Any] | None = None, run: int = 0) -> Plan:
    """The plan of scenario `name` starting at `start_pose`; `run` numbers repeated runs of one seed.

    Options (all optional): speed (time scale, 2 = twice as fast), and per scenario: grid, dwell, move,
    jitter, shuttle (tool-weight-sweep); trials, pushes, poses (hand-force); points (egg-point, freehand); path_s
    (egg-path); strokes (phantom); duration (idle).
    """
    if name not in _BUILDERS:
        raise ValueError(f"unknown scenario {name!r} (known: {', '.join(SCENARIOS)})")
    opts = dict(options or {})
    unknown = sorted(set(opts) - {"speed", *OPTIONS[name]}, key=str)
    if unknown:
        raise ValueError(f"scenario {name}: unknown option(s) {unknown} (known: speed, {', '.join(OPTIONS[name])})")
    try:
        speed = float(opts.pop("speed", 1.0))
    except (TypeError, ValueError):
        raise ValueError(f"scenario {name}: speed must be a number") from None
    if not 0 < speed < math.inf:
        raise ValueError(f"scenario {name}: speed must be a finite number > 0")
    rng = model.rng(f"plan:{name}:{run}")
    try:
        plan = _BUILDERS[name](model, np.asarray(start_pose, float), rng, opts, 1.0 / speed)
    except (TypeError, ValueError, ZeroDivisionError) as exc:  # e.g. points: abc, grid: 0
        raise ValueError(f"scenario {name}: options {opts}: {exc}") from None
    plan.tremor_phases = rng.uniform(0, 2 * np.pi, (3, 3))
    return plan


def _sweep(model: RigModel, q0: np.ndarray, rng: np.random.Generator, o: dict[str, Any], k: float) -> Plan:
    """Serpentine over an n × n roll/tilt grid, dwelling at each pose. Interior poses are jittered by up
    to `jitter` of a grid step (seeded per run), so repeated sweeps visit different poses and a fit
    over several sweeps is checked between the grid lines of any one of them; the range edges stay.

    Each move between poses also shuttles the tool `shuttle` m (default 4 mm) out and back along x, y
    or z in turn, so the sweep's moving samples carry a linear acceleration: the tool's inertial mass
    is identified from them (`fsd calibrate tool-weight`), which the dwell samples cannot give (the
    cable's weight on the drill is not inertial mass). The dwell poses are where they were."""
    p = model.params
    n = int(o.get("grid", 6))
    dwell, move = float(o.get("dwell", 0.5)) * k, float(o.get("move", 0.3)) * k
    jitter = float(o.get("jitter", 0.35))
    shuttle = float(o.get("shuttle", 0.004))
    rolls = np.linspace(*p.roll_range, n)
    tilts = np.linspace(*p.tilt_range, n)
    step_r = (p.roll_range[1] - p.roll_range[0]) / max(n - 1, 1)
    step_t = (p.tilt_range[1] - p.tilt_range[0]) / max(n - 1, 1)
    path = Path(q0)
    steps: list[tuple[float, int]] = []
    poses: list[tuple[float, float]] = []
    first = True
    for i in range(n):
        for j in (range(n) if i % 2 == 0 else range(n - 1, -1, -1)):
            roll = rolls[j] + (rng.uniform(-jitter, jitter) * step_r if 0 < j < n - 1 else 0.0)
            tilt = tilts[i] + (rng.uniform(-jitter, jitter) * step_t if 0 < i < n - 1 else 0.0)
            to = np.array([q0[0], q0[1], q0[2], roll, tilt])
            if first or shuttle == 0:
                path.move(to, 1.0 * k if first else move)
            else:
                out = np.zeros(5)
                out[len(steps) % 3] = shuttle * (1 if len(steps) % 2 else -1)
                here = path.last().copy()
                path.add(_blend(here, to, detour=out), move)
            first = False
            steps.append((path.end_time, len(steps)))
            poses.append((float(roll), float(tilt)))
            path.hold(dwell)
    return Plan("tool-weight-sweep", model, path.end_time, path, steps=steps, info={"poses": poses})


TWIST_MAX_NM = 1.2  # sleeve torque of a reorientation: the approaches' (APPROACH_RAD_S) and then some
# how fast a surgeon brings the tool over the specimen; the `speed` option compresses dwell and
# drilling time, not these (a 4 N·m swing at speed 2 read as 1.6 N of tip force)
APPROACH_M_S = 0.08
APPROACH_RAD_S = 0.3


def approach_time(a: np.ndarray, b: np.ndarray, nominal: float) -> float:
    """Duration of a move from pose a to b (x, y, z, roll, tilt): the nominal time, or longer if
    the tip would move faster than APPROACH_M_S or the tool turn faster than APPROACH_RAD_S (a
    minimum-jerk move peaks at 1.875x its mean speed)."""
    d_pos = float(np.linalg.norm(np.asarray(b[:3]) - np.asarray(a[:3])))
    d_ang = float(np.max(np.abs(np.asarray(b[3:]) - np.asarray(a[3:]))))
    return max(nominal, 1.875 * d_pos / APPROACH_M_S, 1.875 * d_ang / APPROACH_RAD_S)


HAND_POSE_RAD_S = 1.0


def hand_force_poses(p: RigParams, rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 2) roll, tilt for one hand-force run: a Latin hypercube over 90 % of the robot's range, so
    even three poses span the orientations drilling uses (the paper: data "collected at different
    robot orientations"). One random pose per run left the drilling poses outside the model's
    training domain, so the linear fallback removed the leakage there (docs/calibration.md)."""
    u = np.column_stack([(rng.permutation(n) + rng.uniform(size=n)) / n for _ in range(2)])
    lo = np.array([p.roll_range[0], p.tilt_range[0]]) * 0.9
    hi = np.array([p.roll_range[1], p.tilt_range[1]]) * 0.9
    return lo + u * (hi - lo)


def _hand_force(model: RigModel, q0: np.ndarray, rng: np.random.Generator, o: dict[str, Any], k: float) -> Plan:
    p = model.params
    trials, pushes = int(o.get("trials", 3)), int(o.get("pushes", 8))
    n_poses = max(1, int(o.get("poses", 3)))
    path = Path(q0)
    plan_pushes: list[Push] = []
    disabled: list[tuple[float, float]] = []
    steps: list[tuple[float, int]] = []
    pairs = 0  # mirrored pairs of pushes so far (below)
    for _ in range(trials):
        poses = hand_force_poses(p, rng, n_poses)
        in_trial = 0  # pushes so far in this trial: every second one mirrors the one before
        for j, (roll, tilt) in enumerate(poses):
            # the trial's pushes shared over its poses (the first ones get the remainder)
            at_pose = pushes // n_poses + (1 if j < pushes % n_poses else 0)
            if at_pose == 0:
                continue
            target = np.array([q0[0], q0[1], q0[2], roll, tilt])
            # no drilling here: the robot may turn faster than an approach (1 rad/s peak at most)
            turn = float(np.max(np.abs(target[3:] - path.last()[3:])))
            path.move(target, max(1.2 * k, 1.875 * turn / HAND_POSE_RAD_S)).hold(0.3 * k)
            t_dis = path.end_time
            for _ in range(at_pose):
                t0 = path.end_time
                in_trial += 1
                if in_trial % 2 == 1:
                    d = rng.normal(size=3)
                    d /= np.linalg.norm(d)
                    e = rng.normal(size=3)
                    force = rng.uniform(1.5, 7.0)
                    # every other pair also twists the sleeve the way reorienting the tool does (a
                    # surgeon swinging it into place applies N·m, not tenths): the model must have seen
                    # that range, or every approach reads as tip force (docs/calibration.md, "what
                    # range to cover"). Those twists turn about each axis in turn (x, y, z, with a
                    # random tilt off it): random axes alone left one axis short of what an
                    # approach applies (0.41 trained against 0.51 N·m needed)
                    pairs += 1
                    if pairs % 2 == 1:
                        twist = rng.uniform(0.0, 0.25)
                    else:
                        twist = rng.uniform(0.5, TWIST_MAX_NM)
                        e = 0.5 * e / np.linalg.norm(e)
                        e[(pairs // 2 - 1) % 3] += 1.0
                    e /= np.linalg.norm(e)
                else:
                    # the mirror of the push before (the same pose, unless that one's pushes ran
                    # out): guiding wrenches go both ways, and the model's domain is a box per
                    # feature, so random directions alone left one sign of an axis short (a wrist
                    # torque of -0.47 N·m on an approach against -0.21 trained)
                    d, e = -d, -e
                plan_pushes.append(Push(t0, t0 + 1.4 * k, d * force, e * twist, 0.45 * k))
                steps.append((t0, len(steps)))
                path.hold(1.6 * k)
            disabled.append((t_dis, path.end_time))
    hold = rng.normal(size=3)
    hold *= 0.3 / np.linalg.norm(hold)
    return Plan("hand-force", model, path.end_time, path, pushes=plan_pushes, disabled=disabled, steps=steps,
                hold_force=hold, tremor=p.tremor)


def _egg_points(model: RigModel, n_points: int, rng: np.random.Generator) -> np.ndarray:
    """Points on the top of the egg (world), a 3x3-style grid 6 mm apart around the apex."""
    p = model.params
    a, _, c = p.egg_axes
    side = int(np.ceil(np.sqrt(n_points)))
    g = (np.arange(side) - (side - 1) / 2) * 0.006
    xy = np.array([(x, y) for y in g for x in g])[:n_points] + rng.normal(scale=0.0007, size=(n_points, 2))
    z = c * np.sqrt(np.clip(1.0 - (xy[:, 0] ** 2 + xy[:, 1] ** 2) / a**2, 0.0, 1.0))
    local = np.column_stack([xy, z]) + np.asarray(p.egg_center)
    return model.specimen_to_world(local)


def _tool_axis(model: RigModel, roll: float, tilt: float) -> np.ndarray:
    return model.drill_to_world(np.array([roll]), np.array([tilt]))[0][:, 2]


def _points(model: RigModel, q0: np.ndarray, rng: np.random.Generator, o: dict[str, Any], k: float,
            name: str, freehand: bool) -> Plan:
    p = model.params
    n = int(o.get("points", 9 if not freehand else 6))
    roll = 0.12 + rng.uniform(-0.05, 0.05) if not freehand else 0.2
    tilt = -0.08 + rng.uniform(-0.05, 0.05) if not freehand else 0.0
    axis = _tool_axis(model, roll, tilt)
    pts = _egg_points(model, n, rng)
    tip0 = model.tip_world(q0[None, :3], q0[3:4], q0[4:5])[0]
    tp = Path(np.array([*tip0, q0[3], q0[4]]))
    contacts: list[Contact] = []
    steps: list[tuple[float, int]] = []
    for i, pt in enumerate(pts):
        hover = pt - 0.004 * axis
        to = np.array([*hover, roll, tilt])
        tp.move(to, approach_time(tp.last(), to, 1.2 * k) if i == 0 else 0.6 * k)
        tp.move(np.array([*pt, roll, tilt]), 0.35 * k)
        t0 = tp.end_time
        tp.hold(1.7 * k)
        lat = rng.normal(size=3)
        contacts.append(Contact(t0 - 0.02 * k, t0 + 1.7 * k, float(rng.uniform(0.05, 0.35)), 0.35 * k,
                                0.25, lat / np.linalg.norm(lat), rng.uniform(0, 2 * np.pi, 4),
                                fluct=0.2 if not freehand else 0.3, step=i))
        steps.append((t0 - 0.4 * k, i))
        tp.move(np.array([*hover, roll, tilt]), 0.35 * k)
    if freehand:
        still = Path(q0)
        still.hold(tp.end_time)
        return Plan(name, model, tp.end_time, still, contacts=contacts, steps=steps, freehand=tp,
                    tremor=p.tremor * 2.0, info={"points": pts.tolist()})
    return Plan(name, model, tp.end_time, tp, space="tip", guided=True, contacts=contacts, steps=steps,
                tremor=p.tremor, info={"points": pts.tolist()})


def _egg_point(model: RigModel, q0: np.ndarray, rng: np.random.Generator, o: dict[str, Any], k: float) -> Plan:
    return _points(model, q0, rng, o, k, "egg-point", freehand=False)


def _freehand(model: RigModel, q0: np.ndarray, rng: np.random.Generator, o: dict[str, Any], k: float) -> Plan:
    return _points(model, q0, rng, o, k, "freehand", freehand=True)


def _egg_path(model: RigModel, q0: np.ndarray, rng: np.random.Generator, o: dict[str, Any], k: float) -> Plan:
    p = model.params
    a, _, c = p.egg_axes
    roll, tilt = 0.1 + rng.uniform(-0.05, 0.05), -0.05 + rng.uniform(-0.05, 0.05)
    axis = _tool_axis(model, roll, tilt)
    radius = float(o.get("radius", 0.007))
    z = c * np.sqrt(1.0 - (radius / a) ** 2)
    ctr = np.asarray(p.egg_center)
    phi0 = rng.uniform(0, 2 * np.pi)

    def circle(s: np.ndarray) -> np.ndarray:
        phi = phi0 + 2 * np.pi * _mj(s)
        local = np.stack([radius * np.cos(phi), radius * np.sin(phi), np.full_like(phi, z)], -1) + ctr
        w = model.specimen_to_world(local)
        return np.column_stack([w, np.full(s.size, roll), np.full(s.size, tilt)])

    start = circle(np.zeros(1))[0, :3]
    tip0 = model.tip_world(q0[None, :3], q0[3:4], q0[4:5])[0]
    tp = Path(np.array([*tip0, q0[3], q0[4]]))
    to = np.array([*(start - 0.004 * axis), roll, tilt])
    tp.move(to, approach_time(tp.last(), to, 1.2 * k))
    tp.move(np.array([*start, roll, tilt]), 0.4 * k)
    t0 = tp.end_time
    path_s = float(o.get("path_s", 14.0)) * k
    tp.add(circle, path_s)
    tp.move(np.array([*(start - 0.004 * axis), roll, tilt]), 0.4 * k)
    lat = rng.normal(size=3)
    contacts = [Contact(t0 - 0.02 * k, t0 + path_s, float(rng.uniform(0.15, 0.25)), 0.6 * k, 0.35,
                        lat / np.linalg.norm(lat), rng.uniform(0, 2 * np.pi, 4), fluct=0.25)]
    return Plan("egg-path", model, tp.end_time, tp, space="tip", guided=True, contacts=contacts,
                steps=[(0.0, 0), (t0, 1), (t0 + path_s, 2)], tremor=p.tremor,
                info={"radius": radius, "path_s": path_s})


def _phantom(model: RigModel, q0: np.ndarray, rng: np.random.Generator, o: dict[str, Any], k: float) -> Plan:
    p = model.params
    n = int(o.get("strokes", 8))
    roll, tilt = 0.35, 0.2  # tool ~13° off the surface normal: coarse drilling pushes along the tool
    axis = _tool_axis(model, roll, tilt)
    tip0 = model.tip_world(q0[None, :3], q0[3:4], q0[4:5])[0]
    tp = Path(np.array([*tip0, q0[3], q0[4]]))
    contacts: list[Contact] = []
    steps: list[tuple[float, int]] = []
    levels = rng.uniform(1.0, 2.0, n)
    levels[rng.integers(n)] = 2.0  # the deepest stroke
    for i in range(n):
        a_loc = np.array([*rng.uniform(-0.006, 0.006, 2), p.bone_surface])
        d = rng.normal(size=2)
        d /= np.linalg.norm(d)
        b_loc = a_loc + np.array([*(0.012 * d), 0.0])
        a, b = model.specimen_to_world(a_loc)[0], model.specimen_to_world(b_loc)[0]
        to = np.array([*(a - 0.002 * axis), roll, tilt])
        tp.move(to, approach_time(tp.last(), to, 1.2 * k) if i == 0 else 0.4 * k)
        tp.move(np.array([*a, roll, tilt]), 0.3 * k)
        t0 = tp.end_time
        tp.move(np.array([*b, roll, tilt]), 1.4 * k)
        lat = rng.normal(size=3)
        contacts.append(Contact(t0 - 0.05 * k, t0 + 1.4 * k, float(levels[i]), 0.25 * k, 0.45,
                                lat / np.linalg.norm(lat), rng.uniform(0, 2 * np.pi, 4), fluct=0.15, step=i))
        steps.append((t0 - 0.3 * k, i))
        tp.move(np.array([*(b - 0.002 * axis), roll, tilt]), 0.3 * k)
    return Plan("phantom", model, tp.end_time, tp, space="tip", guided=True, contacts=contacts, steps=steps,
                specimen="bone", tremor=p.tremor)


def _idle(model: RigModel, q0: np.ndarray, rng: np.random.Generator, o: dict[str, Any], k: float) -> Plan:
    p = model.params
    duration = float(o.get("duration", 15.0)) * k
    path = Path(q0)
    n = 5
    home = np.array(HOME)
    for _ in range(n):
        q = home + np.array([*rng.uniform(-0.02, 0.02, 3), rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15)])
        path.move(q, duration / n)
    return Plan("idle", model, duration, path, guided=True, tremor=p.tremor)


BRAKE_S = 0.3  # how long a hand on a moving tool takes to bring it to rest before a new scenario


def brake_plan(model: RigModel, q0: np.ndarray, v0: np.ndarray, a0: np.ndarray, duration: float = BRAKE_S) -> Plan:
    """The robot brought to rest from pose q0, velocity v0 and acceleration a0 (joint space, per s)
    over `duration`, guided like idle: a quartic with the start's pose, velocity and acceleration
    and zero velocity and acceleration at the end. A scenario that supersedes a moving one starts
    after it; before, the velocity stepped to zero in one tick, which no robot does and which a
    compensator's acceleration estimate reads as a jolt of newtons."""
    T = float(duration)
    c4 = (v0 + a0 * T / 2) / (2 * T**3)
    c3 = -(2 * a0 / 3 + v0 / T) / T

    lead = 0.01  # the polynomial from 10 ms before the start, so derivatives taken at the start are whole

    def fn(s: np.ndarray) -> np.ndarray:
        tau = (s * (T + lead) - lead)[:, None]
        return q0 + v0 * tau + a0 * tau**2 / 2 + c3 * tau**3 + c4 * tau**4

    path = Path(np.asarray(q0, float), [(-lead, T, fn)])
    return Plan("idle", model, T, path, guided=True, tremor=model.params.tremor)


# the options each builder reads (besides speed), as the session file's simulator.scenarios spells
# them; build_plan() refuses others, so a typo in --set is not ignored either
OPTIONS: dict[str, tuple[str, ...]] = {
    name: tuple(k for k in sec.fields if k != "speed")
    for name, sec in SCENARIO_OPTIONS.fields.items() if isinstance(sec, Section)
}

_BUILDERS: dict[str, Callable[[RigModel, np.ndarray, np.random.Generator, dict[str, Any], float], Plan]] = {
    "tool-weight-sweep": _sweep,
    "hand-force": _hand_force,
    "egg-point": _egg_point,
    "egg-path": _egg_path,
    "phantom": _phantom,
    "freehand": _freehand,
    "idle": _idle,
}
