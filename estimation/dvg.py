"""Depth visual gyroscope (DVG, seed 004 section 3.1): camera rotation from a single depth image.

Each frame gives the Manhattan rotation c_R_m (see :mod:`depthservo.estimation.planes`; the vanishing
directions K^-1 V of Eq. 1, V = K R). The scene's Manhattan frame m is fixed, so

    relative rotation      c_prev_R_c = c_prev_R_m (c_R_m)^T
    absolute attitude      c0_R_c     = c0_R_m (c_R_m)^T      (w.r.t. the first frame's Manhattan frame)

and the absolute attitude does not accumulate error (the paper's point: "the attitude estimation
error does not suffer from previous measurement"), as long as the axes' identity is tracked
(disambiguation against the previous estimate, or a predicted attitude from an IMU / filter when
frames were missed). Heading = yaw of the carrying base: with c_R_b (camera mount),
b0_R_b = b_R_c c0_R_c c_R_b and yaw = atan2(R[1,0], R[0,0]) (pitch/roll of Eq. 3 are the mount's).

Status: ``OK`` when at least 2 orthogonal plane families are seen, ``ONE_PLANE`` (rotation about
the single normal unobservable), ``NO_PLANES``; no rotation is returned then.
"""

from __future__ import annotations

import enum
import math
import time
from dataclasses import dataclass, field

import numpy as np

from depthservo.estimation.heading import DvgStatus as HeadingStatus
from depthservo.estimation.heading import HeadingObservation
from depthservo.estimation.planes import ManhattanFrame, depth_normals, manhattan_frame
from depthservo.hal.types import DepthFrame, FloatArray


class DvgStatus(enum.Enum):
    OK = "ok"
    ONE_PLANE = "one_plane"
    NO_PLANES = "no_planes"


@dataclass(frozen=True)
class DvgResult:
    """One DVG measurement.

    ``c_prev_R_c``: rotation since the last OK frame; ``c0_R_c``: attitude w.r.t. the first OK
    frame; ``support``: normals voting for the Manhattan axes; ``spread_deg``: mean RMS angle of the
    voters to their axes; ``sigma_rad``: a 1-sigma angle uncertainty, 10 spread / sqrt(support)
    (neighbouring normals share pixels and sensor errors, so they are far from independent: the
    factor 10 is a heuristic inflation), floored at ``sigma_floor_deg``.
    """

    status: DvgStatus
    timestamp: float
    c_R_m: FloatArray | None = None
    c_prev_R_c: FloatArray | None = None
    c0_R_c: FloatArray | None = None
    support: int = 0
    spread_deg: float = math.nan
    sigma_rad: float = math.inf
    manhattan: ManhattanFrame | None = field(default=None, repr=False)

    @property
    def ok(self) -> bool:
        return self.status is DvgStatus.OK


def rotation_angle_deg(r: FloatArray) -> float:
    """Angle of a rotation matrix (deg)."""
    return math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(r)) - 1.0) / 2.0))))


def yaw_of(r: FloatArray) -> float:
    """Yaw (rad) of a rotation about z: atan2(R[1,0], R[0,0])."""
    return math.atan2(float(r[1, 0]), float(r[0, 0]))


def rot_z(yaw: float) -> FloatArray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class DepthVisualGyroscope:
    """Tracks the Manhattan frame over depth frames (module doc).

    ``b_R_c``: rotation of the camera in the base frame (mount) for :meth:`heading`;
    ``radius``, ``max_jump``, ``step``: normal estimation; ``inlier_deg``, ``min_support``: axes.
    """

    def __init__(
        self,
        b_R_c: FloatArray | None = None,
        radius: int = 2,
        max_jump: float = 0.15,
        step: int = 1,
        inlier_deg: float = 12.0,
        min_support: int = 30,
        sigma_floor_deg: float = 0.2,
    ) -> None:
        self.b_R_c = np.eye(3) if b_R_c is None else np.asarray(b_R_c, dtype=np.float64)[:3, :3]
        self.radius, self.max_jump, self.step = radius, max_jump, step
        self.inlier_deg, self.min_support = inlier_deg, min_support
        self.sigma_floor = math.radians(sigma_floor_deg)
        self.c0_R_m: FloatArray | None = None
        self.last_c_R_m: FloatArray | None = None

    def reset(self) -> None:
        self.c0_R_m = None
        self.last_c_R_m = None

    def predicted_c_R_m(self, c0_R_c: FloatArray) -> FloatArray | None:
        """c_R_m predicted from an attitude c0_R_c (e.g. integrated gyro): (c0_R_c)^T c0_R_m."""
        return None if self.c0_R_m is None else c0_R_c.T @ self.c0_R_m

    def camera_attitude_from_yaw(self, yaw: float) -> FloatArray:
        """c0_R_c of a base that turned by ``yaw`` about its z axis: c_R_b Rz(yaw) b_R_c."""
        return self.b_R_c.T @ rot_z(yaw) @ self.b_R_c

    def update_normals(
        self, normals: FloatArray, timestamp: float = 0.0, hint_c0_R_c: FloatArray | None = None
    ) -> DvgResult:
        """One measurement from normals (camera frame); ``hint_c0_R_c`` predicts the attitude."""
        reference = self.last_c_R_m
        if hint_c0_R_c is not None and self.c0_R_m is not None:
            reference = self.predicted_c_R_m(hint_c0_R_c)
        mf = manhattan_frame(normals, reference, self.inlier_deg, self.min_support)
        if not mf.ok or mf.c_R_m is None:
            status = DvgStatus.ONE_PLANE if mf.axes_seen == 1 else DvgStatus.NO_PLANES
            return DvgResult(status, timestamp, manhattan=mf)
        c_R_m = mf.c_R_m
        if self.c0_R_m is None:
            self.c0_R_m = c_R_m
        prev = self.last_c_R_m if self.last_c_R_m is not None else c_R_m
        support = sum(mf.support)
        spreads = [s for s, k in zip(mf.spread_deg, mf.support, strict=True) if k > 0]
        spread = float(np.mean(spreads))
        sigma = max(self.sigma_floor, math.radians(spread) / math.sqrt(max(support, 1)) * 10.0)
        self.last_c_R_m = c_R_m
        return DvgResult(
            DvgStatus.OK,
            timestamp,
            c_R_m=c_R_m,
            c_prev_R_c=prev @ c_R_m.T,
            c0_R_c=self.c0_R_m @ c_R_m.T,
            support=support,
            spread_deg=spread,
            sigma_rad=sigma,
            manhattan=mf,
        )

    def update(self, frame: DepthFrame, hint_c0_R_c: FloatArray | None = None) -> DvgResult:
        """One measurement from a depth frame."""
        normals, _ = depth_normals(frame.depth, frame.intrinsics, self.radius, self.max_jump, self.step)
        return self.update_normals(normals, frame.timestamp, hint_c0_R_c)

    def heading(self, result: DvgResult) -> float | None:
        """Yaw (rad) of the base w.r.t. its pose at the first OK frame, or None."""
        if result.c0_R_c is None:
            return None
        b0_R_b = self.b_R_c @ result.c0_R_c @ self.b_R_c.T
        return yaw_of(b0_R_b)


def quarter_wrap(a: float) -> float:
    """Angle to [-pi/4, pi/4): the offset from the nearest multiple of pi/2."""
    return (a + math.pi / 4) % (math.pi / 2) - math.pi / 4


class ManhattanHeading:
    """The normals-based Manhattan frame as a heading sensor beside the paper's vanishing-point
    DVG: the base's yaw relative to the nearest horizontal Manhattan axis, in [-pi/4, pi/4).

    From c_R_m (:func:`~depthservo.estimation.planes.manhattan_frame`, no disambiguation needed
    here): b_R_m = b_R_c c_R_m; the axis nearest the base's z is the vertical one (more than
    ``max_tilt_deg`` off: ``rejected``), a horizontal axis a gives yaw_rel = -atan2(a_y, a_x) modulo
    pi/2. ``too_few_planes`` when fewer than two axes are seen. The reference direction is kept by
    :class:`~depthservo.estimation.heading.ReferenceDirection`, as for the paper's DVG. At most
    ``max_normals`` normals (a random subset) vote, which bounds the cost at any resolution.
    """

    def __init__(
        self,
        b_R_c: FloatArray,
        radius: int = 2,
        max_jump: float = 0.15,
        step: int = 2,
        inlier_deg: float = 12.0,
        min_support: int = 30,
        sigma_floor_deg: float = 0.3,
        max_tilt_deg: float = 5.0,
        max_normals: int = 4000,
        seed: int = 0,
    ) -> None:
        self.max_normals = max_normals
        self.rng = np.random.default_rng(seed)
        self.b_R_c = np.asarray(b_R_c, dtype=np.float64)[:3, :3]
        self.radius, self.max_jump, self.step = radius, max_jump, step
        self.inlier_deg, self.min_support = inlier_deg, min_support
        self.sigma_floor = math.radians(sigma_floor_deg)
        self.max_tilt = math.radians(max_tilt_deg)

    def update(self, frame: DepthFrame) -> HeadingObservation:
        tic = time.perf_counter()
        normals, _ = depth_normals(frame.depth, frame.intrinsics, self.radius, self.max_jump, self.step)
        if len(normals) > self.max_normals:  # a random subset votes as well, at a fixed cost
            normals = normals[self.rng.choice(len(normals), self.max_normals, replace=False)]
        mf = manhattan_frame(normals, None, self.inlier_deg, self.min_support)
        t = frame.timestamp
        if not mf.ok or mf.c_R_m is None:
            return HeadingObservation(HeadingStatus.TOO_FEW_PLANES, t, ms=(time.perf_counter() - tic) * 1e3)
        b_R_m = self.b_R_c @ mf.c_R_m
        vertical = int(np.argmax(np.abs(b_R_m[2])))
        tilt = math.acos(min(1.0, abs(float(b_R_m[2, vertical]))))
        ms = (time.perf_counter() - tic) * 1e3
        if tilt > self.max_tilt:
            return HeadingObservation(HeadingStatus.REJECTED, t, ms=ms)
        axis = b_R_m[:, (vertical + 1) % 3]
        yaw_rel = quarter_wrap(-math.atan2(float(axis[1]), float(axis[0])))
        support = sum(mf.support)
        spreads = [s for s, k in zip(mf.spread_deg, mf.support, strict=True) if k > 0]
        spread = math.radians(float(np.mean(spreads)))
        sigma = max(self.sigma_floor, spread / math.sqrt(max(support, 1)) * 10.0)
        return HeadingObservation(HeadingStatus.FOUND, t, yaw_rel, sigma, ms)
