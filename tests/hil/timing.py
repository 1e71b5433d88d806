"""Timing of the hardware-in-the-loop tests: lockstep (simulated time) or wall time (threads).

:class:`Timing` runs a CAN test in either. In lockstep the drivers and the simulated peers run on
one :class:`SimClock` (no thread: the test advances the clock, and with it the drivers' I/O
cycles, the peers and a pybullet world when the clock is a rig's), so a test is deterministic and
costs no wall-clock wait. In wall time the drivers' I/O threads and the peers' threads run as on
real hardware: every wait is on a condition with a generous deadline, never a fixed sleep
followed by a tolerance check, and a rate is measured in the device's own clock
(:func:`own_time_rate`), never against the wall clock.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from depthservo.hal.clock import SimClock
from depthservo.sim_backends.peers.can_runner import CanPeer, CanPeerRunner

#: Deadline of condition waits in wall time (s): generous, a loaded 2-core machine stalls threads.
WALL_DEADLINE_S = 10.0


class Timing:
    """Lets time pass for a test: on a SimClock (lockstep) or on the wall clock (``clock=None``)."""

    def __init__(self, clock: SimClock | None = None) -> None:
        self.clock = clock

    @classmethod
    def lockstep(cls, clock: SimClock | None = None) -> Timing:
        return cls(clock if clock is not None else SimClock())

    @property
    def is_lockstep(self) -> bool:
        return self.clock is not None

    def __repr__(self) -> str:
        return "lockstep" if self.is_lockstep else "wall"

    def now(self) -> float:
        return self.clock.now() if self.clock is not None else time.monotonic()

    def sleep(self, dt: float) -> None:
        """Let ``dt`` seconds pass (simulated: the clock steps; wall: a real sleep)."""
        if self.clock is not None:
            self.clock.sleep_until(self.clock.now() + dt)
        else:
            time.sleep(dt)

    def wait(self, pred: Callable[[], Any], timeout: float | None = None, step: float = 0.002) -> bool:
        """Let time pass until ``pred()`` holds; False after ``timeout`` (default: simulated 5 s,
        wall :data:`WALL_DEADLINE_S`)."""
        limit = timeout if timeout is not None else (5.0 if self.is_lockstep else WALL_DEADLINE_S)
        deadline = self.now() + limit
        while self.now() < deadline:
            if pred():
                return True
            self.sleep(step)
        return bool(pred())

    def repeat(self, seconds: float, action: Callable[[], Any], step: float = 0.01) -> None:
        """Call ``action()`` every ``step`` for ``seconds`` (of this timing's time)."""
        t_end = self.now() + seconds
        while self.now() < t_end:
            action()
            self.sleep(step)

    def runner(self, peer: CanPeer, channel: str, **kw: Any) -> CanPeerRunner:
        """A (not started) runner of ``peer`` on the virtual bus ``channel``, on this timing."""
        return CanPeerRunner(peer, "virtual", channel, clock=self.clock, **kw)


def own_time_rate(times: list[float], values: list[Any], min_interval: float = 0.04) -> np.ndarray:
    """The rate of ``values`` sampled at ``times`` of the device's own clock (the time it moves
    in): the median of the finite differences over intervals of at least ``min_interval`` s,
    robust to a stall of the machine that made a watchdog stop the device for a moment."""
    rates = []
    i = 0
    for j in range(1, len(times)):
        if times[j] - times[i] >= min_interval:
            rates.append((np.asarray(values[j]) - np.asarray(values[i])) / (times[j] - times[i]))
            i = j
    assert len(rates) >= 5, f"too few samples in the device's time ({len(rates)} intervals)"
    return np.asarray(np.median(np.array(rates), axis=0))
