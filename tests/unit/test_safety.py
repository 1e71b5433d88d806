"""Safety layer: limits keep direction, NaN refused, watchdog in simulated time, e-stop latches."""

from __future__ import annotations

import numpy as np
import pytest

from depthservo.hal.clock import SimClock
from depthservo.hal.errors import CommandRejected, EStopActive, LifecycleError, ValidationError
from depthservo.hal.robot_models import viper650
from depthservo.hal.safety import CartesianLimits, JointLimits
from depthservo.hal.types import DepthFrame, Frame, Twist
from tests.unit.core_fakes import IntegratingArm, IntegratingPanTilt, StaticCamera

REST = np.array([0.0, -np.pi / 2, np.pi, 0.0, np.pi / 2, 0.0])


def make_arm(clock: SimClock) -> IntegratingArm:
    arm = IntegratingArm("arm", viper650(), clock, REST)
    arm.connect()
    arm.activate()
    return arm


def test_twist_scaling_keeps_direction() -> None:
    lim = CartesianLimits(linear_speed=0.2, angular_speed=0.7)
    v = np.array([1.0, -2.0, 0.5, 0.1, 3.0, -0.2])
    out, factor = lim.scale_twist(v)
    assert factor < 1
    assert np.linalg.norm(out[:3]) <= 0.2 + 1e-12 and np.linalg.norm(out[3:]) <= 0.7 + 1e-12
    assert np.allclose(np.cross(out[:3], v[:3]), 0) and np.allclose(np.cross(out[3:], v[3:]), 0)
    assert np.allclose(out / factor, v)


def test_joint_speed_limit_scales_uniformly() -> None:
    lim = JointLimits(np.full(3, -10.0), np.full(3, 10.0), np.array([1.0, 1.0, 0.5]))
    qd = np.array([2.0, 0.5, -2.0])
    out, factor = lim.limit_velocity(qd, np.zeros(3))
    assert factor == pytest.approx(0.25)
    assert np.allclose(out, qd * 0.25)


def test_acceleration_limit_and_position_limits() -> None:
    lim = JointLimits(np.array([-1.0]), np.array([1.0]), np.array([5.0]), np.array([10.0]))
    out, _ = lim.limit_velocity(np.array([4.0]), np.zeros(1), previous_qd=np.zeros(1), dt=0.01)
    assert out[0] == pytest.approx(0.1)  # 10 rad/s^2 * 0.01 s
    out, _ = lim.limit_velocity(np.array([4.0]), np.array([1.0]))
    assert out[0] == 0.0  # at the upper limit: no outward motion
    out, _ = lim.limit_velocity(np.array([-4.0]), np.array([1.0]))
    assert out[0] < 0.0  # moving away from the limit is allowed


@pytest.mark.parametrize("bad", [[np.nan] * 6, [np.inf, 0, 0, 0, 0, 0], [0.0] * 5, "fast", None])
def test_bad_joint_command_refused_and_arm_held_still(bad: object) -> None:
    clock = SimClock()
    arm = make_arm(clock)
    arm.set_joint_velocity([0.1] * 6)
    with pytest.raises(CommandRejected):
        arm.set_joint_velocity(bad)
    assert np.all(arm.qd == 0.0)
    assert arm.health().counters["rejected_commands"] == 1


def test_nan_twist_cannot_be_built_and_wrong_type_refused() -> None:
    with pytest.raises(ValidationError, match="NaN"):
        Twist(np.array([np.nan, 0, 0, 0, 0, 0]))
    arm = make_arm(SimClock())
    with pytest.raises(CommandRejected):
        arm.set_twist(np.zeros(6))  # type: ignore[arg-type]


def test_watchdog_stops_after_timeout_in_sim_time() -> None:
    clock = SimClock()
    arm = make_arm(clock)
    arm.set_joint_velocity([0.1, 0, 0, 0, 0, 0])
    for _ in range(9):
        clock.advance(0.01)
        arm.advance(0.01)
    assert arm.qd[0] == pytest.approx(0.1)  # 90 ms: still moving
    for _ in range(3):
        clock.advance(0.01)
        arm.advance(0.01)
    assert np.all(arm.qd == 0.0)
    assert arm.health().counters["watchdog_stops"] == 1


def test_estop_latches_until_reset() -> None:
    arm = make_arm(SimClock())
    arm.set_joint_velocity([0.1] * 6)
    arm.estop("test")
    assert np.all(arm.qd == 0)
    with pytest.raises(EStopActive):
        arm.set_joint_velocity([0.1] * 6)
    arm.stop()  # stopping is always allowed
    with pytest.raises(EStopActive):
        arm.set_twist(Twist(np.zeros(6)))
    arm.reset_estop()
    arm.set_joint_velocity([0.01] * 6)
    assert arm.qd[0] == pytest.approx(0.01)


def test_commands_refused_when_not_active() -> None:
    arm = IntegratingArm("arm", viper650(), SimClock(), REST)
    with pytest.raises(LifecycleError, match="activate"):
        arm.set_joint_velocity(np.zeros(6))
    arm.connect()
    arm.activate()
    arm.set_joint_velocity(np.full(6, 0.05))
    arm.deactivate()
    assert np.all(arm.qd == 0)  # deactivation stops the arm


def test_twist_in_camera_frame_moves_camera_as_commanded() -> None:
    clock = SimClock()
    arm = make_arm(clock)
    e_T_c = np.eye(4)
    e_T_c[:3, 3] = [0.0, 0.05, 0.1]
    arm.set_camera_mount(e_T_c)
    before = arm.camera_pose().matrix
    v = np.array([0.01, -0.02, 0.015, 0.0, 0.0, 0.0])
    arm.set_twist(Twist(v, Frame.CAMERA))
    arm.advance(0.01)
    after = arm.camera_pose().matrix
    moved_in_camera = before[:3, :3].T @ (after[:3, 3] - before[:3, 3])
    assert np.allclose(moved_in_camera, v[:3] * 0.01, atol=2e-6)


def test_cartesian_limit_applied_through_set_twist() -> None:
    clock = SimClock()
    arm = make_arm(clock)
    for _ in range(20):  # the acceleration limit ramps the command up over a few periods
        arm.set_twist(Twist(np.array([1.0, 0, 0, 0, 0, 0]), Frame.END_EFFECTOR))
        clock.advance(0.02)
        arm.advance(0.02)
    jac = arm.model.jacobian(arm.q, "flange")
    assert np.linalg.norm((jac @ arm.qd)[:3]) == pytest.approx(0.2, rel=5e-3)  # q moved meanwhile
    assert arm.health().counters["limited_twists"] == 20


def test_pan_tilt_position_mode_clipped_to_limits() -> None:
    pt = IntegratingPanTilt("pt", SimClock())
    pt.connect()
    pt.activate()
    sent = pt.move_to(100.0, 0.0)
    assert sent[0] == pytest.approx(pt.limits.q_max[0])
    assert pt.health().counters["limited_commands"] == 1


def test_camera_frame_validation() -> None:
    cam = StaticCamera("cam")
    with pytest.raises(LifecycleError):
        cam.read()
    with cam:
        frame = cam.read()
        assert isinstance(frame, DepthFrame)
        assert cam.health().counters["frames"] == 1
