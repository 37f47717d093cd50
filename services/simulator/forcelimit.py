"""Force-limited drilling (the paper's future work): the simulated controller's virtual wall.

The compensator sends the tip force and its alarm state to the controller (fsd_common/robot_udp.py,
the feedback datagram). With a `ForceLimit` in force the controller scales its admittance velocity
along the tool axis by `scale(|F|)`: 1 below `warn_n`, a linear ramp to 0 at `limit_n`, 0 above;
`stale`, `limit` (the compensator's own, e.g. an overload) or no feedback for `silence_s` make it
hold still (`decide`). The force it acts on is the newest tip extrapolated over its age
(`ForcePredictor`): the datagram carries the drill sample's time, and a tip that waited ~30 ms for
its robot states (`compensator.pose_wait_s`) is a force 30 ms old, 0.1 N too low at the egg's
3 N/s of rise. The scene turns the scale into physics (services/simulator/scene.py,
docs/simulator.md "Force-limited drilling").
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

SILENCE_S = 0.05  # no feedback for this long = silence: hold still (5 periods of a 100 Hz tip stream)
STIFFNESS_N_M = 2000.0  # the specimen's contact stiffness: how far a held-back tool stays off (0.25 N: 0.125 mm)


@dataclass(frozen=True)
class ForceLimit:
    """The wall's levels (N); None = the levels in each feedback datagram (the compensator's)."""

    limit_n: float | None = None
    warn_n: float | None = None
    silence_s: float = SILENCE_S
    predict: bool = True  # act on the force extrapolated over its age (ForcePredictor), not the newest

    @classmethod
    def from_options(cls, o: Any) -> ForceLimit | None:
        """A `force_limit` option: false/None (off), true (on, the compensator's levels), or a map
        {limit_n, warn_n, silence_s} (each optional). Raises ValueError naming the problem."""
        if o is None or o is False:
            return None
        if o is True:
            return cls()
        if not isinstance(o, Mapping):
            raise ValueError("force_limit must be true, false or a map {limit_n, warn_n, silence_s}")
        unknown = sorted(set(o) - {"limit_n", "warn_n", "silence_s", "enabled", "predict"}, key=str)
        if unknown:
            raise ValueError(f"force_limit: unknown key(s) {unknown} (known: enabled, limit_n, warn_n, silence_s, "
                             "predict)")
        if not isinstance(o.get("predict", True), bool):
            raise ValueError("force_limit.predict must be true or false")
        if o.get("enabled", True) is False:
            return None

        def num(key: str, lo: float, hi: float) -> float | None:
            v = o.get(key)
            if v is None:
                return None
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo < v <= hi:
                raise ValueError(f"force_limit.{key} must be a number in ({lo:g}, {hi:g}], got {v!r}")
            return float(v)

        limit, warn = num("limit_n", 0.0, 1000.0), num("warn_n", 0.0, 1000.0)
        if limit is not None and warn is None:
            warn = 0.6 * limit
        if warn is not None and limit is None:
            raise ValueError("force_limit: warn_n without limit_n")
        if limit is not None and warn is not None and warn >= limit:
            raise ValueError(f"force_limit: warn_n ({warn:g} N) must be below limit_n ({limit:g} N)")
        return cls(limit, warn, num("silence_s", 0.0, 10.0) or SILENCE_S, bool(o.get("predict", True)))


def ramp(magnitude: float, warn_n: float, limit_n: float) -> float:
    """The admittance scale along the tool axis: 1 below warn, linear to 0 at limit, 0 above."""
    if magnitude <= warn_n:
        return 1.0
    if magnitude >= limit_n or limit_n <= warn_n:
        return 0.0
    return (limit_n - magnitude) / (limit_n - warn_n)


def decide(limit: ForceLimit, state: str | None, magnitude: float, warn_n: float, limit_n: float,
           age_s: float) -> tuple[float, bool]:
    """(scale, hold) from the newest feedback (`state` None: none yet; `age_s` since it came)."""
    if state is None or state == "stale" or age_s > limit.silence_s:
        return 0.0, True
    if state == "limit":  # the compensator's own limit, or an overload (a clipped reading hides any force)
        return 0.0, False
    lim = limit.limit_n if limit.limit_n is not None else limit_n
    warn = limit.warn_n if limit.warn_n is not None else warn_n
    return ramp(magnitude, warn, lim), False


class ForcePredictor:
    """The tip force now, from tips that are some ms old: the newest magnitude plus the least-squares
    slope of the tips of the last `window_s` (by their drill-sample stamps) times the newest tip's
    age, at most `horizon_s` of it, and never less than the newest magnitude (a falling force is not
    trusted to have fallen). Fewer than three tips in the window: the newest magnitude."""

    def __init__(self, window_s: float = 0.05, horizon_s: float = 0.15) -> None:
        self.window_ns = int(window_s * 1e9)
        self.horizon_s = horizon_s
        self._tips: deque[tuple[int, float]] = deque()

    def add(self, stamp_ns: int, magnitude: float) -> None:
        if self._tips and stamp_ns <= self._tips[-1][0]:  # a repeat (keepalive) or out of order
            return
        self._tips.append((stamp_ns, magnitude))
        while self._tips[0][0] < stamp_ns - self.window_ns:
            self._tips.popleft()

    def predict(self, now_ns: int) -> float:
        if not self._tips:
            return 0.0
        t1, m1 = self._tips[-1]
        n = len(self._tips)
        if n < 3:
            return m1
        xs = [(t - t1) / 1e9 for t, _ in self._tips]
        mx, my = sum(xs) / n, sum(m for _, m in self._tips) / n
        sxx = sum((x - mx) ** 2 for x in xs)
        if sxx <= 0:
            return m1
        slope = sum((x - mx) * (m - my) for x, (_, m) in zip(xs, self._tips, strict=True)) / sxx
        age = min(max((now_ns - t1) / 1e9, 0.0), self.horizon_s)
        return max(m1, m1 + slope * age)
