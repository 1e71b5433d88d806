"""Planes of a corridor by MSAC: the floor from the camera height, then the planes orthogonal to it.

Chen, Chai & Roth (J. Intell. Robot. Syst. 2015), section 3.1. A plane is n . X + d = 0 with
|n| = 1 (the paper's a X + b Y + c Z + d = 0), in the camera frame.

MSAC (Torr & Zisserman, "MLESAC", CVIU 2000) scores a hypothesis by the truncated quadratic cost

    C_2 = sum_i rho(e_i),   rho(e) = e^2 if e^2 < T^2 else T^2,     e_i = n . X_i + d,

(T the inlier threshold: 5 cm in the paper, from the Kinect accuracy between 0.5 and 5 m), so
that inliers count by how well they fit instead of all alike as in RANSAC.

* Floor: "the points belonging to the ground floor are clustered by setting a threshold with
  premeasured height of the camera and MSAC is used to estimate its mathematical model": the
  points whose height above the nominal floor (from the camera mount) is within ``floor_band``
  are the candidates, and MSAC fits the plane to them.
* Orthogonal planes, Algorithm 1 of the paper: M random 3-point hypotheses P, each with its
  C_2, its inlier count n and the orthogonality cost C_alpha = |cos Theta_o| (eq. 5; Theta_o the
  angle between P and the floor, so C_alpha -> 0 as P becomes orthogonal to it). A hypothesis
  with n >= N replaces the incumbent when n >= n*, C_2 <= C_2* and C_alpha <= C_alpha* (lines
  7-12). The algorithm runs in stages on the points left by the previous planes (multi-plane
  extraction); the winner of a stage is refined (:func:`refit`, local optimisation with a tighter
  threshold and least squares: not spelled out in the paper) and kept when its angle to the floor is within
  ``max_tilt_deg`` of 90 deg (our acceptance test; the paper only ranks by C_alpha).
* Planes are grouped by parallelism: normals within Theta_p = pi/80 of each other (up to sign).

Hypotheses are evaluated together (one (M, N) residual array per stage); the sequential
acceptance rule of Algorithm 1 then runs over them in the order they were drawn.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from depthservo.hal.types import FloatArray


@dataclass(frozen=True)
class Plane:
    """n . X + d = 0 (|n| = 1) with its inliers (indices into the cloud it was fitted to)."""

    normal: FloatArray
    d: float
    inliers: NDArray[np.int64] = field(repr=False)
    cost: float = math.nan
    c_alpha: float = math.nan

    @property
    def coefficients(self) -> FloatArray:
        """(a, b, c, d) of the paper's a X + b Y + c Z + d = 0."""
        return np.array([*self.normal, self.d])

    def distances(self, points: FloatArray) -> FloatArray:
        return np.asarray(points @ self.normal + self.d, dtype=np.float64)


class MsacSettings(BaseModel):
    """Settings of the plane extraction (defaults: the paper's where it gives them)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    threshold_m: float = Field(0.05, gt=0, description="inlier threshold T (the paper's 5 cm)")
    iterations: int = Field(200, ge=1, description="M of Algorithm 1 (hypotheses a stage)")
    min_inlier_fraction: float = Field(0.06, ge=0, lt=1, description="N / |PC| of Algorithm 1")
    min_inliers: int = Field(20, ge=3, description="N is at least this")
    max_planes: int = Field(4, ge=1, description="stages of the multi-plane extraction")
    max_tilt_deg: float = Field(8.0, gt=0, lt=90, description="kept planes are within this of orthogonal")
    parallel_deg: float = Field(180.0 / 80.0, gt=0, description="Theta_p: parallel-plane grouping (deg)")
    floor_band_m: float = Field(0.12, gt=0, description="floor candidates: |nominal height| below this (m)")
    floor_iterations: int = Field(60, ge=1, description="MSAC hypotheses for the floor")
    refit_threshold_m: float = Field(
        0.02, gt=0, description="threshold of the local optimisation of a winner (m)"
    )
    refit_iterations: int = Field(40, ge=1, description="hypotheses of the local optimisation")


def fit_plane(points: FloatArray) -> tuple[FloatArray, float]:
    """Least-squares plane through ``points``: the smallest principal axis of their scatter."""
    c = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - c, full_matrices=False)
    n = vt[-1]
    return n, float(-n @ c)


def refit(
    points: FloatArray, normal: FloatArray, d: float, settings: MsacSettings, rng: np.random.Generator
) -> tuple[FloatArray, float] | None:
    """Local optimisation of a winning hypothesis (LO-RANSAC, Chum, Matas & Kittler, DAGM 2003):
    MSAC again among its inliers (within T) with the tighter ``refit_threshold_m``, then least
    squares on the points within that of the best. A wall and a door recessed 8 cm in it are both
    within 5 cm of the plane between them; the tight threshold keeps them apart."""
    inl = np.flatnonzero(np.abs(points @ normal + d) < settings.threshold_m)
    if len(inl) < 3:
        return None
    sub = points[inl]
    tight = settings.refit_threshold_m
    n, off = _hypotheses(sub, settings.refit_iterations, rng)
    n, off = np.vstack([n, normal]), np.append(off, d)
    cost = msac_cost(np.abs(sub @ n.T + off).T, tight)
    cost[np.linalg.norm(n, axis=1) == 0] = np.inf
    best = int(np.argmin(cost))
    keep = np.abs(sub @ n[best] + off[best]) < tight
    if keep.sum() < 3:
        return None
    return fit_plane(sub[keep])


def _hypotheses(points: FloatArray, m: int, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
    """(M, 3) normals and (M,) offsets of planes through random point triples (degenerate -> 0)."""
    idx = rng.integers(0, len(points), size=(m, 3))
    a, b, c = points[idx[:, 0]], points[idx[:, 1]], points[idx[:, 2]]
    n = np.cross(b - a, c - a)
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-9
    n[ok] /= norm[ok, None]
    n[~ok] = 0.0
    return n, -np.einsum("ij,ij->i", n, a)


def msac_cost(residuals: FloatArray, threshold: float) -> FloatArray:
    """C_2 = sum min(e^2, T^2) along the last axis."""
    return np.minimum(residuals**2, threshold**2).sum(axis=-1)  # type: ignore[no-any-return]


def fit_floor(
    points: FloatArray, heights: FloatArray, settings: MsacSettings, rng: np.random.Generator
) -> Plane | None:
    """The floor plane by MSAC among the points whose nominal ``heights`` are within the band."""
    s = settings
    cand = np.flatnonzero(np.abs(heights) < s.floor_band_m)
    if len(cand) < max(s.min_inliers, 3):
        return None
    sub = points[cand]
    n, d = _hypotheses(sub, s.floor_iterations, rng)
    res = sub @ n.T + d  # (N, M)
    cost = msac_cost(res.T, s.threshold_m)
    cost[np.linalg.norm(n, axis=1) == 0] = np.inf
    best = int(np.argmin(cost))
    fit = refit(sub, n[best], float(d[best]), s, rng)
    if fit is None:
        return None
    normal, off = fit
    inl = np.abs(sub @ normal + off) < s.threshold_m
    if inl.sum() < max(s.min_inliers, 3):
        return None
    return Plane(normal, off, cand[inl], float(cost[best]))


def algorithm1(
    points: FloatArray, floor_normal: FloatArray, settings: MsacSettings, rng: np.random.Generator
) -> Plane | None:
    """One stage of Algorithm 1 (module doc): the best plane orthogonal to the floor, or None."""
    s = settings
    if len(points) < 3:
        return None
    need = max(s.min_inliers, math.ceil(s.min_inlier_fraction * len(points)))
    n, d = _hypotheses(points, s.iterations, rng)
    res = np.abs(points @ n.T + d).T  # (M, N)
    c2 = msac_cost(res, s.threshold_m)
    counts = (res < s.threshold_m).sum(axis=1)
    c_alpha = np.abs(n @ floor_normal)
    degenerate = np.linalg.norm(n, axis=1) == 0
    best = -1
    n_best, c2_best, ca_best = 0, math.inf, math.inf
    for i in range(len(n)):  # lines 4-15: the incumbent is replaced only when all three improve
        if degenerate[i] or counts[i] < need:
            continue
        if counts[i] >= n_best and c2[i] <= c2_best and c_alpha[i] <= ca_best:
            best, n_best, c2_best, ca_best = i, int(counts[i]), float(c2[i]), float(c_alpha[i])
    if best < 0:
        return None
    fit = refit(points, n[best], float(d[best]), s, rng)
    if fit is None:
        return None
    normal, off = fit
    inl = np.abs(points @ normal + off) < s.threshold_m
    if inl.sum() < need:
        return None
    return Plane(normal, off, np.flatnonzero(inl), c2_best, float(abs(normal @ floor_normal)))


def orthogonal_planes(
    points: FloatArray, floor: Plane, settings: MsacSettings, rng: np.random.Generator
) -> list[Plane]:
    """Multi-stage Algorithm 1 on the points off the floor; planes within ``max_tilt_deg`` of
    orthogonal to the floor (inlier indices refer to ``points``)."""
    s = settings
    left = np.ones(len(points), dtype=bool)
    left[floor.inliers] = False
    left &= np.abs(floor.distances(points)) >= s.threshold_m
    max_c_alpha = math.sin(math.radians(s.max_tilt_deg))
    out: list[Plane] = []
    for _ in range(s.max_planes):
        idx = np.flatnonzero(left)
        plane = algorithm1(points[idx], floor.normal, s, rng)
        if plane is None:
            break
        inliers = idx[plane.inliers]
        left[inliers] = False
        if plane.c_alpha <= max_c_alpha:
            out.append(Plane(plane.normal, plane.d, inliers, plane.cost, plane.c_alpha))
    return out


def group_parallel(planes: list[Plane], parallel_deg: float) -> list[list[Plane]]:
    """Planes grouped by parallel normals (within ``parallel_deg``, up to sign), largest group first."""
    cos_p = math.cos(math.radians(parallel_deg))
    groups: list[list[Plane]] = []
    for plane in planes:
        for group in groups:
            if abs(float(group[0].normal @ plane.normal)) >= cos_p:
                group.append(plane)
                break
        else:
            groups.append([plane])
    groups.sort(key=lambda g: -sum(len(p.inliers) for p in g))
    return groups
