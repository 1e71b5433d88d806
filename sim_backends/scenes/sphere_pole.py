"""Scene ``sphere_pole`` (seed 002, time-of-flight tracking): a 10 cm sphere on a pole with a
scriptable motion, in front of a pan-tilt on a table; view ``zero``: the camera at zero pan and tilt."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike
from pydantic import Field

from depthservo.hal.types import FloatArray
from depthservo.sim_backends.scenes.core import (
    MATERIALS,
    Box,
    Cylinder,
    Motion,
    Part,
    Placement,
    Scene,
    SceneOptions,
    Sphere,
    add_floor,
    table_parts,
)
from depthservo.sim_backends.scenes.geometry import DEG, look_at, pose


class SpherePoleOptions(SceneOptions):
    distance: float = Field(1.5, ge=0.5, le=6.0, description="start distance camera-sphere (m)")
    pan_offset_deg: float = Field(-15.0, description="start azimuth of the sphere from the camera axis (deg)")
    tilt_offset_deg: float = Field(
        -10.0, description="start elevation of the sphere from the camera axis (deg)"
    )
    radius: float = Field(0.05, gt=0.0, description="sphere radius (m): the paper's ball is ~10 cm wide")
    motion: str = Field("static", pattern="^(static|linear|circle)$", description="scripted motion")
    speed: float = Field(0.2, ge=0.0, description="speed of the scripted motion (m/s)")
    span: float = Field(1.0, gt=0.0, description="length of the linear back-and-forth path (m)")
    base_height: float = Field(0.75, description="height of the pan-tilt base (on a table) (m)")
    wall_distance: float = Field(4.0, gt=1.0, description="distance of the back wall (m)")


def build_sphere_pole(client: int, rng: np.random.Generator, options: SpherePoleOptions) -> Scene:
    """Seed 002 (time-of-flight tracking): a ~10 cm sphere on a thin pole in front of a pan-tilt.

    The pan-tilt base stands on a table at ``base_height``; at zero pan and tilt its camera looks
    along +x (view ``zero``). The sphere starts ``distance`` away at (``pan_offset_deg``,
    ``tilt_offset_deg``) from that axis (-15 deg, -10 deg: the paper's ~-20 deg would fall outside
    the 176x144 field of view of fx = 250.3 px, +-19 deg x +-16 deg). ``motion``: ``static``,
    ``linear`` (back and forth across the view along y at ``speed`` over ``span``) or ``circle``
    (in the y-z plane).
    Scripts of one's own: ``scene.set_motion("sphere", fn)`` with fn(t) -> position or pose.
    """
    scene = Scene("sphere_pole", client, rng, options)
    from depthservo.hal.robot_models import PanTiltMount

    m = PanTiltMount()
    cam = np.array([m.camera_offset[2], 0.0, options.base_height + m.pan_to_tilt - m.camera_offset[1]])
    pan, tilt = options.pan_offset_deg * DEG, options.tilt_offset_deg * DEG
    direction = np.array([math.cos(tilt) * math.cos(pan), math.cos(tilt) * math.sin(pan), math.sin(tilt)])
    centre0 = cam + options.distance * direction
    r = options.radius
    pole_len = max(centre0[2] - r, 0.05)
    parts = (
        Part(Sphere(r), (0.0, 0.0, 0.0), material=MATERIALS["red_ball"]),
        Part(Cylinder(0.008, pole_len), (0.0, 0.0, -r - pole_len / 2), material=MATERIALS["metal"]),
        Part(Cylinder(0.12, 0.02), (0.0, 0.0, -r - pole_len + 0.01), material=MATERIALS["pedestal"]),
    )
    scene.add_object("sphere", parts, pose(centre0), "red_ball")
    scene.add_object("table", table_parts(0.5, 0.5, options.base_height), pose((-0.05, 0.0, 0.0)), "wood")
    scene.add_object("back_wall", Box((0.05, 4.0, 1.5)), pose((options.wall_distance, 0.0, 1.5)), "wall")
    add_floor(scene, 8.0)
    scene.info["sphere_start"] = centre0.copy()
    scene.info["sphere_radius"] = r
    scene.info["camera_zero"] = cam.copy()
    if options.motion != "static" and options.speed > 0:
        scene.set_motion("sphere", sphere_motion(centre0, options.motion, options.speed, options.span))
    scene.placements["pan_tilt"] = Placement(pose((0.0, 0.0, options.base_height)), (0.0, 0.0), None)
    scene.views["zero"] = look_at(cam, cam + np.array([1.0, 0.0, 0.0]))
    return scene


def sphere_motion(start: ArrayLike, kind: str, speed: float, span: float) -> Motion:
    """Scripted sphere motions: ``linear`` back and forth along y, ``circle`` in the y-z plane."""
    c0 = np.asarray(start, dtype=np.float64).copy()
    if kind == "linear":
        period = 2.0 * span / speed

        def linear(t: float) -> FloatArray:
            phase = (t % period) / period
            s = span * (2 * phase if phase < 0.5 else 2 - 2 * phase)  # triangle wave 0 -> span -> 0
            return c0 + np.array([0.0, s, 0.0], dtype=np.float64)

        return linear
    if kind == "circle":
        radius = span / 2
        omega = speed / radius

        def circle(t: float) -> FloatArray:
            a = omega * t
            return c0 + radius * np.array([0.0, math.sin(a), 1.0 - math.cos(a)])

        return circle
    raise ValueError(f"unknown sphere motion {kind!r} (static, linear, circle)")
