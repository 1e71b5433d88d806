"""Helpers shared by the simulated devices: the backend mixins, mounts, parameters, rig look-ups."""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np
import pybullet as p
from numpy.typing import ArrayLike

from depthservo.hal.config import RigConfig
from depthservo.hal.errors import ConfigError, LifecycleError
from depthservo.hal.kinematics import DHChain, make_transform
from depthservo.hal.types import FloatArray
from depthservo.sim_backends.joints import JointIntegrator
from depthservo.sim_backends.urdf import matrix_to_rpy, write_urdf
from depthservo.sim_backends.world import SimWorld, simulation_config


class SimDevice:
    """Mixin of every simulated backend: the device lives in the rig's world (``self.world``).

    ``check_rig`` validates the rig's ``simulation:`` section when the rig is resolved, so that
    ``depthservo check`` refuses what building the world would; ``_connect`` refuses a closed
    world; ``_close`` detaches the device and removes its pybullet body (``body``, -1: none).
    """

    world: SimWorld
    name: str
    body: int = -1

    @classmethod
    def check_rig(cls, rig: RigConfig, name: str, source: str) -> None:
        simulation_config(rig, source)

    def _connect(self) -> None:
        if self.world.closed:
            raise LifecycleError(self.name, "the simulated world is closed")

    def _close(self) -> None:
        self.world.detach(self)  # type: ignore[arg-type]
        if self.body >= 0 and not self.world.closed:
            p.removeBody(self.body, physicsClientId=self.world.client)
            self.world.forget_body(self.body)


class UrdfJoints(SimDevice):
    """Mixin of a simulated joint-velocity device: joints integrated by ``self.joints``, drawn as a
    URDF body generated from the DH chain, kept in pybullet by ``sim_sync``."""

    joints: JointIntegrator
    _synced_q: FloatArray | None = None

    def _load_body(self, model: DHChain, world_T_base: FloatArray, visual: bool, **urdf: Any) -> None:
        """Load the URDF of ``model`` at ``world_T_base`` and start integrating this device."""
        path = write_urdf(model, self.world.workdir, visuals=visual, **urdf)
        self.body = p.loadURDF(
            str(path),
            basePosition=world_T_base[:3, 3].tolist(),
            baseOrientation=p.getQuaternionFromEuler(matrix_to_rpy(world_T_base[:3, :3])),
            useFixedBase=True,
            physicsClientId=self.world.client,
        )
        self.world.scene.register_body(self.body, 0.4)
        self.world.attach(self)  # type: ignore[arg-type]
        self.sim_sync()

    def _write_joint_velocity(self, qd: FloatArray) -> None:
        self.joints.command_velocity(qd)

    def sim_step(self, t0: float, t1: float) -> None:
        self.joints.step(t1 - t0)

    def sim_sync(self) -> None:
        q = self.joints.q
        if self._synced_q is not None and np.array_equal(q, self._synced_q):
            return
        for j, qj in enumerate(q):
            p.resetJointState(self.body, j, float(qj), physicsClientId=self.world.client)
        self._synced_q = q.copy()

    def sim_bodies(self) -> list[int]:
        return [self.body]


def as_pose(t: ArrayLike | None) -> FloatArray:
    """A 4x4 pose as float64 (identity for None)."""
    return np.array(t if t is not None else np.eye(4), dtype=np.float64)




@runtime_checkable
class SimMount(Protocol):
    """A simulated device that carries others (arm flange, pan-tilt head, wheeled base)."""

    def world_T_mount(self) -> FloatArray:
        """Pose of the frame children are mounted on (world frame)."""

    def sim_bodies(self) -> list[int]:
        """pybullet bodies of this device and of what carries it (hidden from carried cameras)."""


def base_pose(
    xyz: tuple[float, float, float] | None,
    rpy_deg: tuple[float, float, float] | None,
    default: FloatArray | None,
) -> tuple[FloatArray, bool]:
    """world_T_base from parameters, else ``default`` (a scene placement), else identity.

    Returns (pose, from_scene) where from_scene tells whether the scene's placement was used.
    """
    if xyz is None and rpy_deg is None:
        if default is not None:
            return np.array(default, dtype=np.float64), True
        return np.eye(4), False
    t = np.asarray(xyz if xyz is not None else (0.0, 0.0, 0.0), dtype=np.float64)
    r = np.radians(np.asarray(rpy_deg if rpy_deg is not None else (0.0, 0.0, 0.0), dtype=np.float64))
    return make_transform(t, r), False


def mount_parent(ctx: Any, name: str) -> tuple[SimMount | None, FloatArray | None]:
    """(parent device or None for the world, parent_T_device or None when the rig has no mount)."""
    dev_cfg = ctx.rig.devices[name]
    mount = dev_cfg.mount
    if mount is None:
        return None, None
    transform = mount.transform.matrix()
    if mount.parent == "world":
        return None, transform
    parent = ctx.devices.get(mount.parent)
    if parent is None:
        raise ConfigError(ctx.source, f"devices.{name}.mount.parent", f"{mount.parent!r} was not built")
    if not isinstance(parent, SimMount):
        raise ConfigError(
            ctx.source,
            f"devices.{name}.mount.parent",
            f"{mount.parent!r} ({type(parent).__name__}) is not a simulated device: a simulated "
            "sensor can only ride on the world or on a simulated device",
        )
    return parent, transform


def camera_mount_on(ctx: Any, arm_name: str) -> FloatArray | None:
    """e_T_c of a depth camera carried by ``arm_name`` (directly or via its wrist pan-tilt), if any."""
    devices = ctx.rig.devices
    for cfg in devices.values():
        if cfg.kind != "depth_camera" or cfg.mount is None:
            continue
        parent = cfg.mount.parent
        if parent == arm_name:
            return cfg.mount.transform.matrix()
        pcfg = devices.get(parent)
        if (
            pcfg is not None
            and pcfg.backend == "sim.wam_wrist_pantilt"
            and pcfg.mount is not None
            and pcfg.mount.parent == arm_name
        ):
            return cfg.mount.transform.matrix()
    return None
