"""The paper's depth visual gyroscope on analytic corridor depth maps: MSAC planes (Algorithm 1),
lines from plane pairs (eq. 9), the central vanishing point and yaw / pitch (eqs. 1-4), statuses.
(Rendered Kinect frames of the simulated corridor: tests/sim/test_navigation.py.)"""

from __future__ import annotations

import math

import numpy as np
import pytest

from depthservo.estimation.depth_points import voxel_filter
from depthservo.estimation.heading import DvgStatus
from depthservo.estimation.msac import MsacSettings, algorithm1, fit_floor, group_parallel, orthogonal_planes
from depthservo.estimation.vanishing_point import intersect_lines, plane_pair_line, yaw_pitch
from depthservo.estimation.vp_gyro import VanishingPointDvg
from depthservo.hal.kinematics import make_transform
from depthservo.hal.types import CameraIntrinsics, DepthFrame
from tests.unit.test_estimation_planes import B_R_C, rot_z

K320 = CameraIntrinsics(262.5, 262.5, 159.75, 119.75, 320, 240)
FLOOR_AND_WALLS = [  # no ceiling, no end wall (beyond the Kinect's range in the paper's corridor)
    (np.array([0.0, 0.0, 1.0]), 0.0),
    (np.array([0.0, 1.0, 0.0]), 1.0),
    (np.array([0.0, 1.0, 0.0]), -1.0),
]


def corridor_frame(
    yaw: float,
    y: float = 0.0,
    k: CameraIntrinsics = K320,
    noise: float = 0.005,
    planes: list | None = None,
    seed: int = 0,
) -> tuple[DepthFrame, np.ndarray]:
    """A depth frame of a camera on a base at (0, y) heading ``yaw`` (mount 0.45 m up, level)."""
    from tests.unit.test_estimation_planes import render

    b_T_c = make_transform((0.10, 0.0, 0.45), np.radians([-90.0, 0.0, -90.0]))
    w_R_c = rot_z(yaw) @ B_R_C
    pos = rot_z(yaw) @ np.array([0.10, 0.0, 0.0]) + np.array([0.0, y, 0.45])
    depth = render(w_R_c, tuple(pos), planes or FLOOR_AND_WALLS, k=k, max_range=5.0, noise=noise, seed=seed)
    return DepthFrame(depth.astype(np.float32), k, 0.0), b_T_c


@pytest.mark.parametrize("yaw_deg", [-25.0, -12.0, -3.0, 0.0, 4.0, 15.0, 25.0])
def test_known_yaw_is_recovered(yaw_deg: float) -> None:
    frame, b_T_c = corridor_frame(math.radians(yaw_deg), y=0.2, seed=int(yaw_deg) + 40)
    r = VanishingPointDvg(b_T_c).update(frame)
    assert r.status is DvgStatus.FOUND, r.reason
    assert math.degrees(r.yaw_rel) == pytest.approx(yaw_deg, abs=0.3)
    # level camera looking along the base's x: eq. 4's gamma is the heading, beta ~ 0
    assert math.degrees(r.camera_yaw) == pytest.approx(yaw_deg, abs=0.3)
    assert abs(math.degrees(r.camera_pitch)) < 0.5
    assert 0.005 < r.n_points / r.n_points_raw < 0.1  # the voxel filter keeps a few percent
    assert len(r.lines) >= 1 and r.ms > 0


def test_eq9_line_is_the_image_of_the_plane_intersection() -> None:
    floor = np.array([0.0, -1.0, 0.0, 0.45])  # camera frame: y down, floor 0.45 m below
    wall = np.array([1.0, 0.2, 0.0, -1.1])
    wall[:3] /= np.linalg.norm(wall[:3])
    line = plane_pair_line(floor, wall, K320)
    assert line is not None
    # points on both planes project onto the line
    d = np.cross(floor[:3], wall[:3])
    a = np.array([[floor[0], floor[1], floor[2]], [wall[0], wall[1], wall[2]], d])
    p0 = np.linalg.solve(a, [-floor[3], -wall[3], 0.0])
    for s in (-3.0, 1.0, 4.0):
        p = p0 + s * d
        if p[2] <= 0.1:
            continue
        u, v = K320.fx * p[0] / p[2] + K320.cx, K320.fy * p[1] / p[2] + K320.cy
        assert line.distance(u, v) < 1e-6


def test_yaw_pitch_of_eq4_match_the_rotation() -> None:
    gamma, beta = math.radians(12.0), math.radians(-4.0)
    r3 = np.array([math.sin(gamma), -math.sin(beta) * math.cos(gamma), math.cos(beta) * math.cos(gamma)])
    uv = np.array([K320.fx * r3[0] / r3[2] + K320.cx, K320.fy * r3[1] / r3[2] + K320.cy])
    g, b = yaw_pitch(uv, K320)
    assert g == pytest.approx(gamma, abs=1e-9) and b == pytest.approx(beta, abs=1e-9)


def test_lines_meet_at_the_vanishing_point_and_parallel_lines_do_not() -> None:
    frame, b_T_c = corridor_frame(math.radians(10.0), noise=0.0)
    r = VanishingPointDvg(b_T_c).update(frame)
    assert len(r.lines) == 2 and r.line_rms_px < 1e-6  # two walls: an exact intersection
    assert intersect_lines([r.lines[0], r.lines[0]]) is None


def test_multi_stage_extraction_keeps_the_planes_orthogonal_to_the_floor() -> None:
    """A ramp with more points than the wall: Algorithm 1's acceptance rule (n, C_2 and C_alpha must
    all improve) keeps whichever it met first, so a stage may return the ramp; the multi-stage
    extraction removes its points and keeps only planes within max_tilt_deg of orthogonal."""
    rng = np.random.default_rng(1)
    wall = np.column_stack([rng.uniform(0, 4, 300), np.full(300, 1.0), rng.uniform(0, 2, 300)])
    ramp = np.column_stack([rng.uniform(0, 4, 400), rng.uniform(-1, 0, 400), np.zeros(400)])
    ramp[:, 2] = 0.5 + 0.8 * ramp[:, 1]  # 39 deg off the floor
    floor = np.column_stack([rng.uniform(0, 4, 300), rng.uniform(-1, 1, 300), np.zeros(300)])
    pts = np.vstack([wall, ramp, floor])
    s = MsacSettings(iterations=300)
    found = fit_floor(pts, pts[:, 2], s, np.random.default_rng(0))
    assert found is not None and abs(found.normal[2]) > 0.999
    stage = algorithm1(pts[300:], found.normal, s, np.random.default_rng(0))  # wall left out
    assert stage is not None and stage.c_alpha > 0.5  # alone, the ramp wins a stage
    planes = orthogonal_planes(pts, found, s, np.random.default_rng(0))
    assert len(planes) == 1 and planes[0].c_alpha < 0.02 and len(planes[0].inliers) >= 250
    assert abs(planes[0].normal[1]) > 0.999
    assert len(group_parallel(planes, s.parallel_deg)) == 1


def test_statuses() -> None:
    _, b_T_c = corridor_frame(0.0)
    dvg = VanishingPointDvg(b_T_c)
    empty = DepthFrame(np.zeros(K320.shape, np.float32), K320, 0.0)
    assert dvg.update(empty).status is DvgStatus.TOO_FEW_PLANES
    floor_only, _ = corridor_frame(0.0, planes=FLOOR_AND_WALLS[:1])
    r = dvg.update(floor_only)
    assert r.status is DvgStatus.TOO_FEW_PLANES and r.floor is not None
    facing, _ = corridor_frame(0.0, planes=[FLOOR_AND_WALLS[0], (np.array([1.0, 0.0, 0.0]), 2.5)])
    assert dvg.update(facing).status is DvgStatus.TOO_FEW_PLANES  # a wall across the view gives no VP
    # a corridor that climbs (walls tilted 6 deg about the y axis): the VP is off the level plane
    tilt = math.radians(6.0)
    ramp = [FLOOR_AND_WALLS[0], (np.array([0.0, 1.0, 0.0]), 1.0), (np.array([0.0, 1.0, 0.0]), -1.0)]
    ramp[0] = (np.array([-math.sin(tilt), 0.0, math.cos(tilt)]), 0.0)
    frame, _ = corridor_frame(0.0, planes=ramp)
    assert dvg.update(frame).status in (DvgStatus.REJECTED, DvgStatus.TOO_FEW_PLANES)


def test_voxel_filter_centroids() -> None:
    pts = np.array([[0.01, 0.01, 0.01], [0.03, 0.03, 0.03], [0.51, 0.0, 0.0]])
    out = voxel_filter(pts, 0.1)
    assert len(out) == 2
    assert any(np.allclose(p, [0.02, 0.02, 0.02]) for p in out)
