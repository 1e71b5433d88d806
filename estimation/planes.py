"""Surface normals of a depth image and the dominant orthogonal (Manhattan) directions (seed 004).

Seed 004 (Chen, Chai, Roth: depth visual gyroscope) extracts the floor and the planes orthogonal to it
(MSAC) and takes the central vanishing point V_z from their intersection lines; with V = K R (Eq. 1)
the camera attitude follows (Eqs. 3-4). The vanishing directions of a Manhattan scene are the
directions of its three orthogonal plane families, so here the rotation c_R_m (columns: the three
Manhattan axes in the camera frame, i.e. the back-projected vanishing directions K^-1 V) is found
directly from the normals of the depth image:

1. back-project: P(u, v) = z(u, v) K^-1 (u, v, 1)^T;
2. normals: n = (P(u+r, v) - P(u-r, v)) x (P(u, v+r) - P(u, v-r)), normalised, oriented towards the
   camera; pixels at depth jumps (relative jump > ``max_jump``) are dropped;
3. dominant axes: the densest axial direction (flat-kernel mean shift on the sphere from the best
   voted seed), then the densest direction orthogonal to it, third = cross product;
4. refinement: each normal within ``inlier_deg`` of an axis (up to sign) votes for it and c_R_m is
   the orthogonal Procrustes solution argmax_R sum_i s_i n_i^T R e_k(i) (SVD, det = +1);
5. disambiguation: the 24 proper signed permutations of the axes are tried and the one closest to
   the previous (or predicted) estimate is kept (to identity in the first frame).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from depthservo.hal.errors import ValidationError
from depthservo.hal.types import CameraIntrinsics, DepthFrame, FloatArray


def backproject(depth: NDArray[np.floating], intrinsics: CameraIntrinsics) -> FloatArray:
    """Point cloud (h, w, 3) in the camera frame: P = z K^-1 (u, v, 1); zero where z = 0."""
    if depth.shape != intrinsics.shape:
        raise ValidationError("backproject", "depth", f"shape {depth.shape} != intrinsics {intrinsics.shape}")
    z = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float64)
    x, y = intrinsics.normalised_grid()
    return np.stack([x * z, y * z, z], axis=-1)


def depth_normals(
    depth: NDArray[np.floating],
    intrinsics: CameraIntrinsics,
    radius: int = 2,
    max_jump: float = 0.15,
    step: int = 1,
) -> tuple[FloatArray, FloatArray]:
    """Unit normals (N, 3) and their points (N, 3) from neighbour differences (module doc, step 2).

    ``radius``: pixel offset of the central differences; ``max_jump``: relative depth jump between
    neighbours that marks an edge; ``step``: keep every step-th pixel of the output.
    """
    if radius < 1 or step < 1:
        raise ValidationError("depth_normals", "radius/step", "must be >= 1")
    pts = backproject(depth, intrinsics)
    z = pts[..., 2]
    r = radius
    if z.shape[0] <= 2 * r or z.shape[1] <= 2 * r:
        return np.zeros((0, 3)), np.zeros((0, 3))
    c = pts[r:-r, r:-r]
    left, right = pts[r:-r, : -2 * r], pts[r:-r, 2 * r :]
    up, down = pts[: -2 * r, r:-r], pts[2 * r :, r:-r]
    zc = c[..., 2]
    valid = zc > 0
    for nb in (left, right, up, down):
        zn = nb[..., 2]
        valid &= (zn > 0) & (np.abs(zn - zc) <= max_jump * zc)
    n = np.cross(right - left, down - up)
    norm = np.linalg.norm(n, axis=-1)
    valid &= norm > 1e-12
    if step > 1:
        keep = np.zeros_like(valid)
        keep[::step, ::step] = True
        valid &= keep
    n = n[valid] / norm[valid][:, None]
    p = c[valid]
    # orient towards the camera (n . p < 0)
    flip = np.einsum("ij,ij->i", n, p) > 0
    n[flip] *= -1
    return n, p


def frame_normals(frame: DepthFrame, radius: int = 2, max_jump: float = 0.15, step: int = 1) -> FloatArray:
    """Normals of a :class:`DepthFrame` (see :func:`depth_normals`)."""
    return depth_normals(frame.depth, frame.intrinsics, radius, max_jump, step)[0]


@dataclass(frozen=True)
class ManhattanFrame:
    """Result of :func:`manhattan_frame`.

    ``c_R_m``: columns = the Manhattan axes in the camera frame (None when fewer than 2 axes are seen);
    ``support``: normals voting for each axis; ``spread_deg``: RMS angle of the voters to their axis;
    ``axes_seen``: axes with at least the minimum support; ``n_normals``: normals used.
    """

    c_R_m: FloatArray | None
    support: tuple[int, int, int]
    spread_deg: tuple[float, float, float]
    axes_seen: int
    n_normals: int

    @property
    def ok(self) -> bool:
        return self.c_R_m is not None and self.axes_seen >= 2


def _signed_permutations() -> list[FloatArray]:
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            q = np.zeros((3, 3))
            for i, j in enumerate(perm):
                q[j, i] = signs[i]
            if np.linalg.det(q) > 0:
                out.append(q)
    return out


SIGNED_PERMUTATIONS = _signed_permutations()


def disambiguate(c_R_m: FloatArray, reference: FloatArray | None) -> FloatArray:
    """The signed permutation of the axes of c_R_m closest to ``reference`` (identity if None)."""
    ref = np.eye(3) if reference is None else reference
    best = max(SIGNED_PERMUTATIONS, key=lambda q: float(np.trace(ref.T @ c_R_m @ q)))
    return c_R_m @ best


def _mode(normals: FloatArray, seed: FloatArray, cos_window: float, iters: int = 5) -> FloatArray:
    """Flat-kernel axial mean shift on the sphere from ``seed``."""
    m = seed
    for _ in range(iters):
        d = normals @ m
        sel = np.abs(d) > cos_window
        if not np.any(sel):
            break
        s = (normals[sel] * np.sign(d[sel])[:, None]).sum(axis=0)
        m = s / np.linalg.norm(s)
    return m


def _densest(normals: FloatArray, cos_window: float, rng: np.random.Generator, n_seeds: int) -> FloatArray:
    idx = rng.choice(len(normals), size=min(n_seeds, len(normals)), replace=False)
    seeds = normals[idx]
    votes = (np.abs(seeds @ normals.T) > cos_window).sum(axis=1)
    return _mode(normals, seeds[int(np.argmax(votes))], cos_window)


def procrustes_axes(
    normals: FloatArray, c_R_m: FloatArray, inlier_deg: float, iters: int = 3
) -> tuple[FloatArray, NDArray[np.int64], FloatArray]:
    """Refine c_R_m (module doc, step 4); returns (c_R_m, labels (-1 = outlier), signed cosines)."""
    cos_in = math.cos(math.radians(inlier_deg))
    r = c_R_m.copy()
    labels = np.full(len(normals), -1)
    dots = np.zeros(len(normals))
    for _ in range(iters):
        d = normals @ r  # (N, 3): cosines with each axis
        k = np.argmax(np.abs(d), axis=1)
        dk = d[np.arange(len(d)), k]
        labels = np.where(np.abs(dk) >= cos_in, k, -1)
        dots = dk
        sel = labels >= 0
        if sel.sum() < 3:
            break
        e = np.eye(3)[labels[sel]] * np.sign(dk[sel])[:, None]
        m = normals[sel].T @ e  # sum n_i s_i e_k^T
        u, _, vt = np.linalg.svd(m)
        dfix = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
        r = u @ dfix @ vt
    return r, labels, dots


def manhattan_frame(
    normals: FloatArray,
    previous: FloatArray | None = None,
    inlier_deg: float = 12.0,
    min_support: int = 30,
    min_fraction: float = 0.03,
    seed: int = 0,
    n_seeds: int = 200,
) -> ManhattanFrame:
    """Dominant orthogonal directions of ``normals`` (module doc, steps 3-5).

    ``previous``: last (or predicted) c_R_m; the axes found by the (global) search are put in the
    signed permutation closest to it (so they keep their identity while the camera turns < 45 deg
    between estimates). An axis is seen when it has at least
    max(min_support, min_fraction N) voters; fewer than 2 seen axes gives ``c_R_m = None``.
    """
    normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    n = len(normals)
    empty = ManhattanFrame(None, (0, 0, 0), (math.nan,) * 3, 0, n)
    if n < 3:
        return empty
    cos_w = math.cos(math.radians(inlier_deg))
    rng = np.random.default_rng(seed)
    a1 = _densest(normals, cos_w, rng, n_seeds)
    rest = normals[np.abs(normals @ a1) < math.sin(math.radians(inlier_deg))]
    if len(rest) >= 3:
        a2 = _densest(rest, cos_w, rng, n_seeds)
        a2 = a2 - (a2 @ a1) * a1
        a2 /= np.linalg.norm(a2)
    else:  # only one family: any orthogonal completion
        a2 = np.cross(a1, [1.0, 0.0, 0.0] if abs(a1[0]) < 0.9 else [0.0, 1.0, 0.0])
        a2 /= np.linalg.norm(a2)
    start = np.column_stack([a1, a2, np.cross(a1, a2)])
    r, labels, _ = procrustes_axes(normals, start, inlier_deg)
    r = disambiguate(r, previous)
    # relabel after the permutation
    d = normals @ r
    k = np.argmax(np.abs(d), axis=1)
    dk = np.abs(d[np.arange(n), k])
    labels = np.where(labels >= 0, k, -1)
    need = max(min_support, math.ceil(min_fraction * n))
    support = tuple(int((labels == i).sum()) for i in range(3))
    spread = tuple(
        float(np.degrees(np.sqrt(np.mean(np.arccos(np.clip(dk[labels == i], -1, 1)) ** 2))))
        if support[i]
        else math.nan
        for i in range(3)
    )
    seen = sum(s >= need for s in support)
    return ManhattanFrame(r if seen >= 2 else None, support, spread, seen, n)  # type: ignore[arg-type]
