"""The paper's 8-state UKF (eqs. 10-12), its constraints and the ICP gate (Algorithm 3), the
reference-direction switch and the input synchronisation. Lockstep, synthetic data."""

from __future__ import annotations

import math

import numpy as np
import pytest

from depthservo.estimation.heading import DvgStatus, ReferenceDirection, wrap
from depthservo.estimation.icp_odometry import IcpStep
from depthservo.estimation.nav_ukf import IcpGate, PaperUkf, e_b2n
from depthservo.estimation.paper_navigator import (
    FrameFeatures,
    InputSync,
    MotionStep,
    NavigatorSettings,
    PaperNavigator,
)
from depthservo.hal.errors import ValidationError
from depthservo.hal.kinematics import make_transform
from depthservo.hal.types import ImuSample, WheelOdometry

B_T_C = make_transform((0.10, 0.0, 0.45), np.radians([-90.0, 0.0, -90.0]))


def test_e_b2n_is_identity_when_level_and_couples_when_tilted() -> None:
    assert np.allclose(e_b2n(0.0, 0.0), np.eye(3))
    e = e_b2n(math.radians(10), math.radians(5))
    assert e[2, 1] == pytest.approx(math.sin(math.radians(10)) / math.cos(math.radians(5)))


def test_prediction_follows_encoder_distance_and_gyro() -> None:
    ukf = PaperUkf()
    for _ in range(100):  # 1 s: 0.5 m forward while turning at 0.2 rad/s
        ukf.predict(0.01, 0.005, np.array([0.0, 0.0, 0.2]))
    assert ukf.yaw == pytest.approx(0.2, abs=1e-5)
    # the arc of eq. 11 (d cos gamma_k): ~ (sin(0.2)/0.2 * 0.5, (1 - cos 0.2)/0.2 * 0.5)
    assert ukf.position[0] == pytest.approx(0.4967, abs=2e-3) and ukf.position[1] == pytest.approx(
        0.0498, abs=2e-3
    )
    assert np.allclose(ukf.P, ukf.P.T) and np.all(np.linalg.eigvalsh(ukf.P) > 0)
    with pytest.raises(ValidationError):
        ukf.predict(0.01, float("nan"), None)


def test_level_constraint_estimates_the_roll_and_pitch_biases() -> None:
    """A roll/pitch gyro bias tilts the unconstrained attitude; alpha = beta = 0 as zero-variance
    pseudo-measurements hold it level and make the biases observable (the paper's argument)."""
    bias = np.array([0.01, -0.008, 0.0])
    free, held = PaperUkf(), PaperUkf()
    for k in range(2000):  # 20 s at 100 Hz, constraints at 5 Hz
        free.predict(0.01, 0.0, bias)
        held.predict(0.01, 0.0, bias)
        if k % 20 == 0:
            held.update_level()
    assert abs(free.x[2]) > 0.15 and abs(free.x[3]) > 0.1
    assert abs(held.x[2]) < 1e-4 and abs(held.x[3]) < 1e-4
    assert held.x[5] == pytest.approx(0.01, abs=1e-3) and held.x[6] == pytest.approx(-0.008, abs=1e-3)
    # guard P: symmetric, positive, bounded after the (near) zero-variance updates
    w = np.linalg.eigvalsh(held.P)
    assert np.allclose(held.P, held.P.T) and w.min() > 0 and w.max() < 1e3


def test_dvg_heading_corrects_the_yaw_and_its_bias() -> None:
    ukf = PaperUkf()
    gyro_bias = 0.005
    true_yaw = 0.0
    for k in range(3000):
        ukf.predict(0.01, 0.0, np.array([0.0, 0.0, gyro_bias]))
        if k % 20 == 0:
            ukf.update_heading(true_yaw, math.radians(0.5))
            ukf.update_level()
    assert abs(wrap(ukf.yaw - true_yaw)) < math.radians(0.3)
    assert ukf.x[7] == pytest.approx(gyro_bias, abs=5e-4)


def test_icp_gate_rejects_an_outlier_one_metre_off() -> None:
    nav = PaperNavigator(NavigatorSettings(), B_T_C, heading="none")
    frame0 = FrameFeatures(0.0, 0, icp=_icp_step(0.0))
    nav.on_frame(frame0, 0.0)  # starts the gate
    for k in range(20):  # 0.2 s at 0.5 m/s straight ahead
        nav.predict(MotionStep(0.01 * (k + 1), 0.01, 0.005, 0.0, np.zeros(3)))
    good = nav.on_frame(FrameFeatures(0.2, 1, icp=_icp_step(0.101)), 0.0)
    assert good.icp == "accepted" and nav.pose()[0] == pytest.approx(0.101, abs=2e-3)
    for k in range(20):
        nav.predict(MotionStep(0.2 + 0.01 * (k + 1), 0.01, 0.005, 0.0, np.zeros(3)))
    before = nav.pose()
    bad = nav.on_frame(FrameFeatures(0.4, 2, icp=_icp_step(1.1)), 0.0)  # 1 m off the prediction
    assert bad.icp == "rejected" and nav.counters.icp_rejected == 1
    assert nav.pose()[0] == pytest.approx(before[0], abs=1e-6)  # the estimate ignored it


def _icp_step(dx_base: float) -> IcpStep:
    b = make_transform((dx_base, 0.0, 0.0), (0.0, 0.0, 0.0))
    c = np.linalg.inv(B_T_C) @ b @ B_T_C
    return IcpStep(c, c, 1000, 0.0)


def test_gate_sigma_grows_with_the_distance_and_has_a_floor() -> None:
    gate = IcpGate(2.0, 0.01)
    gate.restart(np.zeros(2), 0.0)
    assert np.allclose(gate.sigma(), 0.01)
    for _ in range(200):
        gate.propagate(0.01, 0.0, np.eye(2) * (0.03 * 0.01) ** 2, 1e-6)
    assert gate.mu[0] == pytest.approx(2.0)
    assert gate.accepts(np.array([2.01, 0.0])) and not gate.accepts(np.array([3.0, 0.0]))


def test_dvg_heading_through_the_navigator_and_its_gate() -> None:
    nav = PaperNavigator(NavigatorSettings(), B_T_C, heading="vp")
    out = nav.on_frame(FrameFeatures(0.0, 0, normals=None), 0.0)
    assert out.heading_status == "none"
    from depthservo.estimation.vp_gyro import VpDvgResult

    vp = VpDvgResult(DvgStatus.FOUND, 0.0, yaw_rel=math.radians(0.5), sigma_rad=math.radians(0.5))
    first = nav.on_frame(FrameFeatures(0.0, 0, vp=vp), 0.0)
    assert first.heading_status == "used"  # the first sets the reference axis
    far = VpDvgResult(DvgStatus.FOUND, 0.1, yaw_rel=math.radians(20.0), sigma_rad=math.radians(0.5))
    assert nav.on_frame(FrameFeatures(0.1, 1, vp=far), 0.0).heading_status == "gated"
    failed = VpDvgResult(DvgStatus.TOO_FEW_PLANES, 0.2)
    assert nav.on_frame(FrameFeatures(0.2, 2, vp=failed), 0.0).heading_status == "too_few_planes"


@pytest.mark.parametrize("mode", ["imu", "prediction"])
def test_reference_direction_changes_by_quarter_turns(mode: str) -> None:
    ref = ReferenceDirection(mode)
    # the first measurement sets the corridor axis from the filter's heading (0): axis = -2 deg
    assert ref.absolute(math.radians(2.0), 0.0, 0.0) == pytest.approx(0.0)
    ref.confirm(0.0, 0.0)
    # the robot turns left by ~90 deg: the IMU (and the filter) say so; the DVG sees the next corridor
    yaw_rel = math.radians(-1.0)  # 1 deg to the right of the new corridor
    predicted = math.radians(90.0)
    got = ref.absolute(yaw_rel, predicted, imu_heading=math.radians(88.0))
    assert math.degrees(got) == pytest.approx(87.0, abs=1e-9) and ref.changes == 1
    # turning back right past -45 deg relative to that corridor goes to the previous reference
    got = ref.absolute(math.radians(10.0), math.radians(10.0), imu_heading=math.radians(10.0))
    assert ref.k == 0 and math.degrees(got) == pytest.approx(8.0)


def test_input_sync_interpolates_the_odometry_and_measures_the_bias() -> None:
    sync = InputSync(standstill_s=1.0)
    bias = np.array([0.001, 0.002, 0.003])
    steps = []
    for k in range(301):  # 3 s: 1 s at rest, then 0.5 m/s; odometry at half the IMU's rate
        t = 0.01 * k
        x = max(0.0, t - 1.0) * 0.5
        if k % 2 == 0:
            sync.add_odometry(WheelOdometry((0, 0), x, 0.0, 0.0, 0.5, 0.0, t))
        steps += sync.add_imu([ImuSample(bias, np.array([0, 0, 9.8]), t)])
    assert sync.calibrated and np.allclose(sync.bias, bias)
    assert sum(s.d for s in steps) == pytest.approx(0.99, abs=0.011)  # the last odometry came at 3.0 s
    assert all(s.d >= 0 for s in steps)
    d, turn = sync.take_motion()
    assert d == pytest.approx(sum(s.d for s in steps)) and turn == pytest.approx(0.0, abs=1e-9)
