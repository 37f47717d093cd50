"""One trial file in, one `TrialResult` out: the streams on one timeline, contact events, metrics.

Steps for a trial with a drill (egg-point, egg-path, phantom):

1. Tip force: the recorded `/tip/measured_cf` stream, or, with an artifact, recomputed from the raw
   drill, wrist and robot streams through the compensator's own per-sample function
   (`fsd_common.compensation.pipeline.compensate`), so an old trial can be re-scored with a new
   calibration. Recomputation uses the whole robot track around each sample (not only the past, as
   live) and no re-zero offset.
2. Clock offsets: the trial's `/recorder/clock` samples give each service's clock offset to the
   recorder (minimum-RTT exchange); the tip stamps (the drill sample's stamp, drill bridge clock)
   and the phantom stamps (phantom bridge clock) are moved onto the recorder's clock.
3. Contact events and zeroing in the phantom stream (`segment.py`).
4. Residual lag by cross-correlation of the tip magnitude with the zeroed phantom magnitude
   (`timeline.estimate_lag`); the tip is shifted by it before comparing (reported as `lag_s`).
5. Over the tip samples inside contact events: RMSE and max error of the magnitudes, or of the
   components when the artifact carries a phantom->drill registration; mean force, top-100 mean and
   the distribution of the zeroed phantom force (the same sensor as in freehand trials, which is
   what the robot-vs-freehand comparison needs).

Freehand trials (bare drill, phantom sensor only) give steps 2, 3 and 5's phantom statistics.
Simulated trials also carry `/sim/truth`; the tip force is then also scored against the
simulator's true tip force (`rmse_truth`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fsd_common.keys import Topics
from fsd_common.timebase import Dejitter, drill_record_times
from fsd_common.trialfile import Trial, read_trial
from services.analysis.metrics import distribution, max_error, mean_force, rmse, top_n_mean
from services.analysis.registration import apply_registration
from services.analysis.report import ToolWeightResidual
from services.analysis.results import FREEHAND_LABEL, TrialResult, TrialSeries
from services.analysis.segment import Segmentation, SegmentParams, segment_contacts
from services.analysis.timeline import estimate_lag, in_intervals, interp_rows, median_period

# the topics analysis reads, as fsd_common.keys spells them
DRILL = Topics.measured_cf("drill")
WRIST = Topics.measured_cf("wrist")
PHANTOM = Topics.measured_cf("phantom")
ROBOT = Topics.MEASURED_JS
TIP = Topics.TIP
TRUTH = Topics.SIM_TRUTH
CLOCK = Topics.RECORDER_CLOCK


class AnalysisError(Exception):
    """A trial that cannot be analysed (says why)."""


@dataclass(frozen=True)
class AnalysisOptions:
    segment: SegmentParams = field(default_factory=SegmentParams)
    max_lag_s: float = 0.25
    # a lag fitted on the trial it scores flatters the score: reported, applied only when asked
    correct_lag: bool = False
    top_n: int = 100


@dataclass
class TipStream:
    stamp: np.ndarray       # int64 ns, drill clock
    force: np.ndarray       # (n, 3) N
    wrench: np.ndarray      # (n, 6) compensated drill wrench
    seq: np.ndarray         # drill seq
    source: str             # recorded | recomputed
    calibration: str


def registration_of(artifact: Any) -> tuple[np.ndarray | None, int]:
    """(M, sign) of an artifact's registration: truth_in_drill = sign * R @ phantom (see registration.py)."""
    if artifact is None or getattr(artifact, "registration", None) is None:
        return None, 1
    sign = int((getattr(artifact, "reports", {}) or {}).get("registration", {}).get("sign", 1))
    return sign * np.asarray(artifact.registration, float), sign


def pose_aware_mount(artifact: Any) -> np.ndarray | None:
    """R_mount when the artifact's registration was fitted pose-aware (registration.py), else None."""
    rep = (getattr(artifact, "reports", {}) or {}).get("registration", {}) if artifact is not None else {}
    if not rep.get("pose_aware"):
        return None
    from services.analysis.registration import mount_from_artifact

    return mount_from_artifact(artifact)


def robot_pose_at(trial: Trial, acq_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Roll and tilt (rad) at acquisition times (recorder clock, ns), interpolated from the robot
    track's own acquisition times."""
    if not trial.counts.get(ROBOT):
        return None
    r = trial.arrays(ROBOT)
    names = list(r["name"][0])
    if "roll" not in names or "tilt" not in names:
        return None
    order = np.argsort(r["acq_time"], kind="stable")
    rs = r["acq_time"][order].astype(float)
    pos = np.asarray([list(p) for p in r["position"][order]], float)
    t = np.asarray(acq_ns).astype(float)
    return np.interp(t, rs, pos[:, names.index("roll")]), np.interp(t, rs, pos[:, names.index("tilt")])


def trial_label(trial: Trial) -> str:
    return trial.label or trial.path.name.split(".")[0].rsplit("-", 1)[0]


def trial_name(trial: Trial) -> str:
    return trial.trial_id or trial.path.name.split(".")[0]


# --- streams ------------------------------------------------------------------------------------


def _wrenches(a: dict[str, np.ndarray]) -> np.ndarray:
    return np.column_stack([a["force"], a["torque"]]) if a["force"].size else np.zeros((0, 6))


def recorded_tip(trial: Trial, notes: list[str] | None = None) -> TipStream | None:
    """The recorded tip stream. When a calibration was pushed during the trial (or in its pre-trigger
    buffer) the samples of the artifact in force at the end are kept and the others dropped (noted)."""
    if TIP not in trial.topics or not trial.counts.get(TIP):
        return None
    a = trial.arrays(TIP)
    order = np.argsort(a["stamp"], kind="stable")
    cal = np.asarray([str(c) for c in a["calibration"][order]], dtype=object)
    keep = np.ones(order.size, dtype=bool)
    final = str(cal[-1]) if cal.size else ""
    if cal.size and np.any(cal != final):
        keep = cal == final
        if notes is not None:
            others = sorted({str(c) or "none" for c in cal[~keep]})
            notes.append(f"{int((~keep).sum())} tip samples from an earlier calibration ({', '.join(others)}) "
                         f"left out; scored with {final or 'none'}")
    o = order[keep]
    return TipStream(a["stamp"][o], a["force"][o], a["wrench"][o], a["seq"][o], "recorded", final)


def _compensator_section(trial: Trial) -> dict[str, Any]:
    """The recording session's `compensator:` settings (the trial's session.yaml attachment), so a
    recomputed tip force is produced as the live one was (inertia on or off, pose latency)."""
    import yaml

    raw = trial.attachments.get("session.yaml")
    if not raw:
        return {}
    try:
        doc = yaml.safe_load(raw)
    except yaml.YAMLError:
        return {}
    sec = doc.get("compensator") if isinstance(doc, dict) else None
    return dict(sec) if isinstance(sec, dict) else {}


def recompute_tip(trial: Trial, artifact: Any) -> TipStream:
    """The tip stream recomputed from the raw drill, wrist and robot streams with `artifact`."""
    from fsd_common.compensation.pipeline import Limits, compensate
    from fsd_common.compensation.tracks import PoseTrack, WristTrack, pose_latency_ns
    from fsd_common.config import validate
    from fsd_common.errors import ConfigError
    from services.compensator.config import SECTION

    for topic in (DRILL, ROBOT):
        if not trial.counts.get(topic):
            raise AnalysisError(f"{trial.path.name}: no {topic} messages to recompute the tip force from")
    try:
        s = validate(SECTION, _compensator_section(trial), f"{trial.path.name}: session.yaml", "compensator")
    except ConfigError:  # a session written by another fsd version: its settings are not ours to guess
        s = validate(SECTION, {}, "<defaults>", "compensator")
    d = trial.arrays(DRILL)
    r = trial.arrays(ROBOT)
    # every stream on its acquisition time (fsd_common.timebase): poses and wrist samples pair with
    # the drill sample they were taken with, not with what the host's receive path made of them
    poses = PoseTrack(int(s["stale_after_s"] * 1e9), s["moving_rad_s"], s["moving_m_s"],
                      keep=int(r["stamp"].size) + 1, latency_ns=pose_latency_ns(s.get("pose_latency_s"), artifact),
                      acceleration=s["inertia"])
    order = np.argsort(r["acq_time"], kind="stable")
    for i in order:
        poses.add(int(r["acq_time"][i]), list(r["name"][i]), list(r["position"][i]), list(r["velocity"][i]))
    wrists = WristTrack(int(s["wrist_skew_s"] * 1e9), keep=int(trial.counts.get(WRIST, 0)) + 1)
    if trial.counts.get(WRIST):
        w = trial.arrays(WRIST)
        ww = _wrenches(w)
        for i in np.argsort(w["acq_time"], kind="stable"):
            wrists.add(int(w["acq_time"][i]), tuple(float(x) for x in ww[i]))
    limits = Limits(s["overload_force_n"], s["overload_torque_nm"], s["overload_fraction"])
    dw = _wrenches(d)
    order = np.argsort(d["acq_time"], kind="stable")
    n = order.size
    force = np.zeros((n, 3))
    wrench = np.zeros((n, 6))
    for j, i in enumerate(order):
        stamp = int(d["acq_time"][i])
        pose = poses.at(stamp)
        res = compensate(dw[i], pose.roll, pose.tilt, wrists.at(stamp), artifact, stale=pose.stale,
                         moving=pose.moving, limits=limits, acc=pose.acc if s["inertia"] else None)
        force[j] = res.force
        wrench[j] = res.wrench
    return TipStream(d["stamp"][order], force, wrench, d["seq"][order], "recomputed", getattr(artifact, "id", ""))


def _truth_at_tip(trial: Trial, tip: TipStream, field: str = "tip_force") -> np.ndarray | None:
    """A /sim/truth field for each tip sample (default the true tip force, drill frame; `contact`
    gives 1.0 / 0.0), joined by drill seq -> rdt_seq; NaN rows where no truth sample matches."""
    if TRUTH not in trial.topics or not trial.counts.get(TRUTH) or not trial.counts.get(DRILL):
        return None
    d = trial.arrays(DRILL)
    tr = trial.arrays(TRUTH)
    rdt_of_seq = dict(zip(d["seq"].tolist(), d["rdt_seq"].tolist(), strict=True))
    truth_of_rdt = {int(k): i for i, k in enumerate(tr["rdt_seq"].tolist())}
    values = np.asarray(tr[field], dtype=np.float64).reshape(tr["rdt_seq"].shape[0], -1)  # one row per message
    out = np.full((tip.seq.size, values.shape[1]), np.nan)
    for j, s in enumerate(tip.seq.tolist()):
        i = truth_of_rdt.get(rdt_of_seq.get(int(s), -1))
        if i is not None:
            out[j] = values[i]
    return out if np.isfinite(out).any() else None


# --- one trial ------------------------------------------------------------------------------------


def analyze_trial(path: Path | str, *, artifact: Any = None, options: AnalysisOptions | None = None,
                  trial: Trial | None = None, registration: Any = None) -> TrialResult:
    """Analyse one contact trial (egg-point, egg-path, phantom, freehand, or any label with a phantom).

    `artifact`: recompute the tip force with it (and use its registration, if any).
    `registration`: an artifact whose registration to use without recomputing. Otherwise the
    registration of the artifact attached to the trial (the one that produced its tip stream) is used.
    """
    opt = options or AnalysisOptions()
    trial = trial or read_trial(path)
    name, label = trial_name(trial), trial_label(trial)
    notes: list[str] = []
    if not trial.complete:
        notes.append(f"incomplete file (read up to its last complete chunk: {trial.error})")
    if not trial.counts.get(PHANTOM):
        raise AnalysisError(f"{trial.path.name}: no {PHANTOM} messages (the ground truth)")
    pa = trial.arrays(PHANTOM)
    acq_p = trial.acquisition_time(PHANTOM)
    order = np.argsort(acq_p.ns, kind="stable")
    p_stamp = acq_p.ns[order]
    dj_p = acq_p.dejitter or Dejitter(False, math.nan, math.nan, math.nan, "no ft_seq")
    phantom = _wrenches(pa)[order]
    t0 = int(trial.metadata.get("trial", {}).get("start_ns", 0) or 0) or int(p_stamp[0])
    t_p = (p_stamp - t0) * 1e-9
    seg = segment_contacts(t_p, phantom, opt.segment)
    rate = 1.0 / median_period(t_p) if t_p.size > 1 else 100.0
    contact_mag = np.linalg.norm(seg.zeroed[seg.contact, :3], axis=1)
    top, k = top_n_mean(contact_mag, opt.top_n, rate)
    res = TrialResult(
        trial=name, label=label, path=str(trial.path), rmse=None, max_error=None,
        mean_force=mean_force(contact_mag) if contact_mag.size else None,
        top100_mean=top if k else None, top100_samples=k, top100_rate_hz=round(rate, 1),
        lag_s=None, events=len(seg.events), comparison="none", source="none", calibration="",
        contact_samples=int(contact_mag.size), event_list=[e.to_dict() for e in seg.events],
        distribution=distribution(contact_mag), notes=notes,
        clock_offsets={k2: v.offset_ns for k2, v in trial.offsets.items()},
    )
    _timing(res, "phantom", dj_p)
    truth_mag_p = np.linalg.norm(seg.zeroed[:, :3], axis=1)
    if label == FREEHAND_LABEL:  # a bare hand-held drill: the drill sensor is not on it
        res.series = TrialSeries(t_p, truth_mag_p, None, seg.intervals, contact_mag)
        return res
    tip = recompute_tip(trial, artifact) if artifact is not None else recorded_tip(trial, notes)
    if tip is None:
        if trial.counts.get(DRILL):
            notes.append("no tip stream recorded and no --calibration to recompute it: phantom statistics only")
        res.series = TrialSeries(t_p, truth_mag_p, None, seg.intervals, contact_mag)
        return res
    reg_source = artifact if artifact is not None else registration
    if reg_source is None:
        reg_source = attached_artifact(trial, tip.calibration, notes)
    _score(res, trial, tip, seg, t_p, t0, reg_source, opt)
    return res


def attached_artifact(trial: Trial, artifact_id: str, notes: list[str] | None = None) -> Any:
    """The calibration artifact the recorder attached to the trial with this id, or None."""
    data = trial.attachments.get(f"calibration/{artifact_id}.fsdcal") if artifact_id else None
    if data is None:
        return None
    from fsd_common.calibration.artifact import load_artifact
    from fsd_common.errors import CalibrationError

    try:
        return load_artifact(data)
    except CalibrationError as exc:
        if notes is not None:
            notes.append(f"attached artifact {artifact_id} unreadable: {exc}")
        return None


def _score(res: TrialResult, trial: Trial, tip: TipStream, seg: Segmentation, t_p: np.ndarray, t0: int,
           artifact: Any, opt: AnalysisOptions) -> None:
    res.source, res.calibration = tip.source, tip.calibration
    if not tip.calibration:
        res.notes.append("tip stream computed without a calibration (no-calibration)")
    stamp = _tip_times(trial, tip, res)
    t_tip = (stamp - t0) * 1e-9
    tip_mag = np.linalg.norm(tip.force, axis=1)
    truth_mag_p = np.linalg.norm(seg.zeroed[:, :3], axis=1)
    lag = estimate_lag(t_p, truth_mag_p, t_tip, tip_mag, max_lag_s=opt.max_lag_s)
    res.lag_s, res.lag_correlation = lag.lag_s, lag.correlation
    shift = lag.lag_s if (opt.correct_lag and math.isfinite(lag.correlation)) else 0.0
    t_al = t_tip - shift
    inside = (t_al >= t_p[0]) & (t_al <= t_p[-1])
    mask = in_intervals(t_al, seg.intervals) & inside
    truth_xyz = interp_rows(t_al, t_p, seg.zeroed[:, :3])
    m, sign = registration_of(artifact)
    pose = robot_pose_at(trial, stamp)
    if m is not None:
        res.comparison = "components"
        r_mount = pose_aware_mount(artifact)
        if r_mount is not None and pose is not None:
            from services.analysis.registration import apply_pose_aware, convention_of

            truth_cmp = apply_pose_aware(sign * m, sign, truth_xyz, pose[0], pose[1], r_mount, convention_of(artifact))
            res.comparison = "components (pose-aware)"
        else:
            truth_cmp = apply_registration(m, truth_xyz)
        res.rmse = rmse(tip.force[mask], truth_cmp[mask]) if mask.any() else None
        res.max_error = max_error(tip.force[mask], truth_cmp[mask]) if mask.any() else None
        if mask.any():
            e = tip.force[mask] - truth_cmp[mask]
            res.rmse_axial = float(np.sqrt(np.mean(e[:, 2] ** 2)))
            res.rmse_lateral = float(np.sqrt(np.mean(np.sum(e[:, :2] ** 2, axis=1))))
    else:
        res.comparison = "magnitude"
        truth_m = np.linalg.norm(truth_xyz, axis=1)
        res.rmse = rmse(tip_mag[mask], truth_m[mask]) if mask.any() else None
        res.max_error = max_error(tip_mag[mask], truth_m[mask]) if mask.any() else None
    _reviewer_metrics(res, tip_mag, np.linalg.norm(truth_xyz, axis=1), mask, inside)
    if not mask.any():
        res.notes.append("no tip samples inside the contact events")
    truth_sim = _truth_at_tip(trial, tip)
    if truth_sim is not None:
        ok = mask & np.all(np.isfinite(truth_sim), axis=1)
        if ok.any():
            res.rmse_truth = rmse(tip.force[ok], truth_sim[ok])
    nan = np.full(int(mask.sum()), np.nan)
    res.pairs = (truth_xyz[mask], tip.force[mask], pose[0][mask] if pose else nan, pose[1][mask] if pose else nan)
    res.series = TrialSeries(t_al, np.linalg.norm(truth_xyz, axis=1), tip_mag, seg.intervals,
                             np.linalg.norm(seg.zeroed[seg.contact, :3], axis=1))


def _timing(res: TrialResult, stream: str, dj: Dejitter) -> None:
    res.timing[stream] = {"dejittered": dj.applied, "delay_p50_ms": dj.p50_ms, "delay_p95_ms": dj.p95_ms,
                          "delay_max_ms": dj.max_ms, "reason": dj.reason}
    if dj.applied and dj.p95_ms > 2.0:
        res.notes.append(f"{stream}: host receive delays up to {dj.max_ms:.0f} ms (p95 {dj.p95_ms:.1f} ms) "
                         "removed using the box's 7000 Hz sample counter")


FORCE_BANDS = (0.0, 0.1, 0.3, 1.0, 3.0, math.inf)  # N, truth magnitude bands of `error_by_force`


def _reviewer_metrics(res: TrialResult, tip_mag: np.ndarray, truth_mag: np.ndarray, contact: np.ndarray,
                      inside: np.ndarray) -> None:
    """Signed bias over contact, RMSE over the whole trial (approach included), and the contact
    RMSE per band of true force level: the numbers beside the contact RMSE a reviewer asks for."""
    if contact.any():
        res.bias = float(np.mean(tip_mag[contact] - truth_mag[contact]))
    if inside.any():
        res.rmse_whole = float(np.sqrt(np.mean((tip_mag[inside] - truth_mag[inside]) ** 2)))
    bands: list[dict[str, object]] = []
    for lo, hi in zip(FORCE_BANDS[:-1], FORCE_BANDS[1:], strict=True):
        m = contact & (truth_mag >= lo) & (truth_mag < hi)
        if m.any():
            e = tip_mag[m] - truth_mag[m]
            bands.append({"lo_n": lo, "hi_n": hi if math.isfinite(hi) else None, "samples": int(m.sum()),
                          "rmse": float(np.sqrt(np.mean(e**2))), "bias": float(np.mean(e))})
    res.error_by_force = bands


def _tip_times(trial: Trial, tip: TipStream, res: TrialResult | None = None) -> np.ndarray:
    """Acquisition times of the tip samples (recorder clock): the drill record's, joined by seq and stamp
    (`fsd_common.timebase.drill_record_times`)."""
    out, drill = drill_record_times(trial, tip.seq, tip.stamp)
    if drill is not None and drill.dejitter is not None and res is not None:
        _timing(res, "drill", drill.dejitter)
    return out


# --- calibration trials ---------------------------------------------------------------------------


def tool_weight_residual(path: Path | str, *, artifact: Any = None,
                         trial: Trial | None = None) -> ToolWeightResidual | None:
    """The compensated drill wrench of a no-contact tool-weight sweep vs orientation (should be 0);
    None when the trial's tip stream had no calibration and no artifact is given."""
    trial = trial or read_trial(path)
    tip = recompute_tip(trial, artifact) if artifact is not None else recorded_tip(trial)
    if tip is None or not tip.calibration:
        return None
    if not trial.counts.get(ROBOT):
        raise AnalysisError(f"{trial.path.name}: no {ROBOT} messages: orientation unknown")
    pose = robot_pose_at(trial, _tip_times(trial, tip))
    if pose is None:
        raise AnalysisError(f"{trial.path.name}: {ROBOT} has no roll and tilt")
    roll, tilt = pose
    return ToolWeightResidual(trial_name(trial), roll, tilt, np.linalg.norm(tip.wrench[:, :3], axis=1),
                              np.linalg.norm(tip.wrench[:, 3:], axis=1))


@dataclass
class ContactPairs:
    """Zeroed phantom force and tip force (n, 3), N, with the robot roll and tilt (rad, NaN when
    unknown) over the contact samples of trials: what a registration is fitted from."""

    phantom: np.ndarray
    tip: np.ndarray
    roll: np.ndarray
    tilt: np.ndarray
    trials: list[str]

    def __iter__(self):  # noqa: ANN204 - (phantom, tip, trials), the original tuple form
        return iter((self.phantom, self.tip, self.trials))

    @property
    def has_poses(self) -> bool:
        return bool(self.roll.size) and bool(np.all(np.isfinite(self.roll)) and np.all(np.isfinite(self.tilt)))


def contact_pairs(paths: Sequence[Path | str], *, artifact: Any = None,
                  options: AnalysisOptions | None = None) -> ContactPairs:
    """Paired samples over the contact events of trials (see ContactPairs)."""
    cols: list[list[np.ndarray]] = [[], [], [], []]
    used = []
    for path in paths:
        res = analyze_trial(path, artifact=artifact, options=options)
        if res.pairs is None or not res.pairs[0].shape[0]:
            continue
        for c, a in zip(cols, res.pairs, strict=True):
            c.append(a)
        used.append(res.trial)
    if not used:
        z3, z = np.zeros((0, 3)), np.zeros(0)
        return ContactPairs(z3, z3, z, z, used)
    phantom, tip, roll, tilt = (np.concatenate(c) for c in cols)
    return ContactPairs(phantom, tip, roll, tilt, used)
