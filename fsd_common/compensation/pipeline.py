"""The tip-force pipeline of one drill sample, as a pure function (`compensate`).

The live compensator calls it for every drill sample; analysis calls the same function to re-score
recorded trials, so a recorded tip force and a re-scored one can only differ by their inputs.

Steps (issue 6; docs/compensator.md):

1. the robot orientation (roll, tilt) at the drill stamp is an input (`PoseTrack` in tracks.py
   interpolates robot/measured_js and says whether it is `stale` or `moving`);
2. the tool weight the artifact predicts at that pose (biases included) is removed; outside the
   calibrated range the output is flagged `extrapolated`. With the robot's acceleration `acc`, the
   tool's inertial load (the rigid-body model with g replaced by -a: identified mass and centre of
   mass) is part of the removed tool weight;
3. the hand-force leakage the artifact predicts from the wrist sample at the same instant is
   removed (outside the model's training domain: `extrapolated` and `hand-outside-domain`, the
   artifact's linear fallback);
4. the re-zero offset is removed, then the tip force follows from the compensated wrench and the
   lever arm d along the drill sensor's z axis: τ = r × F with r = (0, 0, d) gives
   F_x = τ_y / d, F_y = -τ_x / d, F_z = f_z. d is the artifact's `lever_arm_m`, the distance to the
   burr's centre (`tip_offset_m - burr_radius_m`): a spherical burr's contact force is normal to its
   surface, so it passes through the centre, and τ = c × F holds for any contact point on the
   sphere (an artifact without it, e.g. the oracle: `tip_offset_m`).
   The paper writes f_tip = [τ_x/d, τ_y/d, f_z]: that swaps the lateral axes (and one sign) but has
   the same magnitude, so its RMSE figures stand; fsd uses the cross product.
5. `overload` when any raw drill axis is near the sensor's range (the reading is then clipped and
   no compensation can be trusted).

Arithmetic is on plain floats: for 6-vectors, each small numpy operation costs about a microsecond,
more than the arithmetic itself. The artifact's models may use numpy; their outputs are converted
once with `tolist()`.
"""

from __future__ import annotations

import math
from collections.abc import Generator, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

from fsd_common.errors import CalibrationError
from fsd_common.steps import drive

Vec6 = tuple[float, float, float, float, float, float]
ZERO6: Vec6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

# every flag a TipForce can carry, in the order they are listed
STALE = "stale"
MOVING = "moving"
EXTRAPOLATED = "extrapolated"
NO_CALIBRATION = "no-calibration"
OVERLOAD = "overload"
# the hand wrench lies outside the hand-force model's training domain: the leakage is the fallback's
# guess, so a large tip force may be that guess's error (the alarm will not call it limit or ok)
OUTSIDE_DOMAIN = "hand-outside-domain"
FLAGS = (STALE, MOVING, EXTRAPOLATED, NO_CALIBRATION, OVERLOAD, OUTSIDE_DOMAIN)


class ArtifactLike(Protocol):
    """What the pipeline needs from a calibration artifact (fsd_common.calibration.artifact.Artifact,
    or the oracle built from the simulator's true parameters)."""

    # read-only: an artifact may expose these as frozen fields or properties
    @property
    def id(self) -> str: ...

    @property
    def tip_offset_m(self) -> float: ...  # the tip's distance; the lever arm is `lever_arm(artifact)`

    @property
    def has_hand_force(self) -> bool: ...

    def tool_weight(self, sensor: str, roll: float, tilt: float) -> tuple[Any, bool]: ...

    def has_tool_weight(self, sensor: str) -> bool: ...

    def hand_force(self, wrist_raw6: Any, drill_minus_tool6: Any, roll: float, tilt: float) -> tuple[Any, bool]: ...


WRIST_SENSOR = "wrist"  # the artifact's wrist tool-weight model: the hand-force features' baseline


@dataclass(frozen=True, slots=True)
class Limits:
    """Overload detection on the raw drill reading: per axis, `fraction` of the sensor's range."""

    force_n: float = 18.0
    torque_nm: float = 0.25
    fraction: float = 0.95

    @property
    def force_max(self) -> float:
        return self.force_n * self.fraction

    @property
    def torque_max(self) -> float:
        return self.torque_nm * self.fraction


NANO43 = Limits()


class TipResult(NamedTuple):
    """The pipeline's output for one drill sample (the TipForce fields that do not come from the stream)."""

    force: tuple[float, float, float]  # N at the tip, drill sensor frame
    magnitude: float  # N
    wrench: Vec6  # compensated drill wrench [N, N·m]
    tool_weight: Vec6  # removed tool weight (biases included) [N, N·m]
    hand_force: Vec6  # removed hand-force leakage [N, N·m]
    calibration: str  # artifact id, "" when none
    flags: tuple[str, ...]  # subset of FLAGS, in FLAGS order


def lever_arm(artifact: ArtifactLike) -> float:
    """The tip force's lever arm (m): the artifact's `lever_arm_m` (to the burr's centre) when it has
    one, else its `tip_offset_m`."""
    d = getattr(artifact, "lever_arm_m", None)
    return artifact.tip_offset_m if d is None else d


def _floats(v: Any) -> list[float]:
    return v.tolist() if hasattr(v, "tolist") else [float(x) for x in v]


def tip_force(wrench: Sequence[float], d: float) -> tuple[float, float, float]:
    """Force at a tip at r = (0, 0, d) from the wrench it causes at the sensor (τ = r × F)."""
    return (wrench[4] / d, -wrench[3] / d, wrench[2])


def is_overload(drill: Sequence[float], limits: Limits = NANO43) -> bool:
    fm, tm = limits.force_max, limits.torque_max
    return (abs(drill[0]) > fm or abs(drill[1]) > fm or abs(drill[2]) > fm
            or abs(drill[3]) > tm or abs(drill[4]) > tm or abs(drill[5]) > tm)


def compensate(
    drill: Sequence[float],
    roll: float,
    tilt: float,
    wrist: Sequence[float] | None,
    artifact: ArtifactLike | None,
    offset: Sequence[float] = ZERO6,
    *,
    stale: bool = False,
    moving: bool = False,
    drill_sensor: str = "drill",
    limits: Limits = NANO43,
    fallback_tip_offset_m: float = 0.15,
    acc: tuple[float, float, float] | None = None,
) -> TipResult:
    """Tip force of one drill sample.

    drill: raw drill wrench [fx, fy, fz, tx, ty, tz] (N, N·m, drill sensor frame).
    roll, tilt: robot orientation at the drill stamp (rad, fsd_common.kinematics convention).
    wrist: raw wrist wrench at the same instant, or None when no wrist sample is within the skew
        (then no leakage is removed and the output is flagged `stale`).
    artifact: the loaded calibration, or None (raw wrench minus offset, flagged `no-calibration`,
        tip offset `fallback_tip_offset_m`).
    offset: the re-zero offset, subtracted after tool weight and hand force.
    stale, moving: the pose flags of the sample (from PoseTrack.at).
    acc: the end effector's linear acceleration (world axes, m/s², PoseTrack.at) for the inertial
        load, or None (no inertia compensation).
    """
    d0, d1, d2, d3, d4, d5 = drill
    o0, o1, o2, o3, o4, o5 = offset
    extrapolated = outside = False
    if artifact is None:
        tw = ZERO6
        hf = ZERO6
        calibration = ""
        d = fallback_tip_offset_m
        w = (d0 - o0, d1 - o1, d2 - o2, d3 - o3, d4 - o4, d5 - o5)
    else:
        calibration = artifact.id
        d = lever_arm(artifact)
        tw_raw, ex = artifact.tool_weight(drill_sensor, roll, tilt)
        t0, t1, t2, t3, t4, t5 = _floats(tw_raw)
        tw = (t0, t1, t2, t3, t4, t5)
        extrapolated = bool(ex)
        if acc is not None and (acc[0] or acc[1] or acc[2]) and hasattr(artifact, "inertial_load"):
            inertia = artifact.inertial_load(drill_sensor, roll, tilt, acc)
            if inertia is not None:
                i0, i1, i2, i3, i4, i5 = inertia
                t0, t1, t2, t3, t4, t5 = tw = (t0 + i0, t1 + i1, t2 + i2, t3 + i3, t4 + i4, t5 + i5)
            if wrist is not None and artifact.has_hand_force:
                # the wrist also carries what it holds as the robot accelerates: not the hand's
                # wrench, so out of the hand-force features as the tool weight is (its baseline)
                w_in = artifact.inertial_load(WRIST_SENSOR, roll, tilt, acc)
                if w_in is not None:
                    wrist = [a - b for a, b in zip(wrist, w_in, strict=True)]
        d0 -= t0 + o0
        d1 -= t1 + o1
        d2 -= t2 + o2
        d3 -= t3 + o3
        d4 -= t4 + o4
        d5 -= t5 + o5
        if artifact.has_hand_force:
            if wrist is None:
                stale = True
                hf = ZERO6
            else:
                hf_raw, ex = artifact.hand_force(wrist, (d0, d1, d2, d3, d4, d5), roll, tilt)
                h0, h1, h2, h3, h4, h5 = _floats(hf_raw)
                hf = (h0, h1, h2, h3, h4, h5)
                outside = bool(ex)
                extrapolated = extrapolated or outside
                d0 -= h0
                d1 -= h1
                d2 -= h2
                d3 -= h3
                d4 -= h4
                d5 -= h5
        else:
            hf = ZERO6
        w = (d0, d1, d2, d3, d4, d5)
    fx, fy, fz = w[4] / d, -w[3] / d, w[2]
    fm, tm = limits.force_n * limits.fraction, limits.torque_nm * limits.fraction
    r0, r1, r2, r3, r4, r5 = drill
    overload = (r0 > fm or -r0 > fm or r1 > fm or -r1 > fm or r2 > fm or -r2 > fm
                or r3 > tm or -r3 > tm or r4 > tm or -r4 > tm or r5 > tm or -r5 > tm)
    flags = _flags(stale, moving, extrapolated, artifact is None, overload, outside)
    return TipResult((fx, fy, fz), math.sqrt(fx * fx + fy * fy + fz * fz), w, tw, hf, calibration, flags)


def _flags(stale: bool, moving: bool, extrapolated: bool, no_calibration: bool, overload: bool,
           outside: bool = False) -> tuple[str, ...]:
    """The output flags, always in the same order (per-sample and batch paths alike)."""
    flags = []
    if stale:
        flags.append(STALE)
    if moving:
        flags.append(MOVING)
    if extrapolated:
        flags.append(EXTRAPOLATED)
    if no_calibration:
        flags.append(NO_CALIBRATION)
    if overload:
        flags.append(OVERLOAD)
    if outside:
        flags.append(OUTSIDE_DOMAIN)
    return tuple(flags)


IMPOSSIBLE = 2.0  # a tool weight or leakage beyond twice the drill sensor's range cannot be read by it
POSE_PROBES = (-0.6, -0.3, 0.0, 0.3, 0.6)  # rad, roll x tilt, for models that do not say their range


def check_artifact(artifact: ArtifactLike, drill_sensor: str = "drill", limits: Limits = NANO43) -> None:
    """Everything the live pipeline will ask of an artifact, asked once before it is swapped in.

    Raises CalibrationError naming what is wrong, so a push is refused before a sample sees it.
    """
    drive(check_artifact_steps(artifact, drill_sensor, limits))


def check_artifact_steps(artifact: ArtifactLike, drill_sensor: str = "drill",
                         limits: Limits = NANO43) -> Generator[None, None, None]:
    """`check_artifact` in slices (a yield between probe groups), for the worker between samples.

    Beyond its shape, the artifact is run on probes: the tool weight over a roll x tilt grid, and the
    hand-force model (not only its fallback) at points inside its own training domain. Any
    non-finite output, or one beyond IMPOSSIBLE x the sensor's range, refuses it: an artifact that
    passes cannot make the live tip stream non-finite or absurd where it was trained."""
    aid = getattr(artifact, "id", None)
    if not isinstance(aid, str) or not aid:
        raise CalibrationError("artifact has no id")
    d = getattr(artifact, "tip_offset_m", None)
    if not isinstance(d, (int, float)) or not math.isfinite(d) or not 0.0 < d < 1.0:
        raise CalibrationError(f"tip offset {d!r} m is not a plausible distance (0 < d < 1 m)")
    arm = lever_arm(artifact)
    if not isinstance(arm, (int, float)) or not math.isfinite(arm) or not 0.0 < arm <= d:
        raise CalibrationError(f"lever arm {arm!r} m (to the burr's centre) is not in (0, tip offset {d} m]")
    if not artifact.has_tool_weight(drill_sensor):
        raise CalibrationError(f"artifact has no tool-weight model for the {drill_sensor!r} sensor")
    bound = (IMPOSSIBLE * limits.force_n,) * 3 + (IMPOSSIBLE * limits.torque_nm,) * 3
    try:
        yield from _probe_steps(artifact, drill_sensor, bound)
    except CalibrationError:
        raise
    except Exception as exc:  # whatever the model raises, the artifact is refused with it
        raise CalibrationError(f"artifact fails a probe evaluation: {type(exc).__name__}: {exc}") from None


def _probe_steps(artifact: ArtifactLike, drill_sensor: str, bound: tuple[float, ...]) -> Generator[None, None, None]:
    rolls, tilts = _pose_grid(artifact, drill_sensor)
    for roll in rolls:
        yield
        for tilt in tilts:
            tw, ex = artifact.tool_weight(drill_sensor, roll, tilt)
            _check6(tw, f"tool weight at roll {roll:g}, tilt {tilt:g} rad", bound)
            bool(ex)
    wrist = (0.1, -0.2, 0.3, 0.001, -0.002, 0.003)
    if artifact.has_hand_force:
        for roll, tilt in ((0.0, 0.0), (0.3, -0.3), (-0.3, 0.3)):
            hf, _ = artifact.hand_force(wrist, ZERO6, roll, tilt)  # wherever this lands: finite
            _check6(hf, "hand force")
        hand = getattr(artifact, "hand", None)
        domain = getattr(hand, "domain", None)
        if domain is not None:  # both models where the selected one is used: inside its training domain
            pose = {"roll": (rolls[0], rolls[-1]), "tilt": (tilts[0], tilts[-1])}
            for k, x in enumerate(_domain_probes(domain, list(getattr(hand, "features", [])), pose)):
                if k % 4 == 0:
                    yield
                if domain.contains(x):
                    _check6(hand.model(x), "hand-force model inside its training domain", bound)  # type: ignore[union-attr]
                    _check6(hand.fallback(x), "hand-force fallback inside the training domain", bound)  # type: ignore[union-attr]
    yield
    res = compensate((0.0,) * 6, 0.0, 0.0, wrist, artifact, drill_sensor=drill_sensor)
    if not all(math.isfinite(x) for x in res.wrench):
        raise CalibrationError("artifact gives a non-finite tip force at the home pose")


def _pose_grid(artifact: ArtifactLike, drill_sensor: str) -> tuple[list[float], list[float]]:
    """5 x 5 roll and tilt probes over the drill model's calibrated range (POSE_PROBES without one)."""
    tool_range = getattr(artifact, "tool_range", None)
    if tool_range is None:
        return list(POSE_PROBES), list(POSE_PROBES)
    lo, hi = tool_range(drill_sensor)
    return ([float(lo[0] + (hi[0] - lo[0]) * k / 4) for k in range(5)],
            [float(lo[1] + (hi[1] - lo[1]) * k / 4) for k in range(5)])


PROBE_REACH = 100.0  # N or N·m: a domain bound further than this from the mean is not probed beyond it


def _domain_probes(domain: Any, features: list[str], pose: dict[str, tuple[float, float]]) -> list[Any]:
    """The domain's mean, and half-way to each bound of each feature from it. A domain may leave a
    feature unbounded (roll and tilt: lo/hi of ±1e6 with no weight in the distance), so orientation
    features reach only the calibrated pose range and others at most PROBE_REACH from the mean:
    the probes stay where real inputs can be."""
    import numpy as np

    mean, lo, hi = (np.asarray(a, dtype=np.float64) for a in (domain.mean, domain.lo, domain.hi))
    out = [mean]
    for i in range(mean.shape[0]):
        name = features[i] if i < len(features) else ""
        reach_lo, reach_hi = pose.get(name, (mean[i] - PROBE_REACH, mean[i] + PROBE_REACH))
        for edge in (max(lo[i], reach_lo), min(hi[i], reach_hi)):
            x = mean.copy()
            x[i] = (mean[i] + edge) / 2
            out.append(x)
    return out


def _check6(v: Any, what: str, bound: tuple[float, ...] | None = None) -> None:
    try:
        xs = _floats(v)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{what} is not a wrench: {exc}") from None
    if len(xs) != 6 or not all(math.isfinite(x) for x in xs):
        raise CalibrationError(f"{what} must be 6 finite numbers, got {xs!r}")
    if bound is not None and any(abs(x) > b for x, b in zip(xs, bound, strict=True)):
        raise CalibrationError(f"{what} is {[float(f'{x:.3g}') for x in xs]}: beyond what the drill sensor "
                               f"can read ({IMPOSSIBLE:g} x its range, {bound[0]:g} N / {bound[3]:g} N·m)")


def compensate_many(
    drill: Any,
    roll: Any,
    tilt: Any,
    wrist: Sequence[Sequence[float] | None],
    artifact: ArtifactLike | None,
    offset: Sequence[float] = ZERO6,
    *,
    stale: Sequence[bool] | None = None,
    moving: Sequence[bool] | None = None,
    drill_sensor: str = "drill",
    limits: Limits = NANO43,
    fallback_tip_offset_m: float = 0.15,
    batch: bool = True,
    acc: Sequence[tuple[float, float, float]] | None = None,
) -> list[TipResult]:
    """`compensate` for N samples at once, with the same result per sample (tested to 1e-12).

    drill (N, 6), roll and tilt (N,), wrist: N wrenches or None. Uses the artifact's batch
    evaluators (`tool_weight_many`, `hand_force_many`) when it has them, which is what lets the
    live service catch up with a backlog at 7 kHz; otherwise (or with batch=False, e.g. when
    `batch_consistent(artifact)` is False) it calls `compensate` per sample.
    """
    n = len(wrist)
    if n == 0:
        return []
    if not batch or artifact is None or not has_batch(artifact):
        st = [False] * n if stale is None else [bool(x) for x in stale]
        mv = [False] * n if moving is None else [bool(x) for x in moving]
        return [compensate(tuple(float(x) for x in drill[i]), float(roll[i]), float(tilt[i]), wrist[i], artifact, offset,
                           stale=st[i], moving=mv[i], drill_sensor=drill_sensor, limits=limits,
                           fallback_tip_offset_m=fallback_tip_offset_m, acc=None if acc is None else acc[i])
                for i in range(n)]
    return compensate_rows(drill, roll, tilt, wrist, artifact, offset, stale=stale, moving=moving,
                           drill_sensor=drill_sensor, limits=limits, acc=acc).tip_results()


class Rows(NamedTuple):
    """`compensate_rows`' results as columns, one row per sample: what a TipResult holds but the
    tip force and its magnitude (the caller makes them from the wrench, as `compensate_many` does).
    Rows are lists of floats: the compensator builds its tip messages from them without a
    TipResult per sample."""

    tip_offset_m: float  # the lever arm the tip force divides by: to the burr's centre (`lever_arm`)
    calibration: str
    wrench: list[list[float]]
    tool_weight: list[list[float]]
    hand_force: list[Sequence[float]]
    flags: list[tuple[str, ...]]

    def tip_results(self) -> list[TipResult]:
        """One TipResult per row, the tip force from the wrench as `compensate` makes it."""
        d, cal = self.tip_offset_m, self.calibration
        out = []
        sqrt = math.sqrt
        for w, tw, hf, fl in zip(self.wrench, self.tool_weight, self.hand_force, self.flags, strict=True):
            fx, fy, fz = w[4] / d, -w[3] / d, w[2]  # as `compensate` does it: the same bits
            out.append(TipResult((fx, fy, fz), sqrt(fx * fx + fy * fy + fz * fz), tuple(w), tuple(tw),  # type: ignore[arg-type]
                                 tuple(hf), cal, fl))  # type: ignore[arg-type]
        return out


def compensate_rows(
    drill: Any,
    roll: Any,
    tilt: Any,
    wrist: Sequence[Sequence[float] | None],
    artifact: ArtifactLike,
    offset: Sequence[float] = ZERO6,
    *,
    stale: Sequence[bool] | None = None,
    moving: Sequence[bool] | None = None,
    drill_sensor: str = "drill",
    limits: Limits = NANO43,
    acc: Sequence[tuple[float, float, float]] | None = None,
) -> Rows:
    """`compensate_many` with the artifact's batch evaluators (`has_batch(artifact)`), as columns."""
    n = len(wrist)
    st = [False] * n if stale is None else [bool(x) for x in stale]
    mv = [False] * n if moving is None else [bool(x) for x in moving]
    import numpy as np

    fused = artifact.fused(drill_sensor) if hasattr(artifact, "fused") else None
    if (fused is not None and (acc is None or not any(map(any, acc)))
            and (not artifact.has_hand_force or not any(w is None for w in wrist))):
        # the usual batch, in a few dozen numpy calls (fsd_common.calibration.fused)
        got = fused(drill, wrist, roll, tilt, offset)
        if got is not None:
            D, Wc, TW, HF, out_domain = got
            if out_domain is None:
                return _rows(D, Wc, TW, HF, None, None, st, mv, artifact, limits)
            ext = out_domain.tolist()
            return _rows(D, Wc, TW, HF, ext, ext, st, mv, artifact, limits)
    D = np.asarray(drill, dtype=np.float64).reshape(n, 6)
    R = np.asarray(roll, dtype=np.float64).reshape(n)
    T = np.asarray(tilt, dtype=np.float64).reshape(n)
    TW, ex = artifact.tool_weight_many(drill_sensor, R, T)  # type: ignore[attr-defined]
    TW = np.asarray(TW, dtype=np.float64).reshape(n, 6)
    wrist_inertia = None  # (N, 6): the wrist's inertial load, out of the hand-force features
    if acc is not None and hasattr(artifact, "inertial_load_many"):
        A3 = np.asarray(acc, dtype=np.float64).reshape(n, 3)
        moved = A3.any(axis=1)
        if moved.any():
            inertia = artifact.inertial_load_many(drill_sensor, R[moved], T[moved], A3[moved])
            if inertia is not None:
                TW = TW.copy()
                TW[moved] += inertia
            if artifact.has_hand_force:
                w_in = artifact.inertial_load_many(WRIST_SENSOR, R[moved], T[moved], A3[moved])
                if w_in is not None:
                    wrist_inertia = np.zeros((n, 6))
                    wrist_inertia[moved] = w_in
    ext = np.asarray(ex, dtype=bool).reshape(n)
    outside = np.zeros(n, dtype=bool)
    # D - (TW + offset), in the order `compensate` subtracts them
    Wc = D - (TW + np.asarray(offset, dtype=np.float64)) if any(offset) else D - TW
    HF = None
    if artifact.has_hand_force:
        missing = [i for i, w in enumerate(wrist) if w is None]
        if not missing:  # the usual case: every sample has its wrist sample, no masks needed
            Wa = np.asarray(wrist, dtype=np.float64).reshape(n, 6)
            if wrist_inertia is not None:
                Wa = Wa - wrist_inertia
            hf, hex_ = artifact.hand_force_many(Wa, Wc, R, T)  # type: ignore[attr-defined]
            HF = np.asarray(hf, dtype=np.float64).reshape(n, 6)
            outside = np.asarray(hex_, dtype=bool).reshape(n)
            ext = ext | outside
            Wc = Wc - HF
        else:
            for i in missing:
                st[i] = True
            HF = np.zeros((n, 6))
            have = np.ones(n, dtype=bool)
            have[missing] = False
            if have.any():
                Wr = np.array([w for w in wrist if w is not None], dtype=np.float64).reshape(-1, 6)
                if wrist_inertia is not None:
                    Wr = Wr - wrist_inertia[have]
                hf, hex_ = artifact.hand_force_many(Wr, Wc[have], R[have], T[have])  # type: ignore[attr-defined]
                HF[have] = hf
                ext = ext.copy()
                outside[have] = np.asarray(hex_, dtype=bool).reshape(-1)
                ext[have] |= outside[have]
                Wc = Wc - HF
    return _rows(D, Wc, TW, HF, ext.tolist() if ext.any() else None,
                    outside.tolist() if outside.any() else None, st, mv, artifact, limits)


def _rows(D: Any, Wc: Any, TW: Any, HF: Any | None, ext: list[bool] | None, outside: list[bool] | None,
          st: list[bool], mv: list[bool], artifact: ArtifactLike, limits: Limits) -> Rows:
    """compensate_rows' Rows from its (N, 6) arrays: the drill wrench (for the overload flag), the
    compensated wrench, tool weight and hand force (None: no model), and per sample extrapolated /
    outside the hand-force domain (None: none is)."""
    n = len(st)
    fm, tm = limits.force_n * limits.fraction, limits.torque_nm * limits.fraction
    over: list[bool] | None = None
    peak = abs(D).max(axis=0).tolist()  # per axis over the batch: the per-sample test only near the range
    if max(peak[:3]) > fm or max(peak[3:]) > tm:
        A = abs(D)
        over = ((A[:, :3].max(axis=1) > fm) | (A[:, 3:].max(axis=1) > tm)).tolist()
    hfs: list[Sequence[float]] = [ZERO6] * n if HF is None else HF.tolist()
    if not (any(st) or any(mv) or ext or over):  # the usual batch: no flag on any sample
        flags: list[tuple[str, ...]] = [()] * n
    else:
        no = [False] * n
        flags = [_flags(s, m, e, False, o, u)
                 for e, o, s, m, u in zip(ext or no, over or no, st, mv, outside or no, strict=True)]
    return Rows(lever_arm(artifact), artifact.id, Wc.tolist(), TW.tolist(), hfs, flags)


def has_batch(artifact: ArtifactLike) -> bool:
    return hasattr(artifact, "tool_weight_many") and (not artifact.has_hand_force or hasattr(artifact, "hand_force_many"))


def batch_consistent(artifact: ArtifactLike | None, drill_sensor: str = "drill", tol: float = 1e-9) -> bool:
    """True when the artifact's batch evaluators give what its per-sample ones give (to `tol`) at
    probe inputs inside and outside its ranges. The service checks this once per loaded artifact
    and compensates a backlog per sample when it is False, so live output never depends on which
    evaluator ran."""
    return drive(batch_consistent_steps(artifact, drill_sensor, tol))


def batch_consistent_steps(artifact: ArtifactLike | None, drill_sensor: str = "drill",
                           tol: float = 1e-9) -> Generator[None, None, bool]:
    """`batch_consistent` in slices of a few hundred µs (each batch, then two probes at a time), for
    the compensator's worker to run between drill samples."""
    if artifact is None or not has_batch(artifact):
        return False
    import numpy as np

    yield
    rng = np.random.default_rng(12345)
    n = 8  # runs on every hot reload, next to the live stream: keep it short
    roll = rng.uniform(-0.9, 0.9, n)
    tilt = rng.uniform(-0.9, 0.9, n)
    drill = rng.normal(0.0, 1.0, (n, 6)) * [1, 1, 1, 0.02, 0.02, 0.02]
    wrist: list[tuple[float, ...] | None] = [tuple(x) for x in rng.normal(0.0, 5.0, (n, 6)) * [1, 1, 1, 0.1, 0.1, 0.1]]
    # the usual batch (every wrist sample there, no offset), and one through the other branches: a
    # missing wrist sample, a re-zero offset and accelerations (one of them none)
    offset = tuple(rng.normal(0.0, 0.01, 6).tolist())
    accs = [tuple(x) for x in rng.normal(0.0, 0.5, (4, 3)).tolist()]
    accs[2] = (0.0, 0.0, 0.0)
    probes = [(list(range(n)), wrist, ZERO6, None, roll, tilt),
              ([0, 1, 2, 3], [wrist[0], None, wrist[2], wrist[3]], offset, accs, roll, tilt)]
    try:
        if hasattr(artifact, "tool_range"):  # and the usual batch, inside the calibrated range (the fused path)
            lo, hi = artifact.tool_range(drill_sensor)
            inside = lo + (hi - lo) * rng.uniform(0.2, 0.8, (n, 2))
            probes.append((list(range(n)), wrist, ZERO6, None, inside[:, 0], inside[:, 1]))
        for rows, wr, off, acc, rolls, tilts in probes:
            yield
            many = compensate_many(drill[rows], rolls[rows], tilts[rows], wr, artifact, off, drill_sensor=drill_sensor,
                                   acc=acc)
            for k, (i, got) in enumerate(zip(rows, many, strict=True)):
                if k % 2 == 0:
                    yield
                one = compensate(tuple(drill[i].tolist()), float(rolls[i]), float(tilts[i]), wr[k], artifact, off,
                                 drill_sensor=drill_sensor, acc=None if acc is None else acc[k])
                if got.flags != one.flags or max(abs(a - b) for a, b in zip(got.wrench, one.wrench, strict=True)) > tol:
                    return False
    except Exception:  # a batch evaluator that fails is not used
        return False
    return True
