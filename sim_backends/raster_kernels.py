"""Compiled kernels of the z-buffer rasteriser (:mod:`depthservo.sim_backends.raster`).

Two passes over one camera image, compiled by numba (``cache=True``: the machine code is kept in
``__pycache__`` and reused by later processes):

1. :func:`rasterise` draws every triangle (camera frame, x right, y down, z forward) into a
   z-buffer sampled at the integer pixel positions (u, v) of the pinhole model
   u = fx X/Z + cx, v = fy Y/Z + cy (the sampling of pybullet's TinyRenderer with the projection
   of :func:`depthservo.sim_backends.world.projection_matrix`). Back faces are culled (a face is
   drawn when the camera sees its outer side, as in TinyRenderer), triangles are clipped against
   the near plane, and the depth of a pixel is the exact intersection of its ray with the
   triangle's plane n . X = n . p0::

       1 / z = n . ((u - cx) / fx, (v - cy) / fy, 1) / (n . p0)

   which is affine in (u, v), so the nearest surface is the one with the largest 1/z.
2. :func:`shade` turns the winning triangle of each pixel into body id and colour: the ray's
   point X = z ray gives the barycentric coordinates in the triangle (perspective-correct), which
   interpolate texture coordinates and normals; the colour follows TinyRenderer's shader
   (ambient 0.6, diffuse 0.35 max(0, n . l), specular 0.05 max(r_z, 0)^2, r the reflected light,
   every term times the texel times the material colour, truncated to an integer).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from depthservo.hal.types import FloatArray


@njit(cache=True, nogil=True)
def _clip_near(a: FloatArray, b: FloatArray, c: FloatArray, near: float, out: FloatArray) -> int:
    """Sutherland-Hodgman clip of triangle (a, b, c) against z >= near; writes <= 4 vertices to ``out``."""
    n = 0
    for i in range(3):
        if i == 0:
            p, q = a, b
        elif i == 1:
            p, q = b, c
        else:
            p, q = c, a
        pin = p[2] >= near
        qin = q[2] >= near
        if pin:
            out[n, 0] = p[0]
            out[n, 1] = p[1]
            out[n, 2] = p[2]
            n += 1
        if pin != qin:
            t = (near - p[2]) / (q[2] - p[2])
            out[n, 0] = p[0] + t * (q[0] - p[0])
            out[n, 1] = p[1] + t * (q[1] - p[1])
            out[n, 2] = near
            n += 1
    return n


@njit(cache=True, nogil=True)
def transform_vertices(
    local: FloatArray,
    normals: FloatArray,
    vertex_shape: np.ndarray,
    camera_T_shape: FloatArray,
    world_R_shape: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """Camera-frame positions (camera_T_shape[s] @ local) and world-frame normals (world_R_shape[s]
    @ normal) of the vertices, s the vertex's shape."""
    out = np.empty_like(local)
    nrm = np.empty_like(normals)
    for i in range(local.shape[0]):
        s = vertex_shape[i]
        x, y, z = local[i, 0], local[i, 1], local[i, 2]
        a, b, c = normals[i, 0], normals[i, 1], normals[i, 2]
        for r in range(3):
            out[i, r] = (
                camera_T_shape[s, r, 0] * x + camera_T_shape[s, r, 1] * y + camera_T_shape[s, r, 2] * z
            )
            out[i, r] += camera_T_shape[s, r, 3]
            nrm[i, r] = world_R_shape[s, r, 0] * a + world_R_shape[s, r, 1] * b + world_R_shape[s, r, 2] * c
    return out, nrm


@njit(cache=True, nogil=True, error_model="numpy")
def rasterise(
    verts: FloatArray,
    tris: np.ndarray,
    tri_enabled: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    near: float,
    far: float,
    zinv: FloatArray,
    tri_id: np.ndarray,
) -> None:
    """Pass 1: nearest triangle and 1/z per pixel (``zinv`` 0 and ``tri_id`` -1 where nothing)."""
    h, w = zinv.shape
    poly = np.empty((4, 3))
    su = np.empty(4)
    sv = np.empty(4)
    inv_far = 1.0 / far
    inv_near = 1.0 / near
    for t in range(tris.shape[0]):
        if not tri_enabled[t]:
            continue
        a = verts[tris[t, 0]]
        b = verts[tris[t, 1]]
        c = verts[tris[t, 2]]
        if a[2] < near and b[2] < near and c[2] < near:
            continue
        if a[2] > far and b[2] > far and c[2] > far:
            continue
        e1x, e1y, e1z = b[0] - a[0], b[1] - a[1], b[2] - a[2]
        e2x, e2y, e2z = c[0] - a[0], c[1] - a[1], c[2] - a[2]
        nx = e1y * e2z - e1z * e2y
        ny = e1z * e2x - e1x * e2z
        nz = e1x * e2y - e1y * e2x
        d0 = nx * a[0] + ny * a[1] + nz * a[2]
        if d0 >= 0.0:  # back face (or degenerate, or seen edge-on)
            continue
        # 1/z = A u + B v + C
        ka = nx / (fx * d0)
        kb = ny / (fy * d0)
        kc = (nz - nx * cx / fx - ny * cy / fy) / d0
        n = _clip_near(a, b, c, near, poly)
        if n < 3:
            continue
        for i in range(n):
            su[i] = fx * poly[i, 0] / poly[i, 2] + cx
            sv[i] = fy * poly[i, 1] / poly[i, 2] + cy
        for k in range(1, n - 1):
            x0, y0 = su[0], sv[0]
            x1, y1 = su[k], sv[k]
            x2, y2 = su[k + 1], sv[k + 1]
            area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
            if area == 0.0:
                continue
            sgn = 1.0 if area > 0.0 else -1.0
            eps = -1e-9 * abs(area)
            umin = max(0, int(np.ceil(min(x0, x1, x2))))
            umax = min(w - 1, int(np.floor(max(x0, x1, x2))))
            vmin = max(0, int(np.ceil(min(y0, y1, y2))))
            vmax = min(h - 1, int(np.floor(max(y0, y1, y2))))
            for v in range(vmin, vmax + 1):
                for u in range(umin, umax + 1):
                    w0 = sgn * ((x2 - x1) * (v - y1) - (y2 - y1) * (u - x1))
                    if w0 < eps:
                        continue
                    w1 = sgn * ((x0 - x2) * (v - y2) - (y0 - y2) * (u - x2))
                    if w1 < eps:
                        continue
                    w2 = sgn * ((x1 - x0) * (v - y0) - (y1 - y0) * (u - x0))
                    if w2 < eps:
                        continue
                    zi = ka * u + kb * v + kc
                    if zi < inv_far or zi > inv_near:
                        continue
                    if zi > zinv[v, u]:
                        zinv[v, u] = zi
                        tri_id[v, u] = t


@njit(cache=True, nogil=True)
def barycentric_setup(verts: FloatArray, tris: np.ndarray) -> FloatArray:
    """Per triangle (a, b, c) the two rows g1, g2 with (b1, b2) = (g1 . (X - a), g2 . (X - a)) for a
    point X of its plane: g1 = (d11 e1 - d01 e2) / D, g2 = (d00 e2 - d01 e1) / D with e1 = b - a,
    e2 = c - a, dij = ei . ej and D = d00 d11 - d01^2 (0 for degenerate triangles)."""
    out = np.zeros((tris.shape[0], 6))
    for t in range(tris.shape[0]):
        i0, i1, i2 = tris[t, 0], tris[t, 1], tris[t, 2]
        e1x, e1y, e1z = verts[i1, 0] - verts[i0, 0], verts[i1, 1] - verts[i0, 1], verts[i1, 2] - verts[i0, 2]
        e2x, e2y, e2z = verts[i2, 0] - verts[i0, 0], verts[i2, 1] - verts[i0, 1], verts[i2, 2] - verts[i0, 2]
        d00 = e1x * e1x + e1y * e1y + e1z * e1z
        d01 = e1x * e2x + e1y * e2y + e1z * e2z
        d11 = e2x * e2x + e2y * e2y + e2z * e2z
        den = d00 * d11 - d01 * d01
        if den == 0.0:
            continue
        out[t, 0] = (d11 * e1x - d01 * e2x) / den
        out[t, 1] = (d11 * e1y - d01 * e2y) / den
        out[t, 2] = (d11 * e1z - d01 * e2z) / den
        out[t, 3] = (d00 * e2x - d01 * e1x) / den
        out[t, 4] = (d00 * e2y - d01 * e1y) / den
        out[t, 5] = (d00 * e2z - d01 * e1z) / den
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def shade(
    verts: FloatArray,
    tris: np.ndarray,
    tri_shape: np.ndarray,
    bary: FloatArray,
    normals: FloatArray,
    uvs: FloatArray,
    shape_body: np.ndarray,
    shape_rgba: FloatArray,
    shape_tex: np.ndarray,
    tex_data: np.ndarray,
    tex_offset: np.ndarray,
    tex_w: np.ndarray,
    tex_h: np.ndarray,
    light: FloatArray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    zinv: FloatArray,
    tri_id: np.ndarray,
    want_color: bool,
    z_out: np.ndarray,
    seg_out: np.ndarray,
    rgb_out: np.ndarray,
) -> None:
    """Pass 2: metric z (float32, 0 = nothing), body id (-1 = nothing) and colour per pixel
    (``normals``: world-frame vertex normals)."""
    h, w = zinv.shape
    lx, ly, lz = light[0], light[1], light[2]
    for v in range(h):
        for u in range(w):
            t = tri_id[v, u]
            if t < 0:
                z_out[v, u] = 0.0
                seg_out[v, u] = -1
                continue
            z = 1.0 / zinv[v, u]
            z_out[v, u] = z
            s = tri_shape[t]
            seg_out[v, u] = shape_body[s]
            if not want_color:
                continue
            i0, i1, i2 = tris[t, 0], tris[t, 1], tris[t, 2]
            # barycentric coordinates of X = z ((u - cx) / fx, (v - cy) / fy, 1) in the triangle
            qx = (u - cx) / fx * z - verts[i0, 0]
            qy = (v - cy) / fy * z - verts[i0, 1]
            qz = z - verts[i0, 2]
            b1 = bary[t, 0] * qx + bary[t, 1] * qy + bary[t, 2] * qz
            b2 = bary[t, 3] * qx + bary[t, 4] * qy + bary[t, 5] * qz
            b0 = 1.0 - b1 - b2
            nx = b0 * normals[i0, 0] + b1 * normals[i1, 0] + b2 * normals[i2, 0]
            ny = b0 * normals[i0, 1] + b1 * normals[i1, 1] + b2 * normals[i2, 1]
            nz = b0 * normals[i0, 2] + b1 * normals[i1, 2] + b2 * normals[i2, 2]
            nn = np.sqrt(nx * nx + ny * ny + nz * nz)
            if nn > 0.0:
                nx /= nn
                ny /= nn
                nz /= nn
            ndl = nx * lx + ny * ly + nz * lz
            diffuse = max(0.0, ndl)
            rx, ry, rz = 2.0 * ndl * nx - lx, 2.0 * ndl * ny - ly, 2.0 * ndl * nz - lz
            rn = np.sqrt(rx * rx + ry * ry + rz * rz)
            spec = 0.0
            if rn > 0.0 and rz > 0.0:
                spec = (rz / rn) * (rz / rn)
            gain = 0.6 + 0.35 * diffuse + 0.05 * spec
            tex = shape_tex[s]
            cr, cg, cb = 255.0, 255.0, 255.0
            if tex >= 0:
                tu = b0 * uvs[i0, 0] + b1 * uvs[i1, 0] + b2 * uvs[i2, 0]
                tv = b0 * uvs[i0, 1] + b1 * uvs[i1, 1] + b2 * uvs[i2, 1]
                tu -= np.floor(tu)
                tv -= np.floor(tv)
                tw, th = tex_w[tex], tex_h[tex]
                iu = min(int(tu * tw), tw - 1)
                iv = min(int(tv * th), th - 1)
                # the texture is flipped vertically when pybullet loads it
                k = tex_offset[tex] + ((th - 1 - iv) * tw + iu) * 3
                cr, cg, cb = float(tex_data[k]), float(tex_data[k + 1]), float(tex_data[k + 2])
            # TinyRenderer keeps texel x colour as a byte, then truncates the shaded value
            rgb_out[v, u, 0] = min(int(gain * float(int(cr * shape_rgba[s, 0]))), 255)
            rgb_out[v, u, 1] = min(int(gain * float(int(cg * shape_rgba[s, 1]))), 255)
            rgb_out[v, u, 2] = min(int(gain * float(int(cb * shape_rgba[s, 2]))), 255)
