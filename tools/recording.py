"""Recording a rig's streams (the library behind ``depthservo record`` and ``--record``).

Three formats (``--format``):

- ``tum``: the TUM RGB-D layout (:mod:`depthservo.hal.cameras.tum_format`): depth/*.png (16-bit,
  metres x 5000), rgb/*.png, depth.txt / rgb.txt, intrinsics.yaml and, when the camera implements
  :class:`depthservo.hal.interfaces.GroundTruth`, groundtruth.txt. Depth and colour only.
- ``rosbag2`` / ``mcap``: a ROS 2 bag folder with sqlite3 or MCAP storage
  (:mod:`depthservo.hal.cameras.rosbag_format`): the depth image (32FC1 metres, or 16UC1
  millimetres), its CameraInfo, colour, ground-truth pose, and every other device the rig has:
  JointState of arms and pan-tilts, Imu samples, wheel Odometry; a servo run adds the commanded
  camera twists (TwistStamped). ``ros2 bag play`` reads the folder, Foxglove opens its .mcap.

:func:`record_rig` reads the camera at its nominal rate, advancing the rig clock with
``clock.sleep_until`` between frames (a simulated rig steps its world; a wall-clock rig waits),
and samples the other devices at each frame. :class:`RecordingObserver` records a servo run
instead, one step at a time. The ``replay`` backend serves every format again.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from depthservo.controllers.base import CameraJointsView, LawOutput
from depthservo.controllers.loop import StepRecord
from depthservo.hal.cameras import rosbag_format as bag
from depthservo.hal.cameras.replay import EndOfSequence
from depthservo.hal.cameras.tum_format import DEPTH_LIST, DEPTH_SCALE, TumWriter
from depthservo.hal.clock import Clock
from depthservo.hal.config import RigConfig
from depthservo.hal.errors import ConfigError, DepthServoError
from depthservo.hal.interfaces import DepthCamera, Device, GroundTruth, Imu, JointVelocityDevice, WheeledBase
from depthservo.hal.rig import build_rig
from depthservo.hal.types import CameraIntrinsics, DepthFrame, ImuSample, JointState, Twist, WheelOdometry

log = logging.getLogger(__name__)

Format = Literal["tum", "rosbag2", "mcap"]
FORMATS: tuple[str, ...] = ("tum", "rosbag2", "mcap")


class Recording(Protocol):
    """Where recorded streams go (a TUM folder or a bag at ``path``)."""

    path: Path

    def add_frame(self, frame: DepthFrame, world_T_camera: NDArray[np.float64] | None = None) -> bool: ...

    def add_joint_state(self, state: JointState, t: float, prefix: str = "joint") -> None: ...

    def add_twist(self, twist: Twist, t: float) -> None: ...

    def add_imu(self, sample: ImuSample) -> None: ...

    def add_odometry(self, odo: WheelOdometry) -> None: ...

    def close(self, intrinsics: CameraIntrinsics | None, **extra: object) -> None: ...


class TumRecording:
    """A :class:`Recording` into the TUM layout: depth, colour and ground truth; other streams are
    counted in ``skipped`` (the layout has no place for them)."""

    def __init__(self, out: Path, depth_scale: float = DEPTH_SCALE) -> None:
        self.path = out
        self.writer = TumWriter(out, depth_scale)
        self.skipped: dict[str, int] = {}

    def add_frame(self, frame: DepthFrame, world_T_camera: NDArray[np.float64] | None = None) -> bool:
        return self.writer.add(frame.timestamp, frame.depth, frame.color, world_T_camera)

    def _skip(self, what: str) -> None:
        if what not in self.skipped:
            log.info("the TUM layout has no %s stream; use --format mcap or rosbag2 to keep it", what)
        self.skipped[what] = self.skipped.get(what, 0) + 1

    def add_joint_state(self, state: JointState, t: float, prefix: str = "joint") -> None:
        self._skip("joint state")

    def add_twist(self, twist: Twist, t: float) -> None:
        self._skip("twist")

    def add_imu(self, sample: ImuSample) -> None:
        self._skip("imu")

    def add_odometry(self, odo: WheelOdometry) -> None:
        self._skip("odometry")

    def close(self, intrinsics: CameraIntrinsics | None, **extra: object) -> None:
        if intrinsics is not None:
            self.writer.close(intrinsics, **extra)


class BagRecording:
    """A :class:`Recording` into a ROS 2 bag (:class:`depthservo.hal.cameras.rosbag_format.BagWriter`)."""

    def __init__(self, out: Path, storage: bag.Storage, depth_encoding: bag.DepthEncoding = "32FC1") -> None:
        self.path = out
        self.writer = bag.BagWriter(out, storage, depth_encoding)

    def add_frame(self, frame: DepthFrame, world_T_camera: NDArray[np.float64] | None = None) -> bool:
        return self.writer.add_frame(frame, world_T_camera)

    def add_joint_state(self, state: JointState, t: float, prefix: str = "joint") -> None:
        self.writer.add_joint_state(state, t, prefix)

    def add_twist(self, twist: Twist, t: float) -> None:
        self.writer.add_twist(twist, t)

    def add_imu(self, sample: ImuSample) -> None:
        self.writer.add_imu(sample)

    def add_odometry(self, odo: WheelOdometry) -> None:
        self.writer.add_odometry(odo)

    def close(self, intrinsics: CameraIntrinsics | None, **extra: object) -> None:
        self.writer.close()


def check_output(out: str | Path, fmt: Format, force: bool = False, source: str = "<rig>") -> Path:
    """The output path, refusing to overwrite a recording unless ``force``."""
    if fmt not in FORMATS:
        raise ConfigError(source, "--format", f"{fmt!r}: expected one of {', '.join(FORMATS)}")
    folder = Path(out)
    if fmt == "tum":
        if (folder / DEPTH_LIST).exists() and not force:
            raise ConfigError(
                str(folder), "", f"already holds a recording ({DEPTH_LIST}); use --force to overwrite"
            )
        return folder
    if folder.exists():
        if not force:
            raise ConfigError(
                str(folder), "", "already exists (a bag is a new folder); use --force to replace it"
            )
        if not (folder / "metadata.yaml").is_file():
            raise ConfigError(str(folder), "", "exists and is not a bag: --force replaces bags only")
        for child in sorted(folder.iterdir()):
            child.unlink()
        folder.rmdir()
    return folder


def open_recording(
    out: str | Path,
    fmt: Format = "mcap",
    depth_scale: float = DEPTH_SCALE,
    depth_encoding: bag.DepthEncoding = "32FC1",
    force: bool = False,
    source: str = "<rig>",
) -> Recording:
    """A new recording at ``out`` in format ``fmt`` (see the module doc)."""
    folder = check_output(out, fmt, force, source)
    if fmt == "tum":
        return TumRecording(folder, depth_scale)
    return BagRecording(folder, "mcap" if fmt == "mcap" else "sqlite3", depth_encoding)


@dataclass(frozen=True)
class RecordSummary:
    out: Path
    frames: int
    duration_s: float
    skipped: int
    with_color: bool
    with_groundtruth: bool
    streams: tuple[str, ...] = ()


class DeviceSampler:
    """Samples the rig's other devices into a recording at each camera frame."""

    def __init__(self, devices: list[Device], recording: Recording) -> None:
        self.recording = recording
        self.joints = [d for d in devices if isinstance(d, JointVelocityDevice)]
        self.imus = [d for d in devices if isinstance(d, Imu)]
        self.bases = [d for d in devices if isinstance(d, WheeledBase)]

    @property
    def streams(self) -> tuple[str, ...]:
        return tuple(
            what for what, present in
            (("joint states", self.joints), ("imu", self.imus), ("odometry", self.bases)) if present
        )

    def sample(self, t: float) -> None:
        for dev in self.joints:
            self.recording.add_joint_state(dev.joint_state(), t, dev.name)
        for imu in self.imus:
            for s in imu.read():
                self.recording.add_imu(s)
        for base in self.bases:
            self.recording.add_odometry(base.odometry())


def record_camera(
    camera: DepthCamera,
    clock: Clock,
    out: str | Path | Recording,
    frames: int | None = None,
    duration: float | None = None,
    depth_scale: float = DEPTH_SCALE,
    read_timeout: float | None = None,
    others: list[Device] | None = None,
) -> RecordSummary:
    """Record an active camera (and ``others``) until ``frames`` frames are written or
    ``duration`` seconds pass. ``out`` is a TUM folder or an open :class:`Recording`.

    The clock advances by the camera's nominal period between reads, or to the camera's
    ``next_frame_time()`` when it has one (a replay: then no frame is missed or served twice).
    Frames whose time stamp does not increase (the camera served the same frame again) are skipped.
    A replay that reaches its end stops the recording.
    """
    if frames is None and duration is None:
        raise ValueError("record_camera needs frames or duration")
    recording = out if not isinstance(out, (str, Path)) else TumRecording(Path(out), depth_scale)
    sampler = DeviceSampler(others or [], recording)
    ground_truth = camera if isinstance(camera, GroundTruth) else None
    period = 1.0 / camera.rate_hz
    start = clock.now()
    next_t = start
    written = skipped = 0
    with_color = False
    frame: DepthFrame | None = None
    try:
        while True:
            if frames is not None and written >= frames:
                break
            if duration is not None and clock.now() - start >= duration - 1e-9:
                break
            try:
                frame = camera.read(read_timeout)
            except EndOfSequence:
                log.info("%s: end of the replayed sequence", camera.name)
                break
            pose = ground_truth.true_pose().matrix if ground_truth is not None else None
            if recording.add_frame(frame, pose):
                written += 1
                with_color = with_color or frame.color is not None
                sampler.sample(frame.timestamp)
            else:
                skipped += 1
            next_frame_time = getattr(camera, "next_frame_time", None)
            next_t = next_frame_time() if callable(next_frame_time) else next_t + period
            clock.sleep_until(next_t)
    finally:
        if written:
            recording.close(camera.intrinsics, device=camera.name,
                            frame_id=frame.frame_id if frame is not None else "camera")
    if written == 0:
        raise DepthServoError(f"record: {camera.name} gave no frame to write")
    return RecordSummary(
        recording.path, written, clock.now() - start, skipped, with_color, ground_truth is not None,
        sampler.streams,
    )


def record_rig(
    config: RigConfig,
    device: str,
    out: str | Path,
    frames: int | None = None,
    duration: float | None = None,
    depth_scale: float = DEPTH_SCALE,
    source: str = "<rig>",
    force: bool = False,
    fmt: Format = "tum",
    depth_encoding: bag.DepthEncoding = "32FC1",
) -> RecordSummary:
    """Build the rig, record ``device`` (and, in a bag, every other device) into ``out``, close."""
    if frames is not None and frames <= 0:
        raise ConfigError(source, "--frames", f"must be positive, got {frames}")
    if duration is not None and duration <= 0:
        raise ConfigError(source, "--duration", f"must be positive, got {duration}")
    check_output(out, fmt, force, source)
    dev = config.devices.get(device)
    if dev is None:
        known = ", ".join(config.devices)
        raise ConfigError(source, "--device", f"{device!r} is not a device of the rig ({known})")
    if dev.kind != "depth_camera":
        raise ConfigError(source, "--device", f"{device!r} is a {dev.kind}, not a depth_camera")
    if frames is None and duration is None:
        frames = 100
    rig = build_rig(config, source=source, only=None if fmt != "tum" else [device])
    try:
        rig.activate()
        camera = rig[device]
        if not isinstance(camera, DepthCamera):
            raise ConfigError(source, "--device", f"{device!r} did not build a depth camera")
        recording = open_recording(out, fmt, depth_scale, depth_encoding, force, source)
        others = [d for d in rig if d is not camera]
        return record_camera(camera, rig.clock, recording, frames, duration, depth_scale, others=others)
    finally:
        rig.close()


class RecordingObserver:
    """A step observer writing a servo run into a recording: each step's frame (with ground truth
    when the camera has it), the commanded camera twist, and the joints of ``joints``."""

    def __init__(
        self,
        recording: Recording,
        joints: JointVelocityDevice | None = None,
        ground_truth: GroundTruth | None = None,
    ) -> None:
        self.recording = recording
        self.joints = joints
        self.ground_truth = ground_truth
        self.intrinsics: CameraIntrinsics | None = None
        self.frames = 0

    def __call__(self, record: StepRecord, out: LawOutput, measurement: Any) -> None:
        frame = measurement.frame if isinstance(measurement, CameraJointsView) else measurement
        if not isinstance(frame, DepthFrame):
            return
        pose = self.ground_truth.true_pose().matrix if self.ground_truth is not None else None
        if self.recording.add_frame(frame, pose):
            self.frames += 1
            self.intrinsics = frame.intrinsics
        if out.twist is not None:
            self.recording.add_twist(out.twist, frame.timestamp)
        if self.joints is not None:
            self.recording.add_joint_state(self.joints.joint_state(), frame.timestamp, self.joints.name)

    def close(self) -> None:
        self.recording.close(self.intrinsics)
