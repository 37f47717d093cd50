"""A cooperatively controlled robot written apart from services/simulator, for the motion predictor.

Nothing here is taken from the simulator: another hand (a PD reach toward targets, not a planned
path), a real admittance loop (the controller turns the *wrist reading* into a velocity through a
low-pass filter, the servos follow with second-order dynamics), the tool's inertia between hand
and wrist, other rates (wrist 333 Hz, robot 250 Hz, drill 125 Hz), another pose latency and
jitter, a rolling tool. Integrated at 2 kHz with explicit Euler; every stream is sampled from it
with its own delay, as the host would receive it.

`follow="wrist"` is the physics of an admittance robot; `follow="hand"` is a robot whose motion
does not come from the wrist (its velocity is the hand's admittance response at once, and the
wrist sees the hand minus the tool's inertia): there the wrist says nothing the states will not,
and a predictor must notice.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

T0 = 1_750_000_000_000_000_000
G = 9.80665


@dataclass
class RigStreams:
    wrist_t: np.ndarray  # (N,) acquisition ns
    wrist_rx: np.ndarray  # (N,) arrival ns
    wrist: np.ndarray  # (N, 6) sensor frame
    state_t: np.ndarray  # (M,) stamps (host clock: arrival of the least-delayed, as a ClockPin gives)
    state_rx: np.ndarray
    position: np.ndarray  # (M, 5) x, y, z, roll, tilt
    velocity: np.ndarray  # (M, 5)
    drill_t: np.ndarray  # (K,)
    drill_rx: np.ndarray
    acc_true: np.ndarray  # (K, 3) world acceleration at each drill sample
    latency_ns: int  # the states' mean lateness


def rotation(roll: np.ndarray | float, tilt: np.ndarray | float) -> np.ndarray:
    cr, sr, ct, st = np.cos(roll), np.sin(roll), np.cos(tilt), np.sin(tilt)
    return np.array([[ct, 0.0, st], [sr * st, cr, -sr * ct], [-cr * st, sr, cr * ct]])


def run(seed: int = 0, seconds: float = 12.0, follow: str = "wrist") -> RigStreams:
    rng = np.random.default_rng(seed)
    dt = 0.0005
    n = int(seconds / dt)
    mass = 0.38 + 0.1 * rng.random()  # tool + sleeve beyond the wrist, kg
    adm = np.array([0.02, 0.015, 0.025]) * (0.8 + 0.4 * rng.random())  # (m/s)/N per world axis
    tau_c = 0.025 + 0.02 * rng.random()  # the controller's filter
    wn, zeta = 2 * np.pi * (10 + 5 * rng.random()), 0.85  # the servos
    kp, kd = 60.0, 9.0  # the hand's reach: N/m, N/(m/s)
    R_mount = rotation(0.2, -0.1) @ np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    targets = rng.uniform(-0.02, 0.02, (int(seconds / 0.7) + 2, 3))
    x = np.zeros(3)
    v = np.zeros(3)
    a = np.zeros(3)
    vc_f = np.zeros(3)  # the filtered command
    reach = np.zeros(3)
    tau_hand = 0.05 + 0.03 * rng.random()
    tremor_f = np.array([8.7, 10.3, 9.4])
    tremor_ph = rng.uniform(0, 2 * np.pi, (3,))
    xs, vs, accs, ws, rolls = (np.zeros((n, 3)) for _ in range(5))
    for i in range(n):
        t = i * dt
        tgt = targets[int(t / 0.7)]
        roll = 0.35 * np.sin(2 * np.pi * t / 9.0)
        reach += dt / tau_hand * (kp * (tgt - x) - kd * v - reach)  # a hand's force has a bandwidth
        hand = reach + 0.05 * np.sin(2 * np.pi * tremor_f * t + tremor_ph)
        wrist_world = hand - mass * a  # what the wrist feels of the hand, less what accelerates the tool
        if follow == "wrist":
            vc_f += dt / tau_c * (adm * wrist_world - vc_f)
            a = a + dt * (wn * wn * (vc_f - v) - 2 * zeta * wn * a)
            v = v + dt * a
        else:  # the velocity is the hand's admittance response at once: the wrist (hand - m a) lags it
            v_new = adm * hand
            a = (v_new - v) / dt
            v = v_new
        x = x + dt * v
        xs[i], vs[i], accs[i], ws[i] = x, v, a, wrist_world
        rolls[i, 0] = roll
    t_ns = T0 + (np.arange(n) * dt * 1e9).astype(np.int64)
    rot = np.stack([rotation(r, 0.0) for r in rolls[:, 0]])
    weight = np.array([0.0, 0.0, -mass * G])
    # wrist in its sensor frame: world -> tool -> sensor, plus the weight it carries, noise
    w_tool = np.einsum("nji,nj->ni", rot, ws + weight)
    w_sensor = w_tool @ R_mount
    torque = np.cross(np.array([0.0, 0.0, 0.06]), w_sensor)  # the grip 6 cm along the axis
    wrench = np.hstack([w_sensor, torque]) + rng.normal(0, [0.003] * 3 + [0.0002] * 3, (n, 6))

    def pick(rate_hz: float) -> np.ndarray:
        return np.arange(0, n, int(round(1.0 / rate_hz / dt)))

    wi, si, di = pick(333.0), pick(250.0), pick(125.0)
    lat = 0.007 + 0.003 * rng.random(si.size)  # the states: 7-10 ms late
    state_t = t_ns[si] + int(0.0085e9)  # a pinned clock: the mean lateness is in pose_latency, not here
    pos = np.column_stack([xs[si], rolls[si, 0], np.zeros(si.size)])
    vel = np.column_stack([vs[si], np.gradient(rolls[si, 0], 0.004), np.zeros(si.size)])
    return RigStreams(
        wrist_t=t_ns[wi], wrist_rx=t_ns[wi] + 700_000, wrist=wrench[wi],
        state_t=state_t, state_rx=t_ns[si] + (lat * 1e9).astype(np.int64), position=pos, velocity=vel,
        drill_t=t_ns[di], drill_rx=t_ns[di] + 700_000, acc_true=accs[di], latency_ns=int(0.0085e9))
