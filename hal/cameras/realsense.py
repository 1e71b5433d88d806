"""``realsense``: an Intel RealSense D4xx depth camera through librealsense's Python bindings.

The device is chosen by serial number (or the first one found). Its depth sensor streams z16 at
the configured ``width x height @ fps``; metres are ``raw * depth_scale`` with the scale read from
the device (``depth_sensor.get_depth_scale()``, typically 0.001 m on a D4xx; REFERENCE.md "Intel
RealSense"). The intrinsics and the distortion model come from the stream profile of the frames
(``video_stream_profile.get_intrinsics()``), so a decimated or colour-aligned frame carries the
intrinsics librealsense computed for it. Frame times come from the device: with
``global_time: true`` (the default) the depth sensor's ``global_time_enabled`` option puts its
hardware stamps on the host's clock, and ``timestamps: device`` maps them onto the rig clock
(``t = t_anchor + (stamp - stamp_anchor)``, re-anchored when the two drift apart by more than
``max_clock_offset_s``), which keeps the device's frame spacing free of USB/arrival jitter.

Librealsense's own post-processing blocks run on every frame, in the order its documentation
recommends: decimation -> depth-to-disparity -> spatial -> temporal -> disparity-to-depth -> hole
filling, each enabled and tuned by a parameter. With ``color: true`` the colour sensor streams too
and ``rs.align`` reprojects the depth into the colour camera (the frame's intrinsics are then the
colour camera's, and the frame carries the RGB image).

Frames are read by a background thread (:class:`depthservo.hal.cameras.grabber.FrameGrabber`, as
for the Kinect): ``read(timeout)`` never waits longer than ``timeout`` and raises
:class:`depthservo.hal.errors.DeviceTimeout` when the newest frame is older than ``stale_after_s``.
Health counters: ``frames``, ``stale_frames``, ``grab_errors``, ``grab_failures`` (as the Kinect),
``bad_frames`` (not z16 or a wrong size), ``duplicate_frames`` (a frame number served twice),
``dropped_frames`` (gaps in the device's frame numbers) and ``timestamp_resyncs``.

The bindings come from the ``pyrealsense2`` wheel (``pip install 'depthservo[realsense]'``). The
wheel links libusb-1.0; on a machine without it, the ``libusb-package`` wheel's copy is loaded
(``RTLD_GLOBAL``) before pyrealsense2 is imported. Devices are reached through the sensor API
(``sensor.open(profile)``, ``sensor.start(queue or syncer)``), the same path ``rs.pipeline`` takes
inside, so a librealsense ``software_device`` fed with known frames exercises exactly this code.
"""

from __future__ import annotations

import ctypes
import importlib
import logging
from collections.abc import Callable, Sequence
from typing import Any, ClassVar, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, PositiveFloat, PositiveInt, model_validator

from depthservo.hal.cameras.grabber import FrameGrabber
from depthservo.hal.clock import Clock
from depthservo.hal.errors import DeviceError, MissingDependencyError
from depthservo.hal.interfaces import DepthCamera
from depthservo.hal.types import CameraIntrinsics, DepthFrame

log = logging.getLogger(__name__)

INSTALL_HINT = (
    "the realsense backend needs Intel's librealsense Python bindings: "
    "pip install 'depthservo[realsense]' (the pyrealsense2 and libusb-package wheels); "
    "then check with `python -c 'import pyrealsense2'`. On Linux a camera also needs the udev "
    "rules of librealsense (99-realsense-libusb.rules) to be opened without root"
)

HOLE_FILLING_MODES: dict[str, int] = {  # rs.hole_filling_filter's holes_fill values
    "fill_from_left": 0,
    "farthest_from_around": 1,
    "nearest_from_around": 2,
}


def _load_libusb() -> bool:
    """Load the libusb-package wheel's libusb-1.0 globally; False when that wheel is absent."""
    try:
        libusb_package = importlib.import_module("libusb_package")
    except ImportError:
        return False
    path = libusb_package.get_library_path()
    if path is None:
        return False
    ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
    log.debug("loaded libusb-1.0 from %s", path)
    return True


def load_pyrealsense2() -> Any:
    """Import ``pyrealsense2`` (loading libusb from ``libusb-package`` when the system has none),
    or raise :class:`MissingDependencyError` saying how to install it."""
    try:
        return importlib.import_module("pyrealsense2")
    except ImportError as first:
        if "libusb" not in str(first) or not _load_libusb():
            raise MissingDependencyError(f"{INSTALL_HINT} (import failed: {first})") from None
    try:
        return importlib.import_module("pyrealsense2")
    except ImportError as exc:
        raise MissingDependencyError(f"{INSTALL_HINT} (import failed: {exc})") from None


# -- parameters -----------------------------------------------------------------------------------
class SpatialFilterParams(BaseModel):
    """librealsense's edge-preserving spatial filter (``rs.spatial_filter``)."""

    model_config = ConfigDict(extra="forbid")
    magnitude: int = Field(2, ge=1, le=5, description="filter iterations")
    smooth_alpha: float = Field(0.5, ge=0.25, le=1.0, description="alpha of the recursive filter")
    smooth_delta: float = Field(20.0, ge=1.0, le=50.0, description="step (disparity units) kept as an edge")
    holes_fill: int = Field(0, ge=0, le=5, description="0 none, 1..4 = 2/4/8/16 px, 5 unlimited")


class TemporalFilterParams(BaseModel):
    """librealsense's temporal filter (``rs.temporal_filter``): averages over frames, keeps edges."""

    model_config = ConfigDict(extra="forbid")
    smooth_alpha: float = Field(0.4, ge=0.0, le=1.0, description="weight of the newest frame")
    smooth_delta: float = Field(20.0, ge=1.0, le=100.0, description="step (disparity units) kept as motion")
    persistence: int = Field(3, ge=0, le=8, description="persistence mode (0 off ... 8 always)")


class RealSenseParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    serial: str | None = Field(None, description="serial number of the camera (default: the first found)")
    width: PositiveInt = Field(640, description="depth stream width (px)")
    height: PositiveInt = Field(480, description="depth stream height (px)")
    fps: PositiveInt = Field(30, description="stream rate (Hz)")
    color: bool = Field(False, description="also stream colour and align the depth to it (rs.align)")
    color_width: PositiveInt | None = Field(None, description="colour stream width (default: width)")
    color_height: PositiveInt | None = Field(None, description="colour stream height (default: height)")
    decimation: int = Field(1, ge=1, le=8, description="decimation filter magnitude (1 = off)")
    spatial: SpatialFilterParams | None = Field(None, description="spatial filter (off when absent)")
    temporal: TemporalFilterParams | None = Field(None, description="temporal filter (off when absent)")
    hole_filling: Literal["fill_from_left", "farthest_from_around", "nearest_from_around"] | None = Field(
        None, description="hole filling filter mode (off when absent)"
    )
    disparity_domain: bool = Field(
        True, description="run the spatial and temporal filters on disparity (librealsense's advice)"
    )
    min_depth_m: float = Field(0.0, ge=0.0, description="depths below this become 0 (no measurement)")
    max_depth_m: PositiveFloat = Field(10.0, description="depths above this become 0 (no measurement)")
    global_time: bool = Field(True, description="device stamps on the host clock (global_time_enabled)")
    timestamps: Literal["device", "arrival"] = Field(
        "device", description="frame times from the device's stamps, or the rig clock at arrival"
    )
    max_clock_offset_s: PositiveFloat = Field(
        0.5, description="re-anchor device stamps to the rig clock when they drift apart by more"
    )
    read_timeout_s: PositiveFloat = Field(0.1, description="longest time read() waits for a fresh frame")
    stale_after_s: PositiveFloat = Field(0.25, description="a frame older than this is stale")
    frame_id: str = Field("camera", description="frame id of the frames")

    @model_validator(mode="after")
    def _decimation_without_color(self) -> RealSenseParams:
        if self.color and self.decimation > 1:
            raise ValueError("decimation > 1 cannot be combined with color (the aligned depth has the "
                             "colour image's size); use a smaller colour stream instead")
        return self


# -- conversion helpers ---------------------------------------------------------------------------
def intrinsics_from_rs(intr: Any) -> tuple[CameraIntrinsics, str]:
    """``rs.intrinsics`` -> (:class:`CameraIntrinsics`, distortion model name).

    The coefficients are kept only when one is non-zero (D4xx depth reports Brown-Conrady zeros).
    """
    coeffs = tuple(float(c) for c in intr.coeffs)
    model = str(intr.model).rsplit(".", 1)[-1]
    ci = CameraIntrinsics(
        float(intr.fx), float(intr.fy), float(intr.ppx), float(intr.ppy), int(intr.width), int(intr.height),
        coeffs if any(coeffs) else (),
    )
    return ci, model


def decimated_intrinsics(native: CameraIntrinsics, magnitude: int) -> CameraIntrinsics:
    """Intrinsics librealsense's decimation filter gives a z16 frame: size ``w // m`` padded up to a
    multiple of 4, focal lengths and principal point divided by ``m`` (decimation-filter.cpp), in
    the float32 arithmetic of ``rs2_intrinsics``."""
    if magnitude <= 1:
        return native
    w = (native.width // magnitude + 3) // 4 * 4
    h = (native.height // magnitude + 3) // 4 * 4
    fx, fy, cx, cy = (float(np.float32(v) / np.float32(magnitude))
                      for v in (native.fx, native.fy, native.cx, native.cy))
    return CameraIntrinsics(fx, fy, cx, cy, w, h, native.distortion)


def _serial(rs: Any, device: Any) -> str:
    info = rs.camera_info.serial_number
    return str(device.get_info(info)) if device.supports(info) else ""


class RealSenseCamera(DepthCamera):
    """Intel RealSense depth camera via pyrealsense2: device scale and intrinsics, librealsense's
    filters, device time stamps, background reader (see the module doc)."""

    Params: ClassVar[type[RealSenseParams]] = RealSenseParams

    def __init__(
        self,
        name: str,
        params: RealSenseParams | None = None,
        clock: Clock | None = None,
        bindings: Any = None,
        devices: Callable[[], Sequence[Any]] | None = None,
    ) -> None:
        super().__init__(name, clock)
        self.params = params or RealSenseParams.model_validate({})
        self.rs = bindings if bindings is not None else load_pyrealsense2()
        self._devices = devices if devices is not None else self._query_devices
        self._context: Any = None
        self.device: Any = None
        self.serial = ""
        self.depth_scale = float("nan")
        self.distortion_model = "none"
        self.last_device_stamp_ms = float("nan")
        self.last_timestamp_domain = ""
        self._sensors: list[tuple[Any, Any]] = []  # (sensor, profile) opened together
        self._queue: Any = None
        self._filters: list[Any] = []
        self._align: Any = None
        self._intrinsics: CameraIntrinsics | None = None
        self._intrinsics_cache: dict[tuple[Any, ...], CameraIntrinsics] = {}
        self._anchor: tuple[float, float] | None = None
        self._last_number: int | None = None
        self._sequence = 0
        self._grabber = FrameGrabber(name, self._grab, self.clock, self.count)

    @classmethod
    def build(cls, name: str, params: RealSenseParams, ctx: Any) -> RealSenseCamera:
        return cls(name, params, ctx.clock)

    def _query_devices(self) -> Sequence[Any]:
        if self._context is None:
            self._context = self.rs.context()
        return list(self._context.query_devices())

    # -- DepthCamera -------------------------------------------------------------------------
    @property
    def intrinsics(self) -> CameraIntrinsics:
        if self._intrinsics is None:
            p = self.params
            w, h = (p.color_width or p.width, p.color_height or p.height) if p.color else (p.width, p.height)
            # before connect: a nominal pinhole guess of the right size (replaced by the profile's)
            return CameraIntrinsics(float(w), float(w), (w - 1) / 2.0, (h - 1) / 2.0, w, h)
        return self._intrinsics

    @property
    def rate_hz(self) -> float:
        return float(self.params.fps)

    # -- lifecycle ---------------------------------------------------------------------------
    def _connect(self) -> None:
        rs, p = self.rs, self.params
        found = list(self._devices())
        serials = [_serial(rs, d) for d in found]
        if not found:
            raise DeviceError(self.name, "no RealSense device found: check the USB 3 cable and the udev "
                              "rules (librealsense's 99-realsense-libusb.rules), or use the replay backend")
        if p.serial is None:
            index = 0
        elif p.serial in serials:
            index = serials.index(p.serial)
        else:
            raise DeviceError(
                self.name, f"no RealSense with serial {p.serial!r}; connected: {', '.join(serials) or 'none'}"
            )
        self.device, self.serial = found[index], serials[index]
        depth_sensor = self.device.first_depth_sensor()
        self.depth_scale = float(depth_sensor.get_depth_scale())
        if depth_sensor.supports(rs.option.global_time_enabled):
            depth_sensor.set_option(rs.option.global_time_enabled, 1.0 if p.global_time else 0.0)
        depth_profile = self._find_profile(depth_sensor, rs.stream.depth, rs.format.z16, p.width, p.height)
        self._sensors = [(depth_sensor, depth_profile)]
        native, model = intrinsics_from_rs(depth_profile.as_video_stream_profile().get_intrinsics())
        if p.color:
            color_sensor = self._sensor_streaming(rs.stream.color)
            cw, ch = p.color_width or p.width, p.color_height or p.height
            color_profile = self._find_profile(color_sensor, rs.stream.color, rs.format.rgb8, cw, ch)
            self._sensors.append((color_sensor, color_profile))
            native, model = intrinsics_from_rs(color_profile.as_video_stream_profile().get_intrinsics())
        self._intrinsics = decimated_intrinsics(native, p.decimation)
        self.distortion_model = model
        self._filters = self._make_filters()
        self._align = rs.align(rs.stream.color) if p.color else None
        log.info("%s: RealSense %s, depth scale %.6g m, %s", self.name, self.serial, self.depth_scale,
                 self._intrinsics)

    def _sensor_streaming(self, stream: Any) -> Any:
        """The device's sensor offering ``stream`` (a D4xx's "RGB Camera" for colour)."""
        for sensor in self.device.query_sensors():
            if any(p.stream_type() == stream for p in sensor.get_stream_profiles()):
                return sensor
        raise DeviceError(
            self.name, f"the camera {self.serial} has no {stream} sensor (color: true needs one)"
        )

    def _find_profile(self, sensor: Any, stream: Any, fmt: Any, width: int, height: int) -> Any:
        fps = self.params.fps
        modes = []
        for profile in sensor.get_stream_profiles():
            if profile.stream_type() != stream or profile.format() != fmt:
                continue
            video = profile.as_video_stream_profile()
            modes.append(f"{video.width()}x{video.height()}@{profile.fps()}")
            if (video.width(), video.height(), profile.fps()) == (width, height, fps):
                return profile
        raise DeviceError(
            self.name, f"the camera {self.serial} has no {stream} {fmt} stream {width}x{height}@{fps}; "
            f"it offers {', '.join(sorted(set(modes))) or 'none'}"
        )

    def _make_filters(self) -> list[Any]:
        rs, p = self.rs, self.params
        chain: list[Any] = []
        if p.decimation > 1:
            dec = rs.decimation_filter()
            dec.set_option(rs.option.filter_magnitude, float(p.decimation))
            chain.append(dec)
        smoothing: list[Any] = []
        if p.spatial is not None:
            spatial = rs.spatial_filter()
            spatial.set_option(rs.option.filter_magnitude, float(p.spatial.magnitude))
            spatial.set_option(rs.option.filter_smooth_alpha, p.spatial.smooth_alpha)
            spatial.set_option(rs.option.filter_smooth_delta, p.spatial.smooth_delta)
            spatial.set_option(rs.option.holes_fill, float(p.spatial.holes_fill))
            smoothing.append(spatial)
        if p.temporal is not None:
            temporal = rs.temporal_filter()
            temporal.set_option(rs.option.filter_smooth_alpha, p.temporal.smooth_alpha)
            temporal.set_option(rs.option.filter_smooth_delta, p.temporal.smooth_delta)
            temporal.set_option(rs.option.holes_fill, float(p.temporal.persistence))
            smoothing.append(temporal)
        if smoothing and p.disparity_domain:
            smoothing = [rs.disparity_transform(True), *smoothing, rs.disparity_transform(False)]
        chain += smoothing
        if p.hole_filling is not None:
            chain.append(rs.hole_filling_filter(HOLE_FILLING_MODES[p.hole_filling]))
        return chain

    def _activate(self) -> None:
        rs = self.rs
        self._queue = rs.syncer() if len(self._sensors) > 1 else rs.frame_queue(2)
        for sensor, profile in self._sensors:
            sensor.open(profile)
            sensor.start(self._queue)
        self._anchor, self._last_number = None, None
        self._grabber.start()

    def _deactivate(self) -> None:
        self._grabber.stop()
        for sensor, _ in self._sensors:
            try:
                sensor.stop()
                sensor.close()
            except RuntimeError as exc:  # librealsense raises RuntimeError for a lost device
                log.warning("%s: stopping %s: %s", self.name, sensor, exc)
        self._queue = None

    def _close(self) -> None:
        self._sensors, self._filters, self._align = [], [], None
        self.device = self._context = None

    # -- frames ------------------------------------------------------------------------------
    def _wait(self) -> tuple[Any, Any]:
        """(depth frame, colour frame or None) from the queue, or (None, None) within 100 ms."""
        queue = self._queue
        if queue is None:
            return None, None
        if self._align is None:
            ok, frame = queue.try_wait_for_frame(100)
            return (frame.as_depth_frame() if ok else None), None
        ok, frames = queue.try_wait_for_frames(100)
        if not ok or frames.size() < 2:
            return None, None
        aligned = self._align.process(frames).as_frameset()
        return aligned.get_depth_frame(), aligned.get_color_frame()

    def _grab(self) -> DepthFrame | None:
        rs = self.rs
        depth, color = self._wait()
        if depth is None or not depth:
            return None
        number = int(depth.get_frame_number())
        if self._last_number is not None:
            if number == self._last_number:
                self.count("duplicate_frames")
                return None
            if number > self._last_number + 1:
                self.count("dropped_frames", number - self._last_number - 1)
        self._last_number = number
        if depth.profile.format() != rs.format.z16:
            self.count("bad_frames")
            log.debug("%s: dropped a %s depth frame", self.name, depth.profile.format())
            return None
        for block in self._filters:
            depth = block.process(depth)
        depth = depth.as_depth_frame()
        intr = self._frame_intrinsics(depth)
        raw = np.asanyarray(depth.get_data())
        if raw.dtype != np.uint16 or raw.shape != intr.shape:
            self.count("bad_frames")
            return None
        rgb = None
        if color is not None and color:
            rgb = np.array(np.asanyarray(color.get_data()), dtype=np.uint8, copy=True)
            if rgb.shape != (*intr.shape, 3):
                self.count("bad_color_frames")
                rgb = None
        self._sequence += 1
        return DepthFrame(
            depth=self.depth_from_raw(raw),
            intrinsics=intr,
            timestamp=self._timestamp(depth),
            frame_id=self.params.frame_id,
            sequence=self._sequence,
            color=rgb,
        )

    def depth_from_raw(self, raw: NDArray[np.uint16]) -> NDArray[np.float32]:
        """z16 -> float32 metres (``raw * depth_scale``; 0 stays 0), outside [min, max] -> 0."""
        z = raw.astype(np.float32) * np.float32(self.depth_scale)
        bad = (z < self.params.min_depth_m) | (z > self.params.max_depth_m)
        return np.where(bad, np.float32(0.0), z).astype(np.float32)

    def _frame_intrinsics(self, frame: Any) -> CameraIntrinsics:
        rsi = frame.profile.as_video_stream_profile().get_intrinsics()
        key = (rsi.width, rsi.height, rsi.fx, rsi.fy, rsi.ppx, rsi.ppy, tuple(rsi.coeffs))
        intr = self._intrinsics_cache.get(key)
        if intr is None:
            intr, self.distortion_model = intrinsics_from_rs(rsi)
            self._intrinsics_cache[key] = intr
            if intr != self._intrinsics:
                log.info("%s: frames carry %s (expected %s)", self.name, intr, self._intrinsics)
                self._intrinsics = intr
        return intr

    def _timestamp(self, frame: Any) -> float:
        """The frame's time on the rig clock (see the module doc, ``timestamps``)."""
        now = self.clock.now()
        stamp_ms = float(frame.get_timestamp())
        self.last_device_stamp_ms = stamp_ms
        self.last_timestamp_domain = str(frame.get_frame_timestamp_domain()).rsplit(".", 1)[-1]
        if self.params.timestamps == "arrival":
            return now
        if self._anchor is not None:
            t = self._anchor[0] + (stamp_ms - self._anchor[1]) / 1000.0
            if abs(t - now) <= self.params.max_clock_offset_s:
                return t
            self.count("timestamp_resyncs")
            log.info("%s: device stamps %.3f s off the rig clock; re-anchored", self.name, t - now)
        self._anchor = (now, stamp_ms)
        return now

    def _read_frame(self, timeout: float | None) -> DepthFrame:
        t = self.params.read_timeout_s if timeout is None else timeout
        return self._grabber.newest(t, self.params.stale_after_s)
