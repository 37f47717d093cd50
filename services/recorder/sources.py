"""What the recorder learns from other services' messages for its trials: each Net F/T bridge's
own loss counters (losses before the wire) and the calibration the compensator has in force."""

from __future__ import annotations

import logging
import os
import stat
from pathlib import Path

from fsd_common.calibration.artifact import MAX_BYTES, SUFFIX
from fsd_common.errors import CodecError
from fsd_common.keys import Topics
from fsd_common.messages import Health, Message

BRIDGE_LOSS = ("lost", "suspect", "implausible", "malformed")  # netft-bridge counters a trial reports
log = logging.getLogger(__name__)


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
        not readable here (the compensator runs on another host).

        The path comes off the network, so only what the compensator writes is read: a regular file
        `history/<calibration id>.fsdcal` of at most the loader's MAX_BYTES, opened without following
        a symlink and without blocking (a FIFO or a device named there would stall or flood the
        recorder's main loop; any other file would be copied into every trial)."""
        if not self.artifact_path:
            return None
        p = Path(self.artifact_path)
        if p.name != f"{self.calibration}{SUFFIX}" or not self.calibration or p.parent.name != "history":
            log.warning("recorder: not attaching %r: not history/<%s>%s", self.artifact_path, self.calibration, SUFFIX)
            return None
        try:
            with open(os.open(p, os.O_RDONLY | os.O_NONBLOCK | os.O_NOFOLLOW), "rb") as f:
                st = os.fstat(f.fileno())
                if not stat.S_ISREG(st.st_mode) or st.st_size > MAX_BYTES:
                    log.warning("recorder: not attaching %s: not a regular file of at most %d bytes", p, MAX_BYTES)
                    return None
                data = f.read(MAX_BYTES + 1)
        except OSError:
            return None
        return None if len(data) > MAX_BYTES else (f"calibration/{p.name}", data)
