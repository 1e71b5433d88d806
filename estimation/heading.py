"""What a depth visual gyroscope gives the filter, and the reference direction it is measured from.

A DVG of a Manhattan scene measures the heading of the base relative to the corridor it looks
along, ``yaw_rel`` (the paper's vanishing-point DVG: within the field of view; the normals-based
Manhattan frame: within +-pi/4 of an axis). Which corridor that is -- the reference direction --
changes by +-pi/2 at every sharp turn. Chen, Chai & Roth (J. Intell. Robot. Syst. 2015, section
3.2): "the reference direction for DVG will be set with the offset (pi/2 or -pi/2 etc.) if a sharp
turn of the robot is detected by IMU". :class:`ReferenceDirection` keeps

    yaw = axis + k pi/2 + yaw_rel

with ``axis`` the heading of the first corridor (set by the first measurement from the filter's
heading at that time) and k the current reference, the one that brings the measurement nearest
to a predicted heading:

* ``imu`` (the paper): the heading at the last accepted measurement plus the IMU's rotation since
  then (bias-corrected gyro integration): k steps by +-1 when the IMU shows a turn past pi/4 from
  the last reference;
* ``prediction``: the filter's own predicted heading.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

HALF_PI = math.pi / 2


def wrap(a: float) -> float:
    """Angle to (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))


class DvgStatus(StrEnum):
    """Outcome of a depth visual gyroscope on one frame."""

    FOUND = "found"
    TOO_FEW_PLANES = "too_few_planes"
    REJECTED = "rejected"


@dataclass(frozen=True)
class HeadingObservation:
    """One frame's heading measurement: base yaw relative to the corridor axis (rad), 1-sigma (rad)."""

    status: DvgStatus
    timestamp: float
    yaw_rel: float = math.nan
    sigma: float = math.inf
    ms: float = math.nan

    @property
    def ok(self) -> bool:
        return self.status is DvgStatus.FOUND


class ReferenceMode(StrEnum):
    IMU = "imu"
    PREDICTION = "prediction"


class ReferenceDirection:
    """The +-pi/2 reference bookkeeping of the module doc."""

    def __init__(self, mode: ReferenceMode | str = ReferenceMode.IMU) -> None:
        self.mode = ReferenceMode(mode)
        self.axis: float | None = None
        self.k = 0
        self.changes = 0
        self._anchor: tuple[float, float] | None = None  # (IMU heading, absolute heading)

    def absolute(self, yaw_rel: float, predicted_yaw: float, imu_heading: float) -> float:
        """The measurement as an absolute heading (rad) in the filter's frame."""
        if self.axis is None:
            self.axis = wrap(predicted_yaw - yaw_rel)
        guess = predicted_yaw
        if self.mode is ReferenceMode.IMU and self._anchor is not None:
            guess = self._anchor[1] + (imu_heading - self._anchor[0])
        k = round(wrap(guess - self.axis - yaw_rel) / HALF_PI) % 4
        if k != self.k:
            self.changes += 1
            self.k = k
        return wrap(self.axis + k * HALF_PI + yaw_rel)

    def confirm(self, absolute_yaw: float, imu_heading: float) -> None:
        """The filter accepted ``absolute_yaw``: the IMU prediction restarts from it."""
        self._anchor = (imu_heading, absolute_yaw)
