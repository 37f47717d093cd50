"""Work in slices: a generator that yields between slices of a few hundred µs and returns a result.

The compensator loads and checks a hot-reloaded artifact this way, one slice after each drill
sample, so the work never runs as one burst next to the live stream (docs/compensator.md). Everyone
else runs the same generator to the end with `drive`.
"""

from __future__ import annotations

from collections.abc import Generator
from typing import TypeVar

T = TypeVar("T")


def drive(steps: Generator[None, None, T]) -> T:
    """Run a generator of slices to the end; its return value (its exceptions propagate)."""
    while True:
        try:
            next(steps)
        except StopIteration as done:
            return done.value
