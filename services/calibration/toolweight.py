"""Tool-weight calibration on plain arrays: physics and Bernstein models, grouped CV, held-out errors.

For each sensor (drill and wrist):

1. groups: one per trial; with a single trial, time segments of it dealt round-robin into folds
   (neighbouring samples are nearly identical, so a random split would leak).
2. physics model (`GravityWrenchRegressor`): out-of-fold predictions with those folds, then a fit
   on everything (mass, centre of mass, mounting, conditioning reported).
3. Bernstein model (`BernsteinRegressor`): for each degree in the grid, out-of-fold predictions
   with the range fixed to the whole calibrated range; per axis the degree with the lowest
   out-of-fold RMSE (the smallest degree within 2 % of it) is chosen, the axis refitted on
   everything and all axes elevated (exactly) to one common degree for storage.
4. the report: per axis RMSE and max |error| of both models on held-out data (out of fold).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from sklearn.model_selection import GroupKFold

from fsd_common.calibration.bernstein import BernsteinRegressor
from fsd_common.calibration.physics import GravityWrenchRegressor
from fsd_common.calibration.runtime import elevate
from fsd_common.rig import CONVENTIONS, DEFAULT_CONVENTION
from services.calibration.tooldata import DWELL_SPEED_RAD_S, SETTLE_S, CalibrationInputError, PoseWrench

AXES = ("fx", "fy", "fz", "tx", "ty", "tz")
DEGREES = tuple(range(1, 9))

Progress = Callable[[str], None]


def stderr_progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def quiet(msg: str) -> None:
    pass


def make_groups(trial_ids: Sequence[str], lengths: Sequence[int], *, segments: int = 40,
                folds: int = 5) -> tuple[np.ndarray, int]:
    """Group label per sample and the number of CV splits.

    Several trials: the group is the trial. One trial: `segments` contiguous time segments, dealt
    round-robin into `folds` groups, so every fold spans the whole sweep but neighbouring samples
    never straddle train and test.
    """
    n_trials = len(set(trial_ids))
    if n_trials >= 2:
        index = {t: i for i, t in enumerate(dict.fromkeys(trial_ids))}
        groups = np.concatenate([np.full(n, index[t]) for t, n in zip(trial_ids, lengths, strict=True)])
        return groups, min(folds, n_trials)
    n = int(sum(lengths))
    seg = np.minimum((np.arange(n) * segments) // max(n, 1), segments - 1)
    return seg % folds, min(folds, max(2, min(segments, n)))


def grouped_splits(groups: np.ndarray, n_splits: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """GroupKFold splits; every test group is absent from its training part."""
    X = np.zeros((len(groups), 1))
    splits = list(GroupKFold(n_splits=n_splits).split(X, groups=groups))
    for tr, te in splits:
        if np.intersect1d(groups[tr], groups[te]).size:
            raise AssertionError("a group in both train and test")  # GroupKFold guarantees it
    return splits


def _errors(resid: np.ndarray) -> dict[str, list[float]]:
    return {"rmse": [float(v) for v in np.sqrt(np.mean(resid**2, axis=0))],
            "max": [float(v) for v in np.max(np.abs(resid), axis=0)]}


@dataclass
class SensorFit:
    """A fitted tool-weight calibration of one sensor."""

    sensor: str
    physics: GravityWrenchRegressor
    coef: np.ndarray                      # ((n+1)², 6), common degree
    degree: int
    axis_degrees: list[int]
    lo: np.ndarray
    hi: np.ndarray
    report: dict[str, Any]
    roll: np.ndarray                      # held-out diagnostics for the figure
    tilt: np.ndarray
    resid_physics: np.ndarray
    resid_bernstein: np.ndarray
    trial: np.ndarray = field(default_factory=lambda: np.zeros(0))


MIN_STILL = 100  # dwell samples a trial needs before the fit keeps only those


def select_quasi_static(series: Sequence[PoseWrench]) -> tuple[list[PoseWrench], dict[str, Any]]:
    """Each trial's samples where the robot dwelt (`PoseWrench.still`), when there are at least
    MIN_STILL of them; otherwise all of that trial's samples (said in the report)."""
    out: list[PoseWrench] = []
    per_trial: dict[str, dict[str, Any]] = {}
    for s in series:
        n_still = int(s.still.sum()) if s.still is not None else 0
        if s.still is not None and n_still >= MIN_STILL:
            out.append(s.take(np.flatnonzero(s.still)))
            per_trial[s.trial] = {"kept": n_still, "of": len(s), "used": "dwell samples"}
        else:
            out.append(s)
            why = "robot motion unknown" if s.still is None else f"only {n_still} dwell samples"
            per_trial[s.trial] = {"kept": len(s), "of": len(s), "used": f"all samples ({why})"}
    fell_back = sorted(t for t, v in per_trial.items() if v["used"].startswith("all"))
    return out, {"kept": sum(v["kept"] for v in per_trial.values()), "of": sum(v["of"] for v in per_trial.values()),
                 "speed_rad_s": DWELL_SPEED_RAD_S, "settle_s": SETTLE_S, "per_trial": per_trial,
                 "all_samples_trials": fell_back}


def quasi_static_summary(qs: dict[str, Any]) -> str:
    """What the fit used, in words: the dwell samples, or where a trial dwelt too briefly, all of its
    samples (the moving ones carry inertia and pose-pairing error: the fix is slower sweeps)."""
    if qs.get("disabled"):
        return "all samples, the robot's motion included (--all-samples)"
    fell = qs.get("all_samples_trials") or []
    if not fell:
        return f"{qs['kept']} of {qs['of']} taken while the robot dwelt"
    why = "; ".join(f"{t}: {qs['per_trial'][t]['used']}" for t in fell)
    return (f"{qs['kept']} samples; {len(fell)} of {len(qs['per_trial'])} trial(s) dwelt too briefly and gave "
            f"all their samples, moving ones included ({why}): record sweeps with longer dwells "
            f"(a trial needs {MIN_STILL} samples taken {SETTLE_S:.2f} s or more after the robot stopped)")


def fit_sensor(series: Sequence[PoseWrench], *, degrees: Sequence[int] = DEGREES, max_samples: int = 6000,
               progress: Progress = quiet, convention: str = DEFAULT_CONVENTION,
               quasi_static: bool = True) -> SensorFit:
    """Fit both models for one sensor from its samples over one or more trials; the physics model
    under the robot's roll/tilt `convention` (the Bernstein model needs none). With `quasi_static`,
    only the samples where the robot dwelt (speed below DWELL_SPEED_RAD_S for SETTLE_S) are used."""
    if not series:
        raise CalibrationInputError("no samples")
    sensor = series[0].sensor
    if quasi_static:
        series, qs = select_quasi_static(series)
    else:
        n = sum(len(s) for s in series)
        qs = {"kept": n, "of": n, "per_trial": {}, "disabled": True}
    progress(f"  {sensor}: {quasi_static_summary(qs)}")
    per_trial = max(200, max_samples // len(series))
    parts = [s.decimate(per_trial) for s in series]
    X = np.concatenate([p.X for p in parts])
    Y = np.concatenate([p.wrench for p in parts])
    trials = np.concatenate([np.full(len(p), p.trial, dtype=object) for p in parts])
    groups, n_splits = make_groups([p.trial for p in parts], [len(p) for p in parts])
    splits = grouped_splits(groups, n_splits)
    lo, hi = X.min(axis=0), X.max(axis=0)
    if np.any(hi - lo < 1e-3):
        raise CalibrationInputError(f"{sensor}: roll/tilt range too small to calibrate ({lo} .. {hi})")
    bounds = np.vstack([lo, hi])

    oof_phys = np.zeros_like(Y)
    for tr, te in splits:
        oof_phys[te] = GravityWrenchRegressor(convention=convention).fit(X[tr], Y[tr]).predict(X[te])
    phys = GravityWrenchRegressor(convention=convention).fit(X, Y)

    cv_rmse = np.full((len(degrees), 6), np.inf)
    oof_by_degree: dict[int, np.ndarray] = {}
    for i, d in enumerate(degrees):
        # enough samples per coefficient in every training fold, or the degree is skipped
        if min(len(tr) for tr, _ in splits) < 3 * (d + 1) ** 2:
            continue
        oof = np.zeros_like(Y)
        for tr, te in splits:
            oof[te] = BernsteinRegressor(degree=d, bounds=bounds).fit(X[tr], Y[tr]).predict(X[te])
        oof_by_degree[d] = oof
        cv_rmse[i] = np.sqrt(np.mean((oof - Y) ** 2, axis=0))
        progress(f"  {sensor}: degree {d}: held-out RMSE " + " ".join(f"{a}={v:.2e}" for a, v in zip(AXES, cv_rmse[i], strict=True)))
    if not np.isfinite(cv_rmse).any():
        raise CalibrationInputError(f"{sensor}: too few samples for any Bernstein degree")
    axis_degrees: list[int] = []
    for a in range(6):
        best = float(np.min(cv_rmse[:, a]))
        ok = [degrees[i] for i in range(len(degrees)) if cv_rmse[i, a] <= best * 1.02]
        axis_degrees.append(min(ok))
    n = max(axis_degrees)
    coef = np.zeros(((n + 1) ** 2, 6))
    oof_bern = np.zeros_like(Y)
    for a, d in enumerate(axis_degrees):
        m = BernsteinRegressor(degree=d, bounds=bounds).fit(X, Y[:, a])
        c = elevate(m.coef_.reshape(d + 1, d + 1), d, n)
        coef[:, a] = c.reshape(-1)
        oof_bern[:, a] = oof_by_degree[d][:, a]

    rp, rb = Y - oof_phys, Y - oof_bern
    deg = math.degrees
    cond = phys.condition_
    notes = []
    if cond["force_design"] > 100 or cond["gravity_spread_deg"] < 20:
        notes.append(f"gravity direction spans only {cond['gravity_spread_deg']:.1f} deg "
                     f"(force design condition {cond['force_design']:.0f}): mass and bias barely separate")
    report: dict[str, Any] = {
        "samples": int(len(Y)), "trials": sorted({str(t) for t in trials}), "folds": int(n_splits),
        "cv_groups": "trial" if len(set(trials)) >= 2 else "time segments of the single trial",
        "range": {"roll": [float(lo[0]), float(hi[0])], "tilt": [float(lo[1]), float(hi[1])],
                  "roll_deg": [deg(lo[0]), deg(hi[0])], "tilt_deg": [deg(lo[1]), deg(hi[1])]},
        "physics": {
            "mass_kg": phys.mass_, "com_m": [float(v) for v in phys.c_], "bias": [float(v) for v in phys.bias_],
            "A": phys.A_.tolist(), "R_mount": phys.R_mount_.tolist(), "conditioning": cond,
            "heldout": _errors(rp), "notes": notes,
        },
        "bernstein": {
            "degree": int(n), "axis_degrees": axis_degrees, "degrees_tried": [int(d) for d in degrees],
            "cv_rmse": [[float(v) if np.isfinite(v) else None for v in row] for row in cv_rmse],
            "heldout": _errors(rb),
        },
        "ratio_physics_over_bernstein": [float(p / max(b, 1e-15)) for p, b in
                                         zip(_errors(rp)["rmse"], _errors(rb)["rmse"], strict=True)],
        "axes": list(AXES), "units": ["N"] * 3 + ["N·m"] * 3,
        "convention": convention,
        "quasi_static": qs,
    }
    report["plausibility"] = physics_plausibility(X, Y, parts, rp, rb, phys, convention)
    report["physics"]["notes"] += report["plausibility"]["diagnosis"]
    return SensorFit(sensor, phys, coef, n, axis_degrees, lo, hi, report, X[:, 0], X[:, 1], rp, rb, trials)


IMPLAUSIBLE_RATIO = 30.0  # physics held-out force RMSE over what noise and the Bernstein fit allow
CONVENTION_MARGIN = 1.5   # the other roll/tilt convention fits this much better: the session's is wrong


def noise_floor(parts: Sequence[PoseWrench]) -> np.ndarray:
    """Per axis, the sensor's sample noise (N, N·m): the robust spread of sample-to-sample changes
    over √2 (a sweep moves slowly next to the sample rate, so the changes are mostly noise)."""
    diffs = [np.diff(p.wrench, axis=0) for p in parts if len(p) > 2]
    if not diffs:
        return np.full(6, np.nan)
    d = np.concatenate(diffs)
    mad = np.median(np.abs(d - np.median(d, axis=0)), axis=0)
    return 1.4826 * mad / math.sqrt(2.0)


def physics_plausibility(X: np.ndarray, Y: np.ndarray, parts: Sequence[PoseWrench], rp: np.ndarray,
                         rb: np.ndarray, phys: GravityWrenchRegressor, convention: str) -> dict[str, Any]:
    """Is the physics fit what this sensor allows, under the convention it assumed?

    Two checks, on the force axes: the same rigid-body fit under the other roll/tilt convention
    (if it fits CONVENTION_MARGIN times better, the session's convention is wrong), and the held-out
    RMSE against the larger of the noise floor and the Bernstein fit (over IMPLAUSIBLE_RATIO times
    that, and not the convention: the frame, the mass or motion during the sweep)."""
    floor = noise_floor(parts)
    rmse_p = np.sqrt(np.mean(rp**2, axis=0))
    rmse_b = np.sqrt(np.mean(rb**2, axis=0))
    allowed = np.maximum(np.nan_to_num(floor, nan=0.0), rmse_b)
    ratio = rmse_p / np.maximum(allowed, 1e-12)
    worst = float(np.max(ratio[:3]))
    alt = next(c for c in CONVENTIONS if c != convention)
    other = GravityWrenchRegressor(convention=alt).fit(X, Y)
    own_f = float(np.sqrt(np.mean((Y - phys.predict(X))[:, :3] ** 2)))
    alt_f = float(np.sqrt(np.mean((Y - other.predict(X))[:, :3] ** 2)))
    out: dict[str, Any] = {
        "noise_floor": [float(v) for v in floor], "ratio_to_allowed": [float(v) for v in ratio],
        "worst_force_ratio": worst, "limit": IMPLAUSIBLE_RATIO,
        "conventions": {convention: {"force_rmse": own_f, "mass_kg": phys.mass_},
                        alt: {"force_rmse": alt_f, "mass_kg": other.mass_}},
        "plausible": True, "likely": "", "diagnosis": [],
    }
    if alt_f * CONVENTION_MARGIN < own_f:
        out["plausible"], out["likely"] = False, "convention"
        out["diagnosis"].append(
            f"IMPLAUSIBLE: the physics fit assumes roll/tilt convention {convention}, but {alt} fits "
            f"{own_f / max(alt_f, 1e-12):.1f}x better ({own_f * 1e3:.0f} vs {alt_f * 1e3:.0f} mN RMS on the forces; "
            f"mass {phys.mass_ * 1e3:.0f} vs {other.mass_ * 1e3:.0f} g): set rig.roll_tilt_convention: {alt} in the "
            f"session (or --roll-tilt-convention {alt}) and fit again")
    elif worst > IMPLAUSIBLE_RATIO:
        out["plausible"], out["likely"] = False, "frame or mass"
        out["diagnosis"].append(
            f"IMPLAUSIBLE: the physics fit is {worst:.0f}x worse than this sensor's noise and the Bernstein fit allow "
            f"({1e3 * float(np.max(rmse_p[:3])):.0f} mN RMS), and the other roll/tilt convention does not explain it: "
            f"check the sensor's frame (axes, units), the mass ({phys.mass_ * 1e3:.0f} g identified) and whether the "
            "robot moved during the sweep")
    return out


def drill_to_wrist_rotation(drill: GravityWrenchRegressor, wrist: GravityWrenchRegressor) -> tuple[np.ndarray, float]:
    """Rotation of drill-sensor axes in wrist-sensor axes from the two physics fits.

    A_d = m_d R_dᵀ and A_w ≈ M R_wᵀ (both gravity-linear in the end-effector frame), so
    R_wd = R_wᵀ R_d is the rotation nearest to A_w A_dᵀ. Returns it and the angle (deg) by which
    A_w A_dᵀ / |..| departs from a rotation (a quality figure).
    """
    M = wrist.A_ @ drill.A_.T
    U, S, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    spread = float(np.degrees(np.arctan2(S.max() - S.min(), S.mean()))) if S.mean() > 0 else 90.0
    return R, spread


# --- how late the robot's pose arrives --------------------------------------------------------------

LATENCY_GRID_S = np.arange(-0.030, 0.1005, 0.0005)  # searched; a lag beyond 100 ms is a broken link, not latency
LATENCY_MIN_MOVING = 200  # moving samples needed before a latency is claimed
LATENCY_SPEED_RAD_S = 0.05  # samples turning faster than this carry the lag's signature


InertialFn = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
INERTIA_MIN_SAMPLES = 50     # moving samples with a linear acceleration above INERTIA_MIN_ACC ...
INERTIA_MIN_ACC = 0.5        # m/s²: ... for the inertial mass to be told from the sweeps
INERTIA_SCALE_RANGE = (0.3, 2.0)  # inertial / static mass outside this: something else is wrong


INERTIA_COM_MIN_SPREAD = 0.1  # smallest over largest singular value of the torque design: below, one direction


def rigid_com(parts: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]],
              lag: float, predict: Callable[[np.ndarray, np.ndarray], np.ndarray], inertial: InertialFn,
              scale: float) -> dict[str, Any]:
    """The rigid tool's own centre of mass, apart from what hangs from it: on the moving samples
    (at the pose latency `lag`) the residual of the static model is the d'Alembert load of what the
    robot accelerates, [F; c × F] with F = scale × the static body's inertial force, so the torque
    residual is linear in c (c × F = -[F]ₓ c) and least squares gives it. The static fit's centre
    of mass is that of everything the sensor carries, the cable's pull (at the cable exit) included.
    Needs accelerations in at least two directions (the shuttles along x, y and z); returns
    {inertia_com_m (3 floats) or None, inertia_com_reason}."""
    rows, rhs = [], []
    for t, roll, tilt, tq, w, acc in parts:
        if acc is None:
            continue
        r_q, t_q = np.interp(tq + lag, t, roll), np.interp(tq + lag, t, tilt)
        a_q = np.column_stack([np.interp(tq + lag, t, acc[:, j]) for j in range(3)])
        keep = np.linalg.norm(a_q, axis=1) > INERTIA_MIN_ACC
        if not keep.any():
            continue
        F = scale * inertial(r_q[keep], t_q[keep], a_q[keep])[:, :3]
        res = (w[keep] - predict(r_q[keep], t_q[keep]))[:, 3:]
        z = np.zeros(len(F))
        skew = np.stack([np.stack([z, -F[:, 2], F[:, 1]], -1), np.stack([F[:, 2], z, -F[:, 0]], -1),
                         np.stack([-F[:, 1], F[:, 0], z], -1)], -2)
        rows.append((-skew).reshape(-1, 3))
        rhs.append(res.reshape(-1))
    if not rows:
        return {"inertia_com_m": None, "inertia_com_reason": "no accelerated samples"}
    M, r = np.vstack(rows), np.concatenate(rhs)
    sv = np.linalg.svd(M, compute_uv=False)
    if sv[-1] < INERTIA_COM_MIN_SPREAD * sv[0]:
        return {"inertia_com_m": None, "inertia_com_reason": "the tool was accelerated along too few directions to "
                "tell its centre of mass (shuttle it along x, y and z): the static fit's is kept"}
    c = np.linalg.lstsq(M, r, rcond=None)[0]
    if float(np.linalg.norm(c)) > 0.5:
        return {"inertia_com_m": None, "inertia_com_reason": f"fitted centre of mass {np.round(c, 3).tolist()} m is "
                "implausibly far from the sensor: the static fit's is kept"}
    return {"inertia_com_m": [round(float(x), 5) for x in c],
            "inertia_com_reason": f"from the torques of {len(r) // 3} accelerated samples"}


def estimate_pose_latency(series: Sequence[PoseWrench], predict: Callable[[np.ndarray, np.ndarray], np.ndarray],
                          tip_offset_m: float, inertial: InertialFn | None = None) -> dict[str, Any]:
    """How late the robot's pose reaches the PC, from the tool-weight sweeps: while the robot turns,
    the drill sensor feels gravity at the true pose and the recorded pose lags it. The latency is the
    shift L that makes the fitted model (`predict(roll, tilt)` -> (N, 6), fitted on dwell samples)
    best explain the moving samples when each drill sample takes the pose stamped L later.

    With `inertial(roll, tilt, acc)` -> (N, 6) (the d'Alembert load of the static fit's rigid body,
    -[A; [c]x A]·Rᵀa) and samples carrying `acc`, each shift also fits the scale s of that load:
    the inertial mass over the static one. The static fit weighs everything the drill carries,
    the cable's pull included, but only the tool itself is accelerated with the robot; a sweep
    that shuttles the tool while it turns (the simulator's does) tells them apart.

    Returns {latency_s, moving_samples, rmse_at_zero_mN, rmse_at_latency_mN, used, reason,
    inertia_scale, inertia_samples, inertia_used, inertia_reason}; latency_s is 0 when it cannot be
    told (too few moving samples, or the best shift at the search's edge), inertia_scale 1 when the
    sweeps did not accelerate the tool enough or the scale is implausible."""
    scale = np.array([1.0, 1.0, 1.0, 1.0 / tip_offset_m, 1.0 / tip_offset_m, 1.0 / tip_offset_m])  # N·m -> N at the tip
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]] = []
    n_acc = 0
    for s in series:
        if len(s) < 10:
            continue
        t = (s.stamp - s.stamp[0]) * 1e-9
        rate = np.maximum(np.abs(np.gradient(s.roll, t)), np.abs(np.gradient(s.tilt, t)))
        edge = (t > t[0] + LATENCY_GRID_S[-1]) & (t < t[-1] - LATENCY_GRID_S[-1])  # np.interp clamps at the ends
        sel = np.flatnonzero((rate > LATENCY_SPEED_RAD_S) & edge)
        if sel.size:
            acc = s.acc if inertial is not None else None
            if acc is not None:
                n_acc += int((np.linalg.norm(acc[sel], axis=1) > INERTIA_MIN_ACC).sum())
            parts.append((t, s.roll, s.tilt, t[sel], s.wrench[sel], acc))
    n = sum(p[3].size for p in parts)
    out: dict[str, Any] = {"latency_s": 0.0, "moving_samples": int(n), "used": False, "inertia_scale": 1.0,
                           "inertia_samples": n_acc, "inertia_used": False}
    with_inertia = inertial is not None and n_acc >= INERTIA_MIN_SAMPLES
    if not with_inertia:
        out["inertia_reason"] = ("not asked" if inertial is None else
                                 f"only {n_acc} moving samples with a linear acceleration above {INERTIA_MIN_ACC} m/s² "
                                 f"(need {INERTIA_MIN_SAMPLES}): the sweeps did not shuttle the tool")
    if n < LATENCY_MIN_MOVING:
        return out | {"reason": f"only {n} samples while the robot turned (need {LATENCY_MIN_MOVING})"}
    cost = np.zeros(LATENCY_GRID_S.size)
    gain = np.ones(LATENCY_GRID_S.size)
    for k, lag in enumerate(LATENCY_GRID_S):
        rr, pp, rp = 0.0, 0.0, 0.0
        for t, roll, tilt, tq, w, acc in parts:
            r_q, t_q = np.interp(tq + lag, t, roll), np.interp(tq + lag, t, tilt)
            r = (w - predict(r_q, t_q)) * scale
            rr += float((r * r).sum())
            if with_inertia and acc is not None and inertial is not None:
                a_q = np.column_stack([np.interp(tq + lag, t, acc[:, j]) for j in range(3)])
                phi = inertial(r_q, t_q, a_q) * scale
                pp += float((phi * phi).sum())
                rp += float((r * phi).sum())
        gain[k] = rp / pp if pp > 0 else 0.0
        cost[k] = rr - (rp * rp / pp if pp > 0 else 0.0)  # the residual after the best scale at this shift
    best = int(np.argmin(cost))
    rmse = np.sqrt(np.maximum(cost, 0.0) / n) * 1e3
    zero = int(np.argmin(np.abs(LATENCY_GRID_S)))
    out |= {"rmse_at_zero_mN": round(float(rmse[zero]), 2), "rmse_at_latency_mN": round(float(rmse[best]), 2)}
    if with_inertia:
        s_best = float(gain[best])
        lo, hi = INERTIA_SCALE_RANGE
        if lo <= s_best <= hi:
            out |= {"inertia_scale": round(s_best, 4), "inertia_used": True,
                    "inertia_reason": f"from {n_acc} moving samples with a linear acceleration"}
            assert inertial is not None  # with_inertia
            out |= rigid_com(parts, float(LATENCY_GRID_S[best]), predict, inertial, s_best)
        else:
            out["inertia_reason"] = (f"fitted inertial/static mass {s_best:.2f} is outside {lo}..{hi}: the static "
                                     f"mass is kept (check the sweep, the pose latency and the sensor frame)")
    if best in (0, LATENCY_GRID_S.size - 1):
        return out | {"reason": f"best shift {LATENCY_GRID_S[best] * 1e3:+.1f} ms is at the search's edge"}
    # a parabola through the minimum and its neighbours: sub-grid resolution
    c0, c1, c2 = cost[best - 1], cost[best], cost[best + 1]
    den = c0 - 2 * c1 + c2
    step = float(LATENCY_GRID_S[1] - LATENCY_GRID_S[0])
    lag = float(LATENCY_GRID_S[best]) + (0.5 * step * (c0 - c2) / den if den > 0 else 0.0)
    return out | {"latency_s": round(lag, 5), "used": True,
                  "reason": f"from {n} samples taken while the robot turned"}
