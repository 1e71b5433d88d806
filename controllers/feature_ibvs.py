"""Phase one as the thesis builds it: velocities from the matched features' image displacements.

Hojaij (MASc thesis, University of Waterloo 2013, sec. 3.1.5) compares the image locations of the
salient matches in the current and the target image; "the relative position is a direct
representation of the velocities required to overlap the current image with the goal image".
Written as image-based visual servoing (Chaumette & Hutchinson, "Visual servo control, part I",
IEEE RAM 2006, eq. 2 and 11) on the m matched points s_i = (x_i, y_i) (normalised image
coordinates) against their target locations s*_i, with the depth of every point measured by the
Kinect in both views:

    v_c = -lambda L^+ (s - s*),   L_i = [[-1/Z, 0, x/Z, x y, -(1 + x^2), y],
                                         [0, -1/Z, y/Z, 1 + y^2, -x y, -x]]

with L taken at the current points and depths, at the target's, or their mean (``interaction``:
:class:`~depthservo.controllers.task.InteractionMode`; the mean, L = (L(s, Z) + L(s*, Z*)) / 2,
behaves best from large displacements, Chaumette & Hutchinson sec. IV-B). The matches come from
:class:`~depthservo.controllers.feature_matching.FeatureMatcher` (salient by strength and ratio,
consistent with one rigid motion); they differ from step to step, which the least-squares
solution over all of them absorbs.

Fewer than ``min_inliers`` consistent matches gives :attr:`StepStatus.NO_FEATURES` (zero twist).
The law reports no ``residual``: phase one never declares convergence, it hands over to phase two.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from depthservo.controllers.base import LawOutput, StepStatus
from depthservo.controllers.feature_matching import FeatureParams, MatchLaw, MatchSet
from depthservo.controllers.ibvs import point_interaction_matrix
from depthservo.controllers.task import Gain, InteractionMode
from depthservo.hal.types import Frame, Twist

__all__ = ["FeatureIbvsLaw", "FeatureIbvsParams"]


class FeatureIbvsParams(BaseModel):
    """Settings of :class:`FeatureIbvsLaw`."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    features: FeatureParams = Field(default_factory=FeatureParams, description="detector, matcher, salience")
    gain: Gain = Field(
        default_factory=lambda: Gain.constant(1.0),
        description="lambda (1/s), adaptive in the median displacement (px / f) if wanted",
    )
    interaction: InteractionMode = Field(
        InteractionMode.MEAN, description="L at the current points, the target's, or their mean"
    )
    min_inliers: int = Field(10, ge=3, description="fewer consistent matches gives status no_features")


class FeatureIbvsLaw(MatchLaw):
    """IBVS on the matched features with measured depths (see the module doc)."""

    Params = FeatureIbvsParams
    params: FeatureIbvsParams

    def command(self, matches: MatchSet) -> LawOutput:
        """The IBVS twist for one :class:`MatchSet` (enough consistent matches)."""
        info: dict[str, object] = dict(matches.info())
        # normalised image points x = X / Z = (u - cx) / fx of the back-projected keypoints
        s = matches.current_points[:, :2] / matches.current_points[:, 2:]
        s_star = matches.target_points[:, :2] / matches.target_points[:, 2:]
        e = (s - s_star).reshape(-1)
        mode = self.params.interaction
        if mode == InteractionMode.CURRENT:
            L = point_interaction_matrix(s, matches.current_points[:, 2])
        elif mode == InteractionMode.DESIRED:
            L = point_interaction_matrix(s_star, matches.target_points[:, 2])
        else:
            L = 0.5 * (
                point_interaction_matrix(s, matches.current_points[:, 2])
                + point_interaction_matrix(s_star, matches.target_points[:, 2])
            )
        sol, _, rank, _ = np.linalg.lstsq(L, e, rcond=None)
        if rank < 6 or not np.all(np.isfinite(sol)):
            return LawOutput(StepStatus.RANK_DEFICIENT, Twist.zero(Frame.CAMERA), info=info)
        displacement = matches.displacement
        v = np.asarray(-self.params.gain(displacement) * sol, dtype=np.float64)
        info["median_displacement_px"] = displacement * 0.5 * (matches.fx + matches.fy)
        return LawOutput(
            StepStatus.OK, Twist(v, Frame.CAMERA), error_norm=displacement, info=info,
            inlier_fraction=matches.inliers / max(matches.salient, 1),
        )
