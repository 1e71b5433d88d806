"""Dense depth servoing on real Kinect geometry: a virtual camera inside a TUM fr1/xyz frame.

The real-data check of issue 12 (depthservo.tools.experiments.dense_servo.cloud): the point
cloud of a real frame is re-rendered from the moving virtual camera every step, with fresh
Kinect-model noise, and the law servoes it back from the paper's start range (lockstep time).
``depthservo bench dense-cloud`` runs 50 such starts; here two, at 160x120.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from depthservo.hal.cameras.tum_format import TUM_DEFAULT_INTRINSICS, load_sequence, read_depth_png
from depthservo.tools.experiments.dense_servo.cloud import CloudCheckParams, PointCloud, run_cloud_start

REPO = Path(__file__).resolve().parents[2]
TUM_DIR = Path(os.environ.get("DEPTHSERVO_TUM_DIR", REPO.parent / "shared" / "data" / "tum_fr1_xyz"))
pytestmark = pytest.mark.skipif(
    not (TUM_DIR / "depth.txt").is_file(),
    reason=f"TUM fr1/xyz excerpt not found at {TUM_DIR} (set DEPTHSERVO_TUM_DIR)",
)


def test_the_cloud_renders_the_real_frame_back() -> None:
    depth = read_depth_png(load_sequence(TUM_DIR).depth_path(0))
    cloud = PointCloud.from_depth(depth, TUM_DEFAULT_INTRINSICS)
    target = TUM_DEFAULT_INTRINSICS.scaled(320, 240)
    seen = cloud.render(np.eye(4), target)
    block = depth.reshape(240, 2, 320, 2).max(axis=(1, 3))
    both = (seen > 0) & (block > 0) & (depth.reshape(240, 2, 320, 2).min(axis=(1, 3)) > 0)
    assert both.mean() > 0.6
    assert np.median(np.abs(seen[both] - block[both])) < 0.01  # the nearest surface of each block
    moved = cloud.render(np.array([[1, 0, 0, 0.05], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]), target)
    assert 0.4 < (moved > 0).mean() < (seen > 0).mean()  # 5 cm sideways: what leaves the cloud is a hole


@pytest.mark.parametrize("seed", [0, 2])
def test_virtual_camera_servoes_back_in_a_real_frame(seed: int) -> None:
    row = run_cloud_start(CloudCheckParams(path=str(TUM_DIR), width=160, height=120), seed)
    assert 0.05 <= row["initial_translation_error_m"] <= 0.15
    assert 5.0 <= row["initial_rotation_max_component_deg"] <= 22.0
    assert row["initial_view_fraction"] >= 0.6
    assert row["converged"] and row["success"], row
    assert row["final_translation_error_m"] < 0.003 and row["final_rotation_error_deg"] < 0.4
