"""Pure depth-sensor models: exact rendered geometry in, realistic measurements out (numpy only).

Kinect v1 (structured light), :class:`KinectModel` / :class:`KinectNoise`
    Applied to the exact z-depth of every pixel, in this order:

    1. range: no measurement outside [0.8, 4.0] m (default mode of the device);
    2. missing data: (a) grazing incidence, angle between the surface normal (estimated from the
       depth by central differences) and the viewing ray above ``max_incidence_deg`` (78 deg;
       the same test removes the pixels on both sides of a depth discontinuity, whose estimated
       normal is nearly perpendicular to the ray); (b) projector shadows: with the IR projector at
       x = ``projector_offset_m`` (7.5 cm) in the camera frame, a pixel u (disparity D = fx b / z)
       is lit only if no pixel u' > u has a smaller projector coordinate u' - D(u') < u - D(u)
       (a scan-line occlusion test; shadows fall on the left of objects, ~fx b (1/z_near - 1/z_far)
       pixels wide); (c) surfaces darker than ``min_reflectivity``; (d) random drop-outs, with
       probability ``edge_dropout``, of the pixels bordering the missing regions (ragged edges);
    3. lateral noise: each pixel samples the depth of a neighbour displaced by rint(N(0, sigma_L))
       pixels in u and v, sigma_L = (0.8 + 0.035 theta / (pi/2 - theta)) px at 640x480, scaled
       with the image width (Nguyen, Izadi & Lovell 2012);
    4. axial noise: z += N(0, sigma_z), sigma_z(z, theta) = 0.0012 + 0.0019 (z - 0.4)^2
       + 0.0001 / sqrt(z) theta^2 / (pi/2 - theta)^2 m (same paper; the last term matters only
       at grazing incidence);
    5. disparity quantisation: raw = rint((1/z - 3.3309495161) / -0.0030711016) and back,
       z = 1 / (raw * -0.0030711016 + 3.3309495161) (libfreenect / OpenKinect); the step is
       0.0030711016 z^2 m (3 mm at 1 m, 12 mm at 2 m, 49 mm at 4 m). raw > 1023: no measurement.

    With quantisation the variance of the error of a fronto-parallel plane is sigma_z^2 +
    step(z)^2 / 12 (Sheppard; exact to <1 % for sigma_z > step / 2, which holds at 0.8-4 m).

Time of flight (SwissRanger-like), :class:`ToFModel` / :class:`ToFNoise`
    r = z |(x, y, 1)| is the radial distance along the pixel's ray.

    1. amplitude a = rho cos(theta) / r^2 (rho: IR reflectivity of the surface, r in m), reported
       as A = ``amplitude_gain`` a t_int / t_ref;
    2. flying pixels: at depth edges (a 4-neighbour farther than ``flying_jump_m``) the pixel mixes
       its own return with the neighbour's as phasors, S = (1 - w) a1 e^(i phi1) + w a2 e^(i phi2),
       phi = 4 pi f r / c, with a random coverage w ~ U(0, 1): the distance is arg(S) c / (4 pi f);
    3. noise: sigma_r = ``sigma_ref_m`` sqrt(t_ref / t_int) / a (grows as the amplitude falls and
       as the integration time shortens); no measurement when a < ``min_amplitude``;
    4. wrap-around: the measured distance is r mod (c / (2 f)) (7.49 m at 20 MHz), then converted
       back to z along the same ray.

    The frame period is readout + integration time: the integration time trades rate for noise.

Noise off (``noise=False`` on the camera): the Kinect returns the exact z inside its range, the
time-of-flight camera the exact (wrapped) distance of every pixel that sees a surface.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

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
    fu = np.zeros_like(z)
    bu = np.zeros_like(z)
    fu[:, :-1] = z[:, 1:] - z[:, :-1]
    bu[:, 1:] = fu[:, :-1]
    fu[:, -1] = bu[:, -1]
    bu[:, 0] = fu[:, 0]
    fv = np.zeros_like(z)
    bv = np.zeros_like(z)
    fv[:-1] = z[1:] - z[:-1]
    bv[1:] = fv[:-1]
    fv[-1] = bv[-1]
    bv[0] = fv[0]
    return np.where(np.abs(fu) < np.abs(bu), fu, bu), np.where(np.abs(fv) < np.abs(bv), fv, bv)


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

#: libfreenect raw disparity -> depth: z = 1 / (raw * DISPARITY_A + DISPARITY_B).
DISPARITY_A = -0.0030711016
DISPARITY_B = 3.3309495161


@dataclass(frozen=True)
class KinectModel:
    """Parameters of the Kinect v1 model (defaults from the references in the module doc)."""

    min_range: float = 0.8
    max_range: float = 4.0
    axial_a: float = 0.0012
    axial_b: float = 0.0019
    axial_z0: float = 0.4
    axial_angle_coeff: float = 0.0001
    lateral_px: float = 0.8
    lateral_angle_coeff: float = 0.035
    lateral_reference_width: int = 640
    disparity_a: float = DISPARITY_A
    disparity_b: float = DISPARITY_B
    quantise: bool = True
    projector_offset_m: float = 0.075
    max_incidence_deg: float = 78.0
    min_reflectivity: float = 0.05
    edge_dropout: float = 0.3

    def sigma_z(self, z: NDArray[np.floating] | float, theta: NDArray[np.floating] | float = 0.0) -> NDArray:
        """Axial noise sigma_z(z, theta) (m) of Nguyen et al. 2012."""
        z = np.asarray(z, dtype=np.float64)
        th = np.minimum(np.asarray(theta, dtype=np.float64), math.pi / 2 - 1e-3)
        grazing = self.axial_angle_coeff / np.sqrt(np.maximum(z, 1e-6)) * th**2 / (math.pi / 2 - th) ** 2
        return self.axial_a + self.axial_b * (z - self.axial_z0) ** 2 + grazing

    def quantisation_step(self, z: NDArray[np.floating] | float) -> NDArray:
        """Depth step of one raw disparity unit at z: |a| z^2 / (1 + a z) (~0.00307 z^2 m)."""
        z = np.asarray(z, dtype=np.float64)
        a = self.disparity_a
        return np.abs(a) * z**2 / (1.0 + a * z)

    def quantise_depth(self, z: NDArray[np.floating]) -> NDArray:
        """Round z to the nearest raw disparity level; 0 where z <= 0 or raw is outside 0..1023."""
        z = np.asarray(z)
        with np.errstate(divide="ignore", invalid="ignore"):
            raw = np.rint((1.0 / z - self.disparity_b) / self.disparity_a)
            out = 1.0 / (raw * self.disparity_a + self.disparity_b)
        bad = (z <= 0) | ~np.isfinite(raw) | (raw < 0) | (raw > 1023)
        return np.where(bad, 0.0, out).astype(z.dtype if z.dtype.kind == "f" else np.float64)

    def total_sigma(self, z: float) -> float:
        """Standard deviation of the measured depth of a fronto-parallel plane at z (with quantisation)."""
        s = float(self.sigma_z(z))
        q = float(self.quantisation_step(z)) if self.quantise else 0.0
        return math.sqrt(s * s + q * q / 12.0)


class KinectNoise:
    """Applies a :class:`KinectModel` to exact depth maps of one camera (pre-computed grids)."""

    def __init__(self, model: KinectModel, intrinsics: CameraIntrinsics) -> None:
        self.model = model
        self.grid = PixelGrid(intrinsics)
        h, w = intrinsics.shape
        self._u = np.ascontiguousarray(np.broadcast_to(np.arange(w, dtype=np.int32), (h, w)))
        self._v = np.ascontiguousarray(np.broadcast_to(np.arange(h, dtype=np.int32)[:, None], (h, w)))
        self._u_f = self._u.astype(np.float32)
        c = np.clip(np.arange(4096, dtype=np.float64) / 4095.0, 0.0, 1.0)
        # theta is capped at the largest measurable incidence: pixels beyond it are missing, and
        # their (unbounded) lateral sigma must not pull depth from far-away pixels
        th = np.minimum(np.arccos(c), math.radians(model.max_incidence_deg))
        self._ratio_lut = (th / (math.pi / 2 - th)).astype(np.float32)
        self._fast_rng: FastRandom | None = None
        self._cos_max = np.float32(math.cos(math.radians(model.max_incidence_deg)))
        self._lat_scale = np.float32(w / model.lateral_reference_width)

    def exact(self, z: F32) -> F32:
        """Noise off: the exact depth inside the range, 0 elsewhere."""
        m = self.model
        out = z.copy()
        out[(z < m.min_range) | (z > m.max_range)] = 0.0
        return out

    def shadow_mask(self, z: F32) -> NDArray[np.bool_]:
        """Pixels the IR projector does not light (scan-line occlusion test, see module doc)."""
        b = self.model.projector_offset_m
        if b == 0.0:
            return np.zeros(z.shape, dtype=bool)
        fx = np.float32(self.grid.intrinsics.fx)
        with np.errstate(divide="ignore"):
            disp = np.where(z > 0, fx * np.float32(abs(b)) / z, np.float32(0.0))
        if b > 0:
            xp = self._u_f - disp
            xp[z <= 0] = np.inf
            suffix = np.minimum.accumulate(xp[:, ::-1], axis=1)[:, ::-1]
            nxt = np.full_like(xp, np.inf)
            nxt[:, :-1] = suffix[:, 1:]
            return xp > nxt + np.float32(1e-3)
        xp = self._u_f + disp
        xp[z <= 0] = -np.inf
        prefix = np.maximum.accumulate(xp, axis=1)
        prv = np.full_like(xp, -np.inf)
        prv[:, 1:] = prefix[:, :-1]
        return xp < prv - np.float32(1e-3)

    def apply(self, z: F32, rng: np.random.Generator, reflectivity: F32 | None = None) -> F32:
        """A noisy measurement of the exact depth map ``z`` (float32, 0 = nothing)."""
        m = self.model
        h, w = z.shape
        fast = self._fast(rng)
        cos = incidence_cos(z, self.grid)
        missing = (z < m.min_range) | (z > m.max_range) | (cos < self._cos_max)
        missing |= self.shadow_mask(z)
        if reflectivity is not None:
            missing |= reflectivity < np.float32(m.min_reflectivity)
        if m.edge_dropout > 0:
            border = _dilate4(missing) & ~missing
            missing |= border & fast.bernoulli((h, w), m.edge_dropout)
        zm = np.where(missing, np.float32(0.0), z)
        # ratio = theta / (pi/2 - theta) from a table over cos(theta) (4096 bins)
        ratio = np.take(self._ratio_lut, (np.clip(cos, 0.0, 1.0) * np.float32(4095.0)).astype(np.int32))
        # lateral noise: sample a displaced neighbour
        sig_l = (np.float32(m.lateral_px) + np.float32(m.lateral_angle_coeff) * ratio) * self._lat_scale
        du = np.rint(fast.normal((h, w)) * sig_l).astype(np.int32)
        dv = np.rint(fast.normal((h, w)) * sig_l).astype(np.int32)
        np.add(du, self._u, out=du)
        np.clip(du, 0, w - 1, out=du)
        np.add(dv, self._v, out=dv)
        np.clip(dv, 0, h - 1, out=dv)
        src = dv * np.int32(w) + du
        zl = np.take(zm, src)
        valid = zl > 0
        # axial noise
        zs = np.where(valid, zl, np.float32(1.0))
        sig_z = np.float32(m.axial_a) + np.float32(m.axial_b) * np.square(zs - np.float32(m.axial_z0))
        if m.axial_angle_coeff > 0:
            rl = np.take(ratio, src)
            sig_z += np.float32(m.axial_angle_coeff) * rl * rl / np.sqrt(zs)
        out = zs + sig_z * fast.normal((h, w))
        if m.quantise:
            # raw disparity level and back (the measured depths lie in ~0.75..4.5 m: raw in 0..1023)
            a, b = np.float32(m.disparity_a), np.float32(m.disparity_b)
            np.reciprocal(out, out=out)
            out -= b
            out /= a
            np.rint(out, out=out)
            out *= a
            out += b
            np.reciprocal(out, out=out)
        out[~valid] = 0.0
        return out

    def _fast(self, rng: np.random.Generator) -> FastRandom:
        if self._fast_rng is None or self._fast_rng.rng is not rng:
            self._fast_rng = FastRandom(rng)
        return self._fast_rng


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
            if m.flying_pixels:
                r, a = self._flying(r, a, hit, rng)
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
