"""ICP odometry (KISS-ICP wrapper) on an analytic room with spheres (seed 004's position update), and
on real Kinect frames (TUM fr1/xyz) against their motion-capture ground truth."""

from __future__ import annotations

import itertools
import math
import os
from pathlib import Path

import numpy as np
import pytest

from depthservo.estimation.icp_odometry import IcpOdometry, depth_to_points, planar_motion
from depthservo.hal.cameras.replay import ReplayCamera, ReplayParams
from depthservo.hal.clock import SimClock
from depthservo.hal.kinematics import make_transform
from depthservo.hal.rig import BuildContext
from depthservo.hal.types import DepthFrame
from tests.unit.test_estimation_planes import B_R_C, K160, camera_rotation, render

ROOM = [
    (np.array([0.0, 0.0, 1.0]), 0.0),
    (np.array([0.0, 1.0, 0.0]), 1.0),
    (np.array([0.0, 1.0, 0.0]), -1.0),
    (np.array([1.0, 0.0, 0.0]), 4.0),
]
SPHERES = [
    ((2.5, 0.6, 0.3), 0.3),
    ((3.0, -0.5, 0.5), 0.35),
    ((2.0, -0.7, 1.2), 0.25),
    ((3.2, 0.2, 1.5), 0.4),
    ((1.8, 0.5, 0.9), 0.2),
]
B_T_C = np.eye(4)
B_T_C[:3, :3] = B_R_C
B_T_C[:3, 3] = (0.1, 0.0, 0.45)


def render_room(w_T_c: np.ndarray, max_range: float = 4.0) -> np.ndarray:
    """z-depth of the room planes and spheres (ray-sphere: |c + t d - s|^2 = r^2, nearest t > 0)."""
    w_R_c, c = w_T_c[:3, :3], w_T_c[:3, 3]
    d = render(w_R_c, tuple(c), planes=ROOM, max_range=100.0).astype(np.float64)
    x, y = K160.normalised_grid()
    rays = np.stack([x, y, np.ones_like(x)], -1) @ w_R_c.T
    best = np.where(d > 0, d, np.inf)
    for centre, r in SPHERES:
        oc = c - np.asarray(centre)
        a = (rays * rays).sum(-1)
        b = 2 * (rays @ oc)
        disc = b * b - 4 * a * (oc @ oc - r * r)
        t = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0.0))) / (2 * a), np.inf)
        best = np.minimum(best, np.where(t > 0, t, np.inf))
    best[best > max_range] = 0.0
    return best.astype(np.float32)


def test_icp_odometry_recovers_planar_steps():
    """Base steps 5 cm forward and turns 2 deg a frame: KISS-ICP's base motion after one warm-up step."""
    icp = IcpOdometry(max_range=4.0, subsample=1)  # 160x120: every pixel (2x is for 640x480)
    assert icp.config.mapping.voxel_size == pytest.approx(0.04) and icp.config.data.deskew is False
    poses = [make_transform((0.3 + 0.05 * i, 0.0, 0.0), (0.0, 0.0, math.radians(2.0 * i))) for i in range(5)]
    got = []
    for i, w_T_b in enumerate(poses):
        step = icp.register(DepthFrame(render_room(w_T_b @ B_T_C), K160, 0.1 * i))
        assert step is not None and step.n_points > 5000
        got.append(planar_motion(step.base_motion(B_T_C)))
    assert got[0] == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    for i in range(2, 5):  # the first step starts from a zero-velocity guess
        dx, dy, dyaw = planar_motion(np.linalg.inv(poses[i - 1]) @ poses[i])
        assert got[i][0] == pytest.approx(dx, abs=0.01) and got[i][1] == pytest.approx(dy, abs=0.01)
        assert math.degrees(got[i][2]) == pytest.approx(math.degrees(dyaw), abs=0.25)


def test_icp_skips_empty_frames_and_subsamples():
    icp = IcpOdometry(max_range=4.0)
    assert icp.register(DepthFrame(np.zeros(K160.shape, np.float32), K160, 1.0)) is None
    assert icp.frames == 0
    frame = DepthFrame(render(camera_rotation(0.0)), K160, 0.0)
    pts = depth_to_points(frame, subsample=2)
    assert pts.shape == ((frame.depth[::2, ::2] > 0).sum(), 3)
    near = depth_to_points(frame, subsample=1, max_range=2.0)
    assert len(near) > 0 and near[:, 2].max() <= 2.0


# -- real Kinect data -------------------------------------------------------------------------------
REPO = Path(__file__).resolve().parents[2]
TUM_DIR = Path(os.environ.get("DEPTHSERVO_TUM_DIR", REPO.parent / "shared" / "data" / "tum_fr1_xyz"))
#: measured on the 37-frame excerpt (640x480, 2x subsampled, 5 cm voxels): 1.8 cm of end error over
#: 0.39 m of ground-truth path, 0.046 per metre; the bound leaves room for KISS-ICP versions
MAX_ERROR_PER_METRE = 0.08


@pytest.mark.skipif(not (TUM_DIR / "depth.txt").is_file(), reason=f"TUM fr1/xyz not found at {TUM_DIR}")
def test_kiss_icp_on_tum_fr1_xyz_against_ground_truth(record_property) -> None:
    clock = SimClock()
    cam = ReplayCamera.build("kinect", ReplayParams(path=str(TUM_DIR)), BuildContext(rig=None, clock=clock))
    icp = IcpOdometry(max_range=4.0, voxel_size=0.05, subsample=2)
    est, truth = [], []
    with cam:
        t0 = clock.now()
        for i in range(cam.frame_count):
            clock.set(t0 + float(cam.offsets[i]))
            step = icp.register(cam.read())
            assert step is not None
            est.append(step.c0_T_c)
            truth.append(cam.true_pose().matrix)
    c0_T_w = np.linalg.inv(truth[0])
    gt = [c0_T_w @ t for t in truth]
    path = sum(float(np.linalg.norm(b[:3, 3] - a[:3, 3])) for a, b in itertools.pairwise(gt))
    errors = [float(np.linalg.norm(e[:3, 3] - g[:3, 3])) for e, g in zip(est, gt, strict=True)]
    per_metre = errors[-1] / path
    record_property("icp_error_per_metre", per_metre)
    assert path > 0.3  # the excerpt moves ~0.4 m
    assert per_metre < MAX_ERROR_PER_METRE, (errors[-1], path)
    assert max(errors) < MAX_ERROR_PER_METRE * path * 1.5
