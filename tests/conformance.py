"""Shared interface conformance checks: every backend of a kind runs the same ones.

Each ``check_*`` function takes a zero-argument ``factory`` returning a fresh, un-connected device
of one backend and, optionally, ``advance(device, dt)``: a way to let ``dt`` seconds of the
*device's* clock pass (default: ``device.clock.sleep_until(device.clock.now() + dt)``, which steps a
simulated world in lockstep; a driver test talking to a simulated peer passes its own). No check
sleeps. Every check builds the devices it needs and closes them. What must happen within a time
(a watchdog stop, coming to rest, reaching a position) is awaited step by step up to that time;
a device in wall time (threads) passes ``slack`` (s) to extend those deadlines, so that a loaded
machine's stalls do not fail the check (lockstep devices keep the exact bounds with 0).

What is checked, per kind:

* all devices (:func:`check_lifecycle`): UNCONFIGURED -> connect -> INACTIVE -> activate -> ACTIVE
  -> deactivate -> INACTIVE -> close -> CLOSED, idempotent transitions, no reconnect after close,
  the context manager, ``health()`` naming the device, its kind and state;
* motion devices (:func:`check_motion_device`, used by the arm / pan-tilt / base checks):
  commands refused unless ACTIVE; the watchdog stops the device after its timeout in device time
  (``watchdog_stops`` counted, speed back to ~0); NaN, infinity and wrong shapes refused with
  :class:`depthservo.hal.errors.CommandRejected`, counted as ``rejected_commands``, and the device held still;
  a latched e-stop refusing commands until ``reset_estop()`` (``estops`` counted, reason in health);
  ``stop()`` always allowed;
* arms (:func:`check_arm`): joint and Cartesian speed limits (``limited_commands``,
  ``limited_twists``), twist frames, Jacobian shapes;
* pan-tilts (:func:`check_pan_tilt`): position mode clipped to the limits and reached;
* wheeled bases (:func:`check_wheeled_base`): (v, omega) scaled by one factor to the limits,
  odometry advancing when driving;
* depth cameras (:func:`check_depth_camera`): frames of the declared intrinsics, float32 metres,
  0 = no value, sequence and timestamps advancing with time, ``frames`` counted;
* IMUs (:func:`check_imu`): samples at the declared rate, increasing timestamps, drained by read().

Usage from a driver's own test file::

    from tests.conformance import check_arm
    def test_my_arm_conforms():
        check_arm(lambda: make_my_arm_on_a_simulated_bus(), advance=my_advance)
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import numpy as np
import pytest

from depthservo.hal.errors import CommandRejected, EStopActive, LifecycleError
from depthservo.hal.interfaces import (
    Arm,
    DepthCamera,
    Device,
    Health,
    Imu,
    LifecycleState,
    MotionDevice,
    PanTilt,
    WheeledBase,
)
from depthservo.hal.types import DepthFrame, Frame, ImuSample, Twist, WheelOdometry

D = TypeVar("D", bound=Device)
Advance = Callable[[Any, float], None]


def clock_advance(device: Device, dt: float) -> None:
    """Default ``advance``: let ``dt`` seconds of the device's clock pass (steps a lockstep world)."""
    device.clock.sleep_until(device.clock.now() + dt)


def _advance_in_steps(advance: Advance, dev: Device, total: float, step: float = 0.01) -> None:
    n = max(1, math.ceil(total / step))
    for _ in range(n):
        advance(dev, total / n)


def _advance_until(
    advance: Advance, dev: Device, pred: Callable[[], bool], limit: float, step: float = 0.01
) -> bool:
    """Let device time pass in steps until ``pred()`` holds; False when ``limit`` s passed first."""
    spent = 0.0
    while not pred():
        if spent >= limit - 1e-12:
            return False
        dt = min(step, limit - spent)
        advance(dev, dt)
        spent += dt
    return True


# ------------------------------------------------------------------------------------------------
# Every device
# ------------------------------------------------------------------------------------------------


def check_lifecycle(factory: Callable[[], Device], advance: Advance = clock_advance) -> None:
    """Lifecycle transitions, idempotence, no reconnect after close, context manager, health."""
    dev = factory()
    try:
        assert dev.state == LifecycleState.UNCONFIGURED, f"a new device must be unconfigured, is {dev.state}"
        h = dev.health()
        assert isinstance(h, Health)
        assert h.name == dev.name and h.kind == dev.kind and h.state == LifecycleState.UNCONFIGURED
        dev.connect()
        assert dev.state == LifecycleState.INACTIVE
        dev.connect()  # idempotent
        assert dev.state == LifecycleState.INACTIVE
        dev.activate()
        assert dev.state == LifecycleState.ACTIVE
        dev.activate()
        assert dev.state == LifecycleState.ACTIVE
        assert dev.health().state == LifecycleState.ACTIVE
        advance(dev, 0.02)
        dev.deactivate()
        assert dev.state == LifecycleState.INACTIVE
        dev.activate()
        assert dev.state == LifecycleState.ACTIVE
    finally:
        dev.close()
    assert dev.state == LifecycleState.CLOSED
    dev.close()  # twice is fine
    assert dev.state == LifecycleState.CLOSED
    with pytest.raises(LifecycleError):
        dev.connect()
    with pytest.raises(LifecycleError):
        dev.activate()
    fresh = factory()
    with fresh as active:
        assert active is fresh and active.state == LifecycleState.ACTIVE
    assert fresh.state == LifecycleState.CLOSED
    activated = factory()
    try:
        activated.activate()  # from UNCONFIGURED: connects first
        assert activated.state == LifecycleState.ACTIVE
    finally:
        activated.close()


# ------------------------------------------------------------------------------------------------
# Motion devices
# ------------------------------------------------------------------------------------------------


def check_motion_device(
    factory: Callable[[], MotionDevice],
    send: Callable[[MotionDevice], object],
    speed: Callable[[MotionDevice], float],
    bad_commands: Sequence[Callable[[MotionDevice], object]],
    advance: Advance = clock_advance,
    settle: float = 0.5,
    still: float = 1e-3,
    slack: float = 0.0,
) -> None:
    """Watchdog, NaN refusal, e-stop latching, health counters of a velocity-commanded device.

    ``send(dev)`` issues one valid non-zero velocity command; ``speed(dev)`` measures how fast the
    device moves (>= 0); ``bad_commands`` each issue one invalid command (NaN, inf, wrong shape)
    that must raise :class:`CommandRejected`. ``settle`` (s) is the time a stopped device needs to
    come to rest (its dynamics), ``still`` the speed below which it counts as at rest, ``slack``
    (s) extra time for a wall-time device.
    """
    check_lifecycle(factory, advance)
    dev = factory()
    try:
        # refused unless active
        with pytest.raises(LifecycleError):
            send(dev)
        dev.connect()
        with pytest.raises(LifecycleError):
            send(dev)
        dev.activate()
        dev.stop()  # always allowed

        # watchdog: stops after the timeout without further commands, in device time
        timeout = dev.watchdog.timeout
        before = dev.health().counters.get("watchdog_stops", 0)
        send(dev)
        _advance_in_steps(advance, dev, 0.5 * timeout)
        assert speed(dev) > still, "the device did not move after a valid command"
        assert dev.health().counters.get("watchdog_stops", 0) == before, "watchdog fired before its timeout"
        assert _advance_until(
            advance, dev, lambda: dev.health().counters.get("watchdog_stops", 0) > before,
            0.5 * timeout + 0.03 + slack,
        ), "watchdog did not stop the device"
        assert dev.health().counters.get("watchdog_stops", 0) == before + 1, "more than one watchdog stop"
        assert _advance_until(advance, dev, lambda: speed(dev) < still, settle + slack), (
            f"still moving ({speed(dev):.3g}) after the watchdog stop"
        )

        # bad commands: refused, counted, device held still
        for bad in bad_commands:
            send(dev)
            _advance_in_steps(advance, dev, 0.03)
            rejected = dev.health().counters.get("rejected_commands", 0)
            with pytest.raises(CommandRejected):
                bad(dev)
            assert dev.health().counters.get("rejected_commands", 0) == rejected + 1
            assert _advance_until(advance, dev, lambda: speed(dev) < still, settle + slack), (
                "a rejected command did not hold the device still"
            )
        send(dev)  # still usable afterwards
        dev.stop()

        # e-stop latches until reset
        estops = dev.health().counters.get("estops", 0)
        send(dev)
        dev.estop("conformance test")
        assert dev.health().estop == "conformance test"
        assert dev.health().counters.get("estops", 0) == estops + 1
        with pytest.raises(EStopActive):
            send(dev)
        dev.stop()
        assert _advance_until(advance, dev, lambda: speed(dev) < still, settle + slack), (
            "moving while the e-stop is latched"
        )
        with pytest.raises(EStopActive):
            send(dev)
        dev.reset_estop()
        assert dev.health().estop is None
        send(dev)
        dev.stop()
        counters = dev.health().counters
        assert all(isinstance(k, str) and isinstance(v, int) for k, v in counters.items())
    finally:
        dev.close()


def _joint_speed(dev: Any) -> float:
    return float(np.max(np.abs(dev.joint_state().velocity)))


def _joint_bad(dof: int) -> list[Callable[[Any], object]]:
    nan = np.full(dof, 0.01)
    nan[0] = np.nan
    inf = np.full(dof, 0.01)
    inf[-1] = np.inf
    return [
        lambda d: d.set_joint_velocity(nan),
        lambda d: d.set_joint_velocity(inf),
        lambda d: d.set_joint_velocity(np.zeros(dof + 1)),
        lambda d: d.set_joint_velocity("fast"),
    ]


def check_arm(
    factory: Callable[[], Arm],
    advance: Advance = clock_advance,
    settle: float = 0.5,
    still: float = 1e-3,
    slack: float = 0.0,
) -> None:
    """Motion-device checks plus joint/Cartesian limits, twists and Jacobians of an Arm."""
    probe = factory()
    dof = probe.limits.dof
    probe.close()
    small = None

    def send(d: Any) -> object:
        nonlocal small
        if small is None:
            small = 0.2 * np.asarray(d.limits.qd_max, dtype=float)
            small *= np.where(np.arange(dof) % 2 == 0, 1.0, -1.0)
        return d.set_joint_velocity(small)

    bad = [*_joint_bad(dof), lambda d: d.set_twist(np.zeros(6))]
    check_motion_device(factory, send, _joint_speed, bad, advance, settle, still, slack)

    arm = factory()
    try:
        arm.activate()
        state = arm.joint_state()
        assert state.position.shape == (dof,) and np.all(np.isfinite(state.position))
        assert arm.jacobian(Frame.BASE).shape == (6, dof)
        assert arm.jacobian(Frame.END_EFFECTOR).shape == (6, dof)
        assert arm.jacobian(Frame.CAMERA).shape == (6, dof)
        # joint speed limit: one factor, never above qd_max
        before = arm.health().counters.get("limited_commands", 0)
        qd_max = np.asarray(arm.limits.qd_max, dtype=float)
        sent = arm.set_joint_velocity(10.0 * qd_max * np.where(np.arange(dof) % 2 == 0, 1.0, -1.0))
        assert np.all(np.abs(sent) <= qd_max * (1 + 1e-9)), f"joint speed above the limit: {sent}"
        assert np.all(np.isfinite(sent))
        assert arm.health().counters.get("limited_commands", 0) > before
        arm.stop()
        _advance_in_steps(advance, arm, settle)
        # Cartesian limits: a fast twist is scaled (counted), in every frame
        for frame in (Frame.CAMERA, Frame.END_EFFECTOR, Frame.BASE):
            before = arm.health().counters.get("limited_twists", 0)
            qd = arm.set_twist(Twist(np.array([5.0, 0.0, 0.0, 0.0, 0.0, 5.0]), frame))
            assert np.all(np.isfinite(qd)) and np.all(np.abs(qd) <= qd_max * (1 + 1e-9))
            assert arm.health().counters.get("limited_twists", 0) == before + 1
            arm.stop()
        zero = arm.set_twist(Twist.zero(Frame.CAMERA))
        assert np.allclose(zero, 0.0)
        rejected = arm.health().counters.get("rejected_commands", 0)
        with pytest.raises(CommandRejected):
            arm.set_twist("forward")  # type: ignore[arg-type]
        assert arm.health().counters.get("rejected_commands", 0) == rejected + 1
    finally:
        arm.close()


def check_pan_tilt(
    factory: Callable[[], PanTilt],
    advance: Advance = clock_advance,
    settle: float = 0.5,
    still: float = 1e-3,
    reach_time: float = 3.0,
    tolerance: float = 1e-3,
    slack: float = 0.0,
) -> None:
    """Motion-device checks plus position mode (clipped to the limits, reached) of a PanTilt."""

    def send(d: Any) -> object:
        return d.set_velocity(0.2, -0.15)

    bad = [
        lambda d: d.set_velocity(float("nan"), 0.0),
        lambda d: d.set_velocity(0.0, float("inf")),
        lambda d: d.set_joint_velocity([0.1, 0.1, 0.1]),
        lambda d: d.move_to(float("nan"), 0.0),
    ]
    check_motion_device(factory, send, _joint_speed, bad, advance, settle, still, slack)
    pt = factory()
    try:
        pt.activate()
        lim = pt.limits
        before = pt.health().counters.get("limited_commands", 0)
        clipped = pt.move_to(float(lim.q_max[0]) + 1.0, float(lim.q_min[1]) - 1.0, speed=1.0)
        assert np.allclose(clipped, [lim.q_max[0], lim.q_min[1]])
        assert pt.health().counters.get("limited_commands", 0) == before + 1
        target = np.array([0.3, -0.2])
        pt.move_to(*target, speed=0.5)
        _advance_in_steps(advance, pt, reach_time, 0.02)

        def arrived() -> bool:
            q = pt.joint_state().position
            return bool(np.allclose(q, target, atol=tolerance) and _joint_speed(pt) < still)

        assert _advance_until(advance, pt, arrived, slack, 0.02), (
            f"position mode did not reach {target}: {pt.joint_state().position}"
        )
        # position mode is not watchdog-stopped (it stops by itself at the target)
        assert pt.health().counters.get("watchdog_stops", 0) == 0
    finally:
        pt.close()


def check_wheeled_base(
    factory: Callable[[], WheeledBase],
    advance: Advance = clock_advance,
    settle: float = 1.0,
    still: float = 1e-3,
) -> None:
    """Motion-device checks plus (v, omega) limits and odometry of a WheeledBase."""

    def speed(d: Any) -> float:
        o = d.odometry()
        return abs(o.v) + abs(o.omega)

    def send(d: Any) -> object:
        return d.set_velocity(0.3, 0.2)

    bad = [
        lambda d: d.set_velocity(float("nan"), 0.0),
        lambda d: d.set_velocity(0.1, float("-inf")),
        lambda d: d.set_velocity("fast", 0.0),
    ]
    check_motion_device(factory, send, speed, bad, advance, settle, still)
    base = factory()
    try:
        base.activate()
        before = base.health().counters.get("limited_commands", 0)
        v, w = base.set_velocity(10.0 * base.max_linear, 2.0 * base.max_angular)
        assert abs(v) <= base.max_linear * (1 + 1e-9) and abs(w) <= base.max_angular * (1 + 1e-9)
        assert math.isclose(v / w, (10.0 * base.max_linear) / (2.0 * base.max_angular), rel_tol=1e-9)
        assert base.health().counters.get("limited_commands", 0) == before + 1
        base.stop()
        _advance_in_steps(advance, base, settle)
        o0 = base.odometry()
        assert isinstance(o0, WheelOdometry)
        for _ in range(20):
            base.set_velocity(0.2, 0.0)
            advance(base, 0.05)
        o1 = base.odometry()
        assert o1.timestamp > o0.timestamp
        assert math.hypot(o1.x - o0.x, o1.y - o0.y) > 0.05, "odometry did not advance while driving"
        assert o1.v > 0
        assert o1.ticks[0] > o0.ticks[0] and o1.ticks[1] > o0.ticks[1]
    finally:
        base.close()


# ------------------------------------------------------------------------------------------------
# Sensors
# ------------------------------------------------------------------------------------------------


def check_depth_camera(
    factory: Callable[[], DepthCamera], advance: Advance = clock_advance, frames: int = 3
) -> None:
    """Lifecycle plus frame format, timing and counters of a DepthCamera."""
    check_lifecycle(factory, advance)
    cam = factory()
    try:
        with pytest.raises(LifecycleError):
            cam.read()
        cam.activate()
        k = cam.intrinsics
        assert cam.rate_hz > 0
        last: DepthFrame | None = None
        for _ in range(frames):
            f = cam.read(timeout=1.0)
            assert isinstance(f, DepthFrame)
            assert f.depth.dtype == np.float32 and f.depth.shape == k.shape == f.intrinsics.shape
            assert np.all(np.isfinite(f.depth)) and np.all(f.depth >= 0)
            assert f.valid_fraction > 0, "the camera sees nothing"
            if f.amplitude is not None:
                assert f.amplitude.shape == k.shape and np.all(np.isfinite(f.amplitude))
            if f.color is not None:
                assert f.color.shape == (*k.shape, 3) and f.color.dtype == np.uint8
            if last is not None:
                assert f.sequence > last.sequence and f.timestamp >= last.timestamp
            last = f
            advance(cam, 1.0 / cam.rate_hz)
        assert cam.health().counters.get("frames", 0) >= frames
        cam.deactivate()
        with pytest.raises(LifecycleError):
            cam.read()
    finally:
        cam.close()


def check_imu(
    factory: Callable[[], Imu],
    advance: Advance = clock_advance,
    rate_hz: float = 100.0,
    duration: float = 0.2,
) -> None:
    """Lifecycle plus sample rate, timestamps and draining of an Imu."""
    check_lifecycle(factory, advance)
    imu = factory()
    try:
        with pytest.raises(LifecycleError):
            imu.read()
        imu.activate()
        imu.read()
        _advance_in_steps(advance, imu, duration)
        samples = imu.read()
        expected = duration * rate_hz
        assert abs(len(samples) - expected) <= max(2, 0.05 * expected), (
            f"{len(samples)} samples, expected ~{expected}"
        )
        assert all(isinstance(s, ImuSample) for s in samples)
        times = np.array([s.timestamp for s in samples])
        assert np.all(np.diff(times) > 0)
        assert np.allclose(np.diff(times), 1.0 / rate_hz, rtol=0.1)
        for s in samples:
            assert np.all(np.isfinite(s.angular_velocity)) and np.all(np.isfinite(s.linear_acceleration))
        rest = imu.read()
        assert all(s.timestamp > times[-1] for s in rest), "read() returned old samples again"
    finally:
        imu.close()
