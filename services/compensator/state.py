"""What the compensator's parts share: the calibration in force (`Active`, replaced whole) and the
counters (in compensator/status and health)."""

from __future__ import annotations

from dataclasses import dataclass

from fsd_common.compensation.pipeline import ZERO6, ArtifactLike, Vec6


@dataclass
class Counters:
    drill: int = 0
    wrist: int = 0
    robot: int = 0
    published: int = 0
    malformed: int = 0
    overflow: int = 0
    wrist_overflow: int = 0  # wrist samples that never reached the worker: gaps in the wrist bridge's seq
    robot_overflow: int = 0  # robot states that never reached the worker: gaps in the robot bridge's seq
    errors: int = 0
    reloads: int = 0
    refused: int = 0
    rezeros: int = 0
    no_calibration: int = 0
    nonfinite: int = 0
    missed: int = 0  # input samples lost in transport that recovery could not fetch again
    implausible_stamp: int = 0  # inputs stamped further from this host's clock than max_stamp_skew_s
    batched: int = 0  # drill samples compensated as part of a backlog batch
    wrist_held: int = 0  # drill samples with no wrist sample within wrist_skew_s: the newest one held
    hand_outside_domain: int = 0  # tip samples whose hand wrench was outside the model's training domain
    reload_slices: int = 0  # slices of hot-reload work the worker ran between samples
    pose_wait_expired: int = 0  # drill samples pose_wait_s held in vain: compensated with extrapolated states

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass(frozen=True)
class Active:
    """What the worker computes with; replaced as a whole (never mutated), so a sample sees one."""

    artifact: ArtifactLike | None
    source: str = ""
    loaded_at: int = 0
    path: str = ""  # a file holding exactly these bytes (history/<id>.fsdcal), "" when none could be written
    batch: bool = False  # its batch evaluators agree with the per-sample ones (pipeline.batch_consistent)
    offset: Vec6 = ZERO6
    rezero_stamp: int = 0
    rezero_pose: tuple[float, float] = (0.0, 0.0)

    @property
    def id(self) -> str:
        return self.artifact.id if self.artifact is not None else ""
