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
# the hand wrench is outside the hand-force model's training domain: a force above warn may be real
# or the leakage fallback's error, so it is neither ok nor limit but stale (docs/compensator.md)
UNVOUCHED_ABOVE_WARN = "hand-outside-domain"


class ForceAlarm:
    """Raises warn at `warn_n` and limit at `limit_n` (or on sensor overload); a raised state is left
    only when the magnitude falls `hysteresis_n` below its level, so noise near a level does not
    chatter. A sample flagged stale or no-calibration makes the state stale (it cannot be trusted),
    and so does one above warn whose hand wrench is outside the hand-force model's domain (the force
    may be real or the fallback's error: not ok, and not a limit the approach would trip)."""

    def __init__(self, warn_n: float, limit_n: float, hysteresis_n: float) -> None:
        if limit_n < warn_n:
            raise ValueError("limit level below warning level")
        if not 0.0 <= hysteresis_n < warn_n:  # at >= warn_n a raised state could never clear
            raise ValueError(f"hysteresis {hysteresis_n:g} N must be at least 0 and below the warning level "
                             f"{warn_n:g} N")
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
        if "overload" in flags:  # a clipped reading can hide any force: as bad as it gets
            self.state = LIMIT
            return LIMIT
        if UNVOUCHED_ABOVE_WARN in flags and magnitude >= self.warn_n:
            self.state = STALE
            return STALE
        if magnitude >= self.limit_n:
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
