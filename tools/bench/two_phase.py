"""``depthservo bench two-phase``: time of one phase-one step of the two-phase law (seed 001).

One phase-one step is what the targeted mode does every iteration: detect and describe the
keypoints of the current colour image, back-project them with the depth map, match them against
the target view's (cached once per reference, with its FLANN index), keep the salient ones
(strength threshold + ratio test), the RANSAC rigid check, and the law's twist. Frames: the
simulated grasp scene (poster layout) seen by the Kinect model from the target view and from a
view 12 cm / 10 deg away, at 640x480 and 320x240. Figures (milliseconds of wall time, this
machine; ``load_average`` says how busy it was, and ``*_cpu_ms_*`` the processor time the step
took, all threads of this process: on a machine shared with other jobs the wall time grows with
the load, the processor time much less):

* ``phase1_ms_640x480`` (goal <= 30 ms), ``phase1_ms_320x240``: SIFT + FLANN, the image law
  (the defaults); ``p95_ms_*`` their 95th percentiles, ``phase1_cpu_ms_*`` their processor time;
* ``phase1_pose_ms_320x240``: the pose law on the same matches;
* ``phase1_orb_ms_640x480``, ``phase1_orb_ms_320x240``: ORB + FLANN-LSH;
* ``detect_ms_640x480``: SIFT detection and description alone;
* ``salient_matches_*`` / ``inliers_*``: what the step found.
"""

from __future__ import annotations

import os
import time
from typing import Any, cast

import numpy as np

from depthservo.controllers.feature_ibvs import FeatureIbvsLaw, FeatureIbvsParams
from depthservo.controllers.feature_matching import FeatureParams, extract_features
from depthservo.controllers.feature_pbvs import FeaturePbvsLaw, FeaturePbvsParams
from depthservo.hal.config import parse_rig
from depthservo.hal.interfaces import Arm, DepthCamera
from depthservo.hal.kinematics import make_transform
from depthservo.hal.rig import build_rig
from depthservo.hal.types import DepthFrame
from depthservo.tools.experiments.motion import camera_joints, place_arm


def _frames(width: int, height: int) -> tuple[DepthFrame, DepthFrame]:
    """(target view, a view 12 cm / 10 deg away) of the grasp scene at this resolution."""
    config = parse_rig({
        "name": "bench_two_phase",
        "clock": {"type": "sim"},
        "simulation": {"scene": "grasp", "seed": 1},
        "devices": {
            "arm": {"kind": "arm", "backend": "sim.wam_pantilt"},
            "camera": {"kind": "depth_camera", "backend": "sim.kinect", "mount": {"parent": "arm"},
                       "params": {"width": width, "height": height, "noise": True}},
        },
    })
    with build_rig(config) as rig:
        arm, camera = cast(Arm, rig["arm"]), cast(DepthCamera, rig["camera"])
        reference = camera.read()
        world_T_goal = camera.true_pose().matrix  # type: ignore[attr-defined]
        offset = make_transform((0.08, -0.05, -0.07), np.radians((4.0, -6.0, 6.0)))
        q = camera_joints(arm, world_T_goal @ offset, np.asarray(arm.joint_state().position))
        place_arm(arm, rig.clock, q, 1.0 / camera.rate_hz)
        return reference, camera.read()


def _time(
    law: Any, current: DepthFrame, reference: DepthFrame, reps: int
) -> tuple[np.ndarray, np.ndarray, Any]:
    """Wall and processor milliseconds of ``reps`` steps, and the last output."""
    out = law.step(current, reference)  # the target's features and index, once
    ms, cpu = np.empty(reps), np.empty(reps)
    for i in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        out = law.step(current, reference)
        ms[i], cpu[i] = (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3
    return ms, cpu, out


def run(quick: bool = False) -> dict[str, float]:
    """Figures of the module doc; ``quick`` uses few repetitions."""
    reps = 5 if quick else 40
    result: dict[str, float] = {"load_average": float(os.getloadavg()[0])}
    for width, height in ((640, 480), (320, 240)):
        reference, current = _frames(width, height)
        tag = f"{width}x{height}"
        ms, cpu, out = _time(FeatureIbvsLaw(), current, reference, reps)
        result[f"phase1_ms_{tag}"] = float(np.median(ms))
        result[f"p95_ms_{tag}"] = float(np.percentile(ms, 95))
        result[f"phase1_cpu_ms_{tag}"] = float(np.median(cpu))
        result[f"salient_matches_{tag}"] = float(out.info.get("salient_matches", 0))
        result[f"inliers_{tag}"] = float(out.info.get("inliers", 0))
        orb = FeatureParams(detector="orb")
        ms_orb, _, _ = _time(FeatureIbvsLaw(FeatureIbvsParams(features=orb)), current, reference, reps)
        result[f"phase1_orb_ms_{tag}"] = float(np.median(ms_orb))
        if width == 640:
            detect = np.empty(reps)
            for i in range(reps):
                t0 = time.perf_counter()
                extract_features(current, FeatureParams())
                detect[i] = (time.perf_counter() - t0) * 1e3
            result["detect_ms_640x480"] = float(np.median(detect))
            result["goal_30ms_met_640x480"] = float(result["phase1_ms_640x480"] <= 30.0)
        else:
            ms_pose, _, _ = _time(FeaturePbvsLaw(FeaturePbvsParams()), current, reference, reps)
            result["phase1_pose_ms_320x240"] = float(np.median(ms_pose))
    return result
