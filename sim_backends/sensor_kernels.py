"""Compiled kernels of the depth-sensor models (:mod:`depthservo.sim_backends.sensor_models`).

The models of that module, step by step as its docstring gives them, fused into a few passes over
the image and compiled by numba (``cache=True``: the machine code is kept in ``__pycache__``;
``nogil=True``: a camera measuring in one thread does not hold up the others;
``error_model="numpy"``: a division by zero gives inf as in numpy, so that the row loops
vectorise). Every formula and every float32 operation is the one of the reference implementation
(:meth:`~depthservo.sim_backends.sensor_models.KinectNoise.apply_reference`,
:meth:`~depthservo.sim_backends.sensor_models.ToFNoise.measure_reference`): with the random terms
off both give the same image; with them on, the Kinect's same statistics from another random
stream, the time-of-flight camera's same frame (tests/unit/test_sensor_kernels.py).

Kinect v1, two passes plus the random fields:

1. :func:`kinect_geometry`: the projector's scan-line shadow per row (the suffix minimum of
   u - D(u) is a running minimum from the right; along a row where u - D(u) grows it is the next
   pixel's value, so only the stretches after a drop are scanned pixel by pixel), short runs
   filled; then per row, vectorised, the incidence angle from the one-sided depth differences of
   smaller magnitude, the missing data (range, grazing angle, shadow, dark surface, margins), the
   depth edges (4-neighbour jump in inverse depth, clamped at the borders), theta / (pi/2 - theta)
   from a table, and the list of the pixels on or next to an edge;
2. :func:`correlated_field`: white N(0, 1) noise from 16-bit draws through the inverse-CDF table,
   filtered by a separable kernel (``cv2.BORDER_REFLECT`` borders): the disparity noise and the
   coarse grids of the smooth drop-out fields;
3. :func:`kinect_measure`: per row, vectorised, the disparity noise, the quantisation to levels
   and the output units of every pixel; then the pixels of the list again, one by one (lateral
   jitter, mixed pixels, losses along edges), and the blotches on dark surfaces, whose smooth
   fields are sampled bilinearly from their coarse grids as ``cv2.resize`` upsamples them.

Random numbers: one 64-bit seed per frame from the camera's generator; every draw is computed
from it by a counter-based generator (:func:`draw64`, SplitMix64: stream s has the key
draw64(seed, s), and its draw i is draw64(key, i)), indexed by the pixel (or the row and the group
of four pixels of a field), so that a frame depends on its seed only, whatever the order of the
loops, and no array of draws is made beforehand. Gaussians come from the inverse-CDF table of
:class:`~depthservo.sim_backends.sensor_models.FastRandom` indexed by 16-bit parts of the draws.
The time-of-flight kernels read the reference's own draws (uniform coverages of the flying
pixels, then Gaussian noise, from the camera's generator): the same frame for the same seed.

Time of flight, :func:`tof_geometry` (amplitude, flying-pixel edges) and :func:`tof_measure`
(flying pixels, wiggling from a table of one period, amplitude-dependent noise, wrap-around);
multipath stays with the reference implementation.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

F32 = NDArray[np.float32]
U8 = NDArray[np.uint8]
U16 = NDArray[np.uint16]
I32 = NDArray[np.int32]
U64 = NDArray[np.uint64]


# ------------------------------------------------------------------------------------------------
# Shared pieces
# ------------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True, error_model="numpy")
def _smaller(back: np.float32, fwd: np.float32) -> np.float32:
    return fwd if abs(fwd) < abs(back) else back


@njit(cache=True, nogil=True, error_model="numpy")
def _incidence_row(
    z: F32,
    v: int,
    x: F32,
    y: np.float32,
    ray: F32,
    fx: np.float32,
    fy: np.float32,
    du: F32,
    dv: F32,
    out: F32,
) -> None:
    """cos of the incidence angle along row v (``incidence_cos(robust=True)``; 0 without depth).

    ``x``: the normalised x of the columns, ``y`` the row's, ``ray`` the row's ray norms; ``du``
    and ``dv`` scratch rows. The differences are the one-sided ones of smaller magnitude.
    """
    h, w = z.shape
    zr = z[v]
    for u in range(1, w - 1):
        du[u] = _smaller(zr[u] - zr[u - 1], zr[u + 1] - zr[u])
    du[0] = zr[1] - zr[0]
    du[w - 1] = zr[w - 1] - zr[w - 2]
    if v == 0 or v == h - 1:
        a, b = (z[0], z[1]) if v == 0 else (z[h - 2], z[h - 1])
        for u in range(w):
            dv[u] = b[u] - a[u]
    else:
        up, dn = z[v - 1], z[v + 1]
        for u in range(w):
            dv[u] = _smaller(zr[u] - up[u], dn[u] - zr[u])
    zero = np.float32(0.0)
    for u in range(w):
        zz = zr[u]
        gu = du[u] * fx
        gv = dv[u] * fy
        nz = gu * x[u] + gv * y + zz
        norm = np.sqrt(gu * gu + gv * gv + nz * nz) * ray[u]
        c = zz / norm
        out[u] = c if ((norm > 0) & (zz > 0)) else zero


@njit(cache=True, nogil=True, error_model="numpy")
def _rint(x: np.float32) -> np.float32:
    return np.float32(np.rint(x))


@njit(cache=True, nogil=True, error_model="numpy")
def _reflect(i: int, n: int) -> int:
    """Index i of a row of n reflected as ``cv2.BORDER_REFLECT`` (fedcba|abcdefgh|hgfedcb), as often
    as needed (OpenCV's ``borderInterpolate``)."""
    if n == 1:
        return 0
    while i < 0 or i >= n:
        i = -i - 1 if i < 0 else 2 * n - 1 - i
    return i


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_U16 = np.uint64(0xFFFF)

#: the random streams of a Kinect frame: draw64(seed, stream) is the stream's key
NOISE, EDGE_FIELD, BLOB_FIELD, LATERAL, MIXED, HOLES = 1, 2, 3, 4, 5, 6


@njit(cache=True, nogil=True, error_model="numpy")
def draw64(key: np.uint64, i: int) -> np.uint64:
    """Draw ``i`` of the random stream ``key``: SplitMix64 at counter i (Steele, Lea & Flood,
    "Fast splittable pseudorandom number generators", OOPSLA 2014), a counter-based generator:
    any draw is computed on its own, so that a pixel's draws depend on the frame's seed and the
    pixel only (not on the order of the loops), and the loops vectorise."""
    x = key + np.uint64(i) * _GOLDEN
    x = (x ^ (x >> np.uint64(30))) * _M1
    x = (x ^ (x >> np.uint64(27))) * _M2
    return x ^ (x >> np.uint64(31))


@njit(cache=True, nogil=True, error_model="numpy")
def _u16(x: np.uint64, j: int) -> int:
    """The j-th 16-bit part (0-3) of the draw ``x``."""
    return int((x >> np.uint64(16 * j)) & _U16)


@njit(cache=True, nogil=True, error_model="numpy")
def _filtered_row(
    key: np.uint64, lut: F32, v: int, w: int, ku: F32, draws: U64, parts: U16, row: F32, out: F32
) -> None:
    """Row v of the white noise of the stream ``key`` filtered by ``ku`` (``correlated_field``) into
    ``out``; scratch: ``draws`` ceil(w / 4) draws and ``parts`` their 16-bit parts (a view, lowest
    first: little-endian), ``row`` w + 2 r values."""
    ru = ku.shape[0] // 2
    nq = draws.shape[0]
    base = v * nq
    for q in range(nq):
        draws[q] = draw64(key, base + q)
    for u in range(w):  # the look-up on its own: a gather keeps a loop from vectorising
        row[ru + u] = lut[parts[u]]
    for i in range(ru):
        row[ru - 1 - i] = row[ru + _reflect(-1 - i, w)]
        row[ru + w + i] = row[ru + _reflect(w + i, w)]
    k0 = ku[0]
    for u in range(w):
        out[u] = k0 * row[u]
    for i in range(1, 2 * ru + 1):
        k = ku[i]
        for u in range(w):
            out[u] += k * row[u + i]


@njit(cache=True, nogil=True, error_model="numpy")
def _field_row(
    key: np.uint64,
    lut: F32,
    h: int,
    w: int,
    ku: F32,
    kv: F32,
    ring: F32,
    draws: U64,
    parts: U16,
    row: F32,
    done: int,
    v: int,
    out: F32,
) -> int:
    """Row v of the field of :func:`correlated_field` into ``out``; the rows filtered along
    themselves so far: ``done`` before, returned after (the last 2 rv + 1 in ``ring``). Rows are
    asked for in increasing order; rows skipped that no later row needs are not computed."""
    rv = kv.shape[0] // 2
    nring = 2 * rv + 1
    done = max(done, v - rv)
    last = min(v + rv, h - 1)
    while done <= last:
        _filtered_row(key, lut, done, w, ku, draws, parts, row, ring[done % nring])
        done += 1
    src = ring[_reflect(v - rv, h) % nring]
    k0 = kv[0]
    for u in range(w):
        out[u] = k0 * src[u]
    for j in range(1, nring):
        k = kv[j]
        src = ring[_reflect(v + j - rv, h) % nring]
        for u in range(w):
            out[u] += k * src[u]
    return done


@njit(cache=True, nogil=True, error_model="numpy")
def _field_buffers(w: int, ku: F32, kv: F32) -> tuple[F32, U64, U16, F32]:
    """Scratch of :func:`_field_row`: (ring, draws, parts of the draws, row)."""
    draws = np.empty((w + 3) // 4, dtype=np.uint64)
    ring = np.empty((kv.shape[0], w), dtype=np.float32)
    return ring, draws, draws.view(np.uint16), np.empty(w + ku.shape[0] - 1, dtype=np.float32)


@njit(cache=True, nogil=True, error_model="numpy")
def correlated_field(seed: np.uint64, stream: int, lut: F32, h: int, w: int, ku: F32, kv: F32) -> F32:
    """Unit Gaussian field (h, w): white noise filtered by ``ku`` along rows and ``kv`` along
    columns, borders reflected as ``cv2.BORDER_REFLECT`` (``correlated_normal``).

    The white noise of row v, pixel u is ``lut[d]``, d the (u % 4)-th 16-bit part (lowest first)
    of draw v ceil(w / 4) + u // 4 of the stream ``draw64(seed, stream)`` (``lut``: the inverse-CDF
    table of :class:`~depthservo.sim_backends.sensor_models.FastRandom`). One pass: each row is
    drawn, filtered along itself into a ring of 2 rv + 1 rows, and the output row is the column
    filter over the ring (:func:`_field_row`).
    """
    key = draw64(seed, stream)
    ring, draws, parts, row = _field_buffers(w, ku, kv)
    out = np.empty((h, w), dtype=np.float32)
    done = 0
    for v in range(h):
        done = _field_row(key, lut, h, w, ku, kv, ring, draws, parts, row, done, v, out[v])
    return out


# ------------------------------------------------------------------------------------------------
# Kinect v1
# ------------------------------------------------------------------------------------------------

_BLOCK = 8
_ALL_ONES = np.uint64(0x0101010101010101)


@njit(cache=True, nogil=True, error_model="numpy")
def _occlusion_scan(xp: F32, mono: U8, mark: U8) -> bool:
    """``mark[i] = 1`` where xp[i] > min(xp[i + 1:]) + 1e-3 (``scanline_occlusion``); any marked?

    The running minimum from the right is the only sequential part. Where it equals the pixel just
    scanned and xp grows pixel to pixel across a block of 8, the block has no marks and the
    minimum becomes its first value: such blocks (``mono``, computed vectorised, a byte per pixel
    read 8 at a time) are skipped. ``mono`` holds at least ``len(xp)`` bytes, a multiple of 8.
    """
    n = xp.shape[0]
    eps = np.float32(1e-3)
    for i in range(n - 1):
        mono[i] = 1 if xp[i] <= xp[i + 1] else 0
    words = mono.view(np.uint64)
    nb = (n - 1) // _BLOCK
    any_mark = False
    nxt = np.float32(np.inf)
    i = n - 1
    while i >= 0:
        if (i + 1) % _BLOCK == 0:
            b = (i + 1) // _BLOCK - 1
            if b < nb and words[b] == _ALL_ONES and nxt == xp[i + 1]:
                nxt = xp[b * _BLOCK]
                i = b * _BLOCK - 1
                continue
        x = xp[i]
        if x > nxt + eps:
            mark[i] = 1
            any_mark = True
        if x < nxt:
            nxt = x
        i -= 1
    return any_mark


@njit(cache=True, nogil=True, error_model="numpy")
def _shadow_row(zr: F32, disparity: float, xp: F32, mono: U8, mark: U8, out: U8) -> bool:
    """OR into ``out`` the pixels of row ``zr`` hidden from x = b (disparity D = fx b in px m);
    any of them?"""
    w = zr.shape[0]
    dabs = np.float32(abs(disparity))
    inf = np.float32(np.inf)
    mark[:] = 0
    if disparity > 0:
        for u in range(w):
            zz = zr[u]
            x = np.float32(u) - dabs / zz
            xp[u] = x if zz > 0 else inf
        if _occlusion_scan(xp, mono, mark):
            for u in range(w):
                out[u] |= mark[u]
            return True
        return False
    # the mirror test (pixels u' < u with u' + |D(u')| > u + |D(u)|): negated and scanned from the
    # left (buffer index i = w - 1 - u)
    for i in range(w):
        zz = zr[w - 1 - i]
        x = -(np.float32(w - 1 - i) + dabs / zz)
        xp[i] = x if zz > 0 else inf
    if _occlusion_scan(xp, mono, mark):
        for u in range(w):
            out[u] |= mark[w - 1 - u]
        return True
    return False


@njit(cache=True, nogil=True, error_model="numpy")
def _fill_short_runs(row: U8, w: int, max_len: int) -> None:
    """Clear the runs of ones of at most ``max_len`` pixels among the first ``w`` of ``row``
    (``_drop_short_runs``); ``row`` is padded with zeros to a multiple of 8 bytes, read 8 at a time."""
    words = row.view(np.uint64)
    u = 0
    while u < w:
        if u % _BLOCK == 0 and words[u // _BLOCK] == 0:
            u += _BLOCK
            continue
        if row[u] == 0:
            u += 1
            continue
        start = u
        while u < w and row[u] != 0:
            u += 1
        if u - start <= max_len:
            row[start:u] = 0


@njit(cache=True, nogil=True, error_model="numpy")
def kinect_geometry(
    z: F32,
    x: F32,
    y: F32,
    ray_norm: F32,
    fx: float,
    fy: float,
    min_range: float,
    max_range: float,
    cos_max: float,
    edge_jump_w: float,
    reflectivity: F32,
    min_reflectivity: float,
    border: tuple[int, int, int, int],
    shadow_disparity: float,
    registration_disparity: float,
    max_run: int,
    ratio_lut: F32,
) -> tuple[F32, F32, U8, I32, F32, int]:
    """Pass 1 of the Kinect model (module doc): (zm, inverse depth, edge, near, ratio, n_edge).

    ``x`` (w,) and ``y`` (h,): the normalised coordinates of the columns and rows; ``zm``: the
    exact depth, 0 where there is no measurement before the random losses (module doc of the
    models, steps 1-2); the inverse depth 1/z of the exact map (0 where nothing); ``edge`` 1 on a
    depth edge of the exact map, ``near`` the flat indices v w + u of the pixels on or next to one
    (4-neighbourhood), in row-major order; ``ratio``
    theta / (pi/2 - theta) of the incidence angle (clipped at ``max_incidence_deg`` by the table);
    ``n_edge`` the number of edge pixels. ``reflectivity`` of shape (0, 0): none given.
    ``shadow_disparity`` fx (b_p - b_r), ``registration_disparity`` -fx b_r (0: no test).
    """
    h, w = z.shape
    zmin, zmax = np.float32(min_range), np.float32(max_range)
    cmax, thr = np.float32(cos_max), np.float32(edge_jump_w)
    ffx, ffy = np.float32(fx), np.float32(fy)
    rmin = np.float32(min_reflectivity)
    has_refl = reflectivity.shape[0] == h and reflectivity.shape[1] == w
    left, right, top, bottom = border
    lut_max = np.float32(ratio_lut.shape[0] - 1)
    one, zero = np.float32(1.0), np.float32(0.0)
    inv = np.empty((h, w), dtype=np.float32)
    for v in range(h):
        zr, ir = z[v], inv[v]
        for u in range(w):
            zz = zr[u]
            q = one / zz
            ir[u] = q if zz > 0 else zero
    zm = np.empty((h, w), dtype=np.float32)
    ratio = np.empty((h, w), dtype=np.float32)
    edge = np.empty((h, w), dtype=np.uint8)
    gone_pad = np.zeros(w + _BLOCK - w % _BLOCK, dtype=np.uint8)
    gone = gone_pad[:w]
    xp = np.empty(w, dtype=np.float32)
    mono = np.zeros(w + 2 * _BLOCK - w % _BLOCK, dtype=np.uint8)
    mark = np.empty(w, dtype=np.uint8)
    du = np.empty(w, dtype=np.float32)
    dv = np.empty(w, dtype=np.float32)
    cos = np.empty(w, dtype=np.float32)
    idx = np.empty(w, dtype=np.int32)
    for v in range(h):
        zr = z[v]
        # missing for geometric reasons: shadows (short runs filled), dark surfaces, margins
        gone[:] = 0
        shadowed = False
        if shadow_disparity != 0.0:
            shadowed |= _shadow_row(zr, shadow_disparity, xp, mono, mark, gone)
        if registration_disparity != 0.0:
            shadowed |= _shadow_row(zr, registration_disparity, xp, mono, mark, gone)
        if max_run > 0 and shadowed:
            _fill_short_runs(gone_pad, w, max_run)
        if has_refl:
            pr = reflectivity[v]
            for u in range(w):
                gone[u] |= 1 if pr[u] < rmin else 0
        if v < top or v >= h - bottom:
            gone[:] = 1
        gone[:left] = 1
        gone[w - right :] = 1
        _incidence_row(z, v, x, y[v], ray_norm[v], ffx, ffy, du, dv, cos)
        zmr, rr = zm[v], ratio[v]
        for u in range(w):
            c = cos[u]
            zz = zr[u]
            out = (zz < zmin) | (zz > zmax) | (c < cmax) | (gone[u] != 0)
            zmr[u] = zero if out else zz
            idx[u] = np.int32(min(max(c, zero), one) * lut_max)
        for u in range(w):  # the look-up on its own: a gather keeps a loop from vectorising
            rr[u] = ratio_lut[idx[u]]
        # depth edges: a 4-neighbour (clamped at the borders: no jump) more than thr away in 1/z
        ir, iu, id_, er = inv[v], inv[max(v - 1, 0)], inv[min(v + 1, h - 1)], edge[v]
        for u in range(1, w - 1):
            iw = ir[u]
            jump = max(max(abs(iw - iu[u]), abs(id_[u] - iw)), max(abs(iw - ir[u - 1]), abs(ir[u + 1] - iw)))
            er[u] = np.uint8((jump > thr) & (zr[u] > 0))
        for u in (0, w - 1):
            iw = ir[u]
            ul, ur = max(u - 1, 0), min(u + 1, w - 1)
            jump = max(max(abs(iw - iu[u]), abs(id_[u] - iw)), max(abs(iw - ir[ul]), abs(ir[ur] - iw)))
            er[u] = np.uint8((jump > thr) & (zr[u] > 0))
    # the pixels on or next to an edge, row-major (a row at a time, read 8 bytes at a time,
    # appended without branches), and the number of edge pixels
    near = np.empty(h * w, dtype=np.int32)
    n_near = 0
    n_edge = 0
    nr = np.zeros(w + _BLOCK - w % _BLOCK, dtype=np.uint8)
    words = nr.view(np.uint64)
    for v in range(h):
        er, eu, ed = edge[v], edge[max(v - 1, 0)], edge[min(v + 1, h - 1)]
        for u in range(1, w - 1):
            nr[u] = er[u] | eu[u] | ed[u] | er[u - 1] | er[u + 1]
        for u in (0, w - 1):
            nr[u] = er[u] | eu[u] | ed[u] | er[max(u - 1, 0)] | er[min(u + 1, w - 1)]
        for b in range(words.shape[0]):
            if words[b] != 0:
                for u in range(b * _BLOCK, min((b + 1) * _BLOCK, w)):
                    p = v * w + u
                    near[n_near] = p
                    n_near += nr[u]
                    n_edge += er[u]
    return zm, inv, edge, near[:n_near], ratio, n_edge


@njit(cache=True, nogil=True, error_model="numpy")
def _across_edge(inv: F32, v: int, u: int) -> np.float32:
    """Inverse depth of the 4-neighbour across the largest jump (``KinectNoise.across_edge``)."""
    h, w = inv.shape
    own = inv[v, u]
    best = np.float32(0.0)
    out = own
    for k in range(4):
        vv, uu = v, u
        if k == 0:
            uu = min(u + 1, w - 1)
        elif k == 1:
            uu = max(u - 1, 0)
        elif k == 2:
            vv = min(v + 1, h - 1)
        else:
            vv = max(v - 1, 0)
        nb = inv[vv, uu]
        diff = abs(nb - own)
        if diff > best:
            best = diff
            out = nb
    return np.float32(out)


@njit(cache=True, nogil=True, error_model="numpy")
def sample_field(grid: F32, step: int, v: int, u: int) -> np.float32:
    """Pixel (v, u) of ``grid`` upsampled ``step`` times by bilinear interpolation.

    The sampling of ``cv2.resize(..., INTER_LINEAR)``: source coordinate (d + 0.5) / step - 0.5,
    clamped to the grid (``smooth_normal``); step 1: the grid itself.
    """
    if step == 1:
        return np.float32(grid[v, u])
    gh, gw = grid.shape
    inv = 1.0 / step
    sy = (v + 0.5) * inv - 0.5
    sx = (u + 0.5) * inv - 0.5
    y0 = math.floor(sy)
    x0 = math.floor(sx)
    fy = sy - y0
    fx = sx - x0
    if y0 < 0:
        y0, fy = 0, 0.0
    if y0 >= gh - 1:
        y0, fy = gh - 1, 0.0
    if x0 < 0:
        x0, fx = 0, 0.0
    if x0 >= gw - 1:
        x0, fx = gw - 1, 0.0
    y1 = min(y0 + 1, gh - 1)
    x1 = min(x0 + 1, gw - 1)
    top = (1.0 - fx) * grid[y0, x0] + fx * grid[y0, x1]
    bot = (1.0 - fx) * grid[y1, x0] + fx * grid[y1, x1]
    return np.float32((1.0 - fy) * top + fy * bot)


@njit(cache=True, nogil=True, error_model="numpy")
def _measure_px(
    zz: np.float32,
    wv: np.float32,
    iz: np.float32,
    sig: np.float32,
    r: np.float32,
    n: np.float32,
    c_axial: np.float32,
    do_q: bool,
    qs: np.float32,
    qb: np.float32,
    unit: np.float32,
) -> np.float32:
    """Noise, levels and units of one pixel (``measure_inverse``): ``zz`` its depth (0: none),
    ``wv`` its inverse depth before the noise, ``iz`` = 1 / zz, ``sig`` sigma_w(z), ``r`` its
    incidence ratio, ``n`` the unit noise. The grazing term c r^2 / (z^2 sqrt z) is computed as
    c r^2 iz^2 sqrt(iz) (a noise amplitude: a few ulps do not matter); the levels and the depth
    are the reference's float32 operations."""
    zero = np.float32(0.0)
    s = sig + c_axial * r * r * (iz * iz * np.sqrt(iz))
    wv = wv + s * n
    if do_q:
        wv = _rint((wv - qb) / qs) * qs + qb
    o = np.float32(1.0) / wv
    o = o if ((zz > 0) & (wv > 0)) else zero
    if unit > 0:
        o = _rint(o / unit) * unit
    return o


@njit(cache=True, nogil=True, error_model="numpy")
def _sigma_index(zz: np.float32, n: int) -> int:
    """Index of sigma_w(z) in its table of 1 cm steps (``measure_inverse``)."""
    index = int(np.int32(zz * np.float32(100.0)))
    return min(max(index, 0), n - 1)


@njit(cache=True, nogil=True, error_model="numpy")
def kinect_measure(
    zm: F32,
    inv: F32,
    edge: U8,
    near: I32,
    ratio: F32,
    noise_kernels: tuple[F32, F32],
    sig_lut: F32,
    normal_lut: F32,
    seed: np.uint64,
    lateral: tuple[float, float, float],
    mixed_threshold: int,
    axial_angle_coeff: float,
    quantise: tuple[bool, float, float],
    depth_unit_m: float,
    edge_kernel: F32,
    edge_field: F32,
    edge_step: int,
    edge_threshold: float,
    blob_field: F32,
    blob_step: int,
    blob_mode: int,
    blob_params: tuple[float, float, float, float, float],
    reflectivity: F32,
    n_holes: int,
) -> F32:
    """Pass 2 of the Kinect model (module doc): the measured depth, a row at a time.

    The disparity noise, a unit correlated field (:func:`correlated_field`, stream :data:`NOISE`,
    ``noise_kernels`` = (along rows, along columns)), is made row by row as it is used. Every pixel
    of the row as if it had no edge nearby (vectorised), then the row's pixels on or next to an
    edge (``near``: their flat indices, row-major) one by one: ``lateral`` = (lateral_px,
    lateral_angle_coeff, scale) (lateral_px 0: off); an edge pixel mixes when a 16-bit draw is
    below ``mixed_threshold`` (0: off), a second one giving the weight; losses along edges where
    the smooth field of stream :data:`EDGE_FIELD` exceeds ``edge_threshold``: the field made row
    by row with ``edge_kernel`` where the row has such pixels, or (``edge_kernel`` empty) sampled
    from its coarse grid ``edge_field`` (step ``edge_step``; shape (0, 0): no losses);
    ``quantise`` = (on, step, offset). ``blob_mode`` 0: no blotches, 1: a fixed threshold, 2: dark
    surfaces (``blob_params`` = (threshold, dark_reflectivity, span, surface_dropout, threshold of
    a fraction 1e-6)); ``n_holes`` isolated holes. The draws of pixel p = v w + u are draw p of
    the frame's streams (``seed``: :data:`LATERAL`, :data:`MIXED`; hole i: draw i of
    :data:`HOLES`).
    """
    h, w = zm.shape
    zero = np.float32(0.0)
    lat_px, lat_coeff, scale = np.float32(lateral[0]), np.float32(lateral[1]), np.float32(lateral[2])
    do_lateral = lateral[0] > 0
    k_lat, k_mix = draw64(seed, LATERAL), draw64(seed, MIXED)
    c_axial = np.float32(axial_angle_coeff)
    do_q, qs, qb = quantise[0], np.float32(quantise[1]), np.float32(quantise[2])
    unit = np.float32(depth_unit_m)
    e_thr = np.float32(edge_threshold)
    n_sig = sig_lut.shape[0]
    out = np.empty((h, w), dtype=np.float32)
    sig = np.empty(w, dtype=np.float32)
    # the fields made row by row
    ku, kv = noise_kernels
    k_noise = draw64(seed, NOISE)
    n_ring, n_draws, n_parts, n_row = _field_buffers(w, ku, kv)
    noise = np.empty(w, dtype=np.float32)
    n_done = 0
    streamed = edge_kernel.shape[0] > 0
    gridded = not streamed and edge_field.shape[0] > 0
    k_edge = draw64(seed, EDGE_FIELD)
    e_ring, e_draws, e_parts, e_row = _field_buffers(w, edge_kernel, edge_kernel)
    efield = np.empty(w, dtype=np.float32)
    e_done = 0
    i = 0
    n_near = near.shape[0]
    for v in range(h):
        n_done = _field_row(
            k_noise, normal_lut, h, w, ku, kv, n_ring, n_draws, n_parts, n_row, n_done, v, noise
        )
        zr, ir, rr, orow = zm[v], inv[v], ratio[v], out[v]
        for u in range(w):  # the look-up on its own: a gather keeps a loop from vectorising
            sig[u] = sig_lut[_sigma_index(zr[u], n_sig)]
        for u in range(w):
            iz = ir[u]
            orow[u] = _measure_px(zr[u], iz, iz, sig[u], rr[u], noise[u], c_axial, do_q, qs, qb, unit)
        start, end = i, (v + 1) * w
        while i < n_near and near[i] < end:
            i += 1
        if i > start and streamed:
            ek = edge_kernel
            e_done = _field_row(
                k_edge, normal_lut, h, w, ek, ek, e_ring, e_draws, e_parts, e_row, e_done, v, efield
            )
        for j in range(start, i):
            # on or next to an edge: lateral jitter, mixed pixels, losses along the edge
            p = near[j]
            u = p - v * w
            vs, us = v, u
            if do_lateral:
                x = draw64(k_lat, p)
                s = (lat_px + lat_coeff * rr[u]) * scale
                du = int(_rint(normal_lut[_u16(x, 0)] * s))
                dv = int(_rint(normal_lut[_u16(x, 1)] * s))
                vs, us = min(max(v + dv, 0), h - 1), min(max(u + du, 0), w - 1)
            is_edge = edge[v, u] != 0
            if not is_edge and vs == v and us == u:
                continue  # as computed above
            zl = zm[vs, us]
            if zl <= 0:
                orow[u] = zero
                continue
            iz = inv[vs, us]
            wv = iz
            mixed = False
            if is_edge and mixed_threshold > 0:
                x = draw64(k_mix, p)
                if _u16(x, 0) < mixed_threshold:
                    across = _across_edge(inv, v, u)
                    if across > 0:
                        t = np.float32(0.2) + np.float32(0.6) * (
                            (np.float32(_u16(x, 1)) + np.float32(0.5)) / np.float32(65536.0)
                        )
                        wv += t * (across - wv)
                        mixed = True
            if mixed or vs != v or us != u:
                s_l = sig_lut[_sigma_index(zl, n_sig)]
                orow[u] = _measure_px(zl, wv, iz, s_l, rr[u], noise[u], c_axial, do_q, qs, qb, unit)
            if is_edge and streamed:
                lost = efield[u] > e_thr
            else:
                lost = is_edge and gridded and sample_field(edge_field, edge_step, v, u) > e_thr
            if lost:
                orow[u] = zero
    if blob_mode != 0:
        _blotches(out, blob_field, blob_step, blob_mode, blob_params, reflectivity)
    k_hole = draw64(seed, HOLES)
    for i in range(n_holes):  # row and column from the 32-bit halves of a draw
        x = draw64(k_hole, i)
        hv, hu = np.int64(x >> np.uint64(32)), np.int64(x & np.uint64(0xFFFFFFFF))
        out[(hv * h) >> 32, (hu * w) >> 32] = zero
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def _blotches(
    out: F32,
    field: F32,
    step: int,
    mode: int,
    params: tuple[float, float, float, float, float],
    reflectivity: F32,
) -> None:
    """Blotches (``_dropouts``): the smooth field above a threshold, fixed (mode 1) or from the
    surface's darkness (mode 2: f > ndtri(1 - frac), i.e. P(N > f) < frac)."""
    h, w = out.shape
    thr, dark_refl, span, surf, floor_thr = params
    thr32, floor32 = np.float32(thr), np.float32(floor_thr)
    dark32, span32, surf32 = np.float32(dark_refl), np.float32(span), np.float32(surf)
    zero, one = np.float32(0.0), np.float32(1.0)
    lo, hi = np.float32(1e-6), np.float32(1.0 - 1e-6)
    field_max = np.float32(-np.inf)
    for i in range(field.shape[0]):
        for j in range(field.shape[1]):
            field_max = max(field_max, field[i, j])
    for v in range(h):
        for u in range(w):
            if out[v, u] == 0:
                continue
            if mode == 1:
                if sample_field(field, step, v, u) > thr32:
                    out[v, u] = zero
                continue
            dark = min(max((dark32 - reflectivity[v, u]) / span32, zero), one)
            frac = max(dark, surf32)
            if frac > lo:
                f = sample_field(field, step, v, u)
                if 0.5 * math.erfc(f * 0.7071067811865476) < min(frac, hi):
                    out[v, u] = zero
            elif field_max > floor32 and sample_field(field, step, v, u) > floor32:
                out[v, u] = zero


# ------------------------------------------------------------------------------------------------
# Time of flight
# ------------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True, error_model="numpy")
def tof_geometry(
    z: F32,
    reflectivity: F32,
    x: F32,
    y: F32,
    ray_norm: F32,
    fx: float,
    fy: float,
    flying_jump_m: float,
) -> tuple[F32, F32, U8, int]:
    """(distance r, normalised amplitude a, flying-pixel edge, number of those) (``measure_reference``).

    r = z |(x, y, 1)|, a = rho max(cos theta, 0) / r^2 (0 without depth); an edge pixel has a
    4-neighbour farther than ``flying_jump_m`` (nothing counts as 1e6 m; 0 disables the test).
    ``x`` (w,), ``y`` (h,): the normalised coordinates of the columns and rows.
    """
    h, w = z.shape
    zero = np.float32(0.0)
    far = np.float32(1e6)
    jump = np.float32(flying_jump_m)
    r = np.empty((h, w), dtype=np.float32)
    a = np.empty((h, w), dtype=np.float32)
    du = np.empty(w, dtype=np.float32)
    dv = np.empty(w, dtype=np.float32)
    cos = np.empty(w, dtype=np.float32)
    for v in range(h):
        _incidence_row(z, v, x, y[v], ray_norm[v], np.float32(fx), np.float32(fy), du, dv, cos)
        zr, rr, ar, pr, nr = z[v], r[v], a[v], reflectivity[v], ray_norm[v]
        for u in range(w):
            zz = zr[u]
            d = zz * nr[u]
            rr[u] = d
            q = pr[u] * max(cos[u], zero) / (d * d)
            ar[u] = q if zz > 0 else zero
    edge = np.zeros((h, w), dtype=np.uint8)
    n_edge = 0
    if flying_jump_m > 0:
        far_r = np.empty((h, w), dtype=np.float32)
        for v in range(h):
            zr, rr, fr = z[v], r[v], far_r[v]
            for u in range(w):
                fr[u] = rr[u] if zr[u] > 0 else far
        for v in range(h):
            fr, fu, fd, zr, er = far_r[v], far_r[max(v - 1, 0)], far_r[min(v + 1, h - 1)], z[v], edge[v]
            for u in range(1, w - 1):
                own = fr[u]
                vert = max(abs(fu[u] - own), abs(fd[u] - own))
                best = max(vert, max(abs(fr[u - 1] - own), abs(fr[u + 1] - own)))
                er[u] = np.uint8((zr[u] > 0) & (best > jump))
            for u in (0, w - 1):
                own = fr[u]
                ul, ur = max(u - 1, 0), min(u + 1, w - 1)
                best = max(max(abs(fu[u] - own), abs(fd[u] - own)), max(abs(fr[ul] - own), abs(fr[ur] - own)))
                er[u] = np.uint8((zr[u] > 0) & (best > jump))
            for u in range(w):
                n_edge += er[u]
    return r, a, edge, n_edge


@njit(cache=True, nogil=True, error_model="numpy")
def _flying_pixel(
    z: F32, r: F32, a: F32, v: int, u: int, wgt: np.float32, k: np.float32
) -> tuple[np.float32, np.float32]:
    """(r, a) of an edge pixel mixed with its most distant 4-neighbour as phasors (``_flying``)."""
    h, w = z.shape
    far = np.float32(1e6)
    zero, one = np.float32(0.0), np.float32(1.0)
    rr, aa = r[v, u], a[v, u]
    best = zero
    nb_r, nb_a = rr, aa
    for kk in range(4):
        vv, uu = v, u
        if kk == 0:
            vv = max(v - 1, 0)
        elif kk == 1:
            vv = min(v + 1, h - 1)
        elif kk == 2:
            uu = max(u - 1, 0)
        else:
            uu = min(u + 1, w - 1)
        cand = r[vv, uu] if z[vv, uu] > 0 else far
        diff = abs(cand - rr)
        if diff > best:
            best = diff
            nb_r = cand
            nb_a = a[vv, uu]
    if nb_r >= far:
        r2, a2 = rr, zero
    else:
        r2, a2 = nb_r, nb_a
    re = (one - wgt) * aa * np.cos(k * rr) + wgt * a2 * np.cos(k * r2)
    im = (one - wgt) * aa * np.sin(k * rr) + wgt * a2 * np.sin(k * r2)
    phase = np.float32(np.arctan2(im, re)) % np.float32(2 * math.pi)
    return phase / k, np.sqrt(re * re + im * im)


@njit(cache=True, nogil=True, error_model="numpy")
def tof_measure(
    z: F32,
    r: F32,
    a: F32,
    edge: U8,
    ray_norm: F32,
    noise: bool,
    flying_k: float,
    wiggle_lut: F32,
    wiggle_period: float,
    sigma: float,
    unambiguous_range: float,
    min_amplitude: float,
    gain: float,
    normal: F32,
    weights: F32,
) -> tuple[F32, F32]:
    """(measured z, amplitude image) of the time-of-flight model (``ToFNoise.measure_reference``).

    ``flying_k`` = 4 pi f / c; ``wiggle_lut``: the wiggling error over one period (n + 1 samples,
    interpolated linearly; empty: none); ``sigma`` the noise at unit amplitude (m);
    ``normal``: the unit Gaussian noise of every pixel (h, w), ``weights`` the coverage of each
    flying pixel, row-major (the reference's draws).
    """
    h, w = z.shape
    zero = np.float32(0.0)
    r_u = np.float32(unambiguous_range)
    gain32 = np.float32(gain)
    k = np.float32(flying_k)
    n_w = wiggle_lut.shape[0] - 1
    per_n = np.float32(n_w / wiggle_period) if n_w > 0 else zero
    sig0, a_min = np.float32(sigma), np.float32(min_amplitude)
    r_out = r.copy()
    a_out = a.copy()
    if noise:
        ie = 0
        for v in range(h):
            er = edge[v]
            for u in range(w):
                if er[u] != 0:
                    wgt = weights[ie]
                    ie += 1
                    r_out[v, u], a_out[v, u] = _flying_pixel(z, r, a, v, u, wgt, k)
    z_out = np.empty((h, w), dtype=np.float32)
    wig = np.zeros(w, dtype=np.float32)
    nse = np.empty(w, dtype=np.float32)
    for v in range(h):
        zr, rr, ar, nr, zo, ao = z[v], r_out[v], a_out[v], ray_norm[v], z_out[v], a_out[v]
        if noise:
            nr_v = normal[v]
            for u in range(w):  # the look-ups on their own: a gather keeps a loop from vectorising
                nse[u] = nr_v[u]
                if n_w > 0:
                    t = rr[u] * per_n
                    i = np.int32(t)
                    f = t - np.float32(i)
                    i = i % n_w
                    wig[u] = wiggle_lut[i] + f * (wiggle_lut[i + 1] - wiggle_lut[i])
        for u in range(w):
            d = rr[u]
            amp = ar[u]
            valid = zr[u] > 0
            if noise:
                d = d + wig[u]
                sg = min(sig0 / max(amp, np.float32(1e-6)), r_u)
                d = d + sg * nse[u]
                valid = valid & (amp >= a_min)
            if (d < zero) | (d >= r_u):
                d = d % r_u
            q = d / nr[u]
            zo[u] = q if valid else zero
            ao[u] = amp * gain32
    return z_out, a_out
