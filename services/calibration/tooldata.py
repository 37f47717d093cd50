"""Calibration inputs as plain arrays, and how they come out of trial files.

`PoseWrench` is one sensor's samples of one trial with the robot orientation at each stamp. The
fitting code (`toolweight.py`, `handfit.py`) only sees these arrays, so it is tested without files;
`from_trial` builds them from a recorder trial (fsd_common.trialfile).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fsd_common.errors import FsdError
from fsd_common.keys import Topics


class CalibrationInputError(FsdError):
    """A trial that cannot be used for calibration (missing stream, no overlap, wrong label)."""


@dataclass
class PoseWrench:
    """One sensor's samples of one trial: stamps (N,) ns, roll/tilt (N,) rad, wrench (N, 6) [N, N·m]."""

    trial: str
    sensor: str
    stamp: np.ndarray
    roll: np.ndarray
    tilt: np.ndarray
    wrench: np.ndarray
    still: np.ndarray | None = None  # (N,) bool: the robot had dwelt (quasi_static) at the sample, None = unknown
    acc: np.ndarray | None = None    # (N, 3) end-effector linear acceleration, world axes, m/s²; None = unknown

    def __post_init__(self) -> None:
        n = len(self.stamp)
        if (self.still is not None and self.still.shape != (n,)) or (self.acc is not None and self.acc.shape != (n, 3)):
            raise CalibrationInputError(f"{self.trial}/{self.sensor}: inconsistent array shapes")
        if self.roll.shape != (n,) or self.tilt.shape != (n,) or self.wrench.shape != (n, 6):
            raise CalibrationInputError(f"{self.trial}/{self.sensor}: inconsistent array shapes")
        if n == 0:
            raise CalibrationInputError(f"{self.trial}/{self.sensor}: no samples")
        if not (np.all(np.isfinite(self.roll)) and np.all(np.isfinite(self.tilt)) and np.all(np.isfinite(self.wrench))):
            raise CalibrationInputError(f"{self.trial}/{self.sensor}: non-finite samples")

    @property
    def X(self) -> np.ndarray:
        return np.column_stack([self.roll, self.tilt])

    def __len__(self) -> int:
        return len(self.stamp)

    def take(self, idx: np.ndarray) -> PoseWrench:
        return PoseWrench(self.trial, self.sensor, self.stamp[idx], self.roll[idx], self.tilt[idx], self.wrench[idx],
                          None if self.still is None else self.still[idx], None if self.acc is None else self.acc[idx])

    def decimate(self, max_samples: int) -> PoseWrench:
        if len(self) <= max_samples:
            return self
        return self.take(np.linspace(0, len(self) - 1, max_samples).round().astype(int))


@dataclass
class TrialData:
    """What a calibration trial gives: per sensor samples, plus metadata and identity."""

    trial: str
    path: str
    label: str
    sensors: dict[str, PoseWrench]
    sensor_info: dict[str, dict[str, str]]
    rig: dict[str, Any]
    truth_leakage: np.ndarray | None = None   # simulated trials: true leakage at each drill sample


def interp_pose(js_stamp: np.ndarray, js_roll: np.ndarray, js_tilt: np.ndarray,
                stamp: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Roll/tilt interpolated at `stamp`; also a mask of stamps inside the robot track's span."""
    order = np.argsort(js_stamp, kind="stable")
    ts = js_stamp[order].astype(np.float64)
    t = stamp.astype(np.float64)
    inside = (t >= ts[0]) & (t <= ts[-1])
    return np.interp(t, ts, js_roll[order]), np.interp(t, ts, js_tilt[order]), inside


DWELL_SPEED_RAD_S = 0.01  # roll/tilt slower than this counts as still
SETTLE_S = 0.15           # ... for this long before a sample: the tool has stopped swinging
AFTER_S = 0.05            # ... and this long after it: a robot reports its pose late (REMS ~10 ms)


def quasi_static(js_stamp: np.ndarray, js_roll: np.ndarray, js_tilt: np.ndarray, stamp: np.ndarray, *,
                 speed_rad_s: float = DWELL_SPEED_RAD_S, settle_s: float = SETTLE_S,
                 after_s: float = AFTER_S) -> np.ndarray:
    """True for the samples at `stamp` (ns) where the robot has dwelt: its roll and tilt rates stayed
    below `speed_rad_s` over the `settle_s` before the sample and the `after_s` after it
    (acquisition times, one clock). Samples taken while the robot moves carry inertia, cable swing
    and pose-pairing error: a tool-weight fit on them models the motion, not the weight. The look
    ahead is for the pose latency: the first samples of a move are taken before any state says the
    robot moves (with a sweep that also shuttles the tool, each gave up to 0.5 N of inertia)."""
    order = np.argsort(js_stamp, kind="stable")
    t = js_stamp[order].astype(np.float64) * 1e-9
    if t.size < 2:
        return np.zeros(len(stamp), dtype=bool)
    dt = np.maximum(np.diff(t), 1e-6)
    rate = np.maximum(np.abs(np.diff(js_roll[order])), np.abs(np.diff(js_tilt[order]))) / dt
    moving = np.concatenate([[True], rate > speed_rad_s])  # moving[k]: the step that ends at robot sample k
    ends = np.cumsum(moving)
    ts = stamp.astype(np.float64) * 1e-9
    hi = np.searchsorted(t, ts + after_s, side="right")      # robot samples up to after_s after the sample
    lo = np.searchsorted(t, ts - settle_s, side="left")      # ... since settle_s before it
    n_moving = ends[np.clip(hi - 1, 0, None)] - np.where(lo > 0, ends[np.clip(lo - 1, 0, None)], 0)
    # still: the window has robot samples, none of them ends a moving step, and the window is covered
    return (hi - lo >= 2) & (n_moving == 0) & (ts - settle_s >= t[0]) & (ts + after_s <= t[-1])


def ee_acceleration(js_stamp: np.ndarray, names: list[str], position: np.ndarray,
                    velocity: np.ndarray | None) -> Callable[[np.ndarray], np.ndarray]:
    """stamps (ns) -> (N, 3) end-effector linear acceleration (world axes, m/s²) there: the live
    compensator's own estimate (`PoseTrack`: the slope of the x/y/z velocities over a few states,
    velocities from the positions when the robot reports none), so the inertial mass is identified
    with the acceleration it will be multiplied by. The states are read once, for every sensor."""
    from fsd_common.compensation.tracks import PoseTrack

    order = np.argsort(js_stamp, kind="stable")
    track = PoseTrack(stale_after_ns=1 << 62, moving_rad_s=0.0, moving_m_s=0.0, keep=len(order) + 1)
    no_vel: tuple[float, ...] = ()
    for i in order:
        track.add(int(js_stamp[i]), names, position[i].tolist(), no_vel if velocity is None else velocity[i].tolist())
    return lambda stamp: np.array([track.acc_at(int(t)) for t in stamp], dtype=np.float64).reshape(len(stamp), 3)


def interp_wrench(src_stamp: np.ndarray, src: np.ndarray, stamp: np.ndarray,
                  max_gap_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """A wrench stream (e.g. the wrist) linearly interpolated at `stamp`, and a mask of stamps whose
    neighbouring source samples are at most `max_gap_ns` apart (else no honest value exists)."""
    order = np.argsort(src_stamp, kind="stable")
    ts = src_stamp[order].astype(np.float64)
    w = src[order]
    t = stamp.astype(np.float64)
    out = np.column_stack([np.interp(t, ts, w[:, k]) for k in range(w.shape[1])])
    j = np.clip(np.searchsorted(ts, t), 1, len(ts) - 1)
    gap = ts[j] - ts[j - 1]
    ok = (t >= ts[0]) & (t <= ts[-1]) & (gap <= max_gap_ns)
    return out, ok


def from_trial(path: str | Path, sensors: tuple[str, ...] = ("drill", "wrist"),
               cfg_or_data_dir: Any = None) -> TrialData:
    """Read a recorder trial: each sensor's wrench with roll/tilt interpolated at its acquisition
    times (`fsd_common.timebase`: the box counter for Net F/T records, on the recorder's clock)."""
    from fsd_common.trialfile import read_trial, resolve_trial

    try:
        p = resolve_trial(str(path), cfg_or_data_dir)
        t = read_trial(p)
    except FsdError:
        raise
    except Exception as exc:  # a file the MCAP reader cannot read
        raise CalibrationInputError(f"{path}: cannot read trial: {exc}") from None
    meta = t.metadata
    trial_id = str(t.trial_id or Path(p).name.split(".")[0])
    label = str(t.label)
    topics = set(t.topics)
    if Topics.MEASURED_JS not in topics:
        raise CalibrationInputError(f"{p}: no /robot/measured_js stream (the orientation is needed)")
    js = t.arrays(Topics.MEASURED_JS)
    names = [str(n) for n in (js["name"][0] if len(js["name"]) else [])]
    if "roll" not in names or "tilt" not in names:
        raise CalibrationInputError(f"{p}: joint state has no roll/tilt joints (names {names})")
    pos = np.asarray(js["position"], dtype=np.float64)
    js_roll, js_tilt = pos[:, names.index("roll")], pos[:, names.index("tilt")]
    js_stamp = np.asarray(js["acq_time"], dtype=np.int64)  # acquisition times (fsd_common.timebase)
    acc_at = None  # the end effector's acceleration, when the robot reports x/y/z
    if all(j in names for j in ("x", "y", "z")):
        js_vel = None
        if "velocity" in js and all(len(v) == len(names) for v in js["velocity"]):
            js_vel = np.asarray([list(v) for v in js["velocity"]], dtype=np.float64)
        acc_at = ee_acceleration(js_stamp, names, pos, js_vel)
    out: dict[str, PoseWrench] = {}
    info: dict[str, dict[str, str]] = {}
    window = _scenario_window(meta)
    truth: np.ndarray | None = None
    for s in sensors:
        topic = Topics.measured_cf(s)
        if topic not in topics:
            raise CalibrationInputError(f"{p}: no {topic} stream")
        a = t.arrays(topic)
        stamp = np.asarray(a["acq_time"], dtype=np.int64)  # poses paired on acquisition time, not receipt
        wrench = np.column_stack([np.asarray(a["force"], dtype=np.float64), np.asarray(a["torque"], dtype=np.float64)])
        roll, tilt, inside = interp_pose(js_stamp, js_roll, js_tilt, stamp)
        still = quasi_static(js_stamp, js_roll, js_tilt, stamp)
        acc = None if acc_at is None else acc_at(stamp)
        if "status" in a:
            inside &= np.asarray(a["status"]) == 0
        if window is not None:  # a simulated trial: only the scenario itself (not the idle lead-in/out)
            inside &= (stamp >= window[0]) & (stamp <= window[1])
        if not inside.any():
            raise CalibrationInputError(f"{p}: {topic} does not overlap the robot track in time")
        out[s] = PoseWrench(trial_id, s, stamp[inside], roll[inside], tilt[inside], wrench[inside], still[inside],
                            None if acc is None else acc[inside])
        if s == "drill" and Topics.SIM_TRUTH in topics and "rdt_seq" in a:
            truth = _truth_leakage(t.arrays(Topics.SIM_TRUTH), np.asarray(a["rdt_seq"])[inside])
        info[s] = {"frame": str(a["frame"][0]) if "frame" in a and len(a["frame"]) else s}
    rig = _rig_metadata(meta)
    for s, extra in _sensor_metadata(meta).items():
        info.setdefault(s, {}).update(extra)
    return TrialData(trial_id, str(p), label, out, info, rig, truth)


def _truth_leakage(truth: dict[str, np.ndarray], rdt_seq: np.ndarray) -> np.ndarray | None:
    """The simulator's true leakage joined to drill samples by rdt_seq (None if it does not join)."""
    seq = np.asarray(truth.get("rdt_seq", []))
    leak = np.asarray(truth.get("leakage", np.zeros((0, 6))), dtype=np.float64)
    if len(seq) == 0 or leak.shape != (len(seq), 6) or len(np.unique(seq)) != len(seq):
        return None
    order = np.argsort(seq)
    pos = np.searchsorted(seq[order], rdt_seq)
    pos = np.clip(pos, 0, len(seq) - 1)
    if not np.array_equal(seq[order][pos], rdt_seq):
        return None
    return leak[order][pos]


def _scenario_window(meta: dict[str, dict[str, str]]) -> tuple[int, int] | None:
    """[scenario_start_ns, scenario_end_ns] of a `fsd sim record` trial (else None: use it all)."""
    tr = meta.get("trial", {})
    try:
        a, b = int(tr["scenario_start_ns"]), int(tr["scenario_end_ns"])
    except (KeyError, ValueError):
        return None
    return (a, b) if b > a else None


def _rig_metadata(meta: dict[str, dict[str, str]]) -> dict[str, Any]:
    """Rig geometry as the lab knows it: the trial's `rig` metadata record (the session's `rig:`
    section, written by the recorder: tip_offset_m, drill_in_wrist_xyz, drill_in_wrist_rpy_deg or
    drill_in_wrist_R, roll_tilt_convention, serials; JSON values). Never the simulator's `sim`
    record: that is its truth, which no lab has (only the oracle comparison reads it)."""
    out: dict[str, Any] = {}
    for k, v in meta.get("rig", {}).items():
        try:
            out[k] = json.loads(v)
        except (TypeError, ValueError):
            out[k] = v
    return out


def _sensor_metadata(meta: dict[str, dict[str, str]]) -> dict[str, dict[str, str]]:
    """Serial numbers / product names if the recorder or bridge wrote a `sensors` record (JSON per sensor)."""
    rec = dict(meta.get("sensors", {}))
    serials = _rig_metadata(meta).get("serials")
    if isinstance(serials, dict):  # serials the lab wrote into its rig: section
        for s, serial in serials.items():
            rec.setdefault(s, json.dumps({"serial": str(serial)}))
    out: dict[str, dict[str, str]] = {}
    for s, v in rec.items():
        try:
            d = json.loads(v)
        except (TypeError, ValueError):
            continue
        if isinstance(d, dict):
            out[s] = {k: str(x) for k, x in d.items() if k in ("serial", "product", "frame", "firmware")}
    return out
