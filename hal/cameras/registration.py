"""Depth-to-colour registration: a depth map seen by the depth (IR) camera re-projected into the
colour camera, so that depth pixel (u, v) and colour pixel (u, v) see the same point.

A Kinect v1 measures depth with its IR camera, about 2.5 cm beside the colour camera. Laws that
read depth at colour-pixel coordinates (the marks of IBVS, the features of two-phase servoing)
need the depth registered to the colour image; unregistered, a point at 1 m is read 10-20 px off.
libfreenect registers in its ``DEPTH_REGISTERED`` mode (with the device's factory tables); this
module does the same from a calibration: the depth camera's intrinsics K_d, the colour camera's
K_c and the pose of the depth camera in the colour camera frame c_T_d::

    P_d = Z_d K_d^-1 (u_d, v_d, 1)^T,     P_c = c_T_d P_d,     (u_c, v_c) = pi(K_c P_c)

Each depth pixel is moved to the nearest colour pixel of its projection; where several land on one
colour pixel the nearest surface wins (a z-buffer); colour pixels that receive none are 0 (no
measurement). Forward mapping onto pixel centres quantises positions to half a pixel, and leaves
one-pixel gaps where the colour image is sampled more finely than the depth image: with
``fill_gaps`` (default) a colour pixel without a value between two neighbours (left and right, or
above and below) that agree within ``fill_tolerance_m`` takes the nearer of them (gaps inside a
surface are filled; the edges of occlusion shadows are not grown).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from depthservo.hal.types import CameraIntrinsics

F32 = NDArray[np.float32]


def register_depth(
    depth: NDArray[np.floating],
    depth_intrinsics: CameraIntrinsics,
    color_intrinsics: CameraIntrinsics,
    color_T_depth: NDArray[np.floating],
    fill_gaps: bool = True,
    fill_tolerance_m: float = 0.03,
) -> F32:
    """Depth (m, 0 = none) of the depth camera -> depth (m) at the colour camera's pixels.

    ``depth`` has the shape of ``depth_intrinsics``; the result has that of ``color_intrinsics``
    and holds the z of each point in the colour camera frame (see the module doc).
    """
    d = np.asarray(depth, dtype=np.float64)
    if d.shape != depth_intrinsics.shape:
        raise ValueError(
            f"register_depth: depth {d.shape} does not match its intrinsics {depth_intrinsics.shape}"
        )
    kd, kc = depth_intrinsics, color_intrinsics
    v, u = np.nonzero(np.isfinite(d) & (d > 0.0))
    z = d[v, u]
    pd = np.stack(((u - kd.cx) / kd.fx * z, (v - kd.cy) / kd.fy * z, z))
    t = np.asarray(color_T_depth, dtype=np.float64)
    pc = t[:3, :3] @ pd + t[:3, 3:4]
    zc = pc[2]
    front = zc > 1e-6
    with np.errstate(divide="ignore", invalid="ignore"):
        uc = np.rint(kc.fx * pc[0] / zc + kc.cx)
        vc = np.rint(kc.fy * pc[1] / zc + kc.cy)
    inside = front & (uc >= 0) & (uc < kc.width) & (vc >= 0) & (vc < kc.height)
    lin = vc[inside].astype(np.intp) * kc.width + uc[inside].astype(np.intp)
    # z-buffer: the nearest point that lands on a colour pixel wins
    buf = np.full(kc.height * kc.width, np.inf)
    np.minimum.at(buf, lin, zc[inside])
    reg = np.where(np.isfinite(buf), buf, 0.0).astype(np.float32).reshape(kc.height, kc.width)
    return _fill_gaps(reg, fill_tolerance_m) if fill_gaps else reg


def _fill_gaps(z: F32, tolerance: float) -> F32:
    """A pixel without a value between two that agree (left-right or up-down) takes the nearer:
    the one-pixel gaps of forward mapping are filled, the edge of a shadow is not grown."""
    pad = np.pad(z, 1)
    left, right, up, down = pad[1:-1, :-2], pad[1:-1, 2:], pad[:-2, 1:-1], pad[2:, 1:-1]
    out = z.copy()
    for a, b in ((left, right), (up, down)):
        fill = (out == 0) & (a > 0) & (b > 0) & (np.abs(a - b) <= tolerance)
        out[fill] = np.minimum(a, b)[fill]
    return out
