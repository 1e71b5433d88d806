"""The compiled passes of the dense law (depthservo.controllers.dense_kernels) against the
straightforward float64 reference (depthservo.controllers.dense_depth_reference) and numpy."""

from __future__ import annotations

import numpy as np
import pytest

from depthservo.controllers import dense_kernels as kernels
from depthservo.controllers.base import StepStatus
from depthservo.controllers.dense_depth import DenseDepthLaw, DenseDepthParams
from depthservo.controllers.dense_depth_reference import reference_step
from depthservo.hal.kinematics import make_transform
from depthservo.hal.types import DepthFrame
from tests.unit.analytic_scene import Scene, kinect_intrinsics, tabletop_scene


@pytest.fixture(scope="module")
def scene() -> Scene:
    return tabletop_scene()


@pytest.mark.parametrize("interaction", ["current", "desired", "mean"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_compiled_law_matches_reference_on_random_masks_and_occlusions(
    scene: Scene, interaction: str, seed: int
) -> None:
    """Random missing pixels in both maps, a missing block in the reference and an occluding
    patch 0.3-0.6 m in front of the current map's surface: the twist within 1e-4 relative."""
    rng = np.random.default_rng(seed)
    intr = kinect_intrinsics(160, 120)
    params = DenseDepthParams(interaction=interaction)
    law = DenseDepthLaw(params)
    depth_ref = scene.render(np.eye(4), intr).depth.copy()
    depth_ref[rng.random(depth_ref.shape) < rng.uniform(0.02, 0.2)] = 0.0
    r0, c0 = rng.integers(10, 80), rng.integers(10, 120)
    depth_ref[r0 : r0 + 12, c0 : c0 + 20] = 0.0
    reference = DepthFrame(depth_ref.astype(np.float32), intr, 0.0)
    t = rng.uniform(-0.03, 0.03, 3)
    rpy = np.deg2rad(rng.uniform(-3.0, 3.0, 3))
    depth = scene.render(make_transform(t, rpy), intr).depth.copy()
    depth += rng.normal(0.0, 0.001, depth.shape).astype(np.float32) * (depth > 0)
    depth[rng.random(depth.shape) < rng.uniform(0.02, 0.2)] = 0.0
    r1, c1 = rng.integers(10, 70), rng.integers(10, 110)
    patch = depth[r1 : r1 + 25, c1 : c1 + 35]
    patch[patch > 0] -= rng.uniform(0.3, 0.6)  # an object in front of the scene
    frame = DepthFrame(depth.astype(np.float32), intr, 0.1, sequence=1)
    out = law.step(frame, reference)
    want = reference_step(frame, reference, params)
    assert out.status == want.status == StepStatus.OK
    assert out.info["rejected_fraction"] > 0.0  # the occluder is seen and rejected
    v, v_ref = out.twist.vector, want.twist
    assert np.linalg.norm(v - v_ref) <= 1e-4 * np.linalg.norm(v_ref), (v, v_ref)
    assert abs(out.info["valid_pixels"] - want.valid_pixels) <= 2e-4 * want.valid_pixels


def _keys(values: np.ndarray) -> np.ndarray:
    """The order-preserving uint32 keys of float32 values (as the compiled pass packs them)."""
    bits = np.ascontiguousarray(values, dtype=np.float32).view(np.uint32)
    return np.where(bits >> 31, ~bits, bits | np.uint32(0x80000000)).astype(np.uint32)


def _median(values: np.ndarray) -> float:
    s = np.sort(values)
    n = s.size
    return 0.5 * (float(s[(n - 1) // 2]) + float(s[n // 2]))


@pytest.mark.parametrize(
    "kind", ["normal", "offset", "ties", "constant", "tiny", "outliers", "negative", "two"]
)
@pytest.mark.parametrize("n", [2, 7, 300, 5000, 60001])
def test_radix_median_and_mad_are_exact(kind: str, n: int) -> None:
    """Median and MAD (of |e - med| rounded to float32) equal numpy's sort, bit for bit."""
    rng = np.random.default_rng(n)
    a = {
        "normal": lambda: rng.normal(0.0, 0.01, n),
        "offset": lambda: 0.05 + rng.normal(0.0, 0.002, n),  # one radix bucket holds most values
        "ties": lambda: rng.integers(-3, 4, n) * 1e-3,
        "constant": lambda: np.full(n, 0.0123),
        "tiny": lambda: rng.normal(0.0, 1e-30, n),
        "outliers": lambda: np.where(rng.random(n) < 0.3, 0.5, rng.normal(0.0, 0.003, n)),
        "negative": lambda: -np.abs(rng.standard_cauchy(n)),
        "two": lambda: np.where(np.arange(n) % 2 == 0, -1.0, 2.0),
    }[kind]().astype(np.float32)
    keys = _keys(a)
    lanes = np.zeros((1, 4, 4096), dtype=np.int32)
    lanes[0, 0] = np.bincount(keys >> 20, minlength=4096)
    med, mad = kernels.median_mad(keys, n, lanes, np.empty(n, dtype=np.uint32))
    assert med == _median(a)
    assert mad == _median(np.abs(a - np.float32(med)))
