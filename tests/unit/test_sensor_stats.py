"""The depth-image statistics on synthetic images whose answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from depthservo.tools.sensor_stats import (
    DepthStatsAccumulator,
    fit_levels,
    isolated_holes,
    mixed_windows,
    row_jumps,
    tile_planes,
)


def tilted_plane(h: int = 480, w: int = 640, z0: float = 1.2) -> np.ndarray:
    """Inverse depth linear in (u, v): a plane in space, 1.0-1.5 m."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    return 1.0 / (1.0 / z0 + 1.5e-4 * (u - w / 2) + 1.0e-4 * (v - h / 2))


def test_tile_noise_of_white_noise_on_a_tilted_plane():
    rng = np.random.default_rng(0)
    z = tilted_plane() + rng.normal(0.0, 0.002, (480, 640))
    _, res, rms, _ = tile_planes(z)
    assert len(rms) == 32 * 42  # every 15 x 15 tile is measured
    assert np.median(rms) == pytest.approx(0.002, rel=0.03)  # the plane in 1/z is fitted exactly
    assert np.abs(res.mean()) < 1e-4
    stats = DepthStatsAccumulator().add_all([z]).result()
    busy = [b for b in stats.bins if b.tiles > 100]
    assert busy and all(b.noise_m == pytest.approx(0.002 * 0.94, rel=0.06) for b in busy)  # lower quartile
    assert abs(stats.lag1_row) < 0.05 and abs(stats.lag1_col) < 0.05


def test_lag1_correlation_of_a_row_filtered_field():
    rng = np.random.default_rng(1)
    white = rng.normal(0.0, 1.0, (480, 641))
    field = (white[:, 1:] + white[:, :-1]) / np.sqrt(2.0)  # lag-1 correlation 0.5 along rows, 0 along columns
    z = tilted_plane() + 0.002 * field
    stats = DepthStatsAccumulator().add_all([z]).result()
    assert stats.lag1_row == pytest.approx(0.5, abs=0.06)
    assert abs(stats.lag1_col) < 0.05


def test_level_step_from_quantised_depths():
    step, offset = 2.88e-3, 0.2574
    w = offset + np.arange(60, 650) * step  # 0.47-3.7 m
    z = np.rint((1.0 / w) * 1000.0) / 1000.0  # rounded to millimetres, like OpenNI
    fit = fit_levels(z)
    assert fit is not None
    assert fit[0] == pytest.approx(step, rel=2e-3)
    n = (fit[1] - offset) / step
    assert abs(n - round(n)) < 0.05  # the fitted offset is one of the levels
    assert fit_levels(np.linspace(0.5, 3.0, 2000)) is None  # continuous depths: no levels


def test_edges_gaps_on_each_side_and_mixed_depths():
    z = np.full((30, 60), 2.0)
    z[:, 20:40] = 1.0  # a near strip: far | near | far along every row
    z[:, 16:20] = 0.0  # a 4-pixel shadow on its left
    z[::2, 40] = 1.5  # every other row: a depth between the surfaces at the right edge
    gap, z1, z2 = row_jumps(z, max_gap=6)
    left = z1 > z2  # far on the left of the near surface
    assert np.all(gap[left] == 4)
    assert np.all(gap[~left] == 0)
    windows, mixed = mixed_windows(z)
    assert mixed == 15  # the rows with the in-between pixel
    assert windows > mixed


def test_isolated_holes_need_measured_surroundings():
    z = np.full((40, 40), 1.0)
    z[10, 10] = 0.0  # isolated, smooth surroundings
    z[20, 20:22] = 0.0  # isolated two-pixel hole
    z[30, 30] = 0.0
    z[30, 32] = 0.0  # two holes too close to count as isolated
    z[5:8, 25:35] = 0.0  # a large hole
    z[0, 5] = 0.0  # touching the border
    z[15:40, 0:5] = 2.0  # a depth edge near the hole at (20, 6)
    z[20, 6] = 0.0
    holes, smooth = isolated_holes(z, max_px=4)
    assert holes == 3
    assert smooth == 2
