"""Short histories of the robot pose and the wrist wrench, looked up at a drill sample's stamp.

Both are appended in stamp order by the compensator's worker thread (one writer, no locks) and
trimmed to a few seconds. Lookups are a bisect plus a little float arithmetic.

The robot reports its pose late (REMS: ~10 ms from the controller to the PC), so a state stamped t
says where the robot was at t - latency. `PoseTrack(latency_ns=...)` pairs on that acquisition
time: the pose of a drill sample taken at t is the one stamped t + latency, extrapolated with the
reported velocity while it has not arrived yet. The latency is estimated on the tool-weight sweeps
(`fsd calibrate tool-weight`, stored in the artifact as `pose_latency_s`).
"""

from __future__ import annotations

import operator
from bisect import bisect_right
from collections.abc import Sequence
from typing import NamedTuple

LINEAR_JOINTS = ("x", "y", "z")
# this many samples in a row older than the newest kept one: the sender's clock stepped back (or
# the newest was stamped in the future): forget the history and start again from them
REBASE_AFTER = 5


ZERO3 = (0.0, 0.0, 0.0)
# the linear acceleration is the slope of the reported x/y/z velocities over this many states (25 ms
# at 200 Hz): fewer are noisier, more lag the touch-down pulses it is there to remove. The slope is
# taken against the state's index times the robot's period, not against receive stamps: the robot
# samples on its own clock, and a stall that delivers five states within a millisecond would
# otherwise read as a huge acceleration (and a false force of newtons).
ACC_STATES = 5
# least-squares slope weights over ACC_STATES equally spaced states: slope = Σ w_i v_i / period
_ACC_MID = (ACC_STATES - 1) / 2
ACC_WEIGHTS = tuple((i - _ACC_MID) / sum((k - _ACC_MID) ** 2 for k in range(ACC_STATES)) for i in range(ACC_STATES))
ACC_MAX_M_S2 = 5.0  # beyond what a cooperatively guided tool does: an estimate this large is an error


class Pose(NamedTuple):
    roll: float
    tilt: float
    stale: bool
    moving: bool
    acc: tuple[float, float, float] = ZERO3  # end-effector linear acceleration, world axes, m/s²


NO_POSE = Pose(0.0, 0.0, True, False)


class _Track:
    """Stamps kept in order: a stamp not newer than the newest kept is counted and dropped, and
    REBASE_AFTER older ones in a row drop the history instead (the sender's clock stepped back). The
    newest stamp again (a duplicate, a frozen clock) is only dropped: it is no step, and dropping the
    history for it left every earlier lookup with the first state after it."""

    def __init__(self) -> None:
        self._stamps: list[int] = []
        self.out_of_order = 0
        self.rebased = 0
        self._behind = 0

    def __len__(self) -> int:
        return len(self._stamps)

    def _admit(self, stamp: int) -> bool:
        """True: append `stamp` (the subclass clears its own lists when `_stamps` is empty now)."""
        if self._stamps and stamp <= self._stamps[-1]:
            self.out_of_order += 1
            if stamp == self._stamps[-1]:
                return False
            self._behind += 1
            if self._behind < REBASE_AFTER:
                return False
            self.rebased += 1
            self._stamps.clear()
        self._behind = 0
        return True


class PoseTrack(_Track):
    """Roll/tilt from robot/measured_js, interpolated at a stamp.

    `stale`: no state yet, the newest state is older than `stale_after_ns` at the stamp, or the two
    states around the stamp are farther apart than that (a hole: interpolating would be a guess).
    `moving`: a joint velocity of either state around the stamp exceeds its threshold (measured
    velocities when the message has them, else finite differences of positions).
    `acc`: the x/y/z joints' acceleration (the slope of their velocity over ACC_STATES states,
    placed at the window's middle), for the tool's inertial load.
    `latency_ns`: how late the states arrive (see the module docstring); lookups are at stamp +
    latency_ns. Past the newest state the pose is extrapolated with its velocity (at most
    stale_after_ns; the pose is stale beyond that anyway).
    """

    def __init__(self, stale_after_ns: int, moving_rad_s: float, moving_m_s: float,
                 roll_joint: str = "roll", tilt_joint: str = "tilt", keep: int = 4000,
                 latency_ns: int = 0, acceleration: bool = True) -> None:
        self.stale_after_ns = stale_after_ns
        self.latency_ns = latency_ns
        self.acceleration = acceleration  # False: no acceleration estimates (inertia compensation off)
        self.moving_rad_s = moving_rad_s
        self.moving_m_s = moving_m_s
        self.roll_joint = roll_joint
        self.tilt_joint = tilt_joint
        self.keep = keep
        super().__init__()
        self._roll: list[float] = []
        self._tilt: list[float] = []
        self._moving: list[bool] = []
        self._rate: list[tuple[float, float]] = []  # signed roll/tilt velocities, rad/s
        self._lin_v: list[tuple[float, ...]] = []  # x/y/z velocities, m/s
        self._acc_t: list[int] = []  # where each acceleration estimate belongs (window middles)
        self._acc: list[tuple[float, float, float]] = []
        self._index: dict[tuple[str, ...], tuple[int, int, tuple[int, ...]]] = {}
        self._last_pos: tuple[float, ...] = ()

    @property
    def newest_ns(self) -> int:
        return self._stamps[-1] if self._stamps else 0

    def add(self, stamp: int, names: Sequence[str], position: Sequence[float], velocity: Sequence[float]) -> None:
        """Append one joint state; raises ValueError when it lacks roll or tilt (caller counts it)."""
        key = tuple(names)
        idx = self._index.get(key)
        if idx is None:
            if self.roll_joint not in key or self.tilt_joint not in key:
                raise ValueError(f"joint state without {self.roll_joint!r}/{self.tilt_joint!r}: {list(key)}")
            lin = tuple(key.index(n) for n in LINEAR_JOINTS if n in key)
            idx = (key.index(self.roll_joint), key.index(self.tilt_joint), lin)
            self._index[key] = idx
        ir, it, lin = idx
        if len(position) != len(key):
            raise ValueError("joint state: name and position lengths differ")
        if not self._admit(stamp):
            return
        if not self._stamps:  # the first state, or the history was dropped for a clock step
            for lst in (self._roll, self._tilt, self._moving, self._rate, self._lin_v, self._acc_t, self._acc):
                lst.clear()
            self._last_pos = ()
        roll, tilt = float(position[ir]), float(position[it])
        if len(velocity) == len(key):
            vr, vt = float(velocity[ir]), float(velocity[it])
            lin_v = tuple(float(velocity[i]) for i in lin)
        elif self._stamps and len(self._last_pos) == len(key):
            dt = (stamp - self._stamps[-1]) * 1e-9
            p = self._last_pos
            vr, vt = (roll - self._roll[-1]) / dt, (tilt - self._tilt[-1]) / dt
            lin_v = tuple((position[i] - p[i]) / dt for i in lin)
        else:
            vr = vt = 0.0
            lin_v = tuple(0.0 for _ in lin)
        vl = max((abs(v) for v in lin_v), default=0.0)
        self._last_pos = tuple(float(x) for x in position)
        self._stamps.append(stamp)
        self._roll.append(roll)
        self._tilt.append(tilt)
        self._rate.append((vr, vt))
        self._lin_v.append(lin_v)
        self._moving.append(max(abs(vr), abs(vt)) > self.moving_rad_s or vl > self.moving_m_s)
        if self.acceleration and len(lin) == 3:
            self._add_acc()
        if len(self._stamps) > 2 * self.keep:
            for lst in (self._stamps, self._roll, self._tilt, self._moving, self._rate, self._lin_v):
                del lst[: self.keep]
        if len(self._acc_t) > 2 * self.keep:
            del self._acc_t[: self.keep]
            del self._acc[: self.keep]

    def _add_acc(self) -> None:
        """The least-squares slope of the newest ACC_STATES x/y/z velocities against their index
        times the robot's period (the mean interval of the kept history), clamped to ±ACC_MAX_M_S2."""
        n = ACC_STATES
        s = self._stamps
        if len(self._lin_v) < n or len(s) <= n:
            return
        # the robot's period: the mean interval over the whole kept history (seconds of states), so a
        # state that arrived late at either end moves it by a fraction of a per cent
        period = (s[-1] - s[0]) / (len(s) - 1) * 1e-9
        if period <= 0.0:
            return
        v = self._lin_v[-n:]
        acc = [0.0, 0.0, 0.0]
        # a hole in the window (states lost, not just late) and the index no longer counts time: no
        # estimate (zero: the inertial load goes unremoved rather than guessed)
        if s[-1] - s[-n] <= 2 * (n - 1) * period * 1e9:
            for k in range(3):
                a = sum(w * row[k] for w, row in zip(ACC_WEIGHTS, v, strict=True)) / period
                acc[k] = max(-ACC_MAX_M_S2, min(ACC_MAX_M_S2, a))
        t_mid = s[-1] - int(_ACC_MID * period * 1e9)
        if self._acc_t and t_mid <= self._acc_t[-1]:
            return
        self._acc_t.append(t_mid)
        self._acc.append((acc[0], acc[1], acc[2]))

    def covers(self, stamp: int) -> bool:
        """The states around a drill `stamp` have arrived: its pose is interpolated, not extrapolated,
        and (with acceleration) the acceleration estimate centred after it exists."""
        t = stamp + self.latency_ns
        if self._acc_t:
            return self._acc_t[-1] >= t
        return bool(self._stamps) and self._stamps[-1] >= t

    def acc_at(self, stamp: int) -> tuple[float, float, float]:
        """Linear acceleration at `stamp` (a state-clock stamp): interpolated between estimates, the
        newest held after them, zero before them."""
        s = self._acc_t
        n = len(s)
        if n == 0:
            return ZERO3
        i = bisect_right(s, stamp)
        if i >= n:
            return self._acc[-1]
        if i == 0:
            return ZERO3
        t0, t1 = s[i - 1], s[i]
        a = (stamp - t0) / (t1 - t0)
        a0, a1 = self._acc[i - 1], self._acc[i]
        return (a0[0] + a * (a1[0] - a0[0]), a0[1] + a * (a1[1] - a0[1]), a0[2] + a * (a1[2] - a0[2]))

    def at(self, stamp: int) -> Pose:
        """The pose at a drill sample's (acquisition) `stamp`."""
        rolls, tilts, stale, moving, acc = self.at_many((stamp,))
        return Pose(rolls[0], tilts[0], stale[0], moving[0], acc[0])

    def at_many(self, stamps: Sequence[int]) -> tuple[list[float], list[float], list[bool], list[bool],
                                                       list[tuple[float, float, float]]]:
        """`at` for each stamp of a batch, as columns (roll, tilt, stale, moving, acc): no Pose per
        sample, one lookup of the attributes per batch (the compensator's batch path)."""
        k = len(stamps)
        s = self._stamps
        n = len(s)
        if n == 0:
            return [0.0] * k, [0.0] * k, [True] * k, [False] * k, [ZERO3] * k
        lat, stale_ns = self.latency_ns, self.stale_after_ns
        roll, tilt, moving = self._roll, self._tilt, self._moving
        acc_t = self._acc_t
        if not acc_t:
            accs = [ZERO3] * k
        elif min(stamps) + lat >= acc_t[-1]:  # the usual batch: past the newest estimate, which holds
            accs = [self._acc[-1]] * k
        else:
            accs = [self.acc_at(stamp + lat) for stamp in stamps]
        rolls: list[float] = []
        tilts: list[float] = []
        stale: list[bool] = []
        mov: list[bool] = []
        for stamp in stamps:
            stamp += lat
            i = bisect_right(s, stamp)
            if i >= n:  # newer than every state: the newest, extrapolated with its velocity; stale once too old
                ahead = stamp - s[-1]
                vr, vt = self._rate[-1]
                dt = min(ahead, stale_ns) * 1e-9
                rolls.append(roll[-1] + vr * dt)
                tilts.append(tilt[-1] + vt * dt)
                stale.append(ahead > stale_ns)
                mov.append(moving[-1])
            elif i == 0:  # older than every state kept
                rolls.append(roll[0])
                tilts.append(tilt[0])
                stale.append(s[0] - stamp > stale_ns)
                mov.append(moving[0])
            else:
                t0, t1 = s[i - 1], s[i]
                a = (stamp - t0) / (t1 - t0)
                r0, k0 = roll[i - 1], tilt[i - 1]
                rolls.append(r0 + a * (roll[i] - r0))
                tilts.append(k0 + a * (tilt[i] - k0))
                stale.append(t1 - t0 > stale_ns)
                mov.append(moving[i - 1] or moving[i])
        return rolls, tilts, stale, mov, accs


def pose_latency_ns(configured_s: float | None, artifact: object) -> int:
    """The robot-state latency the pose lookups use: the session's `pose_latency_s` when set, else
    the artifact's (estimated on its tool-weight sweeps), else none."""
    if configured_s is not None:
        return int(configured_s * 1e9)
    return int(float(getattr(artifact, "pose_latency_s", 0.0) or 0.0) * 1e9)


class WristTrack(_Track):
    """Wrist wrenches by stamp: the value at a drill stamp from the nearest samples within `skew_ns`
    (linear interpolation when samples on both sides are within it, else the nearest one, else None).

    The wrenches are kept as one flat list of floats, six a sample: floats are not tracked by the
    garbage collector, and a new tuple per sample was (at 7 kHz, 7000 a second that counted towards
    the next collection, so the compensator's worker ran a young one every 0.1 s and the older
    generations' in turn: fsd_common.gcwatch)."""

    def __init__(self, skew_ns: int, keep: int = 8000) -> None:
        self.skew_ns = skew_ns
        self.keep = keep
        super().__init__()
        self._w: list[float] = []  # sample i's wrench is _w[6 * i : 6 * i + 6]

    def add(self, stamp: int, wrench: Sequence[float]) -> None:
        if len(wrench) != 6:
            raise ValueError(f"a wrist wrench is 6 numbers, got {len(wrench)}")
        if not self._admit(stamp):
            return
        if not self._stamps:
            self._w.clear()
        self._stamps.append(stamp)
        self._w.extend(wrench)
        self._trim()

    def add_many(self, stamps: Sequence[int], wrenches: Sequence[Sequence[float]]) -> None:
        """`add` for each sample of a batch, oldest first: appended at once when the batch is newer
        than the history and in order (a bridge's batch is), else one by one."""
        s = self._stamps
        if (not s or stamps[0] > s[-1]) and all(map(operator.lt, stamps, stamps[1:])):
            if not s:
                self._w.clear()
            ws = self._w
            had = len(ws)
            extend = ws.extend
            try:
                for w in wrenches:  # faster than chain.from_iterable for batches of tens
                    if len(w) != 6:
                        raise ValueError(f"a wrist wrench is 6 numbers, got {len(w)}")
                    extend(w)
            except BaseException:  # nothing of a refused batch stays: stamps and wrenches stay aligned
                del ws[had:]
                raise
            s.extend(stamps)
            self._behind = 0
            self._trim()
            return
        for stamp, wrench in zip(stamps, wrenches, strict=True):
            self.add(stamp, wrench)

    def _trim(self) -> None:
        """What `add` does each time the history passes 2 * keep (drop the oldest keep), for any
        number of samples appended since: a batch trimmed once kept up to a batch more than that."""
        n, k = len(self._stamps), self.keep
        if n > 2 * k:
            drop = n - (k + 1 + (n - 2 * k - 1) % k)
            del self._stamps[:drop]
            del self._w[: 6 * drop]

    def at(self, stamp: int) -> tuple[float, ...] | None:
        return self.at_many((stamp,))[0]

    def at_many(self, stamps: Sequence[int]) -> list[tuple[float, ...] | None]:
        """`at` for each stamp of a batch (one lookup of the attributes per batch)."""
        s = self._stamps
        n = len(s)
        if n == 0:
            return [None] * len(stamps)
        skew, ws = self.skew_ns, self._w
        out: list[tuple[float, ...] | None] = []
        for stamp in stamps:
            i = bisect_right(s, stamp)
            before = i > 0 and stamp - s[i - 1] <= skew
            after = i < n and s[i] - stamp <= skew
            if before and after:
                t0, t1 = s[i - 1], s[i]
                a = (stamp - t0) / (t1 - t0)
                j = 6 * i
                a0, a1, a2, a3, a4, a5, b0, b1, b2, b3, b4, b5 = ws[j - 6:j + 6]  # unrolled: a generator costs more
                out.append((a0 + a * (b0 - a0), a1 + a * (b1 - a1), a2 + a * (b2 - a2),
                            a3 + a * (b3 - a3), a4 + a * (b4 - a4), a5 + a * (b5 - a5)))
            elif before:
                out.append(tuple(ws[6 * i - 6:6 * i]))
            elif after:
                out.append(tuple(ws[6 * i:6 * i + 6]))
            else:
                out.append(None)
        return out

    def held(self, stamp: int, hold_ns: int) -> tuple[float, ...] | None:
        """The newest sample at or before `stamp` when it is at most `hold_ns` old (for a drill
        sample whose wrist neighbours are late: the held value beats removing no hand force)."""
        s = self._stamps
        i = bisect_right(s, stamp)
        if i > 0 and stamp - s[i - 1] <= hold_ns:
            return tuple(self._w[6 * i - 6:6 * i])
        return None
