"""Rig physics: the force-sensing drill of the paper on a roll/tilt robot, as pure vectorised functions.

Frames (docs/simulator.md has the picture):

- world: z up, gravity (0, 0, -g); the robot end-effector E sits at (x, y, z) with orientation
  R(roll, tilt) = Rx(roll) @ Ry(tilt) (fsd_common/kinematics.py).
- wrist sensor W: on E at its origin, mounting rotation `wrist_mount` (identity by default).
- drill sensor D (ATI Nano43): at `drill_position` in E, mounting rotation `drill_mount` (the dovetail
  angle); +z of D is the tool axis, pointing from the sensor to the burr.
- burr tip: at `tip_position` in D (default (0, 0, tip_offset)).
- phantom sensor P (ATI Gamma under the egg / bone phantom): fixed in the world at `phantom_position`
  with rotation `phantom_mount`.

Sign convention of every sensor: it reads the sum of the external loads on the body it carries (the
paper's F_TW = R·m·g, tau_TW = C × F_TW), torque about its own origin, in its own axes, SI units.

Load path: burr tip -> drill -> clamp -> drill sensor -> sleeve -> dovetail -> E -> wrist sensor.

    drill   = bias + tool_weight(roll, tilt) + leakage(hand) + [f_tip, r_tip × f_tip]
    wrist   = bias + hand + Ad(D->W)·(tool_weight + tip wrench) + sleeve weight (+ holder cable)
    phantom = bias + specimen weight + reaction of the tip force, about the phantom origin

The leakage is an internal load path (part of the hand wrench routed through the drill sensor by the
compliance of the printed parts), so the wrist sees the hand wrench once, not hand + leakage.

Everything here is deterministic and takes numpy arrays of shape (N,) / (N, 3) / (N, 6); noise
and quantisation live in `SensorSpec.transduce` (used by the simulated boxes and by `RigModel.measure`).
The one history-dependent load, the hysteresis of the cables and printed parts (`RigParams.hysteresis`),
takes its state explicitly: `RigModel.hysteresis(roll, tilt, state)` runs the operator along a
trajectory and returns the state to continue from; the scene carries it along its timeline.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fsd_common.kinematics import G
from fsd_common.rig import CONVENTIONS, rotation_in_world

Vec3 = tuple[float, float, float]
Vec6 = tuple[float, float, float, float, float, float]

SENSORS = ("drill", "wrist", "phantom")


# --- small vectorised helpers -----------------------------------------------------------------------


def rotation_batch(roll: np.ndarray, tilt: np.ndarray, convention: str = "roll-tilt") -> np.ndarray:
    """R(roll, tilt) for arrays of angles, (N, 3, 3) (scalars: (3, 3)): Rx(roll) @ Ry(tilt), or for a
    robot that composes them the other way Ry(tilt) @ Rx(roll) (fsd_common.rig)."""
    return rotation_in_world(roll, tilt, convention).reshape(np.shape(roll) + (3, 3))


def rpy_matrix(rpy_deg: Vec3) -> np.ndarray:
    """Rz(yaw) @ Ry(pitch) @ Rx(roll) from (roll, pitch, yaw) in degrees."""
    a, b, c = (math.radians(v) for v in rpy_deg)
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(c), math.sin(c)
    rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    return rz @ ry @ rx


def wrench_transform(R_ab: np.ndarray, p_ab: np.ndarray) -> np.ndarray:
    """6x6 map of a wrench (about the origin of frame b, in b axes) to frame a: F_a = R F_b,
    tau_a = R tau_b + p × (R F_b), with p the origin of b in a (a axes)."""
    px = np.array([[0.0, -p_ab[2], p_ab[1]], [p_ab[2], 0.0, -p_ab[0]], [-p_ab[1], p_ab[0], 0.0]])
    out = np.zeros((6, 6))
    out[:3, :3] = R_ab
    out[3:, 3:] = R_ab
    out[3:, :3] = px @ R_ab
    return out


def _rotate(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """R (3,3) or (N,3,3) applied to v (N,3)."""
    if R.ndim == 2:
        return v @ R.T
    return np.einsum("nij,nj->ni", R, v)


def _rotate_t(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rᵀ v for R (3,3) or (N,3,3) and v (N,3)."""
    if R.ndim == 2:
        return v @ R
    return np.einsum("nji,nj->ni", R, v)


def _wrench(f: np.ndarray, p: np.ndarray) -> np.ndarray:
    """[f, p × f] for f (N,3) and p (3,) or (N,3)."""
    return np.concatenate([f, np.cross(np.broadcast_to(p, f.shape), f)], axis=-1)


# --- parameters -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SensorSpec:
    """One F/T transducer: resolution (quantisation step), range (saturation), noise, bias, drift.

    Forces in N, torques in N·m. `drift` is the thermal drift reached after a long time
    (bias(t) = bias + drift · (1 - exp(-t / drift_tau_s))), applied only when RigParams.thermal_drift.
    """

    product: str
    resolution_force: float
    resolution_torque: float
    range_force: float
    range_torque: float
    noise_force: float
    noise_torque: float
    bias: Vec6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    drift: Vec6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    drift_tau_s: float = 900.0

    def bias_at(self, t_s: np.ndarray, drift_on: bool) -> np.ndarray:
        """The bias wrench at times t_s (s since the scene epoch): shape (N, 6)."""
        t_s = np.atleast_1d(np.asarray(t_s, dtype=float))
        b = np.broadcast_to(np.asarray(self.bias), (t_s.size, 6)).copy()
        if drift_on:
            b += np.outer(1.0 - np.exp(-np.maximum(t_s, 0.0) / self.drift_tau_s), np.asarray(self.drift))
        return b

    def transduce(self, w: np.ndarray, gauss: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """What the transducer reports for the load w (N,6): + noise (gauss: standard normals (N,6)),
        quantised to the resolution, clamped to the range. Returns (reading, saturated (N,) bool)."""
        w = np.atleast_2d(np.asarray(w, dtype=float))
        std = np.array([self.noise_force] * 3 + [self.noise_torque] * 3)
        res = np.array([self.resolution_force] * 3 + [self.resolution_torque] * 3)
        rng_ = np.array([self.range_force] * 3 + [self.range_torque] * 3)
        x = w + (gauss * std if gauss is not None else 0.0)
        x = np.round(x / res) * res
        sat = np.any(np.abs(x) > rng_, axis=-1)
        return np.clip(x, -rng_, rng_), sat


def _nano43() -> SensorSpec:
    # range 18 N / 250 N·mm and resolution 0.004 N / 0.05 N·mm: from the paper (ATI Nano43)
    return SensorSpec("Nano43", 0.004, 0.05e-3, 18.0, 0.25, 0.005, 0.08e-3,
                      bias=(0.35, -0.22, 0.61, 4.1e-3, -2.7e-3, 1.3e-3),
                      drift=(0.04, -0.03, 0.08, 0.6e-3, -0.4e-3, 0.2e-3))


def _wrist() -> SensorSpec:
    # assumed (ATI Mini45-class on the REMS wrist); not in the paper
    return SensorSpec("Mini45", 1 / 16, 1 / 752, 145.0, 5.0, 0.03, 0.7e-3,
                      bias=(-1.2, 0.8, 2.4, 0.031, -0.018, 0.006),
                      drift=(0.3, -0.2, 0.5, 0.004, 0.003, -0.002))


def _gamma() -> SensorSpec:
    # assumed (ATI Gamma SI-32-2.5 class); the paper names the Gamma but gives no numbers
    return SensorSpec("Gamma", 1 / 160, 1 / 2000, 32.0, 2.5, 0.005, 0.4e-3,
                      bias=(0.12, 0.31, -0.45, 0.004, 0.002, -0.003),
                      drift=(0.05, 0.05, 0.1, 0.001, 0.001, 0.0005))


def _default_leak_linear() -> tuple[Vec6, ...]:
    # drill-frame fraction of the hand wrench that leaks through the drill sensor (6x6, D axes):
    # dominant diagonal plus small cross terms; little axial (fz) leakage, as the paper's table
    # suggests (linear regression barely helped fz)
    return (
        (0.045, 0.006, 0.000, 0.00, 0.10, 0.00),
        (-0.004, 0.060, 0.002, -0.12, 0.00, 0.00),
        (0.002, 0.003, 0.006, 0.00, 0.00, 0.00),
        (0.000, -0.0025, 0.000, 0.030, 0.004, 0.00),
        (0.0022, 0.000, 0.000, -0.003, 0.026, 0.00),
        (0.000, 0.000, 0.000, 0.00, 0.00, 0.040),
    )


def _default_leak_quadratic() -> Vec6:
    # smaller nonlinear term: q_i · h_i · |h_i| on the hand wrench in D axes (stiffening of printed parts)
    return (0.0025, 0.0030, 0.0040, 0.02, 0.02, 0.015)


@dataclass(frozen=True)
class RigParams:
    """The TRUE rig. Lengths m, masses kg, angles deg (mounts) / rad (ranges), forces N, torques N·m.

    `RigParams.from_config(mapping)` overrides any field from the session's `simulator.physics`.
    """

    # drill assembly distal to the drill sensor (drill + clamp + burr): mass 0.2-0.4 kg (issue 3)
    drill_mass: float = 0.30
    drill_com: Vec3 = (0.0032, -0.0024, 0.031)         # in D: centre of mass off the sensor origin
    drill_mount_rpy_deg: Vec3 = (145.0, 0.0, 20.0)     # D in E: the dovetail angle (tool points down)
    drill_position: Vec3 = (0.0, 0.035, -0.06)         # D origin in E
    wrist_mount_rpy_deg: Vec3 = (0.0, 0.0, 0.0)        # W in E
    tip_offset: float = 0.125                          # burr tip along the tool axis (+z of D), m
    tip_position: Vec3 | None = None                   # overrides (0, 0, tip_offset) when given
    # sleeve (held by the surgeon, carries the dovetail and the cable holder), weighs on the wrist only
    sleeve_mass: float = 0.18
    sleeve_com: Vec3 = (0.004, 0.022, -0.035)          # in E
    grip_position: Vec3 = (0.0, 0.03, -0.05)           # where the hand holds the sleeve, in E
    # cables (drill motor + sensor): slack shifts the effective CoM and adds a force that varies
    # nonlinearly with roll/tilt (largest when the cables bend with tilt, as the paper reports)
    cable: bool = True
    cable_mass: float = 0.06                           # cable mass carried by the drill side
    cable_com: Vec3 = (0.0, -0.01, 0.012)              # in D, at the neutral pose
    cable_com_shift: Vec3 = (0.014, 0.010, 0.006)      # CoM excursion amplitudes (m)
    cable_tension: float = 0.10                        # N, nonlinear tension at the cable exit
    cable_exit: Vec3 = (0.0, -0.014, -0.02)            # in D
    cable_direction: Vec3 = (0.2, -0.9, -0.4)          # tension direction in D (normalised)
    holder_cable_mass: float = 0.04                    # cable part hanging from the sleeve's holder
    holder_position: Vec3 = (0.0, 0.05, -0.02)         # in E
    # hand-force leakage into the drill sensor (D axes, acting on the hand wrench moved to D)
    leak_linear: tuple[Vec6, ...] = field(default_factory=_default_leak_linear)
    leak_quadratic: Vec6 = field(default_factory=_default_leak_quadratic)
    # tip contact
    vibration: float = 0.06                            # burr vibration amplitude, fraction of |f_tip|
    burr_rpm: float = 61700.0                          # rotation frequency of the vibration
    # phantom (ground truth) sensor, fixed in the world
    phantom_mount_rpy_deg: Vec3 = (1.5, -2.0, 30.0)
    phantom_position: Vec3 = (0.021, -0.037, -0.245)
    specimen_mass: float = 0.12                        # egg / phantom + holder on the Gamma
    specimen_com: Vec3 = (0.002, -0.001, 0.03)         # in P
    egg_center: Vec3 = (0.0, 0.0, 0.045)               # egg centre in P
    egg_axes: Vec3 = (0.021, 0.021, 0.028)             # egg semi-axes (upright ellipsoid)
    bone_surface: float = 0.035                        # bone phantom top surface height in P
    # admittance of the cooperative controller (what the hand must push to move the robot)
    admittance: float = 0.02                           # (m/s) per N
    admittance_rot: float = 0.5                        # (rad/s) per N·m
    # how the controller turns the wrist's wrench into motion: v(t) = A · LPF(W)(t - delay), a
    # first-order filter of this time constant and a servo delay. 0, 0: the robot's velocity is the
    # hand's admittance response at once (the wrist then feels the tool's inertia as a lag, and
    # says nothing the robot's own states will not). With a filter, the robot follows what its
    # wrist measures, hand tremor and the force that accelerates the tool included, as an
    # admittance robot does: the wrist then leads the motion (issue 27).
    admittance_filter_s: float = 0.0
    admittance_delay_s: float = 0.0
    tremor: float = 0.06                               # hand tremor amplitude, N
    # joint ranges (rad / m) covered by sweeps and random poses
    roll_range: tuple[float, float] = (-0.6, 0.6)
    tilt_range: tuple[float, float] = (-0.5, 0.5)
    # d'Alembert forces of the drill and sleeve under end-effector acceleration (the paper's
    # quasi-static pipeline cannot remove them); off by default, not part of the ground truth
    inertia: bool = False
    # how the robot composes its roll and tilt joints (fsd_common.rig): a rig that does it the other
    # way is what a physics tool-weight fit with the wrong convention meets
    roll_tilt_convention: str = "roll-tilt"
    # the realistic profile's effects (PROFILES; docs/simulator.md tabulates them with sources)
    burr_radius: float = 0.0          # m: the burr touches the specimen on its side, off the tool axis
    # how the burr's contact force acts: "rim" at the point of its side opposite the lateral force (a
    # cutting edge), or "sphere", normal to a spherical burr's surface, so its line passes through
    # the burr's centre wherever it touches (what `rig.burr_radius_m` describes; issue 28)
    burr_contact: str = "rim"
    motor_vibration: float = 0.0      # N: the spinning motor shakes the drill sensor while drilling, contact or not
    pose_latency_s: float = 0.0       # s: the robot reports the pose it had this long ago ...
    pose_jitter_s: float = 0.0        # s: ... plus up to this much more, varying sample to sample
    # the robot link stalls: every `pose_stall_every_s` (on average) no state arrives for 50-100 % of
    # `pose_stall_s`, then the held states come at once (a rosbridge server or a busy controller PC)
    pose_stall_every_s: float = 0.0
    pose_stall_s: float = 0.0
    # hysteresis of the cables and the printed parts: a Prandtl-Ishlinskii operator on roll and tilt
    # (RigModel.hysteresis); the same pose reached from opposite directions reads differently by the
    # loop width (+width/2 coming one way, -width/2 the other, once the turn exceeds the span)
    hysteresis: bool = False
    hysteresis_force: float = 0.015   # N: loop width per joint on the drill sensor, at the cable exit
    hysteresis_internal: float = 0.4  # share of it through the printed sleeve/clamp (internal: drill sensor only)
    hysteresis_holder: float = 0.010  # N: loop width per joint on the wrist, the cable on the printed holder
    hysteresis_span: float = 0.10     # rad: turn after a reversal over which the loop saturates
    # the hanging cable pulls harder the farther the cable holder is from where the bundle hangs from
    cable_position: bool = False
    cable_anchor: Vec3 = (-0.30, 0.40, 0.25)   # world: the boom / console the cables come from
    cable_position_gain: float = 0.25          # N per m of holder-anchor distance beyond home (drill side)
    # sensors
    thermal_drift: bool = False
    drill: SensorSpec = field(default_factory=_nano43)
    wrist: SensorSpec = field(default_factory=_wrist)
    phantom: SensorSpec = field(default_factory=_gamma)

    @classmethod
    def from_config(cls, physics: Mapping[str, Any] | None, profile: str = "ideal") -> RigParams:
        """Defaults, then the `profile`'s settings (PROFILES), then a `simulator.physics` mapping;
        sensor specs by nested mappings."""
        if profile not in PROFILES:
            raise ValueError(f"profile must be one of {', '.join(PROFILES)}, got {profile!r}")
        physics = {**PROFILES[profile], **dict(physics or {})}
        known = {f.name: f for f in dataclasses.fields(cls)}
        kw: dict[str, Any] = {}
        base = cls()
        for k, v in physics.items():
            if k not in known:
                raise ValueError(f"unknown physics parameter {k!r}")
            cur = getattr(base, k)
            if isinstance(cur, SensorSpec):
                if not isinstance(v, Mapping):
                    raise ValueError(f"physics.{k} must be a mapping of SensorSpec fields")
                kw[k] = dataclasses.replace(cur, **{n: _coerce(getattr(cur, n), x) for n, x in v.items()})
            else:
                kw[k] = _coerce(cur, v)
        out = cls(**kw)
        if out.roll_tilt_convention not in CONVENTIONS:
            raise ValueError(f"physics.roll_tilt_convention must be one of {', '.join(CONVENTIONS)}")
        if out.burr_contact not in ("rim", "sphere"):
            raise ValueError(f"physics.burr_contact must be rim or sphere, got {out.burr_contact!r}")
        if out.pose_stall_s < 0 or out.pose_stall_every_s < 0 or (
                out.pose_stall_s > 0 and out.pose_stall_every_s <= 2 * out.pose_stall_s):
            raise ValueError("physics.pose_stall_every_s must exceed twice pose_stall_s (both >= 0)")
        return out

    def stall_end(self, t_ns: int, seed: int) -> int | None:
        """When a robot state sent at t_ns arrives if the link stalls then (`pose_stall_s`): the end
        of the stall it falls in, else None. Stall k starts at a reproducible point of the k-th
        interval of `pose_stall_every_s` and lasts 50-100 % of `pose_stall_s`."""
        if self.pose_stall_s <= 0:
            return None
        every = int(self.pose_stall_every_s * 1e9)
        k = t_ns // every
        u = _hash01(k, seed, 1)
        start = k * every + int(u * (every - int(self.pose_stall_s * 1e9)))
        end = start + int(self.pose_stall_s * 1e9 * (0.5 + 0.5 * _hash01(k, seed, 2)))
        return end if start <= t_ns < end else None

    def spec(self, sensor: str) -> SensorSpec:
        return {"drill": self.drill, "wrist": self.wrist, "phantom": self.phantom}[sensor]


# simulator profiles: `ideal` is the clean rig the noise levels were tuned on; `realistic` adds what a
# lab's rig has (docs/simulator.md: each effect, its size and where the size comes from)
PROFILES: dict[str, dict[str, Any]] = {
    "ideal": {},
    "realistic": {
        "inertia": True,            # the tool's d'Alembert load under the robot's acceleration
        "thermal_drift": True,      # strain-gauge bias creeping over minutes
        "burr_radius": 0.002,       # a 4 mm burr touches on its side
        "motor_vibration": 0.015,   # N, imbalance of the running drill (at the motor speed, aliased)
        "pose_latency_s": 0.008,    # REMS-like: the pose reaches the PC ~8 ms late ...
        "pose_jitter_s": 0.004,     # ... give or take 4 ms
        "hysteresis": True,         # cable and printed parts: 15 mN loop on the drill, 10 mN on the wrist
        "cable_position": True,     # cable pull grows with the distance from its anchor (~20 mN over the workspace)
        "admittance_filter_s": 0.03,  # assumed (not in the paper): a ~5 Hz smoothing of the wrist wrench ...
        "admittance_delay_s": 0.003,  # ... and 3 ms of servo delay before the robot moves
    },
}


def _hash01(k: int, seed: int, salt: int) -> float:
    """A reproducible number in [0, 1) for (k, seed, salt)."""
    x = (k * 0x9E3779B97F4A7C15 + seed * 0xBF58476D1CE4E5B9 + salt * 0x94D049BB133111EB) & 0xFFFFFFFFFFFFFFFF
    x ^= x >> 31
    x = (x * 0x94D049BB133111EB) & 0xFFFFFFFFFFFFFFFF
    x ^= x >> 29
    return (x >> 11) / float(1 << 53)


def _coerce(cur: Any, v: Any) -> Any:
    if isinstance(cur, tuple) or (cur is None and isinstance(v, list)):
        return tuple(tuple(x) if isinstance(x, list) else x for x in v)
    if isinstance(cur, bool):
        return bool(v)
    if isinstance(cur, float):
        return float(v)
    return v


# --- hysteresis: a Prandtl-Ishlinskii operator of stop (elastic-plastic) elements -----------------

HYST_ELEMENTS = 4  # stop elements of radii span/2 · (1..K)/K: a rounded loop, saturated after `span`

# force directions of the loop per joint (rows: roll, tilt), assumed: the drill-side cable in D axes,
# the holder cable in W axes
_HYST_DIR_D = ((0.85, 0.35, 0.20), (-0.25, 0.90, 0.35))
_HYST_DIR_W = ((0.30, 0.90, -0.20), (0.90, -0.30, 0.30))


def _unit_rows(rows: tuple[Vec3, ...]) -> np.ndarray:
    a = np.asarray(rows, float)
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def hysteresis_relaxed(roll: float, tilt: float) -> np.ndarray:
    """The operator's state with no history at (roll, tilt): every play position at the input, (2, K)."""
    return np.repeat(np.array([[float(roll)], [float(tilt)]]), HYST_ELEMENTS, axis=1)


def _play_radii(span: float) -> list[float]:
    return [max(span, 1e-9) / 2.0 * (k + 1) / HYST_ELEMENTS for k in range(HYST_ELEMENTS)]


def hysteresis_step(x: np.ndarray, state: np.ndarray, span: float) -> np.ndarray:
    """One step of the operator for N independent samples: x (N, 2) after the states (N, 2, K);
    returns the output (N, 2) in [-1, 1] (vectorised; for the value between two known states)."""
    r = np.asarray(_play_radii(span))
    xe = np.asarray(x, float)[:, :, None]
    z = np.clip(state, xe - r, xe + r)
    return np.mean((xe - z) / r, axis=-1)


def hysteresis_run(x: np.ndarray, state: np.ndarray, span: float) -> tuple[np.ndarray, np.ndarray]:
    """The operator along a trajectory x (N, 2) (roll, tilt, in time order) from `state` (2, K).

    Each element is a play z_i = clamp(z_{i-1}, x_i - r, x_i + r) whose stop x - z (in [-r, r]) is the
    stress of a spring in series with a slider; the output is the mean of the stops / r, in [-1, 1]:
    +1 after turning up by more than the span, -1 after turning down. Returns (the states after each
    sample (N, 2, K), the output (N, 2)); the last state continues the trajectory in the next chunk,
    so one trajectory in chunks gives the same output as in one piece. Rate-independent.
    """
    x = np.atleast_2d(np.asarray(x, float))
    n = x.shape[0]
    radii = _play_radii(span)
    states = np.empty((n, 2, HYST_ELEMENTS))
    for c in range(2):
        xs = x[:, c].tolist()
        for k, r in enumerate(radii):
            z = float(state[c, k])
            col = [0.0] * n
            for i, xi in enumerate(xs):  # sequential by nature (each step clamps the previous)
                lo = xi - r
                if z < lo:
                    z = lo
                else:
                    hi = xi + r
                    if z > hi:
                        z = hi
                col[i] = z
            states[:, c, k] = col
    out = np.mean((x[:, :, None] - states) / np.asarray(radii), axis=-1)
    return states, out


# --- the model --------------------------------------------------------------------------------------


@dataclass
class Loads:
    """True loads at N instants (no bias, no noise). Wrenches (N, 6) in N, N·m; see module doc."""

    drill: np.ndarray
    wrist: np.ndarray
    phantom: np.ndarray
    tool_weight: np.ndarray   # on the drill sensor (incl. cables)
    leakage: np.ndarray       # on the drill sensor
    tip_wrench: np.ndarray    # on the drill sensor: [f_tip, r_tip × f_tip]
    hand: np.ndarray          # hand wrench in W about the W origin
    inertia: np.ndarray | None = None  # on the drill sensor (RigParams.inertia), not part of the truth


class RigModel:
    """The rig's physics for one parameter set. Pure, vectorised; `seed` only drives `measure` noise
    and the scenario generators that use `model.rng(tag)`.

    Oracle API (exact, no noise): `true_tool_weight(sensor, roll, tilt)`, `leakage(hand_w)`,
    `tip_wrench(f_tip)`, `tip_force_from_wrench(w)`, `phantom_reaction(...)`, plus the matrices
    `R_drill`, `R_wrist`, `R_phantom`, `r_tip`, `leakage_matrix()`.
    """

    def __init__(self, params: RigParams | None = None, seed: int = 1) -> None:
        self.params = p = params or RigParams()
        self.seed = seed
        self.R_drill = rpy_matrix(p.drill_mount_rpy_deg)       # D axes in E
        self.R_wrist = rpy_matrix(p.wrist_mount_rpy_deg)       # W axes in E
        self.R_phantom = rpy_matrix(p.phantom_mount_rpy_deg)   # P axes in the world
        self.p_drill = np.asarray(p.drill_position, float)     # D origin in E
        self.r_tip = np.asarray(p.tip_position if p.tip_position is not None else (0.0, 0.0, p.tip_offset), float)
        self.p_phantom = np.asarray(p.phantom_position, float)
        # drill-sensor wrench -> wrist wrench (both about their origins, own axes)
        self.Ad_wd = wrench_transform(self.R_wrist.T @ self.R_drill, self.R_wrist.T @ self.p_drill)
        self.Ad_dw = np.linalg.inv(self.Ad_wd)
        self.K_leak = np.asarray(p.leak_linear, float)
        self.Q_leak = np.asarray(p.leak_quadratic, float)
        d = np.asarray(p.cable_direction, float)
        self._cable_dir = d / np.linalg.norm(d)
        # the hysteresis loads per unit operator output (rows: roll, tilt): half the loop width
        self._hyst_d = _wrench(0.5 * p.hysteresis_force * _unit_rows(_HYST_DIR_D), np.asarray(p.cable_exit))
        self._hyst_w = _wrench(0.5 * p.hysteresis_holder * _unit_rows(_HYST_DIR_W),
                               self.R_wrist.T @ np.asarray(p.holder_position, float))
        self._anchor = np.asarray(p.cable_anchor, float)
        self._holder_e = np.asarray(p.holder_position, float)
        self._anchor_d0 = float(np.linalg.norm(self._anchor - self._holder_e))  # at home: E at 0, R = I

    def rng(self, tag: str) -> np.random.Generator:
        """A generator determined by (seed, tag): the same seed reproduces every random draw."""
        return np.random.default_rng([self.seed & 0xFFFFFFFF, *tag.encode()])

    # --- gravity ----------------------------------------------------------------------------------

    def gravity(self, sensor: str, roll: np.ndarray, tilt: np.ndarray, R: np.ndarray | None = None) -> np.ndarray:
        """Gravity acceleration (m/s², (N,3)) in the axes of sensor drill|wrist (R: R(roll, tilt) if known)."""
        if R is None:
            R = rotation_batch(np.atleast_1d(roll), np.atleast_1d(tilt), self.params.roll_tilt_convention)
        g_e = G * np.stack([R[:, 2, 0], R[:, 2, 1], R[:, 2, 2]], -1) * -1.0  # Rᵀ (0,0,-g)
        mount = self.R_drill if sensor == "drill" else self.R_wrist
        return g_e @ mount

    def rigid_tool_weight(self, roll: np.ndarray, tilt: np.ndarray, R: np.ndarray | None = None) -> np.ndarray:
        """The paper's physics model on the drill sensor: [m g_D, C × m g_D] (no cables)."""
        p = self.params
        return _wrench(p.drill_mass * self.gravity("drill", roll, tilt, R), np.asarray(p.drill_com))

    def cable_wrench(self, roll: np.ndarray, tilt: np.ndarray, R: np.ndarray | None = None) -> np.ndarray:
        """The drill-side cable load on the drill sensor (zeros with cable: false)."""
        p = self.params
        roll = np.atleast_1d(np.asarray(roll, float))
        tilt = np.atleast_1d(np.asarray(tilt, float))
        if not p.cable:
            return np.zeros((roll.size, 6))
        g_d = self.gravity("drill", roll, tilt, R)
        # the carried share of the cable changes as the slack bends (mostly with tilt)
        share = 1.0 + 0.45 * np.sin(1.7 * tilt + 0.3) + 0.25 * np.sin(roll) * np.cos(2.0 * tilt) + 0.3 * tilt**2
        sh = np.asarray(p.cable_com_shift)
        com = np.asarray(p.cable_com) + np.stack([
            sh[0] * np.sin(2.1 * tilt + 0.4), sh[1] * np.sin(1.6 * roll) * np.cos(tilt),
            sh[2] * np.cos(1.3 * roll - 0.8 * tilt)], -1)
        f_g = (p.cable_mass * share)[:, None] * g_d
        w = _wrench(f_g, com)
        tension = p.cable_tension * (0.6 + np.tanh(2.2 * tilt) + 0.5 * np.sin(roll + 0.5 * tilt) ** 2)
        w += _wrench(tension[:, None] * self._cable_dir, np.asarray(p.cable_exit))
        return w

    def holder_cable_wrench(self, roll: np.ndarray, tilt: np.ndarray, R: np.ndarray | None = None) -> np.ndarray:
        """The cable share hanging from the sleeve's holder, on the wrist sensor."""
        p = self.params
        roll = np.atleast_1d(np.asarray(roll, float))
        tilt = np.atleast_1d(np.asarray(tilt, float))
        if not p.cable:
            return np.zeros((roll.size, 6))
        share = 1.0 - 0.35 * np.sin(1.7 * tilt + 0.3)
        f = (p.holder_cable_mass * share)[:, None] * self.gravity("wrist", roll, tilt, R)
        return _wrench(f, self.R_wrist.T @ np.asarray(p.holder_position))

    def hysteresis(self, roll: np.ndarray, tilt: np.ndarray,
                   state: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The hysteresis operator along a trajectory of robot orientations (in time order), from
        `state` (default: relaxed at the first sample). Returns (output (N, 2) in [-1, 1] for roll and
        tilt, the state after the last sample, to continue with). Feed the output to `loads` /
        `true_tool_weight` as `hysteresis=`; see `hysteresis_run` for the operator."""
        x = np.stack([np.atleast_1d(np.asarray(roll, float)), np.atleast_1d(np.asarray(tilt, float))], -1)
        if state is None:
            state = hysteresis_relaxed(x[0, 0], x[0, 1])
        states, out = hysteresis_run(x, state, self.params.hysteresis_span)
        return out, states[-1].copy()

    def hysteresis_wrench(self, sensor: str, h: np.ndarray) -> np.ndarray:
        """The hysteresis load for operator outputs h (N, 2) (`hysteresis`), zeros unless
        `params.hysteresis`. drill: the whole loop on the drill sensor (force ±hysteresis_force/2 per
        joint, at the cable exit); drill-external: its cable share (1 - hysteresis_internal), the part
        the wrist also carries; holder: the holder cable's loop on the wrist (±hysteresis_holder/2)."""
        p = self.params
        h = np.atleast_2d(np.asarray(h, float))
        if not p.hysteresis:
            return np.zeros((h.shape[0], 6))
        if sensor == "holder":
            return h @ self._hyst_w
        w = h @ self._hyst_d
        if sensor == "drill":
            return w
        if sensor == "drill-external":
            return (1.0 - p.hysteresis_internal) * w
        raise ValueError(f"unknown hysteresis load {sensor!r}")

    def cable_position_pull(self, pos: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The change of the hanging cable's pull with the holder's distance d from `cable_anchor`:
        gain·(d − d_home) towards the anchor (world axes, (N,3)), on the drill-side cable exit; the
        holder carries the same times holder_cable_mass / cable_mass. Returns (drill-sensor wrench,
        holder wrench on the wrist), zeros unless `params.cable_position`. R: R(roll, tilt) (N,3,3)."""
        p = self.params
        pos = np.atleast_2d(np.asarray(pos, float))
        n = pos.shape[0]
        if not p.cable_position:
            return np.zeros((n, 6)), np.zeros((n, 6))
        to_anchor = self._anchor - (pos + _rotate(R, np.broadcast_to(self._holder_e, (n, 3))))
        d = np.linalg.norm(to_anchor, axis=1, keepdims=True)
        pull = p.cable_position_gain * (d - self._anchor_d0) * to_anchor / np.maximum(d, 1e-9)
        f_e = _rotate_t(R, pull)                              # E axes
        drill = _wrench(f_e @ self.R_drill, np.asarray(p.cable_exit))
        share = p.holder_cable_mass / p.cable_mass if p.cable_mass > 0 else 1.0
        holder = _wrench(share * f_e @ self.R_wrist, self.R_wrist.T @ self._holder_e)
        return drill, holder

    def true_tool_weight(self, sensor: str, roll: np.ndarray, tilt: np.ndarray,
                         mounted: np.ndarray | bool = True, R: np.ndarray | None = None,
                         pos: np.ndarray | None = None, hysteresis: np.ndarray | None = None) -> np.ndarray:
        """The true orientation-dependent load of sensor drill|wrist|phantom, (N,6), no bias.

        drill: drill weight + drill-side cables; wrist: that, moved to W, + sleeve + holder cable;
        phantom: the specimen's weight (constant). `mounted` False = drill taken off (freehand).
        pos: end-effector positions (N,3), for the position-dependent cable pull (`cable_position`;
        without pos, the pull is that of the home distance). hysteresis: the operator's output (N,2)
        along the trajectory (`hysteresis`; without it, the loop's middle).
        """
        roll = np.atleast_1d(np.asarray(roll, float))
        tilt = np.atleast_1d(np.asarray(tilt, float))
        m = np.broadcast_to(np.asarray(mounted, float), roll.shape)[:, None]
        if sensor == "phantom":
            p = self.params
            f = np.broadcast_to(self.R_phantom.T @ np.array([0.0, 0.0, -G * p.specimen_mass]), (roll.size, 3))
            return _wrench(np.array(f), np.asarray(p.specimen_com))
        if R is None:
            R = rotation_batch(roll, tilt, self.params.roll_tilt_convention)
        drill = (self.rigid_tool_weight(roll, tilt, R) + self.cable_wrench(roll, tilt, R)) * m
        external = drill  # what the wrist carries of the drill side (the printed parts' loop is internal)
        holder_extra = None
        if pos is not None and self.params.cable_position:
            d_pull, holder_extra = self.cable_position_pull(pos, R)
            drill = drill + d_pull * m
            external = drill
        if hysteresis is not None and self.params.hysteresis:
            external = external + self.hysteresis_wrench("drill-external", hysteresis) * m
            drill = drill + self.hysteresis_wrench("drill", hysteresis) * m
            h_holder = self.hysteresis_wrench("holder", hysteresis)
            holder_extra = h_holder if holder_extra is None else holder_extra + h_holder
        if sensor == "drill":
            return drill
        if sensor != "wrist":
            raise ValueError(f"unknown sensor {sensor!r}")
        p = self.params
        sleeve = _wrench(p.sleeve_mass * self.gravity("wrist", roll, tilt, R), self.R_wrist.T @ np.asarray(p.sleeve_com))
        wrist = external @ self.Ad_wd.T + sleeve + self.holder_cable_wrench(roll, tilt, R)
        return wrist if holder_extra is None else wrist + holder_extra

    # --- hand, leakage, tip -----------------------------------------------------------------------

    def hand_at_grip(self, roll: np.ndarray, tilt: np.ndarray, f_world: np.ndarray,
                     tau_world: np.ndarray) -> np.ndarray:
        """Hand wrench in W (about the W origin) from a world force applied at the grip + a world torque."""
        R = rotation_batch(np.atleast_1d(roll), np.atleast_1d(tilt), self.params.roll_tilt_convention)
        f_w = _rotate_t(self.R_wrist, _rotate_t(R, np.atleast_2d(f_world)))
        t_w = _rotate_t(self.R_wrist, _rotate_t(R, np.atleast_2d(tau_world)))
        grip = self.R_wrist.T @ np.asarray(self.params.grip_position)
        return np.concatenate([f_w, t_w + np.cross(np.broadcast_to(grip, f_w.shape), f_w)], -1)

    def leakage(self, hand_w: np.ndarray) -> np.ndarray:
        """Leakage wrench on the drill sensor for a hand wrench in W: K h_D + q ⊙ h_D ⊙ |h_D|,
        h_D = Ad(W->D) h_w (the hand wrench moved to the drill sensor)."""
        h_d = np.atleast_2d(hand_w) @ self.Ad_dw.T
        return h_d @ self.K_leak.T + self.Q_leak * h_d * np.abs(h_d)

    def leakage_matrix(self) -> np.ndarray:
        """The linear part of `leakage` as a 6x6 map from the hand wrench in W: K · Ad(W->D)."""
        return self.K_leak @ self.Ad_dw

    def tip_wrench(self, f_tip: np.ndarray) -> np.ndarray:
        """[f, r × f] on the drill sensor for a force f (N,3) at the burr (D axes): r = r_tip, or with
        `burr_radius` the point on the burr's side that touches, opposite the force's lateral part
        (the specimen pushes the burr away from itself), so r × f gains radius × axial force."""
        f = np.atleast_2d(f_tip)
        radius = self.params.burr_radius
        if radius <= 0.0:
            return _wrench(f, self.r_tip)
        axis = self.r_tip / max(float(np.linalg.norm(self.r_tip)), 1e-12)
        if self.params.burr_contact == "sphere":  # normal to the sphere: through its centre
            return _wrench(f, self.r_tip - radius * axis)
        lateral = f - (f @ axis)[:, None] * axis
        norm = np.linalg.norm(lateral, axis=1, keepdims=True)
        side = -np.divide(lateral, norm, out=np.zeros_like(lateral), where=norm > 1e-9)
        return _wrench(f, self.r_tip + radius * side)

    def motor_vibration(self, t_s: np.ndarray) -> np.ndarray:
        """(N,6) the running drill motor adds to the drill sensor: an imbalance at the motor's speed
        (aliased by the box's sampling), amplitude `motor_vibration` N, with its moment at the burr."""
        t = np.asarray(t_s, float)
        ph = 2 * np.pi * self.params.burr_rpm / 60.0 * t
        amp = self.params.motor_vibration * (1.0 + 0.2 * np.sin(2 * np.pi * 0.7 * t))
        f = np.stack([np.cos(ph), np.sin(ph), 0.2 * np.sin(2 * ph + 0.3)], -1) * amp[:, None]
        return _wrench(f, 0.6 * self.r_tip)

    def tip_force_from_wrench(self, w: np.ndarray) -> np.ndarray:
        """Invert `tip_wrench` for a point force at the tip: least squares over the six components."""
        w = np.atleast_2d(w)
        A = np.vstack([np.eye(3), _skew(self.r_tip)])  # [f; r × f] = [I; skew(r)] f
        return np.linalg.lstsq(A, w.T, rcond=None)[0].T

    def drill_to_world(self, roll: np.ndarray, tilt: np.ndarray, R: np.ndarray | None = None) -> np.ndarray:
        """Rotation of D axes in the world, (N,3,3)."""
        if R is None:
            R = rotation_batch(np.atleast_1d(roll), np.atleast_1d(tilt), self.params.roll_tilt_convention)
        return R @ self.R_drill

    def tip_world(self, pos: np.ndarray, roll: np.ndarray, tilt: np.ndarray) -> np.ndarray:
        """Burr tip position in the world for end-effector positions pos (N,3)."""
        R = rotation_batch(np.atleast_1d(roll), np.atleast_1d(tilt), self.params.roll_tilt_convention)
        return np.atleast_2d(pos) + _rotate(R, np.broadcast_to(self.p_drill + self.R_drill @ self.r_tip,
                                                               (R.shape[0], 3)))

    def ee_for_tip(self, tip: np.ndarray, roll: np.ndarray, tilt: np.ndarray) -> np.ndarray:
        """End-effector position that puts the burr tip at `tip` (N,3)."""
        R = rotation_batch(np.atleast_1d(roll), np.atleast_1d(tilt), self.params.roll_tilt_convention)
        return np.atleast_2d(tip) - _rotate(R, np.broadcast_to(self.p_drill + self.R_drill @ self.r_tip,
                                                               (R.shape[0], 3)))

    def phantom_reaction(self, f_tip_world: np.ndarray, tip_world: np.ndarray) -> np.ndarray:
        """What the phantom sensor sees of a tip force: the reaction -f, in P axes, about the P origin."""
        f_p = _rotate_t(self.R_phantom, -np.atleast_2d(f_tip_world))
        r_p = _rotate_t(self.R_phantom, np.atleast_2d(tip_world) - self.p_phantom)
        return np.concatenate([f_p, np.cross(r_p, f_p)], -1)

    def specimen_to_world(self, p_local: np.ndarray) -> np.ndarray:
        """A point given in P coordinates, in the world."""
        return np.atleast_2d(p_local) @ self.R_phantom.T + self.p_phantom

    # --- everything at once -----------------------------------------------------------------------

    def inertial_loads(self, roll: np.ndarray, tilt: np.ndarray, acc_world: np.ndarray, mounted: np.ndarray,
                       R: np.ndarray | None = None, Rd: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The d'Alembert loads -m·a under end-effector acceleration acc_world (N,3): on the drill
        sensor (the drill's, drill frame) and on the wrist (the drill's and the sleeve's, W axes)."""
        p = self.params
        roll = np.atleast_1d(np.asarray(roll, float))
        tilt = np.atleast_1d(np.asarray(tilt, float))
        R = rotation_batch(roll, tilt, p.roll_tilt_convention) if R is None else R
        Rd = self.drill_to_world(roll, tilt, R) if Rd is None else Rd
        m = np.broadcast_to(np.asarray(mounted, bool), roll.shape).astype(float)[:, None]
        a = np.atleast_2d(acc_world)
        on_drill = _wrench(-p.drill_mass * _rotate_t(Rd, a), np.asarray(p.drill_com)) * m
        a_w = _rotate_t(self.R_wrist, _rotate_t(R, a))
        at_wrist = on_drill @ self.Ad_wd.T + _wrench(-p.sleeve_mass * a_w, self.R_wrist.T @ np.asarray(p.sleeve_com))
        return on_drill, at_wrist

    def loads(self, roll: np.ndarray, tilt: np.ndarray, hand_w: np.ndarray, f_tip_world: np.ndarray,
              tip_world: np.ndarray, mounted: np.ndarray, acc_world: np.ndarray | None = None,
              pos: np.ndarray | None = None, hysteresis: np.ndarray | None = None) -> Loads:
        """True loads for N instants. f_tip_world: force ON the burr (N,3), world axes.

        acc_world: end-effector linear acceleration (N,3); with `params.inertia` the d'Alembert
        forces -m·a of the drill and the sleeve are added (rotational inertia is neglected).
        pos (N,3) and hysteresis (N,2): the end-effector position and the hysteresis operator's output
        along the trajectory (`true_tool_weight`); both are part of the tool weight, the truth."""
        roll = np.atleast_1d(np.asarray(roll, float))
        tilt = np.atleast_1d(np.asarray(tilt, float))
        mounted = np.broadcast_to(np.asarray(mounted, bool), roll.shape)
        m = mounted.astype(float)[:, None]
        R = rotation_batch(roll, tilt, self.params.roll_tilt_convention)
        Rd = self.drill_to_world(roll, tilt, R)
        f_tip_d = _rotate_t(Rd, np.atleast_2d(f_tip_world))
        tip_w = self.tip_wrench(f_tip_d) * m
        tw = self.true_tool_weight("drill", roll, tilt, mounted, R, pos, hysteresis)
        leak = self.leakage(hand_w) * m
        drill = tw + leak + tip_w
        wrist = hand_w + self.true_tool_weight("wrist", roll, tilt, mounted, R, pos, hysteresis) + tip_w @ self.Ad_wd.T
        inertia = None
        if self.params.inertia and acc_world is not None:
            inertia, at_wrist = self.inertial_loads(roll, tilt, acc_world, mounted, R, Rd)
            drill = drill + inertia
            wrist = wrist + at_wrist
        phantom = self.true_tool_weight("phantom", roll, tilt) + self.phantom_reaction(f_tip_world, tip_world)
        return Loads(drill=drill, wrist=wrist, phantom=phantom, tool_weight=tw, leakage=leak,
                     tip_wrench=tip_w, hand=np.atleast_2d(hand_w), inertia=inertia)

    def bias(self, sensor: str, t_s: np.ndarray) -> np.ndarray:
        return self.params.spec(sensor).bias_at(t_s, self.params.thermal_drift)

    def measure(self, sensor: str, load: np.ndarray, t_s: np.ndarray,
                rng: np.random.Generator | None = None) -> np.ndarray:
        """A sensor reading without the boxes: load + bias(t) + noise, quantised, clamped (N,6)."""
        load = np.atleast_2d(load)
        spec = self.params.spec(sensor)
        gauss = (rng or self.rng(f"measure:{sensor}")).standard_normal(load.shape)
        out, _ = spec.transduce(load + self.bias(sensor, t_s), gauss)
        return out


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
