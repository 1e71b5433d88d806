"""``depthservo bench sensor-realism``: the simulated Kinect against the real one, same statistics.

The statistics of :mod:`depthservo.tools.sensor_stats` are computed on the real Kinect frames of
TUM fr1/xyz (``$DEPTHSERVO_TUM_DIR``, default ../shared/data/tum_fr1_xyz) and on the simulated
Kinect (``sim.kinect`` with its default parameters, 640x480) looking at a desk scene with a
comparable depth range (0.55-3.3 m: a desk seen from 1.35 m, a monitor with a black screen,
books, a keyboard, a cup, a wall with a doorway, cabinets), from twelve poses of a camera moving
like the TUM one (+-8 cm, +-4 deg).

The simulated camera writes its frames as the TUM camera did (:data:`TUM_OUTPUT`: millimetres,
registration margins). Figures:

* ``noise_ratio_by_bin``: model / real axial noise per depth bin (bins with >= 100 real tiles);
  ``noise_ratio_max_dev``: the largest |ratio - 1|;
* ``lag1_real`` / ``lag1_model``: lag-1 correlation of the noise along rows and columns;
* ``step_ratio``: model / real level step in 1/z; ``min_range_m``: the model's minimum range
  (``min_depth_real_m``: the real frames' 0.1 % depth quantile, the scene's nearest surfaces);
* ``edge_keep_real`` / ``edge_keep_model``: depth edges keeping their pixels on the side away
  from the projector's shadow; ``holes_real`` / ``holes_model`` (isolated holes per frame),
  ``surface_dropout_*``, ``mixed_*``, ``near_fraction_*``.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from depthservo.hal.config import parse_rig
from depthservo.hal.rig import build_rig
from depthservo.tools.sensor_stats import DepthStats, depth_stats

log = logging.getLogger(__name__)

MIN_TILES = 100
#: How the TUM frames were written, on top of the sensor (``depthservo calibrate-noise`` finds
#: these): OpenNI's millimetre depths, registered to the colour camera 2.5 cm towards the
#: projector, which moves the holes at edges and leaves margins without depth. The sensor's own
#: parameters are ``sim.kinect``'s defaults.
TUM_OUTPUT: dict[str, Any] = {
    "depth_unit_m": 0.001,
    "registration_baseline_m": 0.025,
    "invalid_border_px": (8, 52, 39, 3),
}


def tum_dir() -> Path:
    """The TUM fr1/xyz excerpt: ``$DEPTHSERVO_TUM_DIR`` or ../shared/data/tum_fr1_xyz."""
    default = Path(__file__).resolve().parents[3] / "shared" / "data" / "tum_fr1_xyz"
    return Path(os.environ.get("DEPTHSERVO_TUM_DIR", default))


def desk_rig(params: dict[str, Any] | None = None, seed: int = 0) -> dict[str, Any]:
    """A rig with one world-mounted simulated Kinect (640x480 unless ``params`` say otherwise)."""
    cam_params = {"width": 640, "height": 480, "noise": True, **(params or {})}
    return {
        "name": "sensor_realism",
        "simulation": {"scene": "empty", "seed": seed, "options": {"floor": True}},
        "devices": {
            "cam": {
                "kind": "depth_camera",
                "backend": "sim.kinect",
                "params": cam_params,
                "mount": {"parent": "world"},
            }
        },
    }


def build_desk(scene: Any) -> None:
    """Desk clutter at 0.55-3.5 m from a camera at (0, 0, 1.35) looking along +x, 30 deg down.

    A desk (0.3-1.7 m ahead, top 0.75 m high) with a monitor whose black screen returns little
    infrared, books, a keyboard, a cup and a box; a wall 2.3 m ahead with a doorway on the left
    (0.4-1.6 m to the left) onto a wall 3.1 m ahead; a cabinet in the doorway and one on the right.
    """
    from depthservo.sim_backends.scenes.core import Box, Cylinder, Material, Quad
    from depthservo.sim_backends.scenes.geometry import pose

    screen = Material("screen", (0.04, 0.04, 0.05, 1.0), reflectivity=0.08, specular=0.6)
    add = scene.add_object
    add("desk", Box((0.7, 0.9, 0.02)), pose((1.0, 0.0, 0.73)), "white_fabric")
    add("wall_right", Quad(1.5, 1.5), pose((2.3, -0.7, 1.5), (0, -90, 0)), "wall")
    add("wall_left", Quad(1.5, 0.3), pose((2.3, 1.9, 1.5), (0, -90, 0)), "wall")
    add("lintel", Box((0.05, 0.6, 0.3)), pose((2.3, 1.0, 2.3)), "wall")
    add("back_wall", Quad(1.5, 1.5), pose((3.1, 1.0, 1.5), (0, -90, 0)), "wall")
    add("cabinet_far", Box((0.15, 0.3, 0.8)), pose((2.75, 1.05, 0.8), (0, 0, 8)), "wood")
    add("cabinet", Box((0.2, 0.35, 0.6)), pose((2.0, -1.0, 0.6), (0, 0, -10)), "door")
    w_T_monitor = pose((1.1, -0.3, 1.03), (0, -6, 15))
    add("monitor", Box((0.03, 0.27, 0.17)), w_T_monitor, "pedestal")
    add("screen", Quad(0.16, 0.25), w_T_monitor @ pose((-0.031, 0.0, 0.0), (0, -90, 0)), screen)
    add("stand", Box((0.03, 0.03, 0.1)), pose((1.13, -0.3, 0.83)), "metal")
    add("keyboard", Box((0.08, 0.22, 0.015)), pose((0.68, -0.25, 0.765), (0, 0, 10)), "white_paper")
    add("book1", Box((0.12, 0.09, 0.02)), pose((0.6, 0.35, 0.77), (0, 0, 25)), "blue_plastic")
    add("book2", Box((0.11, 0.08, 0.03)), pose((0.95, 0.25, 0.78), (0, 0, -10)), "yellow_cardboard")
    add("book3", Box((0.1, 0.07, 0.025)), pose((0.45, 0.05, 0.775), (0, 0, 40)), "red_plastic")
    add("cup", Cylinder(0.04, 0.1), pose((0.8, 0.02, 0.8)), "white_paper")
    add("box", Box((0.08, 0.06, 0.09)), pose((1.05, 0.5, 0.84), (0, 0, 30)), "white_fabric")
    add("phone", Box((0.09, 0.05, 0.04)), pose((0.42, 0.4, 0.79), (0, 0, -20)), "white_fabric")


def desk_poses(n: int, seed: int = 0) -> list[NDArray[np.float64]]:
    """``n`` camera poses around (0, 0, 1.35) looking at the desk, 30 deg down (+-8 cm, +-4 deg)."""
    from depthservo.sim_backends.scenes.geometry import look_at

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        eye = np.array([0.0, 0.0, 1.35]) + rng.uniform(-0.08, 0.08, 3)
        target = np.array([1.0, 0.0, 1.35 - math.tan(math.radians(30))]) + rng.uniform(-0.07, 0.07, 3)
        out.append(look_at(eye, target))
    return out


def sim_desk_frames(
    n: int = 12, params: dict[str, Any] | None = None, seed: int = 0
) -> Iterator[NDArray[np.float32]]:
    """Depth frames of the simulated Kinect over the desk, rounded like a TUM PNG (1/5000 m)."""
    from depthservo.sim_backends.cameras import SimCamera

    rig = build_rig(parse_rig(desk_rig(params, seed), "<sensor-realism>"))
    try:
        rig.activate()
        cam = rig["cam"]
        assert isinstance(cam, SimCamera)
        build_desk(rig.resource("sim.world").scene)
        for i, w_T_c in enumerate(desk_poses(n, seed)):
            cam.place(w_T_c)
            frame = cam.capture(sequence=i)
            yield (np.rint(frame.depth.astype(np.float64) * 5000.0) / 5000.0).astype(np.float32)
    finally:
        rig.close()


def real_frames(folder: Path | None = None) -> Iterator[NDArray[np.float32]]:
    """The depth frames of a TUM folder (metres)."""
    from depthservo.hal.cameras.tum_format import DEPTH_SCALE, load_sequence, read_depth_png

    seq = load_sequence(folder or tum_dir())
    for i in range(len(seq.depth)):
        yield read_depth_png(seq.depth_path(i), seq.depth_scale or DEPTH_SCALE)


def compare(real: DepthStats, model: DepthStats, min_range_m: float) -> dict[str, object]:
    """The bench's figures from the two sets of statistics."""
    ratios = {}
    for rb, mb in zip(real.bins, model.bins, strict=True):
        if rb.tiles >= MIN_TILES:
            key = f"{rb.lo:.2f}-{rb.hi:.2f}"
            ratios[key] = round(mb.noise_m / rb.noise_m, 3) if mb.tiles else None
    devs = [abs(r - 1.0) for r in ratios.values() if r is not None]
    step = (model.level_step / real.level_step) if (model.level_step and real.level_step) else None
    return {
        "noise_ratio_by_bin": ratios,
        "noise_ratio_max_dev": round(max(devs), 3) if devs else None,
        "lag1_real": [round(real.lag1_row, 3), round(real.lag1_col, 3)],
        "lag1_model": [round(model.lag1_row, 3), round(model.lag1_col, 3)],
        "step_ratio": round(step, 5) if step else None,
        "min_range_m": min_range_m,
        "min_depth_real_m": real.min_depth_m,
        "edge_keep_real": round(real.edge_keep, 3),
        "edge_keep_model": round(model.edge_keep, 3),
        "holes_real": round(real.holes_per_frame, 2),
        "holes_model": round(model.holes_per_frame, 2),
        "surface_dropout_real": round(real.surface_dropout, 4),
        "surface_dropout_model": round(model.surface_dropout, 4),
        "mixed_real": round(real.mixed_fraction, 4),
        "mixed_model": round(model.mixed_fraction, 4),
        "near_fraction_real": round(real.near_fraction, 3),
        "near_fraction_model": round(model.near_fraction, 3),
    }


def run(quick: bool = False) -> dict[str, object]:
    from depthservo.hal.errors import ConfigError
    from depthservo.sim_backends.cameras import KinectParams

    folder = tum_dir()
    if not (folder / "depth.txt").is_file():
        raise ConfigError(str(folder), "", "TUM fr1/xyz excerpt not found: set DEPTHSERVO_TUM_DIR")
    real = depth_stats(real_frames(folder))
    model = depth_stats(sim_desk_frames(8 if quick else 12, TUM_OUTPUT))
    return compare(real, model, float(KinectParams.model_fields["min_range"].default))
