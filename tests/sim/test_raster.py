"""The raster renderer against pybullet's TinyRenderer: same depth (1 mm), body ids and colour.

Both renderers draw the same pybullet client; the raster renderer reads the geometry and poses
from it at every frame, so moved, added, removed or hidden bodies must be seen at once.
"""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from depthservo.hal.types import CameraIntrinsics
from depthservo.sim_backends.raster import cylinder_mesh, hull_directions, sphere_mesh
from depthservo.sim_backends.scenes import SCENES
from depthservo.sim_backends.scenes.core import Box, Cylinder, Sphere
from depthservo.sim_backends.scenes.geometry import look_at
from depthservo.sim_backends.world import RenderSpec, SimWorld
from tests.sim.helpers import rig_config

K_160 = CameraIntrinsics(131.25, 131.25, 79.5, 59.5, 160, 120)
SPEC = RenderSpec(K_160, 0.1, 10.0)

#: Pixels allowed to differ (hit in one renderer only, or depth off by more than 1 mm): the
#: renderers sample the same points, so only pixels exactly on a triangle edge may differ.
EDGE_FRACTION = 0.002


def assert_same_rendering(world: SimWorld, w_T_c: np.ndarray, hidden: tuple[int, ...] = ()) -> None:
    tiny = world.render(SPEC, w_T_c, hidden, segmentation=True, renderer="tiny")
    fast = world.render(SPEC, w_T_c, hidden, segmentation=True, renderer="raster")
    hit_t, hit_f = tiny.z > 0, fast.z > 0
    both = hit_t & hit_f
    off = (hit_t != hit_f) | (both & (np.abs(tiny.z - fast.z) > 1e-3))
    assert off.mean() <= EDGE_FRACTION, (
        f"{off.sum()} of {off.size} pixels differ (hit mismatch {(hit_t != hit_f).sum()}, "
        f"max depth difference {np.abs(tiny.z - fast.z)[both].max() * 1e3:.2f} mm)"
    )
    assert (tiny.segmentation != fast.segmentation).mean() <= EDGE_FRACTION
    colour = np.abs(tiny.rgb.astype(np.int32) - fast.rgb.astype(np.int32))
    assert colour.mean() < 2.0, f"mean colour difference {colour.mean():.2f}"


def test_hull_directions_are_the_42_of_bullets_shape_hull():
    d = hull_directions()
    assert d.shape == (42, 3)
    assert np.linalg.norm(d, axis=1) == pytest.approx(np.ones(42))
    assert d[0] == pytest.approx([0.0, 0.0, -1.0])
    for known in (
        (0.723608, -0.525725, -0.447219),
        (0.951058, -0.309013, 0.0),
        (0.162456, 0.499995, 0.850654),
    ):
        assert np.max(d @ np.array(known)) == pytest.approx(1.0, abs=2e-6)
    assert len(sphere_mesh(0.1).triangles) == 80
    mesh = cylinder_mesh(0.1, 0.2)
    assert np.max(np.abs(mesh.vertices[:, 2])) == pytest.approx(0.1 + 0.001, abs=1e-9)


@pytest.mark.parametrize("scene", sorted(SCENES))
def test_every_scene_from_every_view_and_up_close(scene):
    with SimWorld({"scene": scene, "seed": 3}) as world:
        views = list(world.scene.views.values()) or [look_at((2.0, 1.0, 1.5), (0.0, 0.0, 0.0))]
        for w_T_c in views:
            assert_same_rendering(world, w_T_c)
        # up close and looking across the floor (triangles cut by the near plane)
        target = views[0][:3, 3] + 3.0 * views[0][:3, 2]
        eye = views[0][:3, 3] + np.array([0.3, -0.2, 0.0])
        eye[2] = 0.35
        assert_same_rendering(world, look_at(eye, target))


@pytest.mark.parametrize(
    ("scene", "backend", "camera_at", "target"),
    [
        ("tabletop", "sim.viper650", (1.6, -1.2, 1.4), (0.2, 0.0, 0.5)),
        ("grasp", "sim.wam_pantilt", (1.8, 1.2, 1.6), (0.0, 0.0, 0.8)),
        ("marks", "sim.pa10", (1.8, -1.5, 1.5), (0.2, 0.0, 0.6)),
        ("sphere_pole", "sim.pantilt", (1.2, 1.0, 1.0), (0.0, 0.0, 0.3)),
        ("corridor", "sim.kurt2", (-1.5, -1.0, 1.2), (1.0, 0.0, 0.1)),
    ],
)
def test_robots_seen_by_a_world_camera(make_rig, scene, backend, camera_at, target):
    rig = make_rig(rig_config(scene, {"robot": {"kind": _kind(backend), "backend": backend}}))
    world = rig.resource("sim.world")
    world.sync()
    w_T_c = look_at(camera_at, target)
    assert_same_rendering(world, w_T_c)
    robot = rig["robot"]
    bodies = list(robot.sim_bodies()) if hasattr(robot, "sim_bodies") else []
    if bodies:  # the robot hidden, as from its own eye-in-hand camera
        assert_same_rendering(world, w_T_c, tuple(bodies))
        fast = world.render(SPEC, w_T_c, tuple(bodies), segmentation=True)
        assert not np.isin(fast.segmentation, bodies).any()


def _kind(backend: str) -> str:
    return {"sim.pantilt": "pan_tilt", "sim.kurt2": "wheeled_base"}.get(backend, "arm")


def test_changes_to_the_scene_are_seen_at_the_next_frame():
    with SimWorld({"scene": "tabletop", "seed": 1}) as world:
        w_T_c = world.scene.views["desired"]
        before = world.render(SPEC, w_T_c)
        assert_same_rendering(world, w_T_c)
        name = sorted(n for n in world.scene.objects if n not in ("floor", "table"))[0]
        obj = world.scene.objects[name]
        world.scene.move_object(name, obj.position + np.array([0.05, 0.04, 0.0]))
        moved = world.render(SPEC, w_T_c)
        assert np.abs(moved.z - before.z).max() > 0.01
        assert_same_rendering(world, w_T_c)
        target = w_T_c[:3, 3] + 1.0 * w_T_c[:3, 2]
        world.scene.add_object("probe", Sphere(0.08), target, "red_ball")
        world.scene.add_object("probe_can", Cylinder(0.05, 0.2), target + np.array([0.15, 0.0, 0.0]), "metal")
        world.scene.add_object(
            "probe_brick", Box((0.05, 0.1, 0.02)), target + np.array([-0.15, 0.0, 0.0]), "wood"
        )
        added = world.render(SPEC, w_T_c, segmentation=True)
        assert (added.segmentation == world.scene.objects["probe"].body).sum() > 50
        assert_same_rendering(world, w_T_c)
        world.scene.remove_object("probe")
        world.scene.remove_object(name)
        gone = world.render(SPEC, w_T_c, segmentation=True)
        assert not np.isin(gone.segmentation, [obj.body]).any()
        assert_same_rendering(world, w_T_c)
        body = world.scene.objects["probe_can"].body
        p.changeVisualShape(body, -1, rgbaColor=[0.2, 0.9, 0.2, 1.0], physicsClientId=world.client)
        assert_same_rendering(world, w_T_c)


def test_an_unsupported_shape_falls_back_to_tinyrenderer():
    with SimWorld({"scene": "empty", "seed": 0}) as world:
        vis = p.createVisualShape(p.GEOM_CAPSULE, radius=0.1, length=0.3, physicsClientId=world.client)
        p.createMultiBody(0.0, -1, vis, basePosition=[0.0, 0.0, 0.5], physicsClientId=world.client)
        w_T_c = look_at((1.5, 0.0, 0.8), (0.0, 0.0, 0.5))
        out = world.render(SPEC, w_T_c)
        ref = world.render(SPEC, w_T_c, renderer="tiny")
        assert np.array_equal(out.z, ref.z)
        assert (out.z > 0).sum() > 100
