"""`fsd sim record`: run the rig faster than real time straight into a trial file.

The same scene, boxes and transducer model as the live simulator, on a virtual clock. The records
take the path a live session gives them: box record (counts, rdt_seq, ft_seq, status) -> the
bridge's unit conversion and `seq` -> WrenchSample stamped at host receive time; the robot
controller's state -> JointState; SimTruth for every drill record; SimStatus; the recorder's
trial events and metadata. Output goes through fsd_common.trialfile.TrialWriter, so the file reads
like one the recorder wrote (topics /drill/measured_cf, /wrist/measured_cf, /phantom/measured_cf,
/robot/measured_js, /sim/truth, /sim/status, /trial/event; metadata `trial` and `trial_end`;
attachment session.yaml).
"""

from __future__ import annotations

import dataclasses
import random
import socket
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fsd_common import __version__
from fsd_common.config import SessionConfig, redacted_text
from fsd_common.keys import Keys
from fsd_common.messages import JointState, Message, SimTruth, TrialEvent, WrenchSample
from fsd_common.rig import rig_metadata
from fsd_common.robot_udp import JOINT_NAMES
from fsd_common.trialfile import TrialWriter
from services.simulator import build_boxes, build_model
from services.simulator.messages import SimStatus
from services.simulator.physics import RigModel
from services.simulator.scene import RigScene

BOOT_BEFORE_S = 3600.0  # the boxes were powered up an hour before the trial (ft_seq is large)


@dataclass
class RecordResult:
    path: Path
    trial: str
    scenario: str
    seed: int
    sim_s: float
    wall_s: float
    counts: dict[str, int]


class _Clock:
    def __init__(self, t: int) -> None:
        self.t = t

    def __call__(self) -> int:
        return self.t


def simulate(cfg: SessionConfig, scenario: str, *, seed: int | None = None,
             options: Mapping[str, Any] | None = None, start_ns: int | None = None,
             pre_s: float = 0.5, post_s: float = 0.5) -> tuple[list[tuple[int, str, Message]], dict[str, Any]]:
    """Every message of a live recording of `scenario`, as (log_time_ns, topic, msg), sorted.

    The scene idles for `pre_s`, runs the scenario, idles for `post_s`. Deterministic for a seed
    (and start_ns): the same inputs give the same messages.
    """
    sim = cfg.section("simulator") or {}
    model = build_model(cfg)
    if seed is not None:
        model = RigModel(model.params, seed=seed)
    epoch = time.time_ns() if start_ns is None else int(start_ns)
    clock = _Clock(epoch - int(BOOT_BEFORE_S * 1e9))
    truths: list[SimTruth] = []
    scene = RigScene(model, clock=clock, scenario="idle", options=sim.get("scenarios") or {},
                     truth_sink=truths.append, epoch_ns=epoch)
    boxes = build_boxes(cfg, scene)  # powered up BOOT_BEFORE_S ago
    for b in boxes:
        b._rng.seed(f"{model.seed}:{b.sensor}")
    clock.t = epoch
    requested = epoch + int(pre_s * 1e9)
    run = scene.start(scenario, options, t_ns=requested)  # begins later if the idle robot must stop first
    end = run.end_ns + int(post_s * 1e9)
    jit = random.Random(f"{model.seed}:host")
    keys = Keys(cfg.session)
    out: list[tuple[int, str, Message]] = []

    # every source's sample times first (each box and the robot run on their own clock), then all of
    # them in time order, so the scene evaluates each stretch of time once
    sources: list[tuple[int, int]] = []
    for i, box in enumerate(boxes):
        period = 1e9 / box.rate_hz
        t = epoch + jit.uniform(0, period)
        while t < end:
            sources.append((int(t), i))
            t += period + jit.gauss(0.0, 20_000)
    robot_rate = float(sim.get("robot_rate_hz", 200.0))
    period = 1e9 / robot_rate
    t = epoch + jit.uniform(0, period)
    while t < end:
        sources.append((int(t), -1))
        t += period + jit.gauss(0.0, 20_000)
    sources.sort()
    topics = [keys.topic(keys.measured_cf(b.sensor)) for b in boxes]
    frames = [cfg.sensors[b.sensor].frame for b in boxes]
    seqs = [0] * len(boxes)
    robot_seq = 0
    last_robot_arrival = 0
    last: tuple[int, int] | None = None
    next_status = epoch
    js_topic = keys.topic(keys.measured_js)
    st_topic = keys.topic(keys.status("sim"))
    for t_ns, i in sources:
        clock.t = t_ns
        if i >= 0:  # an F/T box -> its netft bridge
            box = boxes[i]
            n_truth = len(truths)
            rec = box.next_record(t_ns)
            recv = t_ns + 288_000 + int(jit.expovariate(1 / 80_000))  # ~288 µs box-to-host, plus jitter
            if len(truths) > n_truth:
                out.append((t_ns + 150_000, "/sim/truth", truths[-1]))
            if rec is not None:
                rdt_seq, ft_seq, status, counts = rec
                force, torque = box.calibration.to_si(counts)
                seqs[i] += 1
                out.append((recv + 350_000 + int(jit.expovariate(1 / 100_000)), topics[i],
                            WrenchSample(stamp=recv, seq=seqs[i], rdt_seq=rdt_seq, ft_seq=ft_seq, status=status,
                                         force=force, torque=torque, frame=frames[i])))
            continue
        # the robot controller -> the robot bridge; and the simulator's status
        enabled, pos, vel = scene.robot_state(t_ns)
        robot_seq += 1
        recv = t_ns + 150_000 + int(jit.expovariate(1 / 50_000))
        # a stalled link delays its arrival (the log time), not its date: the bridge dates states
        # by the controller's own clock (robot_udp's ClockPin)
        stalled = model.params.stall_end(t_ns, model.seed)
        arrival = recv + 350_000 if stalled is None else stalled + 500_000
        arrival = last_robot_arrival = max(arrival, last_robot_arrival + 20_000)  # one link: in order
        out.append((arrival, js_topic, JointState(stamp=recv, seq=robot_seq, name=list(JOINT_NAMES)[:len(pos)],
                                                         position=list(pos), velocity=list(vel), enabled=enabled)))
        st = scene.status(t_ns)
        if (st["run"], st["step"]) != last or t_ns >= next_status:
            last, next_status = (st["run"], st["step"]), t_ns + 1_000_000_000
            out.append((t_ns + 400_000, st_topic, SimStatus(
                stamp=t_ns, scenario=st["scenario"], run=st["run"], step=st["step"], started_ns=st["started_ns"],
                ends_ns=st["ends_ns"], requested=st["requested"], contact=st["contact"], enabled=st["enabled"],
                seed=st["seed"])))
    out.sort(key=lambda x: x[0])
    info = {"epoch_ns": epoch, "requested_ns": requested, "scenario_start_ns": run.start_ns, "scenario_end_ns": run.end_ns, "end_ns": end,
            "seed": model.seed, "duration_s": run.plan.duration, "run": run.run,
            "params": dataclasses.asdict(model.params)}
    return out, info


def record_trial(cfg: SessionConfig, scenario: str, path: Path | str, *, seed: int | None = None,
                 options: Mapping[str, Any] | None = None, start_ns: int | None = None,
                 label: str | None = None, pre_s: float = 0.5, post_s: float = 0.5) -> RecordResult:
    """Simulate `scenario` and write it as a trial file at `path` (never overwrites)."""
    wall0 = time.monotonic()
    msgs, info = simulate(cfg, scenario, seed=seed, options=options, start_ns=start_ns, pre_s=pre_s, post_s=post_s)
    path = Path(path)
    label = label or scenario
    trial_id = f"{cfg.session}-sim-{label}-s{info['seed']}-{info['epoch_ns'] // 1_000_000_000}"
    epoch, end = info["epoch_ns"], info["end_ns"]
    w = TrialWriter(path, session=cfg.session)
    try:
        w.add_metadata("trial", {
            "label": label, "trial": trial_id, "seq": "1", "session": cfg.session, "operator": "simulator",
            "specimen": {"phantom": "bone phantom", "tool-weight-sweep": "", "hand-force": "", "idle": ""}.get(
                scenario, "egg"),
            "notes": f"fsd sim record {scenario} --seed {info['seed']}", "start_ns": str(epoch),
            "pretrigger_s": "0", "postroll_s": "0", "host": socket.gethostname(), "fsd_version": __version__,
            "config_hash": cfg.config_hash, "config_path": str(cfg.path), "calibration": "",
            "forced": "false", "preflight": "", "replay": "false",
            "simulated": "true", "scenario": scenario, "seed": str(info["seed"]),
            "scenario_start_ns": str(info["scenario_start_ns"]), "scenario_end_ns": str(info["scenario_end_ns"]),
        })
        rig = rig_metadata(cfg.rig)
        if rig:  # what the lab knows (the session's rig: section), as a live trial carries it
            w.add_metadata("rig", rig)
        # the simulator's truth, for the oracle comparison only: nothing in the fitted path reads it
        w.add_metadata("sim", {k: str(v) for k, v in info.items() if k != "params"}
                       | {"params": _json(info["params"])})
        w.add_attachment("session.yaml", "application/yaml", redacted_text(cfg).encode(), log_time_ns=epoch,
                         create_time_ns=epoch)

        def event(t: int, kind: str, text: str) -> TrialEvent:
            return TrialEvent(stamp=t, session=cfg.session, trial=trial_id, label=label, event=kind, text=text)

        events = [(epoch, event(epoch, "start", "")),
                  (info["scenario_start_ns"], event(info["scenario_start_ns"], "scenario", scenario)),
                  (end, event(end, "stop", "complete"))]
        ei = 0
        for log_time, topic, msg in msgs:
            while ei < len(events) and events[ei][0] <= log_time:
                w.write("/trial/event", events[ei][1], events[ei][0])
                ei += 1
            w.write(topic, msg, log_time)
        for t, ev in events[ei:]:
            w.write("/trial/event", ev, t)
        counts = dict(w.counts)
        w.add_metadata("trial_end", {"trial": trial_id, "stop_ns": str(end), "end_ns": str(end), "outcome": "complete",
                                     "status": "complete", "reason": "", "messages": str(sum(counts.values())),
                                     "overflow": "0", "malformed": "0", "zenoh_missed": "0"})
        final = w.finish()
    except BaseException:
        w.abort()
        raise
    return RecordResult(final, trial_id, scenario, info["seed"], (end - epoch) / 1e9, time.monotonic() - wall0, counts)


def _json(v: Any) -> str:
    import json

    return json.dumps(v, sort_keys=True, default=str)
