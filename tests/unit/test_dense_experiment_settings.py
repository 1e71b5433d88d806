"""Seed-000 settings: the paper's start range, the view check, the law presets and stop policy."""

from __future__ import annotations

import math

import numpy as np
import pytest

from depthservo.controllers.dense_depth import DenseDepthLaw
from depthservo.controllers.dense_depth_pyramid import CoarseToFineLaw
from depthservo.controllers.specs import DenseDepthController, dense_policy, paper_dense_params
from depthservo.hal.kinematics import make_transform, so3_log
from depthservo.hal.types import CameraIntrinsics, DepthFrame
from depthservo.tools.experiments.dense_servo.params import DenseServoParams
from depthservo.tools.experiments.dense_servo.setup import (
    displacement,
    paper_displacement,
    random_displacement,
    view_fraction,
)


def test_paper_range_draws_per_axis() -> None:
    """|t| in 5-15 cm; the largest theta-u component in 5-22 deg, on every axis and both signs."""
    exp = DenseServoParams()
    largest, where = [], set()
    for seed in range(300):
        d = paper_displacement(np.random.default_rng(seed), exp)
        t = float(np.linalg.norm(d[:3, 3]))
        thetau = np.degrees(so3_log(d[:3, :3]))
        axis = int(np.argmax(np.abs(thetau)))
        assert 0.05 <= t <= 0.15
        assert 5.0 - 1e-9 <= abs(thetau[axis]) <= 22.0 + 1e-9
        largest.append(abs(thetau[axis]))
        where.add((axis, bool(thetau[axis] > 0)))
    assert len(where) == 6  # any axis, either sign
    assert max(largest) > 21.0 and min(largest) < 6.0  # the whole range, not the easy end


def test_easy_range_keeps_the_old_draws() -> None:
    exp = DenseServoParams(start_range="easy")
    for seed in range(20):
        d = random_displacement(np.random.default_rng(seed), exp)
        angle = math.degrees(float(np.linalg.norm(so3_log(d[:3, :3]))))
        assert 0.05 <= float(np.linalg.norm(d[:3, 3])) <= 0.15 and 5.0 <= angle <= 22.0


def _plane(intr: CameraIntrinsics, z: float = 1.0) -> DepthFrame:
    return DepthFrame(np.full(intr.shape, z, dtype=np.float32), intr, 0.0)


def test_view_fraction_from_geometry() -> None:
    intr = CameraIntrinsics(100.0, 100.0, 49.5, 39.5, 100, 80)
    ref = _plane(intr)
    assert view_fraction(ref, np.eye(4)) == 1.0
    # half the image width (0.5 m at 1 m) sideways: half of Z* leaves the image
    assert view_fraction(ref, make_transform((0.25, 0.0, 0.0), (0, 0, 0))) == pytest.approx(0.75, abs=0.02)
    # 30 cm nearer with an 0.8 m near range: nothing measurable
    assert view_fraction(ref, make_transform((0.0, 0.0, 0.3), (0, 0, 0)), depth_range=(0.8, 4.0)) == 0.0
    # an object in front of the whole view from the start hides Z*
    hidden = np.full(intr.shape, 0.5, dtype=np.float32)
    assert view_fraction(ref, np.eye(4), hidden) == 0.0
    assert view_fraction(ref, displacement((0, 0, 0), (0, 0, 10.0))) > 0.8  # rotation about the axis


def test_presets_and_partial_sections_refine_the_defaults() -> None:
    params = DenseDepthController.Params.model_validate({"policy": {"max_iterations": 50}})
    assert params.policy.max_iterations == 50
    assert params.policy.residual_floor == dense_policy().residual_floor  # not dropped
    assert params.policy.min_inlier_fraction == dense_policy().min_inlier_fraction
    assert isinstance(DenseDepthLaw(params.law)._params.coarse_to_fine.levels, int)
    paper = DenseDepthController.Params.model_validate({"preset": "paper", "law": {"gain": 3.0}})
    assert paper.law.interaction == paper_dense_params().interaction
    assert paper.law.max_depth_slope is None and paper.law.gain.far == 3.0
    assert paper.law.coarse_to_fine.levels == 1
    nested = DenseDepthController.Params.model_validate({"law": {"coarse_to_fine": {"switch_px": 2.0}}})
    assert nested.law.coarse_to_fine.levels == 3 and nested.law.coarse_to_fine.switch_px == 2.0
    assert CoarseToFineLaw(nested.law, DenseDepthLaw).c2f.switch_px == 2.0
    with pytest.raises(ValueError):
        DenseDepthController.Params.model_validate({"preset": "fast"})
