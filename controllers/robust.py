"""Robust M-estimation for dense servoing: exact fast median, MAD scale and Tukey's biweight.

Teulière & Marchand (IROS 2012) weight the depth-map error with a diagonal matrix D (eq. 13),
the weights following Tukey's estimator around the median of the error (statistically robust
visual servoing, Comport, Marchand & Chaumette 2006):

    u_i   = (r_i - med(r)) / sigma,           sigma = 1.4826 med_j |r_j - med(r)|   (MAD)
    w_i   = (1 - (u_i / c)^2)^2   if |u_i| <= c,   0 otherwise,                  c = 4.6851

(1.4826 makes the MAD a consistent estimate of a Gaussian standard deviation; c = 4.6851 gives
95 % efficiency on Gaussian noise.) A floor ``min_scale`` on sigma keeps the weights defined when
more than half of the residuals are equal (a noiseless converged map has sigma = 0).

Arrays may hold NaN at entries that are not residuals (pixels not used): those are ignored by
the statistics and get weight 0.
"""

from __future__ import annotations

import math
from typing import Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

_Float = TypeVar("_Float", bound=np.floating[Any])

#: Tukey's constant for 95 % asymptotic efficiency on Gaussian data.
TUKEY_C = 4.6851
#: Consistency factor of the median absolute deviation for Gaussian data (1 / Phi^-1(3/4)).
MAD_TO_SIGMA = 1.4826

_SAMPLE_SIZE = 2048
_SMALL = 4096
_BAND = 1024


def masked_median(values: NDArray[np.floating], count: int | None = None) -> float:
    """Exact median of the non-NaN entries of ``values`` (any shape); NaN if there are none.

    Same value as ``np.median(values[~np.isnan(values)])`` (mean of the two middle order
    statistics for an even count) without sorting or partitioning the whole array: a strided
    sample brackets the median, the bracket is narrowed by counting the entries below sample
    values (one comparison pass each), and only the few entries left inside are partitioned.
    Every step is checked against the counts and falls back to a full partition if the sample
    missed, so the result is always exact. ``count`` (the number of non-NaN entries) may be
    passed when the caller already knows it.
    """
    flat = np.asarray(values).ravel()
    n = int(np.count_nonzero(~np.isnan(flat))) if count is None else int(count)
    if n == 0:
        return math.nan
    k1, k2 = (n - 1) // 2, n // 2
    if flat.size > _SMALL:
        got = _bracketed_median(flat, n, k1, k2)
        if got is not None:
            return got
    finite = flat[~np.isnan(flat)]
    part = np.partition(finite, (k1, k2))
    return 0.5 * (float(part[k1]) + float(part[k2]))


def _bracketed_median(flat: NDArray[np.floating], n: int, k1: int, k2: int) -> float | None:
    """The sample/count/partition median of :func:`masked_median`; None if the sample missed."""
    step = (flat.size // _SAMPLE_SIZE) | 1
    sample = flat[::step]
    sample = np.sort(sample[~np.isnan(sample)])
    m = sample.size
    if m < 64:
        return None
    below = np.empty(flat.shape, dtype=np.bool_)
    # Half-open band [lo, hi) with c_lo = #(x < lo) <= k1 and k2 < c_hi = #(x < hi).
    margin = int(2.0 * math.sqrt(m)) + 4
    i_lo, i_hi = (m - 1) // 2 - margin, m // 2 + margin
    lo = sample[i_lo] if i_lo >= 0 else None
    hi = np.nextafter(sample[i_hi], np.inf) if i_hi < m else None
    c_lo = int(np.count_nonzero(np.less(flat, lo, out=below))) if lo is not None else 0
    c_hi = int(np.count_nonzero(np.less(flat, hi, out=below))) if hi is not None else n
    if not (c_lo <= k1 and k2 < c_hi):
        return None
    j_lo, j_hi = max(i_lo, 0), min(i_hi, m - 1)
    target = max(_BAND, n // 128)
    while c_hi - c_lo > target and j_hi - j_lo > 2:
        j = (j_lo + j_hi) // 2
        mid = sample[j]
        c = int(np.count_nonzero(np.less(flat, mid, out=below)))
        if c <= k1:
            lo, c_lo, j_lo = mid, c, j
        elif c > k2:
            hi, c_hi, j_hi = mid, c, j
        else:  # the two middle order statistics straddle ``mid``
            break
    inside = below
    if lo is not None:
        np.greater_equal(flat, lo, out=inside)
    else:
        inside[:] = ~np.isnan(flat)
    if hi is not None:
        inside &= flat < hi
    band = flat[inside]
    j1, j2 = k1 - c_lo, k2 - c_lo
    if band.size != c_hi - c_lo or j2 >= band.size:  # pragma: no cover - counts are exact
        return None
    part = np.partition(band, (j1, j2))
    return 0.5 * (float(part[j1]) + float(part[j2]))


def robust_location_scale(
    residuals: NDArray[np.floating], count: int | None = None, min_scale: float = 0.0
) -> tuple[float, float]:
    """Median and MAD scale sigma = max(1.4826 med |r - med r|, min_scale) of the non-NaN residuals."""
    med = masked_median(residuals, count)
    if not math.isfinite(med):
        return math.nan, math.nan
    dev = np.abs(np.asarray(residuals) - np.asarray(med, dtype=np.asarray(residuals).dtype))
    mad = masked_median(dev, count)
    return med, max(MAD_TO_SIGMA * mad, float(min_scale))


def tukey_weights(
    residuals: ArrayLike, c: float = TUKEY_C, min_scale: float = 0.0
) -> NDArray[np.float64]:
    """Tukey biweights of ``residuals`` around their median (eq. 13 of the seed, see module doc).

    NaN residuals are ignored in the median/MAD and get weight 0. Returns an array of the
    residuals' shape, in [0, 1].
    """
    r = np.asarray(residuals, dtype=np.float64)
    med, sigma = robust_location_scale(r, min_scale=min_scale)
    if not math.isfinite(med):
        return np.zeros(r.shape)
    if sigma <= 0.0:
        # MAD = 0 and no floor: the limit of Tukey's weights as sigma -> 0 keeps only the
        # residuals equal to the median.
        return np.where(r == med, 1.0, 0.0)
    return tukey_from_location_scale(r, med, sigma, c)


def tukey_from_location_scale(
    residuals: NDArray[_Float],
    median: float,
    scale: float,
    c: float = TUKEY_C,
    out: NDArray[_Float] | None = None,
) -> NDArray[_Float]:
    """w = fmax(1 - ((r - median) / (c scale))^2, 0)^2, i.e. Tukey's biweight; NaN -> 0.

    Keeps the residuals' float dtype (float32 in the fast servo law); writes into ``out`` if
    given (same shape, that dtype).
    """
    r = np.asarray(residuals)
    dtype = r.dtype if np.issubdtype(r.dtype, np.floating) else np.float64
    t: NDArray[_Float] = np.subtract(r, np.asarray(median, dtype=dtype), dtype=dtype, out=out)
    t *= np.asarray(1.0 / (c * scale), dtype=dtype)
    np.multiply(t, t, out=t)
    np.subtract(np.asarray(1.0, dtype=dtype), t, out=t)
    np.fmax(t, np.asarray(0.0, dtype=dtype), out=t)  # fmax maps NaN to 0
    np.multiply(t, t, out=t)
    return t
