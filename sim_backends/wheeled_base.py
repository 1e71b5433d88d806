"""Simulated KURT2 differential-drive base (seed 004): wheel slip, 100 Hz encoders, odometry.

Kinematics (uos kurt_driver facts: wheel perimeter 0.379 m, axis length 0.28 m, 21950 ticks a
wheel turn, encoder frames every 10 ms)::

    wheel speeds (commanded)   v_l = v - omega L / 2,   v_r = v + omega L / 2
    wheel dynamics             first order, time constant ``time_constant_s``
    ground speeds (with slip)  g_i = (1 - s_i) v_i,   s_i = slip_mean + r_i + turn_slip * f_turn, clipped
                               to [0, 0.5]; r_i ~ N(0, slip_sigma^2) redrawn for each wheel every encoder
                               period, or (slip_correlation_s > 0) a slowly varying Ornstein-Uhlenbeck
                               process with that correlation time and the same spread (floors change);
                               f_turn = |omega L / 2| / (|v| + |omega L / 2|), the share of the wheel
                               speed that turns the body: a skid-steered base (KURT2 has six wheels
                               and chains) slips most when it turns on the spot
    true body motion           v = (g_l + g_r) / 2,   omega = (g_r - g_l) / L   (planar, integrated)
    encoders                   ticks_i = floor(wheel angle_i / (2 pi) * 21950), from the *wheel*
                               rotation (slip makes the odometry drift from the truth)
    odometry                   every 10 ms from the tick deltas: d_i = dticks_i / 21950 * 0.379,
                               ds = (d_l + d_r) / 2, dyaw = (d_r - d_l) / L,
                               x += ds cos(yaw + dyaw / 2), y += ds sin(yaw + dyaw / 2), yaw += dyaw

The body is a box moved kinematically in the pybullet world (a camera mounted on it renders the
corridor); its frame is on the floor between the wheels, x forward, z up. ``true_motion()`` gives
the body's angular velocity and specific force for a simulated IMU. The odometry frame is the
pose the base had when it was built (x forward); ``true_pose()`` is in the world frame.
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np
import pybullet as p
from pydantic import BaseModel, ConfigDict, Field

from depthservo.hal.interfaces import GroundTruth, WheeledBase
from depthservo.hal.kinematics import make_transform
from depthservo.hal.rig import DeviceContext
from depthservo.hal.safety import DEFAULT_WATCHDOG_TIMEOUT_S
from depthservo.hal.types import FloatArray, Pose, WheelOdometry
from depthservo.sim_backends.common import SimDevice
from depthservo.sim_backends.world import SimWorld, world_for

GRAVITY = 9.80665


class Kurt2Params(BaseModel):
    """Parameters of the simulated KURT2 base."""

    model_config = ConfigDict(extra="forbid")

    x: float | None = Field(None, description="start x in the world (m); default: the scene's placement")
    y: float | None = Field(None, description="start y (m)")
    yaw_deg: float | None = Field(None, description="start heading (deg)")
    wheel_perimeter: float = Field(0.379, gt=0, description="wheel perimeter (m)")
    axis_length: float = Field(0.28, gt=0, description="distance between the wheels (m)")
    ticks_per_turn: int = Field(21950, gt=0, description="encoder ticks per wheel turn")
    encoder_period_s: float = Field(0.01, gt=0, description="encoder frame period (s)")
    slip_mean: float = Field(0.01, ge=0, le=0.5, description="mean fraction of wheel speed lost to slip")
    slip_sigma: float = Field(0.01, ge=0, le=0.5, description="random part of the slip (std)")
    slip_correlation_s: float = Field(
        0.0, ge=0, description="correlation time of the random slip (s); 0: redrawn every encoder period"
    )
    turn_slip: float = Field(
        0.0, ge=0, le=0.5, description="extra slip when turning on the spot (skid steering)"
    )
    time_constant_s: float = Field(0.1, ge=0, le=2.0, description="wheel speed dynamics (s)")
    max_linear: float = Field(1.0, gt=0, description="speed limit (m/s)")
    max_angular: float = Field(1.5, gt=0, description="turn rate limit (rad/s)")
    body_size: tuple[float, float, float] = Field((0.40, 0.32, 0.22), description="drawn body (m)")
    visual: bool = Field(True, description="draw the body")


class SimKurt2(SimDevice, WheeledBase, GroundTruth):
    """Simulated KURT2 wheeled base (see the module doc)."""

    Params: ClassVar[type[BaseModel]] = Kurt2Params

    def __init__(
        self,
        name: str,
        world: SimWorld,
        params: Kurt2Params | None = None,
        start: tuple[float, float, float] = (0.0, 0.0, 0.0),
        watchdog_timeout: float = DEFAULT_WATCHDOG_TIMEOUT_S,
    ) -> None:
        self.params = pr = params or Kurt2Params()
        super().__init__(name, world.clock, watchdog_timeout, pr.max_linear, pr.max_angular)
        self.world = world
        self.rng = world.rng(f"base:{name}")
        # true state
        self.x, self.y, self.yaw = (float(v) for v in start)
        self.wheel_speed = np.zeros(2)  # (left, right) m/s at the wheel surface
        self.wheel_cmd = np.zeros(2)
        self.wheel_angle = np.zeros(2)  # rad
        self.slip = np.zeros(2)
        self._slip_random = np.zeros(2)
        self.v_true = 0.0
        self.omega_true = 0.0
        self.accel_forward = 0.0
        # encoders and odometry
        self._next_sample = world.time + pr.encoder_period_s
        self._ticks = (0, 0)
        # the odometry frame is where the base stood when it was built (as a robot at power-on)
        self._odo = WheelOdometry((0, 0), 0.0, 0.0, 0.0, 0.0, 0.0, world.time)
        self._odo_pose = [0.0, 0.0, 0.0]
        if pr.slip_correlation_s > 0:  # the slowly varying slip starts from its stationary spread
            self._slip_random = pr.slip_sigma * self.rng.standard_normal(2)
        self._draw_slip()
        self.body = -1
        if pr.visual:
            sx, sy, sz = pr.body_size
            vis = p.createVisualShape(
                p.GEOM_BOX,
                halfExtents=[sx / 2, sy / 2, sz / 2],
                visualFramePosition=[0.0, 0.0, sz / 2 + 0.02],
                rgbaColor=[0.85, 0.35, 0.1, 1.0],
                physicsClientId=world.client,
            )
            self.body = p.createMultiBody(0.0, -1, vis, physicsClientId=world.client)
            world.scene.register_body(self.body, 0.5)
        self._synced: tuple[float, float, float] | None = None
        world.attach(self)
        self.sim_sync()

    @classmethod
    def build(cls, name: str, params: Kurt2Params, context: DeviceContext) -> SimKurt2:
        world = world_for(context)
        placement = world.scene.placements.get("kurt2")
        x0, y0, yaw0 = 0.0, 0.0, 0.0
        if placement is not None:
            t = placement.world_T_base
            x0, y0, yaw0 = float(t[0, 3]), float(t[1, 3]), math.atan2(t[1, 0], t[0, 0])
        start = (
            params.x if params.x is not None else x0,
            params.y if params.y is not None else y0,
            math.radians(params.yaw_deg) if params.yaw_deg is not None else yaw0,
        )
        return cls(name, world, params, start, context.watchdog_timeout_s)

    # -- hal hooks -----------------------------------------------------------------------------
    def _write_velocity(self, v: float, omega: float) -> None:
        half = self.params.axis_length / 2
        self.wheel_cmd = np.array([v - omega * half, v + omega * half])

    def _read_odometry(self) -> WheelOdometry:
        self.world.catch_up()
        return self._odo

    # -- simulation ----------------------------------------------------------------------------
    def _draw_slip(self) -> None:
        pr = self.params
        noise = self.rng.standard_normal(2)
        if pr.slip_correlation_s > 0:  # exact discretisation of the OU process over one period
            a = math.exp(-pr.encoder_period_s / pr.slip_correlation_s)
            self._slip_random = a * self._slip_random + pr.slip_sigma * math.sqrt(1 - a * a) * noise
        else:
            self._slip_random = pr.slip_sigma * noise
        turn = 0.0
        if pr.turn_slip > 0:
            v = float(np.mean(self.wheel_cmd))
            w = float(abs(self.wheel_cmd[1] - self.wheel_cmd[0]) / 2)
            turn = pr.turn_slip * w / (abs(v) + w) if w > 1e-9 else 0.0
        self.slip = np.clip(pr.slip_mean + self._slip_random + turn, 0.0, 0.5)

    def _integrate(self, dt: float) -> None:
        if dt <= 0:
            return
        pr = self.params
        tau = pr.time_constant_s
        old = self.wheel_speed.copy()
        if tau > 0:
            decay = math.exp(-dt / tau)
            dist = self.wheel_cmd * dt + (old - self.wheel_cmd) * tau * (1 - decay)
            self.wheel_speed = self.wheel_cmd + (old - self.wheel_cmd) * decay
        else:
            dist = self.wheel_cmd * dt
            self.wheel_speed = self.wheel_cmd.copy()
        self.wheel_angle += dist / pr.wheel_perimeter * 2 * math.pi
        ground = (1.0 - self.slip) * dist
        ds = float(ground.sum() / 2)
        dyaw = float((ground[1] - ground[0]) / pr.axis_length)
        mid = self.yaw + dyaw / 2
        self.x += ds * math.cos(mid)
        self.y += ds * math.sin(mid)
        self.yaw = math.atan2(math.sin(self.yaw + dyaw), math.cos(self.yaw + dyaw))
        g = (1.0 - self.slip) * self.wheel_speed
        v_new = float(g.sum() / 2)
        # acceleration of the wheels (slip held: a redrawn slip factor is not an acceleration)
        self.accel_forward = float(((1.0 - self.slip) * (self.wheel_speed - old)).sum() / 2) / dt
        self.v_true = v_new
        self.omega_true = float(g[1] - g[0]) / pr.axis_length

    def _sample_encoders(self, t: float) -> None:
        pr = self.params
        ticks = tuple(math.floor(a / (2 * math.pi) * pr.ticks_per_turn) for a in self.wheel_angle)
        dl, dr = ((ticks[i] - self._ticks[i]) / pr.ticks_per_turn * pr.wheel_perimeter for i in range(2))
        ds = (dl + dr) / 2
        dyaw = (dr - dl) / pr.axis_length
        x, y, yaw = self._odo_pose
        x += ds * math.cos(yaw + dyaw / 2)
        y += ds * math.sin(yaw + dyaw / 2)
        yaw = math.atan2(math.sin(yaw + dyaw), math.cos(yaw + dyaw))
        self._odo_pose = [x, y, yaw]
        self._ticks = (int(ticks[0]), int(ticks[1]))
        period = pr.encoder_period_s
        self._odo = WheelOdometry(self._ticks, x, y, yaw, ds / period, dyaw / period, t)
        self._draw_slip()

    def sim_step(self, t0: float, t1: float) -> None:
        t = t0
        while self._next_sample <= t1 + 1e-9:
            self._integrate(self._next_sample - t)
            t = self._next_sample
            self._sample_encoders(t)
            self._next_sample += self.params.encoder_period_s
        self._integrate(t1 - t)

    def sim_sync(self) -> None:
        if self.body < 0:
            return
        state = (self.x, self.y, self.yaw)
        if state == self._synced:
            return
        p.resetBasePositionAndOrientation(
            self.body,
            [self.x, self.y, 0.0],
            [0.0, 0.0, math.sin(self.yaw / 2), math.cos(self.yaw / 2)],
            physicsClientId=self.world.client,
        )
        self._synced = state

    # -- ground truth / mounts -------------------------------------------------------------------
    def world_T_body(self) -> FloatArray:
        return make_transform((self.x, self.y, 0.0), (0.0, 0.0, self.yaw))

    def world_T_mount(self) -> FloatArray:
        return self.world_T_body()

    def sim_bodies(self) -> list[int]:
        return [self.body] if self.body >= 0 else []

    def true_pose(self) -> Pose:
        return Pose(self.world_T_body(), "world", self.name)

    def true_motion(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(world_T_body, angular velocity in the body frame, specific force in the body frame)."""
        omega = np.array([0.0, 0.0, self.omega_true])
        force = np.array([self.accel_forward, self.v_true * self.omega_true, GRAVITY])
        return self.world_T_body(), omega, force

    def teleport(self, x: float, y: float, yaw: float) -> None:
        """Sim-only: put the base at (x, y, yaw) in the world, at rest (the odometry is not reset)."""
        with self._lock:
            self.stop()
            self.x, self.y, self.yaw = float(x), float(y), float(yaw)
            self.wheel_speed[:] = 0.0
            self.v_true = self.omega_true = self.accel_forward = 0.0
