"""Messages of the rig simulator (besides fsd.SimTruth, which is core)."""

from __future__ import annotations

from fsd_common.messages import Message, doc, message


@message("fsd.SimStatus")
class SimStatus(Message):
    """The simulator's scenario state on sim/status, at 1 Hz and whenever the run or step changes."""

    stamp: int = doc("simulated time, ns since the Unix epoch")
    scenario: str = doc("running scenario (idle when nothing was asked)")
    run: int = doc("run number, +1 per scenario start (the idle loop too)")
    step: int = doc("scenario step (pose, push, point or stroke index)")
    started_ns: int = doc("when this run started")
    ends_ns: int = doc("when this run ends (planned)")
    requested: bool = doc("started by the config or a control request (not the idle loop)")
    contact: bool = doc("the burr touches the specimen")
    enabled: bool = doc("robot actuators enabled")
    seed: int = doc("random seed of the rig")
