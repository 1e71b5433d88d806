"""Analytic depth maps for the tests: planes and spheres ray-cast exactly in numpy.

The camera follows the OpenCV/ViSP convention (z forward, x right, y down). A pixel (u, v) sees
along the ray d = (x, y, 1) with (x, y) = ((u - cx)/fx, (v - cy)/fy), so the ray parameter s of a
hit *is* its depth Z (the z component of the point in the camera frame). Every surface returns,
besides the depth, its id and its unit normal, from which the exact depth-map gradient follows:
on the tangent plane n . P = k of a point P = Z (x, y, 1),

    Z(x, y) = k / (n . (x, y, 1))  =>  dZ/dx = -Z n_x / (n . (x, y, 1)),  dZ/dy = -Z n_y / (n . (x, y, 1)).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from depthservo.hal.types import CameraIntrinsics, DepthFrame, FloatArray


@dataclass(frozen=True)
class Plane:
    """The infinite plane through ``point`` with normal ``normal`` (world frame)."""

    point: tuple[float, float, float]
    normal: tuple[float, float, float]

    def _unit_normal(self) -> FloatArray:
        n = np.asarray(self.normal, dtype=np.float64)
        return n / np.linalg.norm(n)

    def hit(self, origin: FloatArray, dirs: FloatArray) -> FloatArray:
        """Ray parameter s > 0 of the hit of the rays origin + s d (inf where none)."""
        n = self._unit_normal()
        with np.errstate(divide="ignore", invalid="ignore"):
            s = ((np.asarray(self.point) - origin) @ n) / (dirs @ n)
        return np.where(np.isfinite(s) & (s > 0), s, np.inf)

    def normal_at(self, points: FloatArray) -> FloatArray:
        """Unit normal (world frame) at ``points`` (k, 3) of the surface."""
        return np.broadcast_to(self._unit_normal(), points.shape)


@dataclass(frozen=True)
class Sphere:
    """A sphere of centre ``center`` (world frame) and radius ``radius``, seen from outside."""

    center: tuple[float, float, float]
    radius: float

    def hit(self, origin: FloatArray, dirs: FloatArray) -> FloatArray:
        """Nearest ray parameter s > 0 where origin + s d meets the sphere (inf where none)."""
        oc = origin - np.asarray(self.center, dtype=np.float64)
        a = np.einsum("ij,ij->i", dirs, dirs)
        b = dirs @ oc
        disc = b * b - a * (oc @ oc - self.radius**2)
        with np.errstate(invalid="ignore"):
            s = (-b - np.sqrt(disc)) / a  # the camera is outside every sphere
        return np.where(np.isfinite(s) & (s > 0), s, np.inf)

    def normal_at(self, points: FloatArray) -> FloatArray:
        return (points - np.asarray(self.center, dtype=np.float64)) / self.radius


@dataclass
class Render:
    """One ray-cast view: depth (float32, 0 = nothing hit; ``depth64`` the same in float64),
    surface id (-1 = nothing), normals (camera frame) and the exact depth-map gradients in
    normalised units (0 where nothing hit)."""

    depth: NDArray[np.float32]
    depth64: FloatArray
    surface: NDArray[np.int32]
    normal: FloatArray
    zx: FloatArray
    zy: FloatArray
    intrinsics: CameraIntrinsics

    def frame(self, timestamp: float = 0.0, sequence: int = 0) -> DepthFrame:
        return DepthFrame(self.depth.copy(), self.intrinsics, timestamp, sequence=sequence)

    def interior(self, margin: int = 2) -> NDArray[np.bool_]:
        """Pixels whose (2 margin + 1)^2 neighbourhood lies on one surface and inside the image."""
        s = self.surface
        h, w = s.shape
        ok = s >= 0
        for dv in range(-margin, margin + 1):
            for du in range(-margin, margin + 1):
                shifted = np.full_like(s, -2)
                shifted[max(0, -dv) : h - max(0, dv), max(0, -du) : w - max(0, du)] = s[
                    max(0, dv) : h - max(0, -dv), max(0, du) : w - max(0, -du)
                ]
                ok &= shifted == s
        return ok


@dataclass
class Scene:
    """A static world of planes and spheres."""

    surfaces: list[Plane | Sphere] = field(default_factory=list)
    max_range: float = 20.0

    def render(self, w_T_c: FloatArray, intrinsics: CameraIntrinsics) -> Render:
        """Ray-cast the scene from the camera pose ``w_T_c`` (pose of the camera in the world)."""
        x, y = intrinsics.normalised_grid()
        rays_c = np.stack([x.ravel(), y.ravel(), np.ones(x.size)], axis=1)
        rot = np.asarray(w_T_c[:3, :3])
        origin = np.asarray(w_T_c[:3, 3])
        dirs = rays_c @ rot.T
        best = np.full(x.size, np.inf)
        surface = np.full(x.size, -1, dtype=np.int32)
        for i, surf in enumerate(self.surfaces):
            s = surf.hit(origin, dirs)
            closer = s < best
            best[closer] = s[closer]
            surface[closer] = i
        normal_w = np.zeros((x.size, 3))
        for i, surf in enumerate(self.surfaces):
            sel = surface == i
            if np.any(sel):
                normal_w[sel] = surf.normal_at(origin + best[sel, None] * dirs[sel])
        hit = np.isfinite(best) & (best < self.max_range)
        depth = np.where(hit, best, 0.0)
        surface = np.where(hit, surface, -1)
        normal_c = normal_w @ rot  # rows: R^T n
        q = np.einsum("ij,ij->i", normal_c, rays_c)
        with np.errstate(divide="ignore", invalid="ignore"):
            zx = np.where(hit, -depth * normal_c[:, 0] / q, 0.0)
            zy = np.where(hit, -depth * normal_c[:, 1] / q, 0.0)
        shape = intrinsics.shape
        return Render(
            depth=depth.reshape(shape).astype(np.float32),
            depth64=depth.reshape(shape),
            surface=surface.reshape(shape).astype(np.int32),
            normal=normal_c.reshape(*shape, 3),
            zx=zx.reshape(shape),
            zy=zy.reshape(shape),
            intrinsics=intrinsics,
        )


def tabletop_scene(*, occluder: bool = False) -> Scene:
    """A tilted table plane about 1.3 m ahead carrying three large smooth bumps (spheres sunk
    into it) and two small spheres floating in front of it; the world frame is the desired
    camera frame (:func:`desired_pose`). Every direction of motion changes this depth map.

    With ``occluder=True`` a small sphere floats 0.45 m in front of the desired camera, off the
    optical axis (the "someone put a hand in the field" of the paper's second experiment).
    """
    n = np.array([0.15, -0.25, -1.0])
    n /= np.linalg.norm(n)
    surfaces: list[Plane | Sphere] = [
        Plane(point=(0.0, 0.0, 1.3), normal=tuple(n)),
        Sphere(center=(-0.35, -0.15, 1.55), radius=0.45),
        Sphere(center=(0.35, 0.25, 1.6), radius=0.5),
        Sphere(center=(0.3, -0.35, 1.45), radius=0.3),
        Sphere(center=(-0.2, 0.3, 1.25), radius=0.15),
        Sphere(center=(0.05, -0.02, 1.05), radius=0.12),
    ]
    if occluder:
        surfaces.append(Sphere(center=(0.17, -0.12, 0.45), radius=0.07))
    return Scene(surfaces)


OCCLUDER_ID = 6  # surface index of the occluder in tabletop_scene(occluder=True)


def desired_pose() -> FloatArray:
    """The desired camera pose: the world frame itself."""
    return np.eye(4)


def kinect_intrinsics(width: int = 160, height: int = 120) -> CameraIntrinsics:
    """Kinect-like intrinsics (fx = fy = 525 at 640 x 480) scaled to ``width`` x ``height``."""
    full = CameraIntrinsics(fx=525.0, fy=525.0, cx=319.5, cy=239.5, width=640, height=480)
    return full if (width, height) == (640, 480) else full.scaled(width, height)
