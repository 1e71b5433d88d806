"""The navigation UKF of the paper: 8 states, encoder distance and IMU rates in, DVG yaw, ICP
position and the level-attitude constraints as measurements.

Chen, Chai & Roth (J. Intell. Robot. Syst. 2015), section 3.2. State (eq. 10)

    x = [p_x, p_y, alpha, beta, gamma, w_alpha, w_beta, w_gamma]

position (m), roll / pitch / yaw psi = (alpha, beta, gamma) (rad) and the gyro biases
Omega = (w_alpha, w_beta, w_gamma) (rad/s). Prediction (eq. 11) with the encoder distance d_k and
the IMU rates Omega~_k as inputs::

    p_x' = p_x + d_k cos gamma,   p_y' = p_y + d_k sin gamma,
    psi' = psi + E_b2n(alpha, beta) (Omega~_k - Omega) dt,   Omega' = Omega

    E_b2n = [[1, sin a tan b, cos a tan b], [0, cos a, -sin a], [0, sin a / cos b, cos a / cos b]]  (eq. 12)

Process noise: the encoder distance (``distance_sigma`` d along the heading, ``lateral_sigma`` d
across), the gyro white noise on psi (``gyro_noise`` rad/s/sqrt(Hz)) and a bias random walk.

Measurements (y_k = H x_k + v_k, eq. 13; each sensor may be absent at a step):

* DVG heading: gamma (wrapped residual);
* ICP position: (p_x, p_y);
* angular constraints: alpha = beta = 0, "their covariance should be set as zero": a variance of
  ``constraint_sigma``^2 (1e-5 rad: zero within the numerical guard), after which P is guarded.

filterpy's ``UnscentedKalmanFilter`` runs the unscented transform (Merwe scaled sigma points);
angles use ``residual_x`` / ``x_mean_fn`` / ``state_add`` (circular mean and wrapped residuals).
Its update reuses the sigma points of the last predict, so they are redrawn from (x, P) before each
update; its covariance update has no symmetrisation, so P is symmetrised and its eigenvalues
floored (and capped) after every step ("guard P"). R is always passed as a full matrix of the
measurement's size.

:class:`IcpGate` is Algorithm 3: the displacement predicted since the last ICP registration from
the time update alone (covariance started at zero), against which the ICP translation is checked.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import cast

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from pydantic import BaseModel, ConfigDict, Field

from depthservo.hal.errors import ValidationError
from depthservo.hal.types import FloatArray

PX, PY, ROLL, PITCH, YAW, B_ROLL, B_PITCH, B_YAW = range(8)
ANGLES = (ROLL, PITCH, YAW)


def wrap(a: float) -> float:
    """Angle to (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))


def _residual_x(a: FloatArray, b: FloatArray) -> FloatArray:
    d = np.subtract(a, b)
    d[[ROLL, PITCH, YAW]] = np.arctan2(np.sin(d[[ROLL, PITCH, YAW]]), np.cos(d[[ROLL, PITCH, YAW]]))
    return d


def _state_add(a: FloatArray, b: FloatArray) -> FloatArray:
    s = np.add(a, b)
    s[[ROLL, PITCH, YAW]] = np.arctan2(np.sin(s[[ROLL, PITCH, YAW]]), np.cos(s[[ROLL, PITCH, YAW]]))
    return s


def _x_mean(sigmas: FloatArray, wm: FloatArray) -> FloatArray:
    x: FloatArray = np.dot(wm, sigmas)  # numpy types np.dot Any
    ang = sigmas[:, [ROLL, PITCH, YAW]]
    x[[ROLL, PITCH, YAW]] = np.arctan2(wm @ np.sin(ang), wm @ np.cos(ang))
    return x


def _angle_mean(sigmas: FloatArray, wm: FloatArray) -> FloatArray:
    return np.array([math.atan2(float(wm @ np.sin(sigmas[:, 0])), float(wm @ np.cos(sigmas[:, 0])))])


def _angle_residual(a: FloatArray, b: FloatArray) -> FloatArray:
    d = np.subtract(a, b)
    return np.arctan2(np.sin(d), np.cos(d))


def e_b2n(roll: float, pitch: float) -> FloatArray:
    """Eq. 12: body rates -> Euler angle rates."""
    sa, ca = math.sin(roll), math.cos(roll)
    tb, cb = math.tan(pitch), math.cos(pitch)
    return np.array([[1.0, sa * tb, ca * tb], [0.0, ca, -sa], [0.0, sa / cb, ca / cb]])


class PaperUkfNoise(BaseModel):
    """Noise figures of the 8-state filter (1 sigma)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    distance_sigma: float = Field(0.03, ge=0, description="encoder distance error, fraction of d (slip)")
    lateral_sigma: float = Field(0.005, ge=0, description="sideways error, fraction of d")
    position_walk: float = Field(1e-4, ge=0, description="position random walk (m/sqrt(s))")
    gyro_noise: float = Field(math.radians(0.05), ge=0, description="gyro white noise (rad/s/sqrt(Hz))")
    bias_walk: float = Field(math.radians(0.002), ge=0, description="gyro bias random walk (rad/s/sqrt(s))")
    initial_position: float = Field(1e-3, gt=0, description="initial position sigma (m)")
    initial_attitude: float = Field(math.radians(0.1), gt=0, description="initial roll/pitch/yaw sigma (rad)")
    initial_bias: float = Field(math.radians(0.3), gt=0, description="initial gyro bias sigma (rad/s)")
    constraint_sigma: float = Field(1e-5, gt=0, description="roll = pitch = 0 pseudo-measurement (rad)")
    max_variance: float = Field(1e6, gt=0, description="guard: eigenvalues of P are capped here")


class PaperUkf:
    """The 8-state UKF of the module doc (filterpy inside)."""

    def __init__(
        self,
        noise: PaperUkfNoise | None = None,
        x0: FloatArray | None = None,
        bias0: FloatArray | None = None,
        bias_sigma0: float | None = None,
        alpha: float = 0.5,
        beta: float = 2.0,
        kappa: float = 0.0,
    ) -> None:
        self.noise = noise or PaperUkfNoise()
        n = self.noise
        points = MerweScaledSigmaPoints(8, alpha=alpha, beta=beta, kappa=kappa, subtract=_residual_x)
        self.kf = UnscentedKalmanFilter(
            dim_x=8,
            dim_z=1,
            dt=0.01,
            hx=lambda s: s[:1],
            fx=self._fx,
            points=points,
            x_mean_fn=_x_mean,
            residual_x=_residual_x,
            state_add=_state_add,
        )
        x = np.zeros(8)
        if x0 is not None:
            x[: len(x0)] = x0
        if bias0 is not None:
            x[B_ROLL:] = bias0
        self.kf.x = x
        b0 = n.initial_bias if bias_sigma0 is None else bias_sigma0
        self.kf.P = np.diag([n.initial_position**2] * 2 + [n.initial_attitude**2] * 3 + [b0**2] * 3)
        self.steps = 0

    # -- model -----------------------------------------------------------------------------------
    @staticmethod
    def _fx(s: FloatArray, dt: float, d: float = 0.0, rates: FloatArray | None = None) -> FloatArray:
        out = s.copy()
        out[PX] += d * math.cos(s[YAW])
        out[PY] += d * math.sin(s[YAW])
        if rates is not None:
            psi = e_b2n(s[ROLL], s[PITCH]) @ (rates - s[B_ROLL:]) * dt
            out[ROLL : YAW + 1] = s[ROLL : YAW + 1] + psi
        for i in ANGLES:
            out[i] = wrap(out[i])
        return out

    def process_noise(self, dt: float, d: float) -> FloatArray:
        """Q of a step of dt s and d m (module doc)."""
        n = self.noise
        q = np.zeros((8, 8))
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        r = np.array([[c, -s], [s, c]])
        along, across = (n.distance_sigma * d) ** 2, (n.lateral_sigma * d) ** 2
        q[:2, :2] = r @ np.diag([along, across]) @ r.T + np.eye(2) * n.position_walk**2 * dt
        q[ROLL : YAW + 1, ROLL : YAW + 1] = np.eye(3) * n.gyro_noise**2 * dt
        q[B_ROLL:, B_ROLL:] = np.eye(3) * n.bias_walk**2 * dt
        return q

    def _guard(self) -> None:
        p = (self.kf.P + self.kf.P.T) / 2
        w, u = np.linalg.eigh(p)
        self.kf.P = (u * np.clip(w, 1e-14, self.noise.max_variance)) @ u.T

    # -- state -----------------------------------------------------------------------------------
    @property
    def x(self) -> FloatArray:
        return cast(FloatArray, self.kf.x)  # filterpy is untyped; the state is the float64 vector set above

    @property
    def P(self) -> FloatArray:
        return cast(FloatArray, self.kf.P)  # filterpy is untyped; the covariance is float64 as set above

    @property
    def yaw(self) -> float:
        return float(self.kf.x[YAW])

    @property
    def position(self) -> FloatArray:
        return np.array(self.kf.x[:2])

    # -- steps -----------------------------------------------------------------------------------
    def predict(self, dt: float, d: float, rates: FloatArray | None) -> None:
        """Time update over ``dt`` s with the encoder distance ``d`` (m) and the IMU body rates (rad/s,
        or None without an IMU: the attitude is then held)."""
        if not (dt > 0 and math.isfinite(dt) and math.isfinite(d)):
            raise ValidationError("PaperUkf", "dt/d", f"need dt > 0 and finite d, got {dt}, {d}")
        if rates is not None:
            rates = np.asarray(rates, dtype=np.float64)
            if rates.shape != (3,) or not np.all(np.isfinite(rates)):
                raise ValidationError("PaperUkf", "rates", "need three finite body rates")
        self.kf.Q = self.process_noise(dt, d)
        self.kf.predict(dt=dt, d=d, rates=rates)
        self.steps += 1
        self._guard()

    def _update(
        self, z: FloatArray, r: FloatArray, hx: Callable[[FloatArray], FloatArray], angle: bool
    ) -> None:
        if not np.all(np.isfinite(z)):
            raise ValidationError("PaperUkf", "z", "must be finite")
        kf = self.kf
        kf.sigmas_f = kf.points_fn.sigma_points(kf.x, kf.P)
        saved = kf.residual_z, kf.z_mean
        kf.residual_z, kf.z_mean = (_angle_residual, _angle_mean) if angle else (np.subtract, None)
        try:
            kf.update(z, R=r, hx=hx)
        finally:
            kf.residual_z, kf.z_mean = saved
        for i in ANGLES:
            kf.x[i] = wrap(kf.x[i])
        self._guard()

    def update_heading(self, yaw: float, sigma: float) -> None:
        """DVG yaw (rad) with 1-sigma ``sigma``."""
        if not sigma > 0:
            raise ValidationError("PaperUkf", "sigma", "must be > 0")
        self._update(np.array([yaw]), np.array([[sigma**2]]), lambda s: s[[YAW]], angle=True)

    def update_position(self, p: FloatArray, sigma: float) -> None:
        """ICP position (m) with 1-sigma ``sigma`` per axis."""
        if not sigma > 0:
            raise ValidationError("PaperUkf", "sigma", "must be > 0")
        self._update(
            np.asarray(p, dtype=np.float64), np.eye(2) * sigma**2, lambda s: s[[PX, PY]], angle=False
        )

    def update_level(self) -> None:
        """The angular constraints alpha = beta = 0 (zero-variance pseudo-measurements)."""
        s2 = self.noise.constraint_sigma**2
        self._update(np.zeros(2), np.eye(2) * s2, lambda s: s[[ROLL, PITCH]], angle=False)

    def heading_sigma(self) -> float:
        return math.sqrt(float(self.kf.P[YAW, YAW]))


@dataclass
class IcpGate:
    """Algorithm 3 of the paper: reject an ICP registration whose translation is off the
    displacement predicted from encoders and IMU by more than ``k_sigma`` sigma on either axis.

    The prediction is the filter's time update alone since the previous registration with its
    covariance restarted at zero ("the covariance of the states are initialized with zeros for
    each new ICP registration"), kept here on (p_x, p_y, gamma) to first order (steps of a
    centimetre, where the unscented and the linearised transforms agree):
    mu += d (cos g, sin g),  P <- F P F^T + Q,  F = [[1, 0, -d sin g], [0, 1, d cos g], [0, 0, 1]].
    The paper writes the test as |dICP| > 2 sigma; we read it as the deviation from mu. ``floor_m``
    keeps the gate from closing when the robot stands still (sigma -> 0).
    """

    k_sigma: float = 2.0
    floor_m: float = 0.01

    def __post_init__(self) -> None:
        self.start: FloatArray | None = None  # filter position at the last registration
        self.start_yaw = 0.0
        self.mu = np.zeros(2)
        self.P = np.zeros((3, 3))

    def restart(self, position: FloatArray, yaw: float) -> None:
        self.start = np.array(position, dtype=np.float64)
        self.start_yaw = yaw
        self.mu = np.zeros(2)
        self.P = np.zeros((3, 3))

    def propagate(self, d: float, yaw: float, q_position: FloatArray, q_yaw: float) -> None:
        c, s = math.cos(yaw), math.sin(yaw)
        self.mu += d * np.array([c, s])
        f = np.array([[1.0, 0.0, -d * s], [0.0, 1.0, d * c], [0.0, 0.0, 1.0]])
        q = np.zeros((3, 3))
        q[:2, :2] = q_position
        q[2, 2] = q_yaw
        self.P = f @ self.P @ f.T + q

    def sigma(self) -> FloatArray:
        return np.maximum(np.sqrt(np.diag(self.P)[:2]), self.floor_m)

    def accepts(self, delta_world: FloatArray) -> bool:
        """True when |delta - mu| <= k sigma on both axes."""
        return bool(np.all(np.abs(np.asarray(delta_world) - self.mu) <= self.k_sigma * self.sigma()))
