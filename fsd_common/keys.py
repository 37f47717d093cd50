"""Key expressions of a session: the only place that spells them.

Everything lives under `fsd/<session>/`, in the CRTK naming the robot's own software uses.
Control and status are always different keys so that access control can tell them apart.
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


class Keys:
    """Key expressions of one session; `Keys("lab1").measured_cf("drill")` -> fsd/lab1/drill/measured_cf."""

    def __init__(self, session: str) -> None:
        self.session = check_name("session", session)
        self.prefix = f"fsd/{session}"

    def measured_cf(self, sensor: str) -> str:
        return f"{self.prefix}/{sensor}/measured_cf"

    @property
    def measured_js(self) -> str:
        return f"{self.prefix}/robot/measured_js"

    def health(self, service: str = "*", name: str = "*") -> str:
        return f"{self.prefix}/health/{service}/{name}"

    def alive(self, service: str = "*", name: str = "*") -> str:
        return f"{self.prefix}/alive/{service}/{name}"

    def clock(self, service: str = "*", name: str = "*") -> str:
        return f"{self.prefix}/clock/{service}/{name}"

    def control(self, service: str) -> str:
        return f"{self.prefix}/{service}/control"

    def status(self, service: str) -> str:
        return f"{self.prefix}/{service}/status"

    @property
    def trial_event(self) -> str:
        return f"{self.prefix}/trial/event"

    @property
    def sim_truth(self) -> str:
        return f"{self.prefix}/sim/truth"

    @property
    def tip(self) -> str:
        return f"{self.prefix}/tip/measured_cf"

    @property
    def tip_alarm(self) -> str:
        return f"{self.prefix}/tip/alarm"

    @property
    def all(self) -> str:
        return f"{self.prefix}/**"

    def topic(self, key: str) -> str:
        """The MCAP topic of a key: the key without the fsd/<session> prefix, e.g. /drill/measured_cf."""
        key = str(key)
        if not key.startswith(self.prefix + "/"):
            raise ValueError(f"{key!r} is not a key of session {self.session!r}")
        return key[len(self.prefix) :]
