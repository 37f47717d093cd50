"""The robot's acceleration now, predicted from the wrist sensor instead of waited for.

A cooperatively controlled robot moves by its admittance law: the controller turns the wrench the
wrist sensor measures into a velocity, through a filter, and the servos follow. So the wrist says
what the robot is about to do 1-2 ms after it is sampled, while the robot's own states arrive
8-12 ms late and the acceleration estimated from them (`tracks.PoseTrack`: the slope of five
states) describes the robot another two states back. On a touch-down, where the tool decelerates
within 30 ms, that lag leaves the inertial load unremoved: the false tip force of issue 27.

`MotionPredictor` identifies that relation from the streams themselves, online, as a causal
linear filter (a Wiener/FIR predictor), and keeps it only while it explains the robot's motion:

    a_tool(t) = Σ_j H_j · (u(t) - ū_j(t)),    ū_j = u low-passed with time constant TAUS_S[j]

with u the wrist wrench in its sensor frame and a_tool the robot's x/y/z acceleration in the tool
frame, as the states measure it (the slope of five velocities, centred, at the states' acquisition
time: stamp - pose latency). Only wrist samples at or before t enter, so the prediction exists as
soon as the wrist sample does. The bank of first-order filters is a basis for the causal linear
filters with memories of 10-100 ms: any linear admittance — a gain, a filter, a servo lag — is
close to such a combination from the wrist wrench to the acceleration, so nothing about the robot
is assumed beyond linearity over FIT_S. Every REFIT_S the last FIT_S of states and wrist samples are fitted
by ridge regression on standardised features, and tested by cross-validation over interleaved
blocks of BLOCK_S (fitted on the others, scored on each).

A model is *used* only when, on the held-out blocks, it explains the measured acceleration
(R² ≥ A_R2_MIN) and leaves at most half the error variance (VARIANCE_SHARE_MAX) of the estimate
the compensator has without it (`r2_lagged`: the
measured acceleration against itself lag_ns earlier, the age of the states' newest estimate at a
drill sample). Where the wrist does not lead the states (a robot whose motion is not its
admittance response to the wrist, a sensor off the control path, a robot at rest) no model passes
and the states' own estimate stands. A model is a few hundred floats, refitted from live data;
nothing is stored or loaded.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fsd_common.compensation.tracks import ACC_MAX_M_S2, ACC_STATES, ACC_WEIGHTS, PoseTrack
from fsd_common.rig import CONVENTIONS, DEFAULT_CONVENTION, rotation_in_world

TAUS_S = (0.01, 0.02, 0.04)  # the filter bank's time constants: ~100 ms of memory, as long as an error can last
FIT_S = 4.0  # seconds of streams each fit uses
BLOCK_S = 0.25  # cross-validation blocks
FOLDS = 4
REFIT_S = 0.5  # a new fit this often
MIN_STATES = 200  # fewer states in the window: no fit
# a first fit needs this much of the window: on a zoo rig the fits of the first 2 s of a trial passed
# their gate and then predicted 60 mN of false force (1.5 s of streams holds too few motions to
# cross-validate on); with 3 s the same trial's worst was 50 mN and its p99 28 mN (benchmarks/accuracy.py rigs)
MIN_FIT_SPAN_S = 3.0
CHECK_S = 1.0  # a model fitted earlier is checked on this much of the newest streams
MIN_CHECK_STATES = 100  # fewer states to check on: no check
MIN_SPEED_M_S = 0.002  # a window whose velocity stays below this RMS has nothing to identify
A_R2_MIN = 0.7
VARIANCE_SHARE_MAX = 0.5  # a used model leaves at most half the error variance the late estimate leaves
FEATURE_FLOOR = 1e-3  # features with an RMS below this share of the largest one's are left out
RIDGE = 1e-5  # on standardised features: keeps the solve well-posed; more smooths away the touch-downs
HOLD_NS = 20_000_000  # a prediction older than this at a drill sample is not used
# the watchdog: a prediction that misses the states' own (late) estimate by more than this, at the
# time both describe, WATCH_STRIKES estimates in a row, is withdrawn until the next fit that earns it
WATCH_M_S2 = 0.6
WATCH_STRIKES = 2
KEEP_S = FIT_S + 1.0
CHANNELS = 9  # the wrist wrench (6) and gravity's direction in the tool (3): the wrist's own tool weight
N_FEATURES = CHANNELS * len(TAUS_S)


@dataclass(frozen=True)
class Admittance:
    """One identified predictor: a_tool = gain @ [u - ū_1, ..., u - ū_J], the filters stepping with
    alpha_j = 1 - exp(-period / tau_j) per wrist sample."""

    period_ns: int  # the wrist's period the filters step with
    gain: tuple[tuple[float, ...], ...]  # (3, N_FEATURES)
    r2_acceleration: float  # cross-validated
    r2_lagged: float  # the states' own late estimate on the same samples
    used: bool
    kept: bool = False  # an earlier fit, checked again on new data (recheck) rather than refitted

    @property
    def alphas(self) -> tuple[float, ...]:
        return tuple(1.0 - math.exp(-self.period_ns * 1e-9 / tau) for tau in TAUS_S)

    def summary(self) -> dict[str, float]:
        return {"r2_acceleration": round(self.r2_acceleration, 4), "r2_lagged": round(self.r2_lagged, 4),
                "used": float(self.used), "kept": float(self.kept)}


def _slope(v: np.ndarray, period_s: float) -> np.ndarray:
    """The least-squares slope over ACC_STATES consecutive rows, as PoseTrack estimates it (its
    weights): (N-4, 3)."""
    n = ACC_STATES
    out = np.zeros((v.shape[0] - n + 1, v.shape[1]))
    for i, w in enumerate(ACC_WEIGHTS):
        out += w * v[i:v.shape[0] - n + 1 + i]
    return out / period_s


def _r2(pred: np.ndarray, true: np.ndarray) -> float:
    tot = float(((true - true.mean(0)) ** 2).sum())
    return 1.0 - float(((pred - true) ** 2).sum()) / tot if tot > 0 else 0.0


def gravity_in_tool(roll: float, tilt: float, convention: str = DEFAULT_CONVENTION) -> tuple[float, float, float]:
    """World z in tool axes (the last row of R(roll, tilt)), written out for one pose."""
    cr, sr, ct, st = math.cos(roll), math.sin(roll), math.cos(tilt), math.sin(tilt)
    if convention == "tilt-roll":  # Ry(tilt) @ Rx(roll)
        return (-st, ct * sr, ct * cr)
    return (-cr * st, sr, cr * ct)  # Rx(roll) @ Ry(tilt)


def filters(wrist: np.ndarray, alphas: Sequence[float]) -> list[np.ndarray]:
    """ū_j for each alpha: the first-order filters over the samples (M, C), started at rest on the
    first sample and stepping once per sample, as `MotionPredictor` steps them live."""
    from scipy.signal import lfilter

    return [lfilter([a], [1.0, a - 1.0], wrist, axis=0, zi=(1.0 - a) * wrist[:1])[0] for a in alphas]


def bank(wrist: np.ndarray, alphas: Sequence[float]) -> np.ndarray:
    """[u - ū_1, ..., u - ū_J] at every wrist sample (M, N_FEATURES). Each is zero for a wrench
    that does not change, so the filter has no DC gain: a wrench held still (a hand pushing a robot
    the force limit holds, a tool at rest under its weight) predicts no acceleration, as an
    admittance, whose velocity follows the wrench, never accelerates on a constant one."""
    return np.column_stack([wrist - f for f in filters(wrist, alphas)])


class _Ridge:
    """Ridge regressions of y on x over subsets of the rows, with no intercept (the features and
    the acceleration are zero-mean by construction), on features scaled once to unit RMS, through
    one Gram matrix: a fold is the whole less its rows."""

    def __init__(self, x: np.ndarray, y: np.ndarray) -> None:
        self.sd = np.sqrt((x ** 2).mean(0))
        # a feature that barely moved in the window (gravity's direction while the tool only
        # translated) would be scaled up by the inverse of its tiny RMS, and so would its gain: the
        # next wiggle of it live predicted 10^6 m/s². Such features take no part (gain 0).
        self.keep = self.sd > FEATURE_FLOOR * max(float(self.sd.max()), 1e-300)
        self.sd[~self.keep] = 1.0
        self.z = np.where(self.keep, x / self.sd, 0.0)
        self.y = y
        self.gram = self.z.T @ self.z
        self.zy = self.z.T @ y
        self.reg = np.eye(x.shape[1]) * (RIDGE * x.shape[0])

    def coef(self, leave_out: np.ndarray | None = None) -> np.ndarray:
        """Coefficients (k, 3) for the raw features, fitted without the rows `leave_out` (bool)."""
        gram, zy = self.gram, self.zy
        if leave_out is not None:
            zo = self.z[leave_out]
            gram, zy = gram - zo.T @ zo, zy - zo.T @ self.y[leave_out]
        beta = np.linalg.solve(gram + self.reg, zy)
        beta[~self.keep] = 0.0
        return beta / self.sd[:, None]


@dataclass
class _Data:
    """The rows a fit or a check uses: features x at the states' acquisition times, the measured
    acceleration (world, and in tool axes as the target), the rotations, and the late estimate's R²."""

    x: np.ndarray
    a_world: np.ndarray
    a_tool: np.ndarray
    R: np.ndarray
    t: np.ndarray
    r2_lagged: float
    period_ns: int


def _data(state_t: np.ndarray, vel: np.ndarray, roll: np.ndarray, tilt: np.ndarray, wrist_t: np.ndarray,
          wrist: np.ndarray, latency_ns: int, lag_ns: int, convention: str, period_ns: int | None = None,
          since_ns: int | None = None) -> _Data | None:
    """`_Data` over these streams (identify's arguments), the filters stepping with the wrist's
    period (its median interval, or `period_ns`: a kept model's), from `since_ns` on if given."""
    if state_t.size < MIN_STATES or wrist_t.size < 50:
        return None
    if float(np.sqrt((vel ** 2).sum(1).mean())) < MIN_SPEED_M_S:
        return None
    period_s = float(np.median(np.diff(state_t))) * 1e-9
    w_period = period_ns or int(np.median(np.diff(wrist_t)))
    if period_s <= 0 or w_period <= 0:
        return None
    feats = bank(wrist, [1.0 - math.exp(-w_period * 1e-9 / tau) for tau in TAUS_S])
    mid = (ACC_STATES - 1) // 2
    a_meas = _slope(vel, period_s)  # the slope over states i..i+4 belongs to state i+mid
    n = a_meas.shape[0]
    t_c = (state_t - latency_ns)[mid:mid + n]
    R = rotation_in_world(roll[mid:mid + n], tilt[mid:mid + n], convention)
    # the filters need a few of their longest time constants to forget their start
    inside = (t_c >= wrist_t[0] + int(3 * TAUS_S[-1] * 1e9)) & (t_c <= wrist_t[-1])
    if since_ns is not None:
        inside &= t_c >= since_ns
    if inside.sum() < MIN_CHECK_STATES:
        return None
    x = np.column_stack([np.interp(t_c[inside], wrist_t, feats[:, k]) for k in range(feats.shape[1])])
    # the estimate without a model: the measured one, as old as it is at a drill sample
    lag_states = max(1, round(lag_ns * 1e-9 / period_s))
    idx = np.flatnonzero(inside)
    ok = idx >= lag_states
    r2_lagged = _r2(a_meas[idx[ok] - lag_states], a_meas[idx[ok]]) if ok.sum() > 10 else 0.0
    Ri = R[inside]
    return _Data(x=x, a_world=a_meas[inside], a_tool=np.einsum("nji,nj->ni", Ri, a_meas[inside]), R=Ri,
                 t=t_c[inside], r2_lagged=r2_lagged, period_ns=w_period)


def _earns(r2a: float, r2_lagged: float) -> bool:
    """Whether a model with this R² may stand in for the late estimate with that one (module doc)."""
    return r2a >= A_R2_MIN and (1.0 - r2a) <= VARIANCE_SHARE_MAX * (1.0 - r2_lagged)


def identify(state_t: np.ndarray, vel: np.ndarray, roll: np.ndarray, tilt: np.ndarray, wrist_t: np.ndarray,
             wrist: np.ndarray, latency_ns: int, lag_ns: int, convention: str = DEFAULT_CONVENTION) -> Admittance | None:
    """The predictor over these streams (module doc), or None when there is nothing to fit.

    state_t: (N,) state stamps (host clock, as PoseTrack keeps them); vel (N, 3) world x/y/z
    velocities; roll, tilt (N,); wrist_t (M,) acquisition times; wrist (M, k): the wrench and, as
    MotionPredictor keeps them, gravity's direction in the tool (`gravity_in_tool`); latency_ns: how
    late the states are; lag_ns: how old the states' own acceleration estimate is at a drill
    sample (the baseline a used model must beat); convention: how the robot composes roll and
    tilt (the session's rig.roll_tilt_convention)."""
    if state_t.size < 2 or state_t[-1] - state_t[0] < MIN_FIT_SPAN_S * 1e9:
        return None
    d = _data(state_t, vel, roll, tilt, wrist_t, wrist, latency_ns, lag_ns, convention)
    if d is None or d.x.shape[0] < MIN_STATES:
        return None
    fold = ((d.t - d.t[0]) // int(BLOCK_S * 1e9)) % FOLDS
    ridge = _Ridge(d.x, d.a_tool)
    pred = np.zeros_like(d.a_tool)
    for f in range(FOLDS):
        test = fold == f
        if test.all() or not test.any():
            return None
        pred[test] = d.x[test] @ ridge.coef(test)
    r2a = _r2(np.einsum("nij,nj->ni", d.R, pred), d.a_world)
    coef = ridge.coef()  # the model in use learns from the whole window
    return Admittance(period_ns=d.period_ns, gain=tuple(tuple(float(v) for v in row) for row in coef.T),
                      r2_acceleration=r2a, r2_lagged=d.r2_lagged, used=_earns(r2a, d.r2_lagged))


def recheck(model: Admittance, state_t: np.ndarray, vel: np.ndarray, roll: np.ndarray, tilt: np.ndarray,
            wrist_t: np.ndarray, wrist: np.ndarray, latency_ns: int, lag_ns: int,
            convention: str = DEFAULT_CONVENTION) -> Admittance | None:
    """`model` (fitted earlier) scored on the last CHECK_S of these streams, which it never saw:
    the same robot after a pause in its guided motion (a sweep, a hand-force trial) needs no new
    fit, only the proof that it still holds. None when the streams have too little to check on."""
    since = int(state_t[-1]) - latency_ns - int(CHECK_S * 1e9) if state_t.size else None
    d = _data(state_t, vel, roll, tilt, wrist_t, wrist, latency_ns, lag_ns, convention, model.period_ns, since)
    if d is None:
        return None
    coef = np.array(model.gain).T
    r2a = _r2(np.einsum("nij,nj->ni", d.R, d.x @ coef), d.a_world)
    return Admittance(period_ns=model.period_ns, gain=model.gain, r2_acceleration=r2a, r2_lagged=d.r2_lagged,
                      used=_earns(r2a, d.r2_lagged), kept=True)


class MotionPredictor:
    """Wrist samples in (`add_wrist`, on the thread that feeds the tracks), a fit now and then
    (`snapshot` under that thread's lock, `identify` anywhere, `install`), predicted accelerations
    out (`acc_many`)."""

    def __init__(self, poses: PoseTrack, lag_ns: int | None = None, convention: str = DEFAULT_CONVENTION) -> None:
        if convention not in CONVENTIONS:
            raise ValueError(f"roll/tilt convention {convention!r} is not one of {', '.join(CONVENTIONS)}")
        self.poses = poses
        self.convention = convention
        self.lag_ns = lag_ns  # None: the pose latency + two states (the states' estimate's own age)
        self.model: Admittance | None = None
        self.last_used: Admittance | None = None  # the newest model that earned its use (recheck)
        self.fits = 0
        self.predicted = 0  # drill samples whose acceleration the wrist predicted
        self.withdrawn = 0  # models the watchdog took out of force (on_state)
        self._strikes = 0
        self._checked_ns = 0
        self._t: deque[int] = deque()
        self._u: deque[tuple[float, ...]] = deque()
        self._keep_ns = int(KEEP_S * 1e9)
        self._last_fit_ns = 0
        self._coef: np.ndarray | None = None  # the model in use, (N_FEATURES, 3)
        self._alphas: tuple[float, ...] = ()
        self._ubar: list[list[float]] = []  # the filters' states
        self._acc_t: list[int] = []  # wrist times with a prediction, and the prediction (tool axes)
        self._acc: list[tuple[float, float, float]] = []

    def add_wrist(self, stamps: Sequence[int], wrenches: Sequence[Sequence[float]]) -> None:
        """Wrist samples in stamp order (those out of order are skipped, as WristTrack drops them)."""
        t, u = self._t, self._u
        coef = self._coef
        at = self.poses.at
        for stamp, w in zip(stamps, wrenches, strict=True):
            if t and stamp <= t[-1]:
                continue
            pose = at(stamp)
            t.append(stamp)
            # the wrench and gravity's direction in the tool: the wrist carries the tool's weight,
            # which turns with the tool, and a turn is no acceleration
            u.append((*w, *gravity_in_tool(pose.roll, pose.tilt, self.convention)))
            if coef is not None:
                self._predict_newest(coef)
        while t and t[0] < t[-1] - self._keep_ns:
            t.popleft()
            u.popleft()

    def _predict_newest(self, coef: np.ndarray) -> None:
        """Step the filters on the newest wrist sample and predict the acceleration at its time."""
        u = self._u[-1]
        ub = self._ubar
        row: list[float] = []
        for j, a in enumerate(self._alphas):
            f = ub[j]
            for k in range(CHANNELS):
                f[k] += a * (u[k] - f[k])
                row.append(u[k] - f[k])
        acc = np.asarray(row) @ coef
        self._acc_t.append(self._t[-1])
        self._acc.append((float(acc[0]), float(acc[1]), float(acc[2])))
        if len(self._acc_t) > 4000:
            del self._acc_t[:2000]
            del self._acc[:2000]

    def on_state(self) -> None:
        """After each robot state (on the feeding thread): check the model in force against what the
        states now say the robot did. Its prediction for the time of the states' newest acceleration
        estimate must be within WATCH_M_S2 of it; WATCH_STRIKES misses in a row withdraw the model
        (`withdrawn`), so whatever the filter makes of a wrench the robot does not answer (a hand let
        go at once, the force limit holding the robot) lasts one state latency, not the filter's
        memory. The next fit that earns its use puts a model back."""
        if self._coef is None:
            self._strikes = 0
            return
        p = self.poses
        if not p._acc_t or p._acc_t[-1] <= self._checked_ns:
            return
        self._checked_ns = t_state = p._acc_t[-1]
        t_robot = t_state - p.latency_ns
        at = self._acc_t
        j = bisect_right(at, t_robot)
        if j == 0 or t_robot - at[j - 1] > HOLD_NS:
            return
        a = self._acc[j - 1]
        pose = p.at(t_robot)  # roll/tilt then, to bring the prediction into world axes
        w = rotation_in_world(np.array([pose.roll]), np.array([pose.tilt]), self.convention)[0] @ np.asarray(a)
        miss = float(np.linalg.norm(w - np.asarray(p._acc[-1])))
        self._strikes = self._strikes + 1 if miss > WATCH_M_S2 else 0
        if self._strikes >= WATCH_STRIKES:
            self._coef = None
            self._strikes = 0
            self.withdrawn += 1

    @property
    def in_use(self) -> bool:
        """A model is in force: the acceleration at a drill sample needs no robot state after it."""
        return self._coef is not None

    def due(self, now_stamp: int) -> bool:
        return now_stamp - self._last_fit_ns >= int(REFIT_S * 1e9)

    def snapshot(self) -> tuple[np.ndarray, ...] | None:
        """The streams a fit needs, copied (cheap; call it under the lock the tracks are fed under)."""
        p = self.poses
        s = p._stamps
        if not s:
            return None
        self._last_fit_ns = s[-1]
        if len(s) < MIN_STATES or len(self._t) < 50:
            return None
        lo = bisect_right(s, s[-1] - int(FIT_S * 1e9))
        vel = np.array(p._lin_v[lo:], dtype=np.float64)
        if vel.ndim != 2 or vel.shape[1] != 3:
            return None
        return (np.array(s[lo:], dtype=np.int64), vel, np.array(p._roll[lo:]), np.array(p._tilt[lo:]),
                np.array(self._t, dtype=np.int64), np.array(self._u, dtype=np.float64))

    def fit(self, snap: tuple[np.ndarray, ...]) -> Admittance | None:
        """`identify` on a snapshot (no state of this object is touched: any thread). On one BLAS
        thread: in a busy real-time process a team of them costs more than it saves (2x here)."""
        from threadpoolctl import threadpool_limits

        state_t = snap[0]
        lat = self.poses.latency_ns
        period = int(np.median(np.diff(state_t)))
        lag = self.lag_ns if self.lag_ns is not None else lat + 2 * period
        with threadpool_limits(1):
            state_t, vel, roll, tilt, wrist_t, wrist = snap
            m = identify(state_t, vel, roll, tilt, wrist_t, wrist, latency_ns=lat, lag_ns=lag,
                         convention=self.convention)
            last = self.last_used
            if (m is None or not m.used) and last is not None:
                # a window that mixes other motion (a sweep before this trial) fits badly, but the
                # robot's admittance has not changed: the last model that held, checked on what is new
                again = recheck(last, state_t, vel, roll, tilt, wrist_t, wrist, latency_ns=lat, lag_ns=lag,
                                convention=self.convention)
                if again is not None and (again.used or m is None):
                    return again
            return m

    def install(self, m: Admittance | None) -> None:
        """Put `m` in force (under the feeding thread's lock): predictions start with the next wrist sample."""
        self.fits += 1
        self.model = m
        self._acc_t, self._acc = [], []
        self._coef = None
        if m is None or not m.used or not self._u:
            return
        self.last_used = m
        # the filters are run over the kept history once, so they are where the fit's were, and the
        # newest samples get their predictions at once: no gap until the next wrist sample
        self._alphas = m.alphas
        u = np.array(self._u, dtype=np.float64)
        states = filters(u, self._alphas)
        self._ubar = [list(f[-1]) for f in states]
        self._coef = np.array(m.gain).T
        k = min(len(self._t), 8)
        recent = np.column_stack([u[-k:] - f[-k:] for f in states]) @ self._coef
        self._acc_t = list(self._t)[-k:]
        self._acc = [(float(a[0]), float(a[1]), float(a[2])) for a in recent]

    def refit(self) -> Admittance | None:
        """snapshot, fit and install in one go (single-threaded callers: the replay, tests)."""
        snap = self.snapshot()
        m = None if snap is None else self.fit(snap)
        self.install(m)
        return m

    def acc_many(self, stamps: Sequence[int], rolls: Sequence[float], tilts: Sequence[float],
                 accs: list[tuple[float, float, float]]) -> list[tuple[float, float, float]]:
        """World-axis accelerations at drill `stamps` (acquisition times): the wrist's prediction of
        the newest wrist sample at or before each stamp (at most HOLD_NS old; interpolated when a
        later one exists), turned into world axes by R(roll, tilt) in the predictor's convention,
        else `accs` as they are."""
        at = self._acc_t
        if self._coef is None or not at:
            return accs
        out = list(accs)
        lim = ACC_MAX_M_S2
        tilt_first = self.convention == "tilt-roll"
        for i, stamp in enumerate(stamps):
            j = bisect_right(at, stamp)
            if j == 0 or stamp - at[j - 1] > HOLD_NS:
                continue
            if j < len(at):
                t0, t1 = at[j - 1], at[j]
                f = (stamp - t0) / (t1 - t0)
                a0, a1 = self._acc[j - 1], self._acc[j]
                a = (a0[0] + f * (a1[0] - a0[0]), a0[1] + f * (a1[1] - a0[1]), a0[2] + f * (a1[2] - a0[2]))
            else:
                a = self._acc[j - 1]
            cr, sr, ct, st = math.cos(rolls[i]), math.sin(rolls[i]), math.cos(tilts[i]), math.sin(tilts[i])
            # R @ a_tool written out (fsd_common.rig.rotation_in_world): a 3x3 in numpy costs more
            if tilt_first:  # Ry(tilt) @ Rx(roll)
                w0 = ct * a[0] + st * sr * a[1] + st * cr * a[2]
                w1 = cr * a[1] - sr * a[2]
                w2 = -st * a[0] + ct * sr * a[1] + ct * cr * a[2]
            else:  # Rx(roll) @ Ry(tilt)
                w0 = ct * a[0] + st * a[2]
                w1 = sr * st * a[0] + cr * a[1] - sr * ct * a[2]
                w2 = -cr * st * a[0] + sr * a[1] + cr * ct * a[2]
            out[i] = (max(-lim, min(lim, w0)), max(-lim, min(lim, w1)), max(-lim, min(lim, w2)))
            self.predicted += 1
        return out
