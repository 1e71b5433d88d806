"""IBVS point law (seed 003): interaction matrix, statuses, closed loop on projected points."""

from __future__ import annotations

import numpy as np
import pytest

from depthservo.controllers.base import StepStatus
from depthservo.controllers.ibvs import (
    IbvsLaw,
    IbvsReference,
    PointFeatures,
    normalised_to_pixels,
    pixels_to_normalised,
    point_interaction_matrix,
)
from depthservo.controllers.ibvs_scenario import (
    KINECT_640,
    PAPER_GOAL_PX,
    PAPER_START_PX,
    PAPER_T_EC_MM,
    paper_e_T_c,
    paper_scenario,
    project_points,
)
from depthservo.controllers.point_features import match_by_geometry
from depthservo.controllers.specs import ibvs_policy
from depthservo.controllers.task import ConvergenceMonitor, InteractionMode, StopReason
from depthservo.hal.kinematics import make_transform, se3_exp, twist_matrix
from depthservo.hal.types import Frame


@pytest.fixture(scope="module")
def scenario():
    return paper_scenario()


def image_path_deviation(traj: np.ndarray) -> float:
    """Largest distance (px) of any feature's path from its straight segment start -> end."""
    worst = 0.0
    for i in range(traj.shape[1]):
        a, b = traj[0, i], traj[-1, i]
        d = b - a
        n = np.array([-d[1], d[0]]) / np.linalg.norm(d)
        worst = max(worst, float(np.abs((traj[:, i] - a) @ n).max()))
    return worst


def servo_projected(
    scenario, depth: InteractionMode, dt: float = 0.1, depth_scale: float = 1.0, steps: int = 600
):
    """Closed loop on exactly projected points with a kinematic camera (c_T_c' = exp(v dt))."""
    return servo_projected_with(scenario, IbvsLaw(IbvsLaw.Params(depth=depth)), dt, depth_scale, steps)


def servo_projected_with(scenario, law: IbvsLaw, dt: float = 0.1, depth_scale: float = 1.0, steps: int = 600):
    k = scenario.intrinsics
    gpx, gz = scenario.project(scenario.world_T_goal_camera)
    ref = IbvsReference(gpx, gz * depth_scale, k)
    monitor = ConvergenceMonitor(ibvs_policy().model_copy(update={"max_iterations": steps}))
    w_T_c = scenario.world_T_start_camera.copy()
    traj, path, reason = [], 0.0, None
    for _ in range(steps):
        px, z = scenario.project(w_T_c)
        traj.append(px)
        out = law.step(PointFeatures(px, z * depth_scale, k), ref)
        reason = monitor.update(out)
        if out.status != StepStatus.OK or reason is not None:
            break
        nxt = w_T_c @ se3_exp(out.twist.vector, dt)
        path += float(np.linalg.norm(nxt[:3, 3] - w_T_c[:3, 3]))
        w_T_c = nxt
    return reason, np.array(traj), path, w_T_c


def test_interaction_matrix_matches_numerical_derivative() -> None:
    rng = np.random.default_rng(3)
    pts_c = np.column_stack((rng.uniform(-0.3, 0.3, 5), rng.uniform(-0.2, 0.2, 5), rng.uniform(0.8, 1.5, 5)))
    xy = pts_c[:, :2] / pts_c[:, 2:]
    L = point_interaction_matrix(xy, pts_c[:, 2])
    assert L.shape == (10, 6)
    h = 1e-6
    for j in range(6):
        v = np.zeros(6)
        v[j] = 1.0
        c_T_cn = se3_exp(v, h)  # the camera moves by exp(v h); points seen from the new camera
        cn_T_c = np.linalg.inv(c_T_cn)
        moved = pts_c @ cn_T_c[:3, :3].T + cn_T_c[:3, 3]
        xy_new = moved[:, :2] / moved[:, 2:]
        numeric = ((xy_new - xy) / h).reshape(-1)
        np.testing.assert_allclose(L[:, j], numeric, atol=1e-5)


def test_pixel_normalised_round_trip() -> None:
    px = np.array([[0.0, 0.0], [319.5, 239.5], [640.0, 480.0]])
    xy = pixels_to_normalised(px, KINECT_640)
    np.testing.assert_allclose(xy[1], [0.0, 0.0])
    np.testing.assert_allclose(normalised_to_pixels(xy, KINECT_640), px)


def test_paper_mount_reproduces_equation_3() -> None:
    e_T_c = paper_e_T_c()
    np.testing.assert_allclose(e_T_c[:3, 3], [-0.015, 0.155, 0.0])
    v = twist_matrix(e_T_c)
    v[:3, 3:] *= 1000.0
    np.testing.assert_allclose(v, PAPER_T_EC_MM, atol=1e-12)
    # the same transform as the rig file's mount (translation m, rpy deg)
    np.testing.assert_allclose(
        make_transform([-0.015, 0.155, 0.0], np.radians([-90, 0, -90])), e_T_c, atol=1e-12
    )


def test_goal_points_matched_by_geometry() -> None:
    perm = match_by_geometry(PAPER_GOAL_PX, PAPER_START_PX)
    # the paper lists the goal's 3rd and 4th points the other way round
    assert perm.tolist() == [0, 1, 3, 2]


def test_scenario_reproduces_paper_pixels(scenario) -> None:
    assert scenario.fit_error_px() < 2.0
    np.testing.assert_allclose(scenario.goal_depths, 0.85, atol=1e-9)
    _, z_start = scenario.project(scenario.world_T_start_camera)
    assert np.all(z_start > 0.8)  # the Kinect's minimal range
    small = scenario.at_resolution(320, 240)
    assert small.fit_error_px() < 1.0
    np.testing.assert_allclose(small.paper_start_px[0], [(316 + 0.5) / 2 - 0.5, (42 + 0.5) / 2 - 0.5])
    px, _ = project_points(small.world_T_start_camera, small.world_P_marks, small.intrinsics)
    np.testing.assert_allclose(px, (scenario.start_px + 0.5) / 2 - 0.5, atol=1e-9)


def test_law_statuses_hold_still() -> None:
    k = KINECT_640
    ref = IbvsReference(PAPER_START_PX + 30.0, np.full(4, 0.95), k)
    law = IbvsLaw()
    good = PointFeatures(PAPER_START_PX, np.full(4, 1.1), k)
    assert law.step(good, ref).status == StepStatus.OK
    assert law.step(good, None).status == StepStatus.NO_REFERENCE
    cases = {
        StepStatus.FEATURE_LOST: PointFeatures(
            PAPER_START_PX, np.full(4, 1.1), k, status=StepStatus.FEATURE_LOST
        ),
        StepStatus.MISMATCHED_INPUT: PointFeatures(PAPER_START_PX[:3], np.full(3, 1.1), k),
        StepStatus.NON_FINITE_INPUT: PointFeatures(
            np.where(PAPER_START_PX == 42, np.nan, PAPER_START_PX), np.full(4, 1.1), k
        ),
        StepStatus.TOO_FEW_VALID_PIXELS: PointFeatures(PAPER_START_PX, np.array([1.1, 0.0, 1.1, np.nan]), k),
    }
    for status, meas in cases.items():
        out = law.step(meas, ref)
        assert out.status == status
        assert out.twist is not None and not np.any(out.twist.vector)
    # the desired-depth law needs no measured depth
    desired = IbvsLaw(IbvsLaw.Params(depth=InteractionMode.DESIRED))
    assert desired.step(cases[StepStatus.TOO_FEW_VALID_PIXELS], ref).status == StepStatus.OK
    # collinear points cannot fix six degrees of freedom
    line = np.column_stack((np.linspace(100, 400, 4), np.full(4, 200.0)))
    out = law.step(
        PointFeatures(line, np.full(4, 1.0), k),
        IbvsReference(line + np.array([5.0, 0.0]), np.full(4, 1.0), k),
    )
    assert out.status == StepStatus.RANK_DEFICIENT
    with pytest.raises(ValueError):
        IbvsLaw.Params(gain=-1.0)
    with pytest.raises(ValueError):
        IbvsLaw.Params(depth="guess")


def test_law_output_is_camera_twist_of_equation_1() -> None:
    k = KINECT_640
    rng = np.random.default_rng(0)
    s = PAPER_START_PX + rng.normal(0, 1, (4, 2))
    z = np.array([1.1, 1.15, 1.05, 1.12])
    ref = IbvsReference(PAPER_START_PX + np.array([20.0, 40.0]), np.full(4, 0.95), k)
    e = (pixels_to_normalised(s, k) - pixels_to_normalised(ref.pixels, k)).reshape(-1)
    l_cur = point_interaction_matrix(pixels_to_normalised(s, k), z)
    l_des = point_interaction_matrix(pixels_to_normalised(ref.pixels, k), ref.depths)
    for choice, lmat in (
        (InteractionMode.CURRENT, l_cur),
        (InteractionMode.DESIRED, l_des),
        (InteractionMode.MEAN, 0.5 * (l_cur + l_des)),
    ):
        out = IbvsLaw(IbvsLaw.Params(depth=choice, gain=0.5)).step(PointFeatures(s, z, k), ref)
        assert out.twist.frame == Frame.CAMERA
        np.testing.assert_allclose(out.twist.vector, -0.5 * np.linalg.pinv(lmat) @ e, rtol=1e-8, atol=1e-12)
    err = np.linalg.norm(s - ref.pixels, axis=1).max()
    assert out.error_norm == pytest.approx(err)


def test_on_target_the_residual_is_the_pixel_error_and_the_policy_converges() -> None:
    k = KINECT_640
    ref = IbvsReference(PAPER_GOAL_PX, np.full(4, 0.95), k)
    out = IbvsLaw().step(PointFeatures(PAPER_GOAL_PX + 0.2, np.full(4, 0.95), k), ref)
    assert out.status == StepStatus.OK
    assert out.residual == pytest.approx(0.2 * np.sqrt(2)) and out.inlier_fraction == 1.0
    monitor = ConvergenceMonitor(ibvs_policy())
    reasons = [monitor.update(out) for _ in range(ibvs_policy().settle_steps)]
    assert reasons[-1] == StopReason.CONVERGED
    far = IbvsLaw().step(PointFeatures(PAPER_GOAL_PX + 5.0, np.full(4, 0.95), k), ref)
    assert ConvergenceMonitor(ibvs_policy()).task_done(far)[0] is False


@pytest.mark.parametrize("choice", list(InteractionMode))
def test_all_depth_choices_converge_from_paper_start(scenario, choice: InteractionMode) -> None:
    reason, traj, _, w_T_c = servo_projected(scenario, choice)
    assert reason == StopReason.CONVERGED
    assert np.linalg.norm(traj[-1] - scenario.goal_px, axis=1).max() < 1.0
    # reaching the image goal with four points means reaching the goal pose
    np.testing.assert_allclose(w_T_c[:3, 3], scenario.world_T_goal_camera[:3, 3], atol=2e-3)
    # the features stay inside the image all the way
    assert traj[..., 0].min() > 0 and traj[..., 0].max() < 639
    assert traj[..., 1].min() > 0 and traj[..., 1].max() < 479


def test_measured_depth_gives_straighter_image_paths(scenario) -> None:
    """Paper section 4: per-feature depth -> straight image lines; fixed desired depth does not."""
    dev = {c: image_path_deviation(servo_projected(scenario, c)[1]) for c in InteractionMode}
    assert dev[InteractionMode.CURRENT] < 1.5  # a straight line up to the discrete-time steps
    assert dev[InteractionMode.DESIRED] > 5.0 * dev[InteractionMode.CURRENT]
    # the mean matrix (eq. 5) lies between the two (paper 4.3: "more straight than the first")
    assert dev[InteractionMode.CURRENT] < dev[InteractionMode.MEAN] < dev[InteractionMode.DESIRED]


def test_wrong_desired_depth_still_converges(scenario) -> None:
    """A 30 % error of the fixed depth (a poor calibration) slows but does not break the task."""
    reason, _, _, _ = servo_projected(scenario, InteractionMode.DESIRED, depth_scale=1.3, steps=900)
    assert reason == StopReason.CONVERGED


def test_default_layout_is_the_documented_one(scenario) -> None:
    """The mark centres the sim scene must hold (controllers/ibvs_scenario.py docstring, rig files)."""
    documented = [(0.5105, 0.0874), (0.5008, -0.0988), (0.3000, 0.0988), (0.2887, -0.0874)]
    np.testing.assert_allclose(scenario.world_P_marks[:, :2], documented, atol=1e-4)
    np.testing.assert_allclose(scenario.world_P_marks[:, 2], 0.022)
    np.testing.assert_allclose(scenario.world_P_marks.mean(axis=0), [0.4, 0.0, 0.022], atol=1e-9)
    # the goal camera looks straight down from 0.85 m
    np.testing.assert_allclose(scenario.world_T_goal_camera[:3, 2], [0.0, 0.0, -1.0], atol=1e-12)


def paper_equation_2(px: np.ndarray, z: np.ndarray, k) -> np.ndarray:
    """Equation (2) exactly as printed in the paper (pixel form; (f_x, f_y) is the image point)."""
    rows = []
    fu, fv, u0, v0 = k.fx, k.fy, k.cx, k.cy
    for (fx, fy), cz in zip(px, z, strict=True):
        du, dv = fx - u0, fy - v0
        rows.append([fu / cz, 0.0, -du / cz, -du * dv / fv, (du * du + fu * fu) / fu, -fu * dv / fv])
        rows.append([0.0, fv / cz, -dv / cz, -(dv * dv + fv * fv) / fv, du * dv / fu, fv * du / fu])
    return np.array(rows)


def test_printed_equation_2_has_the_opposite_sign_of_the_true_interaction_matrix() -> None:
    """The paper's equation (2) is -diag(f) L: the negative of d(u, v)/dt (finite differences).

    Our L (normalised coordinates, the sign of Chaumette & Hutchinson 2006) times diag(f_u, f_v)
    is the pixel-form derivative; the printed matrix is its negative, so law (1) with it would
    drive the camera away from the goal. The law uses the derivative (see the module doc)."""
    k = KINECT_640
    rng = np.random.default_rng(7)
    pts_c = np.column_stack((rng.uniform(-0.3, 0.3, 4), rng.uniform(-0.2, 0.2, 4), rng.uniform(0.8, 1.5, 4)))
    px = np.column_stack((k.fx * pts_c[:, 0] / pts_c[:, 2] + k.cx, k.fy * pts_c[:, 1] / pts_c[:, 2] + k.cy))
    ours_px = np.kron(np.eye(4), np.diag([k.fx, k.fy])) @ point_interaction_matrix(
        pixels_to_normalised(px, k), pts_c[:, 2]
    )
    h = 1e-6
    numeric = np.empty((8, 6))
    for j in range(6):
        v = np.zeros(6)
        v[j] = 1.0
        cn_T_c = np.linalg.inv(se3_exp(v, h))
        moved = pts_c @ cn_T_c[:3, :3].T + cn_T_c[:3, 3]
        px_new = np.column_stack(
            (k.fx * moved[:, 0] / moved[:, 2] + k.cx, k.fy * moved[:, 1] / moved[:, 2] + k.cy)
        )
        numeric[:, j] = ((px_new - px) / h).reshape(-1)
    np.testing.assert_allclose(ours_px, numeric, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(paper_equation_2(px, pts_c[:, 2], k), -ours_px, rtol=1e-9, atol=1e-9)


def test_paper_desired_variant_one_calibrated_depth(scenario) -> None:
    """Section 4.1 as the paper did it: one calibrated depth for the four marks in L_s*; it
    replaces the per-mark Z* (desired and mean), is ignored by current, and converges < 1 px."""
    k = scenario.intrinsics
    gpx, _ = scenario.project(scenario.world_T_goal_camera)
    ref = IbvsReference(gpx, np.array([0.80, 0.85, 0.90, 0.95]), k)
    one = IbvsLaw(IbvsLaw.Params(depth=InteractionMode.DESIRED, desired_depth_m=0.85))
    xy = pixels_to_normalised(scenario.start_px, k)
    np.testing.assert_allclose(
        one.interaction_matrix(xy, np.full(4, 1.0), ref),
        point_interaction_matrix(pixels_to_normalised(gpx, k), np.full(4, 0.85)),
    )
    current = IbvsLaw(IbvsLaw.Params(depth=InteractionMode.CURRENT, desired_depth_m=0.5))
    np.testing.assert_allclose(
        current.interaction_matrix(xy, np.full(4, 1.0), ref), point_interaction_matrix(xy, np.full(4, 1.0))
    )
    # a reference without measured depths is fine for the calibrated variant
    no_depth = IbvsReference(gpx, np.full(4, np.nan), k)
    out = one.step(PointFeatures(scenario.start_px, np.full(4, np.nan), k), no_depth)
    assert out.status == StepStatus.OK
    for calibrated in (0.85, 1.0):  # exact, and 18 % off (a rough calibration)
        reason, traj, _, w_T_c = servo_projected_with(
            scenario, IbvsLaw(IbvsLaw.Params(depth=InteractionMode.DESIRED, desired_depth_m=calibrated))
        )
        assert reason == StopReason.CONVERGED
        assert np.linalg.norm(traj[-1] - scenario.goal_px, axis=1).max() < 1.0
        np.testing.assert_allclose(w_T_c[:3, 3], scenario.world_T_goal_camera[:3, 3], atol=2e-3)


def test_bench_reports_the_loop_through_the_bridge_next_to_the_paper() -> None:
    """`depthservo bench ibvs --json`: image + law + UDP round trip of one iteration (Table 1)."""
    from depthservo.tools.bench.ibvs import loop_ms_640x480

    out = loop_ms_640x480(iterations=5)
    assert out["loop_lost_datagrams"] == 0.0
    assert out["loop_ms_640x480"] >= out["loop_image_ms_640x480"] + out["loop_law_ms"]
    assert out["loop_network_ms"] > 0.0  # correctness, not speed: the ACK came back


def test_start_pose_decides_the_cartesian_claims_not_the_image_ones() -> None:
    """Why two findings of the paper do not reproduce (tools/experiments/ibvs_points/sensitivity.py):
    over perturbed starts the image-space claim always holds, the end-effector-path claim holds
    for some starts only, and current depth is never the slowest with exact depths; it becomes the
    slowest only when the sensor under-reads depth by several per cent."""
    from depthservo.tools.experiments.ibvs_points.sensitivity import start_pose_sweep

    out = start_pose_sweep(count=8, period_s=0.11)
    assert out["perturbed_starts"] >= 5
    assert out["fraction_image_current_straighter_than_desired"] == 1.0
    assert 0.0 < out["fraction_ee_current_less_straight_than_desired"] < 1.0
    assert out["fraction_current_takes_longest"] == 0.0
    assert out["paper_start_current_takes_longest"] == 0.0
    assert 0.8 <= out["depth_scale_at_which_current_takes_longest"] < 0.99
    assert out["verdicts_same_at_goal_distance_0_6_and_1_6_m"] == 1.0
