"""``depthservo bench dense-servo``: time of one step of the dense depth-map law (seed 000).

One ``DenseDepthLaw.step(frame, reference)`` (default parameters: interaction at the current map,
Tukey M-estimator, smoothing and gradient over valid pixels) on synthetic Kinect-like depth
maps: a tilted table with spherical bumps and objects, ray-cast in closed form, with ~8 % missing
pixels and 2 mm noise in the current map, the reference taken 4 cm / 3 deg away. The reference
is fixed (its preprocessing is cached by the law, as in a servo loop); two current maps
alternate. Machines differ: the ratios are what travel, every baseline is measured in the same
run on the same maps, interleaved with the law (one baseline call, then a share of the law's
calls) so that both see the same load. Figures (milliseconds of wall time, this machine), for
SIZE = 320x240 and 640x480:

* ``median_ms_SIZE``, ``p95_ms_SIZE``: the law's step;
* ``reference_median_ms_SIZE``: the straightforward float64 implementation
  (:mod:`depthservo.controllers.dense_depth_reference`, np.linalg.pinv of the weighted N x 6
  matrix) on the same maps, and ``speedup_SIZE`` = reference / law;
* ``max_twist_rel_diff_SIZE``: |v_law - v_ref| / |v_ref| on those maps (the law must reproduce
  the oracle);
* ``floor_ms_SIZE``: one pass that reads both depth maps and writes one float image (the memory
  floor of any implementation), and ``floor_ratio_SIZE`` = law / floor;
* ``first_call_ms``: the first step of the process, not in the medians: numba loads the law's
  machine code from its cache (``__pycache__``), or compiles it on the first run after a change;
* ``median_ms_320x240_desired`` / ``median_ms_320x240_mean``: the same step with the interaction
  matrix at the desired map (its gradient cached per reference: no gradient of the current map)
  or at the mean map; ``median_ms_320x240_tuned``: the project's defaults
  (:func:`depthservo.controllers.specs.tuned_dense_params`: coarse-to-fine over three levels, mean
  interaction), a full step of the pyramid.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from functools import partial

import numpy as np
from numpy.typing import NDArray

from depthservo.controllers.dense_depth import DenseDepthLaw, DenseDepthParams
from depthservo.controllers.dense_depth_reference import reference_step
from depthservo.controllers.specs import tuned_dense_params
from depthservo.hal.kinematics import make_transform
from depthservo.hal.types import CameraIntrinsics, DepthFrame

_KINECT = CameraIntrinsics(fx=525.0, fy=525.0, cx=319.5, cy=239.5, width=640, height=480)
# (centre, radius) of the spheres of the scene; the table plane below.
_SPHERES = (
    ((-0.35, -0.15, 1.55), 0.45),
    ((0.35, 0.25, 1.6), 0.5),
    ((0.3, -0.35, 1.45), 0.3),
    ((-0.2, 0.3, 1.25), 0.15),
    ((0.05, -0.02, 1.05), 0.12),
)
_PLANE_POINT = np.array([0.0, 0.0, 1.3])
_PLANE_NORMAL = np.array([0.15, -0.25, -1.0]) / np.linalg.norm([0.15, -0.25, -1.0])


def _render(w_T_c: NDArray[np.float64], intr: CameraIntrinsics) -> NDArray[np.float32]:
    """Depth (z in the camera frame) of the scene seen from w_T_c, by exact ray casting."""
    x, y = intr.normalised_grid()
    rays = np.stack([x.ravel(), y.ravel(), np.ones(x.size)], axis=1) @ w_T_c[:3, :3].T
    origin = w_T_c[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = ((_PLANE_POINT - origin) @ _PLANE_NORMAL) / (rays @ _PLANE_NORMAL)
        best = np.where(s > 0, s, np.inf)
        a = np.einsum("ij,ij->i", rays, rays)
        for centre, radius in _SPHERES:
            oc = origin - np.asarray(centre)
            b = rays @ oc
            hit = (-b - np.sqrt(b * b - a * (oc @ oc - radius**2))) / a
            best = np.where((hit > 0) & (hit < best), hit, best)
    depth = np.where(np.isfinite(best), best, 0.0)
    return depth.reshape(intr.shape).astype(np.float32)


def _frames(width: int, height: int, seed: int = 0) -> tuple[DepthFrame, list[DepthFrame]]:
    intr = _KINECT.scaled(width, height)
    rng = np.random.default_rng(seed)
    reference = DepthFrame(_render(np.eye(4), intr), intr, 0.0)
    currents = []
    offsets = (((0.03, -0.02, 0.02), (2.0, -2.0, 1.0)), ((-0.02, 0.03, 0.01), (-1.0, 2.0, 2.0)))
    for i, (t, rpy) in enumerate(offsets):
        d = _render(make_transform(t, np.deg2rad(rpy)), intr)
        d = d + rng.normal(0.0, 0.002, d.shape).astype(np.float32) * (d > 0)
        d[rng.random(d.shape) < 0.08] = 0.0  # missing measurements
        currents.append(DepthFrame(d.astype(np.float32), intr, 0.1 * (i + 1), sequence=i + 1))
    return reference, currents


def _time(
    fn: Callable[[DepthFrame], object], frames: list[DepthFrame], reps: int, warmup: bool = True
) -> tuple[NDArray[np.float64], list[object]]:
    """Wall time (ms) of ``reps`` calls cycling through ``frames``, and the last result per frame."""
    if warmup:
        for f in frames:
            fn(f)  # caches, buffers
    out = np.empty(reps)
    results: list[object] = [None] * len(frames)
    for i in range(reps):
        f = frames[i % len(frames)]
        t0 = time.perf_counter()
        results[i % len(frames)] = fn(f)
        out[i] = time.perf_counter() - t0
    return out * 1e3, results


def _interleaved(
    fast: Callable[[DepthFrame], object], slow: Callable[[DepthFrame], object], frames: list[DepthFrame],
    reps: int, reps_slow: int,
) -> tuple[NDArray[np.float64], list[object], NDArray[np.float64], list[object]]:
    """:func:`_time` of ``fast`` (``reps`` calls) and ``slow`` (``reps_slow``), one slow call
    before each equal share of the fast ones."""
    for f in frames:
        fast(f)
    fast_ms: list[NDArray[np.float64]] = []
    slow_ms: list[NDArray[np.float64]] = []
    fast_out: list[object] = []
    slow_out: list[object] = [None] * len(frames)
    share = max(reps // reps_slow, len(frames))
    for i in range(reps_slow):
        ms, slow_res = _time(slow, [frames[i % len(frames)]], 1, warmup=False)
        slow_ms.append(ms)
        slow_out[i % len(frames)] = slow_res[0]
        ms, fast_out = _time(fast, frames, share, warmup=False)
        fast_ms.append(ms)
    return np.concatenate(fast_ms), fast_out, np.concatenate(slow_ms), slow_out


def _floor(reference: DepthFrame, frames: list[DepthFrame], reps: int) -> float:
    """Median ms of one pass reading both depth maps and writing one float image."""
    out = np.empty_like(reference.depth)
    ms, _ = _time(lambda f: np.subtract(f.depth, reference.depth, out=out), frames, reps)
    return float(np.median(ms))


def _law_step(law: DenseDepthLaw, reference: DepthFrame, frame: DepthFrame) -> object:
    return law.step(frame, reference)


def _reference_step(law: DenseDepthLaw, reference: DepthFrame, frame: DepthFrame) -> object:
    return reference_step(frame, reference, law.params)


def run(quick: bool = False) -> dict[str, float]:
    """Figures of the module doc; ``quick`` uses few repetitions (a few seconds)."""
    reps_small, reps_large, reps_ref = (40, 20, 2) if quick else (400, 200, 10)
    result: dict[str, float] = {}
    for width, height, reps in ((320, 240, reps_small), (640, 480, reps_large)):
        size = f"{width}x{height}"
        reference, currents = _frames(width, height)
        law = DenseDepthLaw()
        if width == 320:
            t0 = time.perf_counter()
            law.step(currents[0], reference)
            result["first_call_ms"] = (time.perf_counter() - t0) * 1e3
        ms, fast, ref_ms, slow = _interleaved(
            partial(_law_step, law, reference), partial(_reference_step, law, reference),
            currents, reps, reps_ref,
        )
        median = float(np.median(ms))
        result[f"median_ms_{size}"] = median
        result[f"p95_ms_{size}"] = float(np.percentile(ms, 95))
        result[f"reference_median_ms_{size}"] = float(np.median(ref_ms))
        result[f"speedup_{size}"] = float(np.median(ref_ms)) / median
        diff = 0.0
        for out, want in zip(fast, slow, strict=True):
            v, v_ref = out.twist.vector, want.twist  # type: ignore[attr-defined]
            diff = max(diff, float(np.linalg.norm(v - v_ref) / np.linalg.norm(v_ref)))
        result[f"max_twist_rel_diff_{size}"] = diff
        floor = _floor(reference, currents, reps)
        result[f"floor_ms_{size}"] = floor
        result[f"floor_ratio_{size}"] = median / floor
        if width == 320:
            others = {mode: DenseDepthParams(interaction=mode) for mode in ("desired", "mean")}
            others["tuned"] = tuned_dense_params()
            for name, params in others.items():
                other = DenseDepthLaw(params)
                ms_mode, _ = _time(partial(_law_step, other, reference), currents, reps)
                result[f"median_ms_320x240_{name}"] = float(np.median(ms_mode))
    return result
