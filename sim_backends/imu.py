"""Simulated IMU (Xsens MTi-like) at 100 Hz: gyro bias, bias random walk and white noise.

Samples are produced at t0 + k / rate_hz while the world steps and queued until ``read()``.
The true motion comes from the device carrying the IMU (its rig ``mount.parent``): a simulated
wheeled base gives its angular velocity and specific force; on the world (or on a device without
motion information) the IMU is at rest (omega = 0, specific force = +g along the world's up axis).
The mount rotation R (parent_R_imu) is applied (omega_imu = R^T omega, f_imu = R^T f; the lever
arm of the mount is neglected).

Gyro model per axis:  omega_m = omega + b + n,  n ~ N(0, sigma_g^2 rate),  b(t + dt) = b(t) + N(0, q_b^2 dt),
b(0) ~ N(0, sigma_b0^2). Accelerometer: f_m = f + b_a + n_a likewise (constant bias). The defaults
are of the order of a MEMS unit such as the MTi; they are not datasheet values (configure them).
"""

from __future__ import annotations

import math
from collections import deque
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from depthservo.hal.interfaces import GroundTruth, Imu, LifecycleState
from depthservo.hal.rig import DeviceContext
from depthservo.hal.types import FloatArray, ImuSample, Pose
from depthservo.sim_backends.common import SimDevice, SimMount, as_pose, mount_parent
from depthservo.sim_backends.world import SimWorld, world_for

GRAVITY = 9.80665
DEG = math.pi / 180.0


class ImuParams(BaseModel):
    """Parameters of the simulated IMU."""

    model_config = ConfigDict(extra="forbid")

    rate_hz: float = Field(100.0, gt=0, le=1000, description="sample rate (Hz)")
    noise: bool = Field(True, description="noise and biases on; false = true rates")
    gyro_noise_density: float = Field(0.05 * DEG, ge=0, description="gyro white noise (rad/s/sqrt(Hz))")
    gyro_bias_sigma: float = Field(0.3 * DEG, ge=0, description="initial gyro bias, std per axis (rad/s)")
    gyro_bias_walk: float = Field(0.002 * DEG, ge=0, description="gyro bias random walk (rad/s/sqrt(s))")
    accel_noise_density: float = Field(0.002, ge=0, description="accelerometer noise (m/s^2/sqrt(Hz))")
    accel_bias_sigma: float = Field(0.02, ge=0, description="accelerometer bias, std per axis (m/s^2)")
    queue_size: int = Field(2000, gt=0, description="samples kept between reads (older ones are dropped)")


class SimImu(SimDevice, Imu, GroundTruth):
    """Simulated inertial unit (see the module doc)."""

    Params: ClassVar[type[BaseModel]] = ImuParams

    def __init__(
        self,
        name: str,
        world: SimWorld,
        params: ImuParams | None = None,
        parent: SimMount | None = None,
        parent_T_imu: NDArray[np.float64] | None = None,
    ) -> None:
        super().__init__(name, world.clock)
        self.params = params or ImuParams()
        self.world = world
        self.parent = parent
        self.parent_T_imu = as_pose(parent_T_imu)
        self.rng = world.rng(f"imu:{name}")
        pr = self.params
        self.gyro_bias = self.rng.normal(0.0, pr.gyro_bias_sigma, 3) if pr.noise else np.zeros(3)
        self.accel_bias = self.rng.normal(0.0, pr.accel_bias_sigma, 3) if pr.noise else np.zeros(3)
        self._period = 1.0 / pr.rate_hz
        self._next = world.time + self._period
        self._queue: deque[ImuSample] = deque()
        world.attach(self)

    @classmethod
    def build(cls, name: str, params: ImuParams, context: DeviceContext) -> SimImu:
        parent, transform = mount_parent(context, name)
        return cls(name, world_for(context), params, parent, transform)

    # -- hal hooks -----------------------------------------------------------------------------
    def _activate(self) -> None:
        self._queue.clear()

    def _read_samples(self) -> list[ImuSample]:
        self.world.catch_up()
        out = list(self._queue)
        self._queue.clear()
        return out

    # -- truth ---------------------------------------------------------------------------------
    def true_rates(self) -> tuple[FloatArray, FloatArray]:
        """(angular velocity, specific force) of the IMU in its own frame, without errors."""
        r = self.parent_T_imu[:3, :3]
        motion = getattr(self.parent, "true_motion", None)
        if motion is not None:
            w_T_p, omega_p, force_p = motion()
        else:
            w_T_p = self.parent.world_T_mount() if self.parent is not None else np.eye(4)
            omega_p = np.zeros(3)
            force_p = w_T_p[:3, :3].T @ np.array([0.0, 0.0, GRAVITY])
        return r.T @ omega_p, r.T @ force_p

    def world_T_imu(self) -> FloatArray:
        base = self.parent.world_T_mount() if self.parent is not None else np.eye(4)
        return base @ self.parent_T_imu

    def true_pose(self) -> Pose:
        return Pose(self.world_T_imu(), "world", self.name)

    # -- simulation ----------------------------------------------------------------------------
    def sim_step(self, t0: float, t1: float) -> None:
        while self._next <= t1 + 1e-9:
            self._sample(self._next)
            self._next += self._period

    def sim_sync(self) -> None:
        pass

    def _sample(self, t: float) -> None:
        omega, force = self.true_rates()
        pr = self.params
        if pr.noise:
            rate = pr.rate_hz
            self.gyro_bias = self.gyro_bias + pr.gyro_bias_walk * math.sqrt(
                self._period
            ) * self.rng.standard_normal(3)
            omega = (
                omega + self.gyro_bias + pr.gyro_noise_density * math.sqrt(rate) * self.rng.standard_normal(3)
            )
            force = (
                force
                + self.accel_bias
                + pr.accel_noise_density * math.sqrt(rate) * self.rng.standard_normal(3)
            )
        if self.state != LifecycleState.ACTIVE:
            return
        if len(self._queue) >= pr.queue_size:
            self._queue.popleft()
            self.count("dropped_samples")
        self._queue.append(ImuSample(omega, force, t, frame_id=self.name))
