"""The coarse-to-fine dense law (depthservo.controllers.dense_depth_pyramid) on analytic depth maps."""

from __future__ import annotations

import math

import numpy as np
import pytest

from depthservo.controllers.base import StepStatus
from depthservo.controllers.dense_depth import DenseDepthLaw, DenseDepthParams
from depthservo.controllers.dense_depth_pyramid import CoarseToFine, downsample, image_motion_px
from depthservo.controllers.specs import tuned_dense_params
from depthservo.hal.kinematics import make_transform, pose_error, se3_exp
from depthservo.hal.types import CameraIntrinsics, DepthFrame
from tests.unit.analytic_scene import Scene, kinect_intrinsics, tabletop_scene


@pytest.fixture(scope="module")
def scene() -> Scene:
    return tabletop_scene()


def test_downsample_is_the_block_mean_of_valid_pixels() -> None:
    z = np.array([[1.0, 3.0, 0.0, 0.0], [0.0, 2.0, 0.0, 0.0]], dtype=np.float32)
    out = downsample(z)
    assert out.shape == (1, 2)
    assert out[0, 0] == pytest.approx(2.0)  # (1 + 3 + 2) / 3: the missing pixel is not a zero depth
    assert out[0, 1] == 0.0  # no valid pixel: no value
    blurred = downsample(np.full((40, 60), 1.5, dtype=np.float32), blur_px=1.0)
    np.testing.assert_allclose(blurred, 1.5, rtol=1e-6)  # the border is not pulled towards 0


def test_pyramid_intrinsics_keep_the_geometry(scene: Scene) -> None:
    """A coarse level is the same view: its map matches a rendering at its own intrinsics."""
    intr = kinect_intrinsics(160, 120)
    law = DenseDepthLaw(tuned_dense_params())
    fine = scene.render(np.eye(4), intr).frame()
    law.step(fine, fine)
    assert law._c2f is not None
    levels = law._c2f.pyramid(fine)
    assert [f.intrinsics.width for f in levels] == [40, 80, 160]
    coarse = levels[1]
    assert coarse.intrinsics == intr.scaled(80, 60)
    direct = scene.render(np.eye(4), coarse.intrinsics)
    inside = direct.interior(3) & (coarse.depth > 0)
    assert np.median(np.abs(coarse.depth[inside] - direct.depth[inside])) < 2e-3


def test_image_motion_of_a_lateral_translation() -> None:
    intr = CameraIntrinsics(100.0, 100.0, 39.5, 29.5, 80, 60)
    d = np.array([0.02, 0.0, 0.0, 0.0, 0.0, 0.0])  # 2 cm sideways at 1 m: 2 px everywhere
    assert image_motion_px(d, intr, 1.0) == pytest.approx(2.0)
    spin = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.01])  # about the optical axis: the corners move most
    assert image_motion_px(spin, intr, 1.0) == pytest.approx(0.01 * math.hypot(39.5, 29.5), rel=1e-6)


def test_coarse_levels_command_far_from_the_goal_and_the_full_resolution_near_it(scene: Scene) -> None:
    intr = kinect_intrinsics(160, 120)
    reference = scene.render(np.eye(4), intr).frame()
    law = DenseDepthLaw(tuned_dense_params())
    far = law.step(scene.render(make_transform((0.10, -0.06, 0.05), np.radians((6, 8, 10))), intr).frame(),
                   reference)
    assert far.status == StepStatus.OK and far.info["level"] == 2 and far.info["level_motion_px"] > 1.0
    assert far.info["weights"].shape == intr.shape  # display images at the input size
    near_pose = make_transform((0.001, 0.0, 0.0), (0.0, 0.0, 0.0))
    near = law.step(scene.render(near_pose, intr).frame(), reference)
    assert near.info["level"] == 0
    single = DenseDepthLaw(tuned_dense_params().model_copy(update={"coarse_to_fine": CoarseToFine()}))
    alone = single.step(scene.render(near_pose, intr).frame(), reference)
    np.testing.assert_allclose(near.twist.vector, alone.twist.vector, rtol=1e-6, atol=1e-12)


def test_pyramid_law_converges_in_closed_loop(scene: Scene) -> None:
    intr = kinect_intrinsics(160, 120)
    reference = scene.render(np.eye(4), intr).frame()
    law = DenseDepthLaw(tuned_dense_params())
    pose = make_transform((0.09, -0.08, 0.06), np.radians((4.0, -20.0, 9.0)))
    levels = []
    for i in range(120):
        out = law.step(scene.render(pose, intr).frame(sequence=i), reference)
        levels.append(out.info["level"])
        pose = pose @ se3_exp(out.twist.vector, 0.1)
    t, r = pose_error(np.eye(4), pose)
    assert t < 1e-3 and math.degrees(r) < 0.1, (t, math.degrees(r))
    assert levels[0] > 0 and levels[-1] == 0


def test_bad_inputs_go_to_the_full_resolution_law() -> None:
    law = DenseDepthLaw(DenseDepthParams(coarse_to_fine=CoarseToFine(levels=3)))
    intr = kinect_intrinsics(160, 120)
    frame = DepthFrame(np.ones(intr.shape, dtype=np.float32), intr, 0.0)
    assert law.step(frame, None).status == StepStatus.NO_REFERENCE
    other = DepthFrame(np.ones((60, 80), dtype=np.float32), intr.scaled(80, 60), 0.0)
    assert law.step(frame, other).status == StepStatus.MISMATCHED_INPUT
