"""What a simulated protocol peer moves: a set of joints driven by velocity commands.

A peer decodes the device's frames into a joint-velocity command per joint (following the device's
own motion logic: velocity mode with an acceleration limit, a trapezoidal ramp, a halt...) and
advances a :class:`JointModel` to the current time. Two models:

* :class:`IntegratorJoints` -- the peer's own first-order joint model, exact in closed form:
  with command c and lag tau, v(t + h) = c + (v - c) e^(-h / tau) and
  q(t + h) = q + c h + (v - c) tau (1 - e^(-h / tau)); tau = 0 gives an ideal integrator.
* :class:`DeviceJoints` -- any hal joint-velocity device (for example the pybullet pan-tilt of
  ``sim.pantilt``). Its clock is advanced by the peer (a threaded peer pacing a lockstep world in
  real time), or by someone else: a lockstep peer runs inside the clock's callbacks while the
  world steps, and a world on a wall clock steps itself; the peer then only forwards commands.
"""

from __future__ import annotations

import logging
import math
import threading
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

from depthservo.hal.clock import Clock, SimClock
from depthservo.hal.errors import DepthServoError
from depthservo.hal.interfaces import JointVelocityDevice
from depthservo.hal.types import FloatArray

log = logging.getLogger(__name__)


@runtime_checkable
class JointModel(Protocol):
    """Joints that follow velocity commands; time ``t`` is the peer's time in seconds."""

    @property
    def dof(self) -> int: ...

    def advance_to(self, t: float) -> None:
        """Integrate the joints up to time ``t`` (never backwards)."""

    def positions(self) -> FloatArray: ...

    def velocities(self) -> FloatArray: ...

    def command(self, qd: FloatArray) -> None:
        """Set the joint-velocity command held until the next call."""


class IntegratorJoints:
    """First-order joint model integrated in closed form (see the module docstring)."""

    def __init__(self, q0: ArrayLike, lag_s: float = 0.0, t0: float = 0.0) -> None:
        self._q = np.array(q0, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(self._q)):
            raise ValueError("IntegratorJoints: q0 must be finite")
        if lag_s < 0 or not math.isfinite(lag_s):
            raise ValueError(f"IntegratorJoints: lag must be >= 0 s, got {lag_s}")
        self._v = np.zeros_like(self._q)
        self._c = np.zeros_like(self._q)
        self._tau = float(lag_s)
        self._t = float(t0)
        self._lock = threading.Lock()

    @property
    def dof(self) -> int:
        return int(self._q.shape[0])

    def advance_to(self, t: float) -> None:
        with self._lock:
            h = t - self._t
            if h <= 0:
                return
            if self._tau == 0.0:
                self._q = self._q + self._c * h
                self._v = self._c.copy()
            else:
                decay = math.exp(-h / self._tau)
                dv = self._v - self._c
                self._q = self._q + self._c * h + dv * self._tau * (1.0 - decay)
                self._v = self._c + dv * decay
            self._t = float(t)

    def positions(self) -> FloatArray:
        with self._lock:
            return self._q.copy()

    def velocities(self) -> FloatArray:
        with self._lock:
            return self._v.copy()

    def command(self, qd: FloatArray) -> None:
        c = np.asarray(qd, dtype=np.float64).reshape(-1)
        if c.shape != self._q.shape or not np.all(np.isfinite(c)):
            raise ValueError(f"IntegratorJoints: bad command {qd!r}")
        with self._lock:
            self._c = c.copy()

    def set_positions(self, q: ArrayLike) -> None:
        """Move the joints by hand (test setup, fault injection)."""
        with self._lock:
            self._q = np.array(q, dtype=np.float64).reshape(self._q.shape)


class DeviceJoints:
    """A hal joint-velocity device (a simulated one) as a peer's joints.

    Paced (a threaded peer, the device on a :class:`~depthservo.hal.clock.SimClock`):
    ``advance_to(t)`` calls ``clock.sleep_until(t0 + t)``: the simulator registered as the clock's
    stepper integrates its world (and polls its devices) up to that time. Following (the peer runs
    in lockstep inside the SimClock's callbacks, or the device is on a wall clock whose world steps
    itself): ``advance_to`` never moves the clock; it forwards the command. Commands go through the
    device's public ``set_joint_velocity`` so that its limits and watchdog apply as for any user.
    ``indices`` selects the device joints this peer drives (for example joints 5 and 6 of a
    6-DoF WAM + pan-tilt model for the pan-tilt modules); the others are commanded zero.
    Two peers driving different joints of one device pass ``share_with`` so that they share the
    command vector, the time origin and the lock around the simulator step. The command is sent
    when it changes and at least every ``refresh_s`` (below the device's watchdog timeout).
    """

    def __init__(
        self,
        device: JointVelocityDevice,
        clock: Clock | None = None,
        indices: list[int] | None = None,
        share_with: DeviceJoints | None = None,
        refresh_s: float = 0.02,
    ) -> None:
        self.device = device
        self.clock: Clock = clock if clock is not None else device.clock
        n = device.limits.dof
        self.indices = list(range(n)) if indices is None else list(indices)
        if share_with is not None:
            self._t0, self._cmd, self._lock = share_with._t0, share_with._cmd, share_with._lock
            self._shared_sent = share_with._shared_sent
        else:
            self._t0 = self.clock.now()
            self._cmd = np.zeros(n)
            self._lock = threading.RLock()
            self._shared_sent: list[tuple[FloatArray, float] | None] = [None]
        self.refresh_s = refresh_s
        self.command_errors = 0

    @property
    def _sent(self) -> tuple[FloatArray, float] | None:
        return self._shared_sent[0]

    @_sent.setter
    def _sent(self, value: tuple[FloatArray, float] | None) -> None:
        self._shared_sent[0] = value

    @property
    def dof(self) -> int:
        return len(self.indices)

    @property
    def following(self) -> bool:
        """True when someone else advances the device's clock (lockstep callbacks, a wall clock)."""
        clock = self.clock
        return not isinstance(clock, SimClock) or clock.in_callback

    def advance_to(self, t: float) -> None:
        target = self._t0 + t
        with self._lock:
            now = self.clock.now()
            following = self.following
            if target <= now and not following:
                return
            # send the command when it changed, and often enough for the device's own watchdog
            state = self._sent
            if state is None or not np.array_equal(state[0], self._cmd) or now - state[1] >= self.refresh_s:
                try:
                    self.device.set_joint_velocity(self._cmd.copy())
                except DepthServoError as exc:
                    self.command_errors += 1
                    log.debug("peer command refused by %s: %s", self.device.name, exc)
                self._sent = (self._cmd.copy(), now)
            if not following:
                self.clock.sleep_until(target)

    def positions(self) -> FloatArray:
        with self._lock:
            return np.asarray(self.device.joint_state().position, dtype=np.float64)[self.indices].copy()

    def velocities(self) -> FloatArray:
        with self._lock:
            return np.asarray(self.device.joint_state().velocity, dtype=np.float64)[self.indices].copy()

    def command(self, qd: FloatArray) -> None:
        with self._lock:
            self._cmd[self.indices] = np.asarray(qd, dtype=np.float64)
