"""``depthservo bench pbvs``: sphere detection + PBVS law per 176 x 144 ToF frame.

The paper (seed 002) needed 57 ms per control step including acquisition (17.5 Hz); the goal
here is <= 5 ms for detection + law. With the simulator, :func:`occlusion_sweep` also reports where
detection holds over the sphere's distance and the hidden fraction of its disc. Frames come from
:func:`synthetic_tof_frame`, an analytic ToF-like renderer (ray-sphere intersection, amplitude ~
albedo / d^2, noise ~ 1 / amplitude, flying pixels at depth edges, distance wrap-around at the
unambiguous range), also used by the unit tests of the detector.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from depthservo.controllers.pbvs import PanTiltPbvsLaw
from depthservo.hal.types import CameraIntrinsics, DepthFrame

#: SR-3000-like ToF camera, 176 x 144, the published calibration fx ~ 250 (about 39 x 32 degrees).
TOF_INTRINSICS = CameraIntrinsics(fx=250.3, fy=250.3, cx=87.5, cy=71.5, width=176, height=144)
UNAMBIGUOUS_RANGE_M = 7.5


@dataclass(frozen=True)
class Disc:
    """A flat disc facing the camera (a false target: right size, no spherical cap)."""

    centre: tuple[float, float, float]
    radius: float
    albedo: float = 1.0


@dataclass(frozen=True)
class Box:
    """An image-space rectangle (u0, v0, u1, v1) at a constant depth: an occluder or a panel."""

    u0: int
    v0: int
    u1: int
    v1: int
    depth: float
    albedo: float = 1.0


def synthetic_tof_frame(
    intrinsics: CameraIntrinsics = TOF_INTRINSICS,
    spheres: Sequence[tuple[ArrayLike, float]] = (),
    background_depth: float | None = 3.0,
    floor_height: float | None = None,
    discs: Sequence[Disc] = (),
    boxes: Sequence[Box] = (),
    noise_at_1m: float = 0.005,
    flying_probability: float = 0.5,
    wrap_m: float | None = UNAMBIGUOUS_RANGE_M,
    seed: int = 0,
    timestamp: float = 0.0,
) -> DepthFrame:
    """Render a ToF-like depth + amplitude frame of spheres ((centre, radius), camera frame).

    The scene: an optional fronto-parallel background at ``background_depth`` (None: no return),
    an optional floor ``floor_height`` below the camera, spheres, flat ``discs`` and image-space
    ``boxes`` (occluders), the nearest surface winning.

    Amplitude = albedo / d^2 (d the radial distance, 1 at 1 m for albedo 1); depth noise sigma =
    noise_at_1m / amplitude; flying pixels (a random mix of both sides) on a fraction of the pixels
    at depth jumps > 0.1 m; the radial distance is taken modulo ``wrap_m`` (wrap-around).
    """
    rng = np.random.default_rng(seed)
    xn, yn = intrinsics.normalised_grid()
    ray2 = xn * xn + yn * yn + 1.0
    z = np.full(intrinsics.shape, np.inf)
    albedo = np.ones(intrinsics.shape)
    if background_depth is not None:
        z[:] = background_depth
    if floor_height is not None:  # a floor plane floor_height below the camera (camera y down)
        below = yn > 1e-6
        z = np.where(below, np.minimum(z, floor_height / np.maximum(yn, 1e-6)), z)
    for centre, radius in spheres:
        c = np.asarray(centre, dtype=np.float64)
        b = xn * c[0] + yn * c[1] + c[2]
        disc = b * b - ray2 * (c @ c - radius * radius)
        t = np.where(disc >= 0, (b - np.sqrt(np.maximum(disc, 0.0))) / ray2, np.inf)
        hit = (t > 0) & (t < z)
        z[hit] = t[hit]
        albedo[hit] = 1.0
    for d in discs:
        cx, cy, cz = d.centre
        px, py = xn * cz - cx, yn * cz - cy
        hit = (px * px + py * py <= d.radius**2) & (cz < z)
        z[hit] = cz
        albedo[hit] = d.albedo
    for bx in boxes:
        sl = (slice(bx.v0, bx.v1), slice(bx.u0, bx.u1))
        sub = z[sl]
        closer = bx.depth < sub
        sub[closer] = bx.depth
        albedo[sl][closer] = bx.albedo
    finite = np.isfinite(z)
    zz = np.where(finite, z, 0.0)
    # flying pixels: mixed returns where the depth jumps
    pad = np.pad(np.where(finite, zz, 50.0), 1, mode="edge")
    nb = np.stack([pad[1:-1, :-2], pad[1:-1, 2:], pad[:-2, 1:-1], pad[2:, 1:-1]])
    hi, lo = np.maximum(nb.max(0), zz), np.minimum(nb.min(0), zz)
    fly = finite & (hi - lo > 0.1) & (rng.random(zz.shape) < flying_probability)
    mix = rng.random(zz.shape)
    zz = np.where(fly, lo + mix * (np.minimum(hi, 10.0) - lo), zz)
    dist = zz * np.sqrt(ray2)
    amplitude = np.where(finite, albedo / np.maximum(dist, 1e-3) ** 2, 0.0)
    sigma = noise_at_1m / np.maximum(amplitude, 1e-4)
    dist = dist + rng.normal(size=dist.shape) * np.minimum(sigma, 1.0)
    if wrap_m is not None:
        dist = np.mod(dist, wrap_m)
    depth = np.where(finite, dist / np.sqrt(ray2), 0.0)
    amp_noise = 1.0 + 0.02 * rng.normal(size=amplitude.shape)
    return DepthFrame(
        depth=depth.astype(np.float32),
        intrinsics=intrinsics,
        timestamp=timestamp,
        amplitude=(amplitude * amp_noise).clip(0).astype(np.float32),
    )


def sphere_at_angles(pan_offset_rad: float, tilt_offset_rad: float, range_m: float) -> NDArray[np.float64]:
    """Camera-frame centre whose angular offsets are (atan(X/Z), atan(Y/Z)) = the given angles."""
    x, y = math.tan(pan_offset_rad), math.tan(tilt_offset_rad)
    z = range_m / math.sqrt(1 + x * x + y * y)
    return np.array([x * z, y * z, z])


def _time_steps(law: PanTiltPbvsLaw, frames: list[DepthFrame], n: int) -> tuple[list[float], int]:
    for _ in range(3):  # warm-up (imports, OpenCV allocations)
        law.step(frames[0])
    times, found = [], 0
    for i in range(n):
        frame = frames[i % len(frames)]
        t0 = time.perf_counter()
        out = law.step(frame)
        times.append((time.perf_counter() - t0) * 1e3)
        found += out.status.value in ("ok", "converged")
    times.sort()
    return times, found


def simulated_frames(count: int) -> list[DepthFrame]:
    """Frames of the pybullet ToF camera (configs/pantilt_tof_tracking_sim.yaml's set-up) around
    the sphere, or none when the simulator is not installed."""
    try:
        from depthservo.hal.config import parse_rig
        from depthservo.hal.rig import build_rig
    except ImportError:  # pragma: no cover - hal is always there
        return []
    data = {
        "name": "bench_pbvs", "clock": {"type": "sim"},
        "simulation": {"scene": "sphere_pole", "seed": 0, "options": {"distance": 1.2}},
        "devices": {
            "pan_tilt": {"kind": "pan_tilt", "backend": "sim.pantilt"},
            "camera": {"kind": "depth_camera", "backend": "sim.tof", "mount": {"parent": "pan_tilt"},
                       "params": {"fx": 154.4, "fy": 154.4, "cx": 87.5, "cy": 71.5}},
        },
    }
    try:
        rig = build_rig(parse_rig(data))
    except Exception:  # no pybullet or no simulated backends: the synthetic figures stand alone
        return []
    frames = []
    with rig:
        rng = np.random.default_rng(2)
        for i in range(count):
            rig["pan_tilt"].teleport(np.radians([-19.0, -19.5]) + rng.uniform(-0.25, 0.25, 2))
            frames.append(rig["camera"].capture(sequence=i))
    return frames


#: The sweep of :func:`occlusion_sweep`: sphere distances (m) and hidden fractions of its disc.
SWEEP_DISTANCES_M = (0.6, 0.8, 1.0, 1.2, 1.5, 2.0)
SWEEP_HIDDEN = (0.0, 0.25, 0.5, 0.6)


def occlusion_sweep(frames_per_cell: int = 12, distances: Sequence[float] = SWEEP_DISTANCES_M,
                    hidden: Sequence[float] = SWEEP_HIDDEN) -> dict[str, float]:
    """Where the detector holds: a sphere ``d`` m away on the optical axis of the pybullet ToF camera
    (configs/pantilt_tof_tracking_sim.yaml's: fx 154.4, 176 x 144, noise and flying pixels on), a
    panel half-way to it hiding the fraction ``h`` of its disc from the left (the panel's edge is
    at u = u_c - r + 2 r h). A frame counts as found when the detected centre is within 1.5 px of
    the true one (about 0.01 rad). Returns ``found_<d>m_hidden<h>`` (fraction of the frames) and,
    per hidden fraction, ``max_range_m_hidden<h>``: the farthest distance up to which every
    distance of the sweep finds >= 3/4 of the frames (0: not even the nearest).
    """
    try:
        from depthservo.hal.config import parse_rig
        from depthservo.hal.rig import build_rig
        from depthservo.sim_backends.scenes.core import Box as PanelBox
    except ImportError:  # pragma: no cover - no simulator: no sweep
        return {}
    from depthservo.controllers.sphere_detection import SphereDetector

    detector = SphereDetector()
    out: dict[str, float] = {}
    found: dict[tuple[float, float], float] = {}
    for d in distances:
        data = {
            "name": "bench_pbvs_sweep", "clock": {"type": "sim"},
            "simulation": {"scene": "sphere_pole", "seed": 0,
                           "options": {"distance": d, "pan_offset_deg": 0.0, "tilt_offset_deg": 0.0}},
            "devices": {
                "pan_tilt": {"kind": "pan_tilt", "backend": "sim.pantilt"},
                "camera": {"kind": "depth_camera", "backend": "sim.tof", "mount": {"parent": "pan_tilt"},
                           "params": {"fx": 154.4, "fy": 154.4, "cx": 87.5, "cy": 71.5}},
            },
        }
        with build_rig(parse_rig(data)) as rig:
            cam: Any = rig["camera"]  # a simulated ToF camera (capture, true_pose)
            scene = rig.resource("sim.world").scene
            w_T_c = cam.true_pose().matrix
            p_c = w_T_c[:3, :3].T @ (scene.objects["sphere"].position - w_T_c[:3, 3])
            k = cam.intrinsics
            u, v = k.fx * p_c[0] / p_c[2] + k.cx, k.fy * p_c[1] / p_c[2] + k.cy
            r_px = k.fx * 0.05 / float(np.linalg.norm(p_c))
            for h in hidden:
                if h > 0.0:  # a 0.3 x 0.4 m panel at half the distance, its right edge where it must be
                    z = 0.5 * p_c[2]
                    edge_x = ((u - r_px + 2.0 * r_px * h) - k.cx) / k.fx * z
                    panel = np.eye(4)
                    panel[:3, :3] = w_T_c[:3, :3]
                    panel[:3, 3] = w_T_c[:3, :3] @ np.array([edge_x - 0.15, 0.0, z]) + w_T_c[:3, 3]
                    scene.add_object("panel", PanelBox((0.15, 0.2, 0.005)), panel, "wood")
                ok = 0
                for i in range(frames_per_cell):
                    det = detector.detect(cam.capture(sequence=i))
                    ok += det is not None and math.hypot(det.u - u, det.v - v) < 1.5
                if h > 0.0:
                    scene.remove_object("panel")
                found[(d, h)] = ok / frames_per_cell
                out[f"found_{d:g}m_hidden{h:g}"] = found[(d, h)]
    for h in hidden:
        reach = 0.0
        for d in distances:
            if found[(d, h)] < 0.75:
                break
            reach = d
        out[f"max_range_m_hidden{h:g}"] = reach
    return out


def run(quick: bool = False) -> dict[str, float | int | str]:
    """Median and 95th percentile time of detection + law per 176 x 144 frame.

    ``median_step_ms``: analytic ToF-like frames (:func:`synthetic_tof_frame`);
    ``sim_median_step_ms``: frames of the pybullet ToF camera in the sphere_pole scene (floor, table,
    wall, pole: more regions to examine), when the simulator is available.
    """
    law = PanTiltPbvsLaw()
    n = 40 if quick else 300
    rng = np.random.default_rng(1)
    frames = []
    for i in range(min(n, 60)):
        ang = rng.uniform(-0.3, 0.3, size=2)
        centre = sphere_at_angles(ang[0], ang[1] * 0.8, rng.uniform(0.7, 2.0))
        frames.append(synthetic_tof_frame(spheres=[(centre, 0.05)], seed=i, background_depth=2.5))
    times, found = _time_steps(law, frames, n)
    out: dict[str, float | int | str] = {
        "frames": n,
        "resolution": f"{TOF_INTRINSICS.width}x{TOF_INTRINSICS.height}",
        "median_step_ms": statistics.median(times),
        "p95_step_ms": times[int(0.95 * (n - 1))],
        "detection_rate": found / n,
        "goal_ms": 5.0,
    }
    sim = simulated_frames(10 if quick else 40)
    if sim:
        m = 30 if quick else 200
        sim_times, sim_found = _time_steps(law, sim, m)
        out["sim_median_step_ms"] = statistics.median(sim_times)
        out["sim_p95_step_ms"] = sim_times[int(0.95 * (m - 1))]
        out["sim_detection_rate"] = sim_found / m
        out.update(occlusion_sweep(frames_per_cell=3 if quick else 12))
    out.update(rig_rate(quick))
    return out


# -- the real-time CAN rig ------------------------------------------------------------------------
def rig_rate(quick: bool = False) -> dict[str, float | str]:
    """Seed 002 as ``depthservo run configs/pantilt_tof_tracking.yaml`` with ``clock: {type:
    wall}``: PowerCube driver I/O thread, simulated modules thread, world stepping itself, the loop
    in wall time, the sphere moving across the view for 4 s (1.3 s with ``quick``).

    ``rig_rate_ratio`` = control rate / camera frame rate (goal >= 0.9 on a 2-core machine);
    ``baseline_rig_rate_ratio``: the same run rendered by TinyRenderer (the path before the raster
    renderer), in the same invocation; ``rig_*_ms``: the loop's median time split
    (tools/bench/loop.py; ``simulation`` is the loop's wait for its next period)."""
    from depthservo.tools.bench.loop import pbvs_loop

    n = 40 if quick else 120
    out: dict[str, float | str] = {}
    for renderer, prefix in (("raster", "rig"), ("tiny", "baseline_rig")):
        figures, result = pbvs_loop(n, wall=True, renderer=renderer)
        out[f"{prefix}_control_rate_hz"] = round(float(result.control_rate_hz), 2)
        out[f"{prefix}_rate_ratio"] = round(float(result.rate_ratio), 3)
        out[f"{prefix}_iterations"] = float(result.iterations)
        if prefix == "rig":
            out["rig_camera_rate_hz"] = round(float(result.camera_rate_hz), 2)
            out["rig_stop_reason"] = result.reason
            out.update({f"rig_{k[len('pbvs_wall_'):]}": v for k, v in figures.items() if k.endswith("_ms")})
    return out
