"""The seed-001 start: a large, reachable displacement with the target in view or out of it."""

from __future__ import annotations

import math

import numpy as np

from depthservo.hal.errors import ConfigError
from depthservo.hal.interfaces import Arm, DepthCamera
from depthservo.hal.kinematics import so3_exp
from depthservo.hal.rig import Rig
from depthservo.hal.types import CameraIntrinsics, FloatArray
from depthservo.sim_backends.scenes.core import Box, Scene
from depthservo.tools.experiments.dense_servo.setup import SimSetup
from depthservo.tools.experiments.motion import UnreachablePose, camera_joints
from depthservo.tools.experiments.two_phase.params import TwoPhaseParams


def _box_surface(half_extents: tuple[float, float, float], n: int = 5) -> FloatArray:
    """Points on the six faces of a box (an n x n grid on each), in its own frame."""
    g = np.linspace(-1.0, 1.0, n)
    a, b = (m.ravel() for m in np.meshgrid(g, g))
    faces = []
    for axis in range(3):
        for side in (-1.0, 1.0):
            pts = np.zeros((a.size, 3))
            pts[:, axis] = side
            pts[:, (axis + 1) % 3], pts[:, (axis + 2) % 3] = a, b
            faces.append(pts)
    return np.asarray(np.vstack(faces) * np.asarray(half_extents), dtype=np.float64)


def object_points(scene: Scene, names: list[str]) -> FloatArray:
    """World points on the surfaces of the named objects (their boxes; other shapes: centres)."""
    pts: list[FloatArray] = []
    for name in names:
        obj = scene.objects[name]
        for part in obj.parts:
            o_T_p = np.eye(4)
            o_T_p[:3, 3] = part.xyz
            w_T_p = obj.world_T_object @ o_T_p
            if isinstance(part.shape, Box):
                pts.extend(_box_surface(part.shape.half_extents) @ w_T_p[:3, :3].T + w_T_p[:3, 3])
            else:
                pts.append(w_T_p[:3, 3])
    return np.asarray(pts, dtype=np.float64).reshape(-1, 3)


def target_points(scene: Scene) -> FloatArray:
    """Points on the target objects (``scene.info["objects"]``)."""
    return object_points(scene, list(scene.info.get("objects") or scene.objects))


def textured_points(scene: Scene) -> FloatArray:
    """Points on every textured object (targets, posters, clutter): what phase one can match."""
    return object_points(scene, [n for n, o in scene.objects.items() if o.material.name == "textured"])


def project(
    world_T_camera: FloatArray, points: FloatArray, k: CameraIntrinsics
) -> tuple[FloatArray, FloatArray]:
    """Pixels (n, 2) and depths (n,) of world points in a camera."""
    c = (points - world_T_camera[:3, 3]) @ world_T_camera[:3, :3]
    z = c[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.column_stack([c[:, 0] / z * k.fx + k.cx, c[:, 1] / z * k.fy + k.cy])
    return uv, z


def target_in_view(world_T_camera: FloatArray, points: FloatArray, k: CameraIntrinsics) -> bool:
    """True when some of the points project inside the image (in front of the camera)."""
    uv, z = project(world_T_camera, points, k)
    inside = (z > 0.05) & (uv[:, 0] >= 0) & (uv[:, 0] < k.width) & (uv[:, 1] >= 0) & (uv[:, 1] < k.height)
    return bool(np.any(inside))


def centred(world_T_camera: FloatArray, points: FloatArray, k: CameraIntrinsics, margin: float) -> bool:
    """True when the targets' centroid projects inside the image, ``margin`` of it from the borders."""
    uv, z = project(world_T_camera, points.mean(axis=0, keepdims=True), k)
    u, v = uv[0]
    return bool(
        z[0] > 0.05
        and margin * k.width <= u <= (1 - margin) * k.width
        and margin * k.height <= v <= (1 - margin) * k.height
    )


def uniform_displacement(rng: np.random.Generator, exp: TwoPhaseParams) -> FloatArray:
    """c*_T_c0 with |t| and the rotation angle uniform in their ranges, random directions."""
    t_dir, axis = rng.normal(size=3), rng.normal(size=3)
    out = np.eye(4)
    out[:3, :3] = so3_exp(axis / np.linalg.norm(axis) * math.radians(rng.uniform(*exp.rotation_deg)))
    out[:3, 3] = t_dir / np.linalg.norm(t_dir) * rng.uniform(*exp.translation_m)
    return out


class TwoPhaseSetup(SimSetup):
    """Reference at the scene's ``desired`` view; a start 30-60 cm / 20-45 deg away, reachable by the
    4+2-DoF arm, above the table, not nearer the objects than the Kinect can measure. For every
    ``out_of_view_every``-th seed nothing textured (targets, posters, clutter: nothing phase one
    could match) is in view; otherwise the targets' centroid is well inside the image."""

    exp: TwoPhaseParams

    def __init__(self, rig: Rig, arm: Arm, camera: DepthCamera, exp: TwoPhaseParams) -> None:
        self._rig_source = rig.context.source
        self._intrinsics = camera.intrinsics
        super().__init__(rig, arm, camera, exp)
        #: something textured is in the initial view
        self.start_in_view = target_in_view(
            self.world_T_goal @ self.goal_T_start, textured_points(self.scene), self._intrinsics
        )

    @property
    def wants_out_of_view(self) -> bool:
        n = self.exp.out_of_view_every
        return n > 0 and self.exp.seed % n == 0

    def draw_start(self, rng: np.random.Generator) -> FloatArray:
        points, textured = target_points(self.scene), textured_points(self.scene)
        table_top = float(self.scene.info.get("table_center", (0.0, 0.0, 0.0))[2])
        out_of_view = self.wants_out_of_view
        for _ in range(20_000):
            goal_T_start = uniform_displacement(rng, self.exp)
            if goal_T_start[2, 3] > self.exp.max_approach_m:  # c0 this much in front of c*: too near
                continue
            world_T_start = self.world_T_goal @ goal_T_start
            if world_T_start[2, 3] < table_top + self.exp.min_clearance_m:
                continue
            if out_of_view:
                if target_in_view(world_T_start, textured, self._intrinsics):
                    continue
            elif not centred(world_T_start, points, self._intrinsics, self.exp.in_view_margin):
                continue
            try:
                camera_joints(self.arm, world_T_start, self.q_goal)
            except UnreachablePose:  # out of the 4+2-DoF workspace: draw again
                continue
            return goal_T_start
        raise ConfigError(self._rig_source, "experiment.params", "no reachable start pose in the ranges")
