"""The baselines of the paper's figure 6 beside the fused filter, fed the very same inputs.

Chen, Chai & Roth (J. Intell. Robot. Syst. 2015), figure 6d compares the trajectory of the full
system with the encoders alone and with "similar system model which does not use DVG heading
estimation" (:class:`~depthservo.estimation.paper_navigator.PaperNavigator` with
``heading="none"``). Here, besides those:

* :class:`EncoderOdometry` -- encoders only: x += d cos(yaw + dyaw / 2), yaw += dyaw from the
  wheels (turns on the spot of a skid-steered base slip, so the heading drifts);
* :class:`Gyrodometry` -- encoders + IMU: the distance from the encoders, the heading from the
  bias-corrected gyro (the bias measured at rest at the start), no filter;

The project's earlier 6-state planar UKF (wheel velocities and the gyro rate as measurements,
DVG heading, ICP relative motion) was run beside these on the 61 m loop (0.36 m/s) and won nowhere (end
error 0.139 m against the full filter's 0.136 m, heading RMS 0.54 deg against 0.15 deg), so it
was removed.

Every method has ``predict(step)``, ``on_frame(features, imu_heading)`` and ``pose()``.
"""

from __future__ import annotations

import math

import numpy as np

from depthservo.estimation.heading import wrap
from depthservo.estimation.paper_navigator import FrameFeatures, FrameOutcome, MotionStep
from depthservo.hal.types import FloatArray


class EncoderOdometry:
    """Dead reckoning from the wheel encoders alone."""

    def __init__(self) -> None:
        self.x = self.y = self.yaw = 0.0

    def predict(self, step: MotionStep) -> None:
        mid = self.yaw + step.dyaw_odo / 2
        self.x += step.d * math.cos(mid)
        self.y += step.d * math.sin(mid)
        self.yaw = wrap(self.yaw + step.dyaw_odo)

    def on_frame(self, features: FrameFeatures, imu_heading: float) -> FrameOutcome:
        return FrameOutcome()

    def pose(self) -> tuple[float, float, float]:
        return self.x, self.y, self.yaw


class Gyrodometry(EncoderOdometry):
    """Encoder distance along the bias-corrected gyro heading."""

    def __init__(self, bias: FloatArray | None = None) -> None:
        super().__init__()
        self.bias = np.zeros(3) if bias is None else np.asarray(bias, dtype=np.float64)

    def predict(self, step: MotionStep) -> None:
        if step.rates is None:
            super().predict(step)
            return
        dyaw = float(step.rates[2] - self.bias[2]) * step.dt
        mid = self.yaw + dyaw / 2
        self.x += step.d * math.cos(mid)
        self.y += step.d * math.sin(mid)
        self.yaw = wrap(self.yaw + dyaw)
