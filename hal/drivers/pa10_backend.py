"""What the PA-10 UDP bridge server drives: the adapter interface and an adapter for any hal Arm.

The bridge (``depthservo pa10-bridge``, :mod:`depthservo.sim_backends.peers.pa10_server`) runs beside the
arm's controller. It talks to the arm only through :class:`PA10Backend`:

* on the controller PC, a thin adapter around the vendor library (Mitsubishi's PA-10 controller
  library, which offers joint-velocity and end-effector-velocity commands) -- write a class with
  these methods and start the bridge with ``--vendor package.module:Class``;
* in simulation or for another arm, :class:`ArmBackend`, which adapts any hal :class:`Arm` (for
  example the pybullet PA-10 ``sim.pa10`` built from a rig file).

The server calls every method from its one I/O thread, ``poll`` every tick (a few ms): a backend
needs no locking of its own against the server, only against other users of the same arm.
Commands must return quickly (they are on the round-trip path of every datagram).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

import numpy as np

from depthservo.hal.clock import SimClock
from depthservo.hal.errors import DepthServoError
from depthservo.hal.interfaces import Arm, LifecycleState
from depthservo.hal.types import FloatArray, Frame, Twist

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BackendStatus:
    """What the state stream reports besides the joints."""

    enabled: bool
    moving: bool
    fault: str | None = None
    estop: bool = False


@runtime_checkable
class PA10Backend(Protocol):
    """The arm behind the bridge (vendor library adapter, or :class:`ArmBackend`).

    Units: rad, rad/s, m/s. ``set_end_effector_velocity`` takes (vx, vy, vz, wx, wy, wz) of the
    end effector expressed in the base frame or in the end-effector frame. Every command holds until
    the next one; ``stop`` brakes to rest. Errors: raise a :class:`depthservo.hal.errors.DepthServoError`
    subclass (the server turns it into an ERROR datagram with code BACKEND_FAULT and stops).
    """

    @property
    def name(self) -> str: ...

    @property
    def dof(self) -> int: ...

    def enable(self) -> None:
        """Servo power on, ready for velocity commands."""

    def disable(self) -> None:
        """Stop and servo power off."""

    def set_joint_velocity(self, qd: FloatArray) -> None: ...

    def set_end_effector_velocity(
        self, twist: FloatArray, frame: Literal["base", "end_effector"]
    ) -> None: ...

    def stop(self) -> None: ...

    def joint_state(self) -> tuple[FloatArray, FloatArray]:
        """(q, qd) now."""

    def status(self) -> BackendStatus: ...

    def poll(self, now: float) -> None:
        """Called every server tick with the server's monotonic time (s)."""

    def close(self) -> None: ...


class ArmBackend:
    """Adapts a hal :class:`Arm` to :class:`PA10Backend`.

    Commands go through the arm's public API, so its limits, watchdog and e-stop apply (the bridge
    enforces nothing twice). When the arm runs on a lockstep :class:`~depthservo.hal.clock.SimClock` (a
    simulated PA-10), ``poll`` paces the simulation in real time: it advances the clock to the
    wall time elapsed since the first poll (``clock.sleep_until`` steps the simulated world), by at
    most ``max_step_s`` per call so that a stalled server does not make the arm jump.
    """

    def __init__(self, arm: Arm, realtime: bool = True, max_step_s: float = 0.05) -> None:
        self.arm = arm
        self.realtime = realtime
        self.max_step_s = max_step_s
        self.lock = threading.RLock()
        self._wall0: float | None = None
        self._sim0 = 0.0
        self._enabled = False

    @property
    def name(self) -> str:
        return self.arm.name

    @property
    def dof(self) -> int:
        return self.arm.model.dof

    def enable(self) -> None:
        with self.lock:
            if self.arm.state == LifecycleState.ERROR:
                self.arm.recover()
            self.arm.connect()
            self.arm.activate()
            self._enabled = True

    def disable(self) -> None:
        with self.lock:
            self.arm.stop()
            self.arm.deactivate()
            self._enabled = False

    def set_joint_velocity(self, qd: FloatArray) -> None:
        with self.lock:
            self.arm.set_joint_velocity(qd)

    def set_end_effector_velocity(self, twist: FloatArray, frame: Literal["base", "end_effector"]) -> None:
        with self.lock:
            self.arm.set_twist(Twist(np.asarray(twist, dtype=np.float64), Frame(frame)))

    def stop(self) -> None:
        with self.lock:
            self.arm.stop()

    def joint_state(self) -> tuple[FloatArray, FloatArray]:
        with self.lock:
            js = self.arm.joint_state()
        return np.asarray(js.position, dtype=np.float64), np.asarray(js.velocity, dtype=np.float64)

    def status(self) -> BackendStatus:
        h = self.arm.health()
        moving = bool(getattr(self.arm, "_moving", False))
        return BackendStatus(
            enabled=self._enabled and h.state == LifecycleState.ACTIVE,
            moving=moving,
            fault=h.last_error if h.state == LifecycleState.ERROR else None,
            estop=h.estop is not None,
        )

    def poll(self, now: float) -> None:
        with self.lock:
            clock = self.arm.clock
            if self.realtime and isinstance(clock, SimClock):
                if self._wall0 is None:
                    self._wall0, self._sim0 = now, clock.now()
                target = self._sim0 + (now - self._wall0)
                if target - clock.now() > self.max_step_s:  # stalled: do not jump, slip the origin
                    self._sim0 -= target - clock.now() - self.max_step_s
                    target = clock.now() + self.max_step_s
                clock.sleep_until(target)
            try:
                self.arm.poll()
            except DepthServoError as exc:  # poll must not kill the server loop
                log.warning("%s: poll: %s", self.name, exc)

    def close(self) -> None:
        with self.lock:
            self.arm.close()


def wall_now() -> float:
    """The server's time base: monotonic seconds."""
    return time.monotonic()
