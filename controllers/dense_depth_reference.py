"""Straightforward reference implementation of the dense depth-map law (the correctness oracle).

Not used by the controller: the tests compare :class:`depthservo.controllers.dense_depth.DenseDepthLaw`
against it and the benchmark times both. Everything is written the obvious way, in float64,
directly from the paper (Teulière & Marchand, IROS 2012):

* valid pixels: finite, > 0 and inside [min_depth, max_depth], in both maps (section III-A);
* 3x3 Gaussian (1-2-1 binomial) smoothing over valid neighbours, by explicit loops over the
  nine offsets of the stencil;
* 3x3 derivative over valid neighbours: the central differences of the three rows (columns)
  whose two ends are valid, averaged with weights 1-2-1, times the focal length; pixels with
  |grad Z| > max_depth_slope Z dropped (the law's discontinuity test);
* interaction matrix stacked from eq. 7-10, L_Z = L_PZ - Z_x L_x - Z_y L_y, built from the three
  explicit 1 x 6 matrices;
* Tukey weights from np.median and the MAD (eq. 13);
* v = -lambda np.linalg.pinv(D L_Z) D (Z - Z*) (eq. 14); Levenberg-Marquardt as the augmented
  least-squares problem [D L; sqrt(mu diag(H))] v = [-D e; 0], H = (D L)^T (D L).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from depthservo.controllers.base import StepStatus
from depthservo.controllers.dense_depth import DenseDepthParams
from depthservo.hal.types import DepthFrame

#: A depth map or flat pixel array of any float precision (the reference computes in float64).
Array = NDArray[np.floating[Any]]

_G = np.array([1.0, 2.0, 1.0])


@dataclass
class ReferenceResult:
    """Outcome of one reference step (twist in the camera frame, zero unless OK/CONVERGED)."""

    status: StepStatus
    twist: NDArray[np.float64] = field(default_factory=lambda: np.zeros(6))
    used: NDArray[np.bool_] | None = None
    weights: NDArray[np.float64] | None = None  # (h, w), NaN where not used
    error_image: NDArray[np.float64] | None = None  # (h, w), NaN where not used
    valid_pixels: int = 0
    error_norm: float = math.nan
    conditioning: float = math.nan
    median: float = math.nan
    scale: float = math.nan
    gain: float = math.nan


def _shift(a: Array, dv: int, du: int, fill: float = 0.0) -> Array:
    """out[v, u] = a[v + dv, u + du], ``fill`` outside the image."""
    h, w = a.shape
    p = np.pad(a, 1, constant_values=fill)
    return p[1 + dv : 1 + dv + h, 1 + du : 1 + du + w]


def reference_valid(depth: Array, params: DenseDepthParams) -> NDArray[np.bool_]:
    d = depth.astype(np.float64)
    with np.errstate(invalid="ignore"):
        return np.isfinite(d) & (d > 0) & (d >= params.min_depth) & (d <= params.max_depth)


def reference_smooth(depth: Array, mask: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Normalised 3x3 Gaussian; the value at valid pixels, 0 elsewhere."""
    z = np.where(mask, depth.astype(np.float64), 0.0)
    m = mask.astype(np.float64)
    num = np.zeros_like(z)
    den = np.zeros_like(z)
    for i, dv in enumerate((-1, 0, 1)):
        for j, du in enumerate((-1, 0, 1)):
            k = _G[i] * _G[j]
            num += k * _shift(z, dv, du)
            den += k * _shift(m, dv, du)
    return np.where(mask, num / np.where(den > 0, den, 1.0), 0.0)


def reference_gradient(
    z: Array, mask: NDArray[np.bool_], fx: float, fy: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """(Z_x, Z_y, support): fx dZ/du and fy dZ/dv over valid pairs; support needs both."""
    z = np.where(mask, z, 0.0)
    m = mask.astype(np.float64)
    out = []
    support = mask.copy()
    for axis, f in ((1, fx), (0, fy)):
        num = np.zeros_like(z)
        den = np.zeros_like(z)
        for k, off in enumerate((-1, 0, 1)):
            if axis == 1:  # rows v + off, pair (u - 1, u + 1)
                a, b = _shift(z, off, -1), _shift(z, off, 1)
                ma, mb = _shift(m, off, -1), _shift(m, off, 1)
            else:  # columns u + off, pair (v - 1, v + 1)
                a, b = _shift(z, -1, off), _shift(z, 1, off)
                ma, mb = _shift(m, -1, off), _shift(m, 1, off)
            pair = ma * mb
            num += _G[k] * pair * (b - a) / 2.0
            den += _G[k] * pair
        out.append(f * num / np.where(den > 0, den, 1.0))
        support &= den > 0
    zx, zy = out
    return np.where(support, zx, 0.0), np.where(support, zy, 0.0), support


def reference_interaction(Z: Array, Zx: Array, Zy: Array, x: Array, y: Array) -> Array:
    """Eq. 7: L_Z = L_PZ - Z_x L_x - Z_y L_y, rows stacked (eq. 11); 1-D inputs of length N."""
    zero = np.zeros_like(Z)
    one = np.ones_like(Z)
    L_x = np.stack([-one / Z, zero, x / Z, x * y, -(1 + x**2), y], axis=1)  # eq. 8
    L_y = np.stack([zero, -one / Z, y / Z, 1 + y**2, -x * y, -x], axis=1)  # eq. 9
    L_PZ = np.stack([zero, zero, -one, -y * Z, x * Z, zero], axis=1)  # eq. 10
    return np.asarray(L_PZ - Zx[:, None] * L_x - Zy[:, None] * L_y, dtype=np.float64)


def reference_tukey(residuals: Array, c: float, min_scale: float) -> tuple[Array, float, float]:
    """Tukey weights of 1-D residuals: (weights, median, sigma), sigma = max(1.4826 MAD, min_scale)."""
    med = float(np.median(residuals))
    sigma = max(1.4826 * float(np.median(np.abs(residuals - med))), min_scale)
    if sigma <= 0.0:
        return (residuals == med).astype(np.float64), med, sigma
    u = (residuals - med) / sigma
    w = np.where(np.abs(u) <= c, (1.0 - (u / c) ** 2) ** 2, 0.0)
    return w, med, sigma


def _prepared(
    depth: Array, frame: DepthFrame, params: DenseDepthParams
) -> tuple[NDArray[np.bool_], Array, Array, Array, NDArray[np.bool_]]:
    """(valid, smoothed Z, Z_x, Z_y, support incl. the depth-slope test) of one map."""
    mask = reference_valid(depth, params)
    z = reference_smooth(depth, mask) if params.smoothing else np.where(mask, depth.astype(np.float64), 0.0)
    zx, zy, sup = reference_gradient(z, mask, frame.intrinsics.fx, frame.intrinsics.fy)
    if params.max_depth_slope is not None:
        with np.errstate(invalid="ignore"):
            sup &= np.hypot(zx, zy) <= params.max_depth_slope * z
    return mask, z, zx, zy, sup


def reference_step(frame: DepthFrame, reference: DepthFrame, params: DenseDepthParams) -> ReferenceResult:
    """One step of eq. 14 computed the straightforward way (see module doc)."""
    p = params
    cur_d, ref_d = frame.depth, reference.depth
    if p.reject_non_finite and not (np.all(np.isfinite(cur_d)) and np.all(np.isfinite(ref_d))):
        return ReferenceResult(StepStatus.NON_FINITE_INPUT)
    h, w = cur_d.shape
    min_pixels = max(6, math.ceil(p.min_valid_fraction * h * w))
    m_c, z_c, zx_c, zy_c, s_c = _prepared(cur_d, frame, p)
    m_r, z_r, zx_r, zy_r, s_r = _prepared(ref_d, reference, p)
    both = m_c & m_r
    if np.count_nonzero(both) < min_pixels:
        return ReferenceResult(StepStatus.TOO_FEW_VALID_PIXELS, valid_pixels=int(np.count_nonzero(both)))
    if p.interaction == "current":
        used = both & s_c
        Zi, Zxi, Zyi = z_c, zx_c, zy_c
    elif p.interaction == "desired":
        used = both & s_r
        Zi, Zxi, Zyi = z_r, zx_r, zy_r
    else:
        used = both & s_c & s_r
        Zi, Zxi, Zyi = (z_c + z_r) / 2, (zx_c + zx_r) / 2, (zy_c + zy_r) / 2
    n = int(np.count_nonzero(used))
    if n < min_pixels:
        return ReferenceResult(StepStatus.TOO_FEW_VALID_PIXELS, valid_pixels=n)

    xg, yg = frame.intrinsics.normalised_grid()
    e = (z_c - z_r)[used]  # eq. 1 on the smoothed maps
    L = reference_interaction(Zi[used], Zxi[used], Zyi[used], xg[used], yg[used])
    wts, med, sigma = reference_tukey(e, p.tukey_c, p.tukey_min_scale)
    D = np.diag(wts) if n <= 2000 else None  # the literal D for small maps, row scaling otherwise
    DL = D @ L if D is not None else wts[:, None] * L
    De = D @ e if D is not None else wts * e

    weights_img = np.full((h, w), np.nan)
    weights_img[used] = wts
    error_img = np.full((h, w), np.nan)
    error_img[used] = e
    res = ReferenceResult(
        StepStatus.OK,
        used=used,
        weights=weights_img,
        error_image=error_img,
        valid_pixels=n,
        error_norm=float(np.linalg.norm(De)),
        median=med,
        scale=sigma,
    )
    col = np.linalg.norm(DL, axis=0)
    if np.any(col <= 0):
        res.status, res.conditioning = StepStatus.RANK_DEFICIENT, 0.0
        return res
    sv = np.linalg.svd(DL / col, compute_uv=False)
    res.conditioning = float(sv[-1] ** 2)
    if res.conditioning < p.rank_tolerance:
        res.status = StepStatus.RANK_DEFICIENT
        return res
    rms = res.error_norm / math.sqrt(n)
    g = p.gain  # lambda(x) = (near - far) exp(-slope x / (near - far)) + far, written out
    near = g.near if g.near is not None else g.far
    gain = (near - g.far) * math.exp(-g.slope * rms / (near - g.far)) + g.far if g.adaptive else g.far
    res.gain = gain
    if p.lm_damping > 0:
        A = np.vstack([DL, np.diag(np.sqrt(p.lm_damping) * col)])
        b = np.concatenate([De, np.zeros(6)])
        v = -gain * np.linalg.pinv(A) @ b
    else:
        v = -gain * np.linalg.pinv(DL) @ De  # eq. 14
    res.twist = v
    return res
