"""Simulated arms: ADEPT Viper 650/850, Barrett WAM 4-DoF with its wrist pan-tilt, Mitsubishi PA-10.

Each is a :class:`depthservo.hal.interfaces.Arm` (the base class validates, limits and watchdogs every
command) whose kinematic model is the hal DH chain (:mod:`depthservo.hal.robot_models`) and whose URDF is
generated from that same chain (:mod:`depthservo.sim_backends.urdf`). Joints follow the commanded
velocities with first-order dynamics (time constant ``time_constant_s``, default 0.02 s) and
stop at their limits (:class:`depthservo.sim_backends.joints.JointIntegrator`); pybullet only draws them.

The base stands at ``base_xyz`` / ``base_rpy_deg``, by default where the scene places this robot
(``scene.placements``). ``initial_q`` defaults to a configuration whose camera (the rig's camera
mounted on the arm, else the flange) is at the scene's view for this robot, solved by IK from the
scene's joint hint; without a scene placement it is the model's rest pose.

Sim-only helpers (not part of the hal interface): :meth:`SimArm.teleport` (put the arm at q, at
rest), :meth:`SimArm.solve_camera_pose` (IK for a camera or flange pose in the world) and
:meth:`SimArm.true_pose` (GroundTruth: world_T_flange).
"""

from __future__ import annotations

import logging
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike
from pydantic import BaseModel, ConfigDict, Field

from depthservo.hal.errors import CommandRejected, ConfigError
from depthservo.hal.interfaces import Arm, GroundTruth
from depthservo.hal.kinematics import DHChain, transform_inverse
from depthservo.hal.rig import DeviceContext
from depthservo.hal.robot_models import MODELS, VIPER_REST_Q
from depthservo.hal.safety import DEFAULT_WATCHDOG_TIMEOUT_S, CartesianLimits
from depthservo.hal.types import FloatArray, JointState, Pose
from depthservo.sim_backends.common import UrdfJoints, as_pose, base_pose, camera_mount_on
from depthservo.sim_backends.joints import JointIntegrator, initial_joints, solve_ik
from depthservo.sim_backends.scenes.grasp import GRASP_WAM_Q
from depthservo.sim_backends.scenes.marks import MARKS_PA10_Q_HINT
from depthservo.sim_backends.world import SimWorld, world_for

log = logging.getLogger(__name__)


class SimArmParams(BaseModel):
    """Parameters of a simulated arm."""

    model_config = ConfigDict(extra="forbid")

    base_xyz: tuple[float, float, float] | None = Field(
        None, description="base position in the world (m); default: the scene's placement"
    )
    base_rpy_deg: tuple[float, float, float] | None = Field(
        None, description="base roll-pitch-yaw in the world (deg); default: the scene's placement"
    )
    initial_q: list[float] | None = Field(
        None, description="initial joint positions (rad); default: at the scene's view, else the rest pose"
    )
    time_constant_s: float = Field(
        0.02, ge=0.0, le=1.0, description="first-order joint dynamics (s); 0 = ideal"
    )
    qd_max: float | list[float] | None = Field(
        None, description="joint speed limits (rad/s); default: the model's"
    )
    max_linear_speed: float = Field(0.2, gt=0.0, description="Cartesian speed limit (m/s)")
    max_angular_speed: float = Field(0.7, gt=0.0, description="Cartesian angular speed limit (rad/s)")
    visual: bool = Field(True, description="draw the links (fixed cameras see the arm)")


class SimArm(UrdfJoints, Arm, GroundTruth):
    """A simulated serial arm (see the module doc)."""

    model_name: ClassVar[str] = ""
    Params: ClassVar[type[BaseModel]] = SimArmParams

    def __init__(
        self,
        name: str,
        world: SimWorld,
        model: DHChain,
        world_T_base: ArrayLike | None,
        initial_q: ArrayLike | None,
        params: SimArmParams,
        watchdog_timeout: float = DEFAULT_WATCHDOG_TIMEOUT_S,
    ) -> None:
        pr = params
        limits = CartesianLimits(pr.max_linear_speed, pr.max_angular_speed)
        super().__init__(name, model, world.clock, watchdog_timeout, cartesian_limits=limits)
        self.world = world
        self.world_T_base = as_pose(world_T_base)
        q0 = np.asarray(initial_q if initial_q is not None else _default_q(model), dtype=np.float64)
        if q0.shape != (model.dof,):
            raise ConfigError("", f"{name}.initial_q", f"needs {model.dof} values, got {q0.shape}")
        self.joints = JointIntegrator(q0, model.q_min, model.q_max, model.qd_max, pr.time_constant_s)
        self._load_body(model, self.world_T_base, pr.visual)

    # -- construction from a rig ---------------------------------------------------------------
    @classmethod
    def make_model(cls, params: SimArmParams) -> DHChain:
        return MODELS[cls.model_name](qd_max=params.qd_max)

    @classmethod
    def build(cls, name: str, params: SimArmParams, context: DeviceContext) -> SimArm:
        world = world_for(context)
        try:
            model = cls.make_model(params)
        except ValueError as exc:
            raise context.error("params", str(exc)) from None
        placement = world.scene.placements.get(cls.model_name)
        w_T_b, from_scene = base_pose(
            params.base_xyz, params.base_rpy_deg, placement.world_T_base if placement is not None else None
        )
        e_T_c = camera_mount_on(context, name)
        if params.initial_q is not None:
            q0 = initial_joints(context, model, params.initial_q)
        elif placement is not None and from_scene:
            q0 = _scene_q(model, w_T_b, placement, world, e_T_c)
        else:
            q0 = _default_q(model)
        arm = cls(name, world, model, w_T_b, q0, params, context.watchdog_timeout_s)
        if e_T_c is not None:  # also for a camera on the WAM's wrist pan-tilt (flange = its frame)
            arm.set_camera_mount(e_T_c)
        return arm

    # -- hal backend hooks ---------------------------------------------------------------------
    def _read_joint_state(self) -> JointState:
        self.world.catch_up()
        j = self.joints
        return JointState(
            j.q.copy(), j.qd.copy(), self.world.time, names=tuple(f"j{i + 1}" for i in range(j.dof))
        )

    # -- mount / ground truth ------------------------------------------------------------------
    def world_T_flange(self) -> FloatArray:
        return self.world_T_base @ self.model.forward(self.joints.q)

    def world_T_mount(self) -> FloatArray:
        return self.world_T_flange()

    def true_pose(self) -> Pose:
        """world_T_flange from the simulated joint positions."""
        return Pose(self.world_T_flange(), "world", self.name)

    def world_T_camera(self) -> FloatArray:
        """world_T_c = world_T_base base_T_flange(q) e_T_c with the arm's camera mount."""
        return self.world_T_flange() @ self.e_T_c

    # -- sim-only helpers ----------------------------------------------------------------------
    def teleport(self, q: ArrayLike) -> None:
        """Put the arm at joint positions ``q`` (rad), at rest, without moving through the path."""
        arr = np.asarray(q, dtype=np.float64)
        if arr.shape != (self.model.dof,) or not np.all(np.isfinite(arr)):
            raise CommandRejected(
                self.name, f"teleport: need {self.model.dof} finite joint values, got {q!r}"
            )
        if not self.model.within_limits(arr, tol=1e-9):
            raise CommandRejected(self.name, f"teleport: {arr.tolist()} is outside the joint limits")
        with self._lock:
            self.stop()
            self.joints.teleport(arr)

    def solve_camera_pose(
        self, world_T_target: ArrayLike, e_T_c: ArrayLike | None = None, q0: ArrayLike | None = None
    ) -> FloatArray:
        """Joint positions putting the camera (``e_T_c``, default the arm's mount) at ``world_T_target``.

        Raises :class:`depthservo.hal.errors.CommandRejected` when the pose is out of reach within the limits.
        """
        e_T_c_m = self.e_T_c if e_T_c is None else np.asarray(e_T_c, dtype=np.float64)
        base_T_f = (
            transform_inverse(self.world_T_base) @ np.asarray(world_T_target) @ transform_inverse(e_T_c_m)
        )
        start = self.joints.q if q0 is None else np.asarray(q0, dtype=np.float64)
        q, ok = solve_ik(self.model, base_T_f, start)
        if not ok:
            raise CommandRejected(
                self.name, "solve_camera_pose: the pose is out of reach within the joint limits"
            )
        return q


#: Rest poses away from singularities (used without a scene placement or ``initial_q``).
DEFAULT_Q: dict[str, tuple[float, ...]] = {
    "viper650": VIPER_REST_Q,
    "viper850": VIPER_REST_Q,
    "wam4_pantilt": GRASP_WAM_Q,
    "pa10": MARKS_PA10_Q_HINT,
}


def _default_q(model: DHChain) -> FloatArray:
    q = DEFAULT_Q.get(model.name)
    return model.clamp(np.array(q) if q is not None and len(q) == model.dof else np.zeros(model.dof))


def _scene_q(
    model: DHChain, w_T_b: FloatArray, placement: Any, world: SimWorld, e_T_c: FloatArray | None
) -> FloatArray:
    hint = np.asarray(
        placement.q_hint if placement.q_hint is not None else _default_q(model), dtype=np.float64
    )
    if placement.view is None or placement.view not in world.scene.views:
        return model.clamp(hint)
    target = world.scene.views[placement.view]
    e_T_c = np.eye(4) if e_T_c is None else e_T_c
    base_T_f = transform_inverse(w_T_b) @ target @ transform_inverse(e_T_c)
    q, ok = solve_ik(model, base_T_f, hint)
    if not ok:
        log.warning(
            "%s: the scene view %r is out of reach with this camera mount; starting at the hint",
            model.name,
            placement.view,
        )
        return model.clamp(hint)
    return q


class SimViper650(SimArm):
    """Simulated ADEPT Viper s650 (6 DoF)."""

    model_name = "viper650"


class SimViper850(SimArm):
    """Simulated ADEPT Viper s850 (6 DoF)."""

    model_name = "viper850"


class SimPA10(SimArm):
    """Simulated Mitsubishi PA-10 (7 DoF, redundant: minimum-norm resolved rates)."""

    model_name = "pa10"


class SimWamPanTilt(SimArm):
    """Simulated Barrett WAM 4-DoF with a PW70 pan-tilt on its wrist: one 6-DoF arm, flange = camera.

    Joints 5-6 (pan, tilt) can also be driven as a :class:`depthservo.hal.interfaces.PanTilt` by a
    ``sim.wam_wrist_pantilt`` device mounted on this arm; both write the same joints (last command
    wins), each with its own watchdog.
    """

    model_name = "wam4_pantilt"

    def command_subset(self, index: slice, qd: FloatArray) -> None:
        """Velocity command of some joints only (used by the wrist pan-tilt)."""
        self.joints.command_velocity(qd, index)

    def command_subset_position(self, index: slice, target: FloatArray, speed: FloatArray) -> None:
        self.joints.command_position(target, speed, index)
