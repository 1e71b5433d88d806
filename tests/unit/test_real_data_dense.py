"""The dense depth law on real Kinect frames (TUM fr1/xyz) agrees with the motion-capture motion.

For a pair of frames (i current, j reference) the ground truth gives c_T_c* = (w_T_ci)^-1 w_T_cj,
the reference (desired) camera in the current camera frame (TUM poses are world_T_camera, optical
frame, z forward). Moving the current camera towards the reference means a translation along the
translation of c_T_c*, so the law's camera-frame linear velocity must point the same way: we
measure cos(v, t) over the pairs (i, i + k), k = 4..8, in both directions (each frame of a pair
serves once as the reference).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from depthservo.controllers.base import StepStatus
from depthservo.controllers.dense_depth import DenseDepthLaw, DenseDepthParams
from depthservo.hal.clock import SimClock
from depthservo.hal.interfaces import GroundTruth
from depthservo.hal.rig import single_device_rig

REPO = Path(__file__).resolve().parents[2]
TUM_DIR = Path(os.environ.get("DEPTHSERVO_TUM_DIR", REPO.parent / "shared" / "data" / "tum_fr1_xyz"))
pytestmark = pytest.mark.skipif(
    not (TUM_DIR / "depth.txt").is_file(),
    reason=f"TUM fr1/xyz excerpt not found at {TUM_DIR} (set DEPTHSERVO_TUM_DIR)",
)

MIN_MEAN_COSINE = 0.8  # measured: 0.95 (default law, full resolution)
MIN_PAIR_COSINE = 0.5  # measured: 0.84


def served_frames_and_poses():
    """Every frame of the sequence as the replay backend serves it, with its ground-truth pose."""
    clock = SimClock()
    cam = single_device_rig("replay", {"path": str(TUM_DIR)}, "kinect", clock)["kinect"]
    assert isinstance(cam, GroundTruth)
    frames, poses = [], []
    with cam:
        t0 = clock.now()
        for i in range(cam.frame_count):
            clock.set(t0 + float(cam.offsets[i]))
            frame = cam.read()
            assert frame.sequence == i
            frames.append(frame)
            poses.append(cam.true_pose().matrix)
    return frames, poses


def test_dense_law_translation_agrees_with_ground_truth(record_property):
    frames, poses = served_frames_and_poses()
    law = DenseDepthLaw(DenseDepthParams())
    cosines: dict[int, list[float]] = {}
    for k in range(4, 9):
        for i in range(0, len(frames) - k, 3):
            for cur, ref in ((i, i + k), (i + k, i)):
                c_T_cstar = np.linalg.inv(poses[cur]) @ poses[ref]
                t = c_T_cstar[:3, 3]
                assert np.linalg.norm(t) > 0.01  # the camera really moved (fr1/xyz: 3-6 cm here)
                out = law.step(frames[cur], frames[ref])
                assert out.status == StepStatus.OK, out.info.get("reason")
                assert out.info["valid_fraction"] > 0.4
                v = out.twist.linear
                cosines.setdefault(k, []).append(float(v @ t / (np.linalg.norm(v) * np.linalg.norm(t))))
    every = np.concatenate([np.array(c) for c in cosines.values()])
    mean = float(every.mean())
    per_k = {k: round(float(np.mean(c)), 3) for k, c in cosines.items()}
    record_property("mean_cosine", mean)
    record_property("cosine_per_k", per_k)
    print(f"\ndense depth law vs ground truth on {every.size} pairs of TUM fr1/xyz: mean cos {mean:.3f}, "
          f"min {every.min():.3f}, per k {per_k}")
    assert mean > MIN_MEAN_COSINE
    assert every.min() > MIN_PAIR_COSINE
    # the same frame as its own reference: nothing to do
    still = law.step(frames[10], frames[10])
    assert still.status == StepStatus.OK and np.linalg.norm(still.twist.vector) < 1e-9
    assert still.residual < 1e-9 and still.inlier_fraction == 1.0
