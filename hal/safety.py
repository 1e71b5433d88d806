"""Safety layer, applied once at the interface for every backend.

- Commands must be finite and of the right shape, otherwise :class:`CommandRejected` and the
  device is held still.
- Velocity limits scale a command vector by **one** factor so that its direction is kept:
  ``v' = v * min(1, v_max / |v|)`` for a Cartesian twist (linear and angular parts share the
  factor), ``qd' = qd * min_i(1, qd_max_i / |qd_i|)`` for joints.
- Joint position limits: a joint may not move further past its limit than it can brake from.
- Acceleration limits: the change of command per control period is limited, again by one factor;
  a command from rest may change as much as one watchdog window allows, and two commands at the
  same instant cannot change the command at all (no bypass by repetition).
- A watchdog stops a velocity-commanded device when no command arrives within its timeout.
- A latched emergency stop that only an explicit reset clears.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from depthservo.hal.clock import Clock
from depthservo.hal.errors import CommandRejected
from depthservo.hal.types import FloatArray

DEFAULT_WATCHDOG_TIMEOUT_S = 0.1


def _is_number(x: object) -> bool:
    """A real number: int, float or a numpy integer/floating scalar; never a bool or a string."""
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


def _numeric_vector(device: str, what: str, value: object) -> FloatArray:
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "iuf":
            raise CommandRejected(device, f"{what}: array of {value.dtype} is not numeric; device held still")
        items: list[object] = value.ravel().tolist()
        shape: tuple[int, ...] = value.shape
    elif isinstance(value, (list, tuple)):
        items, shape = list(value), (len(value),)
    else:
        raise CommandRejected(
            device, f"{what}: expected a sequence of numbers, got {type(value).__name__}; device held still"
        )
    bad = [x for x in items if not _is_number(x)]
    if bad:
        raise CommandRejected(device, f"{what}: not a number: {bad[0]!r}; device held still")
    try:
        return np.array([float(x) for x in items], dtype=np.float64).reshape(shape)  # type: ignore[arg-type]
    except OverflowError:
        raise CommandRejected(
            device, f"{what}: a value is too large for a float; device held still"
        ) from None


def validated_scalar(device: str, what: str, value: object, minimum: float = 0.0) -> float:
    """A finite real number above ``minimum`` (exclusive), or :class:`CommandRejected`."""
    if not _is_number(value):
        raise CommandRejected(device, f"{what}: not a number: {value!r}; device held still")
    try:
        x = float(value)  # type: ignore[arg-type]
    except OverflowError:
        raise CommandRejected(device, f"{what}: too large for a float; device held still") from None
    if not math.isfinite(x) or x <= minimum:
        raise CommandRejected(device, f"{what}: must be a finite number > {minimum:g}, got {value!r}")
    return x


def validated_command(device: str, what: str, value: object, size: int) -> FloatArray:
    """Return ``value`` as a float64 vector of ``size`` or raise :class:`CommandRejected`.

    Only real numbers pass (ints, floats, numpy numbers): strings ("0.1"), booleans, objects and
    values beyond the float range are refused like NaN and infinities.
    """
    vec = _numeric_vector(device, what, value)
    if vec.shape != (size,):
        raise CommandRejected(device, f"{what}: shape {vec.shape}, expected ({size},)")
    if not np.all(np.isfinite(vec)):
        raise CommandRejected(device, f"{what}: contains NaN or infinity; device held still")
    return vec


def uniform_scale(values: FloatArray, maxima: FloatArray) -> float:
    """Largest factor s <= 1 such that |s * values_i| <= maxima_i for every i."""
    mags = np.abs(values)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratios = np.where(mags > maxima, maxima / np.where(mags > 0, mags, 1.0), 1.0)
    return float(min(1.0, ratios.min(initial=1.0)))


@dataclass(frozen=True)
class CartesianLimits:
    """Speed limits of a twist: linear (m/s) and angular (rad/s) norms."""

    linear_speed: float = 0.2
    angular_speed: float = 0.7

    def scale_twist(self, twist: FloatArray) -> tuple[FloatArray, float]:
        """Scale a 6-vector twist by one factor so that |v| <= linear and |w| <= angular."""
        v, w = np.linalg.norm(twist[:3]), np.linalg.norm(twist[3:])
        factor = 1.0
        if v > self.linear_speed:
            factor = min(factor, self.linear_speed / v)
        if w > self.angular_speed:
            factor = min(factor, self.angular_speed / w)
        return twist * factor, factor


@dataclass(frozen=True)
class JointLimits:
    """Per-joint position (rad), velocity (rad/s) and acceleration (rad/s^2) limits."""

    q_min: FloatArray
    q_max: FloatArray
    qd_max: FloatArray
    qdd_max: FloatArray | None = None

    def __post_init__(self) -> None:
        for name in ("q_min", "q_max", "qd_max"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=np.float64))
        if self.qdd_max is not None:
            object.__setattr__(self, "qdd_max", np.asarray(self.qdd_max, dtype=np.float64))
        n = self.q_min.shape
        if self.q_max.shape != n or self.qd_max.shape != n:
            raise ValueError("JointLimits: q_min, q_max and qd_max must have the same length")
        if np.any(self.q_min >= self.q_max):
            raise ValueError("JointLimits: every q_min must be below its q_max")
        if np.any(self.qd_max <= 0):
            raise ValueError("JointLimits: qd_max must be positive")

    @property
    def dof(self) -> int:
        return int(self.q_min.shape[0])

    def limit_velocity(
        self,
        qd: FloatArray,
        q: FloatArray,
        previous_qd: FloatArray | None = None,
        dt: float | None = None,
    ) -> tuple[FloatArray, float]:
        """Apply speed, acceleration and position limits to a joint-velocity command.

        Returns the limited command and the uniform factor applied for speed and acceleration.
        Joints at (or about to cross) a position limit have their outward motion removed: with
        braking deceleration a, a joint at distance d from its limit may move at most sqrt(2 a d)
        towards it (or qd_max when no acceleration limit is set, clipped to the remaining range).
        """
        factor = uniform_scale(qd, self.qd_max)
        out = qd * factor
        if previous_qd is not None and dt is not None and self.qdd_max is not None:
            delta = out - previous_qd
            s = uniform_scale(delta, self.qdd_max * max(dt, 0.0))
            if s < 1.0:
                out = previous_qd + delta * s
                factor *= s
        to_max = np.maximum(self.q_max - q, 0.0)
        to_min = np.maximum(q - self.q_min, 0.0)
        if self.qdd_max is not None:
            cap_up, cap_down = np.sqrt(2 * self.qdd_max * to_max), np.sqrt(2 * self.qdd_max * to_min)
        else:
            horizon = 0.05  # s: do not cross a limit within one typical control period
            cap_up, cap_down = to_max / horizon, to_min / horizon
        out = np.minimum(out, cap_up)
        out = np.maximum(out, -cap_down)
        return out, factor


class RampReference:
    """What an acceleration limit measures a new command against: (reference command, dt).

    The reference is the command in force at the end of the previous clock instant, and dt the
    time since it was sent; from rest (nothing sent since the last stop, or the last command was
    zero) the reference is zero and dt one ``rest_window_s`` (the watchdog window: the command may
    jump by one window's worth of acceleration, as after the longest pause a command can hold).
    Every command
    of one instant is measured against the same reference, so that a burst of commands at one
    instant can change the command only as much as one command could (no bypass by repetition),
    while two writers of different joints at one instant (simulated motor peers) both get through.
    """

    def __init__(self, size: int, rest_window_s: float) -> None:
        self.rest_window_s = rest_window_s
        self._zero = np.zeros(size)
        self.reset()

    def reset(self) -> None:
        """At rest (a stop): the next command ramps up from zero."""
        self._last = self._zero.copy()
        self._last_time: float | None = None
        self._instant: float | None = None
        self._ref: tuple[FloatArray, float] = (self._zero.copy(), self.rest_window_s)

    def reference(self, now: float) -> tuple[FloatArray, float]:
        if self._instant != now:
            self._instant = now
            if self._last_time is not None:
                self._ref = (self._last.copy(), now - self._last_time)
            else:
                self._ref = (self._zero.copy(), self.rest_window_s)
        return self._ref

    def sent(self, command: FloatArray, now: float) -> None:
        self._last = np.asarray(command, dtype=np.float64).copy()
        self._last_time = now if np.any(self._last != 0.0) else None


class Watchdog:
    """Expires when no ``kick()`` arrived within ``timeout`` seconds of the clock."""

    def __init__(self, clock: Clock, timeout: float = DEFAULT_WATCHDOG_TIMEOUT_S) -> None:
        if timeout <= 0:
            raise ValueError(f"Watchdog timeout must be > 0 s, got {timeout}")
        self.clock = clock
        self.timeout = float(timeout)
        self._last: float | None = None

    def kick(self) -> None:
        self._last = self.clock.now()

    def disarm(self) -> None:
        self._last = None

    @property
    def armed(self) -> bool:
        return self._last is not None

    def expired(self) -> bool:
        return self._last is not None and self.clock.now() - self._last > self.timeout


class EStop:
    """A latched emergency stop: once triggered it stays set until ``reset()``."""

    def __init__(self) -> None:
        self._reason: str | None = None

    def trigger(self, reason: str = "e-stop") -> None:
        if self._reason is None:
            self._reason = reason

    def reset(self) -> None:
        self._reason = None

    @property
    def active(self) -> bool:
        return self._reason is not None

    @property
    def reason(self) -> str | None:
        return self._reason
