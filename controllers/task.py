"""The task layer shared by every law: interaction mode, gain, and the stop policy.

As in ViSP's task/feature split, what is common to visual-servoing laws lives here once:

* :class:`InteractionMode`: at which measurement the interaction matrix is taken. For a feature
  s with interaction matrix L(s, Z): ``current`` L_s = L(s, Z) at every step, ``desired``
  L_s* = L(s*, Z*) fixed for the task, ``mean`` L_m = (L_s + L_s*) / 2 (Chaumette & Hutchinson,
  "Visual servo control, part I", IEEE RAM 2006, section IV-B; the dense law's variant takes the
  matrix at the mean depth map (Z + Z*)/2).
* :class:`Gain`: lambda of v = -lambda L^+ e, constant or adaptive,
  lambda(x) = (lambda_0 - lambda_inf) exp(-lambda'_0 x / (lambda_0 - lambda_inf)) + lambda_inf,
  with x the law's error measure (the parametrisation of ViSP's adaptive gain: the value at 0,
  the value far away and the slope at 0).
* :class:`StopPolicy` and :class:`ConvergenceMonitor`: when a run ends, and why
  (:class:`StopReason`). "Converged" needs what the law can see: the residual at its noise floor,
  most measurements kept by the robust estimator, and a small commanded velocity averaged over a
  window. Small velocity with a large residual (or many rejected measurements) is ``stalled``; a
  residual growing well above its best, or the usable part of the measurement vanishing, is
  ``diverged``; a target unseen for too long is ``target_lost``.
"""

from __future__ import annotations

import math
from collections import deque
from enum import StrEnum
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from depthservo.controllers.base import TARGET_MISSING, LawOutput, StepStatus


class InteractionMode(StrEnum):
    """Where the interaction matrix is evaluated (see the module doc)."""

    CURRENT = "current"
    DESIRED = "desired"
    MEAN = "mean"


class Gain(BaseModel):
    """lambda(x): constant (``near`` unset) or adaptive from ``near`` at x = 0 to ``far`` at x -> inf.

    A plain number is accepted and means a constant gain. With ``near`` set,
    lambda(x) = (near - far) exp(-slope x / (near - far)) + far, i.e. lambda(0) = near,
    lambda(inf) = far and d lambda / dx (0) = -slope. The older form {a, b, c} of
    lambda = a exp(-b x) + c is accepted too (near = a + c, far = c, slope = a b).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    far: float = Field(gt=0.0, description="lambda far from the goal (1/s); the whole gain when constant")
    near: float | None = Field(None, gt=0.0, description="lambda at zero error (1/s); None = constant")
    slope: float = Field(0.0, ge=0.0, description="-d lambda/dx at x = 0 (1/s per unit of x)")

    @model_validator(mode="before")
    @classmethod
    def _accept_shorthands(cls, data: Any) -> Any:
        if isinstance(data, (int, float)) and not isinstance(data, bool):
            return {"far": float(data)}
        if isinstance(data, dict) and {"a", "b", "c"} <= set(data) and len(data) == 3:
            a, b, c = (float(data[k]) for k in "abc")
            return {"far": c, "near": a + c, "slope": a * b} if a > 0 else {"far": c}
        return data

    @model_validator(mode="after")
    def _check(self) -> Gain:
        if self.near is not None and self.near < self.far:
            raise ValueError(f"gain.near ({self.near}) must be >= gain.far ({self.far})")
        return self

    @classmethod
    def constant(cls, value: float) -> Gain:
        return cls(far=value)

    @property
    def adaptive(self) -> bool:
        return self.near is not None and self.near > self.far

    def __call__(self, x: float) -> float:
        if not self.adaptive or self.near is None:
            return self.far
        span = self.near - self.far
        return span * math.exp(-self.slope * max(x, 0.0) / span) + self.far


class StopReason(StrEnum):
    """Why a run ended. Only ``converged`` (and ``duration`` for runs of a fixed length) is success."""

    CONVERGED = "converged"
    STALLED = "stalled"
    DIVERGED = "diverged"
    TARGET_LOST = "target_lost"
    SEARCH_EXHAUSTED = "search_exhausted"
    MAX_ITERATIONS = "max_iterations"
    TIME_BUDGET = "time_budget"
    DURATION = "duration"
    DEVICE_ERROR = "device_error"
    CANCELLED = "cancelled"


class StopPolicy(BaseModel):
    """When a servo run ends (see the module doc). Thresholds are in the law's units.

    ``residual_floor`` is the largest residual that counts as converged (the law's noise floor:
    each law's spec documents where its default comes from); None leaves the residual test to the
    law (its own CONVERGED status, e.g. IBVS's pixel band). Velocity thresholds apply to the
    command averaged over ``settle_steps`` steps, which lets sensor noise cancel out.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    max_iterations: int = Field(600, gt=0, description="iteration budget")
    min_iterations: int = Field(0, ge=0, description="no stop decision before this many steps")
    time_budget_s: float = Field(60.0, gt=0.0, description="budget in the loop's clock (s)")
    settle_steps: int = Field(15, ge=1, description="averaging window of the velocity test (steps)")
    linear_velocity_m_s: float = Field(3e-4, gt=0.0, description="settled below this mean |v| (m/s)")
    angular_velocity_rad_s: float = Field(1e-3, gt=0.0, description="... and this mean |w| (rad/s)")
    joint_velocity_rad_s: float = Field(
        1e-3, gt=0.0, description="settled below this mean |q_dot| (rad/s), for joint-space laws"
    )
    residual_floor: float | None = Field(
        None, gt=0.0, description="converged only if the residual is at most this (law units)"
    )
    min_inlier_fraction: float = Field(
        0.0, ge=0.0, le=1.0, description="converged only if the robust estimator keeps this fraction"
    )
    stall_steps: int = Field(
        30, ge=1, description="settled but not converged, and no progress, for this many steps -> stalled"
    )
    stall_progress: float = Field(
        0.02, ge=0.0, lt=1.0,
        description="progress: the residual fell by at least this fraction over the stall window",
    )
    divergence_ratio: float = Field(
        4.0, gt=1.0, description="residual above ratio x its best so far ..."
    )
    divergence_steps: int = Field(20, ge=1, description="... for this many steps -> diverged")
    min_valid_fraction: float = Field(
        0.0, ge=0.0, le=1.0, description="usable fraction of the measurement below this -> diverged"
    )
    lost_steps: int = Field(
        30, ge=1, description="target unseen (no features, too few pixels) this many steps -> target_lost"
    )
    stop_on_convergence: bool = Field(
        True, description="end the run when converged (False: run for the budget, e.g. tracking)"
    )
    hold_converged_steps: int = Field(
        1, ge=1, description="the convergence test must hold this many consecutive steps"
    )


class ConvergenceMonitor:
    """The stop rule of a :class:`StopPolicy`, fed one law output per step.

    :meth:`update` returns the :class:`StopReason` that ends the run, or None to carry on.
    ``converged`` (the latest test result) and ``detail`` (why the last decision was taken) are
    kept for records.
    """

    def __init__(self, policy: StopPolicy) -> None:
        self.policy = policy
        self.steps = 0
        self.converged = False
        self.detail = ""
        self._window: deque[np.ndarray] = deque(maxlen=policy.settle_steps)
        self._best = math.inf
        self._above = 0
        self._unconverged_settled = 0
        self._recent: deque[float] = deque(maxlen=policy.stall_steps)
        self._missing = 0
        self._held = 0

    def reset(self) -> None:
        self.__init__(self.policy)  # type: ignore[misc]

    def settled(self) -> bool:
        """The command averaged over the window (as a vector: sensor noise, which keeps single
        commands jittering around zero, cancels out) is below the velocity thresholds."""
        p = self.policy
        if len(self._window) < p.settle_steps:
            return False
        mean = np.mean(np.stack(self._window), axis=0)
        if mean.size == 6:
            return bool(
                np.linalg.norm(mean[:3]) < p.linear_velocity_m_s
                and np.linalg.norm(mean[3:]) < p.angular_velocity_rad_s
            )
        return bool(np.linalg.norm(mean) < p.joint_velocity_rad_s)

    def task_done(self, out: LawOutput) -> tuple[bool, str]:
        """The residual and inlier tests (True when a law without them says CONVERGED)."""
        p = self.policy
        if p.residual_floor is not None:
            if not math.isfinite(out.residual):
                return False, "no residual"
            if out.residual > p.residual_floor:
                return False, f"residual {out.residual:.3g} above the floor {p.residual_floor:.3g}"
        elif out.status != StepStatus.CONVERGED and not self.settled():
            return False, "moving"
        if math.isfinite(out.inlier_fraction) and out.inlier_fraction < p.min_inlier_fraction:
            return False, (
                f"robust estimator keeps {out.inlier_fraction:.2f} < {p.min_inlier_fraction:.2f} of the "
                "measurements"
            )
        return True, "task error at the floor"

    def _window_add(self, out: LawOutput) -> None:
        if out.status not in (StepStatus.OK, StepStatus.CONVERGED):
            self._window.clear()
            return
        if out.twist is not None:
            vec = np.asarray(out.twist.vector, dtype=np.float64)
        elif out.joint_velocity is not None:
            vec = np.asarray(out.joint_velocity, dtype=np.float64)
        else:
            vec = np.zeros(6)
        if self._window and self._window[-1].shape != vec.shape:
            self._window.clear()
        self._window.append(vec)

    def _progressing(self) -> bool:
        """The residual fell by ``stall_progress`` over the window (a slow exponential convergence
        is not a stall); unknown residuals count as no progress."""
        values = [r for r in self._recent if math.isfinite(r)]
        if len(values) < 2 or values[0] <= 0:
            return False
        return (values[0] - values[-1]) / values[0] >= self.policy.stall_progress

    def update(self, out: LawOutput) -> StopReason | None:
        p = self.policy
        self.steps += 1
        self._window_add(out)
        self._missing = self._missing + 1 if out.status in TARGET_MISSING else 0
        if math.isfinite(out.residual):
            if out.residual < self._best:
                self._best = out.residual
            limit = p.divergence_ratio * self._best
            self._above = self._above + 1 if out.residual > limit and out.residual > 0 else 0
        done, why = self.task_done(out)
        settled = self.settled() or out.status == StepStatus.CONVERGED
        self.converged = done and settled
        self._held = self._held + 1 if self.converged else 0
        self._unconverged_settled = self._unconverged_settled + 1 if settled and not done else 0
        self._recent.append(out.residual)
        if self.steps < p.min_iterations:
            self.detail = "warming up"
            return None
        if out.status == StepStatus.SEARCH_EXHAUSTED:
            self.detail = "the search found no target within its budget"
            return StopReason.SEARCH_EXHAUSTED
        if self._held >= p.hold_converged_steps and p.stop_on_convergence:
            self.detail = why
            return StopReason.CONVERGED
        if self._missing >= p.lost_steps:
            self.detail = f"target not seen for {self._missing} steps ({out.status.value})"
            return StopReason.TARGET_LOST
        if math.isfinite(out.valid_fraction) and out.valid_fraction < p.min_valid_fraction:
            self.detail = f"usable fraction {out.valid_fraction:.2f} < {p.min_valid_fraction:.2f}"
            return StopReason.DIVERGED
        # a tracking run (stop_on_convergence off) follows a moving target: its residual rises from
        # its best by design, so only a vanishing measurement or a lost target ends it early
        if self._above >= p.divergence_steps and p.stop_on_convergence:
            self.detail = (
                f"residual {out.residual:.3g} above {p.divergence_ratio:g} x its best {self._best:.3g} "
                f"for {self._above} steps"
            )
            return StopReason.DIVERGED
        if self._unconverged_settled >= p.stall_steps and p.stop_on_convergence and not self._progressing():
            self.detail = f"velocity small and no progress, {why}"
            return StopReason.STALLED
        self.detail = why
        return None
