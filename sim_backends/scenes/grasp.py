"""Scene ``grasp`` (seed 001, Hojaij 2013): textured objects on a table in front of a WAM 4-DoF with
a pan-tilt; view ``desired``: the camera at :data:`GRASP_WAM_Q`.

``layout`` chooses the thesis' scene sets (sec. 4.3.2 and 5.3, figs 4.3, 4.4, 5.7, 5.9):

===============  ==========================================================================
``poster``       three textured boxes (``objects``) and a textured poster behind them (default)
``plain``        the target on a plain background: one textured box, no poster
``one_object``   one dominant textured object on a cluttered ("noisy") background
``two_objects``  two dominant textured objects on a cluttered background
``cluttered``    the three boxes on a cluttered background
===============  ==========================================================================

The cluttered background is the poster, a second poster to the side and eight small textured
distractors around the objects on the table. ``scene.info["objects"]`` names the target objects
(the dominant ones when there are any): what "the target in view" refers to.
"""

from __future__ import annotations

from typing import Literal, get_args

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from depthservo.sim_backends.scenes.core import (
    MATERIALS,
    Box,
    Part,
    Placement,
    Scene,
    SceneOptions,
    add_floor,
    jitter,
    table_parts,
)
from depthservo.sim_backends.scenes.geometry import pose

Layout = Literal["poster", "plain", "one_object", "two_objects", "cluttered"]
LAYOUTS: tuple[str, ...] = get_args(Layout)

#: Layouts whose background is cluttered, and the number of dominant objects of each layout.
CLUTTERED: frozenset[str] = frozenset({"one_object", "two_objects", "cluttered"})
DOMINANT: dict[str, int] = {"one_object": 1, "two_objects": 2}


class GraspOptions(SceneOptions):
    table_height: float = Field(0.35, description="height of the table top (m)")
    robot_height: float = Field(0.60, description="height of the WAM base (m)")
    layout: Layout = Field(
        "poster", description="scene set: poster, plain, one_object, two_objects, cluttered"
    )
    objects: int | None = Field(
        None, ge=0, le=5,
        description="number of small textured boxes (default: 3, 1 for plain, 0 with dominant objects)",
    )


def _checkerboard(rng: np.random.Generator, size: int = 256) -> NDArray[np.uint8]:
    cells = int(rng.integers(4, 10))
    c1 = rng.integers(0, 256, 3)
    c2 = 255 - c1
    yy, xx = np.mgrid[0:size, 0:size] * cells // size
    mask = (yy + xx) % 2 == 0
    img = np.where(mask[:, :, None], c1, c2).astype(np.uint8)
    return img


def _noise_texture(rng: np.random.Generator, size: int = 256) -> NDArray[np.uint8]:
    base = rng.random((size // 8, size // 8, 3)).astype(np.float32)
    smooth = cv2.resize(base, (size, size), interpolation=cv2.INTER_CUBIC)
    img: NDArray[np.uint8] = np.clip(smooth * 255.0, 0, 255).astype(np.uint8)
    # a few high-contrast blobs and lines: corners for feature detectors
    for _ in range(12):
        centre = (int(rng.integers(0, size)), int(rng.integers(0, size)))
        color = tuple(int(c) for c in rng.integers(0, 256, 3))
        if rng.random() < 0.5:
            cv2.circle(img, centre, int(rng.integers(6, 30)), color, -1)
        else:
            d = rng.integers(10, 60, 2)
            cv2.rectangle(img, centre, (centre[0] + int(d[0]), centre[1] + int(d[1])), color, -1)
    return img


#: WAM + pan-tilt joints of the grasp view: the camera looks at the table centre from 0.94 m,
#: 46 deg down, 0.75 rad inside every joint limit (flange = camera, no extra mount).
GRASP_WAM_Q: tuple[float, ...] = (0.0, -0.9, 0.0, 2.35, 0.0, 0.65)


def _boxes(scene: Scene, rng: np.random.Generator, count: int, h: float, tx: float) -> list[str]:
    sizes = [
        (0.06, 0.09, 0.12),
        (0.05, 0.05, 0.08),
        (0.08, 0.06, 0.05),
        (0.04, 0.07, 0.10),
        (0.05, 0.05, 0.05),
    ]
    slots = [(0.0, 0.0), (-0.08, 0.2), (0.1, -0.2), (0.12, 0.15), (-0.12, -0.15)]
    names = []
    for i in range(count):
        he = sizes[i]
        tex = _checkerboard(rng) if i % 2 == 1 else _noise_texture(rng)
        dx, dy = jitter(rng, 0.02)
        yaw = rng.uniform(-30.0, 30.0)
        scene.add_object(
            f"box{i}",
            Part(Box(he), material=MATERIALS["textured"], texture=tex),
            pose((tx + slots[i][0] + dx, slots[i][1] + dy, h + he[2]), (0.0, 0.0, yaw)),
            "textured",
        )
        names.append(f"box{i}")
    return names


def _dominant(scene: Scene, rng: np.random.Generator, count: int, h: float, tx: float) -> list[str]:
    """One or two large textured objects at the table centre (thesis figs 5.7, 5.9)."""
    sizes = [(0.08, 0.11, 0.13), (0.07, 0.08, 0.11)]
    slots = [(0.0, 0.0), (0.0, 0.0)] if count == 1 else [(-0.02, 0.12), (0.04, -0.13)]
    names = []
    for i in range(count):
        he = sizes[i]
        dx, dy = jitter(rng, 0.02)
        yaw = rng.uniform(-25.0, 25.0)
        scene.add_object(
            f"dominant{i}",
            Part(Box(he), material=MATERIALS["textured"], texture=_noise_texture(rng, 512)),
            pose((tx + slots[i][0] + dx, slots[i][1] + dy, h + he[2]), (0.0, 0.0, yaw)),
            "textured",
        )
        names.append(f"dominant{i}")
    return names


def _clutter(scene: Scene, rng: np.random.Generator, h: float, tx: float) -> None:
    """A second poster to the side and eight small textured distractors around the objects."""
    scene.add_object(
        "poster_side",
        Part(Box((0.3, 0.01, 0.25)), material=MATERIALS["textured"], texture=_noise_texture(rng, 512)),
        pose((tx + 0.1, 0.62, h + 0.3)),
        "textured",
    )
    ring = [(-0.22, -0.36), (-0.22, 0.36), (0.05, -0.38), (0.05, 0.38), (0.24, -0.32), (0.24, 0.32),
            (-0.25, 0.0), (0.26, 0.0)]
    for i, (x, y) in enumerate(ring):
        he = tuple(float(v) for v in rng.uniform(0.015, 0.04, 3))
        dx, dy = jitter(rng, 0.02)
        tex = _checkerboard(rng) if i % 2 else _noise_texture(rng, 128)
        scene.add_object(
            f"clutter{i}",
            Part(Box(he), material=MATERIALS["textured"], texture=tex),  # type: ignore[arg-type]
            pose((tx + x + dx, y + dy, h + he[2]), (0.0, 0.0, rng.uniform(-45.0, 45.0))),
            "textured",
        )


def build_grasp(client: int, rng: np.random.Generator, options: GraspOptions) -> Scene:
    """Seed 001 (Hojaij 2013): textured objects on a table (see the module doc for the layouts).

    Textures (checkerboards, smoothed noise with blobs and rectangles) give colour images many
    features to match. A WAM 4-DoF with a pan-tilt stands at x = 0; view ``desired`` looks at the
    objects from about 0.94 m (the camera pose of the WAM at :data:`GRASP_WAM_Q`).
    """
    scene = Scene("grasp", client, rng, options)
    h = options.table_height
    tx = 0.72
    layout = options.layout
    dominant = DOMINANT.get(layout, 0)
    n_boxes = options.objects if options.objects is not None else (
        1 if layout == "plain" else 0 if dominant else 3
    )
    targets = _dominant(scene, rng, dominant, h, tx)
    boxes = _boxes(scene, rng, n_boxes, h, tx)
    targets = targets or boxes
    if layout in CLUTTERED:
        _clutter(scene, rng, h, tx)
    if layout != "plain":
        scene.add_object(
            "poster",
            Part(Box((0.01, 0.5, 0.35)), material=MATERIALS["textured"], texture=_noise_texture(rng, 512)),
            pose((tx + 0.45, 0.0, h + 0.40)),
            "textured",
        )
    scene.add_object("table", table_parts(0.6, 0.9, h), pose((tx, 0.0, 0.0)), "wood")
    scene.add_object(
        "stand",
        Box((0.12, 0.12, options.robot_height / 2)),
        pose((0.0, 0.0, options.robot_height / 2)),
        "pedestal",
    )
    add_floor(scene, 8.0)
    from depthservo.hal.robot_models import wam4_pantilt

    base = pose((0.0, 0.0, options.robot_height))
    scene.views["desired"] = base @ wam4_pantilt().forward(GRASP_WAM_Q)
    scene.placements["wam4_pantilt"] = Placement(base, GRASP_WAM_Q, "desired")
    scene.info["objects"] = targets
    scene.info["table_center"] = (tx, 0.0, h)
    scene.info["layout"] = layout
    return scene
