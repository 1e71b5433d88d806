"""Seed-002 set-up: the moving sphere, and simulated PowerCube modules for the CAN rig."""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from depthservo.hal.config import RigConfig
from depthservo.hal.interfaces import DepthCamera, GroundTruth
from depthservo.hal.rig import Rig
from depthservo.sim_backends.world import WORLD_RESOURCE
from depthservo.tools.experiments.pbvs_tracking.params import SimulatedModules

log = logging.getLogger(__name__)


def with_moving_sphere(config: RigConfig, options: dict[str, Any], source: str) -> RigConfig:
    """A copy of the rig whose ``simulation.options`` are updated with ``options`` (a rig without a
    simulated scene is returned as it is: its own devices move the target)."""
    if config.simulation is None or not options:
        return config
    sim = dict(config.simulation)
    sim["options"] = {**dict(sim.get("options") or {}), **options}
    return config.model_copy(update={"simulation": sim})


def true_offsets(rig: Rig, camera: DepthCamera) -> tuple[float, float] | None:
    """Ground-truth (delta_pan, delta_tilt) from a simulated world, when the rig has one."""
    world = rig.resource(WORLD_RESOURCE)
    scene = getattr(world, "scene", None)
    if scene is None or not isinstance(camera, GroundTruth) or "sphere" not in getattr(scene, "objects", {}):
        return None
    w_T_c = camera.true_pose().matrix
    p_w = scene.objects["sphere"].position
    p_c = w_T_c[:3, :3].T @ (p_w - w_T_c[:3, 3])
    return math.atan2(p_c[0], p_c[2]), math.atan2(p_c[1], p_c[2])


@contextmanager
def simulated_modules(rig: Rig, modules: SimulatedModules | None, source: str) -> Iterator[Any]:
    """Simulated PowerCube modules around ``modules.serve`` while the block runs (CAN rigs): in
    lockstep on a ``clock: {type: sim}`` rig, in real time on a ``clock: {type: wall}`` one
    (:func:`depthservo.sim_backends.peers.serving.serve_powercube_modules`)."""
    if modules is None:
        yield None
        return
    from depthservo.sim_backends.peers.serving import serve_powercube_modules

    with serve_powercube_modules(
        rig, modules.serve, modules.interface, modules.channel, modules.module_ids,
        watchdog_timeout_s=modules.watchdog_timeout_s, substep_s=modules.substep_s,
        key="experiment.params.simulated_modules",
    ) as runner:
        yield runner
