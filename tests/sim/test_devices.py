"""Simulated pan-tilt, wheeled base and IMU."""

from __future__ import annotations

import math

import numpy as np
import pytest

from depthservo.hal.robot_models import PW70_PAN_LIMIT, PW70_PAN_SPEED, PW70_TILT_LIMIT, PW70_TILT_SPEED
from tests.sim.helpers import rig_config


def _pantilt_rig(make_rig, **params):
    devices = {
        "head": {"kind": "pan_tilt", "backend": "sim.pantilt", "params": params, "watchdog_timeout_s": 1.0},
        "cam": {"kind": "depth_camera", "backend": "sim.tof", "mount": {"parent": "head"}},
    }
    return make_rig(rig_config("sphere_pole", devices, seed=2))


def test_pantilt_has_pw70_limits_and_position_mode(make_rig):
    rig = _pantilt_rig(make_rig)
    head = rig["head"]
    assert head.limits.q_max == pytest.approx([PW70_PAN_LIMIT, PW70_TILT_LIMIT])
    assert head.limits.qd_max == pytest.approx([PW70_PAN_SPEED, PW70_TILT_SPEED])
    head.move_to(0.5, -0.3, speed=1.0)
    rig.clock.sleep_until(0.25)
    s = head.joint_state()
    assert s.position == pytest.approx([0.25, -0.25], abs=1e-9)  # ramping at 1 rad/s
    assert s.velocity == pytest.approx([1.0, -1.0], abs=1e-9)
    rig.clock.sleep_until(0.6)
    s = head.joint_state()
    assert s.position == pytest.approx([0.5, -0.3], abs=1e-12) and np.all(s.velocity == 0)
    clipped = head.move_to(0.0, 5.0)
    assert clipped == pytest.approx([0.0, PW70_TILT_LIMIT])
    rig.clock.sleep_until(2.0)
    assert head.joint_state().position == pytest.approx([0.0, PW70_TILT_LIMIT])


def test_pantilt_camera_turns_with_the_head(make_rig):
    rig = _pantilt_rig(make_rig)
    head, cam = rig["head"], rig["cam"]
    zero = cam.true_pose().matrix.copy()
    assert zero[:3, 2] == pytest.approx([1.0, 0.0, 0.0])  # looking along +x at zero pan and tilt
    head.move_to(math.pi / 2, 0.0, speed=PW70_PAN_SPEED)
    rig.clock.sleep_until(1.0)
    assert cam.true_pose().matrix[:3, 2] == pytest.approx([0.0, 1.0, 0.0], abs=1e-9)  # positive pan = left
    head.move_to(0.0, 0.3, speed=2.0)
    rig.clock.sleep_until(2.0)
    axis = cam.true_pose().matrix[:3, 2]
    assert axis[2] == pytest.approx(math.sin(0.3), abs=1e-9)  # positive tilt = up


def test_tof_on_the_pantilt_sees_the_sphere(make_rig):
    rig = _pantilt_rig(make_rig)
    cam = rig["cam"]
    f = cam.read()
    scene = rig.resource("sim.world").scene
    centre = scene.info["sphere_start"]
    c_T_w = np.linalg.inv(cam.true_pose().matrix)
    pc = c_T_w[:3, :3] @ centre + c_T_w[:3, 3]
    k = cam.intrinsics
    u, v = int(np.rint(k.fx * pc[0] / pc[2] + k.cx)), int(np.rint(k.fy * pc[1] / pc[2] + k.cy))
    assert 0 <= u < 176 and 0 <= v < 144
    d = f.depth[v - 1 : v + 2, u - 1 : u + 2]
    assert np.median(d) == pytest.approx(pc[2] - 0.05, abs=0.05)  # the near side of the ball
    assert f.amplitude[v, u] > 2 * np.median(f.amplitude)  # the ball is close and bright


def _base_rig(make_rig, imu=False, **params):
    devices = {
        "base": {"kind": "wheeled_base", "backend": "sim.kurt2", "params": params, "watchdog_timeout_s": 1.0}
    }
    if imu:
        devices["imu"] = {
            "kind": "imu",
            "backend": "sim.imu",
            "params": {"noise": imu == "noisy"},
            "mount": {"parent": "base"},
        }
    return make_rig(rig_config("corridor", devices, seed=4))


def _drive(rig, v, omega, seconds):
    base = rig["base"]
    for _ in range(int(np.rint(seconds / 0.05))):
        base.set_velocity(v, omega)
        rig.clock.sleep_until(rig.clock.now() + 0.05)


def test_kurt2_encoders_without_slip_match_the_truth(make_rig):
    rig = _base_rig(make_rig, slip_mean=0.0, slip_sigma=0.0, time_constant_s=0.0)
    base = rig["base"]
    start = base.true_pose().matrix[:2, 3].copy()
    _drive(rig, 0.3, 0.0, 2.0)
    o = base.odometry()
    moved = base.true_pose().matrix[:2, 3] - start
    distance = float(moved[0])
    # the safety layer ramps the speed up (1 m/s^2): a little less than 0.3 m/s x 2 s
    assert 0.6 - 0.06 < distance < 0.6 and moved[1] == pytest.approx(0.0, abs=1e-9)
    assert o.ticks[0] == math.floor(distance / 0.379 * 21950 + 1e-6) == o.ticks[1]
    assert o.timestamp == pytest.approx(2.0)
    assert round(o.timestamp / 0.01, 6) == int(np.rint(o.timestamp / 0.01))  # 100 Hz frames
    assert o.x == pytest.approx(distance, abs=2e-5) and o.v == pytest.approx(0.3, abs=1e-3)
    # a turn on the spot: omega = (v_r - v_l) / 0.28, ramped up at 3 rad/s^2
    _drive(rig, 0.0, 0.5, 2.0)
    true_yaw = math.atan2(base.true_pose().matrix[1, 0], base.true_pose().matrix[0, 0])
    assert 0.9 < true_yaw < 1.0
    assert base.odometry().yaw == pytest.approx(true_yaw, abs=2e-3)


def test_kurt2_slip_makes_odometry_overestimate(make_rig):
    rig = _base_rig(make_rig, slip_mean=0.05, slip_sigma=0.02)
    base = rig["base"]
    start = base.true_pose().matrix[:2, 3].copy()
    _drive(rig, 0.5, 0.0, 4.0)
    rig.clock.sleep_until(rig.clock.now() + 1.0)
    true_dist = float(np.linalg.norm(base.true_pose().matrix[:2, 3] - start))
    odo = base.odometry()
    odo_dist = math.hypot(odo.x - 0.0, odo.y - 0.0)
    assert odo_dist > true_dist
    assert (odo_dist - true_dist) / odo_dist == pytest.approx(0.05, abs=0.01)


def test_imu_gyro_noise_bias_and_rates(make_rig):
    rig = _base_rig(make_rig, imu="noisy")
    imu = rig["imu"]
    rig.clock.sleep_until(20.0)
    samples = imu.read()
    assert len(samples) == 2000
    gyro = np.array([s.angular_velocity for s in samples])
    acc = np.array([s.linear_acceleration for s in samples])
    p = imu.params
    white = p.gyro_noise_density * math.sqrt(p.rate_hz)
    # the mean is the (slowly drifting: ~1.6e-4 rad/s in 20 s) bias, the spread the white noise
    assert np.std(gyro, axis=0) == pytest.approx([white] * 3, rel=0.15)
    assert np.abs(gyro.mean(axis=0)).max() < 5 * p.gyro_bias_sigma
    assert np.abs(gyro.mean(axis=0)).max() > 0.01 * p.gyro_bias_sigma  # a bias is there
    assert acc.mean(axis=0)[2] == pytest.approx(9.80665, abs=0.1)


def test_imu_without_noise_measures_the_base_motion(make_rig):
    rig = _base_rig(make_rig, imu="exact", slip_mean=0.0, slip_sigma=0.0)
    imu = rig["imu"]
    _drive(rig, 0.4, 0.3, 3.0)
    samples = imu.read()
    assert len(samples) == 300
    last = samples[-1]
    assert last.angular_velocity == pytest.approx([0.0, 0.0, 0.3], abs=1e-3)
    assert last.linear_acceleration == pytest.approx([0.0, 0.4 * 0.3, 9.80665], abs=2e-3)  # centripetal + g
    assert imu.true_pose().matrix == pytest.approx(rig["base"].true_pose().matrix)
