"""Issue 15, safety layer: every numeric argument of every public command is validated, a refusal
holds the device still, and acceleration limits hold from rest and across same-instant commands.

Each test replays an input that got through before (NaN speed, "fast", 10**400, "0.1", True, two
commands at one instant) and asserts it is now refused or limited.
"""

from __future__ import annotations

import numpy as np
import pytest

from depthservo.hal.clock import SimClock
from depthservo.hal.errors import CommandRejected
from depthservo.hal.interfaces import PanTilt, WheeledBase
from depthservo.hal.robot_models import ACCELERATION_LIMITS, MODELS, pan_tilt_unit, viper650
from depthservo.hal.types import Frame, JointState, Twist, ValidationError, WheelOdometry
from tests.unit.core_fakes import IntegratingArm

REST = np.array([0.0, -np.pi / 2, np.pi, 0.0, np.pi / 2, 0.0])


class PanTiltUnit(PanTilt):
    """A PW70 model with its data-sheet limits (position ramps recorded)."""

    def __init__(self, clock: SimClock) -> None:
        super().__init__("pt", pan_tilt_unit().joint_limits(), clock)
        self.q, self.qd, self.ramps = np.zeros(2), np.zeros(2), []

    def _read_joint_state(self) -> JointState:
        return JointState(self.q.copy(), self.qd.copy(), self.clock.now())

    def _write_joint_velocity(self, qd: np.ndarray) -> None:
        self.qd = np.array(qd, dtype=float)

    def _write_position(self, target: np.ndarray, speed: np.ndarray) -> None:
        self.ramps.append((target.copy(), speed.copy()))


class Base(WheeledBase):
    def __init__(self, clock: SimClock) -> None:
        super().__init__("base", clock)
        self.cmd = (0.0, 0.0)

    def _write_velocity(self, v: float, omega: float) -> None:
        self.cmd = (v, omega)

    def _read_odometry(self) -> WheelOdometry:
        return WheelOdometry(0.0, 0.0, 0.0, self.clock.now())


def active(device):  # type: ignore[no-untyped-def]
    device.connect()
    device.activate()
    return device


@pytest.mark.parametrize("speed", [float("nan"), float("inf"), -1.0, 0.0, "fast", True, 10**400, None])
def test_pan_tilt_move_speed_is_validated(speed: object) -> None:
    pt = active(PanTiltUnit(SimClock()))
    if speed is None:
        pt.move_to(0.3, 0.3, speed=None)
        assert pt.ramps and np.all(np.isfinite(pt.ramps[-1][1]))
        return
    with pytest.raises(CommandRejected, match="move speed"):
        pt.move_to(0.3, 0.3, speed=speed)  # type: ignore[arg-type]
    assert pt.ramps == [] and not np.any(pt.qd)  # held still, never a NaN ramp
    assert pt.health().counters["rejected_commands"] == 1


@pytest.mark.parametrize(
    "command", [[10**400, 0, 0, 0, 0, 0], ["0.1", 0, 0, 0, 0, 0], [True, 0, 0, 0, 0, 0], "0.1 0 0 0 0 0"]
)
def test_non_numbers_are_refused_and_the_arm_holds_still(command: object) -> None:
    clock = SimClock()
    arm = active(IntegratingArm("arm", viper650(), clock, REST))
    arm.set_joint_velocity([0.05, 0, 0, 0, 0, 0])
    assert arm.qd[0] != 0.0
    with pytest.raises(CommandRejected):
        arm.set_joint_velocity(command)
    assert not np.any(arm.qd)  # the refusal stopped the arm
    with pytest.raises(ValidationError):
        Twist(command, Frame.CAMERA)  # type: ignore[arg-type]


def test_base_velocity_refuses_strings_and_huge_numbers() -> None:
    base = active(Base(SimClock()))
    for v, w in (("0.1", 0.0), (10**400, 0.0), (0.1, True)):
        with pytest.raises(CommandRejected):
            base.set_velocity(v, w)  # type: ignore[arg-type]
        assert base.cmd == (0.0, 0.0)


def test_every_model_has_acceleration_limits() -> None:
    for name, factory in MODELS.items():
        chain = factory()
        assert chain.qdd_max is not None, name
        assert np.all(chain.qdd_max > 0) and chain.qdd_max.shape == (chain.dof,)
        assert tuple(chain.qdd_max) == ACCELERATION_LIMITS[chain.name]
        assert chain.joint_limits().qdd_max is not None


def test_first_command_after_activation_does_not_jump_to_full_speed() -> None:
    clock = SimClock()
    pt = active(PanTiltUnit(clock))
    sent = pt.set_velocity(5.0, 0.0)  # full speed asked from rest
    window = pt.watchdog.timeout
    assert sent[0] == pytest.approx(8.0 * window)  # PW70: 8 rad/s^2 over one watchdog window
    assert pt.health().counters["limited_commands"] == 1


def test_same_instant_commands_cannot_bypass_the_acceleration_limit() -> None:
    clock = SimClock()
    pt = active(PanTiltUnit(clock))
    first = pt.set_velocity(5.0, 0.0)
    for _ in range(50):  # a burst at one clock instant
        again = pt.set_velocity(5.0, 0.0)
        np.testing.assert_allclose(again, first)
    clock.advance(0.01)
    later = pt.set_velocity(5.0, 0.0)
    assert later[0] == pytest.approx(first[0] + 8.0 * 0.01)


def test_base_acceleration_is_limited_from_rest() -> None:
    clock = SimClock()
    base = active(Base(clock))
    v, w = base.set_velocity(1.0, 0.0)
    assert v == pytest.approx(1.0 * base.watchdog.timeout) and w == 0.0
    assert base.set_velocity(1.0, 0.0) == (v, w)  # same instant: unchanged
    clock.advance(0.05)
    assert base.set_velocity(1.0, 0.0)[0] == pytest.approx(v + 0.05)


def test_stop_is_always_immediate() -> None:
    clock = SimClock()
    pt = active(PanTiltUnit(clock))
    for _ in range(10):
        pt.set_velocity(2.0, 0.0)
        clock.advance(0.02)
    assert pt.qd[0] > 0.5
    pt.stop()
    assert not np.any(pt.qd)  # braking is never rate-limited by the safety layer
