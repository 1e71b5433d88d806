"""What every control law returns, and the protocol a law follows.

Laws are pure: ``step(measurement, reference) -> LawOutput``. No I/O, no sleeping, no simulator,
no transport inside a law; loops, clocks and services live beside them (controllers/loop.py).

Besides its command, a law reports what it can see of its own task, in its own units: the
``residual`` (the task error it minimises: RMS of the weighted depth error in m for the dense law,
the largest image-point error in px for IBVS, the angular offset in rad for PBVS), the fraction of
its measurements that the robust estimator keeps (``inlier_fraction``) and the fraction of the
measurement that is usable at all (``valid_fraction``). The stop policy
(:mod:`depthservo.controllers.task`) decides "converged", "stalled" or "diverged" from those,
never from the velocity alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray

from depthservo.hal.types import DepthFrame, Frame, Twist

M_contra = TypeVar("M_contra", contravariant=True)
R_contra = TypeVar("R_contra", contravariant=True)


class StepStatus(StrEnum):
    """Outcome of one law step. Anything but OK/CONVERGED commands zero velocity."""

    OK = "ok"
    CONVERGED = "converged"
    TOO_FEW_VALID_PIXELS = "too_few_valid_pixels"
    RANK_DEFICIENT = "rank_deficient"
    NON_FINITE_INPUT = "non_finite_input"
    MISMATCHED_INPUT = "mismatched_input"
    NO_FEATURES = "no_features"
    FEATURE_LOST = "feature_lost"
    NO_REFERENCE = "no_reference"
    SEARCHING = "searching"
    SEARCH_EXHAUSTED = "search_exhausted"


#: Statuses that mean "the law cannot see its target" (as opposed to bad input).
TARGET_MISSING = frozenset(
    {StepStatus.TOO_FEW_VALID_PIXELS, StepStatus.NO_FEATURES, StepStatus.FEATURE_LOST}
)


@dataclass
class LawOutput:
    """A law's command and status. ``twist`` is a camera-frame twist, or ``joint_velocity`` rates.

    ``residual``, ``inlier_fraction`` and ``valid_fraction`` are NaN when a law does not measure
    them (see the module doc); ``error_norm`` is the unweighted error norm, kept for records.
    """

    status: StepStatus
    twist: Twist | None = None
    joint_velocity: NDArray[np.float64] | None = None
    error_norm: float = math.nan
    info: dict[str, Any] = field(default_factory=dict)
    residual: float = math.nan
    inlier_fraction: float = math.nan
    valid_fraction: float = math.nan

    @property
    def moving(self) -> bool:
        """True when the command is to be sent (status OK or SEARCHING, which moves on purpose)."""
        return self.status in (StepStatus.OK, StepStatus.SEARCHING)

    @classmethod
    def hold(cls, status: StepStatus, frame: Frame = Frame.CAMERA, /, **info: Any) -> LawOutput:
        """Zero velocity with a named status (bad input, lost features, ...); ``status`` and ``frame``
        are positional, so every keyword (a measurement's ``info`` passed on) goes into ``info``."""
        return cls(status=status, twist=Twist.zero(frame), info=dict(info))

    def speeds(self) -> tuple[float, float]:
        """(|v|, |w|) of the twist in m/s and rad/s, or (|q_dot|, 0) for joint rates; 0 when held."""
        if self.twist is not None:
            v = self.twist.vector
            return float(np.linalg.norm(v[:3])), float(np.linalg.norm(v[3:]))
        if self.joint_velocity is not None:
            return float(np.linalg.norm(self.joint_velocity)), 0.0
        return 0.0, 0.0


@dataclass(frozen=True)
class CameraJointsView:
    """A camera frame with the joints of the chain carrying it, read just before (``q_frame``) and
    just after (``q``) the frame: the measurement of joint-space laws (PBVS on a pan-tilt or an arm)."""

    frame: DepthFrame
    q_frame: NDArray[np.float64]
    q: NDArray[np.float64]


def scalar_info(info: dict[str, Any]) -> dict[str, float]:
    """The scalar entries of a law's ``info`` (numbers and booleans) as floats; images and strings
    are left out. The one filter used by records, statuses and services."""
    return {
        str(k): float(v)
        for k, v in info.items()
        if isinstance(v, (int, float, bool, np.floating, np.integer, np.bool_))
    }


class Law(Protocol[M_contra, R_contra]):
    """A pure control law: measurement M and reference R in, :class:`LawOutput` out."""

    def step(self, measurement: M_contra, reference: R_contra | None) -> LawOutput: ...

    def reset(self) -> None:
        """Forget state kept between steps (a new run or a new reference)."""
        ...
