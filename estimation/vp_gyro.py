"""The depth visual gyroscope of the paper: camera heading from the central vanishing point of the
corridor, found from planes in a single depth frame.

Chen, Chai & Roth, "A single frame depth visual gyroscope and its integration for robot
navigation and mapping in structured indoor environments", J. Intell. Robot. Syst. 2015,
section 3.1, in order:

1. bilateral filter, back-projection (0.5-5 m), voxel filter (:mod:`.depth_points`);
2. the floor from the known camera height plus MSAC; planes orthogonal to it by multi-stage MSAC
   with the orthogonality cost of Algorithm 1; grouping of parallel planes within pi/80
   (:mod:`.msac`);
3. "parallel structures which are more along the principal axis of the camera" are kept: the
   group whose floor lines run within the horizontal field of view (walls facing the camera,
   whose lines run across the view, are discarded);
4. lines from plane pairs (eq. 9): floor x each wall of that group give the lines along the
   corridor, wall x wall of two orthogonal groups the vertical lines (counted, not used for V_z);
5. the central vanishing point V_z (their meeting point), and yaw / pitch from V = K R (eq. 4)
   (:mod:`.vanishing_point`).

The heading given to the filter is the yaw of the *base* relative to the corridor direction,
``yaw_rel = -atan2(d_b,y, d_b,x)`` with d_b = b_R_c K^-1 V_z (the corridor direction in the base
frame); for a camera looking along the base's x axis it is eq. 4's gamma. It lies within the
horizontal field of view (a corridor direction ahead); which corridor it is (the reference
direction, +-pi/2 at sharp turns) is :mod:`.reference`'s business.

Status per frame: ``found``; ``too_few_planes`` (no floor, or no wall along the view);
``rejected`` (a vanishing point was found but fails a check: lines that do not meet within
``max_line_rms_px``, or a corridor direction tilted out of the floor plane by more than
``max_elevation_deg`` -- the camera is fixed on a level base, so its pitch is known).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from depthservo.estimation.depth_points import PointCloudSettings, depth_cloud
from depthservo.estimation.heading import DvgStatus, HeadingObservation
from depthservo.estimation.msac import MsacSettings, Plane, fit_floor, group_parallel, orthogonal_planes
from depthservo.estimation.vanishing_point import (
    ImageLine,
    direction_pixel,
    intersect_lines,
    plane_pair_line,
    vp_direction,
    yaw_pitch,
)
from depthservo.hal.types import DepthFrame, FloatArray


class VpDvgSettings(BaseModel):
    """Settings of the paper's depth visual gyroscope (module doc)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    cloud: PointCloudSettings = Field(default_factory=PointCloudSettings)
    msac: MsacSettings = Field(default_factory=MsacSettings)
    max_floor_tilt_deg: float = Field(5.0, gt=0, description="floor normal within this of the base's up axis")
    fov_margin_deg: float = Field(5.0, ge=0, description="corridor direction within the half FOV + this")
    single_line: bool = Field(
        True, description="lines that do not cross: use their mean 3D direction (else too_few_planes)"
    )
    min_line_support: float = Field(
        0.3, ge=0, le=1, description="a wall gives a line if it has this fraction of the largest's inliers"
    )
    min_crossing_deg: float = Field(
        10.0, ge=0, lt=90, description="lines are intersected if they cross this much"
    )
    max_line_rms_px: float = Field(3.0, gt=0, description="lines must meet within this RMS distance (px)")
    max_elevation_deg: float = Field(3.0, gt=0, description="corridor direction within this of level")
    sigma_deg: float = Field(0.5, gt=0, description="1-sigma heading error with two or more lines (deg)")
    single_line_sigma_deg: float = Field(1.0, gt=0, description="1-sigma heading error from one line (deg)")
    seed: int = Field(0, description="seed of the MSAC sampling")


@dataclass(frozen=True)
class VpDvgResult:
    """One frame of the paper's DVG. Angles in rad; ``vp`` the central vanishing point (px)."""

    status: DvgStatus
    timestamp: float
    reason: str = ""
    yaw_rel: float = math.nan
    camera_yaw: float = math.nan
    camera_pitch: float = math.nan
    vp: FloatArray | None = None
    sigma_rad: float = math.inf
    n_points_raw: int = 0
    n_points: int = 0
    floor: Plane | None = field(default=None, repr=False)
    planes: tuple[Plane, ...] = field(default=(), repr=False)
    lines: tuple[ImageLine, ...] = field(default=(), repr=False)
    vertical_lines: int = 0
    line_rms_px: float = math.nan
    ms: float = math.nan

    @property
    def ok(self) -> bool:
        return self.status is DvgStatus.FOUND

    def observation(self) -> HeadingObservation:
        return HeadingObservation(self.status, self.timestamp, self.yaw_rel, self.sigma_rad, self.ms)


class VanishingPointDvg:
    """The paper's depth visual gyroscope (module doc) for a camera mounted at ``b_T_c`` on a base
    whose frame is on the floor (z up): its height gives the floor, its rotation the heading."""

    def __init__(self, b_T_c: FloatArray, settings: VpDvgSettings | None = None) -> None:
        self.settings = settings or VpDvgSettings()
        self.b_T_c = np.asarray(b_T_c, dtype=np.float64)
        self.rng = np.random.default_rng(self.settings.seed)

    def update(self, frame: DepthFrame) -> VpDvgResult:
        tic = time.perf_counter()
        result = self._measure(frame)
        ms = (time.perf_counter() - tic) * 1e3
        return replace(result, ms=ms)

    def _measure(self, frame: DepthFrame) -> VpDvgResult:
        s, k, t = self.settings, frame.intrinsics, frame.timestamp
        b_R_c, b_t_c = self.b_T_c[:3, :3], self.b_T_c[:3, 3]
        pts, n_raw = depth_cloud(frame.depth, k, s.cloud)
        counts: dict[str, Any] = {"n_points_raw": n_raw, "n_points": len(pts)}
        heights = pts @ b_R_c[2] + b_t_c[2]
        floor = fit_floor(pts, heights, s.msac, self.rng)
        if floor is None:
            return VpDvgResult(DvgStatus.TOO_FEW_PLANES, t, "no floor", **counts)
        if floor.d < 0:  # orient the normal up (towards the camera)
            floor = Plane(-floor.normal, -floor.d, floor.inliers, floor.cost, floor.c_alpha)
        tilt = math.degrees(math.acos(min(1.0, float(b_R_c[2] @ floor.normal))))
        if tilt > s.max_floor_tilt_deg:
            return VpDvgResult(DvgStatus.REJECTED, t, f"floor tilted {tilt:.1f} deg", floor=floor, **counts)
        planes = orthogonal_planes(pts, floor, s.msac, self.rng)
        groups = group_parallel(planes, s.msac.parallel_deg)
        half_fov = math.atan2(k.width / 2.0, k.fx) + math.radians(s.fov_margin_deg)
        axial = [g for g in groups if _along_view(floor.normal, g[0].normal, half_fov)]
        if not axial:
            return VpDvgResult(
                DvgStatus.TOO_FEW_PLANES,
                t,
                "no wall along the view",
                floor=floor,
                planes=tuple(planes),
                **counts,
            )
        largest = max(len(p.inliers) for p in axial[0])
        walls = [p for p in axial[0] if len(p.inliers) >= s.min_line_support * largest]
        pairs = [
            (ln, float(len(p.inliers)))
            for p in walls
            if (ln := plane_pair_line(floor.coefficients, p.coefficients, k))
        ]
        lines, weights = [ln for ln, _ in pairs], [w for _, w in pairs]
        vertical = sum(
            1
            for i, ga in enumerate(groups)
            for gb in groups[i + 1 :]
            for pa in ga
            for pb in gb
            if plane_pair_line(pa.coefficients, pb.coefficients, k) is not None
        )
        common: dict[str, Any] = dict(
            floor=floor, planes=tuple(planes), lines=tuple(lines), vertical_lines=vertical, **counts
        )
        if not lines:
            return VpDvgResult(DvgStatus.TOO_FEW_PLANES, t, "no floor-wall line", **common)
        rms = 0.0
        met = intersect_lines(lines, weights, math.radians(s.min_crossing_deg))
        if met is not None:
            uv, rms = met
        elif s.single_line:
            uv_dir = direction_pixel(_mean_direction(lines, weights), k)
            if uv_dir is None:
                return VpDvgResult(DvgStatus.REJECTED, t, "line parallel to the image", **common)
            uv = uv_dir
        else:
            return VpDvgResult(DvgStatus.TOO_FEW_PLANES, t, "no crossing lines", **common)
        gamma, beta = yaw_pitch(uv, k)
        d_b = b_R_c @ vp_direction(uv, k)
        elevation = math.degrees(math.asin(max(-1.0, min(1.0, float(d_b[2])))))
        common.update(camera_yaw=gamma, camera_pitch=beta, vp=uv, line_rms_px=rms)
        if rms > s.max_line_rms_px:
            return VpDvgResult(DvgStatus.REJECTED, t, f"lines meet within {rms:.1f} px", **common)
        if abs(elevation) > s.max_elevation_deg:
            return VpDvgResult(DvgStatus.REJECTED, t, f"corridor {elevation:.1f} deg off level", **common)
        sigma = math.radians(s.sigma_deg if met is not None else s.single_line_sigma_deg)
        yaw_rel = -math.atan2(float(d_b[1]), float(d_b[0]))
        return VpDvgResult(DvgStatus.FOUND, t, "", yaw_rel=yaw_rel, sigma_rad=sigma, **common)


def _mean_direction(lines: list[ImageLine], weights: list[float]) -> FloatArray:
    """Weighted mean of the lines' 3D directions (signs aligned with the first, forward)."""
    ref = lines[0].direction if lines[0].direction[2] >= 0 else -lines[0].direction
    total = np.zeros(3)
    for ln, w in zip(lines, weights, strict=True):
        d = ln.direction if ln.direction @ ref >= 0 else -ln.direction
        total += w * d
    return total / np.linalg.norm(total)


def _along_view(floor_normal: FloatArray, wall_normal: FloatArray, half_fov: float) -> bool:
    """The floor x wall line direction points within ``half_fov`` of the optical axis."""
    d = np.cross(floor_normal, wall_normal)
    n = float(np.linalg.norm(d))
    if n < 1e-9:
        return False
    d = d / n
    if d[2] < 0:
        d = -d
    return math.atan2(math.hypot(float(d[0]), float(d[1])), float(d[2])) <= half_fov
