"""ROS 2 bags (rosbag2 with sqlite3 or MCAP storage) holding a depth camera's streams: read, write.

Messages are serialised and parsed by the ``rosbags`` library (``pip install 'depthservo[ros]'``;
ROS 2 message definitions of its Jazzy type store, embedded in the bag so that Foxglove and ``ros2
bag play`` decode them). Topics and frame ids follow the usual ROS 2 camera drivers and REP 103 /
REP 118 (:class:`BagTopics`, :class:`BagFrames`)::

    /camera/depth/image_rect_raw   sensor_msgs/Image       32FC1 metres, or 16UC1 millimetres; 0 = none
    /camera/depth/camera_info      sensor_msgs/CameraInfo  K, D (plumb_bob) of the depth image
    /camera/color/image_raw        sensor_msgs/Image       rgb8, registered to the depth image
    /camera/pose                   geometry_msgs/PoseStamped  world_T_camera (ground truth, if any)
    /joint_states                  sensor_msgs/JointState
    /servo_node/delta_twist_cmds   geometry_msgs/TwistStamped  camera-frame command (as MoveIt Servo)
    /imu/data                      sensor_msgs/Imu
    /odom                          nav_msgs/Odometry       odom -> base_link

Header stamps are the frames' time stamps in integer nanoseconds (``round(t * 1e9)``), also used as
the bag's log time. A reader (:func:`load_bag`) indexes the depth topic of any bag a ROS 2 camera
driver wrote (Image messages in 32FC1, 16UC1 or mono16, either byte order), its CameraInfo, and
optionally a colour topic and a PoseStamped ground truth; the depth messages are kept in memory as
their serialised bytes and decoded on demand.
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from depthservo.hal.cameras.tum_format import Trajectory, associate_nearest
from depthservo.hal.errors import ConfigError, MissingDependencyError
from depthservo.hal.types import CameraIntrinsics, DepthFrame, ImuSample, JointState, Twist, WheelOdometry

log = logging.getLogger(__name__)

INSTALL_HINT = "ROS 2 bags need the rosbags library: pip install 'depthservo[ros]'"
Storage = Literal["sqlite3", "mcap"]
DepthEncoding = Literal["32FC1", "16UC1"]
MM_PER_M = 1000.0  # REP 118: 16UC1 depth images are in millimetres
BAG_VERSION = 8  # rosbag2 metadata version written (read by ROS 2 Iron and later)


@dataclass(frozen=True)
class BagTopics:
    depth: str = "/camera/depth/image_rect_raw"
    camera_info: str = "/camera/depth/camera_info"
    color: str = "/camera/color/image_raw"
    pose: str = "/camera/pose"
    joint_states: str = "/joint_states"
    twist: str = "/servo_node/delta_twist_cmds"
    imu: str = "/imu/data"
    odometry: str = "/odom"


@dataclass(frozen=True)
class BagFrames:
    camera: str = "camera_depth_optical_frame"
    world: str = "world"
    base: str = "base_link"
    imu: str = "imu_link"
    odom: str = "odom"


class BagFormatError(ConfigError):
    """A bag cannot be read as a depth recording: names the bag and the topic."""

    def __init__(self, path: str | Path, topic: str, message: str) -> None:
        super().__init__(str(path), topic, message)


def load_rosbags() -> tuple[Any, Any, Any]:
    """(rosbag2 module, Jazzy type store, highlevel module) or :class:`MissingDependencyError`."""
    try:
        rosbag2 = importlib.import_module("rosbags.rosbag2")
        typesys = importlib.import_module("rosbags.typesys")
    except ImportError as exc:
        raise MissingDependencyError(f"{INSTALL_HINT} (import failed: {exc})") from None
    return rosbag2, typesys.get_typestore(typesys.Stores.ROS2_JAZZY), typesys


def stamp_ns(t: float) -> int:
    """Seconds -> integer nanoseconds (the header stamp and log time of a message)."""
    return round(t * 1e9)


# -- writing ----------------------------------------------------------------------------------------
class BagWriter:
    """Write a rig's streams into a rosbag2 folder (``storage``: sqlite3 or mcap).

    Topics are added on first use. ``depth_encoding`` 32FC1 keeps the float32 metres bit-exact;
    16UC1 stores rounded millimetres (0 where there is no measurement or beyond 65.535 m).
    """

    def __init__(
        self,
        path: str | Path,
        storage: Storage = "mcap",
        depth_encoding: DepthEncoding = "32FC1",
        topics: BagTopics | None = None,
        frames: BagFrames | None = None,
    ) -> None:
        rosbag2, self.ts, _ = load_rosbags()
        self.path = Path(path)
        self.depth_encoding = depth_encoding
        self.topics = topics or BagTopics()
        self.frames = frames or BagFrames()
        plugin = rosbag2.StoragePlugin.MCAP if storage == "mcap" else rosbag2.StoragePlugin.SQLITE3
        self._writer = rosbag2.Writer(self.path, version=BAG_VERSION, storage_plugin=plugin)
        self._writer.open()
        self._connections: dict[str, Any] = {}
        self._last_depth_ns: int | None = None
        self.counts: dict[str, int] = {}
        self.t = self.ts.types

    def _write(self, topic: str, msg: Any, t_ns: int) -> None:
        conn = self._connections.get(topic)
        if conn is None:
            conn = self._writer.add_connection(topic, msg.__msgtype__, typestore=self.ts)
            self._connections[topic] = conn
        self._writer.write(conn, t_ns, bytes(self.ts.serialize_cdr(msg, msg.__msgtype__)))
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def _header(self, t_ns: int, frame_id: str) -> Any:
        sec, nsec = divmod(t_ns, 1_000_000_000)
        stamp = self.t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
        return self.t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def _vector(self, v: Any) -> Any:
        return self.t["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def _quaternion(self, xyzw: Any) -> Any:
        x, y, z, w = (float(c) for c in xyzw)
        return self.t["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)

    def _pose(self, matrix: NDArray[np.float64]) -> Any:
        p = matrix[:3, 3]
        point = self.t["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2]))
        quat = self._quaternion(Rotation.from_matrix(matrix[:3, :3]).as_quat())
        return self.t["geometry_msgs/msg/Pose"](position=point, orientation=quat)

    def image(self, depth_m: NDArray[np.float32], t_ns: int) -> Any:
        h, w = depth_m.shape
        if self.depth_encoding == "32FC1":
            data = np.ascontiguousarray(depth_m, dtype="<f4")
            step = 4 * w
        else:
            z = np.where(np.isfinite(depth_m) & (depth_m > 0), depth_m * MM_PER_M, 0.0)
            data = np.rint(np.where(z > 65535.0, 0.0, z)).astype("<u2")
            step = 2 * w
        return self.t["sensor_msgs/msg/Image"](
            header=self._header(t_ns, self.frames.camera), height=h, width=w,
            encoding=self.depth_encoding, is_bigendian=0, step=step,
            data=np.frombuffer(data.tobytes(), dtype=np.uint8),
        )

    def camera_info(self, intr: CameraIntrinsics, t_ns: int) -> Any:
        d = np.array(intr.distortion, dtype=np.float64)
        k = intr.K.ravel()
        p = np.zeros(12)
        p[[0, 2, 5, 6, 10]] = [intr.fx, intr.cx, intr.fy, intr.cy, 1.0]
        roi = self.t["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        )
        return self.t["sensor_msgs/msg/CameraInfo"](
            header=self._header(t_ns, self.frames.camera), height=intr.height, width=intr.width,
            distortion_model="plumb_bob" if d.size in (0, 5) else "rational_polynomial",
            d=d if d.size else np.zeros(5), k=k, r=np.eye(3).ravel(), p=p,
            binning_x=0, binning_y=0, roi=roi,
        )

    def add_frame(self, frame: DepthFrame, world_T_camera: NDArray[np.float64] | None = None) -> bool:
        """Depth image, camera info, colour and ground truth of one frame; False (and nothing
        written) when its stamp does not increase."""
        t_ns = stamp_ns(frame.timestamp)
        if self._last_depth_ns is not None and t_ns <= self._last_depth_ns:
            return False
        self._last_depth_ns = t_ns
        self._write(self.topics.depth, self.image(frame.depth, t_ns), t_ns)
        self._write(self.topics.camera_info, self.camera_info(frame.intrinsics, t_ns), t_ns)
        if frame.color is not None:
            h, w = frame.depth.shape
            rgb = self.t["sensor_msgs/msg/Image"](
                header=self._header(t_ns, self.frames.camera), height=h, width=w, encoding="rgb8",
                is_bigendian=0, step=3 * w, data=np.ascontiguousarray(frame.color).reshape(-1),
            )
            self._write(self.topics.color, rgb, t_ns)
        if world_T_camera is not None:
            msg = self.t["geometry_msgs/msg/PoseStamped"](
                header=self._header(t_ns, self.frames.world), pose=self._pose(np.asarray(world_T_camera))
            )
            self._write(self.topics.pose, msg, t_ns)
        return True

    def add_joint_state(self, state: JointState, t: float, prefix: str = "joint") -> None:
        t_ns = stamp_ns(t)
        names = list(state.names) or [f"{prefix}_{i + 1}" for i in range(state.dof)]
        effort = state.effort if state.effort is not None else np.zeros(0)
        msg = self.t["sensor_msgs/msg/JointState"](
            header=self._header(t_ns, ""), name=names, position=np.asarray(state.position, np.float64),
            velocity=np.asarray(state.velocity, np.float64), effort=np.asarray(effort, np.float64),
        )
        self._write(self.topics.joint_states, msg, t_ns)

    def add_twist(self, twist: Twist, t: float, frame_id: str | None = None) -> None:
        t_ns = stamp_ns(t)
        v = twist.vector
        body = self.t["geometry_msgs/msg/Twist"](linear=self._vector(v[:3]), angular=self._vector(v[3:]))
        msg = self.t["geometry_msgs/msg/TwistStamped"](
            header=self._header(t_ns, frame_id or self.frames.camera), twist=body
        )
        self._write(self.topics.twist, msg, t_ns)

    def add_imu(self, sample: ImuSample) -> None:
        t_ns = stamp_ns(sample.timestamp)
        cov_unknown = np.zeros(9)
        cov_unknown[0] = -1.0  # sensor_msgs/Imu: -1 in element 0 = no orientation estimate
        has_q = sample.orientation_xyzw is not None
        msg = self.t["sensor_msgs/msg/Imu"](
            header=self._header(t_ns, self.frames.imu),
            orientation=self._quaternion(sample.orientation_xyzw if has_q else (0.0, 0.0, 0.0, 1.0)),
            orientation_covariance=np.zeros(9) if has_q else cov_unknown,
            angular_velocity=self._vector(sample.angular_velocity), angular_velocity_covariance=np.zeros(9),
            linear_acceleration=self._vector(sample.linear_acceleration),
            linear_acceleration_covariance=np.zeros(9),
        )
        self._write(self.topics.imu, msg, t_ns)

    def add_odometry(self, odo: WheelOdometry) -> None:
        t_ns = stamp_ns(odo.timestamp)
        m = np.eye(4)
        m[:3, :3] = Rotation.from_euler("z", odo.yaw).as_matrix()
        m[:2, 3] = [odo.x, odo.y]
        pose = self.t["geometry_msgs/msg/PoseWithCovariance"](pose=self._pose(m), covariance=np.zeros(36))
        body = self.t["geometry_msgs/msg/Twist"](
            linear=self._vector((odo.v, 0.0, 0.0)), angular=self._vector((0.0, 0.0, odo.omega))
        )
        twist = self.t["geometry_msgs/msg/TwistWithCovariance"](twist=body, covariance=np.zeros(36))
        msg = self.t["nav_msgs/msg/Odometry"](
            header=self._header(t_ns, self.frames.odom), child_frame_id=self.frames.base,
            pose=pose, twist=twist,
        )
        self._write(self.topics.odometry, msg, t_ns)

    def close(self) -> None:
        self._writer.close()


# -- reading ----------------------------------------------------------------------------------------
def depth_from_image(msg: Any, scale_per_m: float | None = None) -> NDArray[np.float32]:
    """A sensor_msgs/Image of depth -> float32 metres (0 where NaN, inf, <= 0).

    32FC1 is metres; 16UC1 / mono16 are ``value / scale_per_m`` (default 1000: millimetres).
    """
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    buf = np.asarray(msg.data, dtype=np.uint8)
    enc = str(msg.encoding)
    dtype: np.dtype[Any]
    if enc == "32FC1":
        dtype, size = np.dtype(">f4" if msg.is_bigendian else "<f4"), 4
    elif enc in ("16UC1", "mono16"):
        dtype, size = np.dtype(">u2" if msg.is_bigendian else "<u2"), 2
    else:
        raise ValueError(f"depth encoding {enc!r} (expected 32FC1, 16UC1 or mono16)")
    if step < w * size or buf.size < step * h:
        raise ValueError(f"{w}x{h} {enc} image with step {step} has {buf.size} bytes")
    rows = buf[: step * h].reshape(h, step)[:, : w * size]
    values = np.ascontiguousarray(rows).view(dtype).reshape(h, w)
    if size == 4:
        z = values.astype(np.float32)
    else:
        z = (values.astype(np.float32) / np.float32(scale_per_m or MM_PER_M)).astype(np.float32)
    return np.where(np.isfinite(z) & (z > 0), z, np.float32(0.0)).astype(np.float32)


def color_from_image(msg: Any) -> NDArray[np.uint8]:
    """A sensor_msgs/Image in rgb8 / bgr8 / rgba8 / bgra8 -> uint8 RGB (h, w, 3)."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}.get(str(msg.encoding))
    if channels is None:
        raise ValueError(f"colour encoding {msg.encoding!r} (expected rgb8, bgr8, rgba8 or bgra8)")
    buf = np.asarray(msg.data, dtype=np.uint8)[: step * h].reshape(h, step)[:, : w * channels]
    img = np.ascontiguousarray(buf).reshape(h, w, channels)[:, :, :3]
    if str(msg.encoding).startswith("bgr"):
        img = img[:, :, ::-1]
    return np.ascontiguousarray(img)


def intrinsics_from_camera_info(msg: Any) -> CameraIntrinsics:
    k = np.asarray(msg.k, dtype=np.float64)
    d = tuple(float(x) for x in np.asarray(msg.d, dtype=np.float64))
    return CameraIntrinsics(
        float(k[0]), float(k[4]), float(k[2]), float(k[5]), int(msg.width), int(msg.height),
        d if any(d) else (),
    )


def header_ns(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


@dataclass
class BagSequence:
    """The depth stream of one bag (see the module doc): stamps, intrinsics, frames on demand."""

    path: Path
    depth_topic: str
    stamps_ns: NDArray[np.int64]
    raw_depth: list[bytes]
    intrinsics: CameraIntrinsics | None
    typestore: Any
    depth_msgtype: str = "sensor_msgs/msg/Image"
    color_stamps_ns: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    raw_color: list[bytes] = field(default_factory=list)
    groundtruth: Trajectory | None = None
    depth_encoding: str = ""

    @property
    def depth_stamps(self) -> NDArray[np.float64]:
        return self.stamps_ns.astype(np.float64) * 1e-9

    def __len__(self) -> int:
        return len(self.raw_depth)

    def depth_message(self, i: int) -> Any:
        return self.typestore.deserialize_cdr(self.raw_depth[i], self.depth_msgtype)

    def depth(self, i: int, scale_per_m: float | None = None) -> NDArray[np.float32]:
        try:
            return depth_from_image(self.depth_message(i), scale_per_m)
        except ValueError as exc:
            raise BagFormatError(self.path, self.depth_topic, f"message {i}: {exc}") from None

    def color_index(self, max_dt: float) -> NDArray[np.int64]:
        return associate_nearest(self.depth_stamps, self.color_stamps_ns.astype(np.float64) * 1e-9, max_dt)

    def color(self, k: int) -> NDArray[np.uint8]:
        return color_from_image(self.typestore.deserialize_cdr(self.raw_color[k], "sensor_msgs/msg/Image"))


def iter_messages(path: str | Path, topics: list[str] | None = None) -> Iterator[tuple[str, int, Any]]:
    """(topic, log time ns, decoded message) of a bag, in log-time order (any rosbag2 / MCAP)."""
    rosbag2, ts, _ = load_rosbags()
    with rosbag2.Reader(Path(path)) as reader:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        for conn, t_ns, raw in reader.messages(connections=conns):
            yield conn.topic, int(t_ns), ts.deserialize_cdr(raw, conn.msgtype)


def _pick_topic(path: Path, by_type: dict[str, list[str]], msgtype: str, want: str | None,
                prefer: str, what: str) -> str | None:
    names = by_type.get(msgtype, [])
    if want is not None:
        if want not in names:
            raise BagFormatError(path, want, f"no {msgtype} topic {want!r} in the bag ({what}); it has "
                                 f"{', '.join(sorted(names)) or 'none'}")
        return want
    if prefer in names:
        return prefer
    candidates = [n for n in names if "depth" in n] if what == "depth" else names
    if len(candidates) == 1:
        return candidates[0]
    if what == "depth" or len(candidates) > 1:
        raise BagFormatError(path, "", f"choose the {what} topic (params.{what}_topic): the bag has "
                             f"{msgtype} topics {', '.join(sorted(names)) or 'none'}")
    return None


def load_bag(
    path: str | Path,
    depth_topic: str | None = None,
    camera_info_topic: str | None = None,
    color_topic: str | None = None,
    pose_topic: str | None = None,
    color: bool = True,
) -> BagSequence:
    """Index a rosbag2 folder, a .mcap or a .db3 file (see the module doc).

    Without explicit topics: the default topic if present, else the only Image topic with "depth"
    in its name, the only CameraInfo topic, the default colour / pose topics when they exist.
    """
    rosbag2, ts, _ = load_rosbags()
    p = Path(path)
    defaults = BagTopics()
    try:
        reader = rosbag2.Reader(p)
        reader.open()
    except Exception as exc:  # rosbags raises its own errors and OSErrors for unreadable bags
        raise BagFormatError(p, "", f"not a readable ROS 2 bag: {exc}") from None
    try:
        by_type: dict[str, list[str]] = {}
        for c in reader.connections:
            by_type.setdefault(c.msgtype, []).append(c.topic)
        image, info = "sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo"
        depth = _pick_topic(p, by_type, image, depth_topic, defaults.depth, "depth")
        assert depth is not None
        info_topic = camera_info_topic
        if info_topic is None:
            sibling = depth.rsplit("/", 1)[0] + "/camera_info"
            info_topic = sibling if sibling in by_type.get(info, []) else None
        info_topic = _pick_topic(p, by_type, info, info_topic, defaults.camera_info, "camera_info")
        col = None
        if color:
            images = {image: [t for t in by_type.get(image, []) if t != depth]}
            col = _pick_topic(p, images, image, color_topic, defaults.color, "color") if (
                color_topic is not None or defaults.color in images[image]) else None
        pose = pose_topic if pose_topic is not None else (
            defaults.pose if defaults.pose in by_type.get("geometry_msgs/msg/PoseStamped", []) else None)
        if pose is not None:
            _pick_topic(p, by_type, "geometry_msgs/msg/PoseStamped", pose, defaults.pose, "pose")
        wanted = {t for t in (depth, info_topic, col, pose) if t is not None}
        stamps: list[int] = []
        raw_depth: list[bytes] = []
        color_stamps: list[int] = []
        raw_color: list[bytes] = []
        intr: CameraIntrinsics | None = None
        poses: list[tuple[int, Any]] = []
        encoding = ""
        conns = [c for c in reader.connections if c.topic in wanted]
        for conn, _t, raw in reader.messages(connections=conns):
            if conn.topic == depth:
                msg = ts.deserialize_cdr(raw, conn.msgtype)
                t_ns = header_ns(msg) or int(_t)
                if stamps and t_ns <= stamps[-1]:
                    log.warning("%s: %s: dropped a message stamped %d ns (not after %d)", p, depth, t_ns,
                                stamps[-1])
                    continue
                encoding = encoding or str(msg.encoding)
                stamps.append(t_ns)
                raw_depth.append(bytes(raw))
            elif conn.topic == info_topic and intr is None:
                intr = intrinsics_from_camera_info(ts.deserialize_cdr(raw, conn.msgtype))
            elif conn.topic == col:
                msg = ts.deserialize_cdr(raw, conn.msgtype)
                color_stamps.append(header_ns(msg) or int(_t))
                raw_color.append(bytes(raw))
            elif conn.topic == pose:
                msg = ts.deserialize_cdr(raw, conn.msgtype)
                poses.append((header_ns(msg) or int(_t), msg.pose))
    finally:
        reader.close()
    if not raw_depth:
        raise BagFormatError(p, depth, "holds no depth images")
    gt = None
    if poses:
        poses.sort(key=lambda sp: sp[0])
        gt = Trajectory(
            np.array([s for s, _ in poses], dtype=np.float64) * 1e-9,
            np.array([[q.position.x, q.position.y, q.position.z] for _, q in poses], dtype=np.float64),
            np.array([[q.orientation.x, q.orientation.y, q.orientation.z, q.orientation.w]
                      for _, q in poses], dtype=np.float64),
            f"{p}:{pose}",
        )
    order = np.argsort(np.array(color_stamps, dtype=np.int64), kind="stable")
    return BagSequence(
        p, depth, np.array(stamps, dtype=np.int64), raw_depth, intr, ts,
        color_stamps_ns=np.array(color_stamps, dtype=np.int64)[order],
        raw_color=[raw_color[i] for i in order], groundtruth=gt, depth_encoding=encoding,
    )


def is_bag(path: str | Path) -> bool:
    """A rosbag2 folder (metadata.yaml) or a .mcap / .db3 file."""
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").is_file()
    return p.is_file() and p.suffix in (".mcap", ".db3")
