"""Fitting the simulated depth sensors to a user's own recording (the library behind
``depthservo calibrate-noise``).

:func:`calibrate` reads a recording (a TUM RGB-D folder through the ``replay`` backend, so any
format that backend learns to read works here too), computes the statistics of
:mod:`depthservo.tools.sensor_stats` on it, fits the parameters of the simulated camera and
returns a :class:`Calibration`: the parameters (the ``params`` of the rig's ``sim.kinect`` or
``sim.tof`` device), the real and the model's statistics side by side, and notes.
:func:`write_calibration` writes ``params.yaml``, ``report.md`` and ``noise_vs_depth.png``.

Structured light and active stereo (``kinect``, ``realsense``): the ``sim.kinect`` model
    Read off the statistics directly: the level step and offset in 1/z; the output unit (the
    recording's depth grid when coarser than its file's: 1 mm for OpenNI); the margins without
    data (registered images); the minimum range (the camera's documented one, or nearer when the
    recording has nearer data); the isolated holes on smooth surfaces (``hole_rate``).
    Fitted by simulation, with the model's own code on synthetic data built from the recording:
    the inverse-depth noise per depth bin and its correlation lengths on planes taken from the
    recording's own tiles (same slopes and depths), so that the lower-quartile tile noise and the
    lag-1 correlations match; the edge parameters (registration baseline, hole filling, edge
    drop-out, mixed pixels) on vertical edges with the recording's own pairs of depths, so that the
    share of edges keeping their pixels on either side and the share of mixed depths match.
Time of flight (``tof``): the ``sim.tof`` model, on a recording of a flat wall
    Each frame's wall is a plane; the radial residuals of all frames against their planes give
    the noise as a function of distance (sigma_r = sigma_ref r^2 / (rho cos theta), the amplitude
    law of the model, with the wall's reflectivity rho given by the user) and the periodic
    "wiggling" error a sin(2 pi r / L + phi), L = c / (8 f) (a quarter of the unambiguous range),
    fitted jointly with the planes (alternating: planes of the corrected points, then a and phi by
    linear least squares). The frames should span half a wiggling period or more (walk back from
    the wall, e.g. 1 m to 3 m at 20 MHz).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from depthservo.hal.errors import ConfigError
from depthservo.hal.types import CameraIntrinsics
from depthservo.tools.sensor_stats import (
    DepthStats,
    DepthStatsAccumulator,
    NoiseBin,
    lag1,
    mixed_windows,
    noise_table,
    row_jumps,
    tile_planes,
)

log = logging.getLogger(__name__)

F64 = NDArray[np.float64]
CAMERAS = ("kinect", "realsense", "tof")
MIN_TILES = 100
TILES_PER_BIN = 300
EDGES_FITTED = 400

#: Documented starting points per camera (overridden by what the recording shows).
CAMERA_DEFAULTS: dict[str, dict[str, Any]] = {
    # Kinect v1: projector 7.5 cm to the right of the IR camera (OpenKinect), 0.5 m near limit
    # (Khoshelham & Elberink, "Accuracy and resolution of Kinect depth data", Sensors 2012)
    "kinect": {"projector_offset_m": 0.075, "min_range": 0.5, "max_range": 4.0},
    # RealSense D4xx active stereo: the depth is in the left imager's frame and the right imager
    # 50 mm away (D435) hides the left side of near objects like a projector there; ~0.2 m near
    # limit (vendor sheets; not measured here)
    "realsense": {"projector_offset_m": 0.05, "min_range": 0.2, "max_range": 6.0, "lateral_px": 0.5},
}


@dataclass
class Recording:
    """Depth frames of one recording (metres) and the camera's intrinsics."""

    path: Path
    frames: list[NDArray[np.float32]]
    intrinsics: CameraIntrinsics
    depth_scale: float


@dataclass
class Calibration:
    """The fitted parameters, the two sets of statistics, and what the report says."""

    camera: str
    backend: str
    params: dict[str, Any]
    real: DepthStats | None
    model: DepthStats | None
    table: list[tuple[str, str, str]]  # (statistic, real, model)
    curve: dict[str, list[float]] = field(default_factory=dict)  # depth, real noise, model noise
    notes: list[str] = field(default_factory=list)


# ------------------------------------------------------------------------------------------------
# Reading
# ------------------------------------------------------------------------------------------------


def load_recording(path: str | Path, max_frames: int | None = None) -> Recording:
    """Every depth frame of a recording as the ``replay`` backend serves it."""
    from depthservo.hal.cameras.replay import ReplayCamera, ReplayParams
    from depthservo.hal.clock import SimClock

    folder = Path(path)
    if not folder.is_dir():
        raise ConfigError(str(folder), "", "not a folder: give a TUM RGB-D folder (depth.txt, depth/*.png)")
    clock = SimClock()
    params = ReplayParams.model_validate({"path": str(folder), "color": False})
    cam = ReplayCamera.build("recording", params, SimpleNamespace(source="", clock=clock))
    frames = []
    with cam:
        t0 = clock.now()
        n = cam.frame_count if max_frames is None else min(cam.frame_count, max_frames)
        for i in range(n):
            clock.set(t0 + float(cam.offsets[i]))
            frames.append(np.array(cam.read().depth, dtype=np.float32))
        intr = cam.intrinsics
    if not frames:
        raise ConfigError(str(folder), "depth.txt", "the recording has no frame")
    return Recording(folder, frames, intr, float(getattr(cam, "depth_scale", 5000.0)))


# ------------------------------------------------------------------------------------------------
# Structured light / active stereo
# ------------------------------------------------------------------------------------------------


def _png_round(z: NDArray, depth_scale: float) -> NDArray[np.float64]:
    return np.rint(np.asarray(z, dtype=np.float64) * depth_scale) / depth_scale


def depth_unit(values: NDArray, file_unit: float) -> float:
    """The depth grid of the recording when coarser than its file's unit (1 mm for OpenNI), else 0.

    The differences between distinct depths, in file units, are then all multiples of that grid
    (to one unit: TUM's millimetres are stored as about 5.05 units of 1/5000 m). Grids of 4 to 25
    file units are tried, the coarsest that 95 % of the differences fit wins.
    """
    z = np.unique(np.asarray(values, dtype=np.float64))
    z = z[z > 0]
    if z.size < 50:
        return 0.0
    d = np.rint(np.diff(z) / file_unit)
    for k in range(25, 3, -1):
        off = np.abs(d - k * np.rint(d / k))
        if np.mean(off <= 1.0) > 0.95:
            return float(f"{k * file_unit:.3g}")
    return 0.0


def invalid_border(column_valid: F64, row_valid: F64, width: int) -> tuple[int, int, int, int]:
    """Margins (left, right, top, bottom; px at 640) where fewer than half the typical pixels are measured."""

    def run(profile: F64) -> tuple[int, int]:
        typical = float(np.median(profile))
        low = profile < 0.5 * typical
        lead = int(np.argmin(low)) if not low.all() else 0
        trail = int(np.argmin(low[::-1])) if not low.all() else 0
        return lead, trail

    k = 640.0 / width
    left, right = run(column_valid)
    top, bottom = run(row_valid)
    return tuple(round(b * k) for b in (left, right, top, bottom))  # type: ignore[return-value]


def _kinect_noise(params: dict[str, Any], intrinsics: CameraIntrinsics, scale: float | None = None) -> Any:
    """The ``sim.kinect`` noise model of ``params`` on images of ``intrinsics``' shape.

    ``scale``: the recording's pixels per 640-px reference pixel, when the synthetic image is not
    the recording's size.
    """
    from depthservo.sim_backends.cameras import KinectParams
    from depthservo.sim_backends.sensor_models import KinectNoise

    known = KinectParams.model_fields
    model = KinectParams.model_validate({k: v for k, v in params.items() if k in known}).model()
    return KinectNoise(model, intrinsics, scale=scale)


@dataclass
class _TileSet:
    """Planes of recorded tiles, per depth bin, rebuilt as exact inverse depth for simulation."""

    tile_px: int
    coef: F64  # (N, 3)
    ratio: F64  # (N,) theta / (pi/2 - theta) of the tile's plane at its centre
    bins: tuple[float, ...]

    def mosaic(self) -> F64:
        """Exact inverse depth of every tile laid out on a grid (rows of 40 tiles)."""
        t = self.tile_px
        vv, uu = np.mgrid[0:t, 0:t].astype(np.float64)
        uu -= (t - 1) / 2
        vv -= (t - 1) / 2
        tiles = self.coef[:, :1, None] + self.coef[:, 1:2, None] * uu + self.coef[:, 2:3, None] * vv
        return self._lay_out(tiles)

    def ratio_image(self) -> F64:
        """The incidence ratio of every tile, laid out like :meth:`mosaic`."""
        t = self.tile_px
        return self._lay_out(np.broadcast_to(self.ratio[:, None, None], (len(self.ratio), t, t)))

    def _lay_out(self, tiles: F64) -> F64:
        t, n, per_row = self.tile_px, len(tiles), 40
        rows = math.ceil(n / per_row)
        full = np.full((rows * per_row, t, t), np.nan)
        full[:n] = tiles
        return full.reshape(rows, per_row, t, t).swapaxes(1, 2).reshape(rows * t, per_row * t)


def incidence_ratio(coef: F64, centres: F64, intr: CameraIntrinsics, max_deg: float = 78.0) -> F64:
    """theta / (pi/2 - theta) of tile planes 1/z = c0 + c1 du + c2 dv at their centres.

    With 1/z = n.(x, y, 1) / d, n is parallel to (c1 fx, c2 fy, c0 - c1 fx x - c2 fy y).
    """
    x = (centres[:, 0] - intr.cx) / intr.fx
    y = (centres[:, 1] - intr.cy) / intr.fy
    nx, ny = coef[:, 1] * intr.fx, coef[:, 2] * intr.fy
    n = np.stack([nx, ny, coef[:, 0] - nx * x - ny * y], axis=1)
    ray = np.stack([x, y, np.ones_like(x)], axis=1)
    cos = np.abs(np.sum(n * ray, axis=1)) / (np.linalg.norm(n, axis=1) * np.linalg.norm(ray, axis=1))
    th = np.minimum(np.arccos(np.clip(cos, 0.0, 1.0)), math.radians(max_deg))
    return th / (math.pi / 2 - th)


def _select_tiles(acc: DepthStatsAccumulator, rng: np.random.Generator, intr: CameraIntrinsics) -> _TileSet:
    coef, _, zmed = acc.planes()
    ratio = incidence_ratio(coef, acc.centres(), intr)
    pick = []
    for lo, hi in zip(acc.bins[:-1], acc.bins[1:], strict=True):
        idx = np.nonzero((zmed >= lo) & (zmed < hi))[0]
        if idx.size >= MIN_TILES:
            pick.append(rng.choice(idx, size=min(idx.size, TILES_PER_BIN), replace=False))
    sel = np.concatenate(pick) if pick else np.zeros(0, dtype=int)
    return _TileSet(acc.tile_px, coef[sel], ratio[sel], acc.bins)


def simulate_tiles(
    params: dict[str, Any], tiles: _TileSet, intrinsics: CameraIntrinsics, depth_scale: float, seed: int = 0
) -> tuple[tuple[NoiseBin, ...], float, float]:
    """Noise table and lag-1 correlations of the model on the recorded tiles' planes."""
    from depthservo.sim_backends.sensor_models import FastRandom

    w = tiles.mosaic()
    noise = _kinect_noise(params, _shaped(intrinsics, w.shape), intrinsics.width / 640.0)
    ok = np.isfinite(w) & (w > 0)
    w32 = np.where(ok, w, 1.0).astype(np.float32)
    zm = (1.0 / w32).astype(np.float32)
    fast = FastRandom(np.random.default_rng(seed))
    ratio = np.nan_to_num(tiles.ratio_image()).astype(np.float32)
    z = noise.measure_inverse(w32.copy(), zm, ok, fast, ratio)
    z = np.where(ok, _png_round(z, depth_scale), 0.0)
    _, res, rms, zmed = tile_planes(z, tiles.tile_px)
    row, col = lag1(res)
    return noise_table(rms, zmed, row, col, tiles.bins)


def fit_noise(
    params: dict[str, Any],
    real: DepthStats,
    tiles: _TileSet,
    intrinsics: CameraIntrinsics,
    depth_scale: float,
) -> tuple[dict[str, Any], tuple[NoiseBin, ...], float, float]:
    """Inverse-depth noise knots and correlation lengths matching the recording's tile statistics.

    The knots sit at the median depths of the bins with at least ``MIN_TILES`` tiles; each is
    corrected in variance, s^2 <- s^2 + (q_real^2 - q_model^2) / z^4, and the correlation
    lengths by bisection on the lag-1 correlations, alternately.
    """
    target = [b for b in real.bins if b.tiles >= MIN_TILES]
    if not target:
        raise ConfigError(
            "recording",
            "",
            f"no depth bin has {MIN_TILES} fully measured 15 px tiles: "
            "record planar surfaces (a wall, a floor, a desk) at several distances",
        )
    z = np.array([b.depth_m for b in target])
    q = np.array([b.noise_m for b in target])
    step = float(params.get("disparity_step", 0.0)) if params.get("quantise", True) else 0.0
    quant = step * z * z / math.sqrt(12.0)
    sig = np.sqrt(np.maximum(q * q - quant * quant, (0.3 * q) ** 2)) / (z * z)
    p = dict(params)
    su, sv = 1.0, 0.7
    lag_r, lag_c = real.lag1_row, real.lag1_col

    def run(s: F64, corr: tuple[float, float]) -> tuple[tuple[NoiseBin, ...], float, float]:
        p["disparity_noise"] = [(float(a), float(b)) for a, b in zip(z, s, strict=True)]
        p["noise_corr_px"] = (float(corr[0]), float(corr[1]))
        return simulate_tiles(p, tiles, intrinsics, depth_scale)

    def by_depth(table: tuple[NoiseBin, ...]) -> F64:
        out = []
        for b in target:
            match = [tb for tb in table if tb.lo == b.lo]
            out.append(match[0].noise_m if match and match[0].tiles else math.nan)
        return np.array(out)

    def bisect(axis: int, goal: float, s: F64) -> float:
        lo, hi = 0.0, 3.0
        for _ in range(7):
            mid = 0.5 * (lo + hi)
            corr = (mid, sv) if axis == 0 else (su, mid)
            _, r, c = run(s, corr)
            value = r if axis == 0 else c
            if value < goal:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)

    for _ in range(3):
        for _ in range(4):
            table, _, _ = run(sig, (su, sv))
            m = by_depth(table)
            good = np.isfinite(m) & (m > 0)
            var = sig * sig + np.where(good, (q * q - m * m) / z**4, 0.0)
            sig = np.sqrt(np.maximum(var, (0.05 * q / (z * z)) ** 2))
        if math.isfinite(lag_r):
            su = bisect(0, lag_r, sig)
        if math.isfinite(lag_c):
            sv = bisect(1, lag_c, sig)
    table, r, c = run(sig, (su, sv))
    p["disparity_noise"] = [(round(float(a), 4), float(f"{b:.4g}")) for a, b in zip(z, sig, strict=True)]
    p["noise_corr_px"] = (round(su, 3), round(sv, 3))
    return p, table, r, c


def _edge_mosaic(z_left: F64, z_right: F64, rows: int = 10, half: int = 20) -> NDArray[np.float32]:
    """Vertical edges, one per strip of ``rows`` rows: depth z_left left of the middle, z_right right."""
    n = z_left.size
    img = np.empty((n, rows, 2 * half), dtype=np.float32)
    img[:, :, :half] = z_left[:, None, None]
    img[:, :, half:] = z_right[:, None, None]
    return img.reshape(n * rows, 2 * half)


def simulate_edges(
    params: dict[str, Any],
    z_left: F64,
    z_right: F64,
    intrinsics: CameraIntrinsics,
    depth_scale: float,
    seed: int = 0,
) -> tuple[float, float, float]:
    """(keep on the lit side, keep on the shadow side, mixed fraction) of the model on synthetic edges."""
    img = _edge_mosaic(z_left, z_right)
    noise = _kinect_noise(params, _shaped(intrinsics, img.shape), intrinsics.width / 640.0)
    out = _png_round(noise.apply(img, np.random.default_rng(seed)), depth_scale)
    scale = intrinsics.width / 640.0
    gap, z1, z2 = row_jumps(out, max_gap=max(1, round(6 * scale)))
    lit = z2 > z1
    keep = float(np.mean(gap[lit] == 0)) if np.any(lit) else math.nan
    keep_sh = float(np.mean(gap[~lit] == 0)) if np.any(~lit) else math.nan
    win, mixed = mixed_windows(out)
    return keep, keep_sh, (mixed / win if win else math.nan)


def _shaped(intr: CameraIntrinsics, shape: tuple[int, ...]) -> CameraIntrinsics:
    """The recording's focal lengths on a synthetic image of ``shape``, centred."""
    h, w = int(shape[0]), int(shape[1])
    return CameraIntrinsics(intr.fx, intr.fy, (w - 1) / 2.0, (h - 1) / 2.0, w, h)


def fit_edges(
    params: dict[str, Any],
    real: DepthStats,
    acc: DepthStatsAccumulator,
    intrinsics: CameraIntrinsics,
    depth_scale: float,
    rng: np.random.Generator,
) -> tuple[dict[str, Any], tuple[float, float, float]]:
    """Registration baseline, hole filling, edge drop-out and mixed pixels matching the edge statistics."""
    gap, z1, z2 = acc.edges()
    p = dict(params)
    if gap.size < 50:
        return p, (math.nan, math.nan, math.nan)
    idx = rng.choice(gap.size, size=min(gap.size, EDGES_FITTED), replace=False)
    zl, zr = z1[idx], z2[idx]
    goal = np.array([real.edge_keep, real.edge_keep_shadow])
    best: tuple[float, dict[str, Any], tuple[float, float, float]] | None = None
    b_p = float(p.get("projector_offset_m", 0.075))
    for b_r in (0.0, round(b_p / 3.0, 4)):
        for fill in (0.0, 1.0, 2.0, 3.0, 4.0):
            for drop in (0.0, 0.05, 0.1, 0.2, 0.3):
                trial = {**p, "registration_baseline_m": b_r, "hole_fill_px": fill, "edge_dropout": drop}
                got = simulate_edges(trial, zl, zr, intrinsics, depth_scale)
                err = float(np.nansum((np.array(got[:2]) - goal) ** 2))
                if best is None or err < best[0]:
                    best = (err, trial, got)
    assert best is not None
    p = best[1]
    mix = float(p.get("mixed_pixels", 0.02))
    got = best[2]
    for _ in range(3):  # the mixed fraction grows about linearly with the probability
        if not (math.isfinite(real.mixed_fraction) and math.isfinite(got[2]) and got[2] > 0):
            break
        mix = float(np.clip(mix * real.mixed_fraction / got[2], 0.0, 0.5))
        p["mixed_pixels"] = round(mix, 4)
        got = simulate_edges(p, zl, zr, intrinsics, depth_scale)
    return p, got


def calibrate_structured_light(rec: Recording, camera: str = "kinect") -> Calibration:
    """Fit ``sim.kinect`` parameters to a structured-light or active-stereo recording."""
    rng = np.random.default_rng(0)
    acc = DepthStatsAccumulator().add_all(rec.frames)
    real = acc.result()
    h, w = rec.frames[0].shape
    intr = rec.intrinsics
    p: dict[str, Any] = dict(CAMERA_DEFAULTS[camera])
    p.update(
        fx=intr.fx * 640.0 / w,
        fy=intr.fy * 480.0 / h,
        cx=(intr.cx + 0.5) * 640.0 / w - 0.5,
        cy=(intr.cy + 0.5) * 480.0 / h - 0.5,
    )
    notes = []
    if real.level_step is not None and real.level_offset is not None:
        p.update(
            quantise=True,
            disparity_step=float(f"{real.level_step:.5g}"),
            level_offset=float(f"{real.level_offset:.6g}"),
        )
    else:
        p.update(quantise=False)
        notes.append("no evenly spaced levels in 1/z: quantisation off")
    values = np.fromiter(acc.values, dtype=np.float64)
    p["depth_unit_m"] = depth_unit(values, 1.0 / rec.depth_scale)
    assert acc.column_valid is not None and acc.row_valid is not None
    p["invalid_border_px"] = invalid_border(acc.column_valid, acc.row_valid, w)
    if math.isfinite(real.min_depth_m) and real.min_depth_m < p["min_range"]:
        p["min_range"] = math.floor(real.min_depth_m * 100.0) / 100.0
        notes.append(f"measured depths down to {real.min_depth_m:.2f} m: min_range lowered")
    p["hole_rate"] = round(
        real.flat_holes_per_frame / max(real.valid_fraction, 1e-3) * (640 * 480) / (w * h), 2
    )
    p["surface_dropout"] = 0.0
    p, table, lag_r, lag_c = fit_noise(p, real, _select_tiles(acc, rng, intr), intr, rec.depth_scale)
    p, (keep, keep_sh, mixed) = fit_edges(p, real, acc, intr, rec.depth_scale, rng)
    model = _model_stats(real, table, lag_r, lag_c, keep, keep_sh, mixed, p)
    depths = [b.depth_m for b in real.bins if b.tiles >= MIN_TILES]
    curve = {
        "depth_m": depths,
        "real_m": [b.noise_m for b in real.bins if b.tiles >= MIN_TILES],
        "model_m": [mb.noise_m for rb, mb in zip(real.bins, table, strict=True) if rb.tiles >= MIN_TILES],
        # the fitted noise before quantisation, sigma_w(z) z^2
        "before_levels_m": [s * z * z for z, s in p["disparity_noise"]],
    }
    return Calibration(
        camera, "sim.kinect", _plain(p), real, model, _kinect_table(real, model, p), curve, notes
    )


def _model_stats(
    real: DepthStats,
    table: tuple[NoiseBin, ...],
    lag_r: float,
    lag_c: float,
    keep: float,
    keep_sh: float,
    mixed: float,
    p: dict[str, Any],
) -> DepthStats:
    """The model's statistics as far as the synthetic fits measured them (the rest: the real ones)."""
    from dataclasses import replace

    return replace(
        real,
        bins=table,
        lag1_row=lag_r,
        lag1_col=lag_c,
        level_step=p.get("disparity_step"),
        level_offset=p.get("level_offset"),
        edge_keep=keep,
        edge_keep_shadow=keep_sh,
        mixed_fraction=mixed,
        min_depth_m=float(p["min_range"]),
    )


def _fmt_mm(v: float) -> str:
    return f"{v * 1e3:.2f} mm" if math.isfinite(v) else "-"


def _kinect_table(real: DepthStats, model: DepthStats, p: dict[str, Any]) -> list[tuple[str, str, str]]:
    rows = []
    for rb, mb in zip(real.bins, model.bins, strict=True):
        if rb.tiles >= MIN_TILES:
            rows.append(
                (
                    f"axial noise {rb.lo:.2f}-{rb.hi:.2f} m ({rb.tiles} tiles, median {rb.depth_m:.2f} m)",
                    _fmt_mm(rb.noise_m),
                    _fmt_mm(mb.noise_m),
                )
            )
    rows += [
        (
            "lag-1 correlation, rows / columns",
            f"{real.lag1_row:.2f} / {real.lag1_col:.2f}",
            f"{model.lag1_row:.2f} / {model.lag1_col:.2f}",
        ),
        (
            "level step in 1/z (1/m)",
            f"{real.level_step:.5g}" if real.level_step else "none",
            f"{p['disparity_step']:.5g}" if p.get("quantise") else "off",
        ),
        (
            "nearest depth (0.1 % quantile) / min_range",
            f"{real.min_depth_m:.2f} m",
            f"{p['min_range']:.2f} m",
        ),
        (
            "edges keeping their pixels, side away from the shadow",
            f"{real.edge_keep:.2f}",
            f"{model.edge_keep:.2f}",
        ),
        (
            "edges keeping their pixels, shadow side",
            f"{real.edge_keep_shadow:.2f}",
            f"{model.edge_keep_shadow:.2f}",
        ),
        ("depths between the surfaces at edges", f"{real.mixed_fraction:.3f}", f"{model.mixed_fraction:.3f}"),
        (
            "isolated holes on smooth surfaces per frame",
            f"{real.flat_holes_per_frame:.1f}",
            f"hole_rate {p['hole_rate']:.1f} per 640x480 frame",
        ),
    ]
    return rows


def _plain(value: Any) -> Any:
    """Numpy scalars and tuples -> plain Python (for YAML)."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


# ------------------------------------------------------------------------------------------------
# Time of flight: a flat wall
# ------------------------------------------------------------------------------------------------


def calibrate_tof(
    rec: Recording,
    modulation_hz: float = 20e6,
    wall_reflectivity: float = 0.9,
    integration_time_s: float = 0.008,
) -> Calibration:
    """Fit ``sim.tof`` noise and wiggling to a recording of a flat wall (see the module doc)."""
    from depthservo.sim_backends.sensor_models import C_LIGHT, PixelGrid

    grid = PixelGrid(rec.intrinsics)
    x, y = grid.x.astype(np.float64), grid.y.astype(np.float64)
    ray = grid.ray_norm.astype(np.float64)
    period = C_LIGHT / (2.0 * modulation_hz) / 4.0  # wiggling: 4th harmonic of the phase (module doc)
    k = 2.0 * math.pi / period
    samples: list[tuple[F64, F64, F64, F64]] = []  # (r measured, pixel rays x, y) per frame
    rng = np.random.default_rng(0)
    for z in rec.frames:
        valid = z > 0
        if valid.mean() < 0.3:
            continue
        idx = np.flatnonzero(valid)
        if idx.size > 6000:
            idx = rng.choice(idx, 6000, replace=False)
        r = z.ravel()[idx].astype(np.float64) * ray.ravel()[idx]
        samples.append((r, x.ravel()[idx], y.ravel()[idx], ray.ravel()[idx]))
    if len(samples) < 3:
        raise ConfigError(
            str(rec.path), "", "need at least 3 frames that see the wall over 30 % of the image"
        )
    # joint least squares: per frame a plane r = D / (p u_x + q u_y + u_z) along unit rays u, and
    # the wiggling a sin(k r) + b cos(k r) shared by all frames
    from scipy.optimize import least_squares

    start = []
    for r, xs, ys, rs in samples:
        n, d = _fit_plane(np.stack([xs, ys, np.ones_like(xs)], axis=1) * (r / rs)[:, None])
        start += [n[0] / n[2], n[1] / n[2], d / n[2]]
    units = [(xs / rs, ys / rs, 1.0 / rs) for _, xs, ys, rs in samples]

    def truth(theta: F64) -> list[F64]:
        return [
            theta[3 * f + 2] / (theta[3 * f] * ux + theta[3 * f + 1] * uy + uz)
            for f, (ux, uy, uz) in enumerate(units)
        ]

    def residuals(theta: F64) -> F64:
        a, b = theta[-2], theta[-1]
        return np.concatenate(
            [
                r - rt - a * np.sin(k * rt) - b * np.cos(k * rt)
                for (r, *_), rt in zip(samples, truth(theta), strict=True)
            ]
        )

    fit = least_squares(residuals, np.array([*start, 0.0, 0.0]), loss="soft_l1", f_scale=0.02)
    a, b = float(fit.x[-2]), float(fit.x[-1])
    amp = math.hypot(a, b)
    phase = math.atan2(b, a)  # a sin(kr) + b cos(kr) = amp sin(kr + phase)
    r_truth = truth(fit.x)
    # noise: residuals after the planes and the wiggling, each divided by the model's factor
    # r^2 / (rho cos theta) sqrt(t_ref / t_int), so that one sigma_ref explains every pixel
    dist, sig, pred = [], [], []
    normalised = []
    for f, ((r, xs, ys, rs), r_true) in enumerate(zip(samples, r_truth, strict=True)):
        n_f = np.array([fit.x[3 * f], fit.x[3 * f + 1], 1.0])
        n_f /= np.linalg.norm(n_f)
        cos_t = np.abs(np.stack([xs, ys, np.ones_like(xs)], axis=1) @ n_f) / rs
        e = r - r_true - amp * np.sin(k * r_true + phase)
        factor = r_true**2 / (wall_reflectivity * cos_t) * math.sqrt(0.008 / integration_time_s)
        normalised.append(e / factor)
        dist.append(float(np.median(r_true)))
        sig.append(_mad(e))
        pred.append(float(np.median(factor)))
    sigma_ref = _mad(np.concatenate(normalised))
    dist_a, sig_a, pred_a = np.array(dist), np.array(sig), np.array(pred) * sigma_ref
    params = {
        "modulation_hz": modulation_hz,
        "integration_time_s": integration_time_s,
        "sigma_ref_m": float(f"{sigma_ref:.4g}"),
        "wiggling_amplitude_m": float(f"{amp:.4g}"),
        "wiggling_phase_rad": round(phase, 4),
    }
    order = np.argsort(dist_a)
    curve = {
        "depth_m": [float(v) for v in dist_a[order]],
        "real_m": [float(v) for v in sig_a[order]],
        "model_m": [float(v) for v in pred_a[order]],
    }
    table = [
        ("frames used", f"{len(samples)}", ""),
        ("distances seen", f"{dist_a.min():.2f}-{dist_a.max():.2f} m", ""),
        (
            "noise at the nearest / farthest frame",
            f"{_fmt_mm(sig_a[order][0])} / {_fmt_mm(sig_a[order][-1])}",
            f"{_fmt_mm(curve['model_m'][0])} / {_fmt_mm(curve['model_m'][-1])}",
        ),
        (f"wiggling a sin(2 pi r / {period:.3f} m + phi)", f"a = {_fmt_mm(amp)}, phi = {phase:.2f} rad", ""),
    ]
    notes = [f"wall reflectivity taken as {wall_reflectivity} (--wall-reflectivity)"]
    if dist_a.max() - dist_a.min() < 0.5 * period:
        notes.append(
            f"the frames span {dist_a.max() - dist_a.min():.2f} m, less than half the wiggling period "
            f"({period:.2f} m): the wiggling fit is poorly constrained"
        )
    return Calibration("tof", "sim.tof", params, None, None, table, curve, notes)


def _mad(x: F64) -> float:
    """Robust standard deviation: 1.4826 median |x - median x|."""
    return 1.4826 * float(np.median(np.abs(x - np.median(x))))


def _fit_plane(pts: F64) -> tuple[F64, float]:
    """(unit normal n with n_z > 0, d) of the least-squares plane n.P = d (robust: two passes)."""
    keep = np.ones(len(pts), dtype=bool)
    n, d = np.array([0.0, 0.0, 1.0]), 1.0
    for _ in range(2):
        c = pts[keep].mean(axis=0)
        _, _, vt = np.linalg.svd(pts[keep] - c, full_matrices=False)
        n = vt[-1] if vt[-1][2] > 0 else -vt[-1]
        d = float(n @ c)
        e = pts @ n - d
        keep = np.abs(e) < 4.0 * 1.4826 * np.median(np.abs(e)) + 1e-9
    return n, d


# ------------------------------------------------------------------------------------------------
# Entry point and report
# ------------------------------------------------------------------------------------------------


def calibrate(
    path: str | Path, camera: str = "kinect", max_frames: int | None = None, **tof: Any
) -> Calibration:
    """Statistics of the recording at ``path``, fitted model parameters, the comparison."""
    if camera not in CAMERAS:
        raise ConfigError("calibrate-noise", "--camera", f"{camera!r}: use one of {', '.join(CAMERAS)}")
    rec = load_recording(path, max_frames)
    if camera == "tof":
        return calibrate_tof(rec, **tof)
    return calibrate_structured_light(rec, camera)


def write_calibration(cal: Calibration, out: str | Path) -> list[Path]:
    """``params.yaml`` (the device's ``params``), ``report.md`` (table) and ``noise_vs_depth.png``."""
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    params_path = folder / "params.yaml"
    doc = {
        "backend": cal.backend,
        "camera": cal.camera,
        "params": cal.params,
    }
    params_path.write_text(
        f"# fitted by depthservo calibrate-noise: use as the params of a {cal.backend} device\n"
        + yaml.safe_dump(_plain(doc), sort_keys=False),
        encoding="utf-8",
    )
    lines = [
        f"# Noise calibration: {cal.camera} -> {cal.backend}",
        "",
        "| statistic | recording | model |",
        "|---|---|---|",
    ]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in cal.table]
    if cal.notes:
        lines += ["", *[f"- {n}" for n in cal.notes]]
    lines += ["", "![noise vs depth](noise_vs_depth.png)", ""]
    report = folder / "report.md"
    report.write_text("\n".join(lines), encoding="utf-8")
    plot = folder / "noise_vs_depth.png"
    _plot(cal, plot)
    return [params_path, report, plot]


def _plot(cal: Calibration, path: Path) -> None:
    from depthservo.tools.plotting import new_figure, save

    fig, axes = new_figure(1, 1, 6.5, 4.2)
    ax = axes[0, 0]
    d = cal.curve.get("depth_m", [])
    ax.plot(d, [v * 1e3 for v in cal.curve.get("real_m", [])], "o-", label="recording")
    ax.plot(d, [v * 1e3 for v in cal.curve.get("model_m", [])], "s--", label="fitted model")
    if "before_levels_m" in cal.curve:
        ax.plot(
            d, [v * 1e3 for v in cal.curve["before_levels_m"]], ":", label="model noise before quantisation"
        )
    ax.set_yscale("log")
    ax.set_xlabel("depth (m)" if cal.camera != "tof" else "distance (m)")
    ax.set_ylabel("noise (mm)")
    ax.set_title(f"{cal.camera}: noise vs depth, recording against the fitted model", fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend()
    save(fig, path)
