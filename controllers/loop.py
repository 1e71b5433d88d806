"""The one servo loop: a sensor, a pure law, an actuator, a clock and a stop policy.

Data flow of one iteration (design card): ``sensor.read()`` -> ``law.step(measurement, reference)``
-> ``actuator.apply(output)`` (a camera twist to an arm through its camera mount, Jacobian and
damped inverse; joint rates to a pan-tilt or an arm; the device's safety layer applies the limits)
-> backend. Time comes from the clock: ``clock.sleep_until`` steps the simulator in lockstep, or
waits in real time on hardware. The loop ends when the :class:`~depthservo.controllers.task.
ConvergenceMonitor` says so, when a budget runs out, or on a device error; the actuator is
stopped in every case and every step is recorded.

The same loop serves arms (camera-frame laws: dense, two-phase, IBVS) and pan-tilt units (joint
laws: PBVS); :mod:`depthservo.controllers.service` serves any of them over Zenoh.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Generic, Protocol, TypeVar

import numpy as np

from depthservo.controllers.base import CameraJointsView, Law, LawOutput, scalar_info
from depthservo.controllers.task import ConvergenceMonitor, StopPolicy, StopReason
from depthservo.hal.clock import Clock
from depthservo.hal.errors import DepthServoError
from depthservo.hal.interfaces import Arm, DepthCamera, JointVelocityDevice
from depthservo.hal.kinematics import so3_log
from depthservo.hal.types import DepthFrame, FloatArray, Frame, Twist

log = logging.getLogger(__name__)

M = TypeVar("M")
M_co = TypeVar("M_co", covariant=True)


class Sensor(Protocol[M_co]):
    """Where a loop's measurements come from (a camera, a camera on a pan-tilt, ...)."""

    @property
    def rate_hz(self) -> float: ...

    def read(self) -> M_co: ...


class Actuator(Protocol):
    """Where a loop's commands go. ``apply`` returns the joint velocities actually sent."""

    def apply(self, out: LawOutput) -> FloatArray: ...

    def stop(self) -> None: ...


@dataclass
class CameraSensor:
    """Frames of a depth camera (the measurement of the dense, two-phase and IBVS laws)."""

    camera: DepthCamera
    timeout_s: float = 1.0

    @property
    def rate_hz(self) -> float:
        return self.camera.rate_hz

    def read(self) -> DepthFrame:
        return self.camera.read(timeout=self.timeout_s)


@dataclass
class CameraJointsSensor:
    """A camera carried by a joint device (a pan-tilt unit, an arm): the frame plus the joints read
    around it (the measurement of joint-space laws, with latency compensation)."""

    camera: DepthCamera
    unit: JointVelocityDevice
    timeout_s: float = 1.0

    @property
    def rate_hz(self) -> float:
        return self.camera.rate_hz

    def read(self) -> CameraJointsView:
        q_frame = np.asarray(self.unit.joint_state().position, dtype=np.float64)
        frame = self.camera.read(timeout=self.timeout_s)
        q = np.asarray(self.unit.joint_state().position, dtype=np.float64)
        return CameraJointsView(frame, q_frame, q)


@dataclass
class ArmTwistActuator:
    """Camera-frame twists to an arm (``Arm.set_twist``: camera mount, Jacobian, limits)."""

    arm: Arm

    def apply(self, out: LawOutput) -> FloatArray:
        twist = out.twist if out.twist is not None else Twist.zero(Frame.CAMERA)
        if not out.moving:
            self.arm.stop()
            return np.zeros(self.arm.limits.dof)
        if out.joint_velocity is not None and out.twist is None:
            return self.arm.set_joint_velocity(out.joint_velocity)
        return self.arm.set_twist(twist)

    def stop(self) -> None:
        self.arm.stop()


@dataclass
class JointRateActuator:
    """Joint rates to a joint-velocity device (a pan-tilt unit, or an arm in joint space)."""

    device: JointVelocityDevice

    def apply(self, out: LawOutput) -> FloatArray:
        if not out.moving or out.joint_velocity is None:
            self.device.stop()
            return np.zeros(self.device.limits.dof)
        return self.device.set_joint_velocity(out.joint_velocity)

    def stop(self) -> None:
        self.device.stop()


@dataclass
class StepRecord:
    """One iteration as recorded (scalars only; images go to observers)."""

    iteration: int
    time_s: float
    status: str
    residual: float
    inlier_fraction: float
    valid_fraction: float
    error_norm: float
    twist: list[float]
    joint_velocity: list[float]
    converged: bool = False
    law_ms: float = math.nan
    translation_error_m: float = math.nan
    rotation_error_deg: float = math.nan
    translation_error_xyz_m: list[float] = field(default_factory=list)
    rotation_error_thetau_deg: list[float] = field(default_factory=list)
    info: dict[str, float] = field(default_factory=dict)


@dataclass
class RunResult:
    """How a run ended and what happened on the way."""

    reason: StopReason
    detail: str
    iterations: int
    sim_time_s: float
    wall_time_s: float
    records: list[StepRecord]

    @property
    def converged(self) -> bool:
        return self.reason == StopReason.CONVERGED

    @property
    def last(self) -> StepRecord | None:
        return self.records[-1] if self.records else None

    @property
    def first(self) -> StepRecord | None:
        return self.records[0] if self.records else None


#: Ground truth for records: the pose of the current camera in the goal camera frame, c*_T_c.
PoseErrorFn = Callable[[], FloatArray]


class StepObserver(Protocol):
    """Called after every step with its record, the law's output and the measurement."""

    def __call__(self, record: StepRecord, out: LawOutput, measurement: Any) -> None: ...


def pose_error_fields(record: StepRecord, goal_T_current: FloatArray) -> None:
    """Fill the ground-truth error fields of ``record`` from c*_T_c."""
    t_err = goal_T_current[:3, 3]
    thetau = so3_log(goal_T_current[:3, :3])
    record.translation_error_xyz_m = t_err.tolist()
    record.rotation_error_thetau_deg = np.degrees(thetau).tolist()
    record.translation_error_m = float(np.linalg.norm(t_err))
    record.rotation_error_deg = math.degrees(float(np.linalg.norm(thetau)))


class ServoLoop(Generic[M]):
    """Run a law from a sensor to an actuator until the stop policy ends it (see the module doc)."""

    def __init__(
        self,
        law: Law[M, Any],
        sensor: Sensor[M],
        actuator: Actuator,
        clock: Clock,
        policy: StopPolicy | None = None,
        period_s: float | None = None,
        pose_error: PoseErrorFn | None = None,
        observers: list[StepObserver] | None = None,
    ) -> None:
        self.law = law
        self.sensor = sensor
        self.actuator = actuator
        self.clock = clock
        self.policy = policy or StopPolicy()
        self.period_s = period_s if period_s is not None else 1.0 / sensor.rate_hz
        self.pose_error = pose_error
        self.observers = list(observers or [])
        self.monitor = ConvergenceMonitor(self.policy)
        self.last_law_ms = math.nan

    def step(self, reference: Any) -> tuple[LawOutput, M, FloatArray]:
        """One iteration: read, run the law, command (or stop when the law holds).

        Device errors propagate (the caller decides: :meth:`run` stops, a controller service
        holds and retries). Returns the law's output, the measurement and the joint rates sent.
        """
        measurement = self.sensor.read()
        tic = time.perf_counter()
        out = self.law.step(measurement, reference)
        self.last_law_ms = (time.perf_counter() - tic) * 1e3
        return out, measurement, self.actuator.apply(out)

    def record(self, iteration: int, t: float, out: LawOutput, qd: FloatArray) -> StepRecord:
        if out.twist is not None:
            v = out.twist.vector.tolist()
        else:
            v = []
        rec = StepRecord(
            iteration=iteration,
            time_s=t,
            status=out.status.value,
            residual=float(out.residual),
            inlier_fraction=float(out.inlier_fraction),
            valid_fraction=float(out.valid_fraction),
            error_norm=float(out.error_norm),
            twist=v,
            joint_velocity=np.asarray(qd, dtype=np.float64).tolist(),
            converged=self.monitor.converged,
            law_ms=self.last_law_ms,
            info=scalar_info(out.info),
        )
        if self.pose_error is not None:
            pose_error_fields(rec, self.pose_error())
        return rec

    def run(self, reference: Any, stop: Callable[[], bool] | None = None) -> RunResult:
        """Servo to ``reference``; ``stop()`` returning True cancels the run (checked every step)."""
        p = self.policy
        records: list[StepRecord] = []
        wall0, t0 = time.perf_counter(), self.clock.now()
        reason, detail = StopReason.MAX_ITERATIONS, f"{p.max_iterations} iterations"
        self.monitor.reset()
        t_next = t0
        try:
            for it in range(p.max_iterations):
                out, measurement, qd = self.step(reference)
                decision = self.monitor.update(out)
                rec = self.record(it, self.clock.now() - t0, out, qd)
                records.append(rec)
                for observer in self.observers:
                    observer(rec, out, measurement)
                if decision is not None:
                    reason, detail = decision, self.monitor.detail
                    break
                if self.clock.now() - t0 >= p.time_budget_s:
                    reason = StopReason.DURATION if not p.stop_on_convergence else StopReason.TIME_BUDGET
                    detail = f"{p.time_budget_s:g} s"
                    break
                if stop is not None and stop():
                    reason, detail = StopReason.CANCELLED, "stopped by the caller"
                    break
                t_next += self.period_s
                if self.clock.now() > t_next:  # an overrun (wall time): do not try to catch up
                    t_next = self.clock.now()
                self.clock.sleep_until(t_next)
        except DepthServoError as exc:
            reason, detail = StopReason.DEVICE_ERROR, str(exc)
            log.error("servo loop stopped: %s", exc)
        finally:
            self.actuator.stop()
        return RunResult(
            reason=reason,
            detail=detail,
            iterations=len(records),
            sim_time_s=self.clock.now() - t0,
            wall_time_s=time.perf_counter() - wall0,
            records=records,
        )
