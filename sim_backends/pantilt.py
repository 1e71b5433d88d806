"""Simulated pan-tilt units: a stand-alone Schunk PW70 and the pan-tilt on the WAM's wrist.

``sim.pantilt`` (:class:`SimPanTilt`)
    The PW70 of seed 002 with a camera: kinematics :func:`depthservo.hal.robot_models.pan_tilt_unit`
    (flange = camera frame: at zero pan and tilt the camera looks along the base x axis, positive
    pan turns the view left, positive tilt up), PW70 limits (pan +-7 pi/3 rad at 2 pi rad/s, tilt
    +-4 pi/6 rad at 4.1 rad/s). Velocity mode with first-order dynamics and watchdog; position mode
    (``move_to``) ramps each joint to its target at the requested speed. Stands at the scene's
    ``pan_tilt`` placement unless ``base_xyz`` / ``base_rpy_deg`` are given.

``sim.wam_wrist_pantilt`` (:class:`SimWamWristPanTilt`)
    Joints 5-6 of a ``sim.wam_pantilt`` arm (its rig ``mount.parent``) seen as a
    :class:`depthservo.hal.interfaces.PanTilt`, with its own watchdog. The arm and this device write the same
    two joints: the last command wins (a watchdog stop of the arm also stops them).
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike
from pydantic import BaseModel, ConfigDict, Field, model_validator

from depthservo.hal.config import KeyedError, RigConfig
from depthservo.hal.errors import CommandRejected, ConfigError
from depthservo.hal.interfaces import GroundTruth, PanTilt
from depthservo.hal.kinematics import DHChain
from depthservo.hal.registry import NoParams
from depthservo.hal.rig import DeviceContext
from depthservo.hal.robot_models import pan_tilt_unit
from depthservo.hal.safety import DEFAULT_WATCHDOG_TIMEOUT_S
from depthservo.hal.types import FloatArray, JointState, Pose
from depthservo.sim_backends.arms import SimWamPanTilt
from depthservo.sim_backends.common import SimDevice, UrdfJoints, base_pose
from depthservo.sim_backends.joints import JointIntegrator
from depthservo.sim_backends.world import SimWorld, world_for

WRIST = slice(4, 6)
_ON_WAM = "sim.wam_wrist_pantilt must be mounted on a sim.wam_pantilt arm"


class SimPanTiltParams(BaseModel):
    """Parameters of the simulated stand-alone PW70 pan-tilt."""

    model_config = ConfigDict(extra="forbid")

    base_xyz: tuple[float, float, float] | None = Field(
        None, description="base position (m); default: the scene's"
    )
    base_rpy_deg: tuple[float, float, float] | None = Field(None, description="base orientation (deg)")
    initial_q: tuple[float, float] = Field((0.0, 0.0), description="initial (pan, tilt) (rad)")
    time_constant_s: float = Field(0.02, ge=0.0, le=1.0, description="first-order joint dynamics (s)")
    qd_max: float | tuple[float, float] | None = Field(None, description="speed limits (rad/s); default PW70")
    visual: bool = Field(True, description="draw the unit")

    @model_validator(mode="after")
    def _within_the_unit(self) -> SimPanTiltParams:
        if not self.model().within_limits(self.initial_q, tol=1e-9):
            raise KeyedError("initial_q", f"{list(self.initial_q)} is outside the PW70 limits")
        return self

    def model(self) -> DHChain:
        """The PW70 chain with these speed limits."""
        try:
            return pan_tilt_unit(qd_max=self.qd_max)
        except ValueError as exc:
            raise KeyedError("qd_max", str(exc)) from None


class SimPanTilt(UrdfJoints, PanTilt, GroundTruth):
    """Simulated stand-alone PW70 pan-tilt with a camera on its head."""

    Params: ClassVar[type[BaseModel]] = SimPanTiltParams

    def __init__(
        self,
        name: str,
        world: SimWorld,
        params: SimPanTiltParams,
        watchdog_timeout: float = DEFAULT_WATCHDOG_TIMEOUT_S,
    ) -> None:
        self.model = m = params.model()
        super().__init__(name, m.joint_limits(), world.clock, watchdog_timeout)
        self.world = world
        placement = world.scene.placements.get("pan_tilt")
        self.world_T_base, _ = base_pose(
            params.base_xyz, params.base_rpy_deg, placement.world_T_base if placement is not None else None
        )
        self.joints = JointIntegrator(params.initial_q, m.q_min, m.q_max, m.qd_max, params.time_constant_s)
        self._load_body(m, self.world_T_base, params.visual, radius=0.035)

    @classmethod
    def build(cls, name: str, params: SimPanTiltParams, context: DeviceContext) -> SimPanTilt:
        return cls(name, world_for(context), params, context.watchdog_timeout_s)

    # -- hal hooks -----------------------------------------------------------------------------
    def _read_joint_state(self) -> JointState:
        self.world.catch_up()
        return JointState(self.joints.q.copy(), self.joints.qd.copy(), self.world.time, names=("pan", "tilt"))

    def _write_position(self, target: FloatArray, speed: FloatArray) -> None:
        self.joints.command_position(target, speed)

    # -- mount / ground truth --------------------------------------------------------------------
    def world_T_mount(self) -> FloatArray:
        """The camera frame on the head (world)."""
        return self.world_T_base @ self.model.forward(self.joints.q)

    def true_pose(self) -> Pose:
        return Pose(self.world_T_mount(), "world", self.name)

    def teleport(self, q: ArrayLike) -> None:
        """Sim-only: put the head at (pan, tilt) at rest."""
        arr = np.asarray(q, dtype=np.float64)
        if arr.shape != (2,) or not np.all(np.isfinite(arr)) or not self.model.within_limits(arr):
            raise CommandRejected(self.name, f"teleport: need (pan, tilt) within the limits, got {q!r}")
        with self._lock:
            self.stop()
            self.joints.teleport(arr)


class SimWamWristPanTilt(SimDevice, PanTilt, GroundTruth):
    """Joints 5-6 of a simulated WAM with its wrist pan-tilt, as a PanTilt device.

    Its head is the arm's flange: a device mounted on it is, for the arm, on the flange.
    """

    Params: ClassVar[type[BaseModel]] = NoParams

    def __init__(
        self, name: str, arm: SimWamPanTilt, watchdog_timeout: float = DEFAULT_WATCHDOG_TIMEOUT_S
    ) -> None:
        m = arm.model
        limits = m.joint_limits(WRIST)
        super().__init__(name, limits, arm.clock, watchdog_timeout)
        self.arm = arm
        self.world = arm.world
        self.world.attach(self)

    @classmethod
    def check_rig(cls, rig: RigConfig, name: str, source: str) -> None:
        super().check_rig(rig, name, source)
        mount = rig.devices[name].mount
        parent = rig.devices.get(mount.parent) if mount is not None else None
        if parent is None or parent.backend != "sim.wam_pantilt":
            raise ConfigError(source, f"devices.{name}.mount.parent", _ON_WAM)

    @classmethod
    def build(cls, name: str, params: NoParams, context: DeviceContext) -> SimWamWristPanTilt:
        parent = context.parent()
        if not isinstance(parent, SimWamPanTilt):
            raise context.error("mount.parent", _ON_WAM)
        return cls(name, parent, context.watchdog_timeout_s)

    def mount_child(self, name: str, kind: str, parent_T_child: FloatArray) -> None:
        self.arm.mount_child(name, kind, parent_T_child)

    def _read_joint_state(self) -> JointState:
        s = self.arm.joint_state()
        return JointState(
            s.position[WRIST].copy(), s.velocity[WRIST].copy(), s.timestamp, names=("pan", "tilt")
        )

    def _write_joint_velocity(self, qd: FloatArray) -> None:
        self.arm.command_subset(WRIST, qd)

    def _write_position(self, target: FloatArray, speed: FloatArray) -> None:
        self.arm.command_subset_position(WRIST, target, speed)

    def sim_step(self, t0: float, t1: float) -> None:  # the arm integrates the joints
        pass

    def sim_sync(self) -> None:
        pass

    def world_T_mount(self) -> FloatArray:
        return self.arm.world_T_flange()

    def sim_bodies(self) -> list[int]:
        return self.arm.sim_bodies()

    def true_pose(self) -> Pose:
        return Pose(self.world_T_mount(), "world", self.name)
