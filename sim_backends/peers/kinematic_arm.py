"""A dependency-free kinematic arm: joints integrate the commanded velocity in the clock's time.

Used as a PA-10 bridge backend when no simulator is wanted (``depthservo pa10-bridge --kinematic``,
benchmarks, protocol tests). Integration is lazy and exact for piecewise-constant commands:
q(t) = q(t_last) + qd (t - t_last), evaluated on every read, write and poll, so it moves in real
time on a :class:`depthservo.hal.clock.WallClock` and in lockstep on a :class:`depthservo.hal.clock.SimClock`.
Joint positions are clamped to the model's limits.
"""

from __future__ import annotations

import threading

import numpy as np
from numpy.typing import ArrayLike
from pydantic import BaseModel, ConfigDict, Field, field_validator

from depthservo.hal.clock import Clock
from depthservo.hal.interfaces import Arm
from depthservo.hal.kinematics import DHChain
from depthservo.hal.rig import DeviceContext
from depthservo.hal.robot_models import MODELS
from depthservo.hal.safety import DEFAULT_WATCHDOG_TIMEOUT_S
from depthservo.hal.types import JointState
from depthservo.sim_backends.joints import initial_joints


class KinematicArm(Arm):
    """Ideal velocity-controlled arm (no dynamics), integrated lazily in its clock's time."""

    class Params(BaseModel):
        model_config = ConfigDict(extra="forbid")
        model: str = Field("pa10", description="kinematic model name in hal.robot_models.MODELS")
        initial_q: list[float] | None = Field(None, description="initial joint positions (rad)")

        @field_validator("model")
        @classmethod
        def _known(cls, v: str) -> str:
            if v not in MODELS:
                raise ValueError(f"{v!r} is not a kinematic model (known: {', '.join(MODELS)})")
            return v

    def __init__(
        self,
        name: str,
        model: DHChain,
        clock: Clock | None = None,
        q0: ArrayLike | None = None,
        watchdog_timeout: float = DEFAULT_WATCHDOG_TIMEOUT_S,
    ) -> None:
        super().__init__(name, model, clock, watchdog_timeout)
        self._q = np.zeros(model.dof) if q0 is None else np.array(q0, dtype=np.float64)
        if self._q.shape != (model.dof,):
            raise ValueError(f"{name}: initial q must have {model.dof} values")
        self._qd = np.zeros(model.dof)
        self._t = self.clock.now()
        self._int_lock = threading.Lock()

    @classmethod
    def build(cls, name: str, params: KinematicArm.Params, context: DeviceContext) -> KinematicArm:
        model = MODELS[params.model]()
        q0 = None if params.initial_q is None else initial_joints(context, model, params.initial_q)
        return cls(name, model, context.clock, q0, context.watchdog_timeout_s)

    def _integrate(self) -> None:
        with self._int_lock:
            now = self.clock.now()
            dt = now - self._t
            if dt > 0:
                self._q = np.clip(self._q + self._qd * dt, self.limits.q_min, self.limits.q_max)
                self._t = now

    def poll(self) -> None:
        self._integrate()
        super().poll()

    def _read_joint_state(self) -> JointState:
        self._integrate()
        with self._int_lock:
            return JointState(self._q.copy(), self._qd.copy(), self._t)

    def _write_joint_velocity(self, qd: np.ndarray) -> None:
        self._integrate()
        with self._int_lock:
            self._qd = np.array(qd, dtype=np.float64)
