"""Planar navigation UKF (seed 004 section 3.2): wheel odometry, IMU rate, DVG heading and ICP.

State x = (x, y, yaw, v, omega, b_g): position in the odometry/world frame (m), heading (rad),
forward speed (m/s), turn rate (rad/s), gyro z bias (rad/s). Process model (unicycle, dt)::

    x' = x + v dt cos(yaw + omega dt / 2),  y' = y + v dt sin(yaw + omega dt / 2),
    yaw' = yaw + omega dt,  v' = v,  omega' = omega,  b' = b     (+ white accelerations / bias walk)

Measurements (each with its own full R matrix, as filterpy needs one of the measurement's size):

    wheel odometry   z = (v, omega)         (slip: the wheels overestimate the ground speed)
    IMU gyro         z = omega + b_g
    DVG heading      z = yaw                (absolute w.r.t. the first frame's Manhattan frame; the
                                             residual is wrapped to (-pi, pi])
    ICP motion       z = (ds, dyaw) / T     relative motion over the frame interval T expressed as
                                             mean body velocities (v, omega)

Angles: ``residual_x`` / ``x_mean_fn`` / ``state_add`` wrap the yaw and average it on the circle.
filterpy's update reuses the sigma points of the last predict; they are redrawn from (x, P) before
each update so that several updates after one predict are consistent. P is symmetrised and its
eigenvalues floored after every step (filterpy does not guard it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

from depthservo.hal.errors import ValidationError
from depthservo.hal.types import FloatArray

X, Y, YAW, V, OMEGA, BIAS = range(6)


def wrap(a: float | FloatArray) -> float | FloatArray:
    """Angle(s) to (-pi, pi]."""
    return np.arctan2(np.sin(a), np.cos(a))


def _residual_x(a: FloatArray, b: FloatArray) -> FloatArray:
    d = np.subtract(a, b)
    d[YAW] = wrap(d[YAW])
    return d


def _state_add(a: FloatArray, b: FloatArray) -> FloatArray:
    s = np.add(a, b)
    s[YAW] = wrap(s[YAW])
    return s


def _x_mean(sigmas: FloatArray, wm: FloatArray) -> FloatArray:
    x = np.dot(wm, sigmas)
    x[YAW] = math.atan2(float(np.dot(wm, np.sin(sigmas[:, YAW]))), float(np.dot(wm, np.cos(sigmas[:, YAW]))))
    return x


def _angle_mean(sigmas: FloatArray, wm: FloatArray) -> FloatArray:
    return np.array(
        [math.atan2(float(np.dot(wm, np.sin(sigmas[:, 0]))), float(np.dot(wm, np.cos(sigmas[:, 0]))))]
    )


def _angle_residual(a: FloatArray, b: FloatArray) -> FloatArray:
    return np.atleast_1d(wrap(np.subtract(a, b)))


@dataclass
class UkfNoise:
    """Noise figures (1 sigma). Process: accelerations / bias walk; measurements per sensor."""

    accel: float = 0.5  # m/s^2
    angular_accel: float = 1.0  # rad/s^2
    bias_walk: float = 1e-4  # rad/s/sqrt(s)
    wheel_v: float = 0.03  # m/s
    wheel_omega: float = 0.05  # rad/s
    gyro: float = 0.01  # rad/s
    icp_v: float = 0.05  # m/s
    icp_omega: float = 0.05  # rad/s
    initial_bias: float = 0.01  # rad/s


class NavigationUkf:
    """The planar UKF of the module doc (filterpy ``UnscentedKalmanFilter`` inside)."""

    def __init__(
        self,
        x0: tuple[float, float, float] = (0.0, 0.0, 0.0),
        noise: UkfNoise | None = None,
        alpha: float = 0.1,
        beta: float = 2.0,
        kappa: float = 0.0,
    ) -> None:
        self.noise = noise or UkfNoise()
        points = MerweScaledSigmaPoints(6, alpha=alpha, beta=beta, kappa=kappa, subtract=_residual_x)
        self.kf = UnscentedKalmanFilter(
            dim_x=6,
            dim_z=1,
            dt=0.01,
            hx=lambda s: s[:1],
            fx=self._fx,
            points=points,
            x_mean_fn=_x_mean,
            residual_x=_residual_x,
            state_add=_state_add,
        )
        self.kf.x = np.array([x0[0], x0[1], x0[2], 0.0, 0.0, 0.0])
        self.kf.P = np.diag([1e-4, 1e-4, 1e-4, 0.01, 0.01, self.noise.initial_bias**2])
        self.time: float | None = None

    # -- model -----------------------------------------------------------------------------------
    @staticmethod
    def _fx(s: FloatArray, dt: float) -> FloatArray:
        out = s.copy()
        mid = s[YAW] + s[OMEGA] * dt / 2
        out[X] += s[V] * dt * math.cos(mid)
        out[Y] += s[V] * dt * math.sin(mid)
        out[YAW] = wrap(s[YAW] + s[OMEGA] * dt)
        return out

    def _q(self, dt: float) -> FloatArray:
        n = self.noise
        q = np.zeros((6, 6))
        # white acceleration on v (and position through it): discrete Wiener process
        qa = n.accel**2
        q[V, V] = qa * dt
        qw = n.angular_accel**2
        q[OMEGA, OMEGA] = qw * dt
        q[YAW, YAW] = qw * dt**3 / 3
        q[YAW, OMEGA] = q[OMEGA, YAW] = qw * dt**2 / 2
        q[X, X] = q[Y, Y] = qa * dt**3 / 3 + 1e-8 * dt
        q[BIAS, BIAS] = n.bias_walk**2 * dt
        return q

    def _guard(self) -> None:
        p = (self.kf.P + self.kf.P.T) / 2
        w, u = np.linalg.eigh(p)
        self.kf.P = (u * np.maximum(w, 1e-12)) @ u.T

    # -- steps -----------------------------------------------------------------------------------
    @property
    def x(self) -> FloatArray:
        return self.kf.x

    @property
    def P(self) -> FloatArray:
        return self.kf.P

    @property
    def yaw(self) -> float:
        return float(self.kf.x[YAW])

    def predict_to(self, t: float) -> None:
        """Propagate the state to time t (no-op for t <= current time; the first call sets it)."""
        if not math.isfinite(t):
            raise ValidationError("NavigationUkf", "t", "must be finite")
        if self.time is None:
            self.time = t
            return
        dt = t - self.time
        if dt <= 0:
            return
        self.kf.Q = self._q(dt)
        self.kf.predict(dt=dt)
        self.time = t
        self._guard()

    def _update(self, z: FloatArray, r: FloatArray, hx, angle: bool = False) -> None:  # type: ignore[no-untyped-def]
        z = np.atleast_1d(np.asarray(z, dtype=np.float64))
        if not np.all(np.isfinite(z)):
            raise ValidationError("NavigationUkf", "z", "must be finite")
        kf = self.kf
        kf.sigmas_f = kf.points_fn.sigma_points(kf.x, kf.P)
        saved = kf.residual_z, kf.z_mean
        if angle:
            kf.residual_z, kf.z_mean = _angle_residual, _angle_mean
        else:
            kf.residual_z, kf.z_mean = np.subtract, None
        try:
            kf.update(z, R=np.atleast_2d(r), hx=hx)
        finally:
            kf.residual_z, kf.z_mean = saved
        kf.x[YAW] = wrap(kf.x[YAW])
        self._guard()

    def update_wheel(self, v: float, omega: float, t: float | None = None) -> None:
        """Wheel odometry body velocities (m/s, rad/s)."""
        if t is not None:
            self.predict_to(t)
        n = self.noise
        self._update(np.array([v, omega]), np.diag([n.wheel_v**2, n.wheel_omega**2]), lambda s: s[[V, OMEGA]])

    def update_gyro(self, rate_z: float, t: float | None = None) -> None:
        """IMU z rate (rad/s): omega + b_g."""
        if t is not None:
            self.predict_to(t)
        self._update(
            np.array([rate_z]), np.array([[self.noise.gyro**2]]), lambda s: np.array([s[OMEGA] + s[BIAS]])
        )

    def update_heading(self, yaw: float, sigma: float, t: float | None = None) -> None:
        """Absolute heading (rad) such as the DVG's, 1-sigma ``sigma`` (rad); wrapped residual."""
        if t is not None:
            self.predict_to(t)
        if not sigma > 0:
            raise ValidationError("NavigationUkf", "sigma", "must be > 0")
        self._update(np.array([yaw]), np.array([[sigma**2]]), lambda s: np.array([s[YAW]]), angle=True)

    def update_relative_motion(self, ds: float, dyaw: float, interval: float, t: float | None = None) -> None:
        """ICP relative motion over ``interval`` s (forward distance, heading change) as mean velocities."""
        if not interval > 0:
            raise ValidationError("NavigationUkf", "interval", "must be > 0")
        if t is not None:
            self.predict_to(t)
        n = self.noise
        self._update(
            np.array([ds / interval, dyaw / interval]),
            np.diag([n.icp_v**2, n.icp_omega**2]),
            lambda s: s[[V, OMEGA]],
        )
