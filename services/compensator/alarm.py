"""The force-limit state machine: ok / warn / limit / stale with hysteresis."""

from __future__ import annotations

from collections.abc import Sequence

OK = "ok"
WARN = "warn"
LIMIT = "limit"
STALE = "stale"
STATES = (OK, WARN, LIMIT, STALE)

# a tip sample with one of these flags cannot vouch for its force: the alarm says stale
UNTRUSTED = frozenset({"stale", "no-calibration"})


class ForceAlarm:
    """Raises warn at `warn_n` and limit at `limit_n` (or on sensor overload); a raised state is left
    only when the magnitude falls `hysteresis_n` below its level, so noise near a level does not
    chatter. A sample flagged stale or no-calibration makes the state stale (it cannot be trusted)."""

    def __init__(self, warn_n: float, limit_n: float, hysteresis_n: float) -> None:
        if limit_n < warn_n:
            raise ValueError("limit level below warning level")
        self.warn_n = warn_n
        self.limit_n = limit_n
        self.hysteresis_n = hysteresis_n
        self.state = STALE
        self.magnitude = 0.0
        self.flags: tuple[str, ...] = ()

    def update(self, magnitude: float, flags: Sequence[str] = ()) -> str:
        self.magnitude = magnitude
        self.flags = tuple(flags)
        if UNTRUSTED.intersection(flags):
            self.state = STALE
            return STALE
        if "overload" in flags or magnitude >= self.limit_n:
            self.state = LIMIT
            return LIMIT
        h = self.hysteresis_n
        st = self.state
        if st == LIMIT and magnitude >= self.limit_n - h:
            new = LIMIT
        elif magnitude >= self.warn_n or (st in (WARN, LIMIT) and magnitude >= self.warn_n - h):
            new = WARN
        else:
            new = OK
        self.state = new
        return new
