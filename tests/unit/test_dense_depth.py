"""Tests of the dense depth-map servoing law (depthservo.controllers.dense_depth), on analytic depth maps.

Scenes are planes and spheres ray-cast exactly in numpy (tests/unit/analytic_scene.py), so the
true depth change under a camera motion is known to machine precision.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError as PydanticValidationError

from depthservo.controllers.base import StepStatus
from depthservo.controllers.dense_depth import (
    DenseDepthLaw,
    DenseDepthParams,
    interaction_matrix,
    masked_gradient,
    masked_smooth,
    tukey_weights,
    valid_mask,
)
from depthservo.controllers.dense_depth_reference import reference_interaction, reference_step
from depthservo.controllers.robust import masked_median
from depthservo.controllers.task import ConvergenceMonitor, StopPolicy, StopReason
from depthservo.hal.kinematics import make_transform, pose_error, se3_exp, so3_exp
from depthservo.hal.types import CameraIntrinsics, DepthFrame, Frame
from tests.unit.analytic_scene import OCCLUDER_ID, Plane, Scene, Sphere, kinect_intrinsics, tabletop_scene

AXES = ("vx", "vy", "vz", "wx", "wy", "wz")


@pytest.fixture(scope="module")
def scene() -> Scene:
    return tabletop_scene()


def _frame(depth: np.ndarray, intr: CameraIntrinsics, seq: int = 0) -> DepthFrame:
    return DepthFrame(np.ascontiguousarray(depth, dtype=np.float32), intr, 0.0, sequence=seq)


def _assert_held(out, status: StepStatus) -> None:  # type: ignore[no-untyped-def]
    assert out.status == status
    assert out.twist is not None and out.twist.frame == Frame.CAMERA
    assert np.array_equal(out.twist.vector, np.zeros(6))
    assert not out.moving
    assert isinstance(out.info.get("reason"), str) and out.info["reason"]


# ------------------------------------------------------------------------------------------
# Interaction matrix against finite differences (the acceptance test of the issue)
# ------------------------------------------------------------------------------------------


def test_interaction_matrix_matches_finite_differences_of_ray_cast_depth(scene: Scene) -> None:
    """dZ/dt at fixed pixels, by central differences of exact renders after a small twist along
    each axis, against L_Z v (eq. 6-11), on pixels at least 3 px away from any depth edge or
    crease, at 320 x 240.

    * with the exact gradients of the surfaces: max error < 1e-5 (per unit twist; observed
      ~1e-6): the formula and its signs are right, the flipped sign of the gradient terms is
      off by > 0.1 (so the test discriminates);
    * with the law's own preprocessing (masked 3x3 Gaussian + masked 3x3 derivative of the
      float32 map): median error < 1e-3 and 95th percentile < 5e-2 of the RMS depth rate
      (observed 2e-5..2e-4 and 3e-3..1.5e-2; curved rims dominate the tail).
    """
    intr = kinect_intrinsics(320, 240)
    r0 = scene.render(np.eye(4), intr)
    x, y = intr.normalised_grid()
    m = valid_mask(r0.depth)
    zs = masked_smooth(r0.depth, m)
    zx, zy, support = masked_gradient(zs, m, intr.fx, intr.fy)
    L_exact = interaction_matrix(r0.depth64, r0.zx, r0.zy, x, y)
    L_law = interaction_matrix(zs, zx, zy, x, y)
    # Flipped gradient terms: L_PZ + Z_x L_x + Z_y L_y = 2 L_PZ - L_Z.
    z64 = r0.depth64
    L_pz = np.stack([0 * x, 0 * x, -np.ones_like(x), -y * z64, x * z64, 0 * x], -1).reshape(-1, 6)
    L_flipped = 2 * L_pz - L_exact
    dt = 1e-5
    for k, axis in enumerate(AXES):
        v = np.zeros(6)
        v[k] = 1.0
        plus, minus = scene.render(se3_exp(v, dt), intr), scene.render(se3_exp(v, -dt), intr)
        away = r0.interior(3) & plus.interior(3) & minus.interior(3) & support
        assert away.mean() > 0.5
        rate = ((plus.depth64 - minus.depth64) / (2 * dt))[away]
        rms = float(np.sqrt(np.mean(rate**2)))
        assert rms > 0.1, f"{axis}: the scene must respond to this motion"
        err_exact = np.abs((L_exact @ v).reshape(intr.shape)[away] - rate)
        err_law = np.abs((L_law @ v).reshape(intr.shape)[away] - rate) / rms
        err_flip = np.abs((L_flipped @ v).reshape(intr.shape)[away] - rate) / rms
        assert err_exact.max() < 1e-5, f"{axis}: exact-gradient L_Z off by {err_exact.max():.2e}"
        assert np.median(err_law) < 1e-3, f"{axis}: median {np.median(err_law):.2e}"
        assert np.percentile(err_law, 95) < 5e-2, f"{axis}: p95 {np.percentile(err_law, 95):.2e}"
        assert np.median(err_flip) > 0.1 or axis == "vz", f"{axis}: flipped sign not detected"


def test_interaction_matrix_equals_the_literal_eq7_sum() -> None:
    rng = np.random.default_rng(4)
    n = 500
    Z, Zx, Zy = rng.uniform(0.3, 5, n), rng.normal(size=n), rng.normal(size=n)
    x, y = rng.uniform(-0.6, 0.6, n), rng.uniform(-0.5, 0.5, n)
    L = interaction_matrix(Z, Zx, Zy, x, y)
    assert L.shape == (n, 6)
    np.testing.assert_allclose(L, reference_interaction(Z, Zx, Zy, x, y), rtol=1e-12, atol=1e-12)
    # A flat fronto-parallel map only sees vz and the tilts: L = L_PZ = [0 0 -1 -yZ xZ 0].
    L0 = interaction_matrix(Z, 0 * Z, 0 * Z, x, y)
    np.testing.assert_allclose(L0, np.stack([0 * Z, 0 * Z, -np.ones(n), -y * Z, x * Z, 0 * Z], 1), atol=1e-15)
    with pytest.raises(ValueError, match="same number"):
        interaction_matrix(Z, Zx, Zy, x, y[:-1])


# ------------------------------------------------------------------------------------------
# Preprocessing
# ------------------------------------------------------------------------------------------


def test_masked_smoothing_uses_valid_neighbours_only() -> None:
    d = np.full((20, 30), 2.0, dtype=np.float32)
    d[5:9, 10:14] = 0.0  # a hole
    d[15, 3] = np.nan
    m = valid_mask(d)
    assert not m[6, 11] and not m[15, 3] and m[0, 0]
    s = masked_smooth(d, m)
    np.testing.assert_allclose(s[m], 2.0, rtol=1e-6)  # constants survive holes and borders
    assert np.all(s[~m] == 0.0)
    # A ramp stays a ramp inside (binomial filter is exact on linear functions).
    u = np.arange(30, dtype=np.float32)
    ramp = np.broadcast_to(1.0 + 0.01 * u, (20, 30)).copy()
    sr = masked_smooth(ramp, np.ones_like(ramp, dtype=bool))
    np.testing.assert_allclose(sr[1:-1, 1:-1], ramp[1:-1, 1:-1], rtol=1e-6)


def test_masked_gradient_exact_on_ramps_and_never_invented() -> None:
    h, w = 24, 32
    u = np.arange(w, dtype=np.float64)
    v = np.arange(h, dtype=np.float64)[:, None]
    ramp = (1.0 + 0.01 * u + 0.02 * v).astype(np.float32)
    m = np.ones((h, w), dtype=bool)
    m[10, 10:20] = False  # a line of holes: neighbours keep the pairs that remain
    m[3, 25] = False
    zx, zy, sup = masked_gradient(ramp, m, fx=100.0, fy=50.0)
    # Support, by brute force: valid, and at least one valid central pair in each direction.
    def ok(r: int, c: int) -> bool:
        return 0 <= r < h and 0 <= c < w and bool(m[r, c])

    expected = np.array(
        [
            [
                ok(r, c)
                and any(ok(r + k, c - 1) and ok(r + k, c + 1) for k in (-1, 0, 1))
                and any(ok(r - 1, c + k) and ok(r + 1, c + k) for k in (-1, 0, 1))
                for c in range(w)
            ]
            for r in range(h)
        ]
    )
    assert np.array_equal(sup, expected)
    assert not sup[0].any() and not sup[:, -1].any()  # no pair across the image border
    assert not sup[9, 11:19].any() and sup[9, 10]  # no vertical pair across the line of holes
    np.testing.assert_allclose(zx[sup], 100.0 * 0.01, rtol=1e-4)
    np.testing.assert_allclose(zy[sup], 50.0 * 0.02, rtol=1e-4)
    # An isolated valid pixel has no valid pair: no gradient, not supported.
    lone = np.zeros((h, w), dtype=bool)
    lone[12, 12] = True
    zx1, zy1, sup1 = masked_gradient(ramp, lone, 100.0, 100.0)
    assert not sup1.any() and not zx1.any() and not zy1.any()
    # A vertical 1-pixel line has y pairs but no x pairs: dropped (support needs both).
    line = np.zeros((h, w), dtype=bool)
    line[:, 7] = True
    assert not masked_gradient(ramp, line, 1.0, 1.0)[2].any()


# ------------------------------------------------------------------------------------------
# Robust statistics
# ------------------------------------------------------------------------------------------


def test_tukey_weights_follow_eq13() -> None:
    rng = np.random.default_rng(0)
    r = rng.normal(0.01, 0.002, 2001)
    r[:50] = 0.5  # gross outliers
    w = tukey_weights(r)
    med = np.median(r)
    sigma = 1.4826 * np.median(np.abs(r - med))
    u = (r - med) / sigma
    expected = np.where(np.abs(u) <= 4.6851, (1 - (u / 4.6851) ** 2) ** 2, 0.0)
    np.testing.assert_allclose(w, expected, atol=1e-12)
    assert np.all(w[:50] == 0.0)
    assert w[np.argmin(np.abs(r - med))] > 0.999
    # NaN entries are ignored by the statistics and get weight 0.
    rn = r.copy()
    rn[100] = np.nan
    wn = tukey_weights(rn)
    assert wn[100] == 0.0 and np.all(np.isfinite(wn))
    # MAD = 0: only the residuals equal to the median survive (the sigma -> 0 limit); a floor
    # on sigma keeps near-median residuals.
    flat = np.array([0.0] * 10 + [1e-4, 0.3])
    assert list(tukey_weights(flat)) == [1.0] * 10 + [0.0, 0.0]
    wf = tukey_weights(flat, min_scale=1e-3)
    assert wf[10] > 0.99 and wf[11] == 0.0


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(1, 30000),
    nan_fraction=st.floats(0.0, 0.9),
    kind=st.sampled_from(["normal", "ties", "sorted", "cauchy"]),
    seed=st.integers(0, 2**31),
)
def test_masked_median_is_exact(n: int, nan_fraction: float, kind: str, seed: int) -> None:
    rng = np.random.default_rng(seed)
    a = {
        "normal": lambda: rng.normal(size=n),
        "ties": lambda: rng.integers(0, 4, size=n).astype(float),
        "sorted": lambda: np.sort(rng.normal(size=n)),
        "cauchy": lambda: rng.standard_cauchy(size=n),
    }[kind]().astype(np.float32)
    a[rng.random(n) < nan_fraction] = np.nan
    finite = a[~np.isnan(a)]
    got = masked_median(a)
    if finite.size == 0:
        assert math.isnan(got)
    else:
        assert got == pytest.approx(float(np.median(finite)), rel=1e-6, abs=1e-9)


# ------------------------------------------------------------------------------------------
# The fast law against the straightforward reference (the oracle of the benchmark)
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("interaction", ["current", "desired", "mean"])
@pytest.mark.parametrize(
    "options",
    [{}, {"lm_damping": 0.3}, {"gain": {"a": 3.0, "b": 40.0, "c": 1.0}},
     {"max_depth_slope": None, "smoothing": False}],
    ids=["plain", "lm", "adaptive", "raw"],
)
def test_fast_law_matches_reference(scene: Scene, interaction: str, options: dict) -> None:
    intr = kinect_intrinsics(160, 120)
    params = DenseDepthParams(interaction=interaction, **options)
    law = DenseDepthLaw(params)
    ref_render = scene.render(np.eye(4), intr)
    depth_ref = ref_render.depth.copy()
    depth_ref[40:50, 60:75] = 0.0  # a hole in the reference
    reference = _frame(depth_ref, intr)
    for i, (t, rpy) in enumerate([((0.03, -0.02, 0.04), (3, -4, 2)), ((-0.01, 0.02, -0.01), (-1, 1, 5))]):
        depth = scene.render(make_transform(t, np.deg2rad(rpy)), intr).depth.copy()
        depth[::17, ::13] = 0.0  # scattered missing pixels in the current map
        frame = _frame(depth, intr, i)
        out = law.step(frame, reference)
        want = reference_step(frame, reference, params)
        assert out.status == want.status == StepStatus.OK
        assert out.info["valid_pixels"] == want.valid_pixels
        used = np.isfinite(out.info["weights"])
        assert np.array_equal(used, want.used)
        assert np.array_equal(np.isfinite(out.info["error_image"]), want.used)
        np.testing.assert_allclose(out.info["error_image"][used], want.error_image[used], atol=2e-6)
        np.testing.assert_allclose(out.info["weights"][used], want.weights[used], atol=2e-3)
        np.testing.assert_allclose(
            out.twist.vector, want.twist, rtol=0, atol=2e-4 * np.linalg.norm(want.twist) + 1e-7
        )
        assert out.error_norm == pytest.approx(want.error_norm, rel=1e-4)
        assert out.info["conditioning"] == pytest.approx(want.conditioning, rel=1e-3)
        assert out.info["gain"] == pytest.approx(want.gain, rel=1e-4)


# ------------------------------------------------------------------------------------------
# Bad input: zero velocity and a named status, never an exception or a non-finite output
# ------------------------------------------------------------------------------------------


def test_bad_inputs_hold_still_with_a_status(scene: Scene) -> None:
    intr = kinect_intrinsics(160, 120)
    good = scene.render(np.eye(4), intr).depth
    ref = _frame(good, intr)
    moved = scene.render(make_transform((0.02, 0.0, 0.01), (0.0, 0.02, 0.0)), intr).depth
    law = DenseDepthLaw()
    assert law.step(_frame(moved, intr), ref).status == StepStatus.OK

    nan = moved.copy()
    nan[10, 10] = np.nan
    _assert_held(law.step(_frame(nan, intr), ref), StepStatus.NON_FINITE_INPUT)
    inf = good.copy()
    inf[5, 7] = np.inf
    _assert_held(law.step(_frame(moved, intr), _frame(inf, intr)), StepStatus.NON_FINITE_INPUT)
    sparse = np.zeros_like(moved)
    sparse[:5, :] = moved[:5, :]  # ~4 % of the image
    out = law.step(_frame(sparse, intr), ref)
    _assert_held(out, StepStatus.TOO_FEW_VALID_PIXELS)
    assert out.info["valid_pixels"] < 0.05 * moved.size
    far = np.full_like(moved, 50.0)  # all beyond max_depth
    _assert_held(law.step(_frame(far, intr), ref), StepStatus.TOO_FEW_VALID_PIXELS)
    other = CameraIntrinsics(fx=intr.fx * 1.1, fy=intr.fy, cx=intr.cx, cy=intr.cy, width=160, height=120)
    _assert_held(law.step(_frame(moved, other), ref), StepStatus.MISMATCHED_INPUT)
    small = kinect_intrinsics(80, 60)
    _assert_held(law.step(_frame(moved[::2, ::2], small), ref), StepStatus.MISMATCHED_INPUT)
    _assert_held(law.step(_frame(moved, intr), None), StepStatus.NO_REFERENCE)
    _assert_held(law.step(moved, ref), StepStatus.MISMATCHED_INPUT)  # type: ignore[arg-type]
    # The law is not left in a bad state by any of this.
    assert law.step(_frame(moved, intr), ref).status == StepStatus.OK


@settings(max_examples=40, deadline=None)
@given(
    width=st.integers(1, 40),
    height=st.integers(1, 30),
    seed=st.integers(0, 2**31),
    hole_fraction=st.floats(0.0, 1.0),
    poison=st.sampled_from(["none", "nan", "inf", "negative", "huge"]),
    interaction=st.sampled_from(["current", "desired", "mean"]),
    reject_non_finite=st.booleans(),
)
def test_arbitrary_maps_never_raise_nor_output_non_finite(
    width: int, height: int, seed: int, hole_fraction: float, poison: str, interaction: str,
    reject_non_finite: bool,
) -> None:
    rng = np.random.default_rng(seed)
    intr = CameraIntrinsics(fx=50.0, fy=50.0, cx=width / 2, cy=height / 2, width=width, height=height)
    maps = []
    for _ in range(2):
        d = rng.uniform(0.3, 3.0, (height, width)).astype(np.float32)
        d[rng.random(d.shape) < hole_fraction] = 0.0
        if poison != "none":
            bad = {"nan": np.nan, "inf": np.inf, "negative": -1.0, "huge": 1e30}[poison]
            d.flat[rng.integers(0, d.size)] = bad
        maps.append(_frame(d, intr))
    law = DenseDepthLaw(DenseDepthParams(interaction=interaction, reject_non_finite=reject_non_finite,
                                         min_valid_fraction=0.01))
    out = law.step(maps[0], maps[1])
    assert out.status in set(StepStatus)
    assert out.twist is not None and np.all(np.isfinite(out.twist.vector))
    if not out.moving:
        assert out.status == StepStatus.CONVERGED or np.array_equal(out.twist.vector, np.zeros(6))
    if poison in ("nan", "inf") and reject_non_finite and min(width, height) >= 3:
        assert out.status == StepStatus.NON_FINITE_INPUT
    if min(width, height) < 3:
        assert out.status == StepStatus.TOO_FEW_VALID_PIXELS


def test_rank_deficient_scenes_hold_still() -> None:
    intr = kinect_intrinsics(160, 120)
    law = DenseDepthLaw()
    flat = np.full(intr.shape, 1.5, dtype=np.float32)  # Z_x = Z_y = 0: vx, vy, wz unobservable
    out = law.step(_frame(flat * 1.01, intr), _frame(flat, intr))
    _assert_held(out, StepStatus.RANK_DEFICIENT)
    assert np.isfinite(out.error_norm)
    # A lone tilted plane constrains 3 of 6 degrees of freedom only.
    plane = Scene([Plane(point=(0.0, 0.0, 1.2), normal=(0.2, -0.3, -1.0))])
    ref = plane.render(np.eye(4), intr).frame()
    cur = plane.render(make_transform((0.01, 0.01, 0.02), (0.01, 0.0, 0.0)), intr).frame()
    out = law.step(cur, ref)
    _assert_held(out, StepStatus.RANK_DEFICIENT)
    assert out.info["conditioning"] < law.params.rank_tolerance


def test_nan_pixels_can_be_treated_as_missing(scene: Scene) -> None:
    intr = kinect_intrinsics(160, 120)
    ref = scene.render(np.eye(4), intr).frame()
    depth = scene.render(make_transform((0.01, 0.0, 0.0), (0.0, 0.0, 0.0)), intr).depth.copy()
    depth[20:30, 20:30] = np.nan
    out = DenseDepthLaw(DenseDepthParams(reject_non_finite=False)).step(_frame(depth, intr), ref)
    assert out.status == StepStatus.OK
    assert np.all(np.isfinite(out.twist.vector))
    assert np.all(np.isnan(out.info["weights"][20:30, 20:30]))


def test_params_are_validated() -> None:
    with pytest.raises(PydanticValidationError):
        DenseDepthParams(unknown=1)  # type: ignore[call-arg]
    with pytest.raises(PydanticValidationError):
        DenseDepthParams(min_depth=2.0, max_depth=1.0)
    with pytest.raises(PydanticValidationError):
        DenseDepthParams(interaction="sideways")  # type: ignore[arg-type]
    p = DenseDepthParams()
    assert (p.gain(0.0), p.gain(1.0), p.interaction) == (2.5, 2.5, "current")
    assert (p.min_valid_fraction, p.tukey_c) == (0.05, 4.6851)
    assert DenseDepthParams(gain=3.0).gain(0.5) == 3.0  # a plain number is a constant gain


# ------------------------------------------------------------------------------------------
# Status, display images, gains, caching
# ------------------------------------------------------------------------------------------


def test_step_reports_status_and_display_images(scene: Scene) -> None:
    intr = kinect_intrinsics(160, 120)
    ref = scene.render(np.eye(4), intr).frame()
    cur = scene.render(make_transform((0.03, 0.01, -0.02), np.deg2rad((2, 3, -1))), intr).frame()
    out = DenseDepthLaw().step(cur, ref)
    assert out.status == StepStatus.OK and out.moving
    info = out.info
    for key in ("weights", "error_image"):
        assert info[key].shape == intr.shape
    used = np.isfinite(info["weights"])
    assert used.sum() == info["valid_pixels"] > 0.5 * cur.depth.size
    assert np.all((info["weights"][used] >= 0) & (info["weights"][used] <= 1))
    assert np.array_equal(np.isfinite(info["error_image"]), used)
    assert 0.0 <= info["rejected_fraction"] <= info["downweighted_fraction"] <= 1.0
    we = info["weights"][used] * info["error_image"][used]
    assert out.error_norm == pytest.approx(float(np.linalg.norm(we)), rel=1e-4)
    assert info["error_rms"] == pytest.approx(out.error_norm / math.sqrt(used.sum()), rel=1e-9)
    assert "converged" not in info and info["gain"] == 2.5  # the stop policy decides, not the law
    # what the stop policy reads: the weighted RMS error, the inliers kept, the usable fraction
    assert out.residual == pytest.approx(info["error_rms"])
    assert out.inlier_fraction == pytest.approx(1.0 - info["rejected_fraction"])
    assert out.valid_fraction == pytest.approx(info["valid_fraction"])
    # Identical maps: zero error, zero twist, every pixel an inlier.
    same = DenseDepthLaw().step(ref, ref)
    assert same.status == StepStatus.OK and same.residual < 1e-6 and same.inlier_fraction == 1.0
    assert np.linalg.norm(same.twist.vector) < 1e-6 and same.error_norm < 1e-6
    # Without a floor on the MAD scale (MAD = 0 here) the weights stay defined: all inliers.
    exact = DenseDepthLaw(DenseDepthParams(tukey_min_scale=0.0)).step(ref, ref)
    assert exact.status == StepStatus.OK
    assert np.nanmin(exact.info["weights"]) == 1.0


def test_adaptive_gain_and_damping(scene: Scene) -> None:
    intr = kinect_intrinsics(160, 120)
    ref = scene.render(np.eye(4), intr).frame()
    cur = scene.render(make_transform((0.02, 0.0, 0.01), (0.0, 0.03, 0.0)), intr).frame()
    plain = DenseDepthLaw().step(cur, ref)
    ag = {"a": 4.0, "b": 50.0, "c": 0.5}
    adaptive = DenseDepthLaw(DenseDepthParams(gain=ag)).step(cur, ref)
    x = adaptive.info["error_rms"]
    lam = 4.0 * math.exp(-50.0 * x) + 0.5
    assert adaptive.info["gain"] == pytest.approx(lam)
    np.testing.assert_allclose(adaptive.twist.vector, plain.twist.vector * lam / 2.5, rtol=1e-9, atol=1e-12)
    damped = DenseDepthLaw(DenseDepthParams(lm_damping=1.0)).step(cur, ref)
    assert 0 < np.linalg.norm(damped.twist.vector) < np.linalg.norm(plain.twist.vector)


def test_reference_work_is_cached_per_reference_frame(scene: Scene) -> None:
    intr = kinect_intrinsics(160, 120)
    law = DenseDepthLaw(DenseDepthParams(interaction="desired"))
    ref_a = scene.render(np.eye(4), intr).frame()
    ref_b = scene.render(make_transform((0.0, 0.0, 0.05), (0, 0, 0)), intr).frame()
    cur = scene.render(make_transform((0.02, 0.0, 0.0), (0, 0, 0)), intr).frame()
    a1 = law.step(cur, ref_a)
    cache = law._ref
    a2 = law.step(cur, ref_a)
    assert law._ref is cache
    np.testing.assert_array_equal(a1.twist.vector, a2.twist.vector)
    b = law.step(cur, ref_b)  # a new reference is not served from the old cache
    assert law._ref is not cache
    np.testing.assert_allclose(b.twist.vector, DenseDepthLaw(law.params).step(cur, ref_b).twist.vector)
    # ref_b was taken 5 cm further along +z (forward): the camera must advance, vz > 0; ref_a
    # lies 2 cm to the left (-x) of the current camera: vx < 0.
    assert b.twist.vector[2] > 0.05
    assert a1.twist.vector[0] < -0.02


# ------------------------------------------------------------------------------------------
# Closed loop in pure numpy: render, step, integrate the twist, repeat
# ------------------------------------------------------------------------------------------


def _servo(scene_now: Scene, reference: DepthFrame, start: np.ndarray, params: DenseDepthParams,
           max_iterations: int = 150, dt: float = 0.1):  # type: ignore[no-untyped-def]
    """Run the law until the stop policy says converged; returns (final pose, last output, last
    render, iterations). Noise-free renders: the residual floor is 0.2 mm."""
    intr = reference.intrinsics
    law = DenseDepthLaw(params)
    monitor = ConvergenceMonitor(StopPolicy(residual_floor=2e-4, settle_steps=5))
    pose = start
    for i in range(max_iterations):
        view = scene_now.render(pose, intr)
        out = law.step(view.frame(sequence=i), reference)
        assert np.all(np.isfinite(out.twist.vector))
        assert out.status == StepStatus.OK, out.info.get("reason")
        reason = monitor.update(out)
        if reason is not None:
            assert reason == StopReason.CONVERGED, (reason, monitor.detail)
            return pose, out, view, i
        pose = pose @ se3_exp(out.twist.vector, dt)
    raise AssertionError(f"no convergence in {max_iterations} iterations: {pose_error(np.eye(4), pose)}")


START = make_transform((0.06, -0.05, 0.06), np.deg2rad((8.0, -9.0, 8.0)))  # 9.8 cm, 14.8 deg


def test_closed_loop_converges_from_10cm_15deg(scene: Scene) -> None:
    intr = kinect_intrinsics(160, 120)
    reference = scene.render(np.eye(4), intr).frame()
    t0, r0 = pose_error(np.eye(4), START)
    assert 0.09 < t0 < 0.11 and 14 < math.degrees(r0) < 16
    pose, out, _, iterations = _servo(scene, reference, START, DenseDepthParams())
    t, r = pose_error(np.eye(4), pose)
    assert t < 1e-3 and math.degrees(r) < 0.1, (t, math.degrees(r))
    assert out.residual < 2e-4 and iterations < 100


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_closed_loop_mean_interaction_from_random_10cm_15deg_offsets(scene: Scene, seed: int) -> None:
    """The mean interaction matrix (Z + Z*)/2 widens the basin: random directions converge."""
    rng = np.random.default_rng(seed)
    axis_t, axis_r = rng.normal(size=3), rng.normal(size=3)
    start = np.eye(4)
    start[:3, :3] = so3_exp(axis_r / np.linalg.norm(axis_r) * math.radians(15.0))
    start[:3, 3] = 0.10 * axis_t / np.linalg.norm(axis_t)
    intr = kinect_intrinsics(160, 120)
    reference = scene.render(np.eye(4), intr).frame()
    pose, _, _, _ = _servo(scene, reference, start, DenseDepthParams(interaction="mean"))
    t, r = pose_error(np.eye(4), pose)
    assert t < 1e-3 and math.degrees(r) < 0.1, (t, math.degrees(r))


def test_closed_loop_with_an_occluder_rejects_it_and_converges(scene: Scene) -> None:
    intr = kinect_intrinsics(160, 120)
    reference = scene.render(np.eye(4), intr).frame()  # taken without the occluder
    occluded = tabletop_scene(occluder=True)
    pose, out, view, _ = _servo(occluded, reference, START, DenseDepthParams())
    t, r = pose_error(np.eye(4), pose)
    assert t < 1e-3 and math.degrees(r) < 0.1, (t, math.degrees(r))
    weights = out.info["weights"]
    occ = (view.surface == OCCLUDER_ID) & np.isfinite(weights)
    rest = (view.surface != OCCLUDER_ID) & np.isfinite(weights)
    assert occ.sum() > 300, "the occluder must be in view and in the estimation"
    assert np.all(weights[occ] < 0.05), "occluding pixels must be rejected by the M-estimator"
    assert np.median(weights[rest]) > 0.9
    assert out.info["rejected_fraction"] > 0.5 * occ.sum() / out.info["valid_pixels"]


def test_scene_helpers_render_what_they_claim() -> None:
    intr = kinect_intrinsics(160, 120)
    sphere = Scene([Sphere(center=(0.0, 0.0, 2.0), radius=0.5)])
    r = sphere.render(np.eye(4), intr)
    c = (round(intr.cy), round(intr.cx))
    assert r.depth[c] == pytest.approx(1.5, abs=1e-3)
    assert r.depth[0, 0] == 0.0 and r.surface[0, 0] == -1
    assert abs(r.zx[c]) < 0.05 and abs(r.zy[c]) < 0.05


def test_a_programming_error_in_a_step_raises_instead_of_holding(monkeypatch: pytest.MonkeyPatch) -> None:
    """Bad input is a status; a bug is not swallowed into one (it used to become MISMATCHED_INPUT)."""
    intr = kinect_intrinsics(40, 30)
    ref = _frame(np.full(intr.shape, 1.0, np.float32), intr)
    law = DenseDepthLaw(DenseDepthParams())

    def bug(*_args: object, **_kw: object) -> None:
        raise TypeError("unsupported operand (a bug)")

    monkeypatch.setattr(DenseDepthLaw, "_normal_equations", bug)
    with pytest.raises(TypeError, match="a bug"):
        law.step(_frame(np.full(intr.shape, 1.1, np.float32), intr), ref)
