"""Settings of the seed-004 experiment (the rig's ``experiment.params``)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

Method = Literal["encoders", "encoders_imu", "no_dvg", "full", "normals_dvg"]
ALL_METHODS: tuple[Method, ...] = ("encoders", "encoders_imu", "no_dvg", "full", "normals_dvg")


class NavigationParams(BaseModel):
    """The drive around the loop and the estimators that watch it (their settings are the
    ``navigator`` controller's ``controller.params.law``, the devices its ``controller.devices``)."""

    model_config = ConfigDict(extra="forbid")

    speed_m_s: float = Field(0.41, gt=0.0, le=1.0, description="cruise speed along the corridors (m/s)")
    turn_rate_rad_s: float = Field(0.4, gt=0.0, le=1.5, description="turn rate at the corners (rad/s)")
    max_distance_m: float | None = Field(
        None, gt=0.0, description="stop after this distance (a shortened run); default: the whole loop"
    )
    max_time_s: float = Field(600.0, gt=0.0, description="simulated-time budget of the run (s)")
    methods: list[Method] = Field(
        default_factory=lambda: list(ALL_METHODS), description="estimators run side by side"
    )
    map: bool = Field(True, description="write map.ply: the depth points placed with the full filter")
    map_every: int = Field(2, ge=1, description="every n-th frame goes into the map")
    map_voxel_m: float = Field(0.05, gt=0.0, description="voxel of the map (m)")
    plots: bool = Field(True, description="write the figures")
    seed: int = Field(0, ge=0, description="seed of the estimators' random sampling (MSAC)")
