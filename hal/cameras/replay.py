"""``replay``: serve a TUM RGB-D folder or a ROS 2 bag as a :class:`depthservo.hal.interfaces.DepthCamera`.

Works on depthservo recordings (``depthservo record --format tum|rosbag2|mcap``), on the real TUM
sequences as downloaded, and on rosbag2 folders / .mcap / .db3 files that any ROS 2 camera driver
wrote (:mod:`depthservo.hal.cameras.rosbag_format`; the depth, camera-info, colour and pose
topics are chosen in the params, or found as that module says).

Frames follow the device clock: with ``t0`` the clock time at ``activate()``, frame ``i`` is the
newest frame once ``clock.now() - t0 >= s_i - s_0``, where ``s_i`` is its recorded
stamp (``rate: recorded``) or ``i / rate`` (a fixed rate in Hz). The last frame is served for one
nominal period (the median recorded interval or ``1 / rate``); then the sequence starts again
(``loop: true``) or :meth:`read` raises :class:`EndOfSequence`.

Depth is ``png / depth_scale`` metres (5000 for TUM); a bag's 32FC1 images are metres, its 16UC1
images ``value / depth_scale`` (1000: millimetres). Intrinsics come from the ``intrinsics``
parameter, else from the folder's intrinsics.yaml or the bag's CameraInfo, else (TUM only) the TUM
documented defaults (fx = fy = 525, cx = 319.5, cy = 239.5 at 640x480, scaled to the image size).
Colour is the rgb.txt image (or colour message) nearest in time (within ``color_max_dt``). When
the folder has groundtruth.txt (the bag a pose topic), the camera also implements
:class:`depthservo.hal.interfaces.GroundTruth`: ``true_pose()`` is world_T_camera interpolated to the
stamp of the frame being served (linear translation, slerp rotation).
"""

from __future__ import annotations

import logging
import math
import os
from functools import lru_cache
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, PositiveFloat

from depthservo.hal.cameras import rosbag_format as bag
from depthservo.hal.cameras import tum_format as tum
from depthservo.hal.clock import Clock
from depthservo.hal.errors import DepthServoError, DeviceError
from depthservo.hal.interfaces import DepthCamera, GroundTruth
from depthservo.hal.rig import DeviceContext
from depthservo.hal.types import CameraIntrinsics, DepthFrame, Pose

log = logging.getLogger(__name__)

_EPS = 1e-6  # a frame due within a microsecond (the TUM lists' stamp resolution) is served


class EndOfSequence(DeviceError):
    """A replay without ``loop`` has served its last frame."""


class IntrinsicsOverride(BaseModel):
    """Any subset of the pinhole intrinsics; the rest comes from the folder or the TUM defaults."""

    model_config = ConfigDict(extra="forbid")
    fx: PositiveFloat | None = Field(None, description="focal length x (px)")
    fy: PositiveFloat | None = Field(None, description="focal length y (px)")
    cx: float | None = Field(None, description="principal point x (px)")
    cy: float | None = Field(None, description="principal point y (px)")
    distortion: tuple[float, ...] | None = Field(None, description="distortion coefficients")


class ReplayParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    path: str = Field(
        description="TUM RGB-D folder, rosbag2 folder, .mcap or .db3 ($VARS and ~ expanded; relative "
        "paths are relative to the rig file)"
    )
    format: Literal["auto", "tum", "rosbag2"] = Field(
        "auto", description="tum, rosbag2 (any ROS 2 bag: sqlite3 or MCAP), or auto from the path"
    )
    depth_topic: str | None = Field(None, description="bag: sensor_msgs/Image depth topic")
    camera_info_topic: str | None = Field(None, description="bag: sensor_msgs/CameraInfo topic")
    color_topic: str | None = Field(None, description="bag: colour sensor_msgs/Image topic")
    pose_topic: str | None = Field(None, description="bag: geometry_msgs/PoseStamped ground truth")
    rate: Literal["recorded"] | PositiveFloat = Field(
        "recorded", description="'recorded' (the stamps' timing) or a fixed frame rate in Hz"
    )
    loop: bool = Field(False, description="start again after the last frame instead of ending")
    intrinsics: IntrinsicsOverride | None = Field(None, description="override of the intrinsics")
    depth_scale: PositiveFloat | None = Field(
        None, description="PNG (or 16UC1) units per metre (default: intrinsics.yaml's, else 5000 as in "
        "TUM; 1000 for bags)"
    )
    color: bool = Field(True, description="serve the colour image nearest in time when rgb.txt exists")
    color_max_dt: PositiveFloat = Field(0.02, description="largest depth-colour stamp difference (s)")
    frame_id: str = Field("camera", description="frame id of the served frames")
    preload: bool = Field(False, description="decode every image at connect (validates them all)")


Sequence = tum.TumSequence | bag.BagSequence


def load_source(root: Path, params: ReplayParams) -> Sequence:
    """The TUM folder or the bag at ``root`` (``params.format``; auto: a bag when it looks like one)."""
    if params.format == "rosbag2" or (params.format == "auto" and bag.is_bag(root)):
        return bag.load_bag(
            root, params.depth_topic, params.camera_info_topic, params.color_topic, params.pose_topic,
            color=params.color,
        )
    return tum.load_sequence(root)


class ReplayCamera(DepthCamera):
    """Replays a TUM RGB-D folder or a ROS 2 bag (depth, colour, ground truth) following the device
    clock."""

    Params: ClassVar[type[ReplayParams]] = ReplayParams

    def __init__(
        self,
        name: str,
        params: ReplayParams,
        clock: Clock | None = None,
        root: Path | None = None,
        sequence: Sequence | None = None,
    ) -> None:
        super().__init__(name, clock)
        self.params = params
        self.root = root if root is not None else resolve_path(params.path)
        self.sequence = sequence if sequence is not None else load_source(self.root, params)
        if isinstance(self.sequence, bag.BagSequence):
            self.depth_scale = float(params.depth_scale or bag.MM_PER_M)
        else:
            self.depth_scale = float(params.depth_scale or self.sequence.depth_scale or tum.DEPTH_SCALE)
        stamps = self.sequence.depth_stamps
        self.stamps = stamps
        n = stamps.shape[0]
        if params.rate == "recorded":
            self.offsets = stamps - stamps[0]
            self.period = float(np.median(np.diff(stamps))) if n > 1 else 1.0 / 30.0
        else:
            self.period = 1.0 / float(params.rate)
            self.offsets = np.arange(n, dtype=np.float64) * self.period
        self.loop_length = float(self.offsets[-1] + self.period)
        if isinstance(self.sequence, bag.BagSequence):
            rgb_stamps = self.sequence.color_stamps_ns.astype(np.float64) * 1e-9
        else:
            rgb_stamps = np.array([e.stamp for e in self.sequence.rgb])
        self.color_index = (
            tum.associate_nearest(stamps, rgb_stamps, params.color_max_dt)
            if params.color and rgb_stamps.size
            else np.full(n, -1, dtype=np.int64)
        )
        self._intrinsics = self._resolve_intrinsics()
        self._t0 = 0.0  # clock time of frame 0, set by activate()
        self._decode = lru_cache(maxsize=2)(self._decode_uncached)
        self._preloaded: dict[int, tuple[NDArray[np.float32], NDArray[np.uint8] | None]] = {}
        self.poses: NDArray[np.float64] | None = None
        self.pose_valid: NDArray[np.bool_] | None = None
        gt = self.sequence.groundtruth
        if gt is not None:
            self.poses, self.pose_valid = gt.interpolate(stamps)
            if not np.all(self.pose_valid):
                log.warning(
                    "%s: %d of %d frames lie outside groundtruth.txt's time span",
                    name, int(np.count_nonzero(~self.pose_valid)), n,
                )

    # -- construction ----------------------------------------------------------------------
    @classmethod
    def build(cls, name: str, params: ReplayParams, context: DeviceContext) -> ReplayCamera:
        root = resolve_path(params.path, context.source)
        if not root.is_dir() and not bag.is_bag(root):
            raise context.error(
                "params.path", f"{params.path!r} -> {root} is not a folder (expected a TUM RGB-D sequence "
                "or a rosbag2 folder) nor a .mcap / .db3 bag"
            )
        sequence = load_source(root, params)
        klass = ReplayGroundTruthCamera if sequence.groundtruth is not None else ReplayCamera
        return klass(name, params, context.clock, root, sequence)

    def _resolve_intrinsics(self) -> CameraIntrinsics:
        seq = self.sequence
        if isinstance(seq, bag.BagSequence):
            h, w = seq.depth(0, self.depth_scale).shape
            if seq.intrinsics is None:
                o = self.params.intrinsics
                if o is None or None in (o.fx, o.fy, o.cx, o.cy):
                    raise bag.BagFormatError(
                        seq.path, seq.depth_topic, "no CameraInfo for the depth images: set "
                        "camera_info_topic, or give fx, fy, cx and cy in params.intrinsics",
                    )
            elif seq.intrinsics.shape != (h, w):
                raise bag.BagFormatError(
                    seq.path, seq.depth_topic, f"CameraInfo states {seq.intrinsics.width}x"
                    f"{seq.intrinsics.height} but the depth images are {w}x{h}",
                )
            return self._override(seq.intrinsics or tum.TUM_DEFAULT_INTRINSICS.scaled(w, h), w, h)
        first = tum.read_depth_png(seq.depth_path(0), self.depth_scale, seq.where_listed(0))
        h, w = first.shape
        base = seq.intrinsics
        if base is None:
            base = tum.TUM_DEFAULT_INTRINSICS
            if base.shape != (h, w):
                base = base.scaled(w, h)
        elif base.shape != (h, w):
            raise tum.TumFormatError(
                self.root / tum.INTRINSICS_FILE,
                f"states {base.width}x{base.height} but {seq.depth[0].filename} is {w}x{h}",
            )
        return self._override(base, w, h)

    def _override(self, base: CameraIntrinsics, w: int, h: int) -> CameraIntrinsics:
        o = self.params.intrinsics
        if o is None:
            return base
        return CameraIntrinsics(
            fx=o.fx if o.fx is not None else base.fx,
            fy=o.fy if o.fy is not None else base.fy,
            cx=o.cx if o.cx is not None else base.cx,
            cy=o.cy if o.cy is not None else base.cy,
            width=w, height=h,
            distortion=o.distortion if o.distortion is not None else base.distortion,
        )

    # -- DepthCamera ------------------------------------------------------------------------
    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intrinsics

    @property
    def rate_hz(self) -> float:
        return 1.0 / self.period

    @property
    def frame_count(self) -> int:
        return int(self.stamps.shape[0])

    @property
    def has_ground_truth(self) -> bool:
        return self.poses is not None

    def _connect(self) -> None:
        if self.params.preload:
            for i in range(self.frame_count):
                self._preloaded[i] = self._decode_uncached(i)

    def _activate(self) -> None:
        self.restart()

    def _close(self) -> None:
        self._preloaded.clear()
        self._decode.cache_clear()

    def restart(self) -> None:
        """Serve frame 0 from now on."""
        self._t0 = self.clock.now()

    def schedule(self) -> tuple[int, int]:
        """(index, lap) of the frame due at the clock's time; raises EndOfSequence past the end."""
        self.require_active()
        elapsed = self.clock.now() - self._t0
        lap = 0
        if elapsed >= self.loop_length - _EPS:
            if not self.params.loop:
                self.count("end_of_sequence")
                raise EndOfSequence(
                    self.name,
                    f"served all {self.frame_count} frames of {self.root} "
                    f"({self.loop_length:.3f} s); set loop: true to repeat",
                )
            lap = math.floor((elapsed + _EPS) / self.loop_length)
            elapsed -= lap * self.loop_length
        index = int(np.searchsorted(self.offsets, elapsed + _EPS, side="right")) - 1
        return max(index, 0), lap

    @property
    def current_index(self) -> int:
        """Index (in depth.txt) of the frame being served."""
        return self.schedule()[0]

    def _decode_uncached(self, i: int) -> tuple[NDArray[np.float32], NDArray[np.uint8] | None]:
        if isinstance(self.sequence, bag.BagSequence):
            return self._decode_bag(self.sequence, i)
        listed = self.sequence.where_listed(i)
        depth = tum.read_depth_png(self.sequence.depth_path(i), self.depth_scale, listed)
        if depth.shape != self._intrinsics.shape:
            raise tum.TumFormatError(
                self.sequence.depth_path(i),
                f"image is {depth.shape[1]}x{depth.shape[0]}, the sequence is "
                f"{self._intrinsics.width}x{self._intrinsics.height} (listed at {listed})",
            )
        color = None
        k = int(self.color_index[i])
        if k >= 0:
            color = tum.read_color_png(self.sequence.rgb_path(k), self.sequence.where_listed(k, "rgb"))
            if color.shape[:2] != depth.shape:
                self.count("color_size_mismatch")
                color = None
        depth.setflags(write=False)
        if color is not None:
            color.setflags(write=False)
        return depth, color

    def _decode_bag(
        self, seq: bag.BagSequence, i: int
    ) -> tuple[NDArray[np.float32], NDArray[np.uint8] | None]:
        depth = seq.depth(i, self.depth_scale)
        if depth.shape != self._intrinsics.shape:
            raise bag.BagFormatError(
                seq.path, seq.depth_topic, f"message {i} is {depth.shape[1]}x{depth.shape[0]}, the "
                f"stream is {self._intrinsics.width}x{self._intrinsics.height}",
            )
        color = None
        k = int(self.color_index[i])
        if k >= 0:
            try:
                color = seq.color(k)
            except ValueError as exc:
                self.count("bad_color_frames")
                log.debug("%s: colour message %d: %s", self.name, k, exc)
            if color is not None and color.shape[:2] != depth.shape:
                self.count("color_size_mismatch")
                color = None
        depth.setflags(write=False)
        if color is not None:
            color.setflags(write=False)
        return depth, color

    def frame_at(self, index: int, lap: int = 0) -> DepthFrame:
        """Frame ``index`` of the sequence (as served on lap ``lap``)."""
        if not 0 <= index < self.frame_count:
            raise IndexError(f"{self.name}: frame {index} of {self.frame_count}")
        try:
            depth, color = self._preloaded.get(index) or self._decode(index)
        except (tum.TumFormatError, bag.BagFormatError):
            self.count("bad_frames")
            raise
        t0 = self._t0
        return DepthFrame(
            depth=depth.copy(),
            intrinsics=self._intrinsics,
            timestamp=float(t0 + lap * self.loop_length + self.offsets[index]),
            frame_id=self.params.frame_id,
            sequence=lap * self.frame_count + index,
            color=None if color is None else color.copy(),
        )

    def _read_frame(self, timeout: float | None) -> DepthFrame:
        index, lap = self.schedule()
        return self.frame_at(index, lap)

    def next_frame_time(self) -> float:
        """Clock time at which the next frame becomes due (a recorder samples every frame with it)."""
        index, lap = self.schedule()
        if index + 1 < self.frame_count:
            return float(self._t0 + lap * self.loop_length + self.offsets[index + 1])
        return float(self._t0 + (lap + 1) * self.loop_length)

    def recorded_stamp(self, index: int) -> float:
        """The stamp depth.txt gives frame ``index``."""
        return float(self.stamps[index])

    def pose_at(self, index: int) -> Pose:
        """world_T_camera at frame ``index``'s stamp (ground truth interpolated to it)."""
        if self.poses is None or self.pose_valid is None:
            raise DepthServoError(f"{self.name}: {self.root} has no ground truth ({tum.GROUNDTRUTH} "
                                  "or a pose topic)")
        if not self.pose_valid[index]:
            raise DeviceError(
                self.name,
                f"frame {index} (stamp {self.stamps[index]:.6f}) lies outside {tum.GROUNDTRUTH}'s time span",
            )
        return Pose(self.poses[index], "world", self.params.frame_id)


class ReplayGroundTruthCamera(ReplayCamera, GroundTruth):
    """A replay whose folder has groundtruth.txt: also a :class:`depthservo.hal.interfaces.GroundTruth`."""

    def true_pose(self) -> Pose:
        """world_T_camera of the frame being served (interpolated to its stamp)."""
        return self.pose_at(self.current_index)


def resolve_path(path: str, source: str = "") -> Path:
    """Expand ``$VARS`` and ``~``; a relative path is taken relative to the rig file's folder."""
    p = Path(os.path.expanduser(os.path.expandvars(path)))
    if p.is_absolute():
        return p
    src = Path(source) if source and not source.startswith("<") else None
    if src is not None and src.is_file():
        return (src.parent / p).resolve()
    return p.resolve()
