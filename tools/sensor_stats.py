"""Statistics of depth images that characterise a depth sensor (real or simulated, same code).

Every statistic is computed on depth maps in metres (0 = no measurement) and accumulated over
frames by :class:`DepthStatsAccumulator`; :meth:`DepthStatsAccumulator.result` returns a
:class:`DepthStats`. The definitions (``T`` = ``tile_px``, 15 px by default):

axial noise per depth bin
    The image is cut into non-overlapping T x T tiles. A tile with every pixel measured is fitted
    with a plane in inverse depth, w = 1/z = a + b u + c v (exact for a plane in space: a plane
    n.P = d seen through z (x, y, 1) has 1/z = n.(x, y, 1) / d); its noise is the RMS of the depth
    residuals z - 1/w_fit with n - 3 degrees of freedom. Tiles are binned by their median depth;
    the noise of a bin is the lower quartile of its tiles' RMS: a real scene has many tiles on
    curved or textured surfaces (keys, cables) and across edges whose RMS is not sensor noise,
    while for tiles of pure noise the quartile is only ~4 % below the median.
lag-1 correlation
    Of the same residuals: sum r(u) r(u + 1) / sum r^2 per tile along the rows ("lag1_row", the
    projector baseline direction) and along the columns ("lag1_col"), the median over the tiles
    of 0.8-2.0 m whose noise is below twice their bin's median.
level spacing in 1/z
    The distinct measured depths, as w = 1/z, sorted, numbered level by level (a gap of k steps
    counts k) and fitted with w = w0 + n s by weighted least squares (weights z^4, the precision of
    w after the recording's depth rounding): the step s (1/m) and offset w0. A camera whose
    depths do not lie on such levels (time of flight) gives ``level_step = None``.
range
    Fraction of the measured pixels nearer than 0.8 m, and the 0.1 % quantile of the measured depth.
edges (along rows, where the projector's shadow falls)
    For consecutive measured pixels u1 < u2 of a row with no more than ``max_gap`` unmeasured
    pixels between them and a depth jump |z(u2) - z(u1)| > 5 cm: on the side away from the
    projector's shadow (the far surface on the right of the near one for a projector at +x) the
    fraction of jumps with no pixel lost between them is ``edge_keep``; the same on the shadow side
    is ``edge_keep_shadow``.
mixed depths at edges
    Windows of five measured pixels along a row, u-2..u+2, with a jump |z(u+1) - z(u-1)| > 5 cm
    and each outer pair on one surface (|z(u-2) - z(u-1)| and |z(u+2) - z(u+1)| below a quarter of
    the jump): the fraction whose middle pixel lies between the two surfaces, more than a quarter
    of the jump away from both (``mixed_fraction``). A sharp edge gives two such windows, neither
    mixed; an edge with one pixel in between gives one, mixed.
isolated holes
    Connected (4-neighbour) regions of unmeasured pixels of at most ``max_hole_px`` pixels whose
    surroundings (two pixels around them) are all measured, per frame; ``flat_holes_per_frame``
    counts those whose surroundings hold no depth edge (less than 0.03 1/m of inverse depth).
surface dropouts
    Tiles with at least 75 % of their pixels measured whose measured pixels lie on a plane (RMS
    residual below three level steps, 3 x 2.879e-3 z^2 m) are plain surfaces; ``surface_dropout``
    is the fraction of their pixels without a measurement.

The thresholds are in pixels of a 640-pixel-wide image and scale with the width.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

F64 = NDArray[np.float64]

#: Depth-bin edges (m) of the axial-noise table.
DEFAULT_BINS: tuple[float, ...] = (0.5, 0.65, 0.8, 1.0, 1.2, 1.5, 2.0, 2.5, 3.0, 4.0)
#: Kinect v1 level step in 1/z measured on TUM fr1/xyz (used only to scale plain-surface tests).
REFERENCE_STEP = 2.879e-3
JUMP_M = 0.05
#: Smallest jump in inverse depth (1/m) that counts as an edge: about ten Kinect levels, more than
#: noise and quantisation make between neighbours (at 3 m, 5 cm is only two levels).
JUMP_W = 0.03
#: The noise of a depth bin is this quantile of its tiles' RMS residuals.
NOISE_QUANTILE = 0.25
NEAR_M = 0.8


@dataclass(frozen=True)
class NoiseBin:
    """Axial noise of one depth bin."""

    lo: float
    hi: float
    tiles: int
    depth_m: float  # median tile depth
    noise_m: float  # lower quartile of the tiles' RMS residuals

    def as_dict(self) -> dict[str, float | int]:
        return {
            "lo": self.lo,
            "hi": self.hi,
            "tiles": self.tiles,
            "depth_m": self.depth_m,
            "noise_m": self.noise_m,
        }


@dataclass(frozen=True)
class DepthStats:
    """The statistics of a set of depth frames (see the module doc for each definition)."""

    frames: int
    bins: tuple[NoiseBin, ...]
    lag1_row: float
    lag1_col: float
    level_step: float | None
    level_offset: float | None
    level_rms: float | None  # RMS distance of the distinct depths to their level, in steps
    valid_fraction: float
    near_fraction: float
    min_depth_m: float
    edge_keep: float
    edge_keep_shadow: float
    edge_jumps: int
    mixed_fraction: float
    mixed_windows: int
    holes_per_frame: float
    flat_holes_per_frame: float
    surface_dropout: float
    plain_tiles: int

    def bin_noise(self, min_tiles: int = 1) -> dict[float, float]:
        """Bin centre (m) -> noise (m) of the bins with at least ``min_tiles`` tiles."""
        return {round(0.5 * (b.lo + b.hi), 3): b.noise_m for b in self.bins if b.tiles >= min_tiles}

    def as_dict(self) -> dict[str, object]:
        return {
            "frames": self.frames,
            "bins": [b.as_dict() for b in self.bins],
            "lag1_row": self.lag1_row,
            "lag1_col": self.lag1_col,
            "level_step": self.level_step,
            "level_offset": self.level_offset,
            "level_rms": self.level_rms,
            "valid_fraction": self.valid_fraction,
            "near_fraction": self.near_fraction,
            "min_depth_m": self.min_depth_m,
            "edge_keep": self.edge_keep,
            "edge_keep_shadow": self.edge_keep_shadow,
            "edge_jumps": self.edge_jumps,
            "mixed_fraction": self.mixed_fraction,
            "mixed_windows": self.mixed_windows,
            "holes_per_frame": self.holes_per_frame,
            "flat_holes_per_frame": self.flat_holes_per_frame,
            "surface_dropout": self.surface_dropout,
            "plain_tiles": self.plain_tiles,
        }


# ------------------------------------------------------------------------------------------------
# Per-frame pieces (pure functions)
# ------------------------------------------------------------------------------------------------


def _tiles(a: NDArray, t: int) -> NDArray:
    """(H, W) -> (N, t, t) non-overlapping tiles (the right and bottom remainders are dropped)."""
    h, w = a.shape
    nh, nw = h // t, w // t
    return a[: nh * t, : nw * t].reshape(nh, t, nw, t).swapaxes(1, 2).reshape(nh * nw, t, t)


def _design(t: int) -> F64:
    """(T^2, 3) design matrix [1, u, v] of a T x T tile, centred."""
    vv, uu = np.mgrid[0:t, 0:t].astype(np.float64)
    return np.stack([np.ones(t * t), uu.ravel() - (t - 1) / 2, vv.ravel() - (t - 1) / 2], axis=1)


def tile_centres(shape: tuple[int, ...], tile_px: int = 15) -> F64:
    """(N, 2) pixel (u, v) of the centres of the T x T tiles of an image, in tile order."""
    t = tile_px
    nh, nw = shape[0] // t, shape[1] // t
    v, u = np.mgrid[0:nh, 0:nw]
    return np.stack([u.ravel() * t + (t - 1) / 2, v.ravel() * t + (t - 1) / 2], axis=1).astype(np.float64)


def tile_planes(z: NDArray, tile_px: int = 15) -> tuple[F64, F64, F64, F64]:
    """(plane coefficients (N, 3), residuals (N, T, T) in m, RMS (N,), median depth (N,)).

    Of the fully measured T x T tiles; the plane is 1/z = c0 + c1 u + c2 v with (u, v) from the
    tile centre.
    """
    t = tile_px
    tiles = _tiles(np.asarray(z, dtype=np.float64), t).reshape(-1, t * t)
    tz = tiles[full_tiles(z, t)]
    if tz.size == 0:
        return np.zeros((0, 3)), np.zeros((0, t, t)), np.zeros(0), np.zeros(0)
    x = _design(t)
    coef = (1.0 / tz) @ np.linalg.pinv(x).T  # (N, 3) least-squares plane in 1/z
    res = tz - 1.0 / (coef @ x.T)
    rms = np.sqrt(np.einsum("ij,ij->i", res, res) / (t * t - 3))
    return coef, res.reshape(-1, t, t), rms, np.median(tz, axis=1)


def full_tiles(z: NDArray, tile_px: int = 15) -> NDArray[np.bool_]:
    """Which T x T tiles (in tile order) have every pixel measured."""
    return np.all(_tiles(np.asarray(z), tile_px).reshape(-1, tile_px * tile_px) > 0, axis=1)


def tile_plane_residuals(z: NDArray, tile_px: int = 15) -> tuple[F64, F64, F64]:
    """(residuals (N, T, T) in m, tile RMS (N,), tile median depth (N,)) of the fully measured tiles."""
    _, res, rms, zmed = tile_planes(z, tile_px)
    return res, rms, zmed


def lag1(res: F64) -> tuple[F64, F64]:
    """Per-tile lag-1 autocorrelation of residual tiles (N, T, T) along rows and along columns."""
    den = np.sum(res * res, axis=(1, 2))
    den = np.where(den > 0, den, np.inf)
    t = res.shape[1]
    # normalise by the number of products (T (T - 1) pairs against T^2 squares)
    scale = t / (t - 1)
    row = scale * np.sum(res[:, :, 1:] * res[:, :, :-1], axis=(1, 2)) / den
    col = scale * np.sum(res[:, 1:, :] * res[:, :-1, :], axis=(1, 2)) / den
    return row, col


def row_jumps(
    z: NDArray, max_gap: int, jump_m: float = JUMP_M, jump_w: float = JUMP_W
) -> tuple[NDArray, NDArray, NDArray]:
    """(gap, z(u1), z(u2)) of consecutive measured pixels u1 < u2 of rows across a depth edge.

    An edge: |z(u2) - z(u1)| > ``jump_m`` and |1/z(u2) - 1/z(u1)| > ``jump_w`` (1/m), at most
    ``max_gap`` unmeasured pixels between u1 and u2, and steep in the image: the rows above and
    below have a jump of the same sign ending within one pixel of u2 (an edge along the rows
    casts no shadow along them, whatever the sensor).
    """
    z = np.asarray(z, dtype=np.float64)
    h, w = z.shape
    valid = z > 0
    idx = np.where(valid, np.arange(w)[None, :], -1)
    prev = np.maximum.accumulate(idx, axis=1)
    before = np.full_like(prev, -1)
    before[:, 1:] = prev[:, :-1]
    z1 = np.take_along_axis(z, np.maximum(before, 0), axis=1)
    gap_img = np.arange(w)[None, :] - before - 1
    with np.errstate(divide="ignore", invalid="ignore"):
        dz_img = z - z1
        dw_img = np.abs(1.0 / np.where(z1 > 0, z1, np.inf) - 1.0 / np.where(valid, z, np.inf))
    edge = valid & (before >= 0) & (gap_img <= max_gap) & (np.abs(dz_img) > jump_m) & (dw_img > jump_w)
    rows, u2 = np.nonzero(edge)
    gap, dz, z_left = gap_img[rows, u2], dz_img[rows, u2], z1[rows, u2]
    steep = np.zeros(rows.shape, dtype=bool)
    for sign in (1.0, -1.0):
        mark = np.zeros((h + 2, w + 2), dtype=bool)
        pick = np.sign(dz) == sign
        mark[rows[pick] + 1, u2[pick] + 1] = True
        near = mark[:, :-2] | mark[:, 1:-1] | mark[:, 2:]  # (h + 2, w): within one pixel in u
        steep[pick] = near[rows[pick], u2[pick]] & near[rows[pick] + 2, u2[pick]]
    return gap[steep], z_left[steep], z_left[steep] + dz[steep]


def mixed_windows(z: NDArray, jump_m: float = JUMP_M) -> tuple[int, int]:
    """(windows, mixed) of five measured pixels across a row jump (see the module doc)."""
    z = np.asarray(z, dtype=np.float64)
    n = z.shape[1] - 4
    b, d = z[:, 1 : 1 + n], z[:, 3 : 3 + n]
    jump = np.abs(d - b)
    cand = (jump > jump_m) & (b > 0) & (d > 0)
    r, c = np.nonzero(cand)
    a, bb, cc, dd, e = (z[r, c + k] for k in range(5))
    q = 0.25 * jump[r, c]
    win = (a > 0) & (cc > 0) & (e > 0) & (np.abs(a - bb) < q) & (np.abs(e - dd) < q)
    mixed = win & (np.abs(cc - bb) > q) & (np.abs(cc - dd) > q) & ((cc - bb) * (dd - cc) > 0)
    return int(win.sum()), int(mixed.sum())


def isolated_holes(z: NDArray, max_px: int, ring_px: int = 2) -> tuple[int, int]:
    """(isolated small holes, those of them on a smooth surface) of one frame.

    A hole: a 4-connected unmeasured region of at most ``max_px`` pixels whose surroundings
    (every pixel within ``ring_px`` of it, Chebyshev distance) are all measured; on a smooth
    surface when those surroundings span less than ``JUMP_W`` in inverse depth (no depth edge).
    """
    zz = np.asarray(z, dtype=np.float64)
    missing = zz <= 0
    labels, n = ndimage.label(missing)
    if n == 0:
        return 0, 0
    sizes = np.bincount(labels.ravel(), minlength=n + 1)
    small = sizes <= max_px
    small[0] = False
    if not np.any(small):
        return 0, 0
    size = 2 * ring_px + 1
    big = n + 1
    hi = ndimage.maximum_filter(labels, size=size, mode="constant", cval=big)
    lo = ndimage.minimum_filter(np.where(missing, labels, big), size=size, mode="constant", cval=big)
    own = missing & small[labels]
    alone = own & (hi == labels) & (lo == labels)
    # a hole is isolated when every one of its pixels sees only itself in its window
    n_alone = np.bincount(labels[alone], minlength=n + 1)
    isolated = small & (n_alone == sizes)
    with np.errstate(divide="ignore"):
        w = np.where(missing, np.nan, 1.0 / np.where(missing, 1.0, zz))
    w_hi = ndimage.maximum_filter(np.nan_to_num(w, nan=-np.inf), size=size, mode="nearest")
    w_lo = ndimage.minimum_filter(np.nan_to_num(w, nan=np.inf), size=size, mode="nearest")
    rough = alone & ~(w_hi - w_lo < JUMP_W)
    n_rough = np.bincount(labels[rough], minlength=n + 1)
    return int(np.count_nonzero(isolated)), int(np.count_nonzero(isolated & (n_rough == 0)))


def plain_tiles(z: NDArray, tile_px: int, step: float = REFERENCE_STEP) -> tuple[int, int, int]:
    """(plain tiles, their pixels, their unmeasured pixels) of a frame (see the module doc)."""
    t = tile_px
    tiles = _tiles(np.asarray(z, dtype=np.float64), t).reshape(-1, t * t)
    m = tiles > 0
    cand = m.mean(axis=1) >= 0.75
    if not np.any(cand):
        return 0, 0, 0
    zz, mm = tiles[cand], m[cand].astype(np.float64)
    x = _design(t)
    w = np.where(mm > 0, 1.0 / np.where(zz > 0, zz, 1.0), 0.0)
    ata = np.einsum("np,pi,pj->nij", mm, x, x, optimize=True)
    atb = (mm * w) @ x
    coef = np.linalg.solve(ata + 1e-12 * np.eye(3), atb[..., None])[..., 0]
    w_fit = coef @ x.T
    with np.errstate(divide="ignore", invalid="ignore"):
        res = np.where(mm > 0, zz - 1.0 / w_fit, 0.0)
    n = mm.sum(axis=1)
    rms = np.sqrt(np.einsum("ij,ij->i", res, res) / np.maximum(n - 3, 1))
    z_centre = 1.0 / np.maximum(coef[:, 0], 1e-6)
    plain = np.isfinite(rms) & (rms < 3.0 * step * z_centre * z_centre)
    return int(plain.sum()), int(plain.sum()) * t * t, int(np.sum(1.0 - mm[plain]))


def fit_levels(depths: NDArray, min_levels: int = 20) -> tuple[float, float, float] | None:
    """(step s, offset w0, RMS in steps) of the levels w = 1/z = w0 + n s of distinct depths, or None.

    ``depths``: the distinct measured depths (m). The recording's own depth resolution r (the
    smallest difference between distinct depths: 1 mm for OpenNI's millimetre output, 0.2 mm for
    a TUM PNG) hides the levels where they are closer than that, so only the depths whose level
    spacing s z^2 exceeds 3 r are used. None when fewer than ``min_levels`` levels remain or the
    depths do not lie on evenly spaced levels in 1/z (weighted RMS above 0.15 step).
    """
    z = np.unique(np.asarray(depths, dtype=np.float64))
    z = z[z > 0]
    if z.size < min_levels:
        return None
    resolution = float(np.min(np.diff(z)))
    w = np.sort(1.0 / z)
    diffs = np.diff(w)
    s = float(np.median(diffs))
    for _ in range(2):  # the median spacing is biased where levels hide behind the resolution
        zs = 1.0 / w
        keep = s * zs * zs > 3.0 * resolution
        if np.count_nonzero(keep) < min_levels:
            return None
        s = float(np.median(np.diff(w[keep])))
    w = w[keep]
    zs = 1.0 / w
    weight = zs**4  # var(w) = var(z) / z^4 for a constant rounding of z
    diffs = np.diff(w)
    n = np.concatenate([[0.0], np.cumsum(np.rint(diffs / s))])
    for _ in range(3):
        a = np.stack([np.ones_like(n), n], axis=1) * np.sqrt(weight)[:, None]
        sol, *_ = np.linalg.lstsq(a, w * np.sqrt(weight), rcond=None)
        w0, s_new = float(sol[0]), float(sol[1])
        if not s_new > 0:
            return None
        s = s_new
        n = np.rint((w - w0) / s)
    resid = (w - (w0 + n * s)) / s
    rms = float(np.sqrt(np.average(resid * resid, weights=weight)))
    if rms > 0.15 or n[-1] - n[0] < min_levels:
        return None
    return s, w0, rms


def noise_table(
    rms: F64, zmed: F64, lag_row: F64, lag_col: F64, bins: tuple[float, ...] = DEFAULT_BINS
) -> tuple[tuple[NoiseBin, ...], float, float]:
    """(noise per depth bin, lag-1 along rows, along columns) from per-tile figures (module doc)."""
    out = []
    calm = np.zeros(rms.shape, dtype=bool)
    for lo, hi in itertools.pairwise(bins):
        sel = (zmed >= lo) & (zmed < hi)
        n = int(sel.sum())
        noise = float(np.quantile(rms[sel], NOISE_QUANTILE)) if n else math.nan
        depth = float(np.median(zmed[sel])) if n else math.nan
        out.append(NoiseBin(lo, hi, n, depth, noise))
        if n and lo >= 0.8 - 1e-9 and hi <= 2.0 + 1e-9:
            calm |= sel & (rms < 2.0 * float(np.median(rms[sel])))
    row = float(np.median(lag_row[calm])) if np.any(calm) else math.nan
    col = float(np.median(lag_col[calm])) if np.any(calm) else math.nan
    return tuple(out), row, col


# ------------------------------------------------------------------------------------------------
# Accumulation over frames
# ------------------------------------------------------------------------------------------------


@dataclass
class DepthStatsAccumulator:
    """Collects the statistics of frames one by one; :meth:`result` gives a :class:`DepthStats`.

    ``shadow_on_left``: the projector's shadow falls on the left of near objects (a projector at
    +x in the camera frame, the Kinect v1); False for a projector at -x. The raw material of the
    statistics stays available for fitting a model to them (:meth:`planes`, :meth:`edges`,
    ``values``, ``column_valid`` / ``row_valid``).
    """

    tile_px: int = 15
    bins: tuple[float, ...] = DEFAULT_BINS
    shadow_on_left: bool = True
    max_hole_px: int = 4
    frames: int = 0
    values: set[float] = field(default_factory=set)
    column_valid: F64 | None = None
    row_valid: F64 | None = None
    _coef: list[F64] = field(default_factory=list)
    _centres: list[F64] = field(default_factory=list)
    _rms: list[F64] = field(default_factory=list)
    _zmed: list[F64] = field(default_factory=list)
    _lag_row: list[F64] = field(default_factory=list)
    _lag_col: list[F64] = field(default_factory=list)
    _near: int = 0
    _valid: int = 0
    _pixels: int = 0
    _depth_hist: F64 = field(default_factory=lambda: np.zeros(2000))
    _gaps: list[NDArray] = field(default_factory=list)
    _z1: list[F64] = field(default_factory=list)
    _z2: list[F64] = field(default_factory=list)
    _windows: int = 0
    _mixed: int = 0
    _holes: int = 0
    _holes_flat: int = 0
    _plain: int = 0
    _plain_px: int = 0
    _plain_missing: int = 0

    def add(self, depth: NDArray) -> None:
        """Add one depth frame (metres, 0 = no measurement)."""
        z = np.asarray(depth, dtype=np.float64)
        z = np.where(np.isfinite(z) & (z > 0), z, 0.0)
        scale = z.shape[1] / 640.0
        self.frames += 1
        coef, res, rms, zmed = tile_planes(z, self.tile_px)
        self._coef.append(coef)
        self._centres.append(tile_centres(z.shape, self.tile_px)[full_tiles(z, self.tile_px)])
        self._rms.append(rms)
        self._zmed.append(zmed)
        row, col = lag1(res)
        self._lag_row.append(row)
        self._lag_col.append(col)
        valid_mask = z > 0
        valid = z[valid_mask]
        self.values.update(np.unique(valid).tolist())
        cv, rv = valid_mask.sum(axis=0).astype(np.float64), valid_mask.sum(axis=1).astype(np.float64)
        self.column_valid = cv if self.column_valid is None else self.column_valid + cv
        self.row_valid = rv if self.row_valid is None else self.row_valid + rv
        self._valid += valid.size
        self._pixels += z.size
        self._near += int(np.count_nonzero(valid < NEAR_M))
        self._depth_hist += np.histogram(valid, bins=2000, range=(0.0, 10.0))[0]
        gap, z1, z2 = row_jumps(z, max_gap=max(1, round(6 * scale)))
        self._gaps.append(gap)
        self._z1.append(z1)
        self._z2.append(z2)
        nwin, nmix = mixed_windows(z)
        self._windows += nwin
        self._mixed += nmix
        holes, flat = isolated_holes(z, max(1, round(self.max_hole_px * scale * scale)))
        self._holes += holes
        self._holes_flat += flat
        n_plain, n_px, n_missing = plain_tiles(z, self.tile_px)
        self._plain += n_plain
        self._plain_px += n_px
        self._plain_missing += n_missing

    def add_all(self, frames: Iterable[NDArray]) -> DepthStatsAccumulator:
        for f in frames:
            self.add(f)
        return self

    def planes(self) -> tuple[F64, F64, F64]:
        """(plane coefficients (N, 3), RMS (N,), median depth (N,)) of every fully measured tile."""
        if not self._coef:
            return np.zeros((0, 3)), np.zeros(0), np.zeros(0)
        return np.concatenate(self._coef), np.concatenate(self._rms), np.concatenate(self._zmed)

    def centres(self) -> F64:
        """(N, 2) pixel centres of the tiles of :meth:`planes`."""
        return np.concatenate(self._centres) if self._centres else np.zeros((0, 2))

    def edges(self) -> tuple[NDArray, F64, F64]:
        """(gap, left depth, right depth) of every row edge counted by the edge statistics."""
        if not self._gaps:
            return np.zeros(0, dtype=int), np.zeros(0), np.zeros(0)
        return np.concatenate(self._gaps), np.concatenate(self._z1), np.concatenate(self._z2)

    def result(self) -> DepthStats:
        _, rms, zmed = self.planes()
        lag_r = np.concatenate(self._lag_row) if self._lag_row else np.zeros(0)
        lag_c = np.concatenate(self._lag_col) if self._lag_col else np.zeros(0)
        bins, lag_row, lag_col = noise_table(rms, zmed, lag_r, lag_c, self.bins)
        levels = fit_levels(np.fromiter(self.values, dtype=np.float64))
        gaps, z1, z2 = self.edges()
        # far surface right of the near one (z2 > z1) is the side away from a shadow on the left
        lit = z2 > z1 if self.shadow_on_left else z2 < z1
        keep = float(np.mean(gaps[lit] == 0)) if np.any(lit) else math.nan
        keep_sh = float(np.mean(gaps[~lit] == 0)) if np.any(~lit) else math.nan
        cdf = np.cumsum(self._depth_hist)
        min_depth = float(np.searchsorted(cdf, 0.001 * cdf[-1]) * 10.0 / 2000) if cdf[-1] > 0 else math.nan
        return DepthStats(
            frames=self.frames,
            bins=bins,
            lag1_row=lag_row,
            lag1_col=lag_col,
            level_step=levels[0] if levels else None,
            level_offset=levels[1] if levels else None,
            level_rms=levels[2] if levels else None,
            valid_fraction=self._valid / max(self._pixels, 1),
            near_fraction=self._near / max(self._valid, 1),
            min_depth_m=min_depth,
            edge_keep=keep,
            edge_keep_shadow=keep_sh,
            edge_jumps=int(np.count_nonzero(lit)),
            mixed_fraction=self._mixed / self._windows if self._windows else math.nan,
            mixed_windows=self._windows,
            holes_per_frame=self._holes / max(self.frames, 1),
            flat_holes_per_frame=self._holes_flat / max(self.frames, 1),
            surface_dropout=self._plain_missing / self._plain_px if self._plain_px else math.nan,
            plain_tiles=self._plain,
        )


def depth_stats(frames: Iterable[NDArray], **kw: object) -> DepthStats:
    """The statistics of a sequence of depth maps (keyword arguments: :class:`DepthStatsAccumulator`)."""
    return DepthStatsAccumulator(**kw).add_all(frames).result()  # type: ignore[arg-type]
