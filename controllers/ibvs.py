"""Image-based visual servoing on points with depth measured per feature (seed 003, D-IBVS).

The control law is equation (1) of the seed paper (003_0162cc40ab6a33d5.txt, Chaumette and
Hutchinson 2006)::

    v_c = -lambda L^+ (s - s*)                                                     (1)

with ``s`` the image points in normalised coordinates (x, y) = ((u - cx)/fx, (v - cy)/fy) and the
interaction matrix of one point (equation (2) of the paper, in normalised coordinates and with the
standard sign: see "Sign of the printed equation (2)" below)::

    L(x, y, Z) = [[-1/Z,    0, x/Z,     x y, -(1 + x^2),  y],
                  [   0, -1/Z, y/Z, 1 + y^2,       -x y, -x]]

Sign of the printed equation (2). The paper prints the matrix in pixel form,
L_s1 = [[f_u/Z, 0, -(u - u0)/Z], [0, f_v/Z, -(v - v0)/Z]] and L_s2 likewise, which is the
NEGATIVE of the standard pixel-form interaction matrix (Chaumette & Hutchinson, "Visual servo
control, Part I", IEEE RAM 2006, eq. 11, times diag(f_u, f_v)): a camera moving along +x makes the
image points move towards -u, so du/dv_x = -f_u/Z. With the printed sign, law (1) would push the
camera away from the goal; the paper computed the law with ViSP (section 3), whose point
feature has the standard sign, so the printed sign is a slip of the text, not of the experiment.
The matrix here is the standard one
(d(x, y)/dt = L v_c): tests/unit/test_ibvs_law.py checks it against finite differences of the
projection, and checks that the printed equation (2) is -diag(f_u, f_v) L.

The paper's three ways of choosing the depth ``Z`` of each feature (section 4) are the
:class:`~depthservo.controllers.task.InteractionMode` values:

* ``desired`` (4.1): the depths Z*_i at the desired pose, fixed for the whole task; the matrix
  is the constant L_s* = L(s*, Z*) ("a fixed interaction matrix", as ViSP's DESIRED mode). By
  default Z*_i is each mark's depth measured by the Kinect at the goal; the paper's own variant
  uses ONE depth for all four marks from an off-line calibration ("the same depth value is used
  for the four features"): ``desired_depth_m`` (then Z*_i = desired_depth_m for every i, in
  ``desired`` and ``mean``);
* ``current`` (4.2): the depth of each feature measured at every iteration, L_s = L(s, Z);
* ``mean`` (4.3, equation 5): L_m = 0.5 (L_s + L_s*).

The law is pure: it takes a :class:`PointFeatures` measurement and an :class:`IbvsReference` and
returns a camera-frame twist (``LawOutput.twist``, frame ``camera``). Bad input becomes a status
with zero velocity: missing features (FEATURE_LOST / NO_FEATURES), a missing or non-positive depth
when the choice needs one (TOO_FEW_VALID_PIXELS), non-finite values (NON_FINITE_INPUT),
mismatched sizes (MISMATCHED_INPUT), a degenerate interaction matrix (RANK_DEFICIENT).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.linalg.lapack import dposv as _dposv

from depthservo.controllers.base import LawOutput, StepStatus
from depthservo.controllers.task import Gain, InteractionMode
from depthservo.hal.types import CameraIntrinsics, FloatArray, Frame, Twist

#: Gain of the paper's experiments (section 5: "lambda = 0.5").
PAPER_GAIN = 0.5


def pixels_to_normalised(pixels: FloatArray, intrinsics: CameraIntrinsics) -> FloatArray:
    """(u, v) pixels -> (x, y) = ((u - cx)/fx, (v - cy)/fy), shape (N, 2)."""
    p = np.asarray(pixels, dtype=np.float64)
    return np.column_stack(
        ((p[:, 0] - intrinsics.cx) / intrinsics.fx, (p[:, 1] - intrinsics.cy) / intrinsics.fy)
    )


def normalised_to_pixels(xy: FloatArray, intrinsics: CameraIntrinsics) -> FloatArray:
    """(x, y) normalised -> (u, v) = (fx x + cx, fy y + cy), shape (N, 2)."""
    q = np.asarray(xy, dtype=np.float64)
    return np.column_stack((q[:, 0] * intrinsics.fx + intrinsics.cx, q[:, 1] * intrinsics.fy + intrinsics.cy))


def _interaction_rows(xy: list[list[float]], depth: list[float]) -> list[tuple[float, ...]]:
    rows: list[tuple[float, ...]] = []
    for (x, y), z in zip(xy, depth, strict=True):
        iz = 1.0 / z
        rows.append((-iz, 0.0, x * iz, x * y, -(1.0 + x * x), y))
        rows.append((0.0, -iz, y * iz, 1.0 + y * y, -x * y, -x))
    return rows


def point_interaction_matrix(xy: FloatArray, depth: FloatArray) -> FloatArray:
    """Stacked interaction matrix (2N x 6) of N image points (equation 2, normalised coordinates).

    Row pair i is [[-1/Z, 0, x/Z, xy, -(1+x^2), y], [0, -1/Z, y/Z, 1+y^2, -xy, -x]] for the point
    (x_i, y_i) at depth Z_i, so that d(x, y)/dt = L v_c for a camera twist v_c = (v, w).
    (Built from Python floats: for the handful of points of IBVS that is faster than numpy.)
    """
    q = np.asarray(xy, dtype=np.float64).reshape(-1, 2).tolist()
    z = np.asarray(depth, dtype=np.float64).reshape(-1).tolist()
    return np.array(_interaction_rows(q, z), dtype=np.float64).reshape(-1, 6)


@dataclass(frozen=True)
class PointFeatures:
    """Image points measured in one frame (the measurement of the law).

    ``pixels`` (N, 2) in the order of the reference; ``depths`` (N,) in metres, NaN or 0 where the
    depth map gave no value. ``status`` is what the detector found (OK, FEATURE_LOST when a mark is
    missing or jumped, NO_FEATURES when none was found); ``info`` carries detector figures.
    """

    pixels: FloatArray
    depths: FloatArray
    intrinsics: CameraIntrinsics
    status: StepStatus = StepStatus.OK
    timestamp: float = 0.0
    info: dict[str, float] = field(default_factory=dict)

    @property
    def normalised(self) -> FloatArray:
        return pixels_to_normalised(self.pixels, self.intrinsics)


@dataclass(frozen=True)
class IbvsReference:
    """Desired features s* (pixels, (N, 2)) and their depths Z* (m, (N,)) at the desired pose."""

    pixels: FloatArray
    depths: FloatArray
    intrinsics: CameraIntrinsics

    @property
    def normalised(self) -> FloatArray:
        return pixels_to_normalised(self.pixels, self.intrinsics)


class IbvsLaw:
    """v_c = -lambda L^+ (s - s*) on image points, depth chosen by :class:`InteractionMode`."""

    class Params(BaseModel):
        model_config = ConfigDict(extra="forbid")
        gain: Gain = Field(
            default_factory=lambda: Gain.constant(PAPER_GAIN),
            description="lambda of equation (1), 1/s (the paper's 0.5); adaptive in the largest "
            "feature error x (px) if wanted (controllers.task.Gain)",
        )
        depth: InteractionMode = Field(
            InteractionMode.CURRENT,
            description="depth in L: desired (4.1), current (4.2) or mean (4.3, eq. 5)",
        )
        desired_depth_m: float | None = Field(
            None, gt=0.0,
            description="the paper's 4.1 variant: one calibrated depth Z* (m) for all marks in L_s* "
            "(desired, mean); None: each mark's depth measured at the goal",
        )
        min_depth_m: float = Field(0.05, gt=0.0, description="measured depths below this are refused")
        max_condition: float = Field(
            1e4, gt=1.0, description="refuse L whose condition number (estimated) is larger"
        )

    def __init__(self, params: Params | None = None) -> None:
        self.params = params if params is not None else self.Params()
        self._desired_key: tuple[tuple[float, ...], tuple[float, ...]] | None = None
        self._desired_L: FloatArray = np.zeros((0, 6))

    def interaction_matrix(self, xy: FloatArray, depths: FloatArray, reference: IbvsReference) -> FloatArray:
        """The matrix L-hat used by the law for this depth choice."""
        z_star = np.asarray(reference.depths, dtype=np.float64)
        if self.params.desired_depth_m is not None:
            z_star = np.full(z_star.shape, self.params.desired_depth_m)
        return self._matrix(
            np.asarray(xy, dtype=np.float64).tolist(),
            np.asarray(depths, dtype=np.float64).tolist(),
            reference.normalised.tolist(),
            z_star.tolist(),
        )

    def _matrix(
        self, xy: list[list[float]], z: list[float], xy_star: list[list[float]], z_star: list[float]
    ) -> FloatArray:
        choice = self.params.depth
        if choice == InteractionMode.CURRENT:
            return np.array(_interaction_rows(xy, z))
        # L_s* depends on the reference only: memoised on its values (the law stays a function of
        # its inputs)
        key = (tuple(c for pt in xy_star for c in pt), tuple(z_star))
        if self._desired_key != key:
            self._desired_L = np.array(_interaction_rows(xy_star, z_star))
            self._desired_key = key
        desired = self._desired_L
        if choice == InteractionMode.DESIRED:
            return desired
        return 0.5 * (np.array(_interaction_rows(xy, z)) + desired)

    def step(self, measurement: PointFeatures, reference: IbvsReference | None) -> LawOutput:
        """One iteration of equation (1): the camera twist and the feature error in pixels."""
        if reference is None:
            return LawOutput.hold(StepStatus.NO_REFERENCE)
        if measurement.status != StepStatus.OK:
            return LawOutput.hold(measurement.status, **measurement.info)
        p = self.params
        s_px, ref_px = np.asarray(measurement.pixels), np.asarray(reference.pixels)
        n = ref_px.shape[0] if ref_px.ndim == 2 else 0
        if s_px.shape != ref_px.shape or n < 3 or ref_px.shape[1] != 2:
            return LawOutput.hold(StepStatus.MISMATCHED_INPUT, features=float(s_px.shape[0]))
        z_arr, zs_arr = np.asarray(measurement.depths), np.asarray(reference.depths)
        if z_arr.shape != (n,) or zs_arr.shape != (n,):
            return LawOutput.hold(StepStatus.MISMATCHED_INPUT, features=float(n))
        s_l, r_l = s_px.tolist(), ref_px.tolist()
        z = z_arr.tolist()
        z_star = zs_arr.tolist() if p.desired_depth_m is None else [p.desired_depth_m] * n
        isfinite = math.isfinite
        # a sum is finite only if every term is (NaN and infinities propagate): one test per array
        if not (isfinite(sum(map(sum, s_l))) and isfinite(sum(map(sum, r_l)))):
            return LawOutput.hold(StepStatus.NON_FINITE_INPUT)
        zmin = p.min_depth_m
        if not all(isfinite(d) and d > zmin for d in z_star):
            return LawOutput.hold(StepStatus.NO_REFERENCE, reason_bad_desired_depth=1.0)
        if p.depth != InteractionMode.DESIRED:
            missing = sum(1 for d in z if not (isfinite(d) and d > zmin))
            if missing:
                return LawOutput.hold(StepStatus.TOO_FEW_VALID_PIXELS, features_without_depth=float(missing))

        dist2 = [(a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 for a, b in zip(s_l, r_l, strict=True)]
        max_px = math.sqrt(max(dist2))
        info: dict[str, object] = {"max_error_px": max_px, "rms_error_px": math.sqrt(sum(dist2) / n)}

        k, ks = measurement.intrinsics, reference.intrinsics
        xy = [[(u - k.cx) / k.fx, (v - k.cy) / k.fy] for u, v in s_l]
        xy_star = [[(u - ks.cx) / ks.fx, (v - ks.cy) / ks.fy] for u, v in r_l]
        e = np.array(
            [c - cs for pt, pts in zip(xy, xy_star, strict=True) for c, cs in zip(pt, pts, strict=True)]
        )
        L = self._matrix(xy, z, xy_star, z_star)
        # v = -lambda L^+ e with L^+ = (L^T L)^-1 L^T (L has full column rank for >= 3 points in
        # general position): one Cholesky solve, far cheaper than an SVD for a 2N x 6 matrix.
        # cond(L) is estimated from the Cholesky pivots (a lower bound, equal for diagonal L^T L).
        chol, sol, fail = _dposv(L.T @ L, L.T @ e)
        diag = [abs(d) for d in np.diagonal(chol).tolist()]
        cond = max(diag) / min(diag) if fail == 0 and min(diag) > 0.0 else math.inf
        if cond > p.max_condition:
            return LawOutput.hold(StepStatus.RANK_DEFICIENT, condition=cond)
        v = (-p.gain(max_px)) * sol
        info["condition"] = cond
        return LawOutput(
            StepStatus.OK, twist=Twist(v, Frame.CAMERA), error_norm=max_px, info=info, residual=max_px,
            inlier_fraction=1.0, valid_fraction=1.0,
        )
