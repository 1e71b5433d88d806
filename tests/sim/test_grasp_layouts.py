"""The grasp scene's layouts (seed 001, thesis sec. 4.3.2 / 5.3): targets, backgrounds, clutter."""

from __future__ import annotations

import numpy as np
import pytest

from depthservo.hal.types import CameraIntrinsics
from depthservo.sim_backends.world import RenderSpec, SimWorld

KINECT_160 = RenderSpec(CameraIntrinsics(525, 525, 319.5, 239.5, 640, 480).scaled(160, 120), 0.1, 10.0)


@pytest.mark.parametrize(
    ("layout", "targets", "poster", "clutter"),
    [
        ("poster", ["box0", "box1", "box2"], True, False),
        ("plain", ["box0"], False, False),
        ("one_object", ["dominant0"], True, True),
        ("two_objects", ["dominant0", "dominant1"], True, True),
        ("cluttered", ["box0", "box1", "box2"], True, True),
    ],
)
def test_layouts(layout: str, targets: list[str], poster: bool, clutter: bool) -> None:
    with SimWorld({"scene": "grasp", "seed": 2, "options": {"layout": layout}}) as world:
        scene = world.scene
        assert scene.info["objects"] == targets and scene.info["layout"] == layout
        assert ("poster" in scene.objects) is poster
        assert any(n.startswith("clutter") for n in scene.objects) is clutter
        textured = [n for n, o in scene.objects.items() if o.material.name == "textured"]
        assert set(targets) <= set(textured)
        # the targets are in the middle of the target view
        render = world.render(KINECT_160, scene.views["desired"])
        assert np.mean(render.z[40:80, 50:110] > 0) > 0.95


def test_default_layout_is_the_former_scene() -> None:
    """The poster layout draws the same objects from the same seed as before layouts existed."""
    with SimWorld({"scene": "grasp", "seed": 1}) as a, SimWorld(
        {"scene": "grasp", "seed": 1, "options": {"layout": "poster", "objects": 3}}
    ) as b:
        za = a.render(KINECT_160, a.scene.views["desired"]).z
        zb = b.render(KINECT_160, b.scene.views["desired"]).z
        assert np.array_equal(za, zb)
        assert [n for n in a.scene.objects] == ["box0", "box1", "box2", "poster", "table", "stand", "floor"]
