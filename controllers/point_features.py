"""Point features of seed 003: centroids of circular marks in the colour image, depth per mark.

The seed paper (003_0162cc40ab6a33d5.txt, sections 2 and 4) servos on "the pixel values of the
centroid detected from circle marks", and on the distance of each mark to the RGB-D camera. Here:

* :class:`MarkDetector` thresholds the colour image (grey level below/above a threshold, Otsu's
  threshold by default, or distance to a mark colour), takes the outer contours of the mask and keeps
  the blobs of plausible size and elliptic shape (area against the ellipse of the blob's second
  moments, axis ratio); the centroid is the blob's first moment (m10/m00, m01/m00).
* :func:`mark_depths` gives each mark's depth robustly: the median of the valid depths (> 0) of the
  registered depth map inside the mark, eroded by one pixel to keep mixed border pixels out.
* :func:`match_by_geometry` orders points like a template of the same planar target seen from
  another pose (the paper's start and goal lists are in different cyclic orders); a rigid motion of
  a plane seen from one side keeps the cyclic order of its points in the image, so only the cyclic
  shift is unknown: the shift whose 2-D similarity fit is best, and among near-equal fits the one
  with the smallest rotation, wins.
* :class:`MarkTracker` keeps the order from frame to frame (assignment to the previous frame's
  points, gated) and reports a mark that vanished, jumped, shrank (partly hidden) or touches the
  image border as ``StepStatus.FEATURE_LOST``; the law then commands zero velocity.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field
from scipy.optimize import linear_sum_assignment

from depthservo.controllers.base import LawOutput, StepStatus
from depthservo.controllers.ibvs import IbvsLaw, IbvsReference, PointFeatures
from depthservo.hal.types import DepthFrame, FloatArray

_ERODE_KERNEL = np.ones((3, 3), np.uint8)


@dataclass(frozen=True, eq=False)
class Mark:
    """One detected mark: centroid (u, v) in pixels, area (px), shape figures, its pixels.

    ``mask`` (uint8, 1 inside) covers the bounding box ``bbox`` = (x, y, w, h).
    """

    u: float
    v: float
    area: float
    axis_ratio: float
    fill: float
    bbox: tuple[int, int, int, int]
    mask: NDArray[np.uint8]

    @property
    def center(self) -> tuple[float, float]:
        return (self.u, self.v)


@dataclass(frozen=True)
class Detection:
    """All marks found in one image, the threshold used and how many blobs were rejected."""

    marks: list[Mark]
    threshold: float
    rejected: int


class MarkDetector:
    """Find circular marks (dark on a light board by default) in a colour image."""

    class Params(BaseModel):
        model_config = ConfigDict(extra="forbid")
        polarity: Literal["dark", "bright"] = Field(
            "dark", description="marks darker or brighter than the board"
        )
        threshold: int | None = Field(
            None, ge=0, le=255, description="grey threshold; None: Otsu's threshold of each image"
        )
        color_rgb: tuple[int, int, int] | None = Field(
            None, description="if set, marks are pixels within color_tolerance of this RGB colour"
        )
        color_tolerance: float = Field(60.0, gt=0.0, description="RGB distance for color_rgb")
        min_area_px: int = Field(6, ge=1, description="smallest mark area in pixels")
        max_area_fraction: float = Field(0.02, gt=0.0, le=1.0, description="largest mark area / image area")
        min_fill: float = Field(
            0.75, gt=0.0, le=1.0, description="area / area of the moments' ellipse (1 for an ellipse)"
        )
        min_axis_ratio: float = Field(0.3, gt=0.0, le=1.0, description="minor / major axis of the blob")

    def __init__(self, params: Params | None = None) -> None:
        self.params = params if params is not None else self.Params()

    def binary(self, color: NDArray[np.uint8]) -> tuple[NDArray[np.uint8], float]:
        """Mask of candidate mark pixels (255) and the threshold used."""
        p = self.params
        if p.color_rgb is not None:
            diff = color.astype(np.int16) - np.array(p.color_rgb, dtype=np.int16)
            dist2 = np.einsum("ijk,ijk->ij", diff, diff, dtype=np.int32)
            return (dist2 <= p.color_tolerance**2).astype(np.uint8) * 255, float(p.color_tolerance)
        grey = color if color.ndim == 2 else cv2.cvtColor(color, cv2.COLOR_RGB2GRAY)
        mode = cv2.THRESH_BINARY_INV if p.polarity == "dark" else cv2.THRESH_BINARY
        if p.threshold is None:
            # Otsu's threshold from every other pixel (the histogram is the same, 4x cheaper)
            t = cv2.threshold(np.ascontiguousarray(grey[::2, ::2]), 0, 255, mode | cv2.THRESH_OTSU)[0]
        else:
            t = float(p.threshold)
        return cv2.threshold(grey, t, 255, mode)[1], float(t)

    def detect(self, color: NDArray[np.uint8]) -> Detection:
        """Blobs of the mask that look like marks (size and ellipse tests), with their moments.

        Blobs are the outer contours of the mask (cv2.findContours, far cheaper than labelling the
        whole image); each blob's pixels are its filled contour within the mask (holes excluded).
        A mark inside a hole of another blob (a board on a dark floor) is a blob of its own.
        """
        p = self.params
        mask, thr = self.binary(color)
        # two-level hierarchy: the outer boundary of every blob is a top-level contour, also of a
        # blob lying in a hole of another (a mark on a white board on a dark floor)
        contours, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
        max_area = p.max_area_fraction * mask.shape[0] * mask.shape[1]
        marks: list[Mark] = []
        rejected = 0
        for i, contour in enumerate(contours):
            if hierarchy[0][i][3] != -1:  # the boundary of a hole
                continue
            x, y, w, h = cv2.boundingRect(contour)
            if w * h < p.min_area_px or cv2.contourArea(contour) > max_area:
                rejected += 1
                continue
            roi = np.zeros((h, w), np.uint8)
            cv2.drawContours(roi, [contour], -1, 1, thickness=-1, offset=(-x, -y))
            roi &= mask[y : y + h, x : x + w] > 0
            m = cv2.moments(roi, binaryImage=True)
            area = m["m00"]
            if area < p.min_area_px or area > max_area:
                rejected += 1
                continue
            mu20, mu02, mu11 = m["mu20"] / area, m["mu02"] / area, m["mu11"] / area
            common = math.sqrt(max(((mu20 - mu02) * 0.5) ** 2 + mu11 * mu11, 0.0))
            lam1 = (mu20 + mu02) * 0.5 + common
            lam2 = (mu20 + mu02) * 0.5 - common
            # a filled ellipse of semi-axes (a, b) has second moments a^2/4, b^2/4 and area pi a b;
            # a pixelated disc of area A has variance A/(4 pi) + 1/12 per axis (pixel size), removed
            lam1c, lam2c = max(lam1 - 1.0 / 12.0, 1e-9), max(lam2 - 1.0 / 12.0, 1e-9)
            fill = area / (4.0 * math.pi * math.sqrt(lam1c * lam2c))
            ratio = math.sqrt(lam2c / lam1c)
            if ratio < p.min_axis_ratio or not (p.min_fill <= fill <= 1.0 / p.min_fill):
                rejected += 1
                continue
            marks.append(
                Mark(
                    u=x + m["m10"] / area,
                    v=y + m["m01"] / area,
                    area=float(area),
                    axis_ratio=ratio,
                    fill=fill,
                    bbox=(x, y, w, h),
                    mask=roi,
                )
            )
        return Detection(marks, thr, rejected)


def mark_depths(depth: NDArray[np.float32], marks: list[Mark]) -> FloatArray:
    """Median of the valid depths (finite, > 0) inside each mark, NaN where the mark has none.

    The mark is eroded by one pixel first (mixed pixels at a depth edge or a registration offset
    at the border of the mark); a mark too small to survive erosion uses all its pixels.
    """
    out = np.full(len(marks), np.nan)
    for i, mk in enumerate(marks):
        x, y, w, h = mk.bbox
        inside = mk.mask
        eroded = cv2.erode(inside, _ERODE_KERNEL) if min(w, h) >= 5 else inside
        if not eroded.any():
            eroded = inside
        d = depth[y : y + h, x : x + w][eroded.astype(bool)]
        d = d[np.isfinite(d) & (d > 0)]
        if d.size:
            out[i] = float(np.median(d))
    return out


def cyclic_order(points: FloatArray) -> NDArray[np.intp]:
    """Indices of the points sorted by angle about their centroid (clockwise on screen, v down).

    Starts with the point whose angle is closest above -3 pi / 4 (the top-left of a square).
    """
    p = np.asarray(points, dtype=np.float64)
    c = p.mean(axis=0)
    ang = np.arctan2(p[:, 1] - c[1], p[:, 0] - c[0])
    ang = np.mod(ang + 0.75 * math.pi, 2.0 * math.pi)
    return np.argsort(ang, kind="stable")


def _similarity_fit(src: FloatArray, dst: FloatArray) -> tuple[float, float]:
    """Best 2-D similarity dst ~ s R src + t (least squares, no reflection).

    Returns (rms residual / rms radius of dst, rotation angle in rad).
    """
    a = src - src.mean(axis=0)
    b = dst - dst.mean(axis=0)
    za = a[:, 0] + 1j * a[:, 1]
    zb = b[:, 0] + 1j * b[:, 1]
    k = complex(np.vdot(za, zb) / max(np.vdot(za, za).real, 1e-300))  # s e^{i theta}
    res = zb - k * za
    scale = math.sqrt(float(np.mean(np.abs(zb) ** 2))) or 1.0
    return math.sqrt(float(np.mean(np.abs(res) ** 2))) / scale, math.atan2(k.imag, k.real)


def match_by_geometry(
    points: FloatArray, template: FloatArray, tie_tolerance: float = 0.1
) -> NDArray[np.intp]:
    """Permutation ``perm`` with ``points[perm][i]`` the image of ``template[i]``.

    Both are views of one planar target, from poses that need not be close. Both point sets are
    put in cyclic order (:func:`cyclic_order`); every cyclic shift is scored by the residual of the
    best 2-D similarity from the template to the points (normalised by the points' spread); among
    the shifts within ``tie_tolerance`` of the best residual, the smallest rotation wins (a square
    target is ambiguous up to its symmetry; the smallest image rotation is the usual answer).
    """
    p = np.asarray(points, dtype=np.float64)
    t = np.asarray(template, dtype=np.float64)
    if p.shape != t.shape or p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3:
        raise ValueError(f"match_by_geometry: need two (N, 2) arrays, N >= 3; got {p.shape} and {t.shape}")
    n = p.shape[0]
    po, to = cyclic_order(p), cyclic_order(t)
    scores = []
    for shift in range(n):
        rolled = np.roll(po, -shift)
        res, ang = _similarity_fit(t[to], p[rolled])
        scores.append((res, abs(ang), shift))
    best = min(s[0] for s in scores)
    _, _, shift = min((s for s in scores if s[0] <= best + tie_tolerance), key=lambda s: s[1])
    rolled = np.roll(po, -shift)
    perm = np.empty(n, dtype=np.intp)
    perm[to] = rolled
    return perm


class MarkTracker:
    """Four (``count``) marks tracked from frame to frame, in a fixed order.

    The first frame is ordered like ``template`` (by :func:`match_by_geometry`; without a
    template, in :func:`cyclic_order`); each later frame is assigned to the previous frame's points
    (Hungarian assignment on pixel distance). A mark is lost, and the status is FEATURE_LOST,
    when fewer than ``count`` marks are found, one moved more than ``gate_px`` since the last good
    frame, one's area falls below ``min_area_ratio`` of the median mark (partly hidden), or one
    touches the image border. The previous points are kept, so tracking resumes when the mark
    comes back near where it was lost.
    """

    def __init__(
        self,
        count: int = 4,
        detector: MarkDetector | None = None,
        template: FloatArray | None = None,
        gate_px: float | None = None,
        min_area_ratio: float = 0.6,
        border_px: int = 1,
    ) -> None:
        if count < 3:
            raise ValueError(f"MarkTracker: need at least 3 marks, got {count}")
        self.count = count
        self.detector = detector if detector is not None else MarkDetector()
        self.template = None if template is None else np.asarray(template, dtype=np.float64)
        self.gate_px = gate_px
        self.min_area_ratio = min_area_ratio
        self.border_px = border_px
        self.previous: FloatArray | None = None
        self.lost_frames = 0

    def reset(self, template: FloatArray | None = None) -> None:
        """Forget the previous points; the next frame is ordered like ``template``."""
        self.template = None if template is None else np.asarray(template, dtype=np.float64)
        self.previous = None
        self.lost_frames = 0

    def _lost(self, frame: DepthFrame, reason: str, found: int) -> PointFeatures:
        self.lost_frames += 1
        prev = self.previous if self.previous is not None else np.full((self.count, 2), np.nan)
        status = StepStatus.NO_FEATURES if found == 0 else StepStatus.FEATURE_LOST
        return PointFeatures(
            pixels=prev.copy(),
            depths=np.full(self.count, np.nan),
            intrinsics=frame.intrinsics,
            status=status,
            timestamp=frame.timestamp,
            info={"marks_found": float(found), f"lost_{reason}": 1.0, "lost_frames": float(self.lost_frames)},
        )

    def update(self, frame: DepthFrame) -> PointFeatures:
        """Detect, order and measure the marks of one frame."""
        if frame.color is None:
            return self._lost(frame, "no_color_image", 0)
        det = self.detector.detect(frame.color)
        marks = det.marks
        h, w = frame.depth.shape
        gate = self.gate_px if self.gate_px is not None else 0.06 * w
        if len(marks) < self.count:
            return self._lost(frame, "missing", len(marks))
        pts = np.array([m.center for m in marks])
        if self.previous is not None:
            cost = np.linalg.norm(pts[:, None, :] - self.previous[None, :, :], axis=2)
            rows, cols = linear_sum_assignment(cost)
            chosen = np.empty(self.count, dtype=np.intp)
            chosen[cols] = rows
            if float(cost[chosen, np.arange(self.count)].max()) > gate:
                return self._lost(frame, "jump", len(marks))
        else:
            if len(marks) > self.count:
                # keep the ``count`` marks of the most common size (stray blobs differ in size)
                areas = np.array([m.area for m in marks])
                med = np.median(areas)
                keep = np.argsort(np.abs(np.log(areas / med)))[: self.count]
                pts_keep = pts[keep]
            else:
                keep = np.arange(self.count)
                pts_keep = pts
            if self.template is not None:
                chosen = keep[match_by_geometry(pts_keep, self.template)]
            else:
                chosen = keep[cyclic_order(pts_keep)]
        sel = [marks[i] for i in chosen]
        areas = np.array([m.area for m in sel])
        if float(areas.min()) < self.min_area_ratio * float(np.median(areas)):
            return self._lost(frame, "shrunk", len(marks))
        b = self.border_px
        for m in sel:
            x, y, bw, bh = m.bbox
            if x < b or y < b or x + bw > w - b or y + bh > h - b:
                return self._lost(frame, "at_border", len(marks))
        pixels = pts[chosen]
        depths = mark_depths(frame.depth, sel)
        self.previous = pixels.copy()
        self.lost_frames = 0
        return PointFeatures(
            pixels=pixels,
            depths=depths,
            intrinsics=frame.intrinsics,
            status=StepStatus.OK,
            timestamp=frame.timestamp,
            info={
                "marks_found": float(len(marks)),
                "min_mark_area_px": float(areas.min()),
                "threshold": det.threshold,
            },
        )


class TrackedIbvsLaw:
    """IBVS on tracked marks: :meth:`MarkTracker.update` on each frame, then the pure IBVS law.

    The tracker keeps the marks' order from frame to frame (its only state); ``reset`` forgets it.
    The last features, and the time spent detecting and in the law (the paper's Table 1), are kept
    in ``info`` (``image_ms``, ``law_ms``) and in :attr:`last` for the records.
    """

    def __init__(self, law: IbvsLaw, tracker: MarkTracker) -> None:
        self.law = law
        self.tracker = tracker
        self.last: PointFeatures | None = None

    def reset(self) -> None:
        self.tracker.reset(template=self.tracker.template)
        self.last = None

    def step(self, frame: DepthFrame, reference: IbvsReference | None) -> LawOutput:
        t0 = time.perf_counter()
        feats = self.tracker.update(frame)
        t1 = time.perf_counter()
        out = self.law.step(feats, reference)
        t2 = time.perf_counter()
        self.last = feats
        out.info.setdefault("marks_found", feats.info.get("marks_found", math.nan))
        out.info["image_ms"] = 1e3 * (t1 - t0)
        out.info["law_ms"] = 1e3 * (t2 - t1)
        return out
