"""ICP odometry from depth frames (seed 004 uses ICP to correct the distance the wheels overestimate).

A thin wrapper over KISS-ICP (point-to-point ICP against a local voxel map). REFERENCE.md facts:
a bare ``KISSConfig()`` leaves ``voxel_size`` None (set here to max_range / 100 unless given),
depth cameras pass ``np.array([])`` timestamps, and deskew stays off (equal timestamps with deskew
on abort the process). Frames are back-projected after a ``subsample`` x ``subsample`` decimation.

Poses: KISS-ICP's ``last_pose`` is c0_T_c (camera at the first frame -> camera now); the relative
motion of a step is c_prev_T_c = (c0_T_c_prev)^-1 c0_T_c. With a mount b_T_c, the base motion is
b_prev_T_b = b_T_c c_prev_T_c (b_T_c)^-1. KISS-ICP's adaptive correspondence threshold starts at
2 m (made for lidar); for an indoor depth camera it starts here at ``initial_threshold`` = 0.3 m
(or stays at ``fixed_threshold``). One registration thread by default (``max_threads``; 0 = all
cores): on a machine shared with a simulator the thread pool only adds contention.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from depthservo.hal.errors import MissingDependencyError
from depthservo.hal.types import DepthFrame, FloatArray

log = logging.getLogger(__name__)


def depth_to_points(frame: DepthFrame, subsample: int = 2, max_range: float | None = None) -> FloatArray:
    """Valid pixels of every ``subsample``-th row/column back-projected to (N, 3) camera points."""
    k = frame.intrinsics
    d = frame.depth[::subsample, ::subsample].astype(np.float64)
    x, y = k.normalised_grid()
    x, y = x[::subsample, ::subsample], y[::subsample, ::subsample]
    valid = np.isfinite(d) & (d > 0)
    if max_range is not None:
        valid &= d <= max_range
    z = d[valid]
    return np.column_stack([x[valid] * z, y[valid] * z, z])


@dataclass(frozen=True)
class IcpStep:
    """Result of one registration: c_prev_T_c, c0_T_c, points registered, timestamp."""

    c_prev_T_c: FloatArray
    c0_T_c: FloatArray
    n_points: int
    timestamp: float

    def base_motion(self, b_T_c: FloatArray) -> FloatArray:
        """b_prev_T_b for a camera mounted at b_T_c."""
        return b_T_c @ self.c_prev_T_c @ np.linalg.inv(b_T_c)


def planar_motion(b_prev_T_b: FloatArray) -> tuple[float, float, float]:
    """(dx, dy, dyaw) of a relative base pose."""
    return float(b_prev_T_b[0, 3]), float(b_prev_T_b[1, 3]), math.atan2(b_prev_T_b[1, 0], b_prev_T_b[0, 0])


class IcpOdometry:
    """KISS-ICP over depth frames (module doc)."""

    def __init__(
        self,
        max_range: float = 5.0,
        min_range: float = 0.3,
        voxel_size: float | None = None,
        subsample: int = 2,
        min_points: int = 100,
        initial_threshold: float = 0.3,
        fixed_threshold: float | None = None,
        max_threads: int = 1,
        max_iterations: int = 500,
        max_points_per_voxel: int = 20,
    ) -> None:
        try:
            from kiss_icp.config import KISSConfig
            from kiss_icp.kiss_icp import KissICP
        except ImportError as exc:  # pragma: no cover - kiss-icp is a declared dependency
            raise MissingDependencyError("kiss-icp is needed for ICP odometry") from exc
        config = KISSConfig()
        config.data.max_range = max_range
        config.data.min_range = min_range
        config.data.deskew = False
        config.mapping.voxel_size = voxel_size if voxel_size is not None else max_range / 100.0
        config.adaptive_threshold.initial_threshold = initial_threshold
        config.adaptive_threshold.fixed_threshold = fixed_threshold
        config.registration.max_num_threads = max_threads
        config.registration.max_num_iterations = max_iterations
        config.mapping.max_points_per_voxel = max_points_per_voxel
        self.config = config
        self._icp = KissICP(config)
        self.subsample = subsample
        self.min_points = min_points
        self.max_range = max_range
        self.frames = 0

    def register(self, frame: DepthFrame, guess: FloatArray | None = None) -> IcpStep | None:
        """Register a frame; None (and nothing changes) when it has fewer than ``min_points`` points.

        ``guess``: the camera motion c_prev_T_c predicted by other sensors since the last registered
        frame (for example wheel odometry and a gyro), the initial guess of the alignment instead of
        KISS-ICP's constant-velocity model. Along a corridor, where walls and floor leave the
        motion along it unobservable, the alignment then stays at the guess there instead of at the
        previous velocity."""
        pts = depth_to_points(frame, self.subsample, self.max_range)
        if len(pts) < self.min_points:
            log.debug("ICP: frame %d has %d points, skipped", frame.sequence, len(pts))
            return None
        prev = self._icp.last_pose.copy()
        if guess is not None:
            self._icp.last_delta = np.asarray(guess, dtype=np.float64)
        self._icp.register_frame(pts, np.array([]))
        pose = np.array(self._icp.last_pose, dtype=np.float64)
        self.frames += 1
        return IcpStep(np.linalg.inv(prev) @ pose, pose, len(pts), frame.timestamp)
