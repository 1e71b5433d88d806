"""``depthservo bench sim-camera``: frames per second of the simulated depth cameras.

Each figure is the rate of complete ``camera.read()`` calls (rendering, depth conversion and the
sensor model with noise on) in lockstep, the world advancing by one frame period between reads
while the carrying robot moves (so that no frame is a cached copy):

* ``kinect_320x240_fps`` / ``kinect_640x480_fps``: the Kinect on the Viper 650 over the tabletop
  scene (seed 000), the arm following a small camera twist, with the default renderer (raster);
* ``baseline_fps``: the same 320x240 rig with pybullet's TinyRenderer (``simulation.renderer:
  tiny``, the path before the raster renderer), measured in the same run, batches of the two
  rigs interleaved so that both see the same load; ``speedup_320x240`` is the ratio (goal >= 2);
* ``tof_176x144_fps``: the time-of-flight camera on the PW70 pan-tilt, sphere scene (seed 002);
* ``kinect_320x240_render_ms`` / ``kinect_320x240_model_ms`` / ``model_share``: the split of one
  320x240 frame between rendering and the noise model, and the model's share of the frame
  (goal <= 0.10); ``baseline_render_ms``: TinyRenderer's rendering of the same frame;
* ``load_average_1min``: the machine's load when the run started (the figures are CPU-bound:
  other processes on the 2 cores lower them; the ratios travel between machines).

Each rate is the median over batches of 15 frames (robust to short load spikes).
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np

from depthservo.hal.config import parse_rig
from depthservo.hal.rig import build_rig
from depthservo.hal.types import Frame, Twist


def _kinect_rig(width: int, height: int, renderer: str = "raster") -> dict[str, Any]:
    return {
        "name": f"bench_kinect_{width}x{height}",
        "simulation": {"scene": "tabletop", "seed": 0, "renderer": renderer},
        "devices": {
            "arm": {"kind": "arm", "backend": "sim.viper650"},
            "camera": {
                "kind": "depth_camera",
                "backend": "sim.kinect",
                "params": {"width": width, "height": height, "noise": True},
                "mount": {"parent": "arm", "transform": {"translation": [0.0, 0.0, 0.06]}},
            },
        },
    }


def _tof_rig() -> dict[str, Any]:
    return {
        "name": "bench_tof",
        "simulation": {"scene": "sphere_pole", "seed": 2, "options": {"motion": "linear"}},
        "devices": {
            "head": {"kind": "pan_tilt", "backend": "sim.pantilt"},
            "camera": {"kind": "depth_camera", "backend": "sim.tof", "mount": {"parent": "head"}},
        },
    }


class _CameraRun:
    """One rig whose camera is read frame after frame while its robot moves."""

    def __init__(self, config: dict[str, Any], move: str) -> None:
        self.rig = build_rig(parse_rig(config, "<bench>"))
        self.rig.activate()
        self.cam: Any = self.rig["camera"]
        self.move = move
        self.mover: Any = self.rig["arm"] if move == "arm" else self.rig["head"]
        self.period = 1.0 / float(self.cam.rate_hz)
        self.twist = Twist(np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.05]), Frame.CAMERA)
        self.i = 0
        self.rates: list[float] = []
        self.batch(3, record=False)  # warm-up (and the renderer's first-call compilation)

    def one(self) -> None:
        if self.move == "arm":
            self.mover.set_twist(self.twist)
        else:
            self.mover.set_velocity(0.05 * (1 if (self.i // 20) % 2 == 0 else -1), 0.0)
        clock = self.rig.clock
        clock.sleep_until(clock.now() + self.period)
        self.cam.read()
        self.i += 1

    def batch(self, n: int, record: bool = True) -> None:
        t0 = time.perf_counter()
        for _ in range(n):
            self.one()
        if record:
            self.rates.append(n / (time.perf_counter() - t0))

    @property
    def fps(self) -> float:
        return float(np.median(self.rates))

    def split(self, n: int) -> dict[str, float]:
        """Median render and sensor-model times of one frame (ms)."""
        t_render, t_model = [], []
        for _ in range(n):
            t0 = time.perf_counter()
            render = self.cam.render_truth()
            t1 = time.perf_counter()
            self.cam._measure(render)
            t_model.append(time.perf_counter() - t1)
            t_render.append(t1 - t0)
        return {"render_ms": float(np.median(t_render)) * 1e3, "model_ms": float(np.median(t_model)) * 1e3}

    def close(self) -> None:
        self.rig.close()


def _fps(runs: list[_CameraRun], frames: int) -> None:
    """Read ``frames`` frames on every run, in interleaved batches of 15."""
    done = 0
    while done < frames:
        batch = min(15, frames - done)
        for r in runs:
            r.batch(batch)
        done += batch


def run(quick: bool = False) -> dict[str, object]:
    """Measure the camera rates; ``quick`` uses fewer frames."""
    n = 15 if quick else 90
    out: dict[str, object] = {"load_average_1min": round(os.getloadavg()[0], 2)}
    fast = _CameraRun(_kinect_rig(320, 240, "raster"), "arm")
    base = _CameraRun(_kinect_rig(320, 240, "tiny"), "arm")
    try:
        _fps([fast, base], n)
        split = fast.split(max(n // 3, 5))
        base_split = base.split(max(n // 6, 3))
        out["kinect_320x240_fps"] = round(fast.fps, 2)
        out["baseline_fps"] = round(base.fps, 2)
        out["speedup_320x240"] = round(fast.fps / base.fps, 2)
        out["kinect_320x240_render_ms"] = round(split["render_ms"], 2)
        out["kinect_320x240_model_ms"] = round(split["model_ms"], 2)
        out["model_share"] = round(split["model_ms"] / (split["render_ms"] + split["model_ms"]), 3)
        out["baseline_render_ms"] = round(base_split["render_ms"], 2)
    finally:
        fast.close()
        base.close()
    big = _CameraRun(_kinect_rig(640, 480), "arm")
    try:
        _fps([big], max(n // 3, 5))
        out["kinect_640x480_fps"] = round(big.fps, 2)
    finally:
        big.close()
    tof = _CameraRun(_tof_rig(), "head")
    try:
        _fps([tof], n)
        out["tof_176x144_fps"] = round(tof.fps, 2)
    finally:
        tof.close()
    out["frames"] = n
    return out
