"""Clocks: lockstep simulated time for tests and benchmarks, wall time for real hardware.

Library code never calls ``time.sleep``; it asks its clock for the time, and only the real-time
loop (``WallClock.sleep_until``) waits.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol, runtime_checkable


@runtime_checkable
class Clock(Protocol):
    """Source of time in seconds (monotonic)."""

    def now(self) -> float: ...

    def sleep_until(self, t: float) -> None:
        """Wait until ``now() >= t``: a no-op for simulated time that callers advance themselves."""


class SimClock:
    """Lockstep simulated time, advanced explicitly by whoever steps the simulation.

    A simulator registers itself with :meth:`set_stepper`; ``sleep_until(t)`` then calls
    ``stepper(t)``, which integrates the world up to ``t`` (calling :meth:`set` at each sub-step
    so that devices polled in between see the current time). Without a stepper time just jumps.
    """

    def __init__(self, start: float = 0.0) -> None:
        self._t = float(start)
        self._stepper: Callable[[float], None] | None = None

    def set_stepper(self, stepper: Callable[[float], None] | None) -> None:
        """Register the function that advances the simulated world to a given time."""
        self._stepper = stepper

    def now(self) -> float:
        return self._t

    def advance(self, dt: float) -> float:
        if dt < 0:
            raise ValueError(f"SimClock.advance: dt must be >= 0, got {dt}")
        self._t += dt
        return self._t

    def set(self, t: float) -> None:
        if t < self._t:
            raise ValueError(f"SimClock.set: time cannot go back ({t} < {self._t})")
        self._t = float(t)

    def sleep_until(self, t: float) -> None:
        if t > self._t:
            if self._stepper is not None:
                self._stepper(t)
            self._t = max(self._t, float(t))


class WallClock:
    """Monotonic wall time for real hardware and interactive runs."""

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t: float) -> None:
        delay = t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
