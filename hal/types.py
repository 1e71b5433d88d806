"""Value types that cross every interface: frames, joint states, twists, poses, IMU samples.

All values are validated on construction; a bad value raises :class:`depthservo.hal.errors.ValidationError`
naming the field and the reason. Units are SI: metres, radians, seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from depthservo.hal.errors import ValidationError

FloatArray = NDArray[np.float64]


def _as_vector(type_name: str, name: str, value: object, size: int | None = None) -> FloatArray:
    """A read-only float64 vector of real numbers (strings and booleans are not numbers here)."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "iuf":
            raise ValidationError(type_name, name, f"not numeric (array of {value.dtype})")
    elif isinstance(value, (list, tuple)):
        for x in value:
            if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, float, np.integer, np.floating)):
                raise ValidationError(type_name, name, f"not numeric ({x!r})")
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ValidationError(type_name, name, f"not numeric ({exc})") from None
    if arr.ndim != 1 or (size is not None and arr.shape[0] != size):
        want = f"({size},)" if size is not None else "a 1-D vector"
        raise ValidationError(type_name, name, f"shape {arr.shape}, expected {want}")
    if not np.all(np.isfinite(arr)):
        raise ValidationError(type_name, name, "contains NaN or infinity")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics: pixel (u, v) = (fx x + cx, fy y + cy) for normalised (x, y) = (X/Z, Y/Z)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValidationError("CameraIntrinsics", name, f"must be a finite number, got {v!r}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValidationError("CameraIntrinsics", "fx/fy", "focal lengths must be positive")
        for name in ("width", "height"):
            v = getattr(self, name)
            if not isinstance(v, int) or v <= 0:
                raise ValidationError("CameraIntrinsics", name, f"must be a positive int, got {v!r}")
        if not all(math.isfinite(d) for d in self.distortion):
            raise ValidationError("CameraIntrinsics", "distortion", "contains NaN or infinity")

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape (rows, cols)."""
        return (self.height, self.width)

    @property
    def K(self) -> FloatArray:
        """3x3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> CameraIntrinsics:
        """Intrinsics of the same camera sampled to another resolution (pixel centres kept)."""
        sx, sy = width / self.width, height / self.height
        return CameraIntrinsics(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=width,
            height=height,
            distortion=self.distortion,
        )

    def normalised_grid(self) -> tuple[FloatArray, FloatArray]:
        """Normalised coordinates x = (u - cx)/fx, y = (v - cy)/fy of every pixel, shape (h, w)."""
        u = (np.arange(self.width, dtype=np.float64) - self.cx) / self.fx
        v = (np.arange(self.height, dtype=np.float64) - self.cy) / self.fy
        return np.broadcast_to(u, self.shape), np.broadcast_to(v[:, None], self.shape)


@dataclass(frozen=True)
class DepthFrame:
    """One depth image: float32 metres, 0 where there is no measurement.

    ``amplitude`` (time-of-flight amplitude or IR intensity, float32, same shape) and ``color``
    (uint8 RGB, shape (h, w, 3)) are optional.
    """

    depth: NDArray[np.float32]
    intrinsics: CameraIntrinsics
    timestamp: float
    frame_id: str = "camera"
    sequence: int = 0
    amplitude: NDArray[np.float32] | None = None
    color: NDArray[np.uint8] | None = None

    def __post_init__(self) -> None:
        d = self.depth
        if not isinstance(d, np.ndarray):
            raise ValidationError("DepthFrame", "depth", f"must be a numpy array, got {type(d).__name__}")
        if d.dtype != np.float32:
            raise ValidationError("DepthFrame", "depth", f"dtype {d.dtype}, expected float32 metres")
        if d.shape != self.intrinsics.shape:
            raise ValidationError(
                "DepthFrame", "depth", f"shape {d.shape} differs from intrinsics {self.intrinsics.shape}"
            )
        if not math.isfinite(self.timestamp):
            raise ValidationError("DepthFrame", "timestamp", "must be finite")
        if self.sequence < 0:
            raise ValidationError("DepthFrame", "sequence", "must be >= 0")
        if self.amplitude is not None and (
            self.amplitude.shape != d.shape or self.amplitude.dtype != np.float32
        ):
            raise ValidationError("DepthFrame", "amplitude", "must be float32 with the depth's shape")
        if self.color is not None and (
            self.color.shape != (*d.shape, 3) or self.color.dtype != np.uint8
        ):
            raise ValidationError("DepthFrame", "color", f"must be uint8 of shape {(*d.shape, 3)}")

    @property
    def valid_mask(self) -> NDArray[np.bool_]:
        """Pixels that hold a measurement (finite and > 0)."""
        return np.isfinite(self.depth) & (self.depth > 0)

    @property
    def valid_fraction(self) -> float:
        return float(self.valid_mask.mean())


class Frame(StrEnum):
    """Frames a twist can be expressed in."""

    BASE = "base"
    END_EFFECTOR = "end_effector"
    CAMERA = "camera"


@dataclass(frozen=True)
class Twist:
    """A spatial velocity (vx, vy, vz, wx, wy, wz) in m/s and rad/s, expressed in ``frame``."""

    vector: FloatArray
    frame: Frame = Frame.CAMERA

    def __post_init__(self) -> None:
        object.__setattr__(self, "vector", _as_vector("Twist", "vector", self.vector, 6))
        try:
            object.__setattr__(self, "frame", Frame(self.frame))
        except ValueError:
            allowed = ", ".join(f.value for f in Frame)
            raise ValidationError("Twist", "frame", f"{self.frame!r} (allowed: {allowed})") from None

    @classmethod
    def zero(cls, frame: Frame = Frame.CAMERA) -> Twist:
        return cls(np.zeros(6), frame)

    @property
    def linear(self) -> FloatArray:
        return self.vector[:3]

    @property
    def angular(self) -> FloatArray:
        return self.vector[3:]


@dataclass(frozen=True)
class Pose:
    """Rigid transform ``a_T_b``: the pose of frame ``child`` (b) in frame ``parent`` (a)."""

    matrix: FloatArray
    parent: str = "base"
    child: str = "end_effector"

    def __post_init__(self) -> None:
        m = np.array(self.matrix, dtype=np.float64)
        if m.shape != (4, 4):
            raise ValidationError("Pose", "matrix", f"shape {m.shape}, expected (4, 4)")
        if not np.all(np.isfinite(m)):
            raise ValidationError("Pose", "matrix", "contains NaN or infinity")
        r = m[:3, :3]
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise ValidationError("Pose", "matrix", "rotation block is not a rotation matrix")
        if not np.allclose(m[3], [0, 0, 0, 1]):
            raise ValidationError("Pose", "matrix", "last row must be (0, 0, 0, 1)")
        m.setflags(write=False)
        object.__setattr__(self, "matrix", m)

    @property
    def rotation(self) -> FloatArray:
        return self.matrix[:3, :3]

    @property
    def translation(self) -> FloatArray:
        return self.matrix[:3, 3]

    def inverse(self) -> Pose:
        r, t = self.rotation, self.translation
        m = np.eye(4)
        m[:3, :3] = r.T
        m[:3, 3] = -r.T @ t
        return Pose(m, self.child, self.parent)

    def __matmul__(self, other: Pose) -> Pose:
        if self.child != other.parent:
            raise ValidationError(
                "Pose", "parent", f"cannot chain {self.parent}_T_{self.child} with "
                f"{other.parent}_T_{other.child}"
            )
        return Pose(self.matrix @ other.matrix, self.parent, other.child)


@dataclass(frozen=True)
class JointState:
    """Joint positions (rad), velocities (rad/s) and optionally efforts (N m) at ``timestamp``."""

    position: FloatArray
    velocity: FloatArray
    timestamp: float = 0.0
    effort: FloatArray | None = None
    names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        pos = _as_vector("JointState", "position", self.position)
        object.__setattr__(self, "position", pos)
        object.__setattr__(
            self, "velocity", _as_vector("JointState", "velocity", self.velocity, pos.shape[0])
        )
        if self.effort is not None:
            object.__setattr__(
                self, "effort", _as_vector("JointState", "effort", self.effort, pos.shape[0])
            )
        if self.names and len(self.names) != pos.shape[0]:
            raise ValidationError("JointState", "names", f"{len(self.names)} names for {pos.shape[0]} joints")
        if not math.isfinite(self.timestamp):
            raise ValidationError("JointState", "timestamp", "must be finite")

    @property
    def dof(self) -> int:
        return int(self.position.shape[0])


@dataclass(frozen=True)
class ImuSample:
    """Angular rate (rad/s) and specific force (m/s^2) in the IMU frame; optional orientation."""

    angular_velocity: FloatArray
    linear_acceleration: FloatArray
    timestamp: float
    orientation_xyzw: FloatArray | None = None
    frame_id: str = "imu"

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "angular_velocity", _as_vector("ImuSample", "angular_velocity", self.angular_velocity, 3)
        )
        object.__setattr__(
            self,
            "linear_acceleration",
            _as_vector("ImuSample", "linear_acceleration", self.linear_acceleration, 3),
        )
        if self.orientation_xyzw is not None:
            q = _as_vector("ImuSample", "orientation_xyzw", self.orientation_xyzw, 4)
            if abs(np.linalg.norm(q) - 1.0) > 1e-3:
                raise ValidationError("ImuSample", "orientation_xyzw", "quaternion is not unit length")
            object.__setattr__(self, "orientation_xyzw", q)
        if not math.isfinite(self.timestamp):
            raise ValidationError("ImuSample", "timestamp", "must be finite")


@dataclass(frozen=True)
class WheelOdometry:
    """Encoder reading of a differential-drive base and the planar odometry integrated from it.

    ``ticks`` are the cumulative counts of the (left, right) wheels; ``x, y, yaw`` the pose of the
    base in its odometry frame; ``v`` (m/s) and ``omega`` (rad/s) the measured body velocities.
    """

    ticks: tuple[int, int]
    x: float
    y: float
    yaw: float
    v: float
    omega: float
    timestamp: float
    extra: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if len(self.ticks) != 2 or not all(isinstance(t, (int, np.integer)) for t in self.ticks):
            raise ValidationError("WheelOdometry", "ticks", "must be two integers (left, right)")
        for name in ("x", "y", "yaw", "v", "omega", "timestamp"):
            if not math.isfinite(getattr(self, name)):
                raise ValidationError("WheelOdometry", name, "must be finite")
