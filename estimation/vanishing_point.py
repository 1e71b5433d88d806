"""Image lines from pairs of planes, the central vanishing point, and the camera yaw and pitch.

Chen, Chai & Roth (J. Intell. Robot. Syst. 2015), equations 1-9.

* A 3D line is the intersection of two planes (eq. 6), a_g X + b_g Y + c_g Z + d_g = 0 (floor)
  and a_o X + b_o Y + c_o Z + d_o = 0 (a wall). Dividing each by its d and subtracting gives a
  plane through the camera centre, A X + B Y + C Z = 0, which holds the line; with the projection
  x = f_x X / Z + c_x, y = f_y Y / Z + c_y (eq. 8) it is the image line
  alpha x + beta y + eta = 0 (eq. 7) with (eq. 9)

      alpha = (a_g/d_g - a_o/d_o) / f_x,   beta = (b_g/d_g - b_o/d_o) / f_y,
      eta = (c_g/d_g - c_o/d_o) - alpha c_x - beta c_y

  (the paper prints a_o/d_o in eta: a typo, the Z coefficients are meant).
* The central vanishing point V_z is where the images of the lines along the corridor meet: the
  point minimising the sum of squared distances to the lines, each weighted by the support of its
  wall. The paper intersects lines; when there is a single floor-wall line, or the lines run
  (nearly) parallel in the image (a wall and a door recessed in it), the intersection is undefined
  or ill-conditioned and we take the image of the support-weighted mean 3D direction n_g x n_o of
  the lines instead.
* V = K R (eq. 1) with R of eq. 3: the third column of K R is V_z = K r_3,
  r_3 = (sin g, -sin b cos g, cos b cos g), so (eq. 4)

      gamma = arcsin((V_zx - c_x V_zz) / f_x),   beta = arcsin((V_zy - c_y V_zz) / (-f_y cos gamma))

  where V_z is the homogeneous vanishing point scaled so that K^-1 V_z is a unit vector (eq. 4
  of the paper writes V_zx - c_x, i.e. assumes that scale implicitly).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from depthservo.hal.types import CameraIntrinsics, FloatArray


@dataclass(frozen=True)
class ImageLine:
    """alpha x + beta y + eta = 0 (eq. 7) and the 3D direction of the line (camera frame)."""

    alpha: float
    beta: float
    eta: float
    direction: FloatArray

    def distance(self, u: float, v: float) -> float:
        """Distance (px) of pixel (u, v) to the line."""
        return abs(self.alpha * u + self.beta * v + self.eta) / math.hypot(self.alpha, self.beta)


def plane_pair_line(
    g: FloatArray, o: FloatArray, k: CameraIntrinsics, min_offset: float = 1e-6
) -> ImageLine | None:
    """Eq. 9: the image of the intersection of planes g and o, each (a, b, c, d); None when a
    plane passes through the camera centre (d ~ 0) or the planes are parallel."""
    if abs(g[3]) < min_offset or abs(o[3]) < min_offset:
        return None
    direction = np.cross(g[:3], o[:3])
    norm = float(np.linalg.norm(direction))
    if norm < 1e-9:
        return None
    a, b, c = (g[:3] / g[3]) - (o[:3] / o[3])
    alpha = a / k.fx
    beta = b / k.fy
    eta = c - alpha * k.cx - beta * k.cy
    if math.hypot(alpha, beta) < 1e-12:
        return None
    return ImageLine(float(alpha), float(beta), float(eta), direction / norm)


def crossing_angle(a: ImageLine, b: ImageLine) -> float:
    """Angle (rad, 0..pi/2) between two image lines."""
    na, nb = np.array([a.alpha, a.beta]), np.array([b.alpha, b.beta])
    c = abs(float(na @ nb)) / (float(np.linalg.norm(na)) * float(np.linalg.norm(nb)))
    return math.acos(min(1.0, c))


def intersect_lines(
    lines: list[ImageLine], weights: list[float] | None = None, min_crossing_rad: float = 0.0
) -> tuple[FloatArray, float] | None:
    """Weighted least-squares meeting point (u, v) of two or more lines (the point minimising the
    weighted squared distances to them) and the weighted RMS distance (px); None when fewer than two
    lines cross at ``min_crossing_rad`` or more (nearly parallel image lines meet anywhere)."""
    if len(lines) < 2:
        return None
    if max(crossing_angle(a, b) for i, a in enumerate(lines) for b in lines[i + 1 :]) < max(
        min_crossing_rad, 1e-6
    ):
        return None
    w = np.ones(len(lines)) if weights is None else np.asarray(weights, dtype=np.float64)
    a = np.array([[ln.alpha, ln.beta] for ln in lines])
    b = -np.array([ln.eta for ln in lines])
    scale = np.linalg.norm(a, axis=1)
    a, b = a / scale[:, None], b / scale
    ata = (a * w[:, None]).T @ a
    uv = np.linalg.solve(ata, (a * w[:, None]).T @ b)
    rms = float(np.sqrt(np.sum(w * (a @ uv - b) ** 2) / np.sum(w)))
    return uv, rms


def direction_pixel(direction: FloatArray, k: CameraIntrinsics) -> FloatArray | None:
    """Image (u, v) of a 3D direction (its vanishing point), or None when it is parallel to the image."""
    d = direction if direction[2] >= 0 else -direction
    if d[2] < 1e-9:
        return None
    return np.array([k.fx * d[0] / d[2] + k.cx, k.fy * d[1] / d[2] + k.cy])


def vp_direction(uv: FloatArray, k: CameraIntrinsics) -> FloatArray:
    """r_3 = K^-1 (u, v, 1) normalised: the unit direction (z > 0) of vanishing point (u, v)."""
    r: FloatArray = np.array([(uv[0] - k.cx) / k.fx, (uv[1] - k.cy) / k.fy, 1.0])
    return r / np.linalg.norm(r)


def yaw_pitch(uv: FloatArray, k: CameraIntrinsics) -> tuple[float, float]:
    """Eq. 4: camera (yaw gamma, pitch beta) from the central vanishing point (u, v)."""
    v = k.K @ vp_direction(uv, k)  # V_z with K^-1 V_z a unit vector
    gamma = math.asin(max(-1.0, min(1.0, (v[0] - k.cx * v[2]) / k.fx)))
    beta = math.asin(max(-1.0, min(1.0, (v[1] - k.cy * v[2]) / (-k.fy * math.cos(gamma)))))
    return gamma, beta
