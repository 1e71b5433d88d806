"""``depthservo bench navigation``: the cost of the seed-004 navigator and of the whole 61 m run.

* ``dvg_ms_per_frame``: the paper's vanishing-point DVG on 320x240 Kinect frames of the corridor
  (median over poses along it; goal <= 30 ms); ``normals_dvg_ms_per_frame`` the normals-based one;
* ``icp_ms_per_frame``: a KISS-ICP registration of a 320x240 frame (2x subsampled) moving down the
  corridor, started at the odometry motion;
* ``ukf_predict_us`` / ``ukf_step_us``: one 8-state prediction; one 10 ms step of the navigator as
  it runs (a prediction, plus a fifth of the per-frame updates: constraints, DVG yaw, ICP position);
* ``realtime_factor``: simulated / wall time of the whole run of
  ``configs/kurt2_corridor_navigation.yaml`` (61 m, every method, 320x240; goal >= 1), with its
  end errors; ``--quick``: 5 m at 160x120.
* ``load_average_1min``: the machine's load when the run started (the figures are CPU-bound).
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from depthservo.estimation.dvg import ManhattanHeading
from depthservo.estimation.heading import DvgStatus
from depthservo.estimation.icp_odometry import IcpOdometry
from depthservo.estimation.nav_ukf import PaperUkf
from depthservo.estimation.paper_navigator import FrameFeatures, MotionStep, NavigatorSettings, PaperNavigator
from depthservo.estimation.vp_gyro import VanishingPointDvg, VpDvgResult
from depthservo.hal.config import load_rig, parse_rig
from depthservo.hal.kinematics import make_transform
from depthservo.hal.rig import build_rig

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "kurt2_corridor_navigation.yaml"
MOUNT = {"translation": [0.10, 0.0, 0.45], "rpy_deg": [-90, 0, -90]}


def _frames(width: int, height: int, n: int) -> tuple[list[Any], np.ndarray]:
    rig = build_rig(
        parse_rig(
            {
                "name": "bench_corridor",
                "simulation": {"scene": "corridor", "seed": 4},
                "devices": {
                    "base": {"kind": "wheeled_base", "backend": "sim.kurt2", "params": {"visual": False}},
                    "camera": {
                        "kind": "depth_camera",
                        "backend": "sim.kinect",
                        "params": {"width": width, "height": height, "noise": True},
                        "mount": {"parent": "base", "transform": MOUNT},
                    },
                },
            },
            "<bench>",
        )
    )
    try:
        rig.activate()
        base, cam = rig["base"], rig["camera"]
        frames = []
        for i in range(n):
            base.teleport(2.0 + 0.07 * i, 0.1 * math.sin(i / 7), math.radians(4.0 * math.sin(i / 5)))
            frames.append(cam.capture())
        return frames, rig.config.devices["camera"].mount.transform.matrix()  # type: ignore[union-attr]
    finally:
        rig.close()


def _median_ms(fn: Any, items: list[Any]) -> float:
    times = []
    for item in items:
        tic = time.perf_counter()
        fn(item)
        times.append((time.perf_counter() - tic) * 1e3)
    return float(np.median(times))


def _ukf_us(n: int) -> tuple[float, float]:
    settings = NavigatorSettings()
    b_T_c = make_transform((0.10, 0.0, 0.45), np.radians([-90.0, 0.0, -90.0]))
    ukf = PaperUkf()
    rates = np.array([0.0, 0.0, 0.1])
    tic = time.perf_counter()
    for _ in range(n):
        ukf.predict(0.01, 0.004, rates)
    predict_us = (time.perf_counter() - tic) / n * 1e6
    nav = PaperNavigator(settings, b_T_c, heading="vp", icp=False)
    vp = VpDvgResult(DvgStatus.FOUND, 0.0, yaw_rel=0.001, sigma_rad=math.radians(0.5))
    tic = time.perf_counter()
    for k in range(n):
        nav.predict(MotionStep(0.01 * (k + 1), 0.01, 0.004, 0.0, rates))
        if k % 20 == 0:  # a frame every 0.2 s
            nav.on_frame(FrameFeatures(0.01 * k, k, vp=vp), 0.0)
    return predict_us, (time.perf_counter() - tic) / n * 1e6


def run(quick: bool = False) -> dict[str, object]:
    load = os.getloadavg()[0]
    frames, b_T_c = _frames(320, 240, 8 if quick else 30)
    dvg = VanishingPointDvg(b_T_c)
    normals = ManhattanHeading(b_T_c[:3, :3])
    out: dict[str, object] = {"load_average_1min": load}
    out["dvg_ms_per_frame"] = _median_ms(dvg.update, frames)
    out["normals_dvg_ms_per_frame"] = _median_ms(normals.update, frames)
    icp = IcpOdometry(4.0, subsample=2, max_iterations=10, max_points_per_voxel=5)
    guess = np.linalg.inv(b_T_c) @ make_transform((0.07, 0.0, 0.0), (0.0, 0.0, 0.0)) @ b_T_c
    out["icp_ms_per_frame"] = _median_ms(lambda f: icp.register(f, guess), frames)
    out["ukf_predict_us"], out["ukf_step_us"] = _ukf_us(300 if quick else 2000)

    from depthservo.tools.experiments.base import RunContext, experiment_for

    config = load_rig(CONFIG)
    if quick:
        data = config.model_dump(mode="json")
        data["devices"]["camera"]["params"].update(width=160, height=120)
        data["experiment"]["params"].update(max_distance_m=5.0, map=False, plots=False)
        config = parse_rig(data, "<bench>")
    experiment, _ = experiment_for(config, str(CONFIG))
    result = experiment.run(RunContext(config, str(CONFIG), None))
    out["run_distance_m"] = result.distance_m
    out["run_frames"] = result.frames
    out["realtime_factor"] = result.realtime_factor
    out["run_wall_time_s"] = result.wall_time_s
    for method, err in result.end_error_m.items():
        out[f"end_error_m_{method}"] = err
    for method, rms in result.heading_rms_deg.items():
        out[f"heading_rms_deg_{method}"] = rms
    out["dvg_success_rate"] = result.dvg_success_rate
    return out
