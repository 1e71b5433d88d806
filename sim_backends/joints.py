"""Joint actuator model shared by the simulated arms and pan-tilt units, and a small IK solver.

Velocity mode: each joint follows its commanded velocity u with first-order dynamics of time
constant tau (s), integrated exactly over a sub-step for constant u::

    qd(t + dt) = u + (qd(t) - u) e^(-dt / tau)
    q(t + dt)  = q(t) + u dt + (qd(t) - u) tau (1 - e^(-dt / tau))

(tau = 0 gives ideal tracking, qd = u). |qd| is bounded by qd_max and q is clamped to
[q_min, q_max]: a joint that reaches a limit stops there (its velocity is zeroed).

Position mode (pan-tilt ``move_to``): the joint ramps to its target at the given speed and stops
on it exactly.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from depthservo.hal.kinematics import DHChain, damped_pinv, so3_log
from depthservo.hal.types import FloatArray

if TYPE_CHECKING:
    from depthservo.hal.rig import DeviceContext


def initial_joints(
    context: DeviceContext, model: DHChain, q: ArrayLike, key: str = "params.initial_q"
) -> FloatArray:
    """``q`` as the model's joint vector within its limits, else a ConfigError at ``key``."""
    arr = np.asarray(q, dtype=np.float64)
    if arr.shape != (model.dof,):
        raise context.error(key, f"needs {model.dof} joint values, got {arr.size}")
    if not model.within_limits(arr, tol=1e-9):
        raise context.error(key, f"{arr.tolist()} is outside the joint limits of {model.name}")
    return arr


class JointIntegrator:
    """State (q, qd) of n joints under velocity or position commands (see module doc)."""

    def __init__(
        self, q0: ArrayLike, q_min: ArrayLike, q_max: ArrayLike, qd_max: ArrayLike, tau: float = 0.02
    ) -> None:
        self.q_min = np.asarray(q_min, dtype=np.float64).copy()
        self.q_max = np.asarray(q_max, dtype=np.float64).copy()
        self.qd_max = np.asarray(qd_max, dtype=np.float64).copy()
        if tau < 0 or not math.isfinite(tau):
            raise ValueError(f"JointIntegrator: tau must be >= 0, got {tau}")
        self.tau = float(tau)
        self.q = np.clip(np.asarray(q0, dtype=np.float64).copy(), self.q_min, self.q_max)
        self.qd = np.zeros_like(self.q)
        self.u = np.zeros_like(self.q)  # commanded velocity
        self.target: FloatArray = np.full_like(self.q, np.nan)  # position-mode targets (nan: velocity mode)
        self.target_speed = np.zeros_like(self.q)

    @property
    def dof(self) -> int:
        return int(self.q.shape[0])

    def command_velocity(self, qd: ArrayLike, index: slice | None = None) -> None:
        """Velocity mode for the joints in ``index`` (all by default)."""
        sl = slice(None) if index is None else index
        self.u[sl] = np.asarray(qd, dtype=np.float64)
        self.target[sl] = np.nan

    def command_position(self, target: ArrayLike, speed: ArrayLike, index: slice | None = None) -> None:
        """Position mode: ramp the joints in ``index`` to ``target`` at ``speed`` (rad/s)."""
        sl = slice(None) if index is None else index
        self.target[sl] = np.clip(np.asarray(target, dtype=np.float64), self.q_min[sl], self.q_max[sl])
        self.target_speed[sl] = np.minimum(np.abs(np.asarray(speed, dtype=np.float64)), self.qd_max[sl])

    def stop(self, index: slice | None = None) -> None:
        """Zero the command (velocity mode, u = 0) of the joints in ``index``."""
        sl = slice(None) if index is None else index
        self.u[sl] = 0.0
        self.target[sl] = np.nan

    def teleport(self, q: ArrayLike) -> None:
        """Put the joints at ``q`` at rest (no command)."""
        self.q = np.asarray(q, dtype=np.float64).copy()
        self.qd[:] = 0.0
        self.stop()

    def step(self, dt: float) -> None:
        """Integrate over ``dt`` seconds."""
        if dt <= 0:
            return
        pos_mode = ~np.isnan(self.target)
        u = np.clip(self.u, -self.qd_max, self.qd_max)
        if self.tau > 0:
            decay = math.exp(-dt / self.tau)
            dq = u * dt + (self.qd - u) * self.tau * (1.0 - decay)
            qd_new = u + (self.qd - u) * decay
        else:
            dq = u * dt
            qd_new = u.copy()
        if np.any(pos_mode):
            err = np.where(pos_mode, self.target - self.q, 0.0)
            step = np.clip(err, -self.target_speed * dt, self.target_speed * dt)
            dq = np.where(pos_mode, step, dq)
            qd_new = np.where(pos_mode, step / dt, qd_new)
        q_new = self.q + dq
        low = q_new < self.q_min
        high = q_new > self.q_max
        q_new = np.clip(q_new, self.q_min, self.q_max)
        qd_new = np.clip(qd_new, -self.qd_max, self.qd_max)
        qd_new[low & (qd_new < 0)] = 0.0
        qd_new[high & (qd_new > 0)] = 0.0
        self.q = q_new
        self.qd = qd_new


def solve_ik(
    chain: DHChain,
    base_T_target: ArrayLike,
    q0: ArrayLike,
    *,
    max_iter: int = 300,
    tol: float = 1e-9,
    max_step: float = 0.3,
) -> tuple[FloatArray, bool]:
    """Joint positions with chain.forward(q) = base_T_target, by damped Newton steps from ``q0``.

    Each iteration solves J(q) dq = (p* - p, R so3_log(R^T R*)) (base frame, flange origin) with
    :func:`depthservo.hal.kinematics.damped_pinv`, scales dq to at most ``max_step`` rad and clamps q to the
    joint limits. Returns (q, converged) with converged when the position error is below 1e-6 m
    and the rotation error below 1e-6 rad.
    """
    target = np.asarray(base_T_target, dtype=np.float64)
    q = np.clip(np.asarray(q0, dtype=np.float64).copy(), chain.q_min, chain.q_max)
    for _ in range(max_iter):
        t = chain.forward(q)
        e_p = target[:3, 3] - t[:3, 3]
        e_r = t[:3, :3] @ so3_log(t[:3, :3].T @ target[:3, :3])
        err = np.concatenate([e_p, e_r])
        if float(err @ err) < tol**2 or (np.linalg.norm(e_p) < 1e-6 and np.linalg.norm(e_r) < 1e-6):
            return q, True
        dq = damped_pinv(chain.jacobian(q, "base")) @ err
        big = float(np.max(np.abs(dq)))
        if big > max_step:
            dq *= max_step / big
        q = np.clip(q + dq, chain.q_min, chain.q_max)
    t = chain.forward(q)
    ok = (
        np.linalg.norm(target[:3, 3] - t[:3, 3]) < 1e-6
        and np.linalg.norm(so3_log(t[:3, :3].T @ target[:3, :3])) < 1e-6
    )
    return q, bool(ok)
