"""Test-only minimal backends for core tests (never imported by library code)."""

from __future__ import annotations

from typing import ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from depthservo.hal.interfaces import Arm, DepthCamera, PanTilt
from depthservo.hal.kinematics import DHChain
from depthservo.hal.robot_models import MODELS, pan_tilt_unit
from depthservo.hal.safety import JointLimits
from depthservo.hal.types import CameraIntrinsics, DepthFrame, JointState


class IntegratingArm(Arm):
    """An arm whose joints integrate the commanded velocity when ``advance(dt)`` is called."""

    class Params(BaseModel):
        model_config = ConfigDict(extra="forbid")
        model: str = Field("viper650", description="kinematic model name")
        initial_q: list[float] | None = None

    def __init__(self, name: str, model: DHChain, clock=None, q0=None, watchdog_timeout: float = 0.1) -> None:
        super().__init__(name, model, clock, watchdog_timeout)
        self.q = np.array(q0 if q0 is not None else np.zeros(model.dof), dtype=float)
        self.qd = np.zeros(model.dof)
        self.writes: list[np.ndarray] = []

    @classmethod
    def build(cls, name: str, params: Params, ctx) -> IntegratingArm:
        return cls(name, MODELS[params.model](), ctx.clock, params.initial_q, ctx.watchdog_timeout_s)

    def advance(self, dt: float) -> None:
        self.q = self.q + self.qd * dt
        self.poll()

    def _read_joint_state(self) -> JointState:
        return JointState(self.q.copy(), self.qd.copy(), self.clock.now())

    def _write_joint_velocity(self, qd: np.ndarray) -> None:
        self.qd = np.array(qd, dtype=float)
        self.writes.append(self.qd.copy())


class StaticCamera(DepthCamera):
    """Serves a constant plane at 1 m."""

    kind: ClassVar[str] = "depth_camera"

    class Params(BaseModel):
        model_config = ConfigDict(extra="forbid")
        width: int = Field(32, gt=0)
        height: int = Field(24, gt=0)

    def __init__(self, name: str, width: int = 32, height: int = 24, clock=None) -> None:
        super().__init__(name, clock)
        self._intr = CameraIntrinsics(30.0, 30.0, width / 2 - 0.5, height / 2 - 0.5, width, height)

    @classmethod
    def build(cls, name: str, params: Params, ctx) -> StaticCamera:
        return cls(name, params.width, params.height, ctx.clock)

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intr

    def _read_frame(self, timeout: float | None) -> DepthFrame:
        return DepthFrame(np.ones(self._intr.shape, np.float32), self._intr, self.clock.now())


class IntegratingPanTilt(PanTilt):
    def __init__(self, name: str, clock=None) -> None:
        chain = pan_tilt_unit()
        super().__init__(name, JointLimits(chain.q_min, chain.q_max, chain.qd_max), clock)
        self.q = np.zeros(2)
        self.qd = np.zeros(2)
        self.target: np.ndarray | None = None

    def _read_joint_state(self) -> JointState:
        return JointState(self.q.copy(), self.qd.copy(), self.clock.now())

    def _write_joint_velocity(self, qd: np.ndarray) -> None:
        self.qd = np.array(qd, dtype=float)

    def _write_position(self, target: np.ndarray, speed: np.ndarray) -> None:
        self.target = target.copy()
