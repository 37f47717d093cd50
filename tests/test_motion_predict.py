"""The wrist's prediction of the robot's acceleration (fsd_common.compensation.predict), on a
cooperative robot written apart from the simulator (tests/admittance_rig.py): streams replayed in
the order the host receives them, as the compensator's worker meets them."""

from __future__ import annotations

import numpy as np
import pytest

from fsd_common.compensation.predict import MotionPredictor, identify
from fsd_common.compensation.tracks import PoseTrack
from tests.admittance_rig import RigStreams, run

NAMES = ("x", "y", "z", "roll", "tilt")
TOOL_KG = 0.45  # what an acceleration error costs in tip force, for the messages


def replay(rs: RigStreams, predict: bool = True) -> tuple[np.ndarray, np.ndarray, MotionPredictor]:
    """(states' own estimate, predicted) world acceleration at every drill sample, each computed
    with only what had arrived by the drill sample's arrival; the predictor refitted every 0.5 s."""
    poses = PoseTrack(int(0.1e9), 0.05, 0.005, latency_ns=rs.latency_ns)
    pred = MotionPredictor(poses)
    events = sorted([(int(r), 0, i) for i, r in enumerate(rs.state_rx)]
                    + [(int(r), 1, i) for i, r in enumerate(rs.wrist_rx)]
                    + [(int(r), 2, i) for i, r in enumerate(rs.drill_rx)])
    own, predicted = [], []
    for _, kind, i in events:
        if kind == 0:
            poses.add(int(rs.state_t[i]), NAMES, list(rs.position[i]), list(rs.velocity[i]))
            if predict and pred.due(int(rs.state_t[i])):
                pred.refit()
        elif kind == 1:
            pred.add_wrist([int(rs.wrist_t[i])], [tuple(rs.wrist[i])])
        else:
            stamp = int(rs.drill_t[i])
            p = poses.at(stamp)
            own.append(p.acc)
            predicted.append(pred.acc_many([stamp], [p.roll], [p.tilt], [p.acc])[0])
    return np.array(own), np.array(predicted), pred


@pytest.mark.parametrize("seed", [0, 1])
def test_on_an_admittance_robot_the_wrist_predicts_what_the_late_states_cannot(seed):
    """The robot's velocity is its admittance response to the wrist (filter + servo), its states
    come 7-10 ms late: after a warm-up the predicted acceleration's worst error is at most 60 % of
    the states' own estimate's, and its RMS lower; the model says it is in use."""
    rs = run(seed, follow="wrist")
    own, predicted, pred = replay(rs)
    late = slice(own.shape[0] // 3, None)  # after 4 s: the first fits need their window
    e_own = np.linalg.norm(own - rs.acc_true, axis=1)[late]
    e_pred = np.linalg.norm(predicted - rs.acc_true, axis=1)[late]
    msg = (f"max {e_pred.max() * TOOL_KG * 1e3:.0f} vs {e_own.max() * TOOL_KG * 1e3:.0f} mN, "
           f"rms {np.sqrt((e_pred ** 2).mean()) * TOOL_KG * 1e3:.1f} vs {np.sqrt((e_own ** 2).mean()) * TOOL_KG * 1e3:.1f}"
           f" mN; model {pred.model and pred.model.summary()}")
    print(f"seed {seed}: {msg}")  # the figures docs/compensator.md quotes (pytest -s)
    assert pred.model is not None and pred.model.used, msg
    assert e_pred.max() <= 0.6 * e_own.max(), msg
    assert np.sqrt((e_pred ** 2).mean()) < np.sqrt((e_own ** 2).mean()), msg
    assert pred.predicted >= 0.5 * own.shape[0], msg


@pytest.mark.parametrize("seed", [0, 1])
def test_where_the_wrist_does_not_lead_the_states_estimate_stands(seed):
    """A robot whose motion is the hand's response at once (the wrist feels the hand less the
    tool's inertia, so it lags the velocity): no model passes, and the accelerations are the
    states' own, bit for bit."""
    rs = run(seed, follow="hand")
    own, predicted, pred = replay(rs)
    assert pred.fits >= 10
    assert pred.model is None or not pred.model.used, pred.model.summary()
    assert pred.predicted == 0
    np.testing.assert_array_equal(predicted, own)


def test_a_robot_at_rest_or_too_few_states_gives_no_model():
    rs = run(0, seconds=3.0)
    n = rs.state_t.size
    still = np.zeros((n, 3))
    args = (rs.state_t, still, rs.position[:, 3], rs.position[:, 4], rs.wrist_t, rs.wrist)
    assert identify(*args, latency_ns=rs.latency_ns, lag_ns=16_000_000) is None
    few = slice(0, 100)
    assert identify(rs.state_t[few], rs.velocity[few, :3], rs.position[few, 3], rs.position[few, 4], rs.wrist_t,
                    rs.wrist, latency_ns=rs.latency_ns, lag_ns=16_000_000) is None


def test_a_first_model_needs_three_seconds_of_streams():
    """Fits on the first 1.5-2 s of a trial passed their gate and then predicted 60 mN of false
    force on a zoo rig: a window shorter than MIN_FIT_SPAN_S gives no model, a full one does."""
    from fsd_common.compensation.predict import MIN_FIT_SPAN_S

    rs = run(0, seconds=5.0)

    def fit(seconds: float):  # the streams' first `seconds`
        s = rs.state_t < rs.state_t[0] + int(seconds * 1e9)
        w = rs.wrist_t < rs.wrist_t[0] + int(seconds * 1e9)
        return identify(rs.state_t[s], rs.velocity[s, :3], rs.position[s, 3], rs.position[s, 4], rs.wrist_t[w],
                        rs.wrist[w], latency_ns=rs.latency_ns, lag_ns=16_000_000)

    assert MIN_FIT_SPAN_S == 3.0
    assert fit(2.5) is None
    model = fit(4.5)
    assert model is not None and model.used


def test_a_hole_in_the_wrist_stream_stops_the_prediction_until_it_is_old():
    """Predictions are held at most 20 ms: a drill sample 50 ms past the last wrist sample gets the
    states' estimate, not a stale prediction."""
    rs = run(1, seconds=8.0)
    poses = PoseTrack(int(0.1e9), 0.05, 0.005, latency_ns=rs.latency_ns)
    pred = MotionPredictor(poses)
    for i in range(rs.state_t.size):
        poses.add(int(rs.state_t[i]), NAMES, list(rs.position[i]), list(rs.velocity[i]))
    pred.add_wrist([int(t) for t in rs.wrist_t], [tuple(w) for w in rs.wrist])
    model = pred.refit()
    assert model is not None and model.used
    pred.add_wrist([int(t) + 10**9 for t in rs.wrist_t[-20:]], [tuple(w) for w in rs.wrist[-20:]])  # 1 s later
    last = int(rs.wrist_t[-1]) + 10**9
    mine = (0.1, 0.2, 0.3)
    assert pred.acc_many([last + 50_000_000], [0.0], [0.0], [mine]) == [mine]
    assert pred.acc_many([last + 1_000_000], [0.0], [0.0], [mine]) != [mine]


def test_pose_wait_holds_a_sample_only_while_no_prediction_stands_in():
    """compensator.pose_wait_s with predict_motion: a drill sample waits for its robot states only
    while the predictor has no model in force; with one, it and everything held go out at once, in
    order (issue 27: no sample waits for data a causal estimate can stand in for)."""
    import time
    from collections import deque
    from types import SimpleNamespace

    from services.compensator.service import Compensator
    from services.compensator.state import Counters

    poses = PoseTrack(int(0.1e9), 0.05, 0.005, latency_ns=10_000_000)
    pred = MotionPredictor(poses)
    comp = SimpleNamespace(s=SimpleNamespace(pose_wait_ns=100_000_000), _held=deque(), predictor=pred,
                           poses=poses, counters=Counters(), _taken_ns=time.time_ns())
    now = time.time_ns()
    assert Compensator._release(comp, ["a", "b"], [now - 2_000_000, now - 1_000_000]) == ([], [])  # no states yet
    assert len(comp._held) == 2
    pred._coef = np.zeros((1, 3))  # a model in force
    assert pred.in_use
    out, stamps = Compensator._release(comp, ["c"], [now])
    assert out == ["a", "b", "c"] and stamps == [now - 2_000_000, now - 1_000_000, now]
    assert not comp._held and comp.counters.pose_wait_expired == 0
    assert Compensator._release(comp, ["d"], [now + 1]) == (["d"], [now + 1])


def test_the_watchdog_withdraws_a_model_the_robot_does_not_follow():
    """A model in force that predicts an acceleration the robot's states then do not show (a hand
    let go at once, the robot held by its force limit) is withdrawn after WATCH_STRIKES of the
    states' estimates: its false load lasts one state latency, not the filter's memory."""
    from fsd_common.compensation.predict import WATCH_STRIKES

    poses = PoseTrack(int(0.1e9), 0.05, 0.005, latency_ns=0)
    pred = MotionPredictor(poses)
    pred._coef = np.zeros((1, 3))  # a model in force, its predictions put by hand: 3 m/s² along x
    t0 = 1_750_000_000_000_000_000
    pred._acc_t = [t0 + k * 1_000_000 for k in range(400)]
    pred._acc = [(3.0, 0.0, 0.0)] * 400
    checked = 0
    for k in range(40):  # a robot at rest, 200 Hz
        poses.add(t0 + k * 5_000_000, NAMES, [0.0] * 5, [0.0] * 5)
        before = pred.in_use
        pred.on_state()
        checked += before
        if not pred.in_use:
            break
    assert not pred.in_use and pred.withdrawn == 1
    assert checked <= 4 + ACC_WARMUP + WATCH_STRIKES
    assert pred.acc_many([t0 + 150_000_000], [0.0], [0.0], [(0.0, 0.0, 0.0)]) == [(0.0, 0.0, 0.0)]


ACC_WARMUP = 5  # states before PoseTrack's first acceleration estimate (ACC_STATES)
