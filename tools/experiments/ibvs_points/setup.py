"""Seed-003 set-up: the paper's scenario for the rig's camera, the goal image, the UDP bridge."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from depthservo.controllers.base import StepStatus
from depthservo.controllers.ibvs import IbvsReference
from depthservo.controllers.ibvs_scenario import IbvsScenario, paper_scenario
from depthservo.controllers.point_features import MarkTracker
from depthservo.hal.config import RigConfig
from depthservo.hal.errors import ConfigError, DepthServoError
from depthservo.hal.interfaces import Arm, DepthCamera
from depthservo.hal.kinematics import rpy_to_matrix, transform_inverse
from depthservo.hal.rig import Rig
from depthservo.hal.types import FloatArray
from depthservo.tools.experiments.ibvs_points.params import BridgeParams, IbvsExperimentParams
from depthservo.tools.experiments.motion import camera_joints, move_arm_to

log = logging.getLogger(__name__)


def scenario_for(params: IbvsExperimentParams, camera: DepthCamera) -> IbvsScenario:
    """The paper's scenario for this camera (its intrinsics, scaled from/to 640x480)."""
    k = camera.intrinsics
    sc = paper_scenario(
        goal_distance_m=params.goal_distance_m,
        board_center=params.board_center,
        world_R_goal_camera=rpy_to_matrix(*np.radians(params.goal_camera_rpy_deg)),
        mark_radius_m=params.mark_radius_m,
        intrinsics=k.scaled(640, 480) if (k.width, k.height) != (640, 480) else k,
    )
    return sc.at_resolution(k.width, k.height) if (k.width, k.height) != (640, 480) else sc


@dataclass
class Poses:
    """The goal and start joints, and the goal camera in the arm's base frame."""

    q_goal: FloatArray
    q_start: FloatArray
    world_T_base: FloatArray


def solve_poses(arm: Arm, sc: IbvsScenario, params: IbvsExperimentParams) -> Poses:
    w_T_b = params.world_T_arm_base.matrix()
    hint = params.ik_seed if params.ik_seed is not None else arm.joint_state().position
    seed = np.asarray(hint, dtype=float)
    q_goal = camera_joints(arm, sc.world_T_goal_camera, seed, w_T_b)
    q_start = camera_joints(arm, sc.world_T_start_camera, q_goal, w_T_b)
    return Poses(q_goal, q_start, w_T_b)


def move_options(params: IbvsExperimentParams) -> dict[str, Any]:
    return {
        "speed": params.move_speed_rad_s,
        "tolerance": params.move_tolerance_rad,
        "timeout_s": params.move_timeout_s,
    }


def acquire_reference(
    arm: Arm, camera: DepthCamera, tracker: MarkTracker, sc: IbvsScenario, poses: Poses,
    params: IbvsExperimentParams, period_s: float,
) -> tuple[IbvsReference, FloatArray]:
    """s*, Z* and base_T_goal_camera: from the goal image (the paper's procedure) or projected."""
    clock = arm.clock
    if not params.acquire_goal:
        px, z = sc.project(sc.world_T_goal_camera)
        base_T_goal = transform_inverse(poses.world_T_base) @ sc.world_T_goal_camera
        return IbvsReference(px, z, sc.intrinsics), base_T_goal
    move_arm_to(arm, clock, poses.q_goal, **move_options(params))
    clock.sleep_until(clock.now() + period_s)
    tracker.reset(template=sc.paper_goal_px)
    goal = tracker.update(camera.read(timeout=1.0))
    if goal.status != StepStatus.OK or not np.all(np.isfinite(goal.depths)):
        raise DepthServoError(
            f"{camera.name}: the four marks were not found at the goal pose ({goal.status.value}, "
            f"{goal.info}); check the scene and controller.params.detector"
        )
    off = float(np.linalg.norm(goal.pixels - sc.paper_goal_px, axis=1).max())
    if off > params.scene_tolerance_px:
        log.warning(
            "the goal image misses the paper's goal pixels by %.1f px: the marks are not where the "
            "scenario puts them (world: %s)", off, np.round(sc.world_P_marks, 4).tolist(),
        )
    return IbvsReference(goal.pixels, goal.depths, goal.intrinsics), arm.camera_pose().matrix


def start_bridge(rig: Rig, config: RigConfig, bridge: BridgeParams, client: Arm, source: str) -> Any:
    """Start the UDP bridge server around the rig's simulated arm ``bridge.serve``, in this process.

    The server listens where the client (the controller's arm) connects; the client learns the
    camera mount of the served arm (the camera rides on that arm) and a fresh pre-shared key.
    """
    import secrets

    from depthservo.hal.drivers.pa10_backend import ArmBackend
    from depthservo.hal.drivers.pa10_client import PA10UdpArm
    from depthservo.sim_backends.peers.pa10_server import PA10BridgeServer

    served = rig.devices.get(bridge.serve)
    if not isinstance(served, Arm) or served is client:
        raise ConfigError(
            source, "experiment.params.bridge.serve",
            f"{bridge.serve!r} must be another arm of this rig than the controller's",
        )
    arm_cfg = next(c for n, c in config.devices.items() if rig.devices.get(n) is client)
    host = str(getattr(arm_cfg.params, "host", "127.0.0.1"))  # typed params of the client backend
    port = int(getattr(arm_cfg.params, "port", 50010))
    if not np.allclose(served.e_T_c, np.eye(4)):
        client.set_camera_mount(served.e_T_c)
    # one process: a fresh key per run, handed to the client (unless its rig says insecure)
    insecure = bool(getattr(arm_cfg.params, "insecure", False))
    key = None if insecure else secrets.token_bytes(32)
    if key is not None and isinstance(client, PA10UdpArm):
        client.use_key(key)
    server = PA10BridgeServer(
        ArmBackend(served, realtime=True), host, port, key=key, insecure=insecure,
        heartbeat_timeout_s=bridge.heartbeat_timeout_s, command_timeout_s=bridge.command_timeout_s,
        name=f"pa10-bridge({bridge.serve})",
    )
    return server.start()
