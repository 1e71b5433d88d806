"""Phase one of Hojaij 2013 (salient matches, image and pose laws) and the phase switch, on
synthetic colour + depth views of a textured plane.

The plane z = 1 m (slightly tilted) of the desired camera carries a random blob texture; a view
from a camera at a known c*_T_c is ray-cast exactly (colour by texture lookup, depth = ray
parameter), so matches, poses and closed-loop motions can be compared with the truth.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from depthservo.controllers.base import CameraJointsView, StepStatus
from depthservo.controllers.feature_ibvs import FeatureIbvsLaw, FeatureIbvsParams
from depthservo.controllers.feature_matching import FeatureMatcher, FeatureParams, rigid_fit
from depthservo.controllers.feature_pbvs import FeaturePbvsLaw, FeaturePbvsParams
from depthservo.controllers.two_phase import TwoPhaseLaw, TwoPhaseParams
from depthservo.hal.kinematics import make_transform, se3_exp, so3_log
from depthservo.hal.types import CameraIntrinsics, DepthFrame

K = CameraIntrinsics(262.5, 262.5, 159.5, 119.5, 320, 240)
NORMAL = np.array([0.1, -0.05, 1.0]) / np.linalg.norm([0.1, -0.05, 1.0])
OFFSET = 1.0  # plane n . X = OFFSET in the desired camera frame
TEX_M = 2.0  # texture side (m), centred on the optical axis
TEX_PX = 1024


def _texture(seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (TEX_PX, TEX_PX)).astype(np.float32), (0, 0), 3.0)
    img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX)
    for _ in range(300):
        c = tuple(int(x) for x in rng.integers(0, TEX_PX, 2))
        cv2.circle(img, c, int(rng.integers(4, 20)), float(rng.uniform(0, 255)), -1)
    return img.astype(np.uint8)


TEXTURE = _texture()


def render(goal_T_cam: np.ndarray, depth_ok: bool = True) -> DepthFrame:
    """Exact colour and depth of the textured plane seen from c*_T_c = ``goal_T_cam``."""
    u, v = np.meshgrid(np.arange(K.width), np.arange(K.height))
    d = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u, dtype=float)], axis=-1)
    r, o = goal_T_cam[:3, :3], goal_T_cam[:3, 3]
    dg = d @ r.T
    s = (OFFSET - NORMAL @ o) / (dg @ NORMAL)
    pts = o + s[..., None] * dg
    mx = ((pts[..., 0] / TEX_M + 0.5) * TEX_PX).astype(np.float32)
    my = ((pts[..., 1] / TEX_M + 0.5) * TEX_PX).astype(np.float32)
    gray = cv2.remap(TEXTURE, mx, my, cv2.INTER_LINEAR)
    color = np.repeat(gray[..., None], 3, axis=2)
    depth = s.astype(np.float32) if depth_ok else np.zeros_like(s, dtype=np.float32)
    return DepthFrame(depth, K, 0.0, "camera", color=color)


def pose_errors(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    d = np.linalg.inv(a) @ b
    return float(np.linalg.norm(d[:3, 3])), math.degrees(float(np.linalg.norm(so3_log(d[:3, :3]))))


def test_rigid_fit_recovers_exact_transform() -> None:
    rng = np.random.default_rng(0)
    truth = make_transform([0.1, -0.2, 0.05], np.radians([10.0, -5.0, 20.0]))
    src = rng.normal(size=(20, 3))
    dst = src @ truth[:3, :3].T + truth[:3, 3]
    t_err, r_err = pose_errors(truth, rigid_fit(src, dst))
    assert t_err < 1e-9 and r_err < 1e-7


@pytest.mark.parametrize("detector", ["sift", "orb"])
@pytest.mark.parametrize(
    ("xyz", "rpy_deg"),
    [((0.08, -0.05, -0.12), (6.0, -8.0, 10.0)), ((-0.15, 0.10, -0.20), (-10.0, 12.0, -20.0))],
)
def test_salient_matches_give_the_pose(
    detector: str, xyz: tuple[float, ...], rpy_deg: tuple[float, ...]
) -> None:
    truth = make_transform(xyz, np.radians(rpy_deg))
    matcher = FeatureMatcher(FeatureParams(detector=detector))  # type: ignore[arg-type]
    reference, current = render(np.eye(4)), render(truth)
    m = matcher.match(current, reference)
    assert m.pose is not None and m.inliers >= 30 and m.salient >= m.inliers, m.info()
    t_err, r_err = pose_errors(truth, m.pose)
    assert t_err < 0.005, t_err  # 5 mm for a 12-25 cm, 15-26 deg displacement
    assert r_err < 0.5, r_err
    # every inlier's target pixel is where the truth projects its current 3D point
    p = m.current_points @ truth[:3, :3].T + truth[:3, 3]
    proj = np.column_stack([p[:, 0] / p[:, 2] * K.fx + K.cx, p[:, 1] / p[:, 2] * K.fy + K.cy])
    assert np.median(np.linalg.norm(proj - m.target_px, axis=1)) < 1.5
    assert m.displacement > 0.1  # normalised units: tens of pixels


def test_strength_threshold_and_ratio_select_the_salient_matches() -> None:
    reference, current = render(np.eye(4)), render(make_transform([0.05, 0.0, -0.05], np.radians([0, 4, 0])))
    loose = FeatureMatcher(FeatureParams(max_distance=1e6, ratio=1.0)).match(current, reference)
    default = FeatureMatcher().match(current, reference)
    strict = FeatureMatcher(FeatureParams(max_distance=60.0)).match(current, reference)
    assert loose.salient > default.salient > strict.salient
    # a threshold nothing passes: no salient matches, no pose
    none = FeatureMatcher(FeatureParams(max_distance=1e-3)).match(current, reference)
    assert none.salient == 0 and none.pose is None and none.displacement == math.inf


def test_pose_law_twist_is_pbvs() -> None:
    truth = make_transform((0.08, -0.05, -0.12), np.radians((6.0, -8.0, 10.0)))
    out = FeaturePbvsLaw().step(render(truth), render(np.eye(4)))
    assert out.status == StepStatus.OK and math.isnan(out.residual)  # phase one never converges
    # PBVS: v = -lambda R^T t, w = -lambda theta u (the gain is 1 by default)
    r, t = truth[:3, :3], truth[:3, 3]
    np.testing.assert_allclose(out.twist.vector[:3], -(r.T @ t), atol=0.006)
    np.testing.assert_allclose(out.twist.vector[3:], -so3_log(r), atol=0.01)
    assert out.info["feature_t_m"] == pytest.approx(np.linalg.norm(t), abs=0.005)


@pytest.mark.parametrize("law_type", [FeatureIbvsLaw, FeaturePbvsLaw])
def test_phase_one_laws_close_the_loop(law_type: type) -> None:
    """Both phase-one laws bring a 25 cm / 18 deg start near the goal (exact kinematics)."""
    law = law_type()
    reference = render(np.eye(4))
    goal_T_cam = make_transform((-0.15, 0.10, -0.15), np.radians((-8.0, 10.0, -12.0)))
    dt = 0.1
    for _ in range(35):
        out = law.step(render(goal_T_cam), reference)
        assert out.status == StepStatus.OK, out.info
        goal_T_cam = goal_T_cam @ se3_exp(out.twist.vector, dt)
    t_err, r_err = pose_errors(np.eye(4), goal_T_cam)
    assert t_err < 0.01 and r_err < 1.0, (t_err, r_err)  # e^-3.5: 3 % of the start error


def test_image_law_twist_reduces_the_displacement() -> None:
    reference = render(np.eye(4))
    law = FeatureIbvsLaw(FeatureIbvsParams(interaction="current"))  # type: ignore[arg-type]
    start = make_transform((0.05, -0.03, 0.04), np.radians((3.0, -2.0, 5.0)))
    out = law.step(render(start), reference)
    after = start @ se3_exp(out.twist.vector, 0.2)
    m0 = law.matcher.match(render(start), reference)
    m1 = law.matcher.match(render(after), reference)
    assert m1.displacement < 0.85 * m0.displacement  # e^-0.2 = 0.82 for an exact linear model
    assert out.info["median_displacement_px"] == pytest.approx(m0.displacement * K.fx, rel=1e-6)


def test_identical_views_give_zero_twist() -> None:
    frame = render(np.eye(4))
    for law in (FeaturePbvsLaw(), FeatureIbvsLaw()):
        out = law.step(frame, frame)
        assert out.status == StepStatus.OK
        assert np.linalg.norm(out.twist.vector) < 1e-6


def test_too_few_features_holds_still() -> None:
    reference = render(np.eye(4))
    flat = DepthFrame(reference.depth, K, 0.0, "camera", color=np.full((K.height, K.width, 3), 128, np.uint8))
    for law in (FeaturePbvsLaw(), FeatureIbvsLaw()):
        out = law.step(flat, reference)
        assert out.status == StepStatus.NO_FEATURES and not out.moving
        assert np.all(out.twist.vector == 0) and out.info["salient_matches"] == 0
        # texture but no depth anywhere: no 3D points
        assert law.step(render(np.eye(4), depth_ok=False), reference).status == StepStatus.NO_FEATURES
        # no colour image at all
        bare = DepthFrame(reference.depth, K, 0.0, "camera")
        assert law.step(bare, reference).status == StepStatus.NO_FEATURES
    # a high inlier count is not met either
    strict = FeaturePbvsLaw(FeaturePbvsParams(min_inliers=5000))
    shifted = render(make_transform([0.05, 0, 0], [0, 0, 0]))
    assert strict.step(shifted, reference).status == StepStatus.NO_FEATURES


@pytest.mark.parametrize("phase1", ["image", "pose"])
def test_two_phase_switches_on_the_image_displacement_with_hysteresis(phase1: str) -> None:
    reference = render(np.eye(4))
    far, near = (
        render(make_transform([0.15, 0.0, -0.1], np.radians([0, 8, 0]))),
        render(make_transform([0.003, 0.0, 0.0], [0, 0, 0])),
    )
    law = TwoPhaseLaw(TwoPhaseParams(phase1=phase1, switch_steps=2))  # type: ignore[arg-type]
    out = law.step(far, reference)
    assert out.info["phase"] == "feature" and out.info["displacement"] > law.params.back_switch
    assert out.info["salient_matches"] >= out.info["inliers"] >= 10
    assert law.step(near, reference).info["phase"] == "feature"  # one step near: not yet
    out = law.step(near, reference)
    assert out.info["displacement"] < law.params.switch_threshold
    assert out.info["phase"] == "dense" and out.info["switch_count"] == 1
    assert math.isfinite(out.residual)  # the dense law's residual: the stop policy can judge it
    assert law.step(far, reference).info["phase"] == "dense"  # hysteresis: one far step is not enough
    assert law.step(far, reference).info["phase"] == "feature"
    assert law.switch_count == 2
    law.step(near, reference), law.step(near, reference)
    assert law.phase == "dense"
    # in phase two, no matches at all is no evidence of a large error: stay
    flat = DepthFrame(near.depth, K, 0.0, "camera", color=np.full((K.height, K.width, 3), 128, np.uint8))
    law.step(flat, reference), law.step(flat, reference)
    assert law.phase == "dense"
    fresh = render(np.eye(4))  # a new reference frame: back to phase one
    assert law.step(near, fresh).info["phase"] == "feature" and law.switch_count == 0
    # the measurement may carry the joints (the search mode's sensor)
    view = CameraJointsView(near, np.zeros(6), np.zeros(6))
    assert law.step(view, fresh).info["inliers"] >= 10  # (a plane: the dense law sees 3 DoF only)
    with pytest.raises(ValueError, match="hysteresis"):
        TwoPhaseParams(switch_threshold=0.1, back_threshold=0.05)
