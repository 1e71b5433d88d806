"""Seed 004 navigation system: DVG heading + IMU rate + wheel odometry + ICP motion in one UKF.

Data flow (section 3.2 of the paper): the UKF runs at the IMU / encoder rate (gyro and wheel
velocities update it); each depth frame (5 Hz in the paper) gives a DVG heading (absolute, w.r.t.
the Manhattan frame of the first frame; the UKF's predicted heading is the DVG's hint so that the
axes keep their identity through turns and gaps) and, optionally, an ICP relative motion
(mean body velocities over the frame interval). Settings come from :class:`NavigatorConfig`
(``configs/estimation/kurt2_corridor_ukf.yaml``).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from depthservo.estimation.dvg import DepthVisualGyroscope, DvgResult
from depthservo.estimation.icp_odometry import IcpOdometry, planar_motion
from depthservo.estimation.ukf import NavigationUkf, UkfNoise, wrap
from depthservo.hal.config import pydantic_to_config_error
from depthservo.hal.errors import ConfigError
from depthservo.hal.types import DepthFrame, FloatArray, ImuSample, WheelOdometry

log = logging.getLogger(__name__)


class DvgConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    enabled: bool = Field(True, description="fuse the DVG heading")
    radius: int = Field(2, ge=1, description="pixel offset of the normal differences")
    max_jump: float = Field(0.15, gt=0, description="relative depth jump marking an edge")
    inlier_deg: float = Field(12.0, gt=0, lt=45, description="normal-to-axis window (deg)")
    min_support: int = Field(30, ge=3, description="normals needed for an axis")
    sigma_floor_deg: float = Field(0.3, gt=0, description="smallest heading sigma given to the UKF (deg)")
    gate_deg: float = Field(10.0, gt=0, description="DVG headings further than this from the UKF are dropped")


class IcpConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    enabled: bool = Field(False, description="fuse ICP relative motion")
    max_range: float = Field(4.0, gt=0, description="points farther are dropped (m)")
    voxel_size: float | None = Field(None, gt=0, description="KISS-ICP voxel (m); default max_range / 100")
    subsample: int = Field(2, ge=1, description="pixel decimation (2 at 640x480, 1 at 160x120)")


class NavigatorConfig(BaseModel):
    """The ``estimation`` section of configs/estimation/kurt2_corridor_ukf.yaml."""

    model_config = ConfigDict(extra="forbid")
    rig: str | None = Field(None, description="rig YAML the estimator runs on (relative to this file)")
    ukf: dict[str, float] = Field(default_factory=dict, description="UkfNoise fields (1 sigma)")
    dvg: DvgConfig = Field(default_factory=DvgConfig)
    icp: IcpConfig = Field(default_factory=IcpConfig)

    def noise(self) -> UkfNoise:
        try:
            return UkfNoise(**self.ukf)
        except TypeError as exc:
            raise ConfigError("", "estimation.ukf", str(exc)) from exc


def load_navigator_config(path: str | Path) -> NavigatorConfig:
    """Read the ``estimation`` section of a YAML file."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
        return NavigatorConfig.model_validate(data.get("estimation", {}))
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(str(path), "", str(exc)) from exc
    except ValidationError as exc:
        raise pydantic_to_config_error(exc, str(path), "estimation") from None


class Navigator:
    """Feeds sensor data to the UKF (module doc). ``b_T_c``: camera mount on the base."""

    def __init__(self, b_T_c: FloatArray, config: NavigatorConfig | None = None) -> None:
        self.config = config or NavigatorConfig()
        c = self.config
        self.b_T_c = np.asarray(b_T_c, dtype=np.float64)
        self.ukf = NavigationUkf(noise=c.noise())
        self.dvg = DepthVisualGyroscope(
            self.b_T_c[:3, :3],
            c.dvg.radius,
            c.dvg.max_jump,
            1,
            c.dvg.inlier_deg,
            c.dvg.min_support,
            c.dvg.sigma_floor_deg,
        )
        self.icp = (
            IcpOdometry(c.icp.max_range, voxel_size=c.icp.voxel_size, subsample=c.icp.subsample)
            if c.icp.enabled
            else None
        )
        self._last_icp_t: float | None = None
        self._yaw_offset: float | None = None  # UKF yaw at the DVG's first frame
        self.last_dvg: DvgResult | None = None
        self.counts = {"dvg_ok": 0, "dvg_failed": 0, "dvg_gated": 0, "icp": 0}

    def start(self, t: float) -> None:
        self.ukf.predict_to(t)

    def on_imu(self, samples: list[ImuSample]) -> None:
        for s in samples:
            self.ukf.predict_to(s.timestamp)
            self.ukf.update_gyro(float(s.angular_velocity[2]))

    def on_wheel(self, odo: WheelOdometry) -> None:
        self.ukf.predict_to(odo.timestamp)
        self.ukf.update_wheel(odo.v, odo.omega)

    def on_depth(self, frame: DepthFrame) -> DvgResult | None:
        self.ukf.predict_to(frame.timestamp)
        result = None
        if self.config.dvg.enabled:
            result = self._dvg(frame)
        if self.icp is not None:
            step = self.icp.register(frame)
            if step is not None:
                if self._last_icp_t is not None and frame.timestamp > self._last_icp_t:
                    dx, _, dyaw = planar_motion(step.base_motion(self.b_T_c))
                    self.ukf.update_relative_motion(dx, dyaw, frame.timestamp - self._last_icp_t)
                    self.counts["icp"] += 1
                self._last_icp_t = frame.timestamp
        return result

    def _dvg(self, frame: DepthFrame) -> DvgResult:
        hint = None
        if self._yaw_offset is not None:
            hint = self.dvg.camera_attitude_from_yaw(self.ukf.yaw - self._yaw_offset)
        result = self.dvg.update(frame, hint_c0_R_c=hint)
        self.last_dvg = result
        heading = self.dvg.heading(result)
        if heading is None:
            self.counts["dvg_failed"] += 1
            return result
        if self._yaw_offset is None:
            self._yaw_offset = self.ukf.yaw  # the DVG's frame is the base heading at its first frame
        z = float(wrap(heading + self._yaw_offset))
        if abs(float(wrap(z - self.ukf.yaw))) > math.radians(self.config.dvg.gate_deg):
            self.counts["dvg_gated"] += 1
            log.debug("DVG heading %.2f deg gated", math.degrees(z))
            return result
        self.ukf.update_heading(z, result.sigma_rad)
        self.counts["dvg_ok"] += 1
        return result
