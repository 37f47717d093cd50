"""What the recorder adds to a file so other tools read it right: which clock each channel's stamps
are on (channel metadata, read by `fsd_common.timebase`), and the trial events as `foxglove.Log`
so Foxglove's Log panel shows them."""

from __future__ import annotations

from typing import Any

from fsd_common.config import SessionConfig
from fsd_common.keys import Topics
from fsd_common.messages import JointState, Message, SimTruth, TipForce, TrialEvent, WrenchSample

LOG_TOPIC = Topics.TRIAL_LOG
LOG_SCHEMA_NAME = "foxglove.Log"
# foxglove.Log as Foxglove's JSON schema defines it (foxglove-sdk schemas/jsonschema/Log.json)
LOG_SCHEMA: dict[str, Any] = {
    "title": "foxglove.Log", "description": "A log message", "type": "object",
    "properties": {
        "timestamp": {"type": "object", "title": "time", "description": "Timestamp of log message",
                      "properties": {"sec": {"type": "integer", "minimum": 0},
                                     "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}},
        "level": {"title": "foxglove.LogLevel", "description": "Log level",
                  "oneOf": [{"title": n, "const": i} for i, n in
                            enumerate(("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"))]},
        "message": {"type": "string", "description": "Log message"},
        "name": {"type": "string", "description": "Process or node name"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
    },
}
INFO, WARNING = 2, 3
_WARN_EVENTS = {"gaps", "stopped-disk", "incomplete", "aborted"}


def foxglove_log(ev: TrialEvent) -> dict[str, Any]:
    """A trial event as a foxglove.Log payload: `start egg-point [notes]`, named after the trial."""
    text = f"{ev.event} {ev.label}" + (f": {ev.text}" if ev.text else "")
    return {"timestamp": {"sec": ev.stamp // 1_000_000_000, "nsec": ev.stamp % 1_000_000_000},
            "level": WARNING if ev.event in _WARN_EVENTS else INFO, "message": text,
            "name": ev.trial or "recorder", "file": "", "line": 0}


def channel_metadata(cfg: SessionConfig, topic: str, cls: type[Message]) -> dict[str, str]:
    """`stamp_clock` (the `service/name` whose clock the stamps are on, "" = the recorder's) and
    `stamp` (what the stamp is) of a recorded channel."""
    parts = topic.strip("/").split("/")
    clock, what = "", "sender's time"
    if cls is WrenchSample and len(parts) == 2:
        clock, what = f"netft-bridge/{parts[0]}", "host receive time; ft_seq is the box's 7000 Hz sample counter"
    elif cls is TipForce:
        comp = cfg.section("compensator") or {}
        clock = f"netft-bridge/{comp.get('drill_sensor') or 'drill'}"
        what = "stamp of the drill record it was computed from (seq = that record's seq)"
    elif cls is JointState:
        clock, what = "robot-bridge/robot-bridge", "acquisition time given by the robot bridge"
    elif cls is SimTruth:
        clock, what = "simulator/simulator", "simulated acquisition time"
    elif topic.startswith(Topics.HEALTH) and len(parts) == 3:
        clock = f"{parts[1]}/{parts[2]}"
    elif topic == Topics.TIP_ALARM:
        clock, what = "compensator/compensator", "the compensator's time of the alarm state"
    elif len(parts) == 2 and parts[1] == "status":  # /<service>/status from that service's instance
        service = {"sim": "simulator"}.get(parts[0], parts[0])
        clock = f"{service}/{service}"
    elif cls is TrialEvent:
        what = "recorder time of the event"
    return {"stamp_clock": clock, "stamp": what}
