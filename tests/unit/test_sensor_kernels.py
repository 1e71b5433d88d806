"""The compiled sensor models against their numpy references (sim_backends/sensor_kernels.py).

* random terms off: the compiled Kinect and time-of-flight passes give the reference's image,
  pixel for pixel (range, grazing angles, shadows, registration, margins, dark surfaces, edges,
  quantisation, units, wrap-around);
* random terms on: the Kinect's statistics from another random stream (noise on a tilted plane,
  its lag-1 correlation, valid pixels, edge losses, mixed pixels, dark-surface blotches); the
  time-of-flight frame of the reference from the same draws;
* reproducible: the same seed gives the same frame, another seed another frame.
"""

from __future__ import annotations

import numpy as np
import pytest

from depthservo.hal.types import CameraIntrinsics
from depthservo.sim_backends.sensor_kernels import NOISE, correlated_field
from depthservo.sim_backends.sensor_models import (
    FastRandom,
    KinectModel,
    KinectNoise,
    ToFModel,
    ToFNoise,
    _unit_kernel,
    correlated_normal,
)

K320 = CameraIntrinsics(262.5, 262.5, 159.75, 119.75, 320, 240)
K160 = CameraIntrinsics(131.25, 131.25, 79.875, 59.875, 160, 120)
K_TOF = CameraIntrinsics(250.3, 250.3, 87.5, 71.5, 176, 144)

#: every random term of the Kinect model off (the deterministic image)
KINECT_EXACT = {
    "disparity_noise": ((0.5, 0.0), (4.0, 0.0)),
    "axial_angle_coeff": 0.0,
    "lateral_px": 0.0,
    "mixed_pixels": 0.0,
    "edge_dropout": 0.0,
    "hole_rate": 0.0,
    "surface_dropout": 0.0,
    "dark_reflectivity": 0.05,
}


def desk_scene(k: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """(z, reflectivity): a floor tilted 30 deg (1.2-3.5 m), a box at 0.9 m, a pole at 0.6 m, a
    hole with no surface, a strip beyond the range and a dark strip (reflectivity 0.03 and 0.09)."""
    x, y = k.normalised_grid()
    # plane through (0, 0, 2) with normal (0, sin 30, -cos 30) in the camera frame
    n = np.array([0.0, np.sin(np.radians(30.0)), -np.cos(np.radians(30.0))])
    z = (n[2] * 2.0) / (n[0] * x + n[1] * y + n[2])
    z = np.where(z > 0, z, 0.0)
    h, w = k.shape
    z[int(0.3 * h) : int(0.6 * h), int(0.35 * w) : int(0.6 * w)] = 0.9
    z[:, int(0.15 * w) : int(0.18 * w)] = 0.6
    z[int(0.8 * h) :, int(0.7 * w) :] = 0.0
    z[: int(0.1 * h), int(0.2 * w) : int(0.5 * w)] = 5.0
    refl = np.full((h, w), 0.6)
    refl[int(0.65 * h) : int(0.8 * h), : int(0.3 * w)] = 0.09
    refl[int(0.65 * h) : int(0.8 * h), int(0.3 * w) : int(0.4 * w)] = 0.03
    return z.astype(np.float32), refl.astype(np.float32)


@pytest.mark.parametrize("k", [K320, K160], ids=["320x240", "160x120"])
@pytest.mark.parametrize(
    "options",
    [
        {},
        {"registration_baseline_m": 0.025, "invalid_border_px": (8, 40, 34, 2), "depth_unit_m": 0.001},
        {"quantise": False, "projector_offset_m": -0.075, "hole_fill_px": 0.0},
    ],
    ids=["default", "registered", "unquantised"],
)
def test_kinect_without_random_terms_is_the_reference_image(k, options):
    z, refl = desk_scene(k)
    model = KinectNoise(KinectModel(**KINECT_EXACT, **options), k)
    for reflectivity in (None, refl):
        fast = model.apply(z, np.random.default_rng(1), reflectivity)
        ref = model.apply_reference(z, np.random.default_rng(1), reflectivity)
        assert fast.dtype == np.float32 and fast.shape == z.shape
        np.testing.assert_array_equal(fast, ref)
        assert 0.3 < (fast > 0).mean() < 0.95


def _plane_residuals(out: np.ndarray, z: np.ndarray, rows: slice, cols: slice) -> np.ndarray:
    d = out[rows, cols] - z[rows, cols]
    return np.where(out[rows, cols] > 0, d, np.nan)


def _kinect_stats(out: np.ndarray, z: np.ndarray, refl: np.ndarray, model: KinectNoise) -> dict[str, float]:
    h, w = z.shape
    rows, cols = slice(int(0.62 * h), int(0.8 * h)), slice(int(0.45 * w), int(0.68 * w))  # floor, ~2.5 m
    d = _plane_residuals(out, z, rows, cols)
    lag_row = np.nanmean(d[:, 1:] * d[:, :-1]) / np.nanmean(d * d)
    lag_col = np.nanmean(d[1:] * d[:-1]) / np.nanmean(d * d)
    edge = model.depth_edges(z) & (z >= 0.5) & (z <= 4.0)
    inv_out = np.where(out > 0, 1.0 / np.maximum(out, 1e-6), 0.0)
    inv_z = np.where(z > 0, 1.0 / np.maximum(z, 1e-6), 0.0)
    mixed = edge & (out > 0) & (np.abs(inv_out - inv_z) > 0.05)
    dark = (refl > 0.05) & (refl < 0.12)
    return {
        "sigma": float(np.nanstd(d)),
        "lag_row": float(lag_row),
        "lag_col": float(lag_col),
        "valid": float((out > 0).mean()),
        "edge_kept": float((out[edge] > 0).mean()),
        "mixed": float(mixed.sum() / edge.sum()),
        "dark_lost": float((out[dark] == 0).mean()),
    }


@pytest.mark.parametrize("k", [K320, K160], ids=["320x240", "160x120"])
def test_kinect_random_terms_have_the_reference_statistics(k):
    z, refl = desk_scene(k)
    model = KinectNoise(KinectModel(surface_dropout=0.01), k)
    rng_fast, rng_ref = np.random.default_rng(3), np.random.default_rng(4)
    frames = 6
    fast = [_kinect_stats(model.apply(z, rng_fast, refl), z, refl, model) for _ in range(frames)]
    ref = [_kinect_stats(model.apply_reference(z, rng_ref, refl), z, refl, model) for _ in range(frames)]
    mf = {key: float(np.mean([s[key] for s in fast])) for key in fast[0]}
    mr = {key: float(np.mean([s[key] for s in ref])) for key in ref[0]}
    assert mf["sigma"] == pytest.approx(mr["sigma"], rel=0.08)
    assert mf["lag_row"] == pytest.approx(mr["lag_row"], abs=0.06)
    assert mf["lag_col"] == pytest.approx(mr["lag_col"], abs=0.06)
    assert mf["valid"] == pytest.approx(mr["valid"], abs=0.01)
    assert mf["edge_kept"] == pytest.approx(mr["edge_kept"], abs=0.06)
    assert mf["mixed"] == pytest.approx(mr["mixed"], abs=0.03)
    assert mf["dark_lost"] == pytest.approx(mr["dark_lost"], abs=0.08)
    assert 0.2 < mf["dark_lost"] < 0.8


def test_kinect_same_seed_same_frame():
    z, refl = desk_scene(K320)
    model = KinectNoise(KinectModel(surface_dropout=0.01), K320)
    a_rng, b_rng = np.random.default_rng(11), np.random.default_rng(11)
    a = [model.apply(z, a_rng, refl) for _ in range(3)]
    b = [KinectNoise(model.model, K320).apply(z, b_rng, refl) for _ in range(3)]
    for fa, fb in zip(a, b, strict=True):
        np.testing.assert_array_equal(fa, fb)
    assert not np.array_equal(a[0], a[1])  # successive frames differ
    other = model.apply(z, np.random.default_rng(12), refl)
    assert not np.array_equal(a[0], other)


@pytest.mark.parametrize(
    ("h", "w", "su", "sv"), [(240, 320, 0.64, 0.43), (120, 161, 1.5, 1.5), (7, 5, 3.0, 0.1), (1, 9, 1.0, 1.0)]
)
def test_correlated_field_is_the_filtered_white_noise_of_its_stream(h, w, su, sv):
    """The kernel's field is its white noise (the 1-tap field of the same seed and stream) filtered
    as ``correlated_normal`` filters (cv2, reflected borders); the white noise is N(0, 1)."""
    lut, seed = FastRandom.table(), np.uint64(2**63 + 12345)
    one = np.ones(1, dtype=np.float32)
    white = correlated_field(seed, NOISE, lut, h, w, one, one)
    field = correlated_field(seed, NOISE, lut, h, w, _unit_kernel(su), _unit_kernel(sv))
    np.testing.assert_allclose(field, correlated_normal(white, su, sv), atol=2e-6)
    if h * w > 10_000:
        assert abs(float(white.mean())) < 0.02 and float(white.std()) == pytest.approx(1.0, abs=0.02)
        assert float(field.std()) == pytest.approx(1.0, abs=0.1)
        other = correlated_field(seed + np.uint64(1), NOISE, lut, h, w, one, one)
        assert abs(float(np.corrcoef(white.ravel(), other.ravel())[0, 1])) < 0.05


def test_tof_without_noise_is_the_reference_image():
    z, refl = desk_scene(K_TOF)
    z[z > 4.0] = 9.0  # beyond the 7.49 m unambiguous range: wraps
    noise = ToFNoise(ToFModel(), K_TOF)
    fast = noise.measure(z, refl, None, noise=False)
    ref = noise.measure_reference(z, refl, None, noise=False)
    for a, b in zip(fast, ref, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9)


def test_tof_noise_is_the_references_from_the_same_draws():
    """The compiled time-of-flight model reads the reference's draws in its order: the same frame
    (to float rounding) from the same seed, flying pixels and wiggling included."""
    z, refl = desk_scene(K_TOF)
    noise = ToFNoise(ToFModel(), K_TOF)
    for seed in (5, 6):
        fast = noise.measure(z, refl, np.random.default_rng(seed))
        ref = noise.measure_reference(z, refl, np.random.default_rng(seed))
        np.testing.assert_array_equal(fast[0] > 0, ref[0] > 0)
        np.testing.assert_allclose(fast[0], ref[0], atol=1e-5)
        np.testing.assert_allclose(fast[1], ref[1], rtol=1e-5, atol=1e-6)
    again = noise.measure(z, refl, np.random.default_rng(5))
    np.testing.assert_array_equal(again[0], noise.measure(z, refl, np.random.default_rng(5))[0])
    assert not np.array_equal(again[0], noise.measure(z, refl, np.random.default_rng(6))[0])
