"""The live compensator's causal tip force, replayed from a recorded trial: what `pose_wait_s: 0`
computes, sample by sample, with only the robot and wrist samples that had arrived when each drill
sample did (the recorder's receive time stands in for the compensator's: both sit behind the same
router), against the simulator's truth.

For each drilling trial of a demo (or any trial with /sim/truth) and each variant:
- `offline`: every robot state known (what `fsd analyze` recomputes, and what `pose_wait_s` buys
  live at the price of its latency: the floor of this pipeline);
- `causal`: only the states that had arrived, and their own acceleration estimate (`pose_wait_s:
  0` without `predict_motion`);
- `predicted`: the same with the wrist's prediction of the acceleration where its identified
  model passes (`fsd_common.compensation.predict`, the live default; refitted every 0.5 s of
  states, as live).
It prints the largest tip force where the truth has no contact (approach, retraction, between
points), its 99th percentile, and the tip-force RMSE over contact and over the whole trial. It
reproduces in seconds what a live quick demo shows (docs/compensator.md, "Causal or waited").

`--wrist-lead` also asks whether the wrist sensor could stand in for the late robot states: it
fits the robot's reported x/y/z velocity (at its acquisition time, the state stamp minus
`pose_latency_s`) to the wrist wrench (plus gravity's direction and a constant) taken `lead` ms
earlier or later, and prints R² per lead. On a robot whose admittance follows the wrist, the best
lead is positive (the wrist says what the robot is about to do) and a predictor can use it; where
the best lead is at or below 0, the wrist knows nothing the states will not say as soon.

    fsd demo --quick --data-dir /tmp/d && python benchmarks/causal_replay.py /tmp/d [--wrist-lead]
    python benchmarks/accuracy.py --zoo narrow --rigs 1 --quick --keep /tmp/z && python benchmarks/causal_replay.py /tmp/z/rig00
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from fsd_common.calibration.artifact import load_artifact  # noqa: E402
from fsd_common.compensation.pipeline import Limits, compensate  # noqa: E402
from fsd_common.compensation.predict import MotionPredictor  # noqa: E402
from fsd_common.compensation.tracks import PoseTrack, WristTrack, pose_latency_ns  # noqa: E402
from fsd_common.config import validate  # noqa: E402
from fsd_common.rig import rotation_in_world  # noqa: E402
from fsd_common.trialfile import Trial, read_trial  # noqa: E402
from services.analysis.trials import _wrenches  # noqa: E402
from services.compensator.config import SECTION  # noqa: E402

DRILL, WRIST, ROBOT, TRUTH = "/drill/measured_cf", "/wrist/measured_cf", "/robot/measured_js", "/sim/truth"
VARIANTS = ("offline", "causal", "predicted")
LEADS_MS = (-20.0, -10.0, -5.0, 0.0, 5.0, 10.0, 20.0)


def replay(trial: Trial, artifact: Any, variant: str, settings: dict[str, Any] | None = None) -> dict[int, np.ndarray]:
    """Tip force per drill seq, computed as the live compensator would (`variant`, above)."""
    s = validate(SECTION, settings or {}, "<replay>", "compensator")
    d, r, w = trial.arrays(DRILL), trial.arrays(ROBOT), trial.arrays(WRIST)
    lat = pose_latency_ns(s.get("pose_latency_s"), artifact)
    poses = PoseTrack(int(s["stale_after_s"] * 1e9), s["moving_rad_s"], s["moving_m_s"], latency_ns=lat,
                      keep=int(r["stamp"].size) + 1)
    wrists = WristTrack(int(s["wrist_skew_s"] * 1e9), keep=int(w["stamp"].size) + 1)
    predictor = MotionPredictor(poses) if variant == "predicted" else None
    dw, ww = _wrenches(d), _wrenches(w)
    limits = Limits(s["overload_force_n"], s["overload_torque_nm"], s["overload_fraction"])
    # one event list in arrival order: (arrival, kind, index); offline: every state before any drill
    events: list[tuple[int, int, int]] = []
    for i in range(r["stamp"].size):
        events.append((-1 if variant == "offline" else int(r["log_time"][i]), 0, i))
    for i in range(w["stamp"].size):
        events.append((-1 if variant == "offline" else int(w["log_time"][i]), 1, i))
    for i in range(d["stamp"].size):
        events.append((int(d["log_time"][i]), 2, i))
    events.sort()
    out: dict[int, np.ndarray] = {}
    models: list[Any] = []
    for _, kind, i in events:
        if kind == 0:
            poses.add(int(r["acq_time"][i]), list(r["name"][i]), list(r["position"][i]), list(r["velocity"][i]))
            if predictor is not None:
                predictor.on_state()
                if predictor.due(int(r["acq_time"][i])):
                    models.append(predictor.refit())
        elif kind == 1:
            wrists.add(int(w["acq_time"][i]), tuple(float(x) for x in ww[i]))
            if predictor is not None:
                predictor.add_wrist([int(w["acq_time"][i])], [tuple(float(x) for x in ww[i])])
        else:
            stamp = int(d["acq_time"][i])
            pose = poses.at(stamp)
            acc = pose.acc if predictor is None else predictor.acc_many([stamp], [pose.roll], [pose.tilt], [pose.acc])[0]
            wrist = wrists.at(stamp) or wrists.held(stamp, int(s["wrist_hold_s"] * 1e9))
            res = compensate(dw[i], pose.roll, pose.tilt, wrist, artifact, stale=pose.stale, moving=pose.moving,
                             limits=limits, acc=acc)
            out[int(d["seq"][i])] = np.asarray(res.force)
    if predictor is not None:
        used = [m for m in models if m is not None and m.used]
        print(f"  {variant}: {len(models)} fits, {len(used)} used, {predictor.predicted} of {d['stamp'].size} "
              f"samples predicted, {predictor.withdrawn} withdrawn by the watchdog", file=sys.stderr)
    return out


def score(trial: Trial, tips: dict[int, np.ndarray], label: str,
          whole_file: bool = False) -> tuple[float, float, float, float]:
    """(max, p99 of |tip| without contact, contact RMSE, whole-scenario RMSE), N; the no-contact
    figures over the scenario's samples, or with `whole_file` over every sample of the file
    (pre-trigger and post-roll too, where a scenario ends and the next begins)."""
    d, tr = trial.arrays(DRILL, times=False), trial.arrays(TRUTH, times=False)
    at = {int(q): i for i, q in enumerate(tr["rdt_seq"].tolist())}
    est, true, contact = [], [], []
    for seq, rdt in zip(d["seq"].tolist(), d["rdt_seq"].tolist(), strict=True):
        i = at.get(int(rdt))
        if i is None or int(seq) not in tips or (str(tr["scenario"][i]) != label and not whole_file):
            continue
        if str(tr["scenario"][i]) != label and bool(tr["contact"][i]):
            continue  # another scenario's contact: not this trial's to score
        est.append(tips[int(seq)])
        true.append(np.asarray(tr["tip_force"][i], float))
        contact.append(bool(tr["contact"][i]))
    e, t, c = np.array(est), np.array(true), np.array(contact)
    free = np.linalg.norm(e[~c], axis=1)
    err = np.linalg.norm(e - t, axis=1)
    return (float(free.max()), float(np.percentile(free, 99)), float(np.sqrt(np.mean(err[c] ** 2))),
            float(np.sqrt(np.mean(err ** 2))))


def wrist_lead(trial: Trial, latency_ns: int) -> list[tuple[float, tuple[float, float, float]]]:
    """(lead ms, R² of x, y, z): the robot's velocity at its acquisition time fitted by least squares
    to the wrist wrench `lead` ms before it, gravity's direction in the tool and a constant."""
    r, w = trial.arrays(ROBOT), trial.arrays(WRIST)
    t_robot = r["acq_time"] - latency_ns
    v = r["velocity"][:, :3]
    roll, tilt = r["position"][:, 3], r["position"][:, 4]
    gravity = rotation_in_world(roll, tilt)[:, 2, :]  # world z in tool axes
    ww, tw = _wrenches(w), w["acq_time"]
    out = []
    for lead in LEADS_MS:
        tq = t_robot - int(lead * 1e6)
        inside = (tq > tw[0]) & (tq < tw[-1])
        x = np.column_stack([np.interp(tq, tw, ww[:, k]) for k in range(6)] + [gravity, np.ones(tq.size)])
        coef = np.linalg.lstsq(x[inside], v[inside], rcond=None)[0]
        res = ((x[inside] @ coef - v[inside]) ** 2).sum(0)
        tot = ((v[inside] - v[inside].mean(0)) ** 2).sum(0)
        r2 = 1.0 - res / np.maximum(tot, 1e-300)
        out.append((lead, (float(r2[0]), float(r2[1]), float(r2[2]))))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", type=Path, help="a demo's data directory (fsd demo --data-dir), or a rig directory "
                                            "of benchmarks/accuracy.py --keep (its hf.fsdcal and trials)")
    ap.add_argument("--labels", nargs="+", default=["egg-point", "egg-path"])
    ap.add_argument("--wrist-lead", action="store_true", help="also fit the robot's velocity to the wrist (above)")
    ap.add_argument("--whole-file", action="store_true",
                    help="no-contact figures over the whole file, pre-trigger and post-roll included")
    args = ap.parse_args()
    rig = (args.data / "hf.fsdcal").exists()  # a zoo rig's directory, else a demo's
    art = load_artifact(args.data / "hf.fsdcal" if rig else args.data / "demo" / "calibration" / "demo-hand-force.fsdcal")
    print(f"{'trial':18s} {'variant':10s} {'free max mN':>11s} {'free p99 mN':>11s} {'contact RMSE':>12s} "
          f"{'trial RMSE':>10s}")
    for label in args.labels:
        for path in sorted(args.data.glob(f"{label}-*.mcap") if rig else (args.data / "demo").glob(f"*/{label}-*.mcap")):
            t = read_trial(path)
            for v in VARIANTS:
                mx, p99, rc, rw = score(t, replay(t, art, v), label, args.whole_file)
                print(f"{path.stem:18s} {v:10s} {mx * 1e3:11.1f} {p99 * 1e3:11.1f} {rc * 1e3:12.1f} {rw * 1e3:10.1f}")
            if args.wrist_lead:
                lat = pose_latency_ns(None, art)
                for lead, r2 in wrist_lead(t, lat):
                    print(f"{'':18s} wrist {lead:+5.1f} ms ahead: R² x {r2[0]:.4f}  y {r2[1]:.4f}  z {r2[2]:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
