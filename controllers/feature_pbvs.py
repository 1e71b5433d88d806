"""Phase one as position-based servoing on the matched features (``phase1: pose``).

The alternative to the thesis' image-space phase one (:mod:`~depthservo.controllers.feature_ibvs`):
the salient, rigidly consistent matches of :class:`~depthservo.controllers.feature_matching.
FeatureMatcher` give the pose c*_T_c = (R, t) of the current camera in the target camera (the
least-squares rigid fit of their 3D points, P* = R P + t), and the PBVS law (Chaumette &
Hutchinson, "Visual servo control, part I", IEEE RAM 2006, sec. V-A, e = (c*t_c, theta u))

    v = -lambda R^T c*t_c,    w = -lambda theta u

makes both errors decay exponentially along a straight line in 3D.

Fewer than ``min_inliers`` consistent matches gives :attr:`StepStatus.NO_FEATURES` (zero twist),
which the search mode (:mod:`~depthservo.controllers.search`) answers. The law is pure; the
target's features are computed once per reference frame and cached.
"""

from __future__ import annotations

import logging

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from depthservo.controllers.base import LawOutput, StepStatus
from depthservo.controllers.feature_matching import FeatureParams, MatchLaw, MatchSet
from depthservo.controllers.task import Gain
from depthservo.hal.kinematics import so3_log
from depthservo.hal.types import Frame, Twist

__all__ = ["FeaturePbvsLaw", "FeaturePbvsParams"]

log = logging.getLogger(__name__)


class FeaturePbvsParams(BaseModel):
    """Settings of :class:`FeaturePbvsLaw`."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    features: FeatureParams = Field(default_factory=FeatureParams, description="detector, matcher, salience")
    gain: Gain = Field(
        default_factory=lambda: Gain.constant(1.0),
        description="lambda of the PBVS law (1/s), adaptive in |t| (m) if wanted (controllers.task.Gain)",
    )
    min_inliers: int = Field(10, ge=3, description="fewer consistent matches gives status no_features")


class FeaturePbvsLaw(MatchLaw):
    """PBVS on the pose fitted to the matched features (see the module doc)."""

    Params = FeaturePbvsParams
    params: FeaturePbvsParams

    def command(self, matches: MatchSet) -> LawOutput:
        """The PBVS twist for one :class:`MatchSet` (enough consistent matches)."""
        info: dict[str, object] = dict(matches.info())
        if matches.pose is None:
            return LawOutput(StepStatus.NO_FEATURES, Twist.zero(Frame.CAMERA), info=info)
        r, t = matches.pose[:3, :3], matches.pose[:3, 3]
        thetau = so3_log(r)
        lam = self.params.gain(float(np.linalg.norm(t)))
        v = np.concatenate([-lam * (r.T @ t), -lam * thetau])
        if not np.all(np.isfinite(v)):
            return LawOutput(StepStatus.NON_FINITE_INPUT, Twist.zero(Frame.CAMERA), info=info)
        return LawOutput(
            StepStatus.OK, Twist(v, Frame.CAMERA), info=info,
            error_norm=float(np.linalg.norm(np.concatenate([t, thetau]))),
            inlier_fraction=matches.inliers / max(matches.salient, 1),
        )
