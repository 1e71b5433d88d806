"""Depth map -> filtered, thinned point cloud: the front end of the depth visual gyroscope.

Chen, Chai & Roth, "A single frame depth visual gyroscope and its integration for robot
navigation and mapping in structured indoor environments" (J. Intell. Robot. Syst. 2015),
section 3.1: "Before generating points from depth images, the bilateral filter is applied for
smoothing the surface while preserving the geometrical edges. The voxel filter is used afterwards
[...] the number of points for each frame is reduced to around 2 % from its original size."

1. bilateral filter (Tomasi & Manduchi 1998) on the metric depth, OpenCV's ``bilateralFilter``
   on float32 metres: w(p, q) = exp(-|p - q|^2 / 2 s_space^2) exp(-(z_p - z_q)^2 / 2 s_range^2).
   Missing pixels (z = 0) lie metres away in range, so their weight is ~0; they stay missing;
2. back-projection P = z K^-1 (u, v, 1)^T of the pixels within [min_range, max_range]
   (the paper uses 0.5-5 m);
3. voxel filter: the centroid of the points of each occupied voxel (edge ``voxel_size``).
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from depthservo.hal.types import CameraIntrinsics, FloatArray


def bilateral_depth(
    depth: NDArray[np.floating], diameter: int = 5, sigma_range_m: float = 0.05, sigma_space_px: float = 2.0
) -> NDArray[np.float32]:
    """Edge-preserving smoothing of a metric depth map (step 1); missing pixels stay 0."""
    z = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    out = np.asarray(cv2.bilateralFilter(z, diameter, sigma_range_m, sigma_space_px), dtype=np.float32)
    out[z <= 0] = 0.0
    return out


def points_in_range(
    depth: NDArray[np.floating], intrinsics: CameraIntrinsics, min_range: float, max_range: float
) -> FloatArray:
    """(N, 3) camera-frame points of the pixels with min_range <= z <= max_range (step 2)."""
    x, y = intrinsics.normalised_grid()
    z = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(z) & (z >= min_range) & (z <= max_range)
    zv = z[valid]
    return np.column_stack([x[valid] * zv, y[valid] * zv, zv])


def voxel_filter(points: FloatArray, voxel_size: float) -> FloatArray:
    """Centroid of the points of every occupied voxel of edge ``voxel_size`` (step 3)."""
    if len(points) == 0:
        return points.reshape(0, 3)
    cells = np.floor(points / voxel_size).astype(np.int64)
    cells -= cells.min(axis=0)
    shape = cells.max(axis=0) + 1
    size = int(np.prod(shape))
    sums: FloatArray  # per-voxel sums of the points (numpy types column_stack Any)
    if size <= 8_000_000:  # a dense grid of bins: linear time
        keys = (cells[:, 0] * shape[1] + cells[:, 1]) * shape[2] + cells[:, 2]
        counts = np.bincount(keys, minlength=size)
        occupied = np.flatnonzero(counts)
        sums = np.column_stack([np.bincount(keys, points[:, i], size)[occupied] for i in range(3)])
        return sums / counts[occupied, None]
    keys = (cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2]  # sparse: sort the keys
    n: NDArray[np.intp]  # the points per voxel (numpy types np.unique's outputs Any)
    _, inverse, n = np.unique(keys, return_inverse=True, return_counts=True)
    sums = np.column_stack([np.bincount(inverse, points[:, i], len(n)) for i in range(3)])
    return sums / n[:, None]


class PointCloudSettings(BaseModel):
    """Front-end settings (defaults: the paper's 0.5-5 m; a 0.1 m voxel keeps ~2 % of the points
    of a 320x240 corridor frame, as the paper's filter did of its frames)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    bilateral_diameter: int = Field(5, ge=1, le=15, description="bilateral filter window (px)")
    sigma_range_m: float = Field(0.05, gt=0, description="bilateral range sigma (m)")
    sigma_space_px: float = Field(2.0, gt=0, description="bilateral spatial sigma (px)")
    min_range: float = Field(0.5, ge=0, description="nearest depth used (m)")
    max_range: float = Field(5.0, gt=0, description="farthest depth used (m)")
    voxel_size: float = Field(0.1, gt=0, description="voxel filter edge (m)")


def depth_cloud(
    depth: NDArray[np.floating], intrinsics: CameraIntrinsics, settings: PointCloudSettings
) -> tuple[FloatArray, int]:
    """Steps 1-3: (thinned points, number of points before the voxel filter)."""
    s = settings
    smooth = bilateral_depth(depth, s.bilateral_diameter, s.sigma_range_m, s.sigma_space_px)
    pts = points_in_range(smooth, intrinsics, s.min_range, s.max_range)
    return voxel_filter(pts, s.voxel_size), len(pts)
