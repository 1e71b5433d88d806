"""Sphere detection in time-of-flight depth + amplitude images (seed 002, section 4.1).

The paper separates the ball from the background "by means of distance segmentation", then,
"after smoothing and edge filtering", finds the centre of the disc "by common 2D-ellipse fitting
algorithms, e.g. (Fitzgibbon et al., 1999)", and lifts the centre pixel to 3D with the measured
depth (equations 1-2):

    p_n = K^-1 p_p = [X/Z, Y/Z, 1]^T                    (1)
    P   = Z p_n                                          (2)

Pipeline of :meth:`SphereDetector.detect` (one 176 x 144 frame takes well under a millisecond):

1. **Validity / distance segmentation**: pixels with a depth in [min_range_m, max_range_m]
   (and, when the frame has an amplitude image, an amplitude above ``min_amplitude_fraction``
   of its 99th percentile: the ToF noise grows as the amplitude falls).
2. **Smoothing**: a 3x3 (or 5x5) median filter removes speckle noise and isolated flying pixels.
3. **Edge filtering**: a pixel whose depth differs from a 4-neighbour by more than
   max(edge_jump_m, edge_jump_relative * Z) is an edge. Edges split the image into depth-continuous
   regions (connected components); the rim of flying pixels between the sphere and the
   background lands in the edges or in tiny components that are dropped.
4. **Ellipse fit** on the region's contour: contour points whose outside neighbourhood (7x7, to
   reach past a ring of flying pixels) is *nearer* belong to an occluder's edge, points on the
   image border to the image's edge; only the remaining *silhouette* points are fitted, with
   ``cv2.fitEllipseDirect`` (Fitzgibbon's direct least-squares ellipse fit, the paper's
   reference), and the ellipse centre is moved to the image of the sphere centre
   (:func:`sphere_direction`: off axis the two differ). When the silhouette covers less than
   ``min_ellipse_coverage`` of the circle (a partly hidden sphere) the tangent cone of the
   silhouette rays is fitted instead (:func:`fit_silhouette_cone`, linear and exact under
   perspective): an ellipse fitted to a short arc is ill-conditioned. Once the distance D is known
   (step 6) and the size checked (step 5), an outline covering less than
   ``known_radius_below_coverage`` of the circle is refitted with the angular radius fixed at
   asin(R / D) (:func:`fit_silhouette_cone_known_angle`): on a half arc of a few pixels the free
   radius, and with it the centre, is poorly fixed (a half-hidden sphere 1.2 m away: centre off
   by 1.2-3.2 px with the free fit, 0.3-1.3 px with the known radius).
5. **Consistency with a sphere of radius R at the measured depth** (this is what rejects a
   false sphere made of wrapped ToF distances, a wall patch or a flat object):

   * radius: the fitted radius matches r_exp = f R / sqrt(D^2 - R^2) (D the distance to the
     centre) within ``radius_tolerance`` (+1 px for pixel quantisation);
   * circularity: the outline points lie on the fitted circle (RMS residual below
     ``max_outline_residual`` of the radius, or 1.25 px), and cover at least ``min_arc_coverage``
     of it; the ellipse (used when its axis ratio is at least ``min_axis_ratio``) is round;
   * the region lies inside the sphere's cone and fills enough of its disc;
   * 3D shape (``max_sphere_plane_ratio``): the region's 3D points (P = t ray) must fit the
     sphere of radius R at the fitted centre better than their best plane: median distance to the
     sphere <= ratio x median distance to the plane, unless the plane is nearer on at most 65 %
     of the points (noise). A flat disc, a box face seen through an opening, or a plane patch of
     the right size fail; a far sphere whose cap is lost in the noise fits both equally and
     passes (so does a far flat disc: at 1.5 m the two cannot be told apart).

   A wrapped far surface seen at a short (wrong) distance has the wrong size for that distance.

6. **Depth of the centre** (radius correction, documented choice): the ray of sphere pixel i
   meets the surface at range t_i (from its measured depth) at the angle g_i from the centre
   direction c, so the centre is at D_i = t_i cos g_i + sqrt(R^2 - t_i^2 sin^2 g_i) (exact for a
   sphere); D is the median of the D_i and P = D c, i.e. Z = D c_z in equation (2). The median
   of the raw pixel depths alone would sit about 0.7 R in front of the centre.

Without a sphere, :meth:`SphereDetector.detect` returns ``None``; the law turns that into
``StepStatus.NO_FEATURES`` and zero velocity.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from depthservo.hal.types import CameraIntrinsics, DepthFrame, FloatArray

log = logging.getLogger(__name__)


#: Sphere of the paper: "a sphere of ca. 10 cm diameter".
PAPER_SPHERE_RADIUS_M = 0.05


class SphereDetectorParams(BaseModel):
    """Parameters of :class:`SphereDetector` (defaults work for the seed-002 set-up)."""

    model_config = ConfigDict(extra="forbid")

    sphere_radius_m: float = Field(
        PAPER_SPHERE_RADIUS_M, gt=0.0, description="radius R of the tracked sphere (paper: ~0.05 m)"
    )
    min_range_m: float = Field(0.15, ge=0.0, description="nearest valid depth (m)")
    max_range_m: float = Field(
        7.5, gt=0.0, description="farthest depth considered (distance segmentation; ToF: 7.5 m at 20 MHz)"
    )
    min_amplitude_fraction: float = Field(
        0.0, ge=0.0, lt=1.0,
        description="drop pixels whose amplitude is below this fraction of the frame's 99th percentile",
    )
    median_kernel: int = Field(3, description="median filter size: 1 (off), 3 or 5")
    edge_jump_m: float = Field(0.04, gt=0.0, description="depth step (m) between neighbours that is an edge")
    edge_jump_relative: float = Field(
        0.03, ge=0.0, description="edge threshold relative to the depth (noise grows with range)"
    )
    min_area_px: int = Field(20, ge=3, description="smallest region (pixels) considered")
    radius_tolerance: float = Field(
        0.3, gt=0.0, lt=1.0, description="allowed relative error of the fitted radius vs. f R / D"
    )
    min_axis_ratio: float = Field(
        0.7, gt=0.0, le=1.0, description="minor / major axis of the ellipse, else the circle fit is used"
    )
    max_outline_residual: float = Field(
        0.08, gt=0.0, description="RMS distance of the outline points from the circle, relative to its radius"
    )
    min_fill: float = Field(
        0.3, gt=0.0, le=1.0, description="region area / fitted disc area (a half-hidden sphere fills ~0.5)"
    )
    min_inside: float = Field(0.9, gt=0.0, le=1.0, description="fraction of the region inside the disc")
    min_silhouette_points: int = Field(6, ge=5, description="fewest silhouette points to fit")
    refine_outline: bool = Field(
        True, description="re-segment by distance near the first fit and refit (recovers a noisy rim)"
    )
    min_radius_px: float = Field(
        4.0, gt=0.0,
        description="smallest image radius (px) of a sphere: farther than f R / r it is not told from noise",
    )
    min_arc_coverage: float = Field(
        0.3, gt=0.0, le=1.0,
        description="fraction of the circle the outline must cover (a half-hidden sphere: about 0.4)",
    )
    min_ellipse_coverage: float = Field(
        0.7, gt=0.0, le=1.0, description="coverage from which the ellipse fit (not the circle) is used"
    )
    known_radius_below_coverage: float = Field(
        0.6, ge=0.0, le=1.0,
        description="on an outline covering less of the circle than this, refit the centre with the "
        "radius the measured distance gives (a short arc, e.g. a half-hidden sphere); 0 disables",
    )
    known_radius_min_misfit: float = Field(
        0.15, ge=0.0, description="... when the free fit's radius is off the expected one by more than this "
        "fraction (a short arc whose radius the fit got right keeps its centre)",
    )
    max_sphere_plane_ratio: float | None = Field(
        1.5, gt=0.0,
        description="median distance of the region's points to the sphere over that to their best plane "
        "must not exceed this (flat things fail); None disables",
    )


@dataclass(frozen=True)
class SphereDetection:
    """A detected sphere: centre pixel, image radius and 3D centre in the camera frame."""

    u: float  # image of the sphere centre (pixels): K (x, y, 1) of the direction below
    v: float
    radius_px: float  # radius of the fitted disc (pixels)
    position: FloatArray  # (X, Y, Z) of the sphere centre, camera frame (m), equation (2)
    method: str  # "ellipse" (Fitzgibbon direct fit) or "circle" (partial arc)
    pixels: int
    coverage: float  # fraction of the circle covered by silhouette points
    axis_ratio: float
    sphere_residual_m: float  # median distance of the region's points to the fitted sphere
    timestamp: float = 0.0

    @property
    def normalised(self) -> tuple[float, float]:
        """(x, y) = (X/Z, Y/Z), equation (1)."""
        x, y, z = self.position
        return float(x / z), float(y / z)


@dataclass
class Candidate:
    """A region examined by the detector, and why it was kept or rejected (for diagnostics)."""

    label: int
    area: int
    depth_m: float
    reason: str = "accepted"
    detection: SphereDetection | None = None
    score: float = math.inf
    extra: dict[str, float] = field(default_factory=dict)


def _rays(pts: FloatArray, k: CameraIntrinsics) -> FloatArray:
    """Unit ray directions of pixels (u, v), shape (n, 3)."""
    d = np.column_stack([(pts[:, 0] - k.cx) / k.fx, (pts[:, 1] - k.cy) / k.fy, np.ones(len(pts))])
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def fit_silhouette_cone(pts: FloatArray, k: CameraIntrinsics) -> tuple[FloatArray, float] | None:
    """Centre direction c (unit) and angular radius beta of a sphere from silhouette pixels.

    The rays d_i tangent to a sphere form a circular cone about the centre direction:
    d_i . c = cos(beta). With w = c / cos(beta) this is linear, D w = 1, solved by least squares;
    c = w / |w|, cos(beta) = 1 / |w|. Exact under perspective and well conditioned on a partial
    arc (a partly hidden sphere), where an ellipse fit is not.
    """
    rays = _rays(pts, k)
    try:  # normal equations: 3 unknowns, well conditioned for any arc of a few pixels
        w = np.linalg.solve(rays.T @ rays, rays.sum(axis=0))
    except np.linalg.LinAlgError:
        return None
    nw = float(np.linalg.norm(w))
    if not np.isfinite(nw) or nw <= 1.0 or w[2] <= 0:
        return None
    return w / nw, math.acos(1.0 / nw)


def fit_silhouette_cone_known_angle(
    pts: FloatArray, k: CameraIntrinsics, beta: float, start: FloatArray, iterations: int = 8
) -> FloatArray | None:
    """Centre direction c (unit) of the cone of angular radius ``beta`` through silhouette rays.

    Gauss-Newton on sum_i (acos(d_i . c) - beta)^2 over the two tangent directions of c, from
    ``start``: with the radius known (from the measured distance), two unknowns instead of three,
    so a short arc (a partly hidden sphere) still fixes the centre. None if it does not converge.
    """
    rays = _rays(pts, k)
    c = np.asarray(start, dtype=np.float64) / float(np.linalg.norm(start))
    for _ in range(iterations):
        e1 = np.cross(c, [0.0, 1.0, 0.0] if abs(c[1]) < 0.9 else [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(c, e1)
        cosg = np.clip(rays @ c, -1.0, 1.0)
        g = np.arccos(cosg)
        sing = np.maximum(np.sin(g), 1e-9)
        # d(acos(d . c)) / d(c + a e1 + b e2) = -(d . e) / sin(g)
        jac = -np.column_stack((rays @ e1, rays @ e2)) / sing[:, None]
        step, *_ = np.linalg.lstsq(jac, -(g - beta), rcond=None)
        c = c + step[0] * e1 + step[1] * e2
        c /= np.linalg.norm(c)
        if float(np.hypot(step[0], step[1])) < 1e-7:
            break
    return c if np.all(np.isfinite(c)) and c[2] > 0 else None


def _median(x: NDArray[np.floating]) -> float:
    """Median (upper median for even sizes) by partition: several times faster than np.median."""
    n = x.size
    return float(np.partition(x, n // 2)[n // 2])


def _quantile(x: NDArray[np.floating], q: float) -> float:
    i = min(int(q * x.size), x.size - 1)
    return float(np.partition(x, i)[i])


def _sphere_and_plane_residuals(
    points: FloatArray, centre: FloatArray, radius: float
) -> tuple[float, float, float]:
    """Median distance of 3D points to a sphere (centre, radius) and to their best plane.

    The plane is fitted by least squares, then again on the points within twice the median
    distance (flying and grazing pixels must not tilt it).
    """
    to_sphere = np.abs(np.linalg.norm(points - centre, axis=1) - radius)
    use = np.ones(len(points), dtype=bool)
    to_plane = to_sphere
    for _ in range(2):
        sel = points[use]
        mean = sel.mean(axis=0)
        _, _, vt = np.linalg.svd(sel - mean, full_matrices=False)
        to_plane = np.abs((points - mean) @ vt[-1])
        use = to_plane <= 2.0 * _median(to_plane) + 1e-9
        if int(use.sum()) < 3:
            break
    return _median(to_sphere), _median(to_plane), float(np.mean(to_sphere > to_plane))


def sphere_direction(u: float, v: float, r_px: float, k: CameraIntrinsics) -> tuple[float, float]:
    """Normalised direction (x, y) of a sphere's centre from its image disc (centre u, v, radius).

    Off the optical axis a sphere projects to an ellipse whose centre lies *outside* the projected
    centre: its near and far edges along the radial line are at tan(alpha -+ beta) (alpha the angle
    of the centre, beta the angular radius), so alpha = (atan(rho - a) + atan(rho + a)) / 2 with
    rho and a the normalised radial position and radius of the disc. (At 0.4 m and 18 degrees off
    axis the correction is 1.5 px; at 1 m, 0.2 px.)
    """
    x, y = (u - k.cx) / k.fx, (v - k.cy) / k.fy
    rho = math.hypot(x, y)
    if rho < 1e-9:
        return x, y
    a = r_px / (0.5 * (k.fx + k.fy))
    alpha = 0.5 * (math.atan(rho + a) + math.atan(rho - a))
    s = math.tan(alpha) / rho
    return x * s, y * s


def _arc_coverage(pts: FloatArray, cx: float, cy: float, r_px: float) -> float:
    """Fraction of the circle covered by silhouette points: 2 pi minus the gaps, over 2 pi.

    A gap is an angular step between consecutive points longer than 2.5 px of arc (or 15 deg),
    so a complete small circle (a few pixels of radius) has a coverage close to 1.
    """
    ang = np.sort(np.arctan2(pts[:, 1] - cy, pts[:, 0] - cx))
    if ang.size < 2:
        return 0.0
    steps = np.diff(np.append(ang, ang[0] + 2 * math.pi))
    limit = max(2.5 / max(r_px, 1e-6), math.radians(15.0))
    return float(1.0 - steps[steps > limit].sum() / (2 * math.pi))


class SphereDetector:
    """Find a sphere of known radius in a ToF :class:`DepthFrame` (see the module docstring)."""

    def __init__(self, params: SphereDetectorParams | None = None) -> None:
        self.params = params or SphereDetectorParams()
        if self.params.median_kernel not in (1, 3, 5):
            raise ValueError(f"median_kernel must be 1, 3 or 5, got {self.params.median_kernel}")
        self._near_kernel = np.ones((7, 7), np.uint8)

    # -- public ----------------------------------------------------------------------------
    def detect(self, frame: DepthFrame) -> SphereDetection | None:
        """The best sphere in the frame, or ``None`` when there is none."""
        best = None
        for cand in self.candidates(frame):
            if cand.detection is not None and (best is None or cand.score < best.score):
                best = cand
        return best.detection if best is not None else None

    def candidates(self, frame: DepthFrame) -> list[Candidate]:
        """Every region large enough to be examined, with the verdict on each."""
        p = self.params
        depth = np.asarray(frame.depth, dtype=np.float32)
        valid = np.isfinite(depth) & (depth >= p.min_range_m) & (depth <= p.max_range_m)
        if frame.amplitude is not None and p.min_amplitude_fraction > 0 and valid.any():
            amp = frame.amplitude
            ref = float(np.percentile(amp[valid], 99.0))
            valid &= amp >= p.min_amplitude_fraction * ref
        if int(valid.sum()) < p.min_area_px:
            return []
        raw = np.where(valid, depth, np.float32(0.0)).astype(np.float32)
        smooth = cv2.medianBlur(raw, p.median_kernel) if p.median_kernel > 1 else raw
        smooth = np.where(smooth >= p.min_range_m, smooth, np.float32(0.0)).astype(np.float32)
        good = smooth > 0
        region = (good & ~self._edges(smooth, good)).astype(np.uint8)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(region, connectivity=4)
        # surfaces that can hide the sphere or continue it: regions of some size (not noise specks,
        # not the random distances of grazing pixels on the sphere's rim)
        solid = (labels > 0) & (stats[:, cv2.CC_STAT_AREA][labels] >= p.min_area_px)
        k = frame.intrinsics
        f = 0.5 * (k.fx + k.fy)
        ctx = _Frame(frame, raw, smooth, solid, f)
        out: list[Candidate] = []
        areas = stats[:, cv2.CC_STAT_AREA]
        mean_depth = np.bincount(labels.ravel(), weights=smooth.ravel(), minlength=n) / np.maximum(areas, 1)
        for label in np.nonzero(areas >= p.min_area_px)[0]:
            if label == 0:
                continue
            area = int(areas[label])
            x0, y0, w, h = (int(v) for v in stats[label, :4])
            z_mean = float(mean_depth[label])
            fits = self._fits(f, z_mean, w, h, area)
            if fits and self._radius_at(f, z_mean) < 0.9 * p.min_radius_px:
                out.append(Candidate(int(label), area, z_mean, reason="too_far"))
                continue
            xa, ya = max(x0 - _PAD, 0), max(y0 - _PAD, 0)
            xb, yb = min(x0 + w + _PAD, k.width), min(y0 + h + _PAD, k.height)
            mask = labels[ya:yb, xa:xb] == label
            if fits:
                cand = self._examine(ctx, mask, xa, ya, int(label), area)
                out.append(cand)
                if cand.reason != "region_outside_disc":
                    continue
            d = smooth[ya:yb, xa:xb][mask]
            z_med = z_mean
            # the region is more than a sphere: a morphological opening at a third of the sphere's
            # radius cuts the thin structures joining it to other surfaces of the same depth (its
            # pole, the floor it stands on); the nearest part of the region sets the scale
            z_near = _quantile(d, 0.05)
            r_near = self._radius_at(f, z_near)
            if r_near < p.min_radius_px:
                out.append(Candidate(int(label), area, z_med, reason="too_far"))
                continue
            kr = max(1, round(0.3 * r_near))
            kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * kr + 1, 2 * kr + 1))
            opened = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, kernel)
            m, sub_labels, sub_stats, _ = cv2.connectedComponentsWithStats(opened, connectivity=8)
            rh, rw = mask.shape
            for sub in range(1, m):
                sub_area = int(sub_stats[sub, cv2.CC_STAT_AREA])
                sx, sy, sw, sh = (int(v) for v in sub_stats[sub, :4])
                if sub_area < p.min_area_px or not self._fits(f, z_near, sw, sh, sub_area):
                    continue
                # give back the rim pixels the opening took (and a stub of the pole), in the
                # sub-region's own box
                cx0, cy0 = max(sx - _PAD, 0), max(sy - _PAD, 0)
                cx1, cy1 = min(sx + sw + _PAD, rw), min(sy + sh + _PAD, rh)
                own = (sub_labels[cy0:cy1, cx0:cx1] == sub).astype(np.uint8)
                sub_mask = mask[cy0:cy1, cx0:cx1] & (cv2.dilate(own, kernel) > 0)
                out.append(self._examine(ctx, sub_mask, xa + cx0, ya + cy0, int(label), int(sub_mask.sum())))
        return out

    def _radius_at(self, f: float, z_surface: float) -> float:
        """Expected image radius (px) of the sphere whose visible surface is at depth z."""
        return f * self.params.sphere_radius_m / max(z_surface + 0.7 * self.params.sphere_radius_m, 1e-6)

    def _fits(self, f: float, z_surface: float, w: int, h: int, area: int) -> bool:
        """A region of this size can be the sphere at that depth (not larger)."""
        r_hi = self._radius_at(f, z_surface) * (1 + self.params.radius_tolerance) + 1.5
        return max(w, h) <= 2 * r_hi + 2 and area <= math.pi * r_hi * r_hi * 1.1

    # -- steps -----------------------------------------------------------------------------
    def _edges(self, d: NDArray[np.float32], good: NDArray[np.bool_]) -> NDArray[np.bool_]:
        """Depth discontinuities: |d_i - d_j| > max(jump, rel * d) for a 4-neighbour j."""
        p = self.params
        thr = np.maximum(p.edge_jump_m, p.edge_jump_relative * d)
        edge = np.zeros(d.shape, dtype=bool)
        dx = np.abs(np.diff(d, axis=1))
        bad_x = (dx > np.minimum(thr[:, 1:], thr[:, :-1])) & good[:, 1:] & good[:, :-1]
        dy = np.abs(np.diff(d, axis=0))
        bad_y = (dy > np.minimum(thr[1:], thr[:-1])) & good[1:] & good[:-1]
        # an edge pixel is the FARTHER one of a discontinuous pair, so the near object keeps its
        # full outline (the farther side of a jump is the background or the occluded sphere);
        # pixels without a measurement are outside every region anyway
        edge[:, 1:] |= bad_x & (d[:, 1:] > d[:, :-1])
        edge[:, :-1] |= bad_x & (d[:, :-1] > d[:, 1:])
        edge[1:] |= bad_y & (d[1:] > d[:-1])
        edge[:-1] |= bad_y & (d[:-1] > d[1:])
        return edge & good

    def _silhouette(self, ctx: _Frame, mask: NDArray[np.bool_], xa: int, ya: int) -> FloatArray | None:
        """Contour points of the region that lie on the sphere's outline (pixel coordinates).

        A contour point is on the outline when every surface (region of at least ``min_area_px``)
        outside the region within 3 px is farther by more than the edge threshold (the
        background), or there is none (no measurement, flying pixels, the random distances of
        grazing pixels). A nearer surface means an occluder; a surface at about the same depth
        means the region continues (its pole, a wall split by noise); points on the image border
        are the image's edge, not the sphere's.
        """
        p = self.params
        rows, cols = ctx.smooth.shape
        h, w = mask.shape
        d_roi = ctx.smooth[ya:ya + h, xa:xa + w]
        contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        if not contours:
            return None
        contour = max(contours, key=len).reshape(-1, 2)
        outside = np.where(ctx.solid[ya:ya + h, xa:xa + w] & ~mask, d_roi, np.float32(np.inf))
        nearest_out = cv2.erode(
            outside.astype(np.float32), self._near_kernel, borderType=cv2.BORDER_CONSTANT, borderValue=np.inf
        )
        cu, cv_ = contour[:, 0], contour[:, 1]
        d_c = d_roi[cv_, cu]
        thr = np.maximum(p.edge_jump_m, p.edge_jump_relative * d_c)
        on_outline = nearest_out[cv_, cu] > d_c + thr
        gu, gv = cu + xa, cv_ + ya
        border = (gu <= 0) | (gv <= 0) | (gu >= cols - 1) | (gv >= rows - 1)
        sil = contour[on_outline & ~border].astype(np.float64)
        sil[:, 0] += xa
        sil[:, 1] += ya
        return sil

    def _examine(
        self, ctx: _Frame, mask: NDArray[np.bool_], xa: int, ya: int, label: int, area: int
    ) -> Candidate:
        p = self.params
        R = p.sphere_radius_m
        f = ctx.f
        k = ctx.frame.intrinsics
        h_roi, w_roi = mask.shape
        d_roi = ctx.smooth[ya:ya + h_roi, xa:xa + w_roi]
        z_med = float(_median(d_roi[mask]))
        cand = Candidate(label=label, area=area, depth_m=z_med)

        # quick size gate at the median depth (the centre is ~0.7 R behind the visible surface)
        vv, uu = np.nonzero(mask)
        w, h = int(uu.max() - uu.min() + 1), int(vv.max() - vv.min() + 1)
        r_gate = f * R / max(z_med + 0.7 * R, 1e-6)
        r_hi = r_gate * (1 + p.radius_tolerance) + 1.5
        if max(w, h) > 2 * r_hi + 2 or area > math.pi * r_hi * r_hi * 1.1:
            cand.reason = "too_large"
            return cand
        if max(w, h) < r_gate * (1 - p.radius_tolerance) - 1.5:  # not even a half disc
            cand.reason = "too_small"
            return cand

        fit = self._fit(ctx, mask, xa, ya, cand)
        depth = self._distance(ctx, mask, xa, ya, fit.centre) if fit is not None else None
        if fit is not None and depth is None:
            cand.reason = "too_few_depth_pixels"
            return cand
        if p.refine_outline:
            if fit is not None and depth is not None:
                guess, d_guess, reach = fit.centre, depth.d_centre, 1.15
                r_first = f * math.tan(fit.beta)
                r_expected = f * R / math.sqrt(max(d_guess * d_guess - R * R, 1e-12))
                needed = r_first < (1.0 - p.radius_tolerance) * r_expected - 1.0  # it would fail
            else:  # no usable outline: start from the region's centroid (a half disc's is 0.42 r off)
                cu0, cv0 = float(uu.mean() + xa), float(vv.mean() + ya)
                guess = _rays(np.array([[cu0, cv0]]), k)[0]
                d_guess, reach, needed = (z_med + 0.7 * R) / guess[2], 1.6, True
            # re-segmentation near the first guess when its circle is too small for the depth (it
            # would fail the size check) or there is none: the sphere's grazing rim is noisy and
            # often cut off the region by the edge filter. Refit on the new outline when it holds.
            refined = self._refine(ctx, mask, xa, ya, guess, d_guess, reach) if needed else None
            if refined is not None:
                mask_r, xa_r, ya_r = refined
                trial = Candidate(label=label, area=int(mask_r.sum()), depth_m=z_med)
                fit_r = self._fit(ctx, mask_r, xa_r, ya_r, trial)
                depth_r = self._distance(ctx, mask_r, xa_r, ya_r, fit_r.centre) if fit_r else None
                if fit_r is not None and depth_r is not None:
                    mask, xa, ya, fit, depth = mask_r, xa_r, ya_r, fit_r, depth_r
                    area = trial.area
                    cand.extra.update(trial.extra, refined=1.0)
                    cand.reason = "accepted"
        if fit is None or depth is None:
            return cand
        centre, beta = fit.centre, fit.beta
        r_px = f * math.tan(beta)

        # the region lies inside the sphere's cone and fills it
        inside = float(np.mean(depth.cos_all >= math.cos(beta + 1.5 / f)))
        fill = area / (math.pi * r_px * r_px)
        cand.extra.update(inside=inside, fill=fill)
        if inside < p.min_inside:
            cand.reason = "region_outside_disc"
            return cand
        if fill < p.min_fill:
            cand.reason = "disc_not_filled"
            return cand

        d_centre = depth.d_centre
        res_sphere, res_plane, plane_wins = _sphere_and_plane_residuals(depth.points, d_centre * centre, R)
        cand.extra.update(sphere_residual_m=res_sphere, plane_residual_m=res_plane, plane_wins=plane_wins)
        # noise alone can make either fit win on half of the points: a flat thing also loses on
        # most of them (a sphere of 5 cm at 3 m under ToF noise: 50-60 %, a flat disc: 75 %)
        if (
            p.max_sphere_plane_ratio is not None
            and res_sphere > p.max_sphere_plane_ratio * res_plane
            and plane_wins > _PLANE_WINS
        ):
            cand.reason = "flat_not_spherical"
            return cand

        # size consistent with a sphere of radius R at that distance: sin(beta) = R / D
        if d_centre <= R:
            cand.reason = "wrong_size_for_depth"
            return cand
        r_exp = f * R / math.sqrt(d_centre * d_centre - R * R)
        cand.extra.update(r_px=r_px, r_exp=r_exp)
        if r_exp < p.min_radius_px:
            cand.reason = "too_far"
            return cand
        if abs(r_px - r_exp) > p.radius_tolerance * r_exp + 1.0:
            cand.reason = "wrong_size_for_depth"
            return cand

        off_size = abs(r_px - r_exp) > p.known_radius_min_misfit * r_exp
        if fit.coverage < p.known_radius_below_coverage and off_size and fit.silhouette is not None:
            # a short arc fixes the radius poorly and, with it, the centre: with the size now
            # checked (within the tolerance, but off), refit the centre with the angular radius
            # the distance gives (asin R / D)
            known = fit_silhouette_cone_known_angle(
                fit.silhouette, k, math.asin(R / d_centre) - 0.5 / f, centre
            )
            if known is not None:
                centre = known
                cand.extra["known_radius_fit"] = 1.0
        position = d_centre * centre  # equation (2): P = Z K^-1 p with Z = D c_z
        x_n, y_n = centre[0] / centre[2], centre[1] / centre[2]
        cand.detection = SphereDetection(
            u=k.fx * x_n + k.cx, v=k.fy * y_n + k.cy, radius_px=r_px, position=position, method=fit.method,
            pixels=area, coverage=fit.coverage, axis_ratio=fit.axis_ratio, sphere_residual_m=res_sphere,
            timestamp=ctx.frame.timestamp,
        )
        cand.score = abs(r_px - r_exp) / r_exp + (1.0 - inside) + 0.1 * (1.0 - fit.coverage)
        return cand

    def _fit(self, ctx: _Frame, mask: NDArray[np.bool_], xa: int, ya: int, cand: Candidate) -> _Fit | None:
        """Outline, circle (cone) fit, coverage and circularity, then the paper's ellipse fit."""
        p = self.params
        f = ctx.f
        k = ctx.frame.intrinsics
        sil = self._silhouette(ctx, mask, xa, ya)
        if sil is None or sil.shape[0] < p.min_silhouette_points:
            cand.reason = "too_few_silhouette_points"
            return None
        cone = fit_silhouette_cone(sil, k)
        if cone is None:
            cand.reason = "fit_failed"
            return None
        centre, beta = cone
        cu_px, cv_px = k.fx * centre[0] / centre[2] + k.cx, k.fy * centre[1] / centre[2] + k.cy
        coverage = _arc_coverage(sil, cu_px, cv_px, f * math.tan(beta))
        cand.extra["coverage"] = coverage
        if coverage < p.min_arc_coverage:
            cand.reason = "arc_too_short"
            return None
        # circularity: the outline points must lie on the fitted circle (also on a partial arc)
        rays_sil = _rays(sil, k)
        residual_px = f * float(np.sqrt(np.mean((np.arccos(np.clip(rays_sil @ centre, -1, 1)) - beta) ** 2)))
        cand.extra["residual_px"] = residual_px
        if residual_px > max(p.max_outline_residual * f * math.tan(beta), 1.25):
            cand.reason = "not_circular"
            return None
        method, axis_ratio = "circle", 1.0
        if coverage >= p.min_ellipse_coverage:
            # the paper's method: Fitzgibbon's direct ellipse fit, then the ellipse centre moved
            # to the image of the sphere centre (sphere_direction). A small noisy outline can give
            # an elongated ellipse: then the circle (cone) fit stands.
            (ex, ey), (ea, eb), _angle = cv2.fitEllipseDirect(sil.astype(np.float32))
            if ea > 0 and eb > 0 and np.isfinite([ex, ey, ea, eb]).all():
                ratio = float(min(ea, eb) / max(ea, eb))
                cand.extra["axis_ratio"] = ratio
                if ratio >= p.min_axis_ratio:
                    method, axis_ratio = "ellipse", ratio
                    x_e, y_e = sphere_direction(float(ex), float(ey), float(ea + eb) / 4.0, k)
                    centre = np.array([x_e, y_e, 1.0]) / math.sqrt(1.0 + x_e * x_e + y_e * y_e)
                    beta = float(np.mean(np.arccos(np.clip(rays_sil @ centre, -1.0, 1.0))))
        # the contour runs through the centres of the outermost pixels: the edge is 0.5 px out
        return _Fit(centre, beta + 0.5 / f, coverage, method, axis_ratio, sil)

    def _distance(
        self, ctx: _Frame, mask: NDArray[np.bool_], xa: int, ya: int, centre: FloatArray
    ) -> _Depth | None:
        """Distance D of the sphere centre from the region's measured depths (see the module doc).

        Along ray i the surface is at range t_i, the ray makes the angle g_i with the centre
        direction, so D_i = t_i cos g_i + sqrt(R^2 - t_i^2 sin^2 g_i) (exact for a sphere); D is
        the median over the pixels whose ray passes within 0.85 R of the centre.
        """
        R = self.params.sphere_radius_m
        k = ctx.frame.intrinsics
        h_roi, w_roi = mask.shape
        vv, uu = np.nonzero(mask)
        rays = _rays(np.column_stack([uu + xa, vv + ya]).astype(np.float64), k)
        cos_all = np.clip(rays @ centre, -1.0, 1.0)
        zr = ctx.raw[ya:ya + h_roi, xa:xa + w_roi][vv, uu].astype(np.float64)
        ok = zr > 0
        t = zr[ok] / rays[ok, 2]
        cg = cos_all[ok]
        lateral = t * np.sqrt(np.maximum(1.0 - cg * cg, 0.0))
        inner = lateral < 0.85 * R
        if int(inner.sum()) < 3:
            return None
        hgt = np.sqrt(np.maximum(R * R - lateral[inner] ** 2, 0.0))
        d_centre = float(_median(t[inner] * cg[inner] + hgt))
        return _Depth(d_centre, cos_all, t[inner, None] * rays[ok][inner])

    def _refine(
        self, ctx: _Frame, mask: NDArray[np.bool_], xa: int, ya: int, c: FloatArray, d_centre: float,
        reach: float,
    ) -> tuple[NDArray[np.bool_], int, int] | None:
        """The sphere's pixels near a first guess (centre direction c, distance), and their offset.

        Pixels within ``reach`` expected radii of the guessed centre whose amplitude is at least
        a third of the region's (or, without an amplitude image, whose depth lies in the sphere's
        depth band), cut from thin attachments by an opening, connected to the region.
        """
        p = self.params
        R = p.sphere_radius_m
        k = ctx.frame.intrinsics
        f = ctx.f
        if d_centre <= R:
            return None
        r_exp = f * R / math.sqrt(d_centre * d_centre - R * R)
        cu, cv_ = k.fx * c[0] / c[2] + k.cx, k.fy * c[1] / c[2] + k.cy
        r_win = (reach + 0.15) * r_exp + 4.0
        x0, y0 = max(int(cu - r_win), 0), max(int(cv_ - r_win), 0)
        x1, y1 = min(int(cu + r_win) + 2, k.width), min(int(cv_ + r_win) + 2, k.height)
        if x1 - x0 < 3 or y1 - y0 < 3:
            return None
        z_c = d_centre * c[2]
        margin = max(p.edge_jump_m, p.edge_jump_relative * z_c)
        sub = ctx.raw[y0:y1, x0:x1]
        yy, xx = np.mgrid[y0:y1, x0:x1]
        near_circle = (xx - cu) ** 2 + (yy - cv_) ** 2 <= (reach * r_exp + 1.5) ** 2
        amp = ctx.frame.amplitude
        if amp is not None:
            # amplitude ~ reflectivity cos(incidence) / d^2 falls to the sphere's rim smoothly, where
            # its distances are the noisiest: the sphere is where the amplitude is at least a third
            # of the region's (its centre's), out to 0.94 R; a loose depth band keeps the nearer
            # occluders, the flying pixels next to them and the background out
            a_sub = amp[y0:y1, x0:x1]
            a_ref = _quantile(amp[ya:ya + mask.shape[0], xa:xa + mask.shape[1]][mask], 0.9)
            band = (a_sub >= a_ref / 3.0) & (sub >= z_c - R - margin) & (sub <= z_c + R + 3.0 * margin)
        else:
            # the grazing rim is the noisiest part: twice the margin behind the tangent depth
            band = (sub >= z_c - R - margin) & (sub <= z_c + 2.0 * margin)
        band &= near_circle
        band = cv2.morphologyEx(band.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
        kr = max(1, round(0.2 * r_exp))
        band = cv2.morphologyEx(
            band, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * kr + 1, 2 * kr + 1))
        )
        # keep the part that overlaps the original region
        own = np.zeros(band.shape, dtype=bool)
        h_roi, w_roi = mask.shape
        oy0, ox0 = ya - y0, xa - x0
        sy0, sx0 = max(oy0, 0), max(ox0, 0)
        sy1, sx1 = min(oy0 + h_roi, band.shape[0]), min(ox0 + w_roi, band.shape[1])
        if sy1 <= sy0 or sx1 <= sx0:
            return None
        own[sy0:sy1, sx0:sx1] = mask[sy0 - oy0:sy1 - oy0, sx0 - ox0:sx1 - ox0]
        _, lab = cv2.connectedComponents(band, connectivity=8)
        ids = np.unique(lab[own & (lab > 0)])
        if ids.size == 0:
            return None
        refined = np.isin(lab, ids)
        if int(refined.sum()) <= int(mask.sum()):
            return None
        return refined, x0, y0


@dataclass(frozen=True)
class _Fit:
    centre: FloatArray  # unit direction of the sphere centre (camera frame)
    beta: float  # angular radius (rad)
    coverage: float
    method: str
    axis_ratio: float
    silhouette: FloatArray | None = None  # the fitted outline pixels (u, v)


@dataclass(frozen=True)
class _Depth:
    d_centre: float  # distance of the centre (m)
    cos_all: FloatArray  # cos of the angle between each region pixel's ray and the centre
    points: FloatArray  # 3D points of the inner pixels (n, 3)


#: margin (px) around a region's bounding box: the outline test looks 3 px out
_PAD = 4
#: a flat region is closer to its plane than to the sphere on more than this fraction of its points
_PLANE_WINS = 0.65


@dataclass(frozen=True)
class _Frame:
    """One frame's images shared by the examination of its regions."""

    frame: DepthFrame
    raw: NDArray[np.float32]
    smooth: NDArray[np.float32]
    solid: NDArray[np.bool_]
    f: float
