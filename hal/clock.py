"""Clocks: lockstep simulated time for tests and benchmarks, wall time for real hardware.

Library code never calls ``time.sleep``; it asks its clock for the time, and only the real-time
loop (``WallClock.sleep_until``) waits.

A :class:`SimClock` can also run callbacks at simulated times (:meth:`SimClock.call_at`,
:meth:`SimClock.call_every`): whatever advances the clock fires them, in time order, as time
passes their due time. This is how periodic device I/O (the CAN drivers' cycles, their simulated
peers) runs in lockstep with a simulated world, without threads and without wall-clock waits.
"""

from __future__ import annotations

import heapq
import itertools
import threading
import time
from collections.abc import Callable
from typing import Protocol, runtime_checkable


@runtime_checkable
class Clock(Protocol):
    """Source of time in seconds (monotonic)."""

    def now(self) -> float: ...

    def sleep_until(self, t: float) -> None:
        """Wait until ``now() >= t``: a no-op for simulated time that callers advance themselves."""


class Timer:
    """A callback scheduled on a :class:`SimClock` (one-shot or periodic); ``cancel()`` removes it."""

    __slots__ = ("_cancelled", "_first", "_n", "callback", "due", "period")

    def __init__(self, due: float, callback: Callable[[], None], period: float | None) -> None:
        self.callback = callback
        self.due = float(due)
        self.period = period
        self._first = self.due
        self._n = 0
        self._cancelled = False

    def cancel(self) -> None:
        """Never fire again (safe to call twice, also from inside a callback)."""
        self._cancelled = True

    @property
    def active(self) -> bool:
        """False once cancelled or, for a one-shot timer, once fired."""
        return not self._cancelled

    def _reschedule(self) -> bool:
        """Next due time of a periodic timer on the grid first + n period (no drift); False if done."""
        if self.period is None or self._cancelled:
            self._cancelled = True
            return False
        self._n += 1
        self.due = self._first + self._n * self.period
        return True


class SimClock:
    """Lockstep simulated time, advanced explicitly by whoever steps the simulation.

    A simulator registers itself with :meth:`set_stepper`; ``sleep_until(t)`` then calls
    ``stepper(t)``, which integrates the world up to ``t`` (calling :meth:`set` at each sub-step
    so that devices polled in between see the current time). Without a stepper time just jumps.

    Scheduled callbacks (:meth:`call_at`, :meth:`call_every`) fire whenever time moves forward
    (``set``, ``advance``, ``sleep_until``) past their due time, in order of due time (ties in the
    order they were scheduled); while a callback runs, ``now()`` is its due time (clamped to the
    interval being crossed) and :attr:`in_callback` is True. ``sleep_until(now())`` fires what is
    due at the current instant without moving time. A callback must not move the clock forward
    (that raises RuntimeError); it may schedule or cancel callbacks, including at the current
    instant (they run in the same pass). A callback's exception propagates to whoever advanced
    the clock; a periodic timer stays scheduled.
    """

    def __init__(self, start: float = 0.0) -> None:
        self._t = float(start)
        self._stepper: Callable[[float], None] | None = None
        self._heap: list[tuple[float, int, Timer]] = []
        self._seq = itertools.count()
        self._lock = threading.Lock()
        self._firing_thread: int | None = None

    def set_stepper(self, stepper: Callable[[float], None] | None) -> None:
        """Register the function that advances the simulated world to a given time."""
        self._stepper = stepper

    def now(self) -> float:
        return self._t

    @property
    def in_callback(self) -> bool:
        """True inside a scheduled callback (in its thread): time is being advanced by someone else."""
        return self._firing_thread == threading.get_ident()

    # -- scheduling ------------------------------------------------------------------------
    def call_at(self, t: float, callback: Callable[[], None]) -> Timer:
        """Run ``callback`` once when time reaches ``t`` (at the next advance if ``t <= now()``)."""
        return self._push(Timer(t, callback, None))

    def call_every(self, period: float, callback: Callable[[], None], first: float | None = None) -> Timer:
        """Run ``callback`` at ``first`` (default ``now() + period``) and every ``period`` after it."""
        if not period > 0:
            raise ValueError(f"SimClock.call_every: period must be > 0 s, got {period}")
        return self._push(Timer(self._t + period if first is None else first, callback, float(period)))

    def _push(self, timer: Timer) -> Timer:
        with self._lock:
            heapq.heappush(self._heap, (timer.due, next(self._seq), timer))
        return timer

    @property
    def pending(self) -> int:
        """Number of scheduled, not cancelled callbacks."""
        with self._lock:
            return sum(1 for _, _, timer in self._heap if timer.active)

    # -- advancing -------------------------------------------------------------------------
    def advance(self, dt: float) -> float:
        if dt < 0:
            raise ValueError(f"SimClock.advance: dt must be >= 0, got {dt}")
        self._advance_to(self._t + dt)
        return self._t

    def set(self, t: float) -> None:
        if t < self._t:
            raise ValueError(f"SimClock.set: time cannot go back ({t} < {self._t})")
        self._advance_to(float(t))

    def sleep_until(self, t: float) -> None:
        if t > self._t:
            if self.in_callback:
                raise RuntimeError(
                    "SimClock: a scheduled callback cannot advance the clock "
                    f"(sleep_until({t}) at {self._t}); it runs while someone else advances it"
                )
            if self._stepper is not None:
                self._advance_to(self._t)  # what is due now runs before the world moves on
                self._stepper(t)
        self._advance_to(max(self._t, float(t)))

    def _advance_to(self, t: float) -> None:
        """Fire every callback due up to ``t`` (in order, at its due time), then set time to ``t``.

        Nothing due (no callback scheduled): time just moves, from any thread, as it always did.
        Callbacks fire in the thread that advances the clock; another thread advancing it at the
        same moment only moves time (lockstep is single-threaded by design).
        """
        me = threading.get_ident()
        if self._firing_thread == me:
            if t > self._t:
                raise RuntimeError(
                    f"SimClock: a scheduled callback cannot advance the clock (to {t} at {self._t})"
                )
            return  # the pass in progress fires whatever becomes due
        eps = 1e-9 * max(1.0, abs(t))
        with self._lock:
            fire = self._firing_thread is None and bool(self._heap) and self._heap[0][0] <= t + eps
            if fire:
                self._firing_thread = me
        if fire:
            try:
                while True:
                    with self._lock:
                        if not self._heap or self._heap[0][0] > t + eps:
                            break
                        due, _, timer = heapq.heappop(self._heap)
                        if not timer.active:
                            continue
                        if timer._reschedule():  # periodic: back on the heap before it runs
                            heapq.heappush(self._heap, (timer.due, next(self._seq), timer))
                    self._t = max(self._t, min(due, t))
                    timer.callback()
            finally:
                self._firing_thread = None
        self._t = max(self._t, t)


class WallClock:
    """Monotonic wall time for real hardware and interactive runs."""

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t: float) -> None:
        delay = t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
