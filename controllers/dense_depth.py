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
Images are processed in float32 with OpenCV filters; the 6 x 6 system is solved in float64.
:mod:`depthservo.controllers.dense_depth_reference` is the straightforward pinv version of the same law.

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

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator
from scipy.linalg import lapack

from depthservo.controllers.base import LawOutput, StepStatus
from depthservo.controllers.dense_depth_pyramid import CoarseToFine, CoarseToFineLaw
from depthservo.controllers.robust import MAD_TO_SIGMA, TUKEY_C, masked_median, tukey_weights
from depthservo.controllers.task import Gain, InteractionMode
from depthservo.hal.errors import DepthServoError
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

#: Binomial approximation of a 3 x 3 Gaussian (separable 1-2-1 / 4).
_GAUSS = np.array([0.25, 0.5, 0.25], dtype=F32)
#: Cross-direction weights of the 3 x 3 derivative stencil (Sobel's 1-2-1).
_CROSS_COL = np.array([[1.0], [2.0], [1.0]], dtype=F32)
_CROSS_ROW = _CROSS_COL.reshape(1, 3).copy()
#: Pixels outside the image count as invalid (zero in numerator and denominator).
_BORDER = cv2.BORDER_CONSTANT
#: Added to normalised-convolution denominators: 0/EPS = 0 where there is no support, and it
#: vanishes in float32 next to any real denominator (>= 1/16).
_EPS = F32(1e-20)
#: Largest chunk of pixels of the weighting / normal-equation pass: big enough that the Python
#: overhead per chunk stays small, small enough to keep the chunk's rows in cache (measured).
_CHUNK = 80000
#: A weight below this counts as "down-weighted" in the step status.
DOWNWEIGHT_LEVEL = 0.5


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
    """Named float32/bool images of one shape, allocated once and reused every step.

    Reusing buffers keeps them hot in the cache and avoids the page faults of fresh large
    allocations, which cost as much as the arithmetic at these image sizes. Scratch images
    "t0" ... "t6" are shared by successive stages (smoothing, gradient, slope test, statistics,
    rows) to keep the working set small: a stage may overwrite any scratch image that a later
    stage does not read.
    """

    def __init__(self, shape: tuple[int, int]) -> None:
        self.shape = shape
        self._f: dict[str, F32Array] = {}
        self._b: dict[str, NDArray[np.bool_]] = {}
        self._r: dict[str, F32Array] = {}

    def f(self, name: str) -> F32Array:
        a = self._f.get(name)
        if a is None:
            a = self._f[name] = np.empty(self.shape, dtype=F32)
        return a

    def b(self, name: str) -> NDArray[np.bool_]:
        a = self._b.get(name)
        if a is None:
            a = self._b[name] = np.empty(self.shape, dtype=np.bool_)
        return a

    def rows(self, name: str, n: int | None = None, count: int = 6) -> F32Array:
        """A (count, n) float32 buffer, n = the number of pixels by default."""
        n = self.shape[0] * self.shape[1] if n is None else n
        a = self._r.get(name)
        if a is None or a.shape != (count, n):
            a = self._r[name] = np.empty((count, n), dtype=F32)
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


def _smooth_into(dst: F32Array, dm: F32Array, mask_f: F32Array, ws: _Workspace) -> F32Array:
    """Normalised 3x3 Gaussian filter(Z M) / filter(M) into ``dst``; never 0 (1 without support).

    ``dm`` is the depth with invalid pixels zeroed. The same tiny EPS added to numerator and
    denominator (OpenCV's ``delta``) gives EPS/EPS = 1 where no neighbour is valid and leaves any
    supported value unchanged in float32, so 1/Z stays finite everywhere.
    """
    num = cv2.sepFilter2D(dm, -1, _GAUSS, _GAUSS, dst=ws.f("t0"), delta=_EPS, borderType=_BORDER)
    den = cv2.sepFilter2D(mask_f, -1, _GAUSS, _GAUSS, dst=ws.f("t1"), delta=_EPS, borderType=_BORDER)
    return cv2.divide(num, den, dst=dst)


def masked_smooth(depth: NDArray[np.floating], mask: NDArray[np.bool_]) -> F32Array:
    """3x3 Gaussian smoothing over valid neighbours only (normalised convolution, section III-A).

    Returns float32: the smoothed value at pixels of ``mask`` (each has at least itself as
    support), 0 elsewhere. Pixels outside the image count as invalid.
    """
    m = np.ascontiguousarray(mask, dtype=F32)
    d = np.ascontiguousarray(np.where(np.asarray(mask, dtype=bool), depth, 0.0), dtype=F32)
    ws = _Workspace(d.shape)
    out = _smooth_into(np.empty_like(d), d, m, ws)
    out *= m
    return out


def _pair_gradient_into(
    zx: F32Array,
    support: NDArray[np.bool_],
    z: F32Array,
    mask_f: F32Array,
    scale: float,
    axis: int,
    ws: _Workspace,
) -> None:
    """One direction of the masked 3x3 derivative (module doc), written into ``zx``/``support``.

    axis=1: the pairs (u-1, u+1) of the three rows, i.e. d/du; axis=0: pairs (v-1, v+1) of the
    three columns, d/dv. Shifted products are taken on the flattened contiguous images (shift 1
    or one row); pairs that would wrap around a row end are cleared afterwards. ``z`` must be
    finite everywhere; its values at invalid pixels are ignored.
    """
    w = z.shape[1]
    k = 1 if axis == 1 else w
    pair, diff = ws.f("t0"), ws.f("t1")
    pf, df, zf, mf = pair.ravel(), diff.ravel(), z.ravel(), mask_f.ravel()
    np.multiply(mf[: -2 * k], mf[2 * k :], out=pf[k:-k])
    np.subtract(zf[2 * k :], zf[: -2 * k], out=df[k:-k])
    if axis == 1:
        pair[:, 0] = pair[:, -1] = 0.0
        diff[:, 0] = diff[:, -1] = 0.0
        kernel = _CROSS_COL  # 1-2-1 across the rows
    else:
        pair[0] = pair[-1] = 0.0
        diff[0] = diff[-1] = 0.0
        kernel = _CROSS_ROW
    np.multiply(diff, pair, out=diff)
    num = cv2.filter2D(diff, -1, kernel, dst=ws.f("t2"), borderType=_BORDER)
    den = cv2.filter2D(pair, -1, kernel, dst=ws.f("t3"), delta=_EPS, borderType=_BORDER)
    np.greater(den, F32(0.5), out=support)
    cv2.divide(num, den, dst=zx, scale=0.5 * scale)


def _slope_ok_into(
    out: NDArray[np.bool_], z: F32Array, zx: F32Array, zy: F32Array, max_slope: float, ws: _Workspace
) -> None:
    """|grad Z|^2 <= (max_slope Z)^2: not a depth discontinuity nor a grazing surface."""
    g2, t = ws.f("t0"), ws.f("t1")
    np.multiply(zx, zx, out=g2)
    cv2.accumulateSquare(zy, g2)  # g2 += zy^2 in one pass
    cv2.multiply(z, z, dst=t, scale=max_slope * max_slope)
    np.less_equal(g2, t, out=out)


def masked_gradient(
    depth: NDArray[np.floating], mask: NDArray[np.bool_], fx: float = 1.0, fy: float = 1.0
) -> tuple[F32Array, F32Array, NDArray[np.bool_]]:
    """Spatial gradient of a depth map over valid neighbours only (section III-A).

    Returns (Z_x, Z_y, support): Z_x = fx dZ/du and Z_y = fy dZ/dv (normalised units when fx, fy
    are the focal lengths in pixels; pixel units for fx = fy = 1), float32, 0 where ``support``
    is False. ``support`` = pixel in ``mask`` with at least one valid central-difference pair in
    each direction.
    """
    valid = np.asarray(mask, dtype=bool)
    m = np.ascontiguousarray(valid, dtype=F32)
    d = np.ascontiguousarray(np.where(valid, depth, 0.0), dtype=F32)
    ws = _Workspace(d.shape)
    zx, zy = np.empty_like(d), np.empty_like(d)
    sx, sy = np.empty(d.shape, dtype=bool), np.empty(d.shape, dtype=bool)
    _pair_gradient_into(zx, sx, d, m, fx, 1, ws)
    _pair_gradient_into(zy, sy, d, m, fy, 0, ws)
    support = sx & sy & valid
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


def _rows_f32(
    out: F32Array,
    z: F32Array,
    zx: F32Array,
    zy: F32Array,
    grid: _Grid,
    a: int,
    b: int,
    weight: F32Array | None,
    tmp: F32Array,
) -> F32Array:
    """:func:`_rows_into` for float32 pixels a:b of a grid, with fused OpenCV passes.

    Same formula (L_Z = [n, P x n], optionally weighted) in 15 passes instead of 18:
    ``cv2.accumulateProduct`` fuses "+= u v" and the grid's negated coordinates turn the
    subtractions into such accumulations.
    """
    x, y, nx, ny = grid.x[a:b], grid.y[a:b], grid.neg_x[a:b], grid.neg_y[a:b]
    r0, r1, r2, r3, r4, r5 = out
    np.divide(F32(1.0) if weight is None else weight, z, out=tmp)  # w / Z
    np.multiply(zx, tmp, out=r0)  # w n_x = w Z_x / Z
    np.multiply(zy, tmp, out=r1)  # w n_y
    np.multiply(nx, r0, out=r2)
    cv2.accumulateProduct(ny, r1, r2)
    r2 -= F32(1.0) if weight is None else weight  # w n_z = w (-1 - x n_x - y n_y)
    np.multiply(y, r2, out=r3)
    r3 -= r1
    r3 *= z  # Z (y n_z - n_y)
    np.multiply(nx, r2, out=r4)
    r4 += r0
    r4 *= z  # Z (n_x - x n_z)
    np.multiply(x, r1, out=r5)
    cv2.accumulateProduct(ny, r0, r5)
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
    rows = _rows_into(np.empty((6, n)), *arrays, None, np.empty(n))
    return np.ascontiguousarray(rows.T)


# --------------------------------------------------------------------------------------------
# The law
# --------------------------------------------------------------------------------------------


@dataclass
class _Grid:
    """Normalised coordinates of one set of intrinsics (and their negatives), flattened float32."""

    x: F32Array
    y: F32Array
    neg_x: F32Array
    neg_y: F32Array


@dataclass
class _Prepared:
    """Per-map work: validity, smoothed map (filled: finite and > 0 everywhere), gradient."""

    valid: NDArray[np.bool_]
    mask: F32Array  # valid as 0/1
    z: F32Array
    zx: F32Array | None = None
    zy: F32Array | None = None
    support: NDArray[np.bool_] | None = None  # valid, gradient in both directions, slope ok


@dataclass
class _ReferenceCache:
    frame: DepthFrame
    prepared: _Prepared | None
    nonfinite: bool
    rows: F32Array | None = None  # (6, h w) interaction at Z* (interaction == "desired")


_HOLD_INFO = {"valid_pixels": 0}


class DenseDepthLaw:
    """Dense depth-map servoing law: ``step(frame, reference) -> LawOutput`` (camera-frame twist).

    Pure apart from memoisation and scratch buffers: the reference map's preprocessing (and,
    with ``interaction="desired"``, its interaction matrix) is computed once per reference frame
    object (frames are immutable: pass a new DepthFrame for a new reference), the normalised
    grids once per intrinsics. Not thread-safe (one instance per control loop).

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
            xg, yg = intr.normalised_grid()
            x = np.ascontiguousarray(xg, dtype=F32).ravel()
            y = np.ascontiguousarray(yg, dtype=F32).ravel()
            g = _Grid(x=x, y=y, neg_x=-x, neg_y=-y)
            if len(self._grids) >= 4:
                self._grids.clear()
            self._grids[intr] = g
        return g

    def _workspace(self, shape: tuple[int, int]) -> _Workspace:
        if self._ws is None or self._ws.shape != shape:
            self._ws = _Workspace(shape)
        return self._ws

    def _prepare(
        self, depth: NDArray[np.floating], intr: CameraIntrinsics, gradient: bool, ws: _Workspace
    ) -> _Prepared | None:
        """Validity, smoothing (and gradient) of one map into ``ws``; None if NaN/inf is refused."""
        p = self._params
        d = np.ascontiguousarray(depth, dtype=F32)
        # A finite sum proves every value finite (inf or NaN would propagate); else check exactly
        # (the sum may also overflow on absurd but finite values).
        with np.errstate(invalid="ignore", over="ignore"):
            total = float(np.sum(d))
        nonfinite = not math.isfinite(total) and not bool(np.isfinite(d).all())
        if nonfinite and p.reject_non_finite:
            return None
        valid, t = ws.b("valid"), ws.b("tmp")
        np.greater_equal(d, F32(p.min_depth), out=valid)  # NaN compares False (no warning)
        np.less_equal(d, F32(p.max_depth), out=t)
        valid &= t
        mask_f = ws.f("mask")
        np.copyto(mask_f, valid)
        dm = ws.f("t2")
        if nonfinite:
            np.copyto(dm, 0.0)
            np.copyto(dm, d, where=valid)
        else:
            np.multiply(d, mask_f, out=dm)
        z = ws.f("z")
        if p.smoothing:
            _smooth_into(z, dm, mask_f, ws)
        else:
            np.subtract(F32(1.0), mask_f, out=z)  # 1 at invalid pixels keeps 1/Z finite
            z += dm
        prep = _Prepared(valid=valid, mask=mask_f, z=z)
        if gradient:
            zx, zy, sup, sy = ws.f("zx"), ws.f("zy"), ws.b("support"), ws.b("sup_y")
            _pair_gradient_into(zx, sup, z, mask_f, intr.fx, 1, ws)
            _pair_gradient_into(zy, sy, z, mask_f, intr.fy, 0, ws)
            sup &= sy
            sup &= valid
            if p.max_depth_slope is not None:
                _slope_ok_into(sy, z, zx, zy, p.max_depth_slope, ws)
                sup &= sy
            prep.zx, prep.zy, prep.support = zx, zy, sup
        return prep

    def _reference(self, reference: DepthFrame) -> _ReferenceCache:
        cache = self._ref
        if cache is not None and cache.frame is reference:
            return cache
        mode = self._params.interaction
        ws = _Workspace(reference.depth.shape)  # owned by the cache, never reused for a frame
        prep = self._prepare(reference.depth, reference.intrinsics, mode in ("desired", "mean"), ws)
        cache = _ReferenceCache(frame=reference, prepared=prep, nonfinite=prep is None)
        if prep is not None and mode == "desired":
            zx, zy, _ = _gradients(prep)
            g = self._grid(reference.intrinsics)
            cache.rows = _rows_f32(
                ws.rows("rows"), prep.z.ravel(), zx.ravel(), zy.ravel(), g, 0, g.x.size, None,
                ws.f("t0").ravel(),
            )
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
        rp = ref.prepared
        mode = p.interaction
        ws = self._workspace(shape)
        cur = self._prepare(frame.depth, intr, mode in ("current", "mean"), ws)
        if cur is None:
            return LawOutput.hold(
                StepStatus.NON_FINITE_INPUT, reason="current depth holds NaN/inf", **_HOLD_INFO
            )
        npix = shape[0] * shape[1]
        min_pixels = max(6, math.ceil(p.min_valid_fraction * npix))

        used = ws.b("used")
        np.logical_and(cur.valid, rp.valid, out=used)
        n_both = int(np.count_nonzero(used))
        if n_both < min_pixels:
            return _too_few(n_both, npix, min_pixels, "valid in both maps")
        if mode in ("current", "mean"):
            used &= _gradients(cur)[2]
        if mode in ("desired", "mean"):
            used &= _gradients(rp)[2]
        n = int(np.count_nonzero(used))
        if n < min_pixels:
            return _too_few(n, npix, min_pixels, "valid in both maps with a usable gradient")

        # Error e = Z - Z* (eq. 1) on the smoothed maps: 0 where unused; NaN there in err_img.
        used_f = ws.f("t3")  # scratch t0..t4 are free again after the preprocessing
        np.copyto(used_f, used)
        err = ws.f("t2")
        np.subtract(cur.z, rp.z, out=err)
        err *= used_f
        with np.errstate(invalid="ignore", divide="ignore"):
            err_img = np.divide(err, used_f)  # fresh: returned in info
        # Tukey weights (eq. 13): median and MAD of the error, then the biweight.
        med = masked_median(err_img, n)
        dev = cv2.absdiff(err_img, med, dst=ws.f("t0"))  # |e - med|, NaN stays NaN
        # (the 1e-12 m floor only matters with tukey_min_scale = 0 and MAD = 0: it gives the
        # sigma -> 0 limit, weight 1 at the median and 0 elsewhere, without dividing by zero)
        sigma = max(MAD_TO_SIGMA * masked_median(dev, n), p.tukey_min_scale, 1e-12)
        grid = self._grid(intr)
        if mode == "current":
            zi, (zxi, zyi, _) = cur.z, _gradients(cur)
        elif mode == "mean":
            (czx, czy, _), (rzx, rzy, _) = _gradients(cur), _gradients(rp)
            zi, zxi, zyi = ws.f("t4"), ws.f("t5"), ws.f("t6")
            for dst, a, b in ((zi, cur.z, rp.z), (zxi, czx, rzx), (zyi, czy, rzy)):
                np.add(a, b, out=dst)
                dst *= F32(0.5)
        else:
            zi = zxi = zyi = cur.z  # unused: the rows at Z* are cached
        weights = np.empty(shape, dtype=F32)  # fresh: becomes the weight image of info
        hmat, gvec, err_sq = self._normal_equations(
            weights, dev, err, sigma, zi, zxi, zyi, grid, ref.rows, ws
        )
        error_norm = math.sqrt(max(err_sq, 0.0))
        error_rms = error_norm / math.sqrt(n)

        n_out = npix - n  # unused pixels have weight 0
        rejected = int(np.count_nonzero(np.equal(weights, 0.0, out=ws.b("tmp")))) - n_out
        down = int(np.count_nonzero(np.less(weights, DOWNWEIGHT_LEVEL, out=ws.b("tmp")))) - n_out
        with np.errstate(invalid="ignore"):
            weight_img = np.divide(weights, used_f, out=weights)  # 0/0: NaN where unused
        info: dict[str, Any] = {
            "valid_pixels": n,
            "valid_fraction": n / npix,
            "downweighted_fraction": down / n,
            "rejected_fraction": rejected / n,
            "error_norm": error_norm,
            "error_rms": error_rms,
            "median": med,
            "scale": sigma,
            "weights": weight_img,
            "error_image": err_img,
        }
        return self._solve(hmat, gvec, error_norm, error_rms, info)

    def _normal_equations(
        self,
        weights: F32Array,
        dev: F32Array,
        err: F32Array,
        sigma: float,
        z: F32Array,
        zx: F32Array,
        zy: F32Array,
        grid: _Grid,
        ref_rows: F32Array | None,
        ws: _Workspace,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
        """Tukey weights into ``weights``, then H = (D L)^T (D L), g = (D L)^T D e and |D e|^2.

        ``dev`` = |e - med(e)| (NaN where unused, hence weight 0), so w = fmax(1 - (dev / (c
        sigma))^2, 0)^2 (eq. 13).

        With A = [D L_Z, D e]^T (7 rows), the 7 x 7 Gram matrix A A^T holds H, g and |D e|^2:
        its upper triangle is 28 dot products. (Level-3 BLAS is slow for this 7 x N shape, and
        OpenBLAS runs matrix-vector products of this size on several threads, which collapses
        when the cores are busy; its dot products stay on the calling thread.) Large images go
        in chunks so that a chunk's rows are still in cache for the products. Sums in float64.
        """
        p = self._params
        wf, devf, errf = weights.ravel(), dev.ravel(), err.ravel()
        inv2 = 1.0 / (p.tukey_c * sigma) ** 2
        zf, zxf, zyf = z.ravel(), zx.ravel(), zy.ravel()
        npix = wf.size
        chunk = -(-npix // -(-npix // _CHUNK))  # equal chunks of at most _CHUNK pixels
        a_buf = ws.rows("dl", chunk, 7)
        tmp_buf = ws.f("t0").ravel()
        gram = np.zeros((7, 7))
        for a in range(0, npix, chunk):
            b = min(a + chunk, npix)
            k = b - a
            w = wf[a:b]
            cv2.multiply(devf[a:b].reshape(1, k), devf[a:b].reshape(1, k), dst=w.reshape(1, k), scale=inv2)
            np.subtract(F32(1.0), w, out=w)  # 1 - (u / c)^2
            np.fmax(w, F32(0.0), out=w)  # |u| > c -> 0; NaN (unused) -> 0
            np.multiply(w, w, out=w)
            rows = a_buf[:, :k]
            np.multiply(w, errf[a:b], out=rows[6])  # D e
            if ref_rows is not None:
                np.multiply(ref_rows[:, a:b], w, out=rows[:6])
            else:
                _rows_f32(rows[:6], zf[a:b], zxf[a:b], zyf[a:b], grid, a, b, w, tmp_buf[:k])
            for i in range(7):
                ri = rows[i]
                for j in range(i, 7):
                    gram[i, j] += np.dot(ri, rows[j])
        lower = gram.T.copy()  # only the upper triangle was accumulated
        np.fill_diagonal(lower, 0.0)
        gram += lower
        return gram[:6, :6], gram[:6, 6].copy(), float(gram[6, 6])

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


def _gradients(prep: _Prepared) -> tuple[F32Array, F32Array, NDArray[np.bool_]]:
    """(Z_x, Z_y, support) of a map prepared with its gradient."""
    if prep.zx is None or prep.zy is None or prep.support is None:
        raise DepthServoError("dense depth law: a map prepared without its gradient was used with it (a bug)")
    return prep.zx, prep.zy, prep.support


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
