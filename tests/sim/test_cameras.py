"""Simulated depth cameras: exact geometry with the noise off, the sensor models with it on."""

from __future__ import annotations

import math

import numpy as np
import pytest

from depthservo.hal.types import CameraIntrinsics
from depthservo.sim_backends.scenes.core import Box, Quad
from depthservo.sim_backends.sensor_models import C_LIGHT, KinectModel, ToFModel
from depthservo.tools.sensor_stats import DepthStatsAccumulator
from tests.sim.helpers import analytic_plane_depth, camera_looking_down, plane_pose, rig_config

KINECT_640 = CameraIntrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)


def _camera_rig(make_rig, backend: str = "sim.kinect", **params):
    cfg = rig_config(
        "empty",
        {"cam": {"kind": "depth_camera", "backend": backend, "params": params, "mount": {"parent": "world"}}},
        options={"floor": False},
    )
    rig = make_rig(cfg)
    return rig, rig["cam"], rig.resource("sim.world")


@pytest.mark.parametrize(("width", "height"), [(320, 240), (160, 120)])
def test_rendered_tilted_plane_equals_analytic_depth_within_1mm(make_rig, width, height):
    _rig, cam, world = _camera_rig(make_rig, width=width, height=height, noise=False)
    w_T_c = camera_looking_down(0.05, -0.02, 2.2)
    cam.place(w_T_c)
    w_T_p = plane_pose((0.1, 0.05, 0.3), (25.0, -18.0, 30.0))  # depths ~1.2 to ~2.9 m over the image
    world.scene.add_object("plane", Quad(6.0, 6.0), w_T_p, "white_paper")
    frame = cam.read()
    truth = analytic_plane_depth(cam.intrinsics, w_T_c, w_T_p)
    inside = (truth > 0.8) & (truth < 4.0)
    assert inside.mean() > 0.95
    assert truth[inside].max() - truth[inside].min() > 1.0  # a real depth range, not a constant
    err = np.abs(frame.depth[inside].astype(np.float64) - truth[inside])
    assert np.all(frame.depth[inside] > 0)
    assert err.max() < 1e-3, f"max error {err.max() * 1e3:.3f} mm"
    assert cam.true_pose().matrix == pytest.approx(w_T_c)


def test_plane_outside_the_kinect_range_gives_no_measurement(make_rig):
    """Range 0.5-4.0 m (near limit 0.5 m: Khoshelham & Elberink 2012; TUM has depths from 0.57 m)."""
    _, cam, world = _camera_rig(make_rig, width=160, height=120, noise=False)
    world.scene.add_object("near", Quad(3.0, 3.0), plane_pose((0.0, 0.0, 0.0), (0, 0, 0)), "white_paper")
    for height, expect_valid in ((0.45, False), (0.6, True), (1.5, True), (4.3, False)):
        cam.place(camera_looking_down(0.0, 0.0, height))
        cam.world.advance(0.05)
        f = cam.read()
        assert (f.valid_fraction > 0.99) == expect_valid, (
            f"camera at {height} m: valid {f.valid_fraction:.3f}"
        )


def test_tof_plane_equals_analytic_depth_without_noise(make_rig):
    _, cam, world = _camera_rig(make_rig, "sim.tof", noise=False)
    w_T_c = camera_looking_down(0.0, 0.0, 3.0)
    cam.place(w_T_c)
    w_T_p = plane_pose((0.0, 0.1, 0.2), (-20.0, 15.0, 0.0))
    world.scene.add_object("plane", Quad(6.0, 6.0), w_T_p, "white_paper")
    f = cam.read()
    truth = analytic_plane_depth(cam.intrinsics, w_T_c, w_T_p)
    assert f.amplitude is not None and f.color is None
    assert np.max(np.abs(f.depth - truth)) < 1e-3
    assert f.amplitude.min() > 0


@pytest.mark.parametrize("z", [1.0, 2.0])
def test_kinect_depth_noise_matches_sigma_z(make_rig, z):
    """Fronto-parallel plane at z: std of (measured - true) over ~76,000 pixels.

    With quantisation on (the device): compared with sqrt(sigma_z(z)^2 + step(z)^2 / 12), the noise
    of the model in inverse depth, sigma_z = sigma_w(z) z^2, plus the variance of rounding to levels
    2.881e-3 1/m apart (Sheppard; sigma_z is over half a step at 1 and 2 m). With quantisation
    off: sigma_z(z) alone. Both within 10 %. The noise is spatially correlated, which does not
    change its per-pixel spread.
    """
    model = KinectModel()
    for quantise, expected in ((True, model.total_sigma(z)), (False, float(model.sigma_z(z)))):
        _, cam, world = _camera_rig(
            make_rig, width=320, height=240, noise=True, quantise=quantise, seed_offset=int(10 * z)
        )
        world.scene.add_object("wall", Quad(5.0, 5.0), plane_pose((0.0, 0.0, 0.0), (0, 0, 0)), "white_paper")
        cam.place(camera_looking_down(0.0, 0.0, z))
        f = cam.read()
        valid = f.depth > 0
        assert valid.mean() > 0.97
        err = f.depth[valid].astype(np.float64) - z
        std = float(err.std())
        assert abs(std - expected) < 0.10 * expected, (
            f"z={z} quantise={quantise}: std {std * 1e3:.3f} mm, expected {expected * 1e3:.3f} mm"
        )
        assert abs(float(err.mean())) < 0.2 * expected
        if quantise:  # every value is a level
            w = 1.0 / f.depth[valid].astype(np.float64)
            n = (w - model.level_offset) / model.disparity_step
            assert np.allclose(n, np.rint(n), atol=2e-3)


def test_kinect_quantisation_step_is_the_tum_constant():
    """Levels 2.881e-3 1/m apart (measured on TUM fr1/xyz): 2.9 mm at 1 m, 11.5 mm at 2 m."""
    m = KinectModel()
    assert m.disparity_step == pytest.approx(2.881e-3, rel=1e-3)
    for z in (1.0, 2.0, 4.0):
        assert float(m.quantisation_step(z)) == pytest.approx(2.881e-3 * z * z, rel=0.015)


@pytest.mark.parametrize(("width", "height"), [(640, 480), (160, 120)])
def test_kinect_noise_is_correlated_along_rows_and_columns(make_rig, width, height):
    """Unquantised noise on a plane: lag-1 correlation exp(-1 / (4 sigma^2)) of the Gaussian filter.

    sigma = (1.28, 0.86) px along rows and columns at 640 x 480 (fitted to TUM) gives 0.86 and
    0.71 before the tile plane fit, which takes a little (15 x 15 tiles); a 160 x 120 image samples
    every fourth pixel of the device's, so its noise is nearly white.
    """
    _, cam, world = _camera_rig(make_rig, width=width, height=height, noise=True, quantise=False)
    world.scene.add_object("wall", Quad(5.0, 5.0), plane_pose((0.0, 0.0, 0.0), (0, 0, 0)), "white_paper")
    cam.place(camera_looking_down(0.0, 0.0, 1.2))
    stats = DepthStatsAccumulator(tile_px=15 if width == 640 else 8).add_all([cam.read().depth]).result()
    su, sv = KinectModel().noise_corr_px
    if width == 640:
        assert stats.lag1_row == pytest.approx(math.exp(-1 / (4 * su * su)), abs=0.08)
        assert stats.lag1_col == pytest.approx(math.exp(-1 / (4 * sv * sv)), abs=0.08)
        assert stats.lag1_row > stats.lag1_col + 0.08
    else:
        assert abs(stats.lag1_row) < 0.15 and abs(stats.lag1_col) < 0.15


def _box_over_floor(make_rig, **params):
    _, cam, world = _camera_rig(make_rig, width=160, height=120, noise=True, **params)
    cam.place(camera_looking_down(0.0, 0.0, 2.0))
    world.scene.add_object("floor", Quad(5.0, 5.0), plane_pose((0, 0, 0), (0, 0, 0)), "floor")
    world.scene.add_object("box", Box((0.2, 0.2, 0.5)), plane_pose((0, 0, 0.5), (0, 0, 0)), "wood")
    f = cam.read()
    truth = cam.last_render.z  # box top 1.0 m, floor 2.0 m
    rows = slice(45, 75)
    cols = np.nonzero((truth[rows] < 1.5).any(axis=0))[0]
    return f, truth, rows, cols.min(), cols.max()


def test_kinect_shadow_only_on_the_side_away_from_the_projector(make_rig):
    """Box top at 1 m over a floor at 2 m; the projector 7.5 cm to the right of the IR camera.

    Its shadow is fx b (1/1.0 - 1/2.0) = 4.9 px wide (160 x 120) on the left of the box; on the
    right the floor is lit and seen: the edge keeps its pixels on both surfaces (up to the random
    edge drop-outs and mixed pixels, about a third), not cut on both sides.
    """
    f, _, rows, left, right = _box_over_floor(make_rig)
    assert f.valid_fraction > 0.7
    assert (f.depth[rows, left - 4 : left] == 0).mean() > 0.8
    assert (f.depth[rows, right + 1 : right + 3] > 0).mean() > 0.55  # floor next to the box
    assert (f.depth[rows, right - 1 : right + 1] > 0).mean() > 0.55  # box top next to the floor
    on_top = f.depth[rows, left + 2 : right - 1]
    assert (on_top > 0).mean() > 0.95 and np.median(on_top[on_top > 0]) == pytest.approx(1.0, abs=0.01)


def test_kinect_registered_depth_moves_the_holes(make_rig):
    """Depth registered to a colour camera 2.5 cm towards the projector (OpenNI, the TUM data).

    The shadow narrows to fx (b_p - b_r) (1/z1 - 1/z2) = 3.3 px, and the floor the IR camera does
    not see from the colour camera's place, fx b_r (1/z1 - 1/z2) = 1.6 px, is lost on the right.
    """
    f, _, rows, left, right = _box_over_floor(
        make_rig, registration_baseline_m=0.025, edge_dropout=0.0, mixed_pixels=0.0, lateral_px=0.0
    )
    assert (f.depth[rows, left - 3 : left] == 0).mean() > 0.9
    assert (f.depth[rows, left - 6 : left - 4] > 0).mean() > 0.9
    assert (f.depth[rows, right + 1] == 0).mean() > 0.9
    assert (f.depth[rows, right + 3 : right + 6] > 0).mean() > 0.9


def test_kinect_dark_surfaces_lose_patches(make_rig):
    """IR reflectivity 0.085: (0.12 - 0.085) / (0.12 - 0.05) = half of it lost in blotches."""
    from depthservo.sim_backends.scenes.core import Material

    dim = Material("dim", (0.1, 0.1, 0.1, 1.0), reflectivity=0.085)
    _, cam, world = _camera_rig(make_rig, width=320, height=240, noise=True)
    # two strips side by side (1 m wide across y, 5 m long along x): no overlap, no z-fighting
    world.scene.add_object("dark", Quad(2.5, 0.5), plane_pose((0.0, -0.5, 0.0), (0, 0, 0)), dim)
    world.scene.add_object("white", Quad(2.5, 0.5), plane_pose((0.0, 0.5, 0.0), (0, 0, 0)), "white_paper")
    cam.place(camera_looking_down(0.0, 0.0, 1.5))
    f = cam.read()
    seg = cam.last_render.segmentation
    assert seg is not None
    dark = seg == world.scene.objects["dark"].body
    white = seg == world.scene.objects["white"].body
    assert (f.depth[dark] == 0).mean() == pytest.approx(0.5, abs=0.15)
    assert (f.depth[white] == 0).mean() < 0.03


def test_kinect_missing_data_at_grazing_angles(make_rig):
    _, cam, world = _camera_rig(make_rig, width=160, height=120, noise=True)
    w_T_c = camera_looking_down(-0.5, 0.0, 2.5)
    w_T_p = plane_pose((0, 0, 0), (0, 70, 0))
    cam.place(w_T_c)
    world.scene.add_object("slope", Quad(8.0, 8.0), w_T_p, "floor")
    f = cam.read()
    z = cam.last_render.z
    n_c = (np.linalg.inv(w_T_c) @ w_T_p)[:3, 2]
    x, y = cam.intrinsics.normalised_grid()
    cos = np.abs(n_c[0] * x + n_c[1] * y + n_c[2]) / np.sqrt(x * x + y * y + 1)
    seen = (z > 0.85) & (z < 3.9)
    graze = seen & (cos < math.cos(math.radians(80)))
    fine = seen & (cos > math.cos(math.radians(65)))
    assert graze.sum() > 50 and fine.sum() > 50
    assert (f.depth[graze] > 0).mean() < 0.05
    assert (f.depth[fine] > 0).mean() > 0.9


def test_kinect_colour_image_and_frame_timing(make_rig):
    _rig, cam, world = _camera_rig(make_rig, width=160, height=120)
    world.scene.add_object("floor", Quad(5.0, 5.0), plane_pose((0, 0, 0), (0, 0, 0)), "floor")
    world.scene.add_object("box", Box((0.2, 0.2, 0.2)), plane_pose((0, 0, 0.2), (0, 0, 0)), "red_plastic")
    cam.place(camera_looking_down(0.0, 0.0, 2.0))
    f1 = cam.read()
    assert f1.color is not None and f1.color.dtype == np.uint8 and f1.color.shape == (120, 160, 3)
    centre = f1.color[60, 80].astype(int)
    assert centre[0] > centre[1] + 40 and centre[0] > centre[2] + 40  # red box in the middle
    assert cam.read() is f1  # no new frame before the next frame time
    world.advance(1.0 / 30.0)
    f2 = cam.read()
    assert f2.sequence == f1.sequence + 1 and f2.timestamp > f1.timestamp
    world.advance(0.2)
    f3 = cam.read()
    assert f3.sequence == f2.sequence + 6
    assert cam.health().counters["frames"] == 4


def test_tof_wraps_past_its_unambiguous_range(make_rig):
    rng_u = C_LIGHT / (2 * 20e6)
    assert rng_u == pytest.approx(7.4948, abs=1e-3)
    for noise in (False, True):
        _, cam, world = _camera_rig(make_rig, "sim.tof", noise=noise, flying_pixels=False)
        world.scene.add_object("wall", Quad(12.0, 12.0), plane_pose((0, 0, 0), (0, 0, 0)), "white_paper")
        ray = cam.noise_model.grid.ray_norm
        for height, wraps in ((5.0, False), (9.0, True)):
            cam.place(camera_looking_down(0.0, 0.0, height))
            world.advance(0.05)
            f = cam.read()
            r_true = height * ray
            expected = (r_true - rng_u if wraps else r_true) / ray
            valid = f.depth > 0
            assert valid.mean() > 0.9
            err = np.abs(f.depth[valid] - expected[valid])
            if noise:
                assert np.median(err) < 0.2 and np.all(f.depth[valid] < rng_u)
            else:
                assert err.max() < 1e-3
            if wraps:
                assert np.median(f.depth[valid]) < 2.0  # 9 m reads as ~1.5 m


def test_tof_noise_grows_as_the_amplitude_falls_and_with_short_integration(make_rig):
    stds = {}
    for integration in (0.008, 0.032):
        _, cam, world = _camera_rig(
            make_rig, "sim.tof", noise=True, flying_pixels=False, integration_time_s=integration
        )
        world.scene.add_object("wall", Quad(6.0, 6.0), plane_pose((0, 0, 0), (0, 0, 0)), "white_paper")
        for d in (1.0, 2.0):
            cam.place(camera_looking_down(0.0, 0.0, d))
            world.advance(0.1)
            f = cam.read()
            centre = (slice(60, 84), slice(76, 100))
            stds[(integration, d)] = float(np.std(f.depth[centre] - d))
            amp = float(np.mean(f.amplitude[centre]))
            stds[("amp", integration, d)] = amp
        assert cam.rate_hz == pytest.approx(1.0 / (0.025 + integration))
    # amplitude ~ 1/d^2, sigma ~ 1/amplitude: 4x the noise at twice the distance
    assert stds[("amp", 0.008, 1.0)] / stds[("amp", 0.008, 2.0)] == pytest.approx(4.0, rel=0.05)
    assert stds[(0.008, 2.0)] / stds[(0.008, 1.0)] == pytest.approx(4.0, rel=0.2)
    # 4x the integration time: half the noise, a lower frame rate
    assert stds[(0.008, 2.0)] / stds[(0.032, 2.0)] == pytest.approx(2.0, rel=0.2)
    expected = float(ToFModel().sigma_r(0.9 / 4.0))  # white paper (0.9) at 2 m, normal incidence
    assert stds[(0.008, 2.0)] == pytest.approx(expected, rel=0.2)


def test_tof_flying_pixels_mix_foreground_and_background(make_rig):
    counts = {}
    for flying in (True, False):
        _, cam, world = _camera_rig(make_rig, "sim.tof", noise=True, flying_pixels=flying, sigma_ref_m=0.0002)
        world.scene.add_object("wall", Quad(6.0, 6.0), plane_pose((0, 0, 0), (0, 0, 0)), "white_paper")
        world.scene.add_object("box", Box((0.3, 0.3, 0.5)), plane_pose((0, 0, 0.5), (0, 0, 0)), "white_paper")
        cam.place(camera_looking_down(0.0, 0.0, 3.0))
        f = cam.read()
        between = (f.depth > 2.1) & (f.depth < 2.9)  # neither the box top (2 m) nor the wall (3 m)
        counts[flying] = int(between.sum())
    assert counts[True] > 20 and counts[False] == 0


def test_kinect_intrinsics_follow_the_resolution(make_rig):
    for w, h in ((640, 480), (320, 240), (160, 120)):
        _, cam, _ = _camera_rig(make_rig, width=w, height=h)
        k = cam.intrinsics
        assert (k.width, k.height) == (w, h)
        assert k.fx == pytest.approx(525.0 * w / 640) and k.cx == pytest.approx((319.5 + 0.5) * w / 640 - 0.5)
        # horizontal field of view of fx = 525 px over 640 px
        assert math.degrees(2 * math.atan(w / 2 / k.fx)) == pytest.approx(62.7, abs=0.5)


def test_tof_wiggling_is_the_periodic_error_of_the_model(make_rig):
    """On a wall, the mean distance error follows a sin(2 pi r / (c / 8 f) + phi) (1 cm, 1.87 m)."""
    _, cam, world = _camera_rig(make_rig, "sim.tof", noise=True, flying_pixels=False, sigma_ref_m=0.0002)
    world.scene.add_object("wall", Quad(6.0, 6.0), plane_pose((0, 0, 0), (0, 0, 0)), "white_paper")
    model = ToFModel()
    assert model.wiggling_period == pytest.approx(C_LIGHT / (8 * 20e6))
    centre = (slice(64, 80), slice(80, 96))
    for d in (1.0, 1.5, 2.0, 2.5):
        cam.place(camera_looking_down(0.0, 0.0, d))
        world.advance(0.1)
        f = cam.read()
        r_true = d * cam.noise_model.grid.ray_norm[centre]
        err = float(np.mean((f.depth[centre] - d) * cam.noise_model.grid.ray_norm[centre]))
        assert err == pytest.approx(float(np.mean(model.wiggling(r_true))), abs=1.5e-3)
    assert max(abs(float(model.wiggling(r))) for r in np.linspace(1, 3, 50)) == pytest.approx(0.01, rel=0.01)


def test_tof_multipath_lengthens_distances_near_a_concave_corner(make_rig):
    """Floor and wall meeting at 90 deg, seen from 1.1 m: one-bounce light (Fuchs 2010) adds a later
    return, so the corner reads farther than it is; a lone plane is unaffected."""
    from depthservo.sim_backends.scenes.geometry import look_at

    biases = {}
    for corner in (True, False):
        _, cam, world = _camera_rig(
            make_rig,
            "sim.tof",
            noise=True,
            flying_pixels=False,
            sigma_ref_m=0.0001,
            wiggling_amplitude_m=0.0,
            multipath=True,
        )
        world.scene.add_object("floor", Quad(3.0, 3.0), plane_pose((0, 0, 0), (0, 0, 0)), "white_paper")
        if corner:
            world.scene.add_object(
                "wall", Quad(3.0, 3.0), plane_pose((1.0, 0, 0), (0, -90, 0)), "white_paper"
            )
        cam.place(look_at((-0.8, 0.0, 1.2), (0.9, 0.0, 0.1)))
        f = cam.read()
        truth = cam.last_render.z
        both = (f.depth > 0) & (truth > 0)
        biases[corner] = float(np.median((f.depth - truth)[both]))
    assert biases[True] > 0.01
    assert abs(biases[False]) < 0.002
