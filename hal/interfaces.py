"""Device interfaces: one contract per kind of device, whatever stands behind it.

Every device shares one lifecycle (``connect -> activate -> deactivate -> close``, usable as a
context manager) and a health report. Velocity-commanded devices inherit the safety layer from
:class:`MotionDevice`: commands are validated and limited here, once, before the backend's
``_write_*`` method sees them; a watchdog stops the device when commands stop; an e-stop latches.

Backends implement the underscored abstract methods only; controllers use the public methods only.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from abc import ABC, abstractmethod
from collections import Counter
from dataclasses import dataclass, field
from enum import StrEnum
from typing import ClassVar, Protocol, Self

import numpy as np

from depthservo.hal.clock import Clock, WallClock
from depthservo.hal.errors import CommandRejected, DepthServoError, EStopActive, LifecycleError
from depthservo.hal.kinematics import DHChain, damped_pinv, twist_matrix
from depthservo.hal.safety import (
    DEFAULT_WATCHDOG_TIMEOUT_S,
    CartesianLimits,
    EStop,
    JointLimits,
    RampReference,
    Watchdog,
    validated_command,
    validated_scalar,
)
from depthservo.hal.types import (
    CameraIntrinsics,
    DepthFrame,
    FloatArray,
    Frame,
    ImuSample,
    JointState,
    Pose,
    Twist,
    WheelOdometry,
)

log = logging.getLogger(__name__)


class LifecycleState(StrEnum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    ERROR = "error"
    CLOSED = "closed"


@dataclass(frozen=True)
class Health:
    """A device's health: lifecycle state, last error, counters (dropped/bad messages, stops...)."""

    name: str
    kind: str
    state: LifecycleState
    last_error: str | None
    counters: dict[str, int] = field(default_factory=dict)
    estop: str | None = None

    def replace(self, **changes: object) -> Health:
        """A copy with some fields changed (state, last_error, counters, estop)."""
        return dataclasses.replace(self, **changes)  # type: ignore[arg-type]

    def to_dict(self) -> dict[str, object]:
        """JSON-ready form (the ``health`` query of a served device)."""
        return {
            "name": self.name,
            "kind": self.kind,
            "state": self.state.value,
            "last_error": self.last_error,
            "counters": dict(self.counters),
            "estop": self.estop,
        }


class Device(ABC):
    """Base of every device: lifecycle, health counters, a clock."""

    kind: ClassVar[str] = "device"

    def __init__(self, name: str, clock: Clock | None = None) -> None:
        self.name = name
        self.clock: Clock = clock if clock is not None else WallClock()
        self.state = LifecycleState.UNCONFIGURED
        self.last_error: str | None = None
        self.counters: Counter[str] = Counter()
        self._lock = threading.RLock()

    # -- lifecycle -------------------------------------------------------------------------
    def connect(self) -> None:
        """Open the link to the device (UNCONFIGURED -> INACTIVE)."""
        with self._lock:
            if self.state in (LifecycleState.INACTIVE, LifecycleState.ACTIVE):
                return
            if self.state == LifecycleState.CLOSED:
                raise LifecycleError(self.name, "device is closed; build a new one to reconnect")
            self._guarded(self._connect)
            self.state = LifecycleState.INACTIVE

    def activate(self) -> None:
        """Enable the device (INACTIVE -> ACTIVE); motion devices accept commands only when ACTIVE."""
        with self._lock:
            if self.state == LifecycleState.ACTIVE:
                return
            if self.state == LifecycleState.UNCONFIGURED:
                self.connect()
            if self.state != LifecycleState.INACTIVE:
                raise LifecycleError(self.name, f"cannot activate from state {self.state.value}")
            self._guarded(self._activate)
            self.state = LifecycleState.ACTIVE

    def deactivate(self) -> None:
        """Stop and disable the device (ACTIVE/ERROR -> INACTIVE)."""
        with self._lock:
            if self.state not in (LifecycleState.ACTIVE, LifecycleState.ERROR):
                return
            self._guarded(self._deactivate)
            self.state = LifecycleState.INACTIVE

    def close(self) -> None:
        """Release the device. Safe to call twice."""
        with self._lock:
            if self.state == LifecycleState.CLOSED:
                return
            try:
                self.deactivate()
            finally:
                try:
                    self._close()
                finally:
                    self.state = LifecycleState.CLOSED

    def recover(self) -> None:
        """Leave the ERROR state after the cause is fixed (ERROR -> INACTIVE)."""
        with self._lock:
            if self.state == LifecycleState.ERROR:
                self._guarded(self._deactivate)
                self.state = LifecycleState.INACTIVE
                self.last_error = None

    def __enter__(self) -> Self:
        activate_or_close(self)
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _guarded(self, fn: object) -> None:
        try:
            fn()  # type: ignore[operator]
        except DepthServoError as exc:
            self.fail(exc)
            raise

    # -- health ----------------------------------------------------------------------------
    def fail(self, error: BaseException | str) -> None:
        """Enter the ERROR state with a reason (backends call this on faults)."""
        self.last_error = str(error)
        self.state = LifecycleState.ERROR
        log.error("%s: %s", self.name, error)

    def count(self, counter: str, n: int = 1) -> None:
        """Increment a health counter (for example ``bad_frames`` or ``dropped_packets``)."""
        self.counters[counter] += n

    def health(self) -> Health:
        return Health(self.name, self.kind, self.state, self.last_error, dict(self.counters))

    def mount_child(self, name: str, kind: str, parent_T_child: FloatArray) -> None:  # noqa: B027
        """The rig mounts device ``name`` (a ``kind``) on this one at ``parent_T_child``.

        Called by :func:`depthservo.hal.rig.build_rig` right after this device is built, once per
        child in the rig file. Default: nothing to do (an arm takes its camera's hand-eye transform).
        """

    def require_active(self) -> None:
        if self.state != LifecycleState.ACTIVE:
            raise LifecycleError(self.name, f"not active (state {self.state.value}); call activate()")

    # -- backend hooks (default: nothing to do) --------------------------------------------
    def _connect(self) -> None:  # noqa: B027 - optional hook
        pass

    def _activate(self) -> None:  # noqa: B027
        pass

    def _deactivate(self) -> None:  # noqa: B027
        pass

    def _close(self) -> None:  # noqa: B027
        pass


class _Activatable(Protocol):
    def activate(self) -> None: ...

    def close(self) -> None: ...


def activate_or_close(thing: _Activatable) -> None:
    """``thing.activate()`` (a device, a rig); if that fails, ``thing.close()`` before raising."""
    try:
        thing.activate()
    except BaseException:
        thing.close()
        raise


class DepthCamera(Device):
    """A depth sensor: ``read()`` returns the newest :class:`DepthFrame`."""

    kind: ClassVar[str] = "depth_camera"

    @property
    @abstractmethod
    def intrinsics(self) -> CameraIntrinsics: ...

    @property
    def rate_hz(self) -> float:
        """Nominal frame rate."""
        return 30.0

    @property
    def registered_depth(self) -> bool:
        """Capability: depth pixel (u, v) and colour (or amplitude) pixel (u, v) see the same point.

        Laws that read depth at colour-pixel coordinates (IBVS marks, two-phase features) need it;
        their controllers refuse a camera without it when the task is built. True by default (one
        chip, as a ToF camera, or depth registered by the device or the recording, as TUM); a
        backend whose depth comes from another viewpoint than its colour image returns False
        until it registers (e.g. ``kinect.freenect`` with raw depth and no calibration).
        """
        return True

    def read(self, timeout: float | None = None) -> DepthFrame:
        """Newest frame; raises :class:`depthservo.hal.errors.DeviceTimeout` when none comes within
        ``timeout``."""
        self.require_active()
        frame = self._read_frame(timeout)
        if frame.intrinsics.shape != self.intrinsics.shape:
            self.count("bad_frames")
            raise CommandRejected(self.name, f"frame shape {frame.depth.shape} != {self.intrinsics.shape}")
        self.count("frames")
        return frame

    @abstractmethod
    def _read_frame(self, timeout: float | None) -> DepthFrame: ...


class MotionDevice(Device):
    """A velocity-commanded device: watchdog, e-stop and command validation live here."""

    def __init__(
        self, name: str, clock: Clock | None = None, watchdog_timeout: float = DEFAULT_WATCHDOG_TIMEOUT_S
    ) -> None:
        super().__init__(name, clock)
        self.watchdog = Watchdog(self.clock, watchdog_timeout)
        self.estop_latch = EStop()
        self._moving = False

    def health(self) -> Health:
        return super().health().replace(estop=self.estop_latch.reason)

    def estop(self, reason: str = "e-stop requested") -> None:
        """Latch the emergency stop and stop at once. Commands are refused until ``reset_estop``."""
        with self._lock:
            self.estop_latch.trigger(reason)
            self.count("estops")
            self._halt()

    def reset_estop(self) -> None:
        with self._lock:
            self.estop_latch.reset()

    def stop(self) -> None:
        """Stop moving (zero velocity). Always allowed, in every state."""
        with self._lock:
            self._halt()

    def poll(self) -> None:
        """Enforce the watchdog: call periodically (the simulator and driver I/O loops do)."""
        with self._lock:
            if self._moving and self.watchdog.expired():
                self.count("watchdog_stops")
                log.warning("%s: no command for %.3f s, stopping", self.name, self.watchdog.timeout)
                self._halt()

    def _deactivate(self) -> None:
        self._halt()

    def _halt(self) -> None:
        self._moving = False
        self.watchdog.disarm()
        try:
            self._write_stop()
        except DepthServoError as exc:  # stopping must never raise to the caller
            self.fail(exc)

    def _check_command_allowed(self) -> None:
        if self.estop_latch.active:
            self.count("rejected_commands")
            raise EStopActive(self.name, f"e-stop latched ({self.estop_latch.reason}); call reset_estop()")
        self.require_active()

    def _validated(self, what: str, value: object, size: int) -> FloatArray:
        try:
            return validated_command(self.name, what, value, size)
        except CommandRejected:
            self.count("rejected_commands")
            self._halt()
            raise

    def _validated_scalar(self, what: str, value: object) -> float:
        try:
            return validated_scalar(self.name, what, value)
        except CommandRejected:
            self.count("rejected_commands")
            self._halt()
            raise

    @abstractmethod
    def _write_stop(self) -> None:
        """Command zero velocity / hold position now."""


class JointVelocityDevice(MotionDevice):
    """Shared safety for joint-velocity commanded devices (arms, pan-tilt units)."""

    def __init__(
        self,
        name: str,
        limits: JointLimits,
        clock: Clock | None = None,
        watchdog_timeout: float = DEFAULT_WATCHDOG_TIMEOUT_S,
    ) -> None:
        super().__init__(name, clock, watchdog_timeout)
        self.limits = limits
        self._ramp = RampReference(limits.dof, self.watchdog.timeout)

    def joint_state(self) -> JointState:
        return self._read_joint_state()

    def set_joint_velocity(self, qd: object) -> FloatArray:
        """Command joint velocities (rad/s); returns what was sent after the limits."""
        with self._lock:
            vec = self._validated("joint velocity", qd, self.limits.dof)
            self._check_command_allowed()
            now = self.clock.now()
            self._ramp.rest_window_s = self.watchdog.timeout
            prev, dt = self._ramp.reference(now)
            q = self._read_joint_state().position
            limited, factor = self.limits.limit_velocity(vec, q, prev, dt)
            if factor < 1.0:
                self.count("limited_commands")
            self._write_joint_velocity(limited)
            self._ramp.sent(limited, now)
            self._moving = bool(np.any(limited != 0.0))
            self.watchdog.kick()
            return limited

    def _halt(self) -> None:
        self._ramp.reset()
        super()._halt()

    def _write_stop(self) -> None:
        self._write_joint_velocity(np.zeros(self.limits.dof))

    @abstractmethod
    def _read_joint_state(self) -> JointState: ...

    @abstractmethod
    def _write_joint_velocity(self, qd: FloatArray) -> None: ...


class Arm(JointVelocityDevice):
    """A serial arm with a kinematic model; twists are turned into joint velocities here.

    ``set_twist`` resolves a twist in the base, end-effector or camera frame into joint velocities
    q_dot = J^+(q) (bVf f_v) with the damped least-squares inverse (depthservo.hal.kinematics.damped_pinv),
    after the Cartesian speed limit (one factor on the whole twist, in the frame it was given).
    """

    kind: ClassVar[str] = "arm"

    def __init__(
        self,
        name: str,
        model: DHChain,
        clock: Clock | None = None,
        watchdog_timeout: float = DEFAULT_WATCHDOG_TIMEOUT_S,
        cartesian_limits: CartesianLimits | None = None,
        joint_limits: JointLimits | None = None,
    ) -> None:
        limits = joint_limits or model.joint_limits()
        super().__init__(name, limits, clock, watchdog_timeout)
        self.model = model
        self.cartesian_limits = cartesian_limits or CartesianLimits()
        self.e_T_c: FloatArray = np.eye(4)

    def set_camera_mount(self, e_T_c: FloatArray) -> None:
        """Hand-eye transform: pose of the camera in the end-effector (flange) frame."""
        self.e_T_c = Pose(e_T_c, "end_effector", "camera").matrix.copy()

    def mount_child(self, name: str, kind: str, parent_T_child: FloatArray) -> None:
        """A depth camera mounted on the arm is on its flange: ``e_T_c`` is its mount transform."""
        if kind == "depth_camera":
            self.set_camera_mount(parent_T_child)

    def end_effector_pose(self) -> Pose:
        """base_T_e from the forward kinematics at the measured joint positions."""
        return Pose(self.model.forward(self.joint_state().position), "base", "end_effector")

    def camera_pose(self) -> Pose:
        """base_T_c = base_T_e e_T_c."""
        return Pose(self.end_effector_pose().matrix @ self.e_T_c, "base", "camera")

    def jacobian(self, frame: Frame | str = Frame.BASE) -> FloatArray:
        """Geometric Jacobian at the measured joint positions, in the base or end-effector frame."""
        frame = Frame(frame)
        q = self.joint_state().position
        if frame == Frame.CAMERA:
            return twist_matrix(np.linalg.inv(self.e_T_c)) @ self.model.jacobian(q, "flange")
        return self.model.jacobian(q, "base" if frame == Frame.BASE else "flange")

    def set_twist(self, twist: Twist) -> FloatArray:
        """Command a twist in its frame; returns the joint velocities sent after the limits."""
        with self._lock:
            if not isinstance(twist, Twist):
                self.count("rejected_commands")
                self._halt()
                raise CommandRejected(self.name, f"set_twist needs a Twist, got {type(twist).__name__}")
            self._check_command_allowed()
            limited, factor = self.cartesian_limits.scale_twist(twist.vector)
            if factor < 1.0:
                self.count("limited_twists")
            q = self._read_joint_state().position
            base_T_e = self.model.forward(q)
            if twist.frame == Frame.BASE:
                base_v = limited
            elif twist.frame == Frame.END_EFFECTOR:
                base_v = _rotate_twist(base_T_e[:3, :3]) @ limited
            else:
                e_v = twist_matrix(self.e_T_c) @ limited
                base_v = _rotate_twist(base_T_e[:3, :3]) @ e_v
            qd = damped_pinv(self.model.jacobian(q, "base")) @ base_v
            return self.set_joint_velocity(qd)


def _rotate_twist(r: FloatArray) -> FloatArray:
    """Express a twist of a point in a rotated frame (same point): blockdiag(R, R)."""
    out = np.zeros((6, 6))
    out[:3, :3] = r
    out[3:, 3:] = r
    return out


class PanTilt(JointVelocityDevice):
    """A two-axis pan-tilt unit: velocity mode (watchdog-stopped) and position mode."""

    kind: ClassVar[str] = "pan_tilt"

    def set_velocity(self, pan_rate: float, tilt_rate: float) -> FloatArray:
        """Velocity mode (rad/s): stops by itself when commands stop."""
        return self.set_joint_velocity([pan_rate, tilt_rate])

    def move_to(self, pan: float, tilt: float, speed: float | None = None) -> FloatArray:
        """Position mode: ramp to (pan, tilt) within the joint limits at ``speed`` (rad/s)."""
        with self._lock:
            target = self._validated("position", [pan, tilt], 2)
            vmax = self.limits.qd_max
            if speed is not None:
                vmax = np.minimum(self._validated_scalar("move speed", speed), self.limits.qd_max)
            self._check_command_allowed()
            clipped = np.clip(target, self.limits.q_min, self.limits.q_max)
            if np.any(clipped != target):
                self.count("limited_commands")
            self._moving = False
            self.watchdog.disarm()
            self._write_position(clipped, np.broadcast_to(vmax, (2,)).astype(np.float64))
            return clipped

    @abstractmethod
    def _write_position(self, target: FloatArray, speed: FloatArray) -> None: ...


class WheeledBase(MotionDevice):
    """A differential-drive base: (v, omega) commands, encoder ticks and odometry."""

    kind: ClassVar[str] = "wheeled_base"

    def __init__(
        self,
        name: str,
        clock: Clock | None = None,
        watchdog_timeout: float = DEFAULT_WATCHDOG_TIMEOUT_S,
        max_linear: float = 1.0,
        max_angular: float = 1.5,
        max_linear_accel: float = 1.0,
        max_angular_accel: float = 3.0,
    ) -> None:
        super().__init__(name, clock, watchdog_timeout)
        self.max_linear = max_linear
        self.max_angular = max_angular
        #: (m/s^2, rad/s^2); defaults conservative (no KURT2 figure in REFERENCE.md): 1 m/s^2 takes the
        #: base to its 1 m/s limit in 1 s
        self.max_accel = np.array([max_linear_accel, max_angular_accel], dtype=np.float64)
        self._ramp = RampReference(2, self.watchdog.timeout)

    def set_velocity(self, v: float, omega: float) -> tuple[float, float]:
        """Command (v m/s, omega rad/s), scaled by one factor to the limits; returns what was sent."""
        with self._lock:
            cmd = self._validated("base velocity", [v, omega], 2)
            self._check_command_allowed()
            from depthservo.hal.safety import uniform_scale

            s = uniform_scale(cmd, np.array([self.max_linear, self.max_angular]))
            cmd = cmd * s
            now = self.clock.now()
            self._ramp.rest_window_s = self.watchdog.timeout
            prev, dt = self._ramp.reference(now)
            a = uniform_scale(cmd - prev, self.max_accel * max(dt, 0.0))
            if a < 1.0:
                cmd = prev + (cmd - prev) * a
            if s < 1.0 or a < 1.0:
                self.count("limited_commands")
            self._write_velocity(float(cmd[0]), float(cmd[1]))
            self._ramp.sent(cmd, now)
            self._moving = bool(np.any(cmd != 0))
            self.watchdog.kick()
            return float(cmd[0]), float(cmd[1])

    def odometry(self) -> WheelOdometry:
        return self._read_odometry()

    def _halt(self) -> None:
        self._ramp.reset()
        super()._halt()

    def _write_stop(self) -> None:
        self._write_velocity(0.0, 0.0)

    @abstractmethod
    def _write_velocity(self, v: float, omega: float) -> None: ...

    @abstractmethod
    def _read_odometry(self) -> WheelOdometry: ...


class Imu(Device):
    """An inertial unit: ``read()`` drains the samples that arrived since the last call."""

    kind: ClassVar[str] = "imu"

    def read(self) -> list[ImuSample]:
        self.require_active()
        return self._read_samples()

    @abstractmethod
    def _read_samples(self) -> list[ImuSample]: ...


class GroundTruth(ABC):
    """Optional: a simulated or motion-captured device that knows its true pose."""

    @abstractmethod
    def true_pose(self) -> Pose:
        """world_T_device, the true pose (for evaluation only, never for control)."""


DEVICE_KINDS: dict[str, type[Device]] = {
    cls.kind: cls for cls in (DepthCamera, Arm, PanTilt, WheeledBase, Imu)
}
