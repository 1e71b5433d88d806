"""``navigator``: the seed-004 navigation filter as a controller type, so that it runs wherever a
controller runs -- in an experiment, in-process, or as a Zenoh service (``depthservo run`` on a rig
with ``transport: {type: zenoh}``) that subscribes to a base, an IMU and a camera served by another
process and publishes the pose.

Why inside the controller framework: a :class:`~depthservo.controllers.controller.ServoTask` is a
sensor, a pure step function, an actuator and a period, which is exactly a navigator that reads its
sensors at the IMU rate and updates an estimate. The step function (:class:`NavigatorLaw`) is pure
(no I/O); its :class:`~depthservo.controllers.base.LawOutput` carries no command (the navigator
drives nothing: :class:`NoActuator`) and the pose in ``info`` (x, y, yaw and their sigmas), which
the controller service publishes with every status on ``<ns>/ctl/navigator/status``. The reference
is the start pose of the navigation frame ({x, y, yaw}: a ``retarget`` re-initialises the filter
there); start / stop / info work as for any controller. The stop policy never ends a run by itself.

Chen, Chai & Roth, "A single frame depth visual gyroscope and its integration for robot navigation
and mapping in structured indoor environments", J. Intell. Robot. Syst. 2015 (section 3.2); the
parts are in :mod:`depthservo.estimation.paper_navigator`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from depthservo.controllers.base import LawOutput, StepStatus
from depthservo.controllers.controller import RetargetRequest, ServoTask
from depthservo.controllers.task import StopPolicy
from depthservo.estimation.paper_navigator import (
    FrameProcessor,
    InputSync,
    NavigatorSettings,
    PaperNavigator,
)
from depthservo.hal.config import TransformConfig
from depthservo.hal.errors import ConfigError, DeviceTimeout, ProtocolError
from depthservo.hal.interfaces import DepthCamera, Device, Imu, WheeledBase
from depthservo.hal.types import DepthFrame, ImuSample, WheelOdometry

#: The KURT2 rig's Kinect: 0.45 m above the floor, 0.10 m ahead, looking along the base's x axis.
KURT2_CAMERA_MOUNT = TransformConfig(translation=(0.10, 0.0, 0.45), rpy_deg=(-90.0, 0.0, -90.0))


@dataclass(frozen=True)
class NavMeasurement:
    """What the navigator reads in one step: new IMU samples, the latest odometry, a new frame."""

    t: float
    imu: list[ImuSample]
    odometry: WheelOdometry | None
    frame: DepthFrame | None


@dataclass(frozen=True)
class NavReference:
    """The pose of the base at the start, in the navigation frame (m, rad)."""

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0


class NavigatorLaw:
    """The paper's filter as a pure step (module doc): measurements in, the pose in ``info``."""

    def __init__(
        self, settings: NavigatorSettings, b_T_c: np.ndarray, b_R_imu: np.ndarray | None = None
    ) -> None:
        self.settings = settings
        self.b_T_c = b_T_c
        self.b_R_imu = b_R_imu
        self.reset()

    def reset(self) -> None:
        s = self.settings
        self.inputs = InputSync(self.b_R_imu, s.standstill_s)
        self.processor = FrameProcessor(
            self.b_T_c, s, vp=s.heading == "vp", normals=s.heading == "normals", icp=s.use_icp
        )
        self.navigator: PaperNavigator | None = None
        self.reference: NavReference | None = None
        self.last_status = "none"

    def step(self, measurement: NavMeasurement, reference: NavReference | None) -> LawOutput:
        ref = reference if reference is not None else NavReference()
        if self.reference is not None and ref != self.reference:
            self.reset()
        self.reference = ref
        m = measurement
        if m.odometry is not None:
            self.inputs.add_odometry(m.odometry)
        steps = self.inputs.add_imu(m.imu) if m.imu else self.inputs.advance(m.t) if m.odometry else []
        if self.navigator is None and self.inputs.calibrated:
            self.navigator = PaperNavigator(
                self.settings,
                self.b_T_c,
                self.settings.heading,
                self.settings.use_icp,
                self.inputs.bias,
                self.inputs.bias_sigma,
                (ref.x, ref.y, ref.yaw),
            )
        nav = self.navigator
        if nav is not None:
            for step in steps:
                nav.predict(step)
        if m.frame is not None:
            features = self.processor.process(m.frame, self.inputs.take_motion())
            if nav is not None:
                self.last_status = nav.on_frame(features, self.inputs.imu_heading).heading_status
        if nav is None:
            return LawOutput(
                StepStatus.OK, info={"calibrated": False, "x": ref.x, "y": ref.y, "yaw": ref.yaw}
            )
        x, y, yaw = nav.pose()
        p = nav.ukf.P
        c = nav.counters
        return LawOutput(
            StepStatus.OK,
            info={
                "calibrated": True,
                "x": x,
                "y": y,
                "yaw": yaw,
                "sigma_x": math.sqrt(p[0, 0]),
                "sigma_y": math.sqrt(p[1, 1]),
                "sigma_yaw": math.sqrt(p[4, 4]),
                "roll": float(nav.ukf.x[2]),
                "pitch": float(nav.ukf.x[3]),
                "dvg_used": c.dvg_used,
                "dvg_gated": c.dvg_gated,
                "icp_accepted": c.icp_accepted,
                "icp_rejected": c.icp_rejected,
                "frames": c.frames,
                "heading_status": self.last_status,
            },
        )


class NavigatorSensor:
    """Reads the base's odometry, the IMU's new samples and a new camera frame (if one arrived)."""

    rate_hz = 100.0

    def __init__(self, base: WheeledBase, imu: Imu, camera: DepthCamera) -> None:
        self.base, self.imu, self.camera = base, imu, camera
        self._last_seq: int | None = None
        self._last_stamp: float | None = None

    def read(self) -> NavMeasurement:
        odometry = self.base.odometry()
        samples = self.imu.read()
        frame: DepthFrame | None
        try:
            frame = self.camera.read(timeout=0.0)
        except DeviceTimeout:
            frame = None
        if frame is not None:
            if (frame.sequence, frame.timestamp) == (self._last_seq, self._last_stamp):
                frame = None  # the same frame again (a simulated camera between two frames)
            else:
                self._last_seq, self._last_stamp = frame.sequence, frame.timestamp
        return NavMeasurement(odometry.timestamp, samples, odometry, frame)


class NoActuator:
    """The navigator commands nothing."""

    def apply(self, out: LawOutput) -> np.ndarray:
        return np.zeros(0)

    def stop(self) -> None:
        pass


def navigator_policy() -> StopPolicy:
    """A navigator runs until it is stopped."""
    return StopPolicy(
        max_iterations=2**31 - 1,
        time_budget_s=1e9,
        stop_on_convergence=False,
        lost_steps=2**31 - 1,
        stall_steps=2**31 - 1,
        divergence_steps=2**31 - 1,
    )


class NavigatorController:
    """``navigator``: the paper's filter on a base, an IMU and a camera (module doc)."""

    roles: ClassVar[dict[str, str]] = {"base": "wheeled_base", "imu": "imu", "camera": "depth_camera"}

    class Params(BaseModel):
        model_config = ConfigDict(extra="forbid")
        law: NavigatorSettings = Field(default_factory=NavigatorSettings, description="the filter's settings")
        camera_mount: TransformConfig = Field(
            KURT2_CAMERA_MOUNT, description="base_T_camera (the base frame is on the floor, z up)"
        )
        imu_mount: TransformConfig = Field(TransformConfig(), description="base_T_imu (its rotation is used)")
        period_s: float = Field(0.01, gt=0.0, le=0.1, description="step period (the IMU's 100 Hz)")
        policy: StopPolicy = Field(default_factory=navigator_policy)

    def build(self, params: Params, devices: Mapping[str, Device]) -> ServoTask:
        base, imu, camera = devices["base"], devices["imu"], devices["camera"]
        if not (isinstance(base, WheeledBase) and isinstance(imu, Imu) and isinstance(camera, DepthCamera)):
            raise ConfigError(
                "<rig>", "controller.devices", "navigator needs a wheeled_base, an imu and a camera"
            )
        law = NavigatorLaw(params.law, params.camera_mount.matrix(), params.imu_mount.matrix()[:3, :3])
        return ServoTask(
            law, NavigatorSensor(base, imu, camera), NoActuator(), params.policy, params.period_s
        )

    def decode_reference(self, request: RetargetRequest, task: ServoTask) -> Any:
        data = request.json if isinstance(request.json, dict) else None
        if data is None:
            raise ProtocolError("controller", "navigator retarget wants {x, y, yaw} (the start pose)")
        try:
            return NavReference(
                float(data.get("x", 0.0)), float(data.get("y", 0.0)), float(data.get("yaw", 0.0))
            )
        except (TypeError, ValueError) as exc:
            raise ProtocolError("controller", f"navigator retarget wants numbers: {exc}") from None

    def reference_from_file(self, path: Path, task: ServoTask) -> Any:
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise ConfigError(str(path), "reference", f"cannot read the start pose: {exc}") from None
        return self.decode_reference(RetargetRequest(json=data), task)

    def default_reference(self, task: ServoTask) -> Any:
        return NavReference()
