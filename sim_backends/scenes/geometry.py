"""Pose helpers of the scenes: poses from position + roll-pitch-yaw, quaternions, camera views.

Camera poses are world_T_camera in the camera convention of the whole project (OpenCV/ViSP):
x right, y down, z along the optical axis (see :data:`depthservo.sim_backends.world.GL_T_CV`).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from depthservo.hal.kinematics import make_transform
from depthservo.hal.types import FloatArray

DEG = math.pi / 180.0

PoseLike = ArrayLike | None


def pose(xyz: ArrayLike = (0.0, 0.0, 0.0), rpy_deg: ArrayLike = (0.0, 0.0, 0.0)) -> FloatArray:
    """world_T_object from a position (m) and roll-pitch-yaw angles (deg)."""
    return make_transform(
        np.asarray(xyz, dtype=np.float64), np.radians(np.asarray(rpy_deg, dtype=np.float64))
    )


def as_pose(value: PoseLike) -> FloatArray:
    """A 4x4 transform from a pose, a position (3,) (identity rotation) or None (identity)."""
    if value is None:
        return np.eye(4)
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape == (3,):
        out = np.eye(4)
        out[:3, 3] = arr
        return out
    if arr.shape != (4, 4) or not np.all(np.isfinite(arr)):
        raise ValueError(f"a pose must be a 4x4 transform or a position (3,), got shape {arr.shape}")
    return arr


def quat_xyzw(r: ArrayLike) -> list[float]:
    """Unit quaternion (x, y, z, w) of a rotation matrix (Shepperd's method)."""
    m = np.asarray(r, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    q = np.array([x, y, z, w])
    return [float(c) for c in q / np.linalg.norm(q)]


def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> FloatArray:
    """world_T_camera of a camera at ``eye`` looking at ``target``, image up towards ``up``.

    Camera axes (x right, y down, z forward): z = (target - eye) / |target - eye|,
    x = z x up / |z x up| (the image's right), y = z x x (the image's down), so that the image's up,
    -y, is ``up`` projected onto the image plane.
    """
    e = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - e
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: the viewing direction is parallel to 'up'")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    out = np.eye(4)
    out[:3, 0], out[:3, 1], out[:3, 2], out[:3, 3] = x, y, z, e
    return out


def look_down(xyz: ArrayLike) -> FloatArray:
    """world_T_camera of a camera at ``xyz`` looking straight down, the image bottom towards -x.

    Camera axes in the world: x_c = -y_w, y_c = -x_w (the image bottom points at a robot standing
    at smaller x), z_c = -z_w.
    """
    out = np.eye(4)
    out[:3, :3] = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    out[:3, 3] = np.asarray(xyz, dtype=np.float64)
    return out
