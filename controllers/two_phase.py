"""Hojaij's two-phase controller (MASc thesis, University of Waterloo 2013, chapter 3).

Phase one, coarse alignment (sec. 3.1): salient feature matches between the current and the target
colour image (:mod:`~depthservo.controllers.feature_matching`: SIFT + FLANN by default, ORB as
the fast option; a strength threshold and the ratio test) move the camera towards the target
view, by one of two laws (``phase1``):

* ``image`` (the thesis, sec. 3.1.5): velocities from the matches' image displacements, IBVS on
  the matched points with their measured depths (:class:`~depthservo.controllers.feature_ibvs.
  FeatureIbvsLaw`);
* ``pose``: PBVS on the rigid pose fitted to the matches' 3D points
  (:class:`~depthservo.controllers.feature_pbvs.FeaturePbvsLaw`).

Without enough salient matches phase one reports ``no_features``; wrapped in
:class:`~depthservo.controllers.search.SearchLaw` (the controller spec does it) that is the thesis'
*search mode*: the rig scans its workspace until matches appear and the targeted mode resumes.

Switch (sec. 3.1.5, "Stopping criterion"): "once the relative locations of the features in the
current scene are within the specified threshold", phase two takes over. Here: the median image
distance of the consistent matches, in normalised units (px / f, so the threshold does not depend
on the resolution), below ``switch_threshold`` for ``switch_steps`` consecutive steps. The thesis
switches once; with hysteresis the law returns to phase one only if that distance grows above
``back_threshold`` (> ``switch_threshold``; by default 2.5 times it) for ``switch_steps`` steps.
In phase two the matches are still computed every step for that test unless ``monitor_in_dense``
is off.

Phase two, error minimisation (sec. 3.2): dense depth-map servoing
(:class:`~depthservo.controllers.dense_depth.DenseDepthLaw`, v = -lambda (D L_Z)^+ D (Z - Z*),
Teulière & Marchand, IROS 2012) unchanged; its residual and inlier fraction are what the stop
policy judges ("converged" is never declared in phase one, which reports no residual).

``info``: ``phase`` ("feature" or "dense": the phase whose twist was returned), ``phase_dense``
0/1, ``switch_count``, and phase one's figures (``salient_matches``, ``inliers``,
``displacement`` ...). A new reference frame restarts in phase one.
"""

from __future__ import annotations

import logging
import math
from dataclasses import replace
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from depthservo.controllers.base import CameraJointsView, Law, LawOutput, StepStatus
from depthservo.controllers.dense_depth import DenseDepthLaw, DenseDepthParams
from depthservo.controllers.feature_ibvs import FeatureIbvsLaw, FeatureIbvsParams
from depthservo.controllers.feature_matching import FeatureMatcher, FeatureParams
from depthservo.controllers.feature_pbvs import FeaturePbvsLaw, FeaturePbvsParams
from depthservo.controllers.task import Gain, InteractionMode
from depthservo.hal.types import DepthFrame

__all__ = ["FrameLaw", "Phase", "TwoPhaseLaw", "TwoPhaseParams", "frame_of"]

log = logging.getLogger(__name__)

Phase = Literal["feature", "dense"]


class TwoPhaseParams(BaseModel):
    """Settings of :class:`TwoPhaseLaw` (see the module doc)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    phase1: Literal["image", "pose"] = Field(
        "image", description="phase-one law: image displacements (IBVS, the thesis) or fitted pose (PBVS)"
    )
    features: FeatureParams = Field(default_factory=FeatureParams, description="detector, matcher, salience")
    min_inliers: int = Field(10, ge=3, description="fewer consistent salient matches: no_features (search)")
    image_gain: Gain = Field(default_factory=lambda: Gain.constant(1.0), description="lambda of phase1 image")
    interaction: InteractionMode = Field(InteractionMode.MEAN, description="L of phase1 image")
    pose_gain: Gain = Field(default_factory=lambda: Gain.constant(1.0), description="lambda of phase1 pose")
    dense: DenseDepthParams = Field(default_factory=DenseDepthParams, description="phase two")
    switch_threshold: float = Field(
        0.03, gt=0.0, description="to phase two below this median match displacement (px / f)"
    )
    back_threshold: float | None = Field(
        None, gt=0.0,
        description="back to phase one above this median match displacement (px / f); "
        "None: 2.5 x switch_threshold",
    )
    switch_steps: int = Field(3, ge=1, description="consecutive steps a switching condition must hold")
    monitor_in_dense: bool = Field(True, description="match features in phase two too (for the back switch)")

    @model_validator(mode="after")
    def _hysteresis(self) -> TwoPhaseParams:
        if self.back_threshold is not None and self.back_threshold <= self.switch_threshold:
            raise ValueError("back_threshold must exceed switch_threshold (hysteresis)")
        return self

    @property
    def back_switch(self) -> float:
        """The back-switch threshold in use (``back_threshold`` or 2.5 x ``switch_threshold``)."""
        return self.back_threshold if self.back_threshold is not None else 2.5 * self.switch_threshold


def frame_of(measurement: DepthFrame | CameraJointsView) -> DepthFrame:
    """The camera frame of a measurement (a frame, or a frame with the joints carrying the camera)."""
    return measurement.frame if isinstance(measurement, CameraJointsView) else measurement


class FrameLaw:
    """A law on camera frames fed from :class:`CameraJointsView` measurements (e.g. the dense law
    alone under a sensor that also reads the joints, for comparisons)."""

    def __init__(self, inner: Law[DepthFrame, DepthFrame]) -> None:
        self.inner = inner

    def reset(self) -> None:
        self.inner.reset()

    def step(self, measurement: DepthFrame | CameraJointsView, reference: DepthFrame | None) -> LawOutput:
        return self.inner.step(frame_of(measurement), reference)


class TwoPhaseLaw:
    """Phase one (features) far from the goal, phase two (dense depth) near it (see the module doc)."""

    def __init__(self, params: TwoPhaseParams | None = None) -> None:
        self.params = p = params or TwoPhaseParams()
        self.matcher = FeatureMatcher(p.features)
        self.phase_one: FeatureIbvsLaw | FeaturePbvsLaw
        if p.phase1 == "image":
            self.phase_one = FeatureIbvsLaw(
                FeatureIbvsParams(features=p.features, gain=p.image_gain, interaction=p.interaction,
                                  min_inliers=p.min_inliers),
                self.matcher,
            )
        else:
            self.phase_one = FeaturePbvsLaw(
                FeaturePbvsParams(features=p.features, gain=p.pose_gain, min_inliers=p.min_inliers),
                self.matcher,
            )
        self.dense = DenseDepthLaw(p.dense)
        self.phase: Phase = "feature"
        self.switch_count = 0
        self._streak = 0
        self._reference: DepthFrame | None = None

    def reset(self) -> None:
        """Back to phase one (a new run or a new reference)."""
        self.phase, self.switch_count, self._streak = "feature", 0, 0

    def _update_phase(self, out: LawOutput) -> None:
        p = self.params
        d = float(out.info.get("displacement", math.inf)) if out.status == StepStatus.OK else math.inf
        if self.phase == "feature":
            cond = d < p.switch_threshold
        else:  # no matches in phase two is no evidence of a large error: stay
            cond = math.isfinite(d) and d > p.back_switch
        self._streak = self._streak + 1 if cond else 0
        if self._streak >= p.switch_steps:
            self.phase = "dense" if self.phase == "feature" else "feature"
            self.switch_count += 1
            self._streak = 0
            log.info("two-phase law: switched to the %s phase (median displacement %.4f)", self.phase, d)

    def step(self, measurement: DepthFrame | CameraJointsView, reference: DepthFrame | None) -> LawOutput:
        frame = frame_of(measurement)
        if reference is None:
            return LawOutput.hold(StepStatus.NO_REFERENCE, phase=self.phase)
        if reference is not self._reference:  # a new target: start again with phase one
            self.reset()
            self._reference = reference
        feature_info: dict[str, Any] = {}
        if self.phase == "feature" or self.params.monitor_in_dense:
            out_f = self.phase_one.step(frame, reference)
            feature_info = dict(out_f.info)
            self._update_phase(out_f)
            if self.phase == "feature":
                return _tag(out_f, self.phase, self.switch_count, feature_info)
        out = self.dense.step(frame, reference)
        return _tag(out, "dense", self.switch_count, feature_info)


def _tag(out: LawOutput, phase: Phase, switches: int, feature_info: dict[str, Any]) -> LawOutput:
    info = {**feature_info, **out.info}
    info.update(phase=phase, phase_dense=int(phase == "dense"), switch_count=switches)
    return replace(out, info=info)
