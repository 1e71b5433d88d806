"""Compiled passes of the dense depth-map law (:mod:`depthservo.controllers.dense_depth`).

Teulière & Marchand, "A dense and direct approach to visual servoing using depth maps" (IEEE
T-RO 2014; IROS 2012): the law needs, per step, the valid pixels of both maps, the 3 x 3 masked
smoothing and gradient of section III-A, the error e = Z - Z* (eq. 1), Tukey's weights around
the median and MAD of e (eq. 13) and the 6 x 6 normal equations of v = -lambda (D L_Z)^+ D e
(eq. 14) with the interaction rows of eq. 7-10. Each pass below is one sweep over the image,
compiled by numba (``cache=True``: the machine code is kept in ``__pycache__`` and reused by
later processes):

1. :func:`prepare`: validity (inside [min_depth, max_depth]; NaN compares False), any
   non-finite value, and the normalised 3 x 3 binomial filter filter(Z M) / filter(M);
2. :func:`gradient`: the masked 3 x 3 derivative (each row/column pair of the stencil counts
   only if both ends are valid, weights 1-2-1), its support and the slope test;
3. :func:`error_pass`: the same gradient for the current map, fused with the pixels used and
   e = Z - Z* (NaN where unused), whose order-preserving integer keys are packed for
4. :func:`median_mad`: the exact median of e and of |e - med| (mean of the two middle order
   statistics) by radix selection (12 + 12 + 8 bits of the keys, each level one pass over the
   remaining candidates);
5. :func:`normal_equations`: Tukey's biweight, the weighted interaction rows
   w L_Z = [n, P x n] with n = w (Z_x/Z, Z_y/Z, -1 - x Z_x/Z - y Z_y/Z) and P = Z (x, y, 1), and
   the upper triangle of the 7 x 7 Gram matrix of [w L_Z, w e] accumulated in float64 (the only
   pass compiled with re-association, of float64 sums).

Images are C-contiguous float32 (h, w). A map's validity is carried by its depth zeroed where
invalid (``dm``: valid = dm > 0, as min_depth > 0), supports are float32 0/1, so that every pass
is straight arithmetic the compiler vectorises. Pixels outside the image count as invalid.

The image passes are numba ``parallel`` loops over blocks of rows (``nblk`` blocks, one per
thread, run inside :func:`threads`, which sets how many of numba's pool the calling thread
uses). Even on one thread this is what lets them vectorise: numba declares the
arrays of a parallel loop's body non-aliasing, which it does not do for a plain compiled
function (measured 3-4x slower per pass).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numba
import numpy as np
from llvmlite import ir  # type: ignore[import-untyped]
from numba import njit, prange
from numba.core import types
from numba.extending import intrinsic
from numpy.typing import NDArray

F32Array = NDArray[np.float32]
U32Array = NDArray[np.uint32]

#: Added to the derivative's denominators: 0/EPS = 0 where there is no pair.
EPS = np.float32(1e-20)
#: Re-association for the float64 reductions only (no finite-math assumptions: NaN marks unused).
_SUM_MATH = {"reassoc", "contract", "nsz"}
#: Radix levels of the selection: bits of the key examined at each level.
_SHIFT1, _SHIFT2 = 20, 8
_NB1, _NB2, _NB3 = 4096, 4096, 256
#: Below this many candidates the selection sorts them.
_SORT_BELOW = 256
#: A weight below this counts as "down-weighted" in the step status.
DOWNWEIGHT_LEVEL = 0.5
#: Accumulators of :func:`normal_equations`: the 28 sums of the 7 x 7 upper triangle, then the
#: rejected and down-weighted pixel counts.
GRAM_SLOTS = 30


def clamp_threads(n: int) -> int:
    """``n`` clamped to [1, numba's pool]."""
    return max(1, min(int(n), int(numba.config.NUMBA_NUM_THREADS)))  # type: ignore[attr-defined]


@contextmanager
def threads(n: int) -> Iterator[None]:
    """Run the calling thread's parallel passes on ``n`` threads (clamped by the caller), and
    restore its previous setting on exit (numba's setting is per calling thread)."""
    old = numba.get_num_threads()
    if old == n:
        yield
        return
    numba.set_num_threads(n)
    try:
        yield
    finally:
        numba.set_num_threads(old)


@njit(cache=True, nogil=True, inline="always")
def _block(b: int, nblk: int, h: int) -> tuple[int, int]:
    """Rows [v0, v1) of block b of nblk."""
    return (b * h) // nblk, ((b + 1) * h) // nblk


# --------------------------------------------------------------------------------------------
# 1. validity and smoothing
# --------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True, parallel=True)
def prepare(
    depth: F32Array, lo: float, hi: float, smoothing: bool, nblk: int, dm: F32Array, z: F32Array
) -> bool:
    """The depth where valid (inside [lo, hi], lo > 0; NaN compares False), 0 elsewhere, into
    ``dm`` (so validity is dm > 0), and the map the law uses into ``z``; True if any value is
    NaN/inf.

    z = filter(Z M) / filter(M) with the 1-2-1 binomial filter (section III-A): the smoothed
    depth where a neighbour is valid, 1 where none is (finite and > 0 everywhere, so 1/Z stays
    finite); without ``smoothing`` z = Z at valid pixels, 1 elsewhere.
    """
    h, w = depth.shape
    lo32, hi32 = np.float32(lo), np.float32(hi)
    one, zero = np.float32(1.0), np.float32(0.0)
    bad = np.zeros(nblk, dtype=np.int64)
    for b in prange(nblk):
        v0, v1 = _block(b, nblk, h)
        nonfinite = 0
        for v in range(v0, v1):
            d, o = depth[v], dm[v]
            for u in range(w):
                x = d[u]
                o[u] = x if (x >= lo32) & (x <= hi32) else zero
                nonfinite += 0 if np.isfinite(x) else 1
            if not smoothing:
                zr = z[v]
                for u in range(w):
                    zr[u] = o[u] if o[u] > zero else one
        bad[b] = nonfinite
    if smoothing:
        smooth(dm, nblk, z)
    any_bad: bool = bad.sum() > 0
    return any_bad


@njit(cache=True, nogil=True, inline="always")
def _smooth_at(dm: F32Array, v: int, u: int) -> np.float32:
    """The normalised filter at one pixel, with bounds checks (image border)."""
    h, w = dm.shape
    c = dm[v, u]
    num = np.float32(0.0)
    den = np.float32(0.0)
    for i in range(-1, 2):
        if 0 <= v + i < h:
            ki = np.float32(0.5) if i == 0 else np.float32(0.25)
            for j in range(-1, 2):
                if 0 <= u + j < w and dm[v + i, u + j] > np.float32(0.0):
                    k = ki * (np.float32(0.5) if j == 0 else np.float32(0.25))
                    num += k * (dm[v + i, u + j] - c)
                    den += k
    return c + num / den if den > np.float32(0.0) else np.float32(1.0)


@njit(cache=True, nogil=True, parallel=True)
def smooth(dm: F32Array, nblk: int, z: F32Array) -> None:
    """filter(Z M) / filter(M) into ``z`` (1 where no neighbour is valid); ``dm`` = Z M, with
    M = dm > 0.

    Computed about the centre value, Zc + filter(M (Z - Zc)) / filter(M) (the same quotient),
    so that a constant region stays exactly constant (no rounding-made gradient) up to holes
    and the image border.
    """
    h, w = dm.shape
    q, hf, zero, one = np.float32(0.25), np.float32(0.5), np.float32(0.0), np.float32(1.0)
    for b in prange(nblk):
        v0, v1 = _block(b, nblk, h)
        for v in range(v0, v1):
            if v == 0 or v == h - 1 or w < 3:
                for u in range(w):
                    z[v, u] = _smooth_at(dm, v, u)
                continue
            d0, d1, d2 = dm[v - 1], dm[v], dm[v + 1]
            out = z[v]
            out[0] = _smooth_at(dm, v, 0)
            out[w - 1] = _smooth_at(dm, v, w - 1)
            for u in range(1, w - 1):
                c = d1[u]
                # M (Z - Zc) and M of the nine neighbours (M = 1 where dm > 0)
                a0, a1, a2 = d0[u - 1], d0[u], d0[u + 1]
                b0, b2 = d1[u - 1], d1[u + 1]
                c0, c1, c2 = d2[u - 1], d2[u], d2[u + 1]
                ma0, ma1, ma2 = a0 > zero, a1 > zero, a2 > zero
                mb0, mb1, mb2 = b0 > zero, c > zero, b2 > zero
                mc0, mc1, mc2 = c0 > zero, c1 > zero, c2 > zero
                ln = q * ((a0 - c if ma0 else zero) + (c0 - c if mc0 else zero))
                ln += hf * (b0 - c if mb0 else zero)
                cn = q * ((a1 - c if ma1 else zero) + (c1 - c if mc1 else zero))
                rn = q * ((a2 - c if ma2 else zero) + (c2 - c if mc2 else zero))
                rn += hf * (b2 - c if mb2 else zero)
                ld = q * ((one if ma0 else zero) + (one if mc0 else zero)) + (hf if mb0 else zero)
                cd = q * ((one if ma1 else zero) + (one if mc1 else zero)) + (hf if mb1 else zero)
                rd = q * ((one if ma2 else zero) + (one if mc2 else zero)) + (hf if mb2 else zero)
                num = q * (ln + rn) + hf * cn
                den = q * (ld + rd) + hf * cd
                out[u] = c + num / den if den > zero else one


# --------------------------------------------------------------------------------------------
# 2-3. gradient, support, error
# --------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True, inline="always")
def _gradient_row(
    z: F32Array, dm: F32Array, v: int, hx: float, hy: float, slope2: float,
    zx: F32Array, zy: F32Array, sup: F32Array,
) -> None:
    """Row ``v`` of the masked derivative of ``z``: zx = fx dZ/du, zy = fy dZ/dv and support
    (0/1) in the 1-D rows ``zx``, ``zy``, ``sup``; valid pixels are dm > 0. hx = fx / 2,
    hy = fy / 2; slope2 < 0: no slope test.

    For d/du the central pairs (u - 1, u + 1) of the three rows count if both ends are valid,
    with weights 1-2-1: zx = hx sum g_k p_k (Z_k(u+1) - Z_k(u-1)) / sum g_k p_k; likewise the
    three columns for d/dv. Support: valid, a pair in each direction, |grad Z|^2 <= slope2 Z^2.
    The outer ring has no pair across the border: no support (and 0 gradient).
    """
    h, w = z.shape
    zero = np.float32(0.0)
    if v == 0 or v == h - 1 or w < 3:
        for u in range(w):
            zx[u] = zero
            zy[u] = zero
            sup[u] = zero
        return
    hx32, hy32, s2 = np.float32(hx), np.float32(hy), np.float32(slope2)
    two, half, one = np.float32(2.0), np.float32(0.5), np.float32(1.0)
    use_slope = slope2 >= 0.0
    z0, z1, z2 = z[v - 1], z[v], z[v + 1]
    k0, k1, k2 = dm[v - 1], dm[v], dm[v + 1]
    for u in (0, w - 1):
        zx[u] = zero
        zy[u] = zero
        sup[u] = zero
    for u in range(1, w - 1):
        m0l, m0c, m0r = k0[u - 1] > zero, k0[u] > zero, k0[u + 1] > zero
        m1l, m1c, m1r = k1[u - 1] > zero, k1[u] > zero, k1[u + 1] > zero
        m2l, m2c, m2r = k2[u - 1] > zero, k2[u] > zero, k2[u + 1] > zero
        px0 = one if m0l & m0r else zero
        px1 = one if m1l & m1r else zero
        px2 = one if m2l & m2r else zero
        py0 = one if m0l & m2l else zero
        py1 = one if m0c & m2c else zero
        py2 = one if m0r & m2r else zero
        denx = px0 + two * px1 + px2
        deny = py0 + two * py1 + py2
        numx = px0 * (z0[u + 1] - z0[u - 1]) + two * px1 * (z1[u + 1] - z1[u - 1])
        numx += px2 * (z2[u + 1] - z2[u - 1])
        numy = py0 * (z2[u - 1] - z0[u - 1]) + two * py1 * (z2[u] - z0[u]) + py2 * (z2[u + 1] - z0[u + 1])
        gx = hx32 * numx / (denx + EPS)
        gy = hy32 * numy / (deny + EPS)
        zc = z1[u]
        ok = (denx > half) & (deny > half) & m1c
        if use_slope:
            ok &= gx * gx + gy * gy <= s2 * (zc * zc)
        zx[u] = gx
        zy[u] = gy
        sup[u] = one if ok else zero


@njit(cache=True, nogil=True, parallel=True)
def gradient(
    z: F32Array, dm: F32Array, fx: float, fy: float, slope2: float, nblk: int,
    zx: F32Array, zy: F32Array, sup: F32Array,
) -> None:
    """The masked derivative of a whole map (see :func:`_gradient_row`)."""
    h = z.shape[0]
    for b in prange(nblk):
        v0, v1 = _block(b, nblk, h)
        for v in range(v0, v1):
            _gradient_row(z, dm, v, 0.5 * fx, 0.5 * fy, slope2, zx[v], zy[v], sup[v])


@njit(cache=True, nogil=True)
def prepare_reference(
    depth: F32Array, lo: float, hi: float, smoothing: bool, gradient_too: bool, fx: float, fy: float,
    slope2: float, threads: int, dm: F32Array, z: F32Array, zx: F32Array, zy: F32Array,
    sup: F32Array,
) -> bool:
    """:func:`prepare` and (``gradient_too``) :func:`gradient` of the reference map in
    ``threads`` blocks; True if it holds NaN/inf."""
    nonfinite = prepare(depth, lo, hi, smoothing, threads, dm, z)
    if gradient_too:
        gradient(z, dm, fx, fy, slope2, threads, zx, zy, sup)
    return nonfinite


@intrinsic
def _bits(typingctx, x):  # type: ignore[no-untyped-def]
    """The IEEE bits of a float32 as a uint32 (a register bitcast)."""
    if x != types.float32:
        return None

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        return builder.bitcast(args[0], ir.IntType(32))

    return types.uint32(types.float32), codegen


@intrinsic
def _float(typingctx, k):  # type: ignore[no-untyped-def]
    """The float32 of IEEE bits given in the low 32 bits of an unsigned integer."""
    if not isinstance(k, types.Integer) or k.signed:  # type: ignore[attr-defined]
        return None

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        low = builder.trunc(args[0], ir.IntType(32)) if k.bitwidth > 32 else args[0]  # type: ignore[attr-defined]
        return builder.bitcast(low, ir.FloatType())

    return types.float32(k), codegen


@njit(cache=True, nogil=True, inline="always")
def _key(x: np.float32) -> np.uint32:
    """Order-preserving unsigned key of a float32 (negative values reversed below positive)."""
    bits: np.uint32 = _bits(x)  # type: ignore[call-arg]
    if bits >> np.uint32(31):
        return ~bits
    return bits | np.uint32(0x80000000)


@njit(cache=True, nogil=True, inline="always")
def _unkey(k: np.uint32) -> np.float32:
    return _float(k ^ np.uint32(0x80000000) if k >> np.uint32(31) else ~k)  # type: ignore[call-arg]


@njit(cache=True, nogil=True, parallel=True)
def error_pass(
    zc: F32Array, dmc: F32Array, zr: F32Array, dmr: F32Array, sup_r: F32Array,
    current_gradient: bool, need_sup_r: bool, fx: float, fy: float, slope2: float, nblk: int,
    zxc: F32Array, zyc: F32Array, err: F32Array, keys: np.ndarray, lanes: np.ndarray,
) -> tuple[int, int]:
    """Pixels used and e = Zc - Zr (eq. 1) into ``err`` (NaN where unused), the keys of the
    used errors packed into ``keys`` (uint32, h w) and counted in ``lanes`` (nblk, 4, 4096: the
    first radix level, top 12 bits); returns (pixels valid in both maps, pixels used).

    Used = valid in both maps (dm > 0), supported in the current map (its gradient, written to
    ``zxc``, ``zyc``, when ``current_gradient``) and in the reference (``sup_r``, when
    ``need_sup_r``).
    """
    h, w = zc.shape
    nan = np.float32(np.nan)
    half, zero = np.float32(0.5), np.float32(0.0)
    both = np.zeros(nblk, dtype=np.int64)
    used = np.zeros(nblk, dtype=np.int64)
    for b in prange(nblk):
        v0, v1 = _block(b, nblk, h)
        hl = lanes[b]
        hl[:] = 0
        sup = np.ones(w, dtype=np.float32)
        nb = 0
        nu = 0
        start = v0 * w  # each block packs from its first pixel; closed up below
        for v in range(v0, v1):
            if current_gradient:
                _gradient_row(zc, dmc, v, 0.5 * fx, 0.5 * fy, slope2, zxc[v], zyc[v], sup)
            a, ma, r, mb, sr, e = zc[v], dmc[v], zr[v], dmr[v], sup_r[v], err[v]
            for u in range(w):
                valid = (ma[u] > zero) & (mb[u] > zero)
                nb += 1 if valid else 0
                ok = valid & (sup[u] > half)
                if need_sup_r:
                    ok &= sr[u] > half
                e[u] = a[u] - r[u] if ok else nan
            for u in range(w):  # branch-free packing: write, advance if used
                x = e[u]
                k = _key(x)
                inc = 1 if x == x else 0
                keys[start + nu] = k
                nu += inc
                hl[u & 3, k >> _SHIFT1] += inc
        both[b] = nb
        used[b] = nu
    n = used[0]
    for b in range(1, nblk):
        start = _block(b, nblk, h)[0] * w
        keys[n : n + used[b]] = keys[start : start + used[b]]
        n += used[b]
    return int(both.sum()), int(n)


@njit(cache=True, nogil=True)
def current_pass(
    depth: F32Array, lo: float, hi: float, smoothing: bool, reject_non_finite: bool,
    zr: F32Array, dmr: F32Array, sup_r: F32Array, current_gradient: bool, need_sup_r: bool,
    fx: float, fy: float, slope2: float, threads: int,
    dm: F32Array, z: F32Array, zx: F32Array, zy: F32Array, err: F32Array,
    keys: np.ndarray, lanes: np.ndarray,
) -> tuple[bool, int, int]:
    """:func:`prepare` of the current map then :func:`error_pass` against the reference, in
    ``threads`` blocks: (holds NaN/inf, pixels valid in both maps, pixels used); nothing past
    the first if the map is refused for NaN/inf."""
    nonfinite = prepare(depth, lo, hi, smoothing, threads, dm, z)
    n_both, n = 0, 0
    if not (nonfinite and reject_non_finite):
        n_both, n = error_pass(
            z, dm, zr, dmr, sup_r, current_gradient, need_sup_r, fx, fy, slope2, threads,
            zx, zy, err, keys, lanes,
        )
    return nonfinite, n_both, n


# --------------------------------------------------------------------------------------------
# 4. median and MAD by radix selection
# --------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _rank_bins(hist: np.ndarray, k1: int, k2: int) -> tuple[int, int, int]:
    """Bins holding ranks k1 <= k2 and the count below the first."""
    c = 0
    b1 = -1
    below = 0
    for i in range(hist.size):
        nxt = c + hist[i]
        if b1 < 0 and nxt > k1:
            b1 = i
            below = c
        if nxt > k2:
            return b1, i, below
        c = nxt
    return b1, hist.size - 1, below


@njit(cache=True, nogil=True)
def _select_keys(keys: np.ndarray, n: int, r1: int, r2: int, shift: int) -> tuple[int, int]:
    """Keys of ranks r1 and r2 (= r1 or r1 + 1) among ``keys[:n]``, all equal above bit
    ``shift``: one level of 12 (then 8) bits at a time, each a histogram of the candidates and
    their compaction into ``keys[:m]``; a few candidates are sorted."""
    while True:
        if n <= _SORT_BELOW:
            s = np.sort(keys[:n])
            return int(s[r1]), int(s[r2])
        if shift > _SHIFT2:
            shift, nbins = _SHIFT2, _NB2
        else:
            shift, nbins = 0, _NB3
        lanes = np.zeros((4, nbins), dtype=np.int32)
        _histogram(keys, n, shift, nbins - 1, lanes)
        hist = lanes.sum(axis=0)
        b1, b2, below = _rank_bins(hist, r1, r2)
        mask = nbins - 1
        if shift == 0:  # the bins are the exact keys
            base = int(keys[0]) & ~mask
            return base | b1, base | b2
        if b1 != b2:  # r2 = r1 + 1 straddles two bins: last of the first, first of the second
            return _straddle(keys, n, shift, mask, b1, b2)
        m = 0
        for i in range(n):
            k = keys[i]
            keys[m] = k
            m += 1 if ((k >> shift) & mask) == b1 else 0
        n = m
        r1 -= below
        r2 -= below


@njit(cache=True, nogil=True)
def _histogram(keys: np.ndarray, n: int, shift: int, mask: int, lanes: np.ndarray) -> None:
    """Counts of the bins (key >> shift) & mask, in four interleaved lanes (a run of equal bins
    does not serialise on one counter)."""
    l0, l1, l2, l3 = lanes[0], lanes[1], lanes[2], lanes[3]
    n4 = n - n % 4
    for i in range(0, n4, 4):
        l0[(keys[i] >> shift) & mask] += 1
        l1[(keys[i + 1] >> shift) & mask] += 1
        l2[(keys[i + 2] >> shift) & mask] += 1
        l3[(keys[i + 3] >> shift) & mask] += 1
    for i in range(n4, n):
        l0[(keys[i] >> shift) & mask] += 1


@njit(cache=True, nogil=True)
def _straddle(keys: np.ndarray, n: int, shift: int, mask: int, b1: int, b2: int) -> tuple[int, int]:
    """Largest key of bin b1 and smallest of bin b2."""
    hi1 = 0
    lo2 = 0xFFFFFFFF
    for i in range(n):
        k = int(keys[i])
        bk = (k >> shift) & mask
        if bk == b1 and k > hi1:
            hi1 = k
        elif bk == b2 and k < lo2:
            lo2 = k
    return hi1, lo2


@njit(cache=True, nogil=True, inline="always")
def _dev_key(k: np.uint32, dev: bool, med32: np.float32) -> np.uint32:
    """``k``, or (``dev``) the key of |e - med| rounded to float32 for the error e keyed by k."""
    if dev:
        return _bits(np.float32(abs(_unkey(k) - med32))) | np.uint32(0x80000000)  # type: ignore[call-arg]
    return k


@njit(cache=True, nogil=True)
def _median_keys(
    keys: np.ndarray, n: int, hist: np.ndarray, cand: np.ndarray, dev: bool, med32: np.float32
) -> float:
    """Exact median of the float32 values keyed in ``keys[:n]`` (or, with ``dev``, of their
    |e - med32|), given ``hist``, the counts of the top 12 bits of those keys; ``cand`` is
    scratch. Only the bin holding the middle ranks is copied out (usually a small share)."""
    k1, k2 = (n - 1) // 2, n // 2
    b1, b2, below = _rank_bins(hist, k1, k2)
    if b1 != b2:  # the two middle ranks straddle two bins: last of the first, first of the second
        hi1 = 0
        lo2 = 0xFFFFFFFF
        for i in range(n):
            k = int(_dev_key(keys[i], dev, med32))
            bk = k >> _SHIFT1
            if bk == b1 and k > hi1:
                hi1 = k
            elif bk == b2 and k < lo2:
                lo2 = k
        ka, kb = int(hi1), int(lo2)
    else:
        m = 0
        for i in range(n):
            kd = _dev_key(keys[i], dev, med32)
            if (kd >> _SHIFT1) == b1:
                cand[m] = kd
                m += 1
        ka, kb = _select_keys(cand, m, k1 - below, k2 - below, _SHIFT1)
    return 0.5 * (np.float64(_unkey(np.uint32(ka))) + np.float64(_unkey(np.uint32(kb))))


@njit(cache=True, nogil=True)
def median_mad(keys: np.ndarray, n: int, lanes: np.ndarray, cand: np.ndarray) -> tuple[float, float]:
    """(median of e, median of |e - median|) of the n errors keyed in ``keys[:n]`` with their
    first-level counts ``lanes`` (from :func:`error_pass`): exact, the mean of the two middle
    order statistics of the float32 values; |e - med| is rounded to float32. ``cand`` (uint32,
    >= n) is scratch."""
    zero = np.float32(0.0)
    med = _median_keys(keys, n, lanes.sum(axis=0).sum(axis=0), cand, False, zero)
    med32 = np.float32(med)
    dev = np.zeros((4, _NB1), dtype=np.int32)
    n4 = n - n % 4
    for i in range(0, n4, 4):  # four interleaved counters: runs of one bin do not serialise
        dev[0, _dev_key(keys[i], True, med32) >> _SHIFT1] += 1
        dev[1, _dev_key(keys[i + 1], True, med32) >> _SHIFT1] += 1
        dev[2, _dev_key(keys[i + 2], True, med32) >> _SHIFT1] += 1
        dev[3, _dev_key(keys[i + 3], True, med32) >> _SHIFT1] += 1
    for i in range(n4, n):
        dev[0, _dev_key(keys[i], True, med32) >> _SHIFT1] += 1
    return med, _median_keys(keys, n, dev.sum(axis=0), cand, True, med32)


# --------------------------------------------------------------------------------------------
# 5. weights and normal equations
# --------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True, parallel=True, fastmath=_SUM_MATH)
def normal_equations(
    err: F32Array, med: float, inv_c_sigma2: float,
    za: F32Array, zxa: F32Array, zya: F32Array,
    zb: F32Array, zxb: F32Array, zyb: F32Array, ca: float, cb: float,
    xs: F32Array, ys: F32Array, nblk: int, weights: F32Array,
) -> np.ndarray:
    """Tukey weights into ``weights`` (NaN where e is NaN) and the GRAM_SLOTS accumulators.

    w = max(1 - ((e - med) / (c sigma))^2, 0)^2 (eq. 13). The interaction rows are taken at
    Z = ca Za + cb Zb (and likewise the gradients): (1, 0) the current or desired map, (1/2,
    1/2) their mean. Per pixel, with n = w (Z_x / Z, Z_y / Z, -1 - x Z_x / Z - y Z_y / Z) and
    P = Z (x, y, 1): w L_Z = [n, P x n] (eq. 7-10), row 7 = w e; the 28 products of the upper
    triangle of their Gram matrix are summed in float64, then the rejected (w = 0) and
    down-weighted (w < DOWNWEIGHT_LEVEL) used pixels. xs (w,) and ys (h,) are the normalised coordinates.
    """
    h, w = err.shape
    part = np.zeros((nblk, GRAM_SLOTS))
    nan = np.float32(np.nan)
    for b in prange(nblk):
        v0, v1 = _block(b, nblk, h)
        a00 = a01 = a02 = a03 = a04 = a05 = a06 = 0.0
        a11 = a12 = a13 = a14 = a15 = a16 = 0.0
        a22 = a23 = a24 = a25 = a26 = 0.0
        a33 = a34 = a35 = a36 = 0.0
        a44 = a45 = a46 = 0.0
        a55 = a56 = 0.0
        a66 = 0.0
        rejected = 0
        down = 0
        for v in range(v0, v1):
            y = np.float64(ys[v])
            e_row, w_row = err[v], weights[v]
            z_a, x_a, y_a, z_b, x_b, y_b = za[v], zxa[v], zya[v], zb[v], zxb[v], zyb[v]
            for u in range(w):
                e = np.float64(e_row[u])
                used = e == e
                d = e - med
                t = 1.0 - d * d * inv_c_sigma2
                wt = t * t if (t > 0.0) & used else 0.0
                w_row[u] = np.float32(wt) if used else nan
                rejected += 1 if used & (wt == 0.0) else 0
                down += 1 if used & (wt < DOWNWEIGHT_LEVEL) else 0
                we = wt * e if used else 0.0
                z = ca * np.float64(z_a[u]) + cb * np.float64(z_b[u])
                gx = ca * np.float64(x_a[u]) + cb * np.float64(x_b[u])
                gy = ca * np.float64(y_a[u]) + cb * np.float64(y_b[u])
                x = np.float64(xs[u])
                iz = wt / z
                r0 = gx * iz
                r1 = gy * iz
                r2 = -(x * r0 + y * r1 + wt)
                r3 = z * (y * r2 - r1)
                r4 = z * (r0 - x * r2)
                r5 = z * (x * r1 - y * r0)
                a00 += r0 * r0
                a01 += r0 * r1
                a02 += r0 * r2
                a03 += r0 * r3
                a04 += r0 * r4
                a05 += r0 * r5
                a06 += r0 * we
                a11 += r1 * r1
                a12 += r1 * r2
                a13 += r1 * r3
                a14 += r1 * r4
                a15 += r1 * r5
                a16 += r1 * we
                a22 += r2 * r2
                a23 += r2 * r3
                a24 += r2 * r4
                a25 += r2 * r5
                a26 += r2 * we
                a33 += r3 * r3
                a34 += r3 * r4
                a35 += r3 * r5
                a36 += r3 * we
                a44 += r4 * r4
                a45 += r4 * r5
                a46 += r4 * we
                a55 += r5 * r5
                a56 += r5 * we
                a66 += we * we
        p = part[b]
        p[0], p[1], p[2], p[3], p[4], p[5], p[6] = a00, a01, a02, a03, a04, a05, a06
        p[7], p[8], p[9], p[10], p[11], p[12] = a11, a12, a13, a14, a15, a16
        p[13], p[14], p[15], p[16], p[17] = a22, a23, a24, a25, a26
        p[18], p[19], p[20], p[21] = a33, a34, a35, a36
        p[22], p[23], p[24] = a44, a45, a46
        p[25], p[26] = a55, a56
        p[27] = a66
        p[28] = rejected
        p[29] = down
    total: NDArray[np.float64] = part.sum(axis=0)
    return total


@njit(cache=True, nogil=True)
def robust_normal_equations(
    keys: np.ndarray, n: int, lanes: np.ndarray, cand: np.ndarray,
    tukey_c: float, mad_to_sigma: float, min_scale: float, err: F32Array,
    za: F32Array, zxa: F32Array, zya: F32Array,
    zb: F32Array, zxb: F32Array, zyb: F32Array, ca: float, cb: float,
    xs: F32Array, ys: F32Array, threads: int, weights: F32Array,
) -> tuple[float, float, np.ndarray]:
    """:func:`median_mad`, Tukey's scale sigma = max(mad_to_sigma MAD, min_scale, 1e-12) and
    :func:`normal_equations` in ``threads`` blocks: (median, sigma, accumulators). (The
    1e-12 m floor only matters with min_scale = 0 and MAD = 0: it gives the sigma -> 0 limit,
    weight 1 at the median and 0 elsewhere, without dividing by zero.)"""
    med, mad = median_mad(keys, n, lanes, cand)
    sigma = max(mad_to_sigma * mad, min_scale, 1e-12)
    inv = 1.0 / (tukey_c * sigma) ** 2
    acc = normal_equations(err, med, inv, za, zxa, zya, zb, zxb, zyb, ca, cb, xs, ys, threads, weights)
    return med, sigma, acc


def _symmetric_index() -> np.ndarray:
    idx = np.empty((7, 7), dtype=np.intp)
    k = 0
    for i in range(7):
        for j in range(i, 7):
            idx[i, j] = idx[j, i] = k
            k += 1
    return idx


_SYMMETRIC = _symmetric_index()


def gram_matrix(acc: NDArray[np.float64]) -> NDArray[np.float64]:
    """The symmetric 7 x 7 matrix of the 28 upper-triangle sums of :func:`normal_equations`."""
    gram: NDArray[np.float64] = acc[_SYMMETRIC]
    return gram
