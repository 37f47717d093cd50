"""Key expressions of a session and the MCAP topics they become: the only place that spells them.

Everything lives under `fsd/<session>/`, in the CRTK naming the robot's own software uses.
Control and status are always different keys so that access control can tell them apart. A key's
MCAP topic is the key without `fsd/<session>` (`Topics`, `Keys.topic`); `topic_schema(topic)` names
the message type each topic carries (a trial file records it with the channel).
"""

from __future__ import annotations

import re

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]*$")

SENSOR_NAMES = ("drill", "wrist", "phantom")


def check_name(kind: str, name: str) -> str:
    """A session, service or sensor name that is safe as one key-expression chunk."""
    if not _NAME.match(name):
        raise ValueError(f"{kind} name {name!r} must match {_NAME.pattern} (it becomes a key chunk)")
    return name


class Topics:
    """MCAP topics (and the key of each under `fsd/<session>`): `Topics.measured_cf("drill")` ->
    /drill/measured_cf. Also the recorder's file-only topics (clock samples, the foxglove.Log copy)."""

    MEASURED_JS = "/robot/measured_js"
    TIP = "/tip/measured_cf"
    TIP_ALARM = "/tip/alarm"
    TRIAL_EVENT = "/trial/event"
    SIM_TRUTH = "/sim/truth"
    RECORDER_CLOCK = "/recorder/clock"  # file only: the recorder's clock-offset exchanges
    TRIAL_LOG = "/trial/log"  # no Zenoh key: foxglove.Log copy of TRIAL_EVENT, in files and on `fsd foxglove`
    SENSORS = tuple(f"/{s}/measured_cf" for s in SENSOR_NAMES)
    # families, as topic prefixes
    HEALTH = "/health/"
    RECORDER = "/recorder/"  # the recorder's own topics
    TRIAL = "/trial/"  # trial events and their log copy

    @staticmethod
    def measured_cf(sensor: str) -> str:
        return f"/{sensor}/measured_cf"

    @staticmethod
    def health(service: str = "*", name: str = "*") -> str:
        return f"/health/{service}/{name}"

    @staticmethod
    def alive(service: str = "*", name: str = "*") -> str:
        return f"/alive/{service}/{name}"

    @staticmethod
    def clock(service: str = "*", name: str = "*") -> str:
        return f"/clock/{service}/{name}"

    @staticmethod
    def control(service: str) -> str:
        return f"/{service}/control"

    @staticmethod
    def status(service: str) -> str:
        return f"/{service}/status"


# the message type of each topic, by schema name (fsd_common.messages / the services' messages.py);
# exact topics first, then the families
_TOPIC_SCHEMAS = {
    Topics.TIP: "fsd.TipForce",
    Topics.TIP_ALARM: "fsd.TipAlarm",
    Topics.TRIAL_EVENT: "fsd.TrialEvent",
    Topics.SIM_TRUTH: "fsd.SimTruth",
    Topics.RECORDER_CLOCK: "fsd.ClockSample",
    Topics.TRIAL_LOG: "foxglove.Log",
    Topics.status("recorder"): "fsd.RecorderStatus",
    Topics.status("compensator"): "fsd.CompensatorStatus",
    Topics.status("sim"): "fsd.SimStatus",
}


def topic_schema(topic: str) -> str | None:
    """The schema name of the messages on `topic`, or None for a topic fsd does not know."""
    exact = _TOPIC_SCHEMAS.get(topic)
    if exact is not None:
        return exact
    if topic.endswith("/measured_cf"):  # every Net F/T sensor, whatever the session names it
        return "fsd.WrenchSample"
    if topic.endswith("/measured_js"):
        return "fsd.JointState"
    if topic.startswith(Topics.HEALTH):
        return "fsd.Health"
    return None


class Keys:
    """Key expressions of one session; `Keys("lab1").measured_cf("drill")` -> fsd/lab1/drill/measured_cf."""

    def __init__(self, session: str) -> None:
        self.session = check_name("session", session)
        self.prefix = f"fsd/{session}"

    def measured_cf(self, sensor: str) -> str:
        return self.prefix + Topics.measured_cf(sensor)

    @property
    def measured_js(self) -> str:
        return self.prefix + Topics.MEASURED_JS

    def health(self, service: str = "*", name: str = "*") -> str:
        return self.prefix + Topics.health(service, name)

    def alive(self, service: str = "*", name: str = "*") -> str:
        return self.prefix + Topics.alive(service, name)

    def clock(self, service: str = "*", name: str = "*") -> str:
        return self.prefix + Topics.clock(service, name)

    def control(self, service: str) -> str:
        return self.prefix + Topics.control(service)

    def status(self, service: str) -> str:
        return self.prefix + Topics.status(service)

    @property
    def trial_event(self) -> str:
        return self.prefix + Topics.TRIAL_EVENT

    @property
    def sim_truth(self) -> str:
        return self.prefix + Topics.SIM_TRUTH

    @property
    def tip(self) -> str:
        return self.prefix + Topics.TIP

    @property
    def tip_alarm(self) -> str:
        return self.prefix + Topics.TIP_ALARM

    @property
    def all(self) -> str:
        return f"{self.prefix}/**"

    def topic(self, key: str) -> str:
        """The MCAP topic of a key: the key without the fsd/<session> prefix, e.g. /drill/measured_cf."""
        key = str(key)
        if not key.startswith(self.prefix + "/"):
            raise ValueError(f"{key!r} is not a key of session {self.session!r}")
        return key[len(self.prefix) :]
