"""Salient feature matches between the current and the target view (Hojaij 2013, sec. 3.1.2-3.1.4).

Phase one of the two-phase controller ("Direct visual servoing for grasping using depth maps",
A. Hojaij, MASc thesis, University of Waterloo 2013) detects keypoints in the target image once
and in every current image, matches them with FLANN, and keeps only the *salient* matches: those
whose match strength passes a threshold (sec. 3.1.4, "Deciding on salient features"). Here:

1. detector and descriptor: SIFT (Lowe, IJCV 2004; the free scale-invariant detector that SURF,
   the thesis' choice, approximates) or ORB (Rublee et al., ICCV 2011) as the fast option; the
   image is detected at most ``detect_width`` pixels wide (phase one needs no accuracy, sec.
   3.1.5, and SIFT's cost grows with the area) and the keypoints scaled back;
2. matcher: FLANN (Muja & Lowe, VISAPP 2009; a KD-tree forest for SIFT's float descriptors, LSH
   for ORB's binary ones) or brute force (L2 / Hamming), k = 2 nearest neighbours;
3. salient: the thesis' strength threshold -- descriptor distance d1 <= ``max_distance`` -- and
   Lowe's ratio test d1 < ``ratio`` d2 (2004, sec. 7.1), which removes the ambiguous matches a
   fixed threshold keeps on repeated textures;
4. each salient match is back-projected with its depth, P = Z (x, y, 1) with (x, y) the
   normalised image point (keypoints at a depth discontinuity, a 3x3 spread above
   ``max_depth_spread``, are dropped), and the matches consistent with one rigid motion
   P* = R P + t are kept (RANSAC over 3-point Kabsch fits, :func:`ransac_rigid`). The thesis has
   no such check; with the depth at hand it rejects the wrong matches that pass the threshold.

:class:`FeatureMatcher` is pure apart from a cache of the target view's features (one extraction
per reference frame); :meth:`FeatureMatcher.match` returns a :class:`MatchSet` that the phase-one
laws (:class:`MatchLaw`: :mod:`~depthservo.controllers.feature_ibvs`,
:mod:`~depthservo.controllers.feature_pbvs`) and the phase switch use.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from depthservo.controllers.base import LawOutput, StepStatus
from depthservo.hal.kinematics import so3_log
from depthservo.hal.types import DepthFrame, FloatArray, Frame, Twist

__all__ = [
    "DEFAULT_MAX_DISTANCE",
    "FeatureMatcher",
    "FeatureParams",
    "MatchLaw",
    "MatchSet",
    "ViewFeatures",
    "extract_features",
    "ransac_rigid",
    "rigid_fit",
]


#: Default strength thresholds (largest descriptor distance of a salient match), chosen on the
#: grasp scenes as the thesis did (sec. 5.1): OpenCV's SIFT descriptors have norm 512, so L2 320
#: is 0.63 of the norm (correct matches across a 30-60 cm, 20-45 deg change of view reach 300);
#: ORB's are 256 bits, Hamming 64 is a quarter of them.
DEFAULT_MAX_DISTANCE: dict[str, float] = {"sift": 320.0, "orb": 64.0}


class FeatureParams(BaseModel):
    """Detector, matcher, salience and geometric check of phase one (see the module doc)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    detector: Literal["sift", "orb"] = Field("sift", description="keypoint detector and descriptor")
    matcher: Literal["flann", "brute"] = Field("flann", description="FLANN (the thesis') or brute force")
    n_features: int = Field(500, ge=10, description="keypoints kept per image (strongest first)")
    detect_width: int | None = Field(
        320, ge=32, description="detect on the image downscaled to at most this width (px); None: full size"
    )
    ratio: float = Field(0.8, gt=0.0, le=1.0, description="Lowe ratio test: best / second-best distance")
    max_distance: float | None = Field(
        None, gt=0.0,
        description="strength threshold: largest descriptor distance of a salient match "
        "(None: the detector's default, SIFT L2 320, ORB Hamming 64)",
    )
    orb_fast_threshold: int = Field(10, ge=1, description="ORB FAST threshold (low: more corners)")
    sift_contrast_threshold: float = Field(0.03, gt=0.0, description="SIFT contrast threshold")
    min_depth: float = Field(0.05, gt=0.0, description="nearest usable depth (m)")
    max_depth: float = Field(10.0, gt=0.0, description="farthest usable depth (m)")
    max_depth_spread: float = Field(
        0.04, gt=0.0, description="drop a keypoint whose 3x3 valid depths spread more than this (m)"
    )
    inlier_threshold_m: float = Field(0.015, gt=0.0, description="RANSAC inlier distance |R P + t - P*| (m)")
    ransac_iterations: int = Field(200, ge=1, description="RANSAC 3-point samples")
    seed: int = Field(
        0, ge=0, description="seed of the RANSAC sampler and of FLANN's randomised trees (reproducible steps)"
    )

    @property
    def strength_threshold(self) -> float:
        return self.max_distance if self.max_distance is not None else DEFAULT_MAX_DISTANCE[self.detector]


@dataclass(frozen=True)
class ViewFeatures:
    """Keypoints of one view that have a usable depth: pixels, 3D points, descriptors."""

    pixels: FloatArray  # (n, 2) u, v
    points: FloatArray  # (n, 3) camera frame (m)
    descriptors: NDArray[Any]  # (n, 128) float32 (SIFT) or (n, 32) uint8 (ORB)
    detected: int = 0  # keypoints found before the depth test

    def __len__(self) -> int:
        return int(self.points.shape[0])


@dataclass(frozen=True)
class MatchSet:
    """The salient matches of one step and the subset consistent with one rigid motion.

    ``current_px`` / ``target_px`` (m, 2) and ``current_points`` / ``target_points`` (m, 3) are the
    RANSAC inliers; ``pose`` is their rigid fit c*_T_c (P* = R P + t), None with too little support.
    """

    detected: int
    salient: int
    current_px: FloatArray
    target_px: FloatArray
    current_points: FloatArray
    target_points: FloatArray
    pose: FloatArray | None
    fx: float
    fy: float

    @property
    def inliers(self) -> int:
        return int(self.current_px.shape[0])

    @property
    def displacement(self) -> float:
        """Median image distance |s - s*| of the inliers, in normalised units (px / f); inf if none.

        The thesis' switch criterion (sec. 3.1.5, "Stopping criterion"): the relative locations of
        the matched features within a threshold.
        """
        if self.inliers == 0:
            return math.inf
        d = (self.current_px - self.target_px) / np.array([self.fx, self.fy])
        return float(np.median(np.hypot(d[:, 0], d[:, 1])))

    @property
    def translation_error_m(self) -> float:
        return float(np.linalg.norm(self.pose[:3, 3])) if self.pose is not None else math.inf

    @property
    def rotation_error_deg(self) -> float:
        if self.pose is None:
            return math.inf
        return math.degrees(float(np.linalg.norm(so3_log(self.pose[:3, :3]))))

    def info(self) -> dict[str, float]:
        """Scalars for records: keypoints, salient matches, inliers, displacement (px / f)."""
        out = {
            "keypoints": float(self.detected),
            "salient_matches": float(self.salient),
            "inliers": float(self.inliers),
        }
        if self.inliers:
            out["displacement"] = self.displacement
        if self.pose is not None:
            out["feature_t_m"] = self.translation_error_m
            out["feature_r_deg"] = self.rotation_error_deg
        return out


def _gray(color: NDArray[np.uint8]) -> NDArray[np.uint8]:
    img = np.ascontiguousarray(color)
    return img if img.ndim == 2 else np.asarray(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), dtype=np.uint8)


def _detector(params: FeatureParams, size: tuple[int, int]) -> Any:
    if params.detector == "sift":
        return cv2.SIFT.create(nfeatures=params.n_features, contrastThreshold=params.sift_contrast_threshold)
    edge = max(4, min(31, min(size) // 8))
    return cv2.ORB.create(
        nfeatures=params.n_features, fastThreshold=params.orb_fast_threshold, edgeThreshold=edge,
        patchSize=edge,
    )


def extract_features(frame: DepthFrame, params: FeatureParams) -> ViewFeatures:
    """Keypoints of the colour image with their back-projected 3D points (steps 1 and 4).

    Raises ``ValueError`` if the frame has no colour image or its shape differs from the depth's.
    """
    if frame.color is None:
        raise ValueError("the feature law needs a colour image (DepthFrame.color)")
    depth = np.asarray(frame.depth, dtype=np.float64)
    h, w = depth.shape
    if frame.color.shape[:2] != (h, w):
        raise ValueError(f"colour image {frame.color.shape[:2]} and depth map {(h, w)} differ in shape")
    width = 128 if params.detector == "sift" else 32
    dtype = np.float32 if params.detector == "sift" else np.uint8
    empty = ViewFeatures(np.zeros((0, 2)), np.zeros((0, 3)), np.zeros((0, width), dtype))
    gray = _gray(frame.color)
    scale = 1.0
    if params.detect_width is not None and w > params.detect_width:
        scale = w / params.detect_width
        size = (params.detect_width, round(h / scale))
        gray = np.asarray(cv2.resize(gray, size, interpolation=cv2.INTER_AREA), dtype=np.uint8)
    kps, desc = _detector(params, gray.shape).detectAndCompute(gray, None)
    if desc is None or not kps:
        return empty
    # keypoint centres in full-resolution pixels (pixel centres at integers in both images)
    uv = (np.array([k.pt for k in kps], dtype=np.float64) + 0.5) * scale - 0.5
    ui = np.clip(np.rint(uv[:, 0]).astype(int), 1, w - 2)
    vi = np.clip(np.rint(uv[:, 1]).astype(int), 1, h - 2)
    with np.errstate(invalid="ignore"):
        ok_map = np.isfinite(depth) & (depth >= params.min_depth) & (depth <= params.max_depth)
    offsets = [(dv, du) for dv in (-1, 0, 1) for du in (-1, 0, 1)]
    patch = np.stack([depth[vi + dv, ui + du] for dv, du in offsets], axis=1)
    valid = np.stack([ok_map[vi + dv, ui + du] for dv, du in offsets], axis=1)
    masked = np.where(valid, patch, np.nan)
    keep = valid.sum(axis=1) >= 3
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        z = np.nanmedian(masked, axis=1)
        spread = np.nanmax(masked, axis=1) - np.nanmin(masked, axis=1)
    keep &= ok_map[vi, ui] & (spread <= params.max_depth_spread)
    if not np.any(keep):
        return ViewFeatures(empty.pixels, empty.points, empty.descriptors, len(kps))
    k = frame.intrinsics
    uv, z = uv[keep], z[keep]
    pts = np.column_stack([(uv[:, 0] - k.cx) / k.fx * z, (uv[:, 1] - k.cy) / k.fy * z, z])
    return ViewFeatures(uv, pts, np.ascontiguousarray(desc[keep]), len(kps))


def _matcher(params: FeatureParams) -> Any:
    if params.matcher == "brute":
        return cv2.BFMatcher(cv2.NORM_L2 if params.detector == "sift" else cv2.NORM_HAMMING)
    if params.detector == "sift":  # FLANN_INDEX_KDTREE
        return cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 32})
    # FLANN_INDEX_LSH for binary descriptors
    return cv2.FlannBasedMatcher(
        {"algorithm": 6, "table_number": 6, "key_size": 12, "multi_probe_level": 1}, {"checks": 32}
    )


def rigid_fit(src: FloatArray, dst: FloatArray) -> FloatArray:
    """Least-squares rigid transform T with dst ~ R src + t (Umeyama 1991 without scale / Kabsch):
    SVD of the cross-covariance, R = U diag(1, 1, det(U V^T)) V^T, t = mu_dst - R mu_src."""
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    cov = (dst - mu_d).T @ (src - mu_s)
    u, _, vt = np.linalg.svd(cov)
    d = np.ones(3)
    d[2] = 1.0 if np.linalg.det(u @ vt) >= 0 else -1.0
    r = (u * d) @ vt
    out = np.eye(4)
    out[:3, :3] = r
    out[:3, 3] = mu_d - r @ mu_s
    return out


def ransac_rigid(
    src: FloatArray, dst: FloatArray, threshold: float, iterations: int, rng: np.random.Generator
) -> tuple[FloatArray | None, NDArray[np.bool_]]:
    """Robust rigid fit: the best 3-point hypothesis by inlier count, refitted on its inliers."""
    n = src.shape[0]
    best = np.zeros(n, dtype=bool)
    if n < 3:
        return None, best
    # all hypotheses at once: a batch of 3-point Kabsch fits and their inlier sets
    idx = rng.integers(0, n, size=(iterations, 3))  # repeated indices are degenerate: skipped
    s, d = src[idx], dst[idx]  # (k, 3, 3)
    mu_s, mu_d = s.mean(axis=1), d.mean(axis=1)
    u, _, vt = np.linalg.svd((d - mu_d[:, None]).transpose(0, 2, 1) @ (s - mu_s[:, None]))
    u[:, :, 2] *= np.where(np.linalg.det(u @ vt) >= 0, 1.0, -1.0)[:, None]
    r = u @ vt
    t = mu_d - (r @ mu_s[:, :, None])[:, :, 0]
    k = r.shape[0]
    resid = (r.reshape(3 * k, 3) @ src.T).reshape(k, 3, n) + (t[:, :, None] - dst.T[None])  # (k, 3, n)
    inside = np.einsum("kin,kin->kn", resid, resid) < threshold**2
    counts = inside.sum(axis=1)
    degenerate = np.linalg.norm(np.cross(s[:, 1] - s[:, 0], s[:, 2] - s[:, 0]), axis=1) < 1e-6
    counts[degenerate] = 0
    best = inside[int(np.argmax(counts))] if counts.max() > 0 else best
    if best.sum() < 3:
        return None, best
    for _ in range(2):  # refit on the inliers, then re-select them with the refined pose
        t = rigid_fit(src[best], dst[best])
        inl = np.linalg.norm(src @ t[:3, :3].T + t[:3, 3] - dst, axis=1) < threshold
        if inl.sum() < 3:
            break
        best = inl
    return rigid_fit(src[best], dst[best]), best


class FeatureMatcher:
    """Salient, rigidly consistent matches of a current view against the target view."""

    def __init__(self, params: FeatureParams | None = None) -> None:
        self.params = params or FeatureParams()
        self._ref_frame: DepthFrame | None = None
        self._ref: ViewFeatures | None = None
        self._index: Any = None

    def reference_features(self, reference: DepthFrame) -> ViewFeatures:
        """The target view's features (extracted once per reference frame object, with the
        matcher's index over their descriptors)."""
        if self._ref is None or reference is not self._ref_frame:
            self._ref = extract_features(reference, self.params)
            self._ref_frame = reference
            self._index = None
            if len(self._ref) >= 2:
                cv2.setRNGSeed(self.params.seed)  # FLANN's randomised k-d trees: the same every run
                self._index = _matcher(self.params)
                self._index.add([self._ref.descriptors])
                self._index.train()
        return self._ref

    def salient_pairs(self, current: ViewFeatures, reference: DepthFrame) -> NDArray[np.intp]:
        """(m, 2) index pairs (into current, into the target) of the salient matches (step 3).

        The ratio test compares the best neighbour with the best one at another place of the
        target image: SIFT gives a keypoint one descriptor per dominant orientation, and the
        twin at the same pixel would otherwise fail every match of that keypoint.
        """
        ref = self.reference_features(reference)
        if len(current) < 2 or self._index is None:
            return np.zeros((0, 2), dtype=np.intp)
        limit, ratio = self.params.strength_threshold, self.params.ratio
        px = ref.pixels
        pairs = []
        for kn in self._index.knnMatch(current.descriptors, k=3):
            if not kn:
                continue
            best = kn[0]
            if best.distance > limit or best.trainIdx >= len(ref):
                continue
            here = px[best.trainIdx]
            other = next(
                (m for m in kn[1:] if m.trainIdx < len(ref) and abs(px[m.trainIdx] - here).max() > 1.5), None
            )
            if other is None or best.distance < ratio * other.distance:
                pairs.append((best.queryIdx, best.trainIdx))
        return np.array(pairs, dtype=np.intp).reshape(-1, 2)

    def match(self, measurement: DepthFrame, reference: DepthFrame, min_inliers: int = 3) -> MatchSet:
        """The :class:`MatchSet` of ``measurement`` against ``reference`` (steps 1-4)."""
        p = self.params
        ref = self.reference_features(reference)
        cur = extract_features(measurement, p)
        pairs = self.salient_pairs(cur, reference)
        k = measurement.intrinsics
        empty2, empty3 = np.zeros((0, 2)), np.zeros((0, 3))
        if len(pairs) < max(3, min_inliers):
            return MatchSet(cur.detected, len(pairs), empty2, empty2, empty3, empty3, None, k.fx, k.fy)
        src, dst = cur.points[pairs[:, 0]], ref.points[pairs[:, 1]]
        pose, inl = ransac_rigid(src, dst, p.inlier_threshold_m, p.ransac_iterations,
                                 np.random.default_rng(p.seed))
        if pose is None or int(inl.sum()) < min_inliers:
            return MatchSet(cur.detected, len(pairs), empty2, empty2, empty3, empty3, None, k.fx, k.fy)
        sel = pairs[inl]
        return MatchSet(
            cur.detected, len(pairs), cur.pixels[sel[:, 0]], ref.pixels[sel[:, 1]], src[inl], dst[inl],
            pose, k.fx, k.fy,
        )


class MatchLaw:
    """A phase-one law: the salient matches of the current view against the target give a twist.

    Subclasses set ``Params`` (a model with ``features`` and ``min_inliers``) and write
    :meth:`command`. Views the law cannot use hold still with a status: no reference, no colour
    image (``no_features``), different sizes (``mismatched_input``).
    """

    Params: ClassVar[type[BaseModel]]
    params: Any

    def __init__(self, params: BaseModel | None = None, matcher: FeatureMatcher | None = None) -> None:
        self.params = params if params is not None else self.Params()
        self.matcher = matcher or FeatureMatcher(self.params.features)

    def reset(self) -> None:
        """Nothing is kept between steps but the target's features."""

    def command(self, matches: MatchSet) -> LawOutput:
        raise NotImplementedError

    def no_features(self, matches: MatchSet) -> LawOutput | None:
        """Zero twist with status ``no_features`` when fewer than ``min_inliers`` matches agree."""
        if matches.inliers < self.params.min_inliers:
            return LawOutput(StepStatus.NO_FEATURES, Twist.zero(Frame.CAMERA), info=dict(matches.info()))
        return None

    def step(self, measurement: DepthFrame, reference: DepthFrame | None) -> LawOutput:
        if reference is None:
            return LawOutput.hold(StepStatus.NO_REFERENCE)
        if measurement.color is None or reference.color is None:
            return LawOutput.hold(StepStatus.NO_FEATURES, reason="no colour image")
        if measurement.depth.shape != reference.depth.shape:
            return LawOutput.hold(StepStatus.MISMATCHED_INPUT)
        try:
            matches = self.matcher.match(measurement, reference, self.params.min_inliers)
        except ValueError as exc:
            return LawOutput.hold(StepStatus.MISMATCHED_INPUT, reason=str(exc))
        return self.no_features(matches) or self.command(matches)
