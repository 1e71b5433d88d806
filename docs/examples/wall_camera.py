"""A complete depthservo backend: a depth camera that sees a flat wall."""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from depthservo.hal.clock import Clock
from depthservo.hal.interfaces import DepthCamera
from depthservo.hal.rig import BuiltFromParams
from depthservo.hal.types import CameraIntrinsics, DepthFrame


class WallParams(BaseModel):
    model_config = ConfigDict(extra="forbid")  # a typo in the rig file is an error
    distance_m: float = Field(1.5, gt=0, description="distance of the wall (m)")
    width: int = Field(64, gt=0, description="image width (px)")
    height: int = Field(48, gt=0, description="image height (px)")
    rate_hz: float = Field(30.0, gt=0, description="frame rate (Hz)")


class WallCamera(BuiltFromParams, DepthCamera):
    """Frame k of the wall is due at k / rate_hz on the device's clock (lockstep in tests)."""

    Params = WallParams  # validated once, when the rig is read; build() gets the instance

    def __init__(self, name: str, params: WallParams, clock: Clock | None = None) -> None:
        super().__init__(name, clock)
        self.params = params
        w, h = params.width, params.height
        self._intrinsics = CameraIntrinsics(0.8 * w, 0.8 * w, (w - 1) / 2, (h - 1) / 2, w, h)

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intrinsics

    @property
    def rate_hz(self) -> float:
        return self.params.rate_hz

    def _read_frame(self, timeout: float | None) -> DepthFrame:
        t = self.clock.now()
        depth = np.full(self._intrinsics.shape, self.params.distance_m, np.float32)
        return DepthFrame(depth, self._intrinsics, t, sequence=int(t * self.params.rate_hz + 1e-9))
