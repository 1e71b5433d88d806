"""The navigation system of the paper: inputs, per-frame features, and the fused filter.

Chen, Chai & Roth (J. Intell. Robot. Syst. 2015), section 3.2: "In the system prediction model,
robot heading is estimated with IMU [...]. Based on the moved distance calculated from wheel
mounted encoders, robot position is further predicted. In the measurement update model, VG is
used to update robot yaw, and ICP is used to update robot position."

Data flow (all lockstep-safe, no I/O here):

* :class:`InputSync` turns the IMU samples (100 Hz) and the wheel odometry (100 Hz) into
  prediction steps ``(t, dt, d, body rates)``: one per IMU sample, with the encoder distance over
  the same interval interpolated from the odometry poses (the two streams need not be aligned:
  over Zenoh they are not). The gyro bias is estimated while the robot stands still at the start
  (``standstill_s``); the bias-corrected gyro is integrated into the IMU heading that the
  paper's reference-direction switch uses.
* :class:`FrameProcessor` computes, once per depth frame, what the filters may use: the paper's
  vanishing-point DVG, the normals-based Manhattan DVG and the KISS-ICP registration.
* :class:`PaperNavigator` is the 8-state UKF of :mod:`.nav_ukf` fed by them: a heading source
  (``vp``, ``normals`` or none), ICP positions gated by Algorithm 3, and the roll = pitch = 0
  constraints at every frame. Without an IMU the encoders' turn rate stands in for the gyro.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from depthservo.estimation.dvg import ManhattanHeading
from depthservo.estimation.heading import (
    DvgStatus,
    HeadingObservation,
    ReferenceDirection,
    ReferenceMode,
    wrap,
)
from depthservo.estimation.icp_odometry import IcpOdometry, IcpStep
from depthservo.estimation.nav_ukf import IcpGate, PaperUkf, PaperUkfNoise
from depthservo.estimation.vp_gyro import VanishingPointDvg, VpDvgResult, VpDvgSettings
from depthservo.hal.kinematics import make_transform
from depthservo.hal.types import DepthFrame, FloatArray, ImuSample, WheelOdometry

log = logging.getLogger(__name__)
HeadingSource = Literal["vp", "normals", "none"]


class ManhattanSettings(BaseModel):
    """The normals-based Manhattan DVG (:class:`~depthservo.estimation.dvg.ManhattanHeading`)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    radius: int = Field(2, ge=1, description="pixel offset of the normal differences")
    step: int = Field(2, ge=1, description="keep every step-th normal")
    inlier_deg: float = Field(12.0, gt=0, lt=45, description="normal-to-axis window (deg)")
    min_support: int = Field(30, ge=3, description="normals needed for an axis")
    sigma_floor_deg: float = Field(0.5, gt=0, description="smallest heading sigma (deg)")
    max_normals: int = Field(4000, ge=100, description="random subset of normals that vote")


class IcpSettings(BaseModel):
    """KISS-ICP registration and the ICP position update."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    max_range: float = Field(4.0, gt=0, description="points farther are dropped (m)")
    voxel_size: float | None = Field(None, gt=0, description="KISS-ICP voxel (m); default max_range / 100")
    subsample: int | None = Field(None, ge=1, description="pixel decimation; default width / 160")
    max_iterations: int = Field(
        10, ge=1, description="KISS-ICP iterations a registration (a corridor never converges along itself)"
    )
    odometry_guess: bool = Field(True, description="start each alignment at the encoder + gyro motion")
    max_points_per_voxel: int = Field(5, ge=1, description="KISS-ICP local map density")
    sigma_m: float = Field(0.01, gt=0, description="1-sigma of an ICP position update (m)")
    gate_sigma: float = Field(2.0, gt=0, description="Algorithm 3: reject beyond this many sigma")
    gate_floor_m: float = Field(0.01, gt=0, description="smallest gate sigma (m)")


class NavigatorSettings(BaseModel):
    """Everything the navigator needs besides the sensor data and the mounts. ``heading`` and
    ``use_icp`` choose the variant a navigator service runs; the experiment runs every variant."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    heading: HeadingSource = Field("vp", description="heading source: vp (the paper's DVG), normals, none")
    use_icp: bool = Field(True, description="ICP position updates (gated by Algorithm 3)")
    ukf: PaperUkfNoise = Field(default_factory=PaperUkfNoise)
    vp: VpDvgSettings = Field(default_factory=VpDvgSettings)
    normals: ManhattanSettings = Field(default_factory=ManhattanSettings)
    icp: IcpSettings = Field(default_factory=IcpSettings)
    reference: ReferenceMode = Field(ReferenceMode.IMU, description="DVG reference switch: imu or prediction")
    heading_gate_deg: float = Field(5.0, gt=0, description="DVG yaw within max(this, 3 sigma) of the filter")
    constraints: bool = Field(True, description="roll = pitch = 0 pseudo-measurements at every frame")
    standstill_s: float = Field(2.0, ge=0, description="gyro bias from the first seconds at rest")


# -- inputs -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MotionStep:
    """One prediction step: over (t - dt, t] the encoders moved ``d`` m and turned ``dyaw_odo`` rad,
    the IMU measured ``rates`` (rad/s, base frame; None without an IMU)."""

    t: float
    dt: float
    d: float
    dyaw_odo: float
    rates: FloatArray | None


class OdometryTrack:
    """Cumulative forward distance and heading of the wheel odometry, interpolated in time."""

    def __init__(self) -> None:
        self.times: list[float] = []
        self.s: list[float] = []
        self.yaw: list[float] = []
        self._last: WheelOdometry | None = None
        self._unwrapped = 0.0

    def add(self, odo: WheelOdometry) -> None:
        last = self._last
        if last is not None and odo.timestamp <= last.timestamp:
            return
        if last is None:
            self.times.append(odo.timestamp)
            self.s.append(0.0)
            self.yaw.append(0.0)
            self._unwrapped = odo.yaw
        else:
            dyaw = wrap(odo.yaw - last.yaw)
            mid = last.yaw + dyaw / 2
            ds = (odo.x - last.x) * math.cos(mid) + (odo.y - last.y) * math.sin(mid)
            self.times.append(odo.timestamp)
            self.s.append(self.s[-1] + ds)
            self.yaw.append(self.yaw[-1] + dyaw)
        self._last = odo
        if len(self.times) > 4096:  # keep a short history
            del self.times[:2048], self.s[:2048], self.yaw[:2048]

    @property
    def started(self) -> bool:
        return bool(self.times)

    def at(self, t: float) -> tuple[float, float]:
        """(distance, heading change) since the first sample at time t (held beyond the ends)."""
        return float(np.interp(t, self.times, self.s)), float(np.interp(t, self.times, self.yaw))


class InputSync:
    """IMU samples + odometry -> :class:`MotionStep` (module doc). ``b_R_imu``: IMU mount rotation."""

    def __init__(self, b_R_imu: FloatArray | None = None, standstill_s: float = 2.0) -> None:
        self.b_R_imu = np.eye(3) if b_R_imu is None else np.asarray(b_R_imu, dtype=np.float64)[:3, :3]
        self.standstill_s = standstill_s
        self.odometry = OdometryTrack()
        self.t0: float | None = None
        self._t: float | None = None
        self._still: list[FloatArray] = []
        self.bias: FloatArray | None = None  # gyro bias (base frame) from the standstill
        self.bias_sigma: float | None = None
        self.imu_heading = 0.0
        self.have_imu = False
        self.last_odometry: WheelOdometry | None = None
        self._motion = [0.0, 0.0]  # encoder distance and (gyro or encoder) turn since take_motion()
        self._used = (0.0, 0.0)  # odometry distance and turn already handed out in steps

    @property
    def calibrated(self) -> bool:
        return self.bias is not None

    def start(self, t: float) -> None:
        self.t0 = self._t = t

    def add_odometry(self, odo: WheelOdometry) -> None:
        self.odometry.add(odo)
        self.last_odometry = odo

    def add_imu(self, samples: list[ImuSample]) -> list[MotionStep]:
        """Prediction steps for these samples (time-ordered; samples before the last are dropped)."""
        out: list[MotionStep] = []
        for sample in samples:
            t = sample.timestamp
            if self._t is None:
                self.start(t)
                continue
            if t <= self._t:
                continue
            self.have_imu = True
            rates = self.b_R_imu @ np.asarray(sample.angular_velocity, dtype=np.float64)
            out.append(self._step(t, rates))
        return out

    def advance(self, t: float) -> list[MotionStep]:
        """A step to time t without IMU data (an IMU-less rig): the encoders only."""
        if self._t is None:
            self.start(t)
            return []
        if t <= self._t:
            return []
        return [self._step(t, None)]

    def _step(self, t: float, rates: FloatArray | None) -> MotionStep:
        assert self._t is not None and self.t0 is not None
        dt = t - self._t
        if self.odometry.started:  # what the odometry says now minus what earlier steps consumed:
            s1, y1 = self.odometry.at(t)  # a sample that arrives late moves into the next step
            d, dyaw = s1 - self._used[0], y1 - self._used[1]
            self._used = (s1, y1)
        else:
            d, dyaw = 0.0, 0.0
        self._t = t
        turn = dyaw
        if rates is not None:
            if self.bias is None:
                if t - self.t0 <= self.standstill_s:
                    self._still.append(rates)
                else:
                    self._calibrate(dt)
            if self.bias is not None:
                turn = float(rates[2] - self.bias[2]) * dt
                self.imu_heading += turn
        elif self.bias is None and t - self.t0 > self.standstill_s:
            self.bias, self.bias_sigma = np.zeros(3), 0.0
        self._motion[0] += d
        self._motion[1] += turn
        return MotionStep(t, dt, d, dyaw, rates)

    def take_motion(self) -> tuple[float, float]:
        """(distance, turn) of the base since the previous call: encoders and bias-corrected gyro."""
        out = (self._motion[0], self._motion[1])
        self._motion = [0.0, 0.0]
        return out

    def _calibrate(self, dt: float) -> None:
        if self._still:
            samples = np.array(self._still)
            self.bias = samples.mean(axis=0)
            spread = float(np.mean(samples.std(axis=0)))
            self.bias_sigma = spread / math.sqrt(len(samples))
        else:
            self.bias, self.bias_sigma = np.zeros(3), None
        log.info("gyro bias from %d samples at rest: %s rad/s", len(self._still), np.round(self.bias, 6))


# -- per-frame features ---------------------------------------------------------------------------


@dataclass(frozen=True)
class FrameFeatures:
    """What one depth frame gives the filters (each part None when not computed)."""

    timestamp: float
    sequence: int
    vp: VpDvgResult | None = None
    normals: HeadingObservation | None = None
    icp: IcpStep | None = None
    icp_ms: float = math.nan

    def heading(self, source: HeadingSource) -> HeadingObservation | None:
        if source == "vp":
            return self.vp.observation() if self.vp is not None else None
        if source == "normals":
            return self.normals
        return None


class FrameProcessor:
    """Runs the DVGs and ICP once per frame for every filter that uses them."""

    def __init__(
        self,
        b_T_c: FloatArray,
        settings: NavigatorSettings,
        vp: bool = True,
        normals: bool = False,
        icp: bool = True,
    ) -> None:
        self.b_T_c = np.asarray(b_T_c, dtype=np.float64)
        self.settings = settings
        s = settings
        self.vp = VanishingPointDvg(self.b_T_c, s.vp) if vp else None
        m = s.normals
        self.normals = (
            ManhattanHeading(
                self.b_T_c[:3, :3],
                m.radius,
                step=m.step,
                inlier_deg=m.inlier_deg,
                min_support=m.min_support,
                sigma_floor_deg=m.sigma_floor_deg,
                max_normals=m.max_normals,
            )
            if normals
            else None
        )
        self.use_icp = icp
        self.icp: IcpOdometry | None = None
        self._guess = [0.0, 0.0]

    def process(self, frame: DepthFrame, motion: tuple[float, float] | None = None) -> FrameFeatures:
        """The features of ``frame``; ``motion`` = (distance, turn) of the base since the previous
        frame (from :meth:`InputSync.take_motion`), the initial guess of the ICP alignment."""
        import time

        if motion is not None:
            self._guess[0] += motion[0]
            self._guess[1] += motion[1]
        vp = self.vp.update(frame) if self.vp is not None else None
        normals = self.normals.update(frame) if self.normals is not None else None
        step, ms = None, math.nan
        if self.use_icp:
            if self.icp is None:
                c = self.settings.icp
                sub = c.subsample if c.subsample is not None else max(1, frame.intrinsics.width // 160)
                self.icp = IcpOdometry(
                    c.max_range,
                    voxel_size=c.voxel_size,
                    subsample=sub,
                    max_iterations=c.max_iterations,
                    max_points_per_voxel=c.max_points_per_voxel,
                )
            guess = None
            if motion is not None and self.settings.icp.odometry_guess:
                d, turn = self._guess
                b = make_transform((d * math.cos(turn / 2), d * math.sin(turn / 2), 0.0), (0.0, 0.0, turn))
                guess = np.linalg.inv(self.b_T_c) @ b @ self.b_T_c
            tic = time.perf_counter()
            step = self.icp.register(frame, guess)
            ms = (time.perf_counter() - tic) * 1e3
            if step is not None:
                self._guess = [0.0, 0.0]
        return FrameFeatures(frame.timestamp, frame.sequence, vp, normals, step, ms)


# -- the filter -----------------------------------------------------------------------------------


@dataclass
class FrameOutcome:
    """What a filter did with a frame (for records and figures)."""

    heading_status: str = "none"  # found / too_few_planes / rejected / gated / used
    heading_abs: float = math.nan
    icp: str = "none"  # none / accepted / rejected


@dataclass
class NavigatorCounters:
    dvg_used: int = 0
    dvg_gated: int = 0
    icp_accepted: int = 0
    icp_rejected: int = 0
    steps: int = 0
    frames: int = 0
    extra: dict[str, int] = field(default_factory=dict)


class PaperNavigator:
    """The paper's fused filter (module doc). ``heading``: which DVG updates the yaw; ``icp``:
    whether ICP positions update it. Starts at the origin of the navigation frame, heading 0."""

    def __init__(
        self,
        settings: NavigatorSettings,
        b_T_c: FloatArray,
        heading: HeadingSource = "vp",
        icp: bool = True,
        bias0: FloatArray | None = None,
        bias_sigma0: float | None = None,
        pose0: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        self.settings = settings
        self.b_T_c = np.asarray(b_T_c, dtype=np.float64)
        self.heading_source: HeadingSource = heading
        self.use_icp = icp
        x0 = np.array([pose0[0], pose0[1], 0.0, 0.0, pose0[2]])
        sigma0 = None if bias_sigma0 is None else max(bias_sigma0, 1e-5)
        self.ukf = PaperUkf(settings.ukf, x0=x0, bias0=bias0, bias_sigma0=sigma0)
        self.reference = ReferenceDirection(settings.reference)
        self.gate = IcpGate(settings.icp.gate_sigma, settings.icp.gate_floor_m)
        self.counters = NavigatorCounters()
        self._have_odometry = False

    # -- state -------------------------------------------------------------------------------------
    def pose(self) -> tuple[float, float, float]:
        x = self.ukf.x
        return float(x[0]), float(x[1]), float(x[4])

    # -- inputs ------------------------------------------------------------------------------------
    def predict(self, step: MotionStep) -> None:
        rates = step.rates
        if rates is None:  # no IMU: the encoders' turn rate stands in for the gyro
            rates = np.array([0.0, 0.0, step.dyaw_odo / step.dt]) + self.ukf.x[5:]
        self._have_odometry = self._have_odometry or step.d != 0.0
        yaw = self.ukf.yaw
        q = self.ukf.process_noise(step.dt, step.d)
        self.ukf.predict(step.dt, step.d, rates)
        self.gate.propagate(step.d, yaw, q[:2, :2], float(q[4, 4]))
        self.counters.steps += 1

    def on_frame(self, features: FrameFeatures, imu_heading: float) -> FrameOutcome:
        """Measurement updates of one frame: constraints, DVG yaw, ICP position."""
        out = FrameOutcome()
        self.counters.frames += 1
        if self.settings.constraints:
            self.ukf.update_level()
        obs = features.heading(self.heading_source)
        if obs is not None:
            out.heading_status = obs.status.value
            if obs.status is DvgStatus.FOUND:
                self._heading(obs, imu_heading, out)
        if self.use_icp and features.icp is not None:
            self._icp(features.icp, out)
        return out

    def _heading(self, obs: HeadingObservation, imu_heading: float, out: FrameOutcome) -> None:
        yaw = self.ukf.yaw
        z = self.reference.absolute(obs.yaw_rel, yaw, imu_heading)
        out.heading_abs = z
        innovation = abs(wrap(z - yaw))
        sigma = math.hypot(self.ukf.heading_sigma(), obs.sigma)
        gate = min(math.radians(30.0), max(math.radians(self.settings.heading_gate_deg), 3.0 * sigma))
        if innovation > gate:
            self.counters.dvg_gated += 1
            out.heading_status = "gated"
            return
        self.ukf.update_heading(z, obs.sigma)
        self.reference.confirm(z, imu_heading)
        self.counters.dvg_used += 1
        out.heading_status = "used"

    def _icp(self, step: IcpStep, out: FrameOutcome) -> None:
        if self.gate.start is not None:
            t_b = step.base_motion(self.b_T_c)[:2, 3]
            c, s = math.cos(self.gate.start_yaw), math.sin(self.gate.start_yaw)
            delta = np.array([c * t_b[0] - s * t_b[1], s * t_b[0] + c * t_b[1]])
            if not self._have_odometry or self.gate.accepts(delta):
                self.ukf.update_position(self.gate.start + delta, self.settings.icp.sigma_m)
                self.counters.icp_accepted += 1
                out.icp = "accepted"
            else:
                self.counters.icp_rejected += 1
                out.icp = "rejected"
        self.gate.restart(self.ukf.position, self.ukf.yaw)
