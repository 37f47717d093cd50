"""What the recorder learns from other services' messages for its trials: each Net F/T bridge's
own loss counters (losses before the wire) and the calibration the compensator has in force."""

from __future__ import annotations

from pathlib import Path

from fsd_common.errors import CodecError
from fsd_common.keys import Topics
from fsd_common.messages import Health, Message

BRIDGE_LOSS = ("lost", "suspect", "implausible", "malformed")  # netft-bridge counters a trial reports


class BridgeLosses:
    """The latest BRIDGE_LOSS counters of each bridge, from its health messages."""

    def __init__(self, health_prefix: str) -> None:
        self.prefix = health_prefix  # fsd/<session>/health/netft-bridge/
        self.latest: dict[str, dict[str, int]] = {}  # sensor -> counters

    def note(self, key: str, payload: bytes) -> None:
        try:
            h = Health.decode(payload)
        except CodecError:
            return
        self.latest[key[len(self.prefix):]] = {k: int(h.counters.get(k, 0)) for k in BRIDGE_LOSS}

    def snapshot(self) -> dict[str, dict[str, int]]:
        return {k: dict(v) for k, v in self.latest.items()}

    def since(self, then: dict[str, dict[str, int]]) -> dict[str, dict[str, int]]:
        """Per topic: what its bridge lost and dropped since `then` (a snapshot at the trial's start)."""
        out = {}
        zero = dict.fromkeys(BRIDGE_LOSS, 0)
        for sensor, now in self.latest.items():
            before = then.get(sensor, zero)  # a bridge first heard during the trial: all of it counts
            out[Topics.measured_cf(sensor)] = {
                "source_lost": max(0, now["lost"] - before["lost"]),
                "source_dropped": max(0, sum(now[k] - before[k] for k in BRIDGE_LOSS if k != "lost"))}
        return out


class CalibrationInForce:
    """The compensator's latest `compensator/status` (fsd.CompensatorStatus): the id of the artifact
    it uses, and the file holding exactly its bytes (attached to every trial)."""

    def __init__(self, status_class: type[Message] | None) -> None:
        self._cls = status_class  # None: this fsd has no compensator messages; nothing is noted
        self.calibration = ""
        self.artifact_path = ""

    def note(self, payload: bytes) -> None:
        if self._cls is None:
            return
        try:
            status = self._cls.decode(payload)
        except CodecError:
            return
        self.calibration = str(getattr(status, "calibration", ""))
        self.artifact_path = str(getattr(status, "artifact_path", ""))

    def artifact(self) -> tuple[str, bytes] | None:
        """(attachment name, bytes) of the artifact in force, None when there is none or its file is
        not readable here (the compensator runs on another host)."""
        if not self.artifact_path:
            return None
        p = Path(self.artifact_path)
        try:
            return f"calibration/{p.name}", p.read_bytes()
        except OSError:
            return None
