"""Pure depth-sensor models: exact rendered geometry in, realistic measurements out (numpy only).

Kinect v1 (structured light), :class:`KinectModel` / :class:`KinectNoise`
    Calibrated against the real Kinect frames of TUM fr1/xyz (statistics of
    :mod:`depthservo.tools.sensor_stats`, fitted by ``depthservo calibrate-noise``; figures in
    docs/sensor_realism.md). Applied to the exact z-depth of every pixel, in this order:

    1. range: no measurement outside [0.5, 4.0] m (Khoshelham & Elberink, "Accuracy and
       resolution of Kinect depth data for indoor mapping applications", Sensors 12(2) 2012:
       0.5-5 m; TUM: 28 % of the measured pixels nearer than 0.8 m, the nearest at 0.57 m);
    2. missing data, deterministic: (a) grazing incidence, the angle between the surface normal
       (from the one-sided depth difference of smaller magnitude: the surface the pixel lies on,
       so that depth edges are not cut on both sides) and the viewing ray above
       ``max_incidence_deg`` (78 deg); (b) surfaces darker than ``min_reflectivity``; (c) the
       projector's shadow: with the IR projector at x = ``projector_offset_m`` (7.5 cm), a pixel
       u (disparity D = fx b / z) is lit only if no pixel u' > u of its row has a smaller
       projector coordinate u' - D(u') < u - D(u) (a scan-line occlusion test; the shadow falls
       on the side of near objects away from the projector, the left, fx b (1/z_near - 1/z_far)
       pixels wide). A depth image registered by the device to its colour camera
       (``registration_baseline_m`` b_r towards the projector, OpenNI) keeps the IR camera's pixels
       where they are but loses what the colour camera would see differently: the shadow
       narrows to the baseline b_p - b_r and the far surface b_r wide on the other side of near
       objects is lost. Row runs of at most ``hole_fill_px`` (px at 640) are filled (TUM: small
       shadows have no gap); (d) the margins ``invalid_border_px`` (registered images);
    3. depth edges (a 4-neighbour more than ``edge_jump_w`` away in 1/z): the edge pixels take the
       depth of a neighbour displaced by rint(N(0, sigma_L)) px, sigma_L = (0.8 + 0.035 theta /
       (pi/2 - theta)) px at 640 x 480 (Nguyen, Izadi & Lovell, "Modeling Kinect sensor noise for
       improved 3D reconstruction and tracking", 3DIMPVT 2012, lateral noise measured on edges),
       so edges jitter but continuous surfaces get no lateral term (it would add depth noise on
       tilted planes, absent in the real data); with probability ``mixed_pixels`` an edge pixel
       reads an inverse depth between its own and the neighbour's across the edge (the matching
       window straddles both surfaces);
    4. noise in inverse depth (disparity): w = 1/z + sigma_w(z) n + the grazing term, with
       sigma_w(z) interpolated between the fitted knots ``disparity_noise`` (TUM: about
       1.5e-3 1/m, i.e. sigma_z = sigma_w z^2 ~ 1.2 mm at 0.9 m before quantisation; a constant
       disparity noise gives the z^2 law of Khoshelham & Elberink) and n a unit Gaussian field
       correlated along rows and columns (``noise_corr_px``, a separable Gaussian filter of white
       noise: TUM lag-1 correlation 0.64 along rows, 0.49 along columns); the grazing term is
       Nguyen et al.'s 0.0001 m / sqrt(z) theta^2 / (pi/2 - theta)^2, divided by z^2;
    5. quantisation to evenly spaced levels in 1/z: w = level_offset + rint((w - level_offset) /
       s) s, s = ``disparity_step`` = 2.881e-3 1/m measured on TUM (libfreenect's published fit
       z = 1 / (raw * -0.0030711016 + 3.3309495161) is 6.6 % coarser); the depth step is
       s z^2 / (1 - s z) (2.9 mm at 1 m, 12 mm at 2 m). The noise of step 4 is fitted to already
       quantised data by simulating the quantisation, so the rounding variance is not counted
       twice. Then z = 1/w, rounded to ``depth_unit_m`` (OpenNI's millimetres; 0 = none);
    6. random losses: edge pixels lost in runs along the edge (``edge_dropout``, a smooth field
       of correlation ``edge_dropout_px`` thresholded: TUM has few isolated holes), isolated
       one-pixel holes (``hole_rate`` per 640 x 480 frame, Poisson), blotches covering
       ``surface_dropout`` of every surface and, on surfaces darker than ``dark_reflectivity``,
       a fraction growing to all of it at ``min_reflectivity``.

    Images smaller than 640 x 480 are the device's image sampled (every second pixel at 320 x 240):
    correlation lengths and widths in pixels scale with the width, noise levels do not.

Time of flight (SwissRanger-like), :class:`ToFModel` / :class:`ToFNoise`
    r = z |(x, y, 1)| is the radial distance along the pixel's ray.

    1. amplitude a = rho cos(theta) / r^2 (rho: IR reflectivity of the surface, r in m), reported
       as A = ``amplitude_gain`` a t_int / t_ref;
    2. flying pixels: at depth edges (a 4-neighbour farther than ``flying_jump_m``) the pixel mixes
       its own return with the neighbour's as phasors, S = (1 - w) a1 e^(i phi1) + w a2 e^(i phi2),
       phi = 4 pi f r / c, with a random coverage w ~ U(0, 1): the distance is arg(S) c / (4 pi f);
    3. noise: sigma_r = ``sigma_ref_m`` sqrt(t_ref / t_int) / a (grows as the amplitude falls and
       as the integration time shortens; Foix et al. 2011); no measurement when a < ``min_amplitude``;
    4. multipath (option ``multipath``, off by default): light reaching the pixel's point after
       one diffuse bounce on the rest of the scene adds a later phasor, so distances near concave
       corners read long (single-bounce Lambertian model of Fuchs, "Multipath interference
       compensation in time-of-flight camera images", ICPR 2010; see :meth:`ToFNoise._multipath`);
    5. wiggling: a periodic systematic error a sin(2 pi r / (c / 8 f) + phi), four periods over the
       unambiguous range (odd harmonics of a non-sinusoidal modulation alias onto the fourth in
       four-phase sampling; Lindner & Kolb, "Lateral and depth calibration of PMD-distance
       sensors", ISVC 2006; Foix, Alenya & Torras, "Lock-in time-of-flight (ToF) cameras: a
       survey", IEEE Sensors Journal 11(9) 2011); a = ``wiggling_amplitude_m`` 1 cm by default (a
       documented default: centimetres are reported for PMD and SwissRanger cameras; square-wave
       correlation would give about 1 % of the unambiguous range);
    6. wrap-around: the measured distance is r mod (c / (2 f)) (7.49 m at 20 MHz), then converted
       back to z along the same ray.

    The frame period is readout + integration time: the integration time trades rate for noise.

Noise off (``noise=False`` on the camera): the Kinect returns the exact z inside its range, the
time-of-flight camera the exact (wrapped) distance of every pixel that sees a surface.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import cv2
import numpy as np
from numpy.typing import NDArray

from depthservo.hal.types import CameraIntrinsics

F32 = NDArray[np.float32]
C_LIGHT = 299_792_458.0

# ------------------------------------------------------------------------------------------------
# Shared geometry
# ------------------------------------------------------------------------------------------------


@dataclass
class PixelGrid:
    """Normalised coordinates and ray norms of every pixel of one camera (float32)."""

    intrinsics: CameraIntrinsics
    x: F32 = field(init=False)
    y: F32 = field(init=False)
    ray_norm: F32 = field(init=False)

    def __post_init__(self) -> None:
        xg, yg = self.intrinsics.normalised_grid()
        self.x = np.ascontiguousarray(xg, dtype=np.float32)
        self.y = np.ascontiguousarray(yg, dtype=np.float32)
        self.ray_norm = np.sqrt(self.x * self.x + self.y * self.y + 1.0).astype(np.float32)


def _central_diff(z: F32) -> tuple[F32, F32]:
    """dz/du and dz/dv by central differences (one-sided at the borders)."""
    du = np.empty_like(z)
    dv = np.empty_like(z)
    du[:, 1:-1] = (z[:, 2:] - z[:, :-2]) * 0.5
    du[:, 0] = z[:, 1] - z[:, 0]
    du[:, -1] = z[:, -1] - z[:, -2]
    dv[1:-1] = (z[2:] - z[:-2]) * 0.5
    dv[0] = z[1] - z[0]
    dv[-1] = z[-1] - z[-2]
    return du, dv


def _robust_diff(z: F32) -> tuple[F32, F32]:
    """dz/du and dz/dv by the one-sided difference of smaller magnitude (the surface the pixel is on)."""

    def along(d: F32, axis: int) -> F32:
        # d: forward differences along ``axis`` (one element shorter than z)
        out = np.empty_like(z)
        if axis == 1:
            back, fwd = d[:, :-1], d[:, 1:]
            out[:, 1:-1] = np.where(np.abs(fwd) < np.abs(back), fwd, back)
            out[:, 0], out[:, -1] = d[:, 0], d[:, -1]
        else:
            back, fwd = d[:-1], d[1:]
            out[1:-1] = np.where(np.abs(fwd) < np.abs(back), fwd, back)
            out[0], out[-1] = d[0], d[-1]
        return out

    return along(z[:, 1:] - z[:, :-1], 1), along(z[1:] - z[:-1], 0)


def incidence_cos(z: F32, grid: PixelGrid, robust: bool = False) -> F32:
    """cos of the angle between the surface normal and the viewing ray, from the depth map.

    For P = z (x, y, 1): dP/du x dP/dv is parallel to n' = (-gu, -gv, gu x + gv y + z) with
    gu = fx dz/du, gv = fy dz/dv, and n'.(x, y, 1) = z, hence cos(theta) = z / (|n'| |(x, y, 1)|).
    With central differences (default) depth discontinuities give huge gradients, so cos -> 0 on
    both sides of an edge; ``robust`` uses the smaller one-sided difference instead, which gives the
    normal of the surface the pixel lies on. Pixels without depth give 0.
    """
    k = grid.intrinsics
    du, dv = _robust_diff(z) if robust else _central_diff(z)
    gu = du * np.float32(k.fx)
    gv = dv * np.float32(k.fy)
    nz = gu * grid.x + gv * grid.y + z
    norm = np.sqrt(gu * gu + gv * gv + nz * nz) * grid.ray_norm
    with np.errstate(divide="ignore", invalid="ignore"):
        c = np.where(norm > 0, z / norm, 0.0).astype(np.float32)
    c[z <= 0] = 0.0
    return c


class FastRandom:
    """Fast i.i.d. draws from a numpy Generator: uniform 16-bit integers and Gaussians.

    Gaussians come from the inverse normal CDF tabulated at the 65536 midpoints
    Phi^-1((i + 0.5) / 65536), indexed by uniform 16-bit integers: a discrete approximation of
    N(0, 1) truncated at +-4.3 sigma (variance 0.99998, rescaled to 1), about 5x faster than
    ``Generator.standard_normal`` on float32 images. Deterministic for a seeded generator.
    """

    _LUT: ClassVar[NDArray[np.float32] | None] = None

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self._lut = FastRandom._table()

    @staticmethod
    def _table() -> NDArray[np.float32]:
        """The inverse-CDF table, computed once per process."""
        if FastRandom._LUT is None:
            from scipy.special import ndtri

            lut = ndtri((np.arange(65536) + 0.5) / 65536.0)
            FastRandom._LUT = (lut / lut.std()).astype(np.float32)
        return FastRandom._LUT

    def uint16(self, shape: tuple[int, ...]) -> NDArray[np.uint16]:
        n = int(np.prod(shape))
        raw = self.rng.bit_generator.random_raw((n + 3) // 4)
        return np.asarray(raw, dtype=np.uint64).view(np.uint16)[:n].reshape(shape)

    def normal(self, shape: tuple[int, ...]) -> F32:
        return np.take(self._lut, self.uint16(shape))

    def bernoulli(self, shape: tuple[int, ...], prob: float) -> NDArray[np.bool_]:
        """True with probability ``prob`` (to 1/65536)."""
        return self.uint16(shape) < np.uint16(min(max(prob, 0.0), 1.0) * 65535.0 + 0.5)


def _dilate4(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    out = mask.copy()
    out[1:] |= mask[:-1]
    out[:-1] |= mask[1:]
    out[:, 1:] |= mask[:, :-1]
    out[:, :-1] |= mask[:, 1:]
    return out


# ------------------------------------------------------------------------------------------------
# Kinect v1
# ------------------------------------------------------------------------------------------------

#: libfreenect raw disparity -> depth: z = 1 / (raw * DISPARITY_A + DISPARITY_B) (OpenKinect).
DISPARITY_A = -0.0030711016
DISPARITY_B = 3.3309495161

#: Level step in inverse depth measured on the TUM fr1/xyz Kinect frames (1/m):
#: depthservo.tools.sensor_stats.fit_levels over the distinct depths farther than 1 m.
TUM_LEVEL_STEP = 2.8809e-3
#: Inverse depth of one of those levels (1/m), same fit.
TUM_LEVEL_OFFSET = 0.257449
#: Disparity noise sigma_w (1/m, before quantisation) at depths z (m), fitted to the TUM fr1/xyz
#: tile statistics by ``depthservo calibrate-noise`` (see docs/sensor_realism.md).
TUM_DISPARITY_NOISE: tuple[tuple[float, float], ...] = (
    (0.628, 1.713e-3),
    (0.729, 1.749e-3),
    (0.896, 1.493e-3),
    (1.077, 1.460e-3),
    (1.313, 1.484e-3),
    (1.666, 1.177e-3),
    (2.293, 2.109e-3),
    (2.932, 0.827e-3),
    (3.062, 1.098e-3),
)


@dataclass(frozen=True)
class KinectModel:
    """Parameters of the Kinect v1 model (the defaults and their sources: :class:`KinectParams`)."""

    min_range: float = 0.5
    max_range: float = 4.0
    disparity_noise: tuple[tuple[float, float], ...] = TUM_DISPARITY_NOISE
    noise_corr_px: tuple[float, float] = (1.28, 0.86)
    axial_angle_coeff: float = 0.0001
    lateral_px: float = 0.8
    lateral_angle_coeff: float = 0.035
    reference_width: int = 640
    disparity_step: float = TUM_LEVEL_STEP
    level_offset: float = TUM_LEVEL_OFFSET
    quantise: bool = True
    depth_unit_m: float = 0.0
    projector_offset_m: float = 0.075
    registration_baseline_m: float = 0.0
    hole_fill_px: float = 3.0
    invalid_border_px: tuple[int, int, int, int] = (0, 0, 0, 0)
    max_incidence_deg: float = 78.0
    min_reflectivity: float = 0.05
    edge_jump_w: float = 0.02
    edge_dropout: float = 0.3
    edge_dropout_px: float = 3.0
    mixed_pixels: float = 0.05
    hole_rate: float = 6.5
    surface_dropout: float = 0.0
    dropout_blob_px: float = 4.0
    dark_reflectivity: float = 0.12

    def sigma_w(self, z: NDArray[np.floating] | float) -> NDArray:
        """Disparity (inverse-depth) noise before quantisation (1/m), interpolated in z."""
        zs, ss = zip(*self.disparity_noise, strict=True)
        return np.interp(np.asarray(z, dtype=np.float64), zs, ss)

    def sigma_z(self, z: NDArray[np.floating] | float) -> NDArray:
        """Axial noise before quantisation (m): sigma_w z^2 (first order in sigma_w z)."""
        z = np.asarray(z, dtype=np.float64)
        return self.sigma_w(z) * z * z

    def quantisation_step(self, z: NDArray[np.floating] | float) -> NDArray:
        """Depth step between neighbouring levels at z: s z^2 / (1 - s z) (m), s the step in 1/z."""
        z = np.asarray(z, dtype=np.float64)
        s = self.disparity_step
        return s * z**2 / (1.0 - s * z)

    def quantise_inverse(self, w: NDArray[np.floating]) -> NDArray:
        """Inverse depth rounded to the nearest level ``level_offset + n disparity_step``."""
        s, b = self.disparity_step, self.level_offset
        return b + np.rint((np.asarray(w) - b) / s) * s

    def total_sigma(self, z: float) -> float:
        """Standard deviation of the measured depth of a plane at z with quantisation (Sheppard).

        sqrt(sigma_z^2 + step^2 / 12): exact for a plane whose depth varies over many levels, and
        to a few per cent on a fronto-parallel one when sigma_z > step / 2.
        """
        s = float(self.sigma_z(z))
        q = float(self.quantisation_step(z)) if self.quantise else 0.0
        return math.sqrt(s * s + q * q / 12.0 + self.depth_unit_m**2 / 12.0)


def _unit_kernel(sigma: float) -> NDArray[np.float32]:
    """1-D Gaussian kernel of standard deviation ``sigma`` (px) scaled to unit energy (sum k^2 = 1)."""
    if sigma < 0.15:
        return np.ones(1, dtype=np.float32)
    r = max(1, math.ceil(3.0 * sigma))
    x = np.arange(-r, r + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    return (k / np.sqrt(np.sum(k * k))).astype(np.float32)


def correlated_normal(white: F32, sigma_u: float, sigma_v: float) -> F32:
    """Unit-variance Gaussian field: white N(0, 1) noise filtered by a separable Gaussian.

    The kernels have unit energy, so the field keeps unit variance; its correlation at lag d is
    exp(-d^2 / (4 sigma^2)) along each axis (for sigma of a pixel or more).
    """
    ku, kv = _unit_kernel(sigma_u), _unit_kernel(sigma_v)
    if ku.size == 1 and kv.size == 1:
        return white
    return np.asarray(
        cv2.sepFilter2D(white, cv2.CV_32F, ku, kv, borderType=cv2.BORDER_REFLECT), dtype=np.float32
    )


def smooth_normal(fast: FastRandom, shape: tuple[int, int], sigma: float) -> F32:
    """A unit-variance smooth Gaussian field of correlation length ``sigma`` (px), drawn on a grid
    coarser by floor(sigma) and interpolated (bilinear) to ``shape``."""
    step = max(1, int(sigma))
    if step == 1:
        return correlated_normal(fast.normal(shape), sigma, sigma)
    h, w = shape
    ch, cw = -(-h // step) + 1, -(-w // step) + 1
    coarse = correlated_normal(fast.normal((ch, cw)), sigma / step, sigma / step)
    up = cv2.resize(coarse, (cw * step, ch * step), interpolation=cv2.INTER_LINEAR)
    return np.ascontiguousarray(up[:h, :w])


def _drop_short_runs(mask: NDArray[np.bool_], max_len: int) -> NDArray[np.bool_]:
    """``mask`` without its runs along rows of at most ``max_len`` pixels."""
    if max_len <= 0 or not np.any(mask):
        return mask
    h, w = mask.shape
    padded = np.zeros((h, w + 2), dtype=np.int8)
    padded[:, 1:-1] = mask
    d = np.diff(padded, axis=1)
    rs, cs = np.nonzero(d == 1)
    _, ce = np.nonzero(d == -1)  # same order: row-major, one end per start
    short = (ce - cs) <= max_len
    out = mask.copy()
    for length in np.unique(ce[short] - cs[short]):
        sel = short & ((ce - cs) == length)
        for k in range(int(length)):
            out[rs[sel], cs[sel] + k] = False
    return out


def scanline_occlusion(z: F32, u: F32, disparity_m_px: float) -> NDArray[np.bool_]:
    """Pixels hidden from a point at x = b in the camera frame, ``disparity_m_px`` = fx b (px m).

    A pixel u (disparity D = fx b / z) is seen from x = b > 0 only if no pixel u' > u of its row has
    a smaller coordinate u' - D(u') < u - D(u) (a scan-line occlusion test along the epipolar
    line); for b < 0 the mirror test (pixels u' < u with u' + |D(u')| > u + |D(u)|).
    """
    if disparity_m_px == 0.0:
        return np.zeros(z.shape, dtype=bool)
    with np.errstate(divide="ignore"):
        disp = np.where(z > 0, np.float32(abs(disparity_m_px)) / z, np.float32(0.0))
    if disparity_m_px > 0:
        xp = u - disp
        xp[z <= 0] = np.inf
        suffix = np.minimum.accumulate(xp[:, ::-1], axis=1)[:, ::-1]
        nxt = np.full_like(xp, np.inf)
        nxt[:, :-1] = suffix[:, 1:]
        return xp > nxt + np.float32(1e-3)
    xp = u + disp
    xp[z <= 0] = -np.inf
    prefix = np.maximum.accumulate(xp, axis=1)
    prv = np.full_like(xp, -np.inf)
    prv[:, 1:] = prefix[:, :-1]
    return xp < prv - np.float32(1e-3)


class KinectNoise:
    """Applies a :class:`KinectModel` to exact depth maps of one camera (pre-computed grids)."""

    def __init__(self, model: KinectModel, intrinsics: CameraIntrinsics, scale: float | None = None) -> None:
        self.model = model
        self.grid = PixelGrid(intrinsics)
        h, w = intrinsics.shape
        # this image's pixels per reference pixel (given for synthetic images of another size)
        self.scale = w / model.reference_width if scale is None else scale
        self._u = np.ascontiguousarray(np.broadcast_to(np.arange(w, dtype=np.int32), (h, w)))
        self._v = np.ascontiguousarray(np.broadcast_to(np.arange(h, dtype=np.int32)[:, None], (h, w)))
        self._u_f = self._u.astype(np.float32)
        c = np.clip(np.arange(4096, dtype=np.float64) / 4095.0, 0.0, 1.0)
        th = np.minimum(np.arccos(c), math.radians(model.max_incidence_deg))
        self._ratio_lut = (th / (math.pi / 2 - th)).astype(np.float32)
        self._cos_max = np.float32(math.cos(math.radians(model.max_incidence_deg)))
        self._fast_rng: FastRandom | None = None
        # sigma_w(z) tabulated on 1 cm steps from 0 to 8 m
        self._sig_lut = model.sigma_w(np.arange(801) * 0.01).astype(np.float32)
        from scipy.special import ndtri

        self._blob_threshold = (
            float(ndtri(1.0 - model.surface_dropout)) if model.surface_dropout > 0 else math.inf
        )
        self._edge_threshold = (
            float(ndtri(1.0 - model.edge_dropout)) if 0 < model.edge_dropout < 1 else -math.inf
        )

    # -- pieces ---------------------------------------------------------------------------------
    def exact(self, z: F32) -> F32:
        """Noise off: the exact depth inside the range, 0 elsewhere."""
        m = self.model
        out = z.copy()
        out[(z < m.min_range) | (z > m.max_range)] = 0.0
        return out

    def shadow_mask(self, z: F32) -> NDArray[np.bool_]:
        """Pixels without a measurement for geometric reasons (see the module doc, step 3).

        The projector's shadow, seen from the depth camera, or, for a depth image the device
        registers to its colour camera (``registration_baseline_m`` b_r towards the projector),
        the shadow seen from there (baseline b_p - b_r) and the far surface the depth camera does
        not see, b_r wide, on the other side of near objects; row runs of at most
        ``hole_fill_px`` (reference pixels) are filled.
        """
        m = self.model
        fx = float(self.grid.intrinsics.fx)
        mask = scanline_occlusion(z, self._u_f, fx * (m.projector_offset_m - m.registration_baseline_m))
        if m.registration_baseline_m != 0.0:
            mask |= scanline_occlusion(z, self._u_f, -fx * m.registration_baseline_m)
        return _drop_short_runs(mask, math.floor(m.hole_fill_px * self.scale + 1e-9))

    def depth_edges(self, z: F32) -> NDArray[np.bool_]:
        """Pixels on a depth edge of the exact map: a 4-neighbour's inverse depth differs by more
        than ``edge_jump_w`` (1/m; "nothing" counts as 1/z = 0)."""
        with np.errstate(divide="ignore"):
            w = np.where(z > 0, np.float32(1.0) / z, np.float32(0.0)).astype(np.float32)
        thr = np.float32(self.model.edge_jump_w)
        jump_u = np.abs(w[:, 1:] - w[:, :-1]) > thr
        jump_v = np.abs(w[1:] - w[:-1]) > thr
        edge = np.zeros(z.shape, dtype=bool)
        edge[:, 1:] |= jump_u
        edge[:, :-1] |= jump_u
        edge[1:] |= jump_v
        edge[:-1] |= jump_v
        return edge & (z > 0)

    @staticmethod
    def across_edge(z: F32, vv: NDArray[np.intp], uu: NDArray[np.intp]) -> F32:
        """Inverse depth of the 4-neighbour across the largest inverse-depth jump at pixels (vv, uu)."""
        h, w = z.shape
        with np.errstate(divide="ignore"):
            own = np.where(z[vv, uu] > 0, np.float32(1.0) / z[vv, uu], np.float32(0.0))
        best = np.zeros(vv.shape, dtype=np.float32)
        out = own.copy()
        for dv, du in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            nz = z[np.clip(vv + dv, 0, h - 1), np.clip(uu + du, 0, w - 1)]
            with np.errstate(divide="ignore"):
                nb = np.where(nz > 0, np.float32(1.0) / nz, np.float32(0.0))
            diff = np.abs(nb - own)
            take = diff > best
            best = np.where(take, diff, best)
            out = np.where(take, nb, out)
        return out.astype(np.float32)

    def _fast(self, rng: np.random.Generator) -> FastRandom:
        if self._fast_rng is None or self._fast_rng.rng is not rng:
            self._fast_rng = FastRandom(rng)
        return self._fast_rng

    # -- the model --------------------------------------------------------------------------------
    def missing_mask(self, z: F32, cos: F32, reflectivity: F32 | None = None) -> NDArray[np.bool_]:
        """Pixels without a measurement before the random drop-outs (module doc, steps 1-3)."""
        m = self.model
        missing = (z < m.min_range) | (z > m.max_range) | (cos < self._cos_max)
        missing |= self.shadow_mask(z)
        if reflectivity is not None:
            missing |= reflectivity < np.float32(m.min_reflectivity)
        if any(m.invalid_border_px):
            h, w = z.shape
            left, right, top, bottom = (round(b * self.scale) for b in m.invalid_border_px)
            missing[:, :left] = True
            missing[:, w - right :] = True
            missing[:top] = True
            missing[h - bottom :] = True
        return missing

    def apply(self, z: F32, rng: np.random.Generator, reflectivity: F32 | None = None) -> F32:
        """A noisy measurement of the exact depth map ``z`` (float32, 0 = nothing)."""
        m = self.model
        h, w = z.shape
        fast = self._fast(rng)
        cos = incidence_cos(z, self.grid, robust=True)
        missing = self.missing_mask(z, cos, reflectivity)
        edge = self.depth_edges(z)
        zm = np.where(missing, np.float32(0.0), z)
        ratio = np.take(self._ratio_lut, (np.clip(cos, 0.0, 1.0) * np.float32(4095.0)).astype(np.int32))
        if m.lateral_px > 0 and np.any(edge):
            zm = self._lateral(zm, _dilate4(edge), ratio, fast)
        valid = zm > 0
        with np.errstate(divide="ignore"):
            wv = np.where(valid, np.float32(1.0) / zm, np.float32(1.0)).astype(np.float32)
        if m.mixed_pixels > 0:
            vv, uu = np.nonzero(edge & valid)
            pick = fast.bernoulli(vv.shape, m.mixed_pixels)
            vv, uu = vv[pick], uu[pick]
            if vv.size:
                across = self.across_edge(z, vv, uu)
                ok = across > 0
                vv, uu, across = vv[ok], uu[ok], across[ok]
                t = np.float32(0.2) + np.float32(0.6) * rng.random(vv.size, dtype=np.float32)
                wv[vv, uu] += t * (across - wv[vv, uu])
        out = self.measure_inverse(wv, zm, valid, fast, ratio)
        out[self._dropouts(edge & valid, (h, w), fast, rng, reflectivity)] = 0.0
        return out

    def measure_inverse(
        self, wv: F32, zm: F32, valid: NDArray[np.bool_], fast: FastRandom, ratio: F32 | None = None
    ) -> F32:
        """Depth from the inverse depth ``wv`` of the ``valid`` pixels: noise, levels, output units.

        w' = w + sigma_w(z) n, n a unit Gaussian field correlated over ``noise_corr_px``
        (structured light matches a correlation window: neighbouring disparities share errors),
        plus the grazing term; w' rounded to the nearest level; z = 1 / w' rounded to
        ``depth_unit_m``. Modifies ``wv``.
        """
        m = self.model
        h, w = wv.shape
        su, sv = m.noise_corr_px
        noise = correlated_normal(fast.normal((h, w)), su * self.scale, sv * self.scale)
        zi = np.clip((zm * np.float32(100.0)).astype(np.int32), 0, self._sig_lut.size - 1)
        sig = np.take(self._sig_lut, zi)
        if m.axial_angle_coeff > 0 and ratio is not None:  # grazing term (m), as inverse depth: / z^2
            zs = np.where(valid, zm, np.float32(1.0))
            sig = sig + np.float32(m.axial_angle_coeff) * ratio * ratio / (zs * zs * np.sqrt(zs))
        wv += sig * noise
        if m.quantise:
            s, b = np.float32(m.disparity_step), np.float32(m.level_offset)
            wv -= b
            wv /= s
            np.rint(wv, out=wv)
            wv *= s
            wv += b
        with np.errstate(divide="ignore", invalid="ignore"):
            out = np.where(valid & (wv > 0), np.float32(1.0) / wv, np.float32(0.0)).astype(np.float32)
        if m.depth_unit_m > 0:
            unit = np.float32(m.depth_unit_m)
            out = (np.rint(out / unit) * unit).astype(np.float32)
        return out

    def _lateral(self, zm: F32, where: NDArray[np.bool_], ratio: F32, fast: FastRandom) -> F32:
        """Edge pixels take the depth of a neighbour displaced by rint(N(0, sigma_L)) pixels.

        sigma_L = (lateral_px + lateral_angle_coeff theta / (pi/2 - theta)) reference pixels
        (Nguyen, Izadi & Lovell 2012, measured on the edges of a plane): only pixels next to a
        depth edge move, the edge's position jitters; on a continuous surface a displaced sample
        would only add depth noise (none in the real data on tilted planes).
        """
        m = self.model
        h, w = zm.shape
        vv, uu = np.nonzero(where)
        sig = (np.float32(m.lateral_px) + np.float32(m.lateral_angle_coeff) * ratio[vv, uu]) * np.float32(
            self.scale
        )
        n = vv.size
        du = np.rint(fast.normal((n,)) * sig).astype(np.int32)
        dv = np.rint(fast.normal((n,)) * sig).astype(np.int32)
        out = zm.copy()
        out[vv, uu] = zm[np.clip(vv + dv, 0, h - 1), np.clip(uu + du, 0, w - 1)]
        return out

    def _dropouts(
        self,
        edge: NDArray[np.bool_],
        shape: tuple[int, int],
        fast: FastRandom,
        rng: np.random.Generator,
        reflectivity: F32 | None = None,
    ) -> NDArray[np.bool_]:
        """Edge pixels lost, isolated holes, blotches on surfaces and on dark ones (module doc, step 7).

        Blotches: a smooth field (correlation ``dropout_blob_px``) above a threshold covers the
        fraction ``surface_dropout`` of every surface, and on surfaces darker than
        ``dark_reflectivity`` a fraction growing linearly to all of it at ``min_reflectivity``
        (the projected pattern fades into the sensor noise: patchy, ragged losses).
        """
        m = self.model
        h, w = shape
        drop = np.zeros(shape, dtype=bool)
        if m.edge_dropout > 0 and np.any(edge):
            # lost in runs along the edge: a smooth field over the image, thresholded at the edges
            field = smooth_normal(fast, shape, m.edge_dropout_px * self.scale)
            drop = edge & (field > np.float32(self._edge_threshold))
        if m.hole_rate > 0:
            # one-pixel holes of the reference image; a sampled image keeps those on its pixels
            n = int(rng.poisson(m.hole_rate * (h * w) / (480.0 * 640.0)))
            if n:
                drop[rng.integers(0, h, n), rng.integers(0, w, n)] = True
        dark = None
        if reflectivity is not None and m.dark_reflectivity > m.min_reflectivity:
            span = np.float32(m.dark_reflectivity - m.min_reflectivity)
            dark = np.clip((np.float32(m.dark_reflectivity) - reflectivity) / span, 0.0, 1.0)
            if not np.any(dark > 0):
                dark = None
        if m.surface_dropout > 0 or dark is not None:
            field = smooth_normal(fast, shape, m.dropout_blob_px * self.scale)
            if dark is None:
                drop |= field > np.float32(self._blob_threshold)
            else:
                from scipy.special import ndtri

                frac = np.maximum(dark, np.float32(m.surface_dropout))
                thr = ndtri(1.0 - np.clip(frac, 1e-6, 1.0 - 1e-6)).astype(np.float32)
                drop |= field > thr
        return drop


# ------------------------------------------------------------------------------------------------
# Time of flight
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ToFModel:
    """Parameters of the time-of-flight model (see the module doc).

    Only the resolution, the 20 MHz modulation (7.5 m unambiguous range) and the calibration
    (fx ~ 250.3) come from the references; the noise constants are documented defaults.
    """

    modulation_hz: float = 20e6
    integration_time_s: float = 0.008
    reference_integration_s: float = 0.008
    readout_s: float = 0.025
    sigma_ref_m: float = 0.002
    min_amplitude: float = 0.004
    amplitude_gain: float = 1000.0
    flying_pixels: bool = True
    flying_jump_m: float = 0.05
    wiggling_amplitude_m: float = 0.01
    wiggling_phase_rad: float = 0.0
    multipath: bool = False
    multipath_patch_px: int = 12

    @property
    def wiggling_period(self) -> float:
        """Period of the wiggling error in distance: a quarter of the unambiguous range (m)."""
        return self.unambiguous_range / 4.0

    def wiggling(self, r: NDArray[np.floating] | float) -> NDArray:
        """Systematic distance error a sin(2 pi r / (c / 8 f) + phi) (m) at true distance r."""
        r = np.asarray(r, dtype=np.float64)
        return self.wiggling_amplitude_m * np.sin(
            2.0 * math.pi * r / self.wiggling_period + self.wiggling_phase_rad
        )

    @property
    def unambiguous_range(self) -> float:
        """c / (2 f) (m)."""
        return C_LIGHT / (2.0 * self.modulation_hz)

    @property
    def frame_period(self) -> float:
        """Readout plus integration time (s)."""
        return self.readout_s + self.integration_time_s

    def sigma_r(self, amplitude_norm: NDArray[np.floating] | float) -> NDArray:
        """Distance noise (m) at normalised amplitude a = rho cos(theta) / r^2."""
        a = np.maximum(np.asarray(amplitude_norm, dtype=np.float64), 1e-9)
        return self.sigma_ref_m * math.sqrt(self.reference_integration_s / self.integration_time_s) / a


class ToFNoise:
    """Applies a :class:`ToFModel` to exact depth maps of one camera."""

    def __init__(self, model: ToFModel, intrinsics: CameraIntrinsics) -> None:
        self.model = model
        self.grid = PixelGrid(intrinsics)

    def measure(
        self, z: F32, reflectivity: F32, rng: np.random.Generator | None, noise: bool = True
    ) -> tuple[F32, F32]:
        """(measured z, amplitude image) from the exact z-depth and the IR reflectivity per pixel."""
        m = self.model
        hit = z > 0
        r = z * self.grid.ray_norm
        cos = incidence_cos(z, self.grid, robust=True)
        with np.errstate(divide="ignore", invalid="ignore"):
            a = np.where(hit, reflectivity * np.maximum(cos, np.float32(0.0)) / (r * r), np.float32(0.0))
        a = a.astype(np.float32)
        r_u = np.float32(m.unambiguous_range)
        if noise and rng is not None:
            if m.multipath:
                r, a = self._multipath(z, r, a, reflectivity, hit)
            if m.flying_pixels:
                r, a = self._flying(r, a, hit, rng)
            if m.wiggling_amplitude_m != 0.0:
                kw = np.float32(2.0 * math.pi / m.wiggling_period)
                r = r + np.float32(m.wiggling_amplitude_m) * np.sin(kw * r + np.float32(m.wiggling_phase_rad))
            sigma = np.float32(m.sigma_ref_m * math.sqrt(m.reference_integration_s / m.integration_time_s))
            sig = sigma / np.maximum(a, np.float32(1e-6))
            sig = np.minimum(sig, np.float32(r_u))
            r = r + sig * rng.standard_normal(z.shape, dtype=np.float32)
            valid = hit & (a >= np.float32(m.min_amplitude))
        else:
            valid = hit
        r_m = np.mod(r, r_u)
        z_m = np.where(valid, r_m / self.grid.ray_norm, np.float32(0.0)).astype(np.float32)
        gain = np.float32(m.amplitude_gain * m.integration_time_s / m.reference_integration_s)
        return z_m, (a * gain).astype(np.float32)

    def _multipath(self, z: F32, r: F32, a: F32, refl: F32, hit: NDArray[np.bool_]) -> tuple[F32, F32]:
        """Add the light that reaches each pixel's surface point through one diffuse bounce.

        The single-bounce Lambertian model of Fuchs ("Multipath interference compensation in
        time-of-flight camera images", ICPR 2010): the scene is cut into patches of
        ``multipath_patch_px`` pixels (point Q_j, normal n_j, area A_j, reflectivity rho_j); a
        patch lit by the camera's source (irradiance cos(theta_j) / |Q_j|^2) re-emits radiance
        rho_j E_j / pi, which lights the pixel's point P with cos(alpha_j) cos(beta) A_j / d^2
        (both surfaces facing each other: concave corners; no occlusion test). The pixel sums the
        direct phasor a e^(i 4 pi f r / c) and rho_P times the indirect ones, phase 2 pi f
        (|Q_j| + d + r) / c: its distance becomes longer near concave corners.
        """
        m = self.model
        h, w = z.shape
        b = max(2, int(m.multipath_patch_px))
        g = self.grid
        pts = np.stack([g.x * z, g.y * z, z], axis=-1).astype(np.float64)
        du, dv = _robust_diff(z)
        k = g.intrinsics
        gu, gv = du * k.fx, dv * k.fy
        nrm = np.stack([-gu, -gv, gu * g.x + gv * g.y + z], axis=-1).astype(np.float64)
        nrm /= np.maximum(np.linalg.norm(nrm, axis=-1, keepdims=True), 1e-12)
        nrm *= -1.0  # towards the camera (n . P < 0)
        cos_cam = np.where(hit, np.clip(a * r * r / np.maximum(refl, 1e-6), 0.0, 1.0), 0.0)
        # patch sums over b x b blocks
        hb, wb = h // b, w // b

        def blocks(x: NDArray) -> NDArray:
            x = x[: hb * b, : wb * b]
            return x.reshape(hb, b, wb, b, *x.shape[2:]).sum(axis=(1, 3))

        area_px = np.where(hit, z * z / (k.fx * k.fy * g.ray_norm * np.maximum(cos_cam, 0.05)), 0.0)
        wgt = hit.astype(np.float64)
        n_blk = blocks(wgt)
        ok = n_blk > 0.5 * b * b
        q = blocks(pts * wgt[..., None])[ok] / n_blk[ok][:, None]
        nq = blocks(nrm * wgt[..., None])[ok]
        nq /= np.maximum(np.linalg.norm(nq, axis=-1, keepdims=True), 1e-12)
        area = blocks(area_px)[ok]
        rho = blocks(refl * wgt)[ok] / n_blk[ok]
        dq = np.linalg.norm(q, axis=-1)
        e_q = np.clip(-np.sum(nq * q, axis=-1) / dq, 0.0, 1.0) / (dq * dq)
        radiance = rho * e_q / math.pi * area  # (J,) times A_j
        idx = np.flatnonzero(hit)
        p_i = pts.reshape(-1, 3)[idx]
        n_i = nrm.reshape(-1, 3)[idx]
        kf = 2.0 * math.pi * m.modulation_hz / C_LIGHT
        re = np.zeros(idx.size)
        im = np.zeros(idx.size)
        min_d2 = (b * float(z[hit].mean()) / k.fx) ** 2
        for j in range(len(q)):
            d = q[j] - p_i
            d2 = np.maximum(np.sum(d * d, axis=1), min_d2)
            dn = np.sqrt(d2)
            cos_b = np.sum(n_i * d, axis=1) / dn
            cos_a = -(d @ nq[j]) / dn
            e = radiance[j] * np.clip(cos_a, 0.0, None) * np.clip(cos_b, 0.0, None) / d2
            path = dq[j] + dn + np.linalg.norm(p_i, axis=1)
            re += e * np.cos(kf * path)
            im += e * np.sin(kf * path)
        r_flat, a_flat = r.reshape(-1).astype(np.float64), a.reshape(-1).astype(np.float64)
        rho_i = refl.reshape(-1)[idx]
        k2 = 2.0 * kf
        s_re = a_flat[idx] * np.cos(k2 * r_flat[idx]) + rho_i * re
        s_im = a_flat[idx] * np.sin(k2 * r_flat[idx]) + rho_i * im
        r_out, a_out = r.copy(), a.copy()
        r_out.reshape(-1)[idx] = (np.mod(np.arctan2(s_im, s_re), 2.0 * math.pi) / k2).astype(np.float32)
        a_out.reshape(-1)[idx] = np.hypot(s_re, s_im).astype(np.float32)
        return r_out, a_out

    def _flying(self, r: F32, a: F32, hit: NDArray[np.bool_], rng: np.random.Generator) -> tuple[F32, F32]:
        """Mix edge pixels with their most distant 4-neighbour as phasors (see module doc)."""
        h, w = r.shape
        far = np.float32(1e6)
        rr = np.where(hit, r, far)
        pad = np.pad(rr, 1, mode="edge")
        apad = np.pad(a, 1, mode="edge")
        shifts = ((0, 1), (2, 1), (1, 0), (1, 2))
        best = np.zeros((h, w), dtype=np.float32)
        nb_r = rr.copy()
        nb_a = a.copy()
        for dy, dx in shifts:
            cand = pad[dy : dy + h, dx : dx + w]
            diff = np.abs(cand - rr)
            take = diff > best
            best = np.where(take, diff, best)
            nb_r = np.where(take, cand, nb_r)
            nb_a = np.where(take, apad[dy : dy + h, dx : dx + w], nb_a)
        edge = hit & (best > np.float32(self.model.flying_jump_m))
        if not np.any(edge):
            return r, a
        k = np.float32(4.0 * math.pi * self.model.modulation_hz / C_LIGHT)
        wgt = rng.random(int(edge.sum()), dtype=np.float32)
        r1, a1 = r[edge], a[edge]
        r2 = np.where(nb_r[edge] >= far, r1, nb_r[edge])
        a2 = np.where(nb_r[edge] >= far, np.float32(0.0), nb_a[edge])
        re = (1 - wgt) * a1 * np.cos(k * r1) + wgt * a2 * np.cos(k * r2)
        im = (1 - wgt) * a1 * np.sin(k * r1) + wgt * a2 * np.sin(k * r2)
        phase = np.mod(np.arctan2(im, re), np.float32(2 * math.pi))
        r_out = r.copy()
        a_out = a.copy()
        r_out[edge] = phase / k
        a_out[edge] = np.sqrt(re * re + im * im)
        return r_out, a_out
