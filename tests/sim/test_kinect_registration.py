"""Depth registered to colour on a simulated Kinect with a depth/colour baseline, and the refusal
of unregistered depth for the laws that read depth at colour pixels (ibvs_points, two_phase)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip("pybullet")

from depthservo.controllers.controller import build_task
from depthservo.hal.config import parse_rig
from depthservo.hal.errors import ConfigError
from depthservo.hal.rig import build_rig
from depthservo.sim_backends.scenes.core import Quad, Sphere
from tests.cli import run_cli
from tests.sim.helpers import camera_looking_down, plane_pose, rig_config

ROOT = Path(__file__).resolve().parents[2]
BASELINE_M = 0.025  # the Kinect v1's IR camera beside its colour camera


def box_rig(make_rig, **params):
    cfg = rig_config(
        "empty",
        {"cam": {"kind": "depth_camera", "backend": "sim.kinect", "mount": {"parent": "world"},
                 "params": {"width": 320, "height": 240, "noise": False, **params}}},
        options={"floor": False},
    )
    rig = make_rig(cfg)
    cam, world = rig["cam"], rig.resource("sim.world")
    cam.place(camera_looking_down(0.0, 0.0, 2.0))
    world.scene.add_object("floor", Quad(5.0, 5.0), plane_pose((0, 0, 0), (0, 0, 0)), "floor")
    world.scene.add_object("ball", Sphere(0.2), plane_pose((0.03, -0.02, 0.6), (0, 0, 0)), "wood")
    return cam


def top_centroid(depth: np.ndarray) -> np.ndarray:
    """Centroid (u, v) of the ball (a 20 cm sphere 1.2-1.4 m away; the floor is at 2 m)."""
    v, u = np.nonzero((depth > 0) & (depth < 1.7))
    return np.array([u.mean(), v.mean()])


def test_registration_error_on_the_baseline_camera_is_below_a_pixel(make_rig) -> None:
    """The IR camera 2.5 cm beside the colour camera: raw depth sees a ball 1.2-1.4 m away
    f b / Z = 5-5.5 px off at 320x240; registered, its depth lands on the colour pixels within 1 px
    (forward mapping to the nearest pixel: at most 0.5 px per point; measured 0.26 px)."""
    raw = box_rig(make_rig, depth_baseline_m=BASELINE_M, registered=False)
    reg = box_rig(make_rig, depth_baseline_m=BASELINE_M, registered=True)
    assert not raw.registered_depth and reg.registered_depth
    f_raw, f_reg = raw.read(), reg.read()
    truth = reg.last_render.z  # the exact depth seen from the colour camera
    np.testing.assert_array_equal(f_reg.color, reg.last_render.rgb)
    offset = np.linalg.norm(top_centroid(f_raw.depth) - top_centroid(truth))
    error = np.linalg.norm(top_centroid(f_reg.depth) - top_centroid(truth))
    fb_over_z = raw.intrinsics.fx * BASELINE_M / 1.3
    assert offset == pytest.approx(fb_over_z, abs=1.0)
    assert error < 1.0, f"registration error {error:.2f} px"
    both = (f_reg.depth > 0) & (truth > 0)
    assert both.mean() > 0.9  # holes only in the IR camera's occlusion shadow of the ball
    assert np.median(np.abs(f_reg.depth[both] - truth[both])) < 1e-3


def test_colour_pixel_laws_refuse_unregistered_depth(tmp_path: Path) -> None:
    """A rig pairing ibvs_points with raw (unregistered) depth fails to build: one line naming the
    camera's key and the fix."""
    rig = ROOT / "configs" / "pa10_kinect_ibvs_sim.yaml"
    proc = run_cli(
        "run", str(rig), "--resolution", "160x120", "--out", str(tmp_path),
        "--set", "devices.camera.params.depth_baseline_m=0.025",
        "--set", "devices.camera.params.registered=false",
    )
    assert proc.returncode == 1
    lines = [ln for ln in proc.stderr.splitlines() if "devices.camera.params" in ln]
    assert len(lines) == 1 and "not registered to colour" in lines[0] and "registered: true" in lines[0]
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize(
    ("rig_file", "camera"), [("pa10_kinect_ibvs_sim.yaml", "camera"), ("wam_kinect_two_phase.yaml", None)]
)
def test_the_check_is_made_when_the_task_is_built(rig_file: str, camera: str | None) -> None:
    data = yaml.safe_load((ROOT / "configs" / rig_file).read_text())
    assert data["controller"]["type"] in ("ibvs_points", "two_phase")
    name = camera or data["controller"]["devices"]["camera"]
    data["devices"][name]["params"].update(width=160, height=120, depth_baseline_m=BASELINE_M)
    for register, refused in ((True, False), (False, True)):
        data["devices"][name]["params"]["registered"] = register
        config = parse_rig(data, rig_file)
        with build_rig(config) as rig:
            if refused:
                with pytest.raises(ConfigError, match=rf"devices\.{name}\.params: controller"):
                    build_task(config, rig.devices, rig_file)
            else:
                assert build_task(config, rig.devices, rig_file).law is not None
