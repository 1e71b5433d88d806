"""Settings of the seed-000 experiment (the rig's ``experiment.params``)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

#: An explicit start c*_T_c0: translation (m) then theta-u rotation (deg), both in the desired
#: camera frame.
StartPose = tuple[float, float, float, float, float, float]


class DenseServoParams(BaseModel):
    """The initial displacement of the paper's experiments (drawn seeded) and the scene script."""

    model_config = ConfigDict(extra="forbid")

    seed: int = Field(0, ge=0, description="seed of the initial displacement")
    start_range: Literal["paper", "easy"] = Field(
        "paper",
        description="paper: per-axis draws as the paper's figure 6 (translation components with |t| in "
        "translation_m, theta-u components with the largest in rotation_deg, any axes) kept when "
        "min_view_fraction of Z*'s pixels stay in view; easy: |t| and the rotation angle drawn in the "
        "ranges, kept when the desired view's centre stays within max_fixation_offset (6-9 deg in "
        "practice)",
    )
    translation_m: tuple[float, float] = Field((0.05, 0.15), description="range of |t| (m)")
    rotation_deg: tuple[float, float] = Field(
        (5.0, 22.0),
        description="paper: range of the largest theta-u component; easy: of the rotation angle (deg)",
    )
    min_view_fraction: float = Field(
        0.6, gt=0.0, le=1.0,
        description="paper range: this fraction of the desired map's valid pixels must be in view (in the "
        "image, within the sensor's range, not hidden) from the start pose, from the scene geometry",
    )
    start: StartPose | None = Field(
        None,
        description="explicit start c*_T_c0 instead of a draw: tx ty tz (m) and theta-u x y z (deg) in "
        "the desired camera frame",
    )
    occlusion: bool = Field(
        False,
        description="the paper's second experiment: someone enters the view, removes objects and puts them "
        "back several times, one object is gone for good at the end",
    )
    max_fixation_offset: float = Field(
        0.08, gt=0.0, le=1.0,
        description="easy range: the desired view's centre stays within this normalised distance of the "
        "initial image centre (the scene stays in view)",
    )
    success_translation_m: float = Field(0.003, gt=0.0, description="ground-truth success: |t| below (m)")
    success_rotation_deg: float = Field(0.4, gt=0.0, description="... and the rotation below (deg)")
