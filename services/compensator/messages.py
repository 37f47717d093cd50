"""The compensator's own wire message: what is loaded and how it is doing (compensator/status)."""

from __future__ import annotations

from fsd_common.messages import Message, doc, message


@message("fsd.CompensatorStatus")
class CompensatorStatus(Message):
    """Compensator state on compensator/status: at 1 Hz and on every change (load, refusal, re-zero)."""

    stamp: int = doc("ns since the Unix epoch")
    name: str = doc("compensator instance name")
    state: str = doc("ok | no-calibration | degraded")
    calibration: str = doc("id of the loaded artifact, empty when none")
    source: str = doc("where it came from: file:<path> or push, empty when none")
    loaded_at: int = doc("when it was swapped in, ns since the Unix epoch (0 = never)")
    artifact_path: str = doc("a file with exactly the bytes of the loaded artifact (<dir>/history/<id>.fsdcal), "
                             "empty when none")
    watch_path: str = doc("the artifact file watched for atomic replacement")
    info: dict[str, str] = doc("the artifact's own summary (Artifact.info(), values as text)")
    offset: tuple[float, float, float, float, float, float] = doc("re-zero offset [N, N·m], zero when none")
    rezero_stamp: int = doc("when the offset was set, 0 = never (cleared when a new artifact loads)")
    rezero_pose: tuple[float, float] = doc("roll, tilt at which the offset was set, rad")
    last_refusal: str = doc("why the most recent refused artifact was refused, empty when none")
    refused_at: int = doc("when that refusal happened, 0 = never")
    send_tip: bool = doc("the tip wrench is also sent to the robot (robot.send_tip)")
    scheduling: str = doc("how the compensator's threads are scheduled: other, fifo:<priority> "
                          "(compensator.realtime_priority; 'other (fifo:N refused: why)' when the OS refused), "
                          "or rr:<priority> when started so from outside")
    counters: dict[str, int] = doc("drill, wrist, robot, published, malformed, overflow, wrist_overflow, "
                                   "robot_overflow, reloads, refused, rezeros, wrist_held, hand_outside_domain, ...")
    latency: dict[str, float] = doc("the compensator's own latency over the last 1000 tip samples, ms: stamp_p50, "
                                    "stamp_p99, stamp_max (drill receive stamp -> tip published, each tip's "
                                    "latency_ns), compute_p50, compute_p99, compute_max (drill sample taken "
                                    "from the input ring -> its tip published); empty before the first tip")
    motion_model: dict[str, float] = doc("the wrist's motion predictor (predict_motion): its latest fit's cross-validated "
                                         "r2_acceleration, r2_lagged (the states' own late estimate), used (1/0), fits "
                                         "and predicted (drill samples); empty when off")
    in_domain: float = doc("share of the last 1000 tip samples whose hand wrench lay inside the hand-force model's "
                           "training domain (1.0 before any, or without a hand-force model)")
