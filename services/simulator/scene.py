"""The simulated world: one clock for every simulated box and the robot controller.

`ConstantScene` is the backbone's stand-in: a constant wrench per sensor and a fixed pose; the
simulated boxes add count noise and quantisation. The rig physics (issue 3) replaces it with a
scene that models the drill, the hand, the cables and the phantom.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from fsd_common.robot_udp import JOINT_NAMES

Wrench = tuple[float, float, float, float, float, float]


class ConstantScene:
    def __init__(self, wrenches: dict[str, Wrench] | None = None, pose: dict[str, float] | None = None,
                 clock: Callable[[], int] = time.time_ns) -> None:
        self.wrenches = dict(wrenches or {})
        self.pose = {n: 0.0 for n in JOINT_NAMES} | dict(pose or {})
        self.enabled = True
        self._clock = clock
        self.records: dict[str, int] = {}

    def now_ns(self) -> int:
        return self._clock()

    def wrench(self, sensor: str, t_ns: int) -> Wrench:
        return self.wrenches.get(sensor, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0))

    def robot_state(self, t_ns: int) -> tuple[bool, tuple[float, ...], tuple[float, ...]]:
        return self.enabled, tuple(self.pose[n] for n in JOINT_NAMES), tuple(0.0 for _ in JOINT_NAMES)

    def on_record(self, sensor: str, rdt_seq: int, ft_seq: int, t_ns: int) -> None:
        self.records[sensor] = self.records.get(sensor, 0) + 1
