"""Direct dense depth-map servoing (Teulière & Marchand, IROS 2012), the pure control law.

The visual feature is the depth map itself, s = Z = (Z_1 ... Z_N), and the task error is
e = Z - Z* (eq. 1, Fig. 4) over the N pixels valid in both maps (finite, inside the depth range).

Depth change at a fixed pixel (range-flow constraint, eq. 5-6): a point of depth Z seen at the
normalised image point (x, y) moves with (x_dot, y_dot) while its depth changes by Z_dot, so the
depth map at a *fixed* pixel varies as

    dZ/dt = Z_dot - Z_x x_dot - Z_y y_dot                                       (6)

with Z_x = dZ/dx, Z_y = dZ/dy the spatial gradient in normalised units (Z_x = fx dZ/du). Hence the
interaction matrix of one depth value (eq. 7-10), for the camera twist v = (v, w) in the camera
frame (z forward, x right, y down):

    L_Z  = L_PZ - Z_x L_x - Z_y L_y                                             (7)
    L_x  = [-1/Z, 0, x/Z, xy, -(1 + x^2), y]                                    (8)
    L_y  = [0, -1/Z, y/Z, 1 + y^2, -xy, -x]                                     (9)
    L_PZ = [0, 0, -1, -yZ, xZ, 0]                                               (10)

i.e. L_Z = [Z_x/Z, Z_y/Z, -1 - (x Z_x + y Z_y)/Z, -yZ - xy Z_x - (1 + y^2) Z_y,
xZ + (1 + x^2) Z_x + xy Z_y, x Z_y - y Z_x]; the N rows are stacked into an N x 6 matrix (11).

Robust control law (eq. 13-14): v = -lambda (D L_Z)^+ D (Z - Z*) with D = diag(w_1 ... w_N) the
Tukey weights of the error around its median (:mod:`depthservo.controllers.robust`).

Preprocessing (section III-A): both maps are smoothed by a 3 x 3 Gaussian (binomial 1-2-1) filter
computed over valid neighbours only (normalised convolution filter(Z M) / filter(M)), and the
gradient is a 3 x 3 Sobel-type derivative over valid neighbours only: each of the three rows
(columns for Z_y) of the stencil contributes its central difference (Z(u+1) - Z(u-1)) / 2 only if
both ends are valid, the contributions are averaged with weights 1-2-1 over those present.
Pixels with no valid pair in a direction have no gradient and are dropped, never invented.
The error uses the smoothed maps too (the feature is the smoothed depth map).

Computation (same least-squares solution as the pseudo-inverse, faster): when D L_Z has full
column rank, (D L_Z)^+ D e = (L_Z^T D^2 L_Z)^-1 L_Z^T D^2 e, so the 6 x 6 normal equations
H = L_Z^T D^2 L_Z and g = L_Z^T D^2 e are accumulated directly (21 + 6 dot products over the
image) instead of a pseudo-inverse of the N x 6 matrix; rank deficiency is detected on H.
Levenberg-Marquardt damping (as in photometric visual servoing) replaces H by H + mu diag(H).
The passes over the images are compiled (:mod:`depthservo.controllers.dense_kernels`: validity
and smoothing, gradient fused with the error, exact median and MAD by radix selection, weights
fused with the normal equations); images are float32, the 6 x 6 system is accumulated and solved
in float64. :mod:`depthservo.controllers.dense_depth_reference` is the straightforward pinv
version of the same law.

Beyond the paper (all optional, see :class:`DenseDepthParams`): the interaction matrix may be
taken at the desired map (computed once per reference) or at the mean of both maps; an adaptive
gain lambda(x) = a exp(-b x) + c; Levenberg-Marquardt damping; pixels whose relative gradient
|grad Z| / Z exceeds ``max_depth_slope`` are dropped (on by default: a central difference across a
depth discontinuity is no derivative, and eq. 6 assumes a smooth surface); a floor on the MAD
scale (about the sensor noise) so that a nearly converged, noise-free map keeps its pixels; and
a rank test on the normal equations; and coarse-to-fine servoing over an image pyramid
(``coarse_to_fine``, :mod:`depthservo.controllers.dense_depth_pyramid`: the paper's start range
needs it). The pixels of the outer image ring have no central pair across the border and are
not used.

Intrinsics are used as a pinhole model (depth maps registered/rectified): distortion is ignored.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator
from scipy.linalg import lapack

from depthservo.controllers import dense_kernels as kernels
from depthservo.controllers.base import LawOutput, StepStatus
from depthservo.controllers.dense_depth_pyramid import CoarseToFine, CoarseToFineLaw
from depthservo.controllers.dense_kernels import DOWNWEIGHT_LEVEL  # noqa: F401 (re-exported)
from depthservo.controllers.robust import MAD_TO_SIGMA, TUKEY_C, tukey_weights
from depthservo.controllers.task import Gain, InteractionMode
from depthservo.hal.types import CameraIntrinsics, DepthFrame, Frame, Twist

__all__ = [
    "DenseDepthLaw",
    "DenseDepthParams",
    "interaction_matrix",
    "masked_gradient",
    "masked_smooth",
    "tukey_weights",
    "valid_mask",
]

log = logging.getLogger(__name__)

F32 = np.float32
F32Array = NDArray[np.float32]



class DenseDepthParams(BaseModel):
    """Settings of :class:`DenseDepthLaw` (defaults: the paper's experiments)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    gain: Gain = Field(
        default_factory=lambda: Gain.constant(2.5),
        description="lambda of eq. 14 (1/s), the paper's 2.5; or adaptive, lambda(x) with x the RMS "
        "of the weighted error D e in metres (controllers.task.Gain)",
    )
    interaction: InteractionMode = Field(
        InteractionMode.CURRENT,
        description="depth map the interaction matrix is computed at: current Z, desired Z* "
        "(computed once per reference) or their mean (Z + Z*)/2",
    )
    lm_damping: float = Field(
        0.0, ge=0.0, description="Levenberg-Marquardt mu: solve (H + mu diag H) v = -lambda g; 0 = off"
    )
    min_valid_fraction: float = Field(
        0.05, gt=0.0, le=1.0, description="below this fraction of usable pixels the law holds still"
    )
    min_depth: float = Field(0.05, gt=0.0, description="nearest valid depth (m)")
    max_depth: float = Field(10.0, gt=0.0, description="farthest valid depth (m)")
    smoothing: bool = Field(True, description="3x3 Gaussian over valid neighbours before the gradient")
    max_depth_slope: float | None = Field(
        2.0,
        gt=0.0,
        description="drop pixels whose relative gradient |grad Z| / Z (normalised units) exceeds this: "
        "depth discontinuities and surfaces seen beyond ~63 deg incidence (tan = 2), where eq. 6 "
        "does not hold; None keeps them (the paper's plain scheme)",
    )
    tukey_c: float = Field(TUKEY_C, gt=0.0, description="Tukey constant c (95 % efficiency: 4.6851)")
    tukey_min_scale: float = Field(
        1e-3,
        ge=0.0,
        description="floor on the MAD scale sigma (m), about the sensor noise: residuals within "
        "4.7 x this are never rejected, so a (nearly) converged map keeps all its pixels",
    )
    rank_tolerance: float = Field(
        1e-4,
        gt=0.0,
        lt=1.0,
        description="smallest eigenvalue of the column-normalised 6x6 system (the squared smallest "
        "singular value of D L_Z with unit columns) below which it counts as rank-deficient; a "
        "lone plane scores 2e-5..2e-4 (discretisation noise), scenes with a few objects 4e-4..0.1",
    )
    coarse_to_fine: CoarseToFine = Field(
        default_factory=lambda: CoarseToFine.model_validate({}),
        description="image pyramid: coarse levels command while they see a large motion "
        "(controllers.dense_depth_pyramid); 1 level = the full resolution only",
    )
    threads: int = Field(
        1, ge=1, le=256,
        description="CPU threads of the compiled passes over the image (clamped to numba's pool); "
        "1 on a machine shared with other work: a parallel pass waits for its slowest thread",
    )
    reject_non_finite: bool = Field(
        True,
        description="NaN/inf anywhere in a depth map gives status non_finite_input (the DepthFrame "
        "contract is 0 = no measurement); False treats such pixels as missing",
    )

    @model_validator(mode="after")
    def _check_range(self) -> DenseDepthParams:
        if self.max_depth <= self.min_depth:
            raise ValueError(f"max_depth ({self.max_depth}) must exceed min_depth ({self.min_depth})")
        return self


# --------------------------------------------------------------------------------------------
# Reusable buffers
# --------------------------------------------------------------------------------------------


class _Workspace:
    """Named float32 images (and flat uint32 buffers) of one shape, allocated once and reused
    every step: reused buffers stay in the cache and avoid the page faults of fresh large
    allocations, which cost as much as a pass at these image sizes."""

    def __init__(self, shape: tuple[int, int]) -> None:
        self.shape = shape
        self._f: dict[str, F32Array] = {}
        self._u: dict[str, NDArray[np.uint32]] = {}
        self._lanes: NDArray[np.int32] | None = None

    def f(self, name: str) -> F32Array:
        a = self._f.get(name)
        if a is None:
            a = self._f[name] = np.empty(self.shape, dtype=F32)
        return a

    def lanes(self, blocks: int) -> NDArray[np.int32]:
        """Counts of the first radix level of the median: (blocks, 4, 4096) int32."""
        a = self._lanes
        if a is None or a.shape[0] != blocks:
            a = self._lanes = np.zeros((blocks, 4, 4096), dtype=np.int32)
        return a

    def u(self, name: str) -> NDArray[np.uint32]:
        a = self._u.get(name)
        if a is None:
            a = self._u[name] = np.empty(self.shape[0] * self.shape[1], dtype=np.uint32)
        return a


# --------------------------------------------------------------------------------------------
# Preprocessing (section III-A)
# --------------------------------------------------------------------------------------------


def valid_mask(
    depth: NDArray[np.floating], min_depth: float = 0.0, max_depth: float = math.inf
) -> NDArray[np.bool_]:
    """Pixels holding a usable depth: finite, > 0 and within [min_depth, max_depth]."""
    d = np.asarray(depth)
    with np.errstate(invalid="ignore"):
        return np.isfinite(d) & (d > 0) & (d >= min_depth) & (d <= max_depth)


def _masked_depth(depth: NDArray[np.floating], mask: NDArray[np.bool_]) -> F32Array:
    """The depth zeroed outside ``mask`` (whose pixels hold depths > 0), C-contiguous float32."""
    return np.ascontiguousarray(np.where(np.asarray(mask, dtype=bool), depth, 0.0), dtype=F32)


def masked_smooth(depth: NDArray[np.floating], mask: NDArray[np.bool_]) -> F32Array:
    """3x3 Gaussian smoothing over valid neighbours only (normalised convolution, section III-A).

    Returns float32: the smoothed value at pixels of ``mask`` (each has at least itself as
    support), 0 elsewhere. Pixels outside the image count as invalid; pixels of ``mask`` must
    hold depths > 0 (as :func:`valid_mask` gives).
    """
    d = _masked_depth(depth, mask)
    out = np.empty_like(d)
    kernels.smooth(d, 1, out)
    out[d <= 0.0] = 0.0
    return out


def masked_gradient(
    depth: NDArray[np.floating], mask: NDArray[np.bool_], fx: float = 1.0, fy: float = 1.0
) -> tuple[F32Array, F32Array, NDArray[np.bool_]]:
    """Spatial gradient of a depth map over valid neighbours only (section III-A).

    Returns (Z_x, Z_y, support): Z_x = fx dZ/du and Z_y = fy dZ/dv (normalised units when fx, fy
    are the focal lengths in pixels; pixel units for fx = fy = 1), float32, 0 where ``support``
    is False. ``support`` = pixel in ``mask`` with at least one valid central-difference pair in
    each direction. Pixels of ``mask`` must hold depths > 0 (as :func:`valid_mask` gives).
    """
    d = _masked_depth(depth, mask)
    zx, zy, sup = np.empty_like(d), np.empty_like(d), np.empty_like(d)
    kernels.gradient(d, d, fx, fy, -1.0, 1, zx, zy, sup)
    support = sup > 0.5
    zx *= support
    zy *= support
    return zx, zy, support


# --------------------------------------------------------------------------------------------
# Interaction matrix (eq. 7-11)
# --------------------------------------------------------------------------------------------


def _rows_into(
    out: NDArray[np.floating],
    z: NDArray[np.floating],
    zx: NDArray[np.floating],
    zy: NDArray[np.floating],
    x: NDArray[np.floating],
    y: NDArray[np.floating],
    weight: NDArray[np.floating] | None,
    tmp: NDArray[np.floating],
) -> NDArray[np.floating]:
    """(D L_Z)^T into ``out`` (6, N) for flat inputs of length N; D = diag(weight) or I.

    Eq. 7-10 expand to L_Z = [n, P x n] with n = (Z_x/Z, Z_y/Z, -1 - x Z_x/Z - y Z_y/Z) and
    P = Z (x, y, 1) the 3D point (rows 4-6 of eq. 7 are exactly the cross product
    Z (x, y, 1) x n), which needs fewer passes over the image than the literal sum; with a
    weight, w L = [w n, P x (w n)].
    """
    r0, r1, r2, r3, r4, r5 = out
    if weight is None:
        np.divide(1.0, z, out=tmp)
    else:
        np.divide(weight, z, out=tmp)  # w / Z
    np.multiply(zx, tmp, out=r0)  # w Z_x / Z
    np.multiply(zy, tmp, out=r1)  # w Z_y / Z
    np.multiply(x, r0, out=r2)
    np.multiply(y, r1, out=tmp)
    r2 += tmp
    if weight is None:
        r2 += 1.0
    else:
        r2 += weight
    np.negative(r2, out=r2)  # w (-1 - x Z_x/Z - y Z_y/Z)
    np.multiply(y, r2, out=r3)
    r3 -= r1
    r3 *= z  # Z (y n_z - n_y)
    np.multiply(x, r2, out=r4)
    np.subtract(r0, r4, out=r4)
    r4 *= z  # Z (n_x - x n_z)
    np.multiply(x, r1, out=r5)
    np.multiply(y, r0, out=tmp)
    r5 -= tmp
    r5 *= z  # Z (x n_y - y n_x)
    return out


def interaction_matrix(
    Z: NDArray[np.floating],
    Zx: NDArray[np.floating],
    Zy: NDArray[np.floating],
    x: NDArray[np.floating],
    y: NDArray[np.floating],
) -> NDArray[np.float64]:
    """Interaction matrix L_Z (N x 6) of N depth values, eq. 7-11: L_Zi = L_PZ - Z_x L_x - Z_y L_y.

    Z (m), gradients Z_x = dZ/dx, Z_y = dZ/dy in normalised units, normalised coordinates x, y;
    any shapes with N elements (flattened in C order). dZ/dt at a fixed pixel = L_Z v for the
    camera twist v = (vx, vy, vz, wx, wy, wz) in the camera frame. Per pixel:
    L_Z = [Z_x/Z, Z_y/Z, -1 - (x Z_x + y Z_y)/Z, -yZ - xy Z_x - (1 + y^2) Z_y,
    xZ + (1 + x^2) Z_x + xy Z_y, x Z_y - y Z_x].
    """
    arrays = [np.asarray(a, dtype=np.float64).ravel() for a in (Z, Zx, Zy, x, y)]
    n = arrays[0].size
    if any(a.size != n for a in arrays):
        raise ValueError("interaction_matrix: Z, Zx, Zy, x, y must have the same number of elements")
    z, zx, zy, x, y = arrays
    rows = _rows_into(np.empty((6, n)), z, zx, zy, x, y, None, np.empty(n))
    return np.ascontiguousarray(rows.T)


# --------------------------------------------------------------------------------------------
# The law
# --------------------------------------------------------------------------------------------


@dataclass
class _Grid:
    """Normalised coordinates x = (u - cx) / fx of the columns and y = (v - cy) / fy of the
    rows of one set of intrinsics, float32."""

    xs: F32Array
    ys: F32Array


@dataclass
class _Prepared:
    """Per-map work: the depth where valid (0 elsewhere: validity is dm > 0), the map the law
    uses (finite and > 0 everywhere), and the gradient with its support (0/1: valid, a pair in
    each direction, slope ok); the reference's gradient and support are computed only when the
    interaction matrix uses them (``desired``, ``mean``)."""

    dm: F32Array
    z: F32Array
    zx: F32Array
    zy: F32Array
    support: F32Array


@dataclass
class _ReferenceCache:
    frame: DepthFrame
    prepared: _Prepared | None
    nonfinite: bool


_HOLD_INFO = {"valid_pixels": 0}


class DenseDepthLaw:
    """Dense depth-map servoing law: ``step(frame, reference) -> LawOutput`` (camera-frame twist).

    Pure apart from memoisation and scratch buffers: the reference map's preprocessing (and its
    gradient when the interaction matrix uses it) is computed once per reference frame object
    (frames are immutable: pass a new DepthFrame for a new reference), the normalised grids once
    per intrinsics. Not thread-safe (one instance per control loop). The passes over the image
    are compiled (:mod:`depthservo.controllers.dense_kernels`).

    Every step returns a :class:`LawOutput` whose ``info`` holds: ``valid_pixels`` (pixels used),
    ``valid_fraction``, ``downweighted_fraction`` (used pixels with Tukey weight < 0.5),
    ``rejected_fraction`` (weight 0), ``error_norm`` (|D e|, also ``LawOutput.error_norm``),
    ``error_rms`` (|D e| / sqrt(N), m), ``converged``, ``gain``, ``median``, ``scale`` (Tukey's
    sigma), ``conditioning`` (smallest eigenvalue of the column-normalised 6x6 system), and the
    display images (figure 8 of the paper) ``weights`` and ``error_image``: (h, w) float32, NaN at
    pixels not used (fresh arrays, safe to keep). Bad input (no/mismatched reference, NaN/inf,
    too few pixels, rank deficiency) gives zero velocity, its status and a ``reason``; a
    programming error (a bug, parameters of a wrong type) raises as it is.
    """

    def __init__(self, params: DenseDepthParams | None = None) -> None:
        self._params = params if params is not None else DenseDepthParams()
        self._grids: dict[CameraIntrinsics, _Grid] = {}
        self._ref: _ReferenceCache | None = None
        self._ws: _Workspace | None = None
        self._c2f: CoarseToFineLaw | None = None
        self._threads = kernels.clamp_threads(self._params.threads)

    @property
    def params(self) -> DenseDepthParams:
        return self._params

    def reset(self) -> None:
        """Forget the cached reference, grids and buffers."""
        self._grids.clear()
        self._ref = None
        self._ws = None
        self._c2f = None

    # -- helpers -----------------------------------------------------------------------------

    def _grid(self, intr: CameraIntrinsics) -> _Grid:
        g = self._grids.get(intr)
        if g is None:
            xs = ((np.arange(intr.width, dtype=np.float64) - intr.cx) / intr.fx).astype(F32)
            ys = ((np.arange(intr.height, dtype=np.float64) - intr.cy) / intr.fy).astype(F32)
            g = _Grid(xs=xs, ys=ys)
            if len(self._grids) >= 4:
                self._grids.clear()
            self._grids[intr] = g
        return g

    def _workspace(self, shape: tuple[int, int]) -> _Workspace:
        if self._ws is None or self._ws.shape != shape:
            self._ws = _Workspace(shape)
        return self._ws

    def _slope2(self) -> float:
        """Squared slope bound of the support test, -1 without it."""
        s = self._params.max_depth_slope
        return -1.0 if s is None else s * s

    def _reference(self, reference: DepthFrame) -> _ReferenceCache:
        cache = self._ref
        if cache is not None and cache.frame is reference:
            return cache
        p = self._params
        ws = _Workspace(reference.depth.shape)  # owned by the cache, never reused for a frame
        intr = reference.intrinsics
        prep = _Prepared(dm=ws.f("dm"), z=ws.f("z"), zx=ws.f("zx"), zy=ws.f("zy"), support=ws.f("support"))
        with kernels.threads(self._threads):
            nonfinite = kernels.prepare_reference(
                np.ascontiguousarray(reference.depth, dtype=F32), p.min_depth, p.max_depth, p.smoothing,
                p.interaction in ("desired", "mean"), intr.fx, intr.fy, self._slope2(), self._threads,
                prep.dm, prep.z, prep.zx, prep.zy, prep.support,
            )
        nonfinite = nonfinite and p.reject_non_finite
        cache = _ReferenceCache(frame=reference, prepared=None if nonfinite else prep, nonfinite=nonfinite)
        self._ref = cache
        return cache

    # -- the step ----------------------------------------------------------------------------

    def step(self, frame: DepthFrame, reference: DepthFrame | None) -> LawOutput:
        """One control step: v = -lambda (D L_Z)^+ D (Z - Z*) (eq. 14), camera frame."""
        p = self._params
        if p.coarse_to_fine.levels > 1:
            if self._c2f is None:
                self._c2f = CoarseToFineLaw(p, DenseDepthLaw)
            return self._c2f.step(frame, reference)
        if reference is None:
            return LawOutput.hold(StepStatus.NO_REFERENCE, reason="no reference depth map", **_HOLD_INFO)
        if not isinstance(frame, DepthFrame) or not isinstance(reference, DepthFrame):
            return LawOutput.hold(
                StepStatus.MISMATCHED_INPUT,
                reason=f"expected DepthFrame, got {type(frame).__name__} / {type(reference).__name__}",
                **_HOLD_INFO,
            )
        intr = frame.intrinsics
        if intr != reference.intrinsics:
            return LawOutput.hold(
                StepStatus.MISMATCHED_INPUT,
                reason=f"intrinsics differ: current {intr}, reference {reference.intrinsics}",
                **_HOLD_INFO,
            )
        shape = intr.shape
        if frame.depth.shape != shape or reference.depth.shape != shape:
            return LawOutput.hold(
                StepStatus.MISMATCHED_INPUT,
                reason=f"shapes differ: current {frame.depth.shape}, reference {reference.depth.shape}, "
                f"intrinsics {shape}",
                **_HOLD_INFO,
            )
        if min(shape) < 3:
            return LawOutput.hold(
                StepStatus.TOO_FEW_VALID_PIXELS,
                reason=f"image {shape} too small for a 3 x 3 gradient", **_HOLD_INFO,
            )
        ref = self._reference(reference)
        if ref.nonfinite or ref.prepared is None:
            return LawOutput.hold(
                StepStatus.NON_FINITE_INPUT, reason="reference depth holds NaN/inf", **_HOLD_INFO
            )
        with kernels.threads(self._threads):
            return self._step(frame, ref.prepared, intr)

    def _step(self, frame: DepthFrame, rp: _Prepared, intr: CameraIntrinsics) -> LawOutput:
        """The step once the inputs are checked and the reference is prepared."""
        p = self._params
        shape = intr.shape
        mode = p.interaction
        ws = self._workspace(shape)
        cur = _Prepared(dm=ws.f("dm"), z=ws.f("z"), zx=ws.f("zx"), zy=ws.f("zy"), support=ws.f("support"))
        # Validity and smoothing of the current map, then the used pixels and the error
        # e = Z - Z* (eq. 1) on the smoothed maps, NaN where unused (with the current map's
        # gradient when the interaction matrix needs it), packed for the statistics.
        err_img = np.empty(shape, dtype=F32)  # fresh: returned in info
        nonfinite, n_both, n = kernels.current_pass(
            np.ascontiguousarray(frame.depth, dtype=F32), p.min_depth, p.max_depth, p.smoothing,
            p.reject_non_finite, rp.z, rp.dm, rp.support, mode in ("current", "mean"),
            mode in ("desired", "mean"), intr.fx, intr.fy, self._slope2(), self._threads,
            cur.dm, cur.z, cur.zx, cur.zy, err_img, ws.u("keys"), ws.lanes(self._threads),
        )
        if nonfinite and p.reject_non_finite:
            return LawOutput.hold(
                StepStatus.NON_FINITE_INPUT, reason="current depth holds NaN/inf", **_HOLD_INFO
            )
        npix = shape[0] * shape[1]
        min_pixels = max(6, math.ceil(p.min_valid_fraction * npix))
        if n_both < min_pixels:
            return _too_few(n_both, npix, min_pixels, "valid in both maps")
        if n < min_pixels:
            return _too_few(n, npix, min_pixels, "valid in both maps with a usable gradient")
        weights = np.empty(shape, dtype=F32)  # fresh: becomes the weight image of info
        med, sigma, hmat, gvec, err_sq, rejected, down = self._normal_equations(
            weights, err_img, n, cur, rp, self._grid(intr), ws
        )
        error_norm = math.sqrt(max(err_sq, 0.0))
        error_rms = error_norm / math.sqrt(n)
        info: dict[str, Any] = {
            "valid_pixels": n,
            "valid_fraction": n / npix,
            "downweighted_fraction": down / n,
            "rejected_fraction": rejected / n,
            "error_norm": error_norm,
            "error_rms": error_rms,
            "median": med,
            "scale": sigma,
            "weights": weights,
            "error_image": err_img,
        }
        return self._solve(hmat, gvec, error_norm, error_rms, info)

    def _normal_equations(
        self,
        weights: F32Array,
        err: F32Array,
        n: int,
        cur: _Prepared,
        ref: _Prepared,
        grid: _Grid,
        ws: _Workspace,
    ) -> tuple[float, float, NDArray[np.float64], NDArray[np.float64], float, int, int]:
        """Tukey weights (eq. 13) into ``weights`` (NaN where unused), then H = (D L)^T (D L),
        g = (D L)^T D e and |D e|^2: (median, sigma, H, g, |D e|^2, rejected, down-weighted).

        The median and MAD of the n used errors (packed by the current pass) give sigma =
        max(1.4826 MAD, tukey_min_scale) and w = max(1 - ((e - med) / (c sigma))^2, 0)^2; L_Z is
        taken at the current map, the desired one or their mean (``interaction``). With
        A = [D L_Z, D e]^T (7 rows), the 7 x 7 Gram matrix A A^T holds H, g and |D e|^2; its
        upper triangle is accumulated in one compiled pass, in float64
        (:func:`depthservo.controllers.dense_kernels.robust_normal_equations`).
        """
        p = self._params
        mode = p.interaction
        a = ref if mode == "desired" else cur
        b = ref if mode in ("desired", "mean") else cur
        ca, cb = (0.5, 0.5) if mode == "mean" else (1.0, 0.0)
        med, sigma, acc = kernels.robust_normal_equations(
            ws.u("keys"), n, ws.lanes(self._threads), ws.u("cand"), p.tukey_c, MAD_TO_SIGMA,
            p.tukey_min_scale, err, a.z, a.zx, a.zy, b.z, b.zx, b.zy, ca, cb, grid.xs, grid.ys,
            self._threads, weights,
        )
        gram = kernels.gram_matrix(acc)
        rejected, down = int(acc[28]), int(acc[29])
        return med, sigma, gram[:6, :6], gram[:6, 6].copy(), float(gram[6, 6]), rejected, down

    def _solve(
        self, hmat: NDArray[np.float64], gvec: NDArray[np.float64], error_norm: float, error_rms: float,
        info: dict[str, Any],
    ) -> LawOutput:
        """Rank check on the column-normalised H, then v = -lambda (H + mu diag H)^-1 g."""
        p = self._params
        if not (math.isfinite(float(hmat.sum())) and math.isfinite(float(gvec.sum()))):
            return _held(StepStatus.NON_FINITE_INPUT, error_norm, info, "non-finite normal equations")
        diag = hmat.diagonal().copy()
        if float(diag.min()) <= 0.0:
            info["conditioning"] = 0.0
            return _held(
                StepStatus.RANK_DEFICIENT, error_norm, info, "a degree of freedom does not change the map"
            )
        s = 1.0 / np.sqrt(diag)
        eig, status = lapack.dsyevd(hmat * s[:, None] * s[None, :], compute_v=0)[::2]
        conditioning = float(eig[0]) if status == 0 else 0.0
        info["conditioning"] = conditioning
        if conditioning < p.rank_tolerance:
            return _held(
                StepStatus.RANK_DEFICIENT, error_norm, info,
                f"rank-deficient interaction matrix (conditioning {conditioning:.3g})",
            )
        gain = p.gain(error_rms)
        info["gain"] = gain
        system = hmat + np.diag(p.lm_damping * diag) if p.lm_damping > 0.0 else hmat
        _, x, status = lapack.dposv(system, gvec)  # Cholesky solve: the system is positive definite
        v = -gain * x
        if status != 0 or not math.isfinite(float(v.sum())):
            return _held(StepStatus.RANK_DEFICIENT, error_norm, info, "singular normal equations")
        return _output(StepStatus.OK, Twist(v, Frame.CAMERA), error_norm, info)


def _output(status: StepStatus, twist: Twist, error_norm: float, info: dict[str, Any]) -> LawOutput:
    """A step's output with the task measures the stop policy reads (controllers.task): the
    residual is the RMS of the weighted error |D e| / sqrt(N) (m), the inliers the fraction of the
    N usable pixels that Tukey's weights keep (w > 0), the valid fraction N over the image."""
    return LawOutput(
        status=status, twist=twist, error_norm=error_norm, info=info,
        residual=float(info["error_rms"]),
        inlier_fraction=1.0 - float(info["rejected_fraction"]),
        valid_fraction=float(info["valid_fraction"]),
    )


def _too_few(n: int, npix: int, need: int, what: str) -> LawOutput:
    out = LawOutput.hold(
        StepStatus.TOO_FEW_VALID_PIXELS,
        valid_pixels=n,
        valid_fraction=n / npix,
        reason=f"{n} pixels {what}, need {need}",
    )
    out.valid_fraction = n / npix
    return out


def _held(status: StepStatus, error_norm: float, info: dict[str, Any], reason: str) -> LawOutput:
    """Zero twist with ``status``, keeping the step's statistics and images in ``info``."""
    return _output(status, Twist.zero(Frame.CAMERA), error_norm, {**info, "reason": reason})
