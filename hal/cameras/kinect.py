"""``kinect.freenect``: a Kinect v1 through libfreenect's Python bindings (module ``freenect``).

Depth registered to colour (the default, ``depth_format: registered``). The Kinect measures depth
with its IR camera, about 2.5 cm beside the colour camera: a raw depth pixel (u, v) and the colour
pixel (u, v) do not see the same point (10-20 px apart at 1 m). Laws that read depth at colour
pixels (seed 003's marks, seed 001's features) need the two registered. Two ways:

* ``depth_format: registered``: libfreenect's ``FREENECT_DEPTH_REGISTERED`` (format 4): depth in
  mm re-projected onto the 640x480 colour image by libfreenect with the registration tables the
  device stores at the factory (``freenect.sync_get_depth(index, DEPTH_REGISTERED)``);
* ``depth_format: 11bit`` or ``mm`` with a ``registration`` block (the calibration applied here):
  the depth camera's intrinsics and its pose in the colour camera frame (from a calibration such
  as ROS's kinect_calibration, or the device's factory values); the depth map is re-projected with
  :func:`depthservo.hal.cameras.registration.register_depth`.

``11bit`` or ``mm`` without ``registration`` is unregistered: the camera reports
``registered_depth = False`` and the controllers of colour-pixel laws refuse it.

Raw 11-bit disparity (``sync_get_depth(index, DEPTH_11BIT)`` returns a uint16 480x640 array and
a device time stamp, or ``None``) is turned into metres with the OpenKinect calibration
(../shared/REFERENCE.md, "Kinect v1")::

    z = 1 / (raw * -0.0030711016 + 3.3309495161)        (reciprocal, the default)
    z = 0.1236 * tan(raw / 2842.5 + 1.1863)             (tangent, optional)

raw = 2047 means "no measurement" and raw > 1023 is ignored (both give 0); ``mm`` and
``registered`` give millimetres, 0 = no measurement. 320x240 is the 640x480 image sampled every
second row and column (no averaging); the intrinsics (of the colour camera: fx = fy = 525,
cx = 319.5, cy = 239.5 at 640x480 by default) are scaled with it. Colour comes from
``sync_get_video(index, VIDEO_RGB)`` (uint8 480x640x3 RGB).

A background thread (:class:`depthservo.hal.cameras.grabber.FrameGrabber`) does the blocking calls, so
``read(timeout)`` never waits longer than ``timeout`` (default ``read_timeout_s``) and raises
:class:`depthservo.hal.errors.DeviceTimeout` when the newest frame is older than ``stale_after_s``.
Malformed arrays from the bindings are counted (``bad_frames``) and dropped.
"""

from __future__ import annotations

import importlib
import logging
from typing import Any, ClassVar, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, PositiveFloat, model_validator

from depthservo.hal.cameras.grabber import GrabberCamera
from depthservo.hal.cameras.registration import register_depth
from depthservo.hal.clock import Clock
from depthservo.hal.config import TransformConfig
from depthservo.hal.errors import MissingDependencyError
from depthservo.hal.types import CameraIntrinsics, DepthFrame

log = logging.getLogger(__name__)

RAW_NO_MEASUREMENT = 2047
RAW_MAX_VALID = 1023
NATIVE_WIDTH, NATIVE_HEIGHT = 640, 480

# libfreenect's format enums (freenect_depth_format / freenect_video_format): used only when the
# bindings do not expose the constants themselves.
_DEPTH_11BIT, _DEPTH_REGISTERED, _DEPTH_MM, _VIDEO_RGB = 0, 4, 5, 0

INSTALL_HINT = (
    "the kinect.freenect backend needs libfreenect's Python bindings (module 'freenect'). Install "
    "libfreenect (Debian/Ubuntu: apt install libfreenect-dev) and its Python wrapper: build "
    "libfreenect from source with `cmake -DBUILD_PYTHON3=ON` (the wrapper in wrappers/python), or "
    "`pip install freenect`, which compiles the same wrapper against the installed libfreenect; "
    "then check with `python -c 'import freenect'`"
)


def disparity_lut(model: Literal["reciprocal", "tangent"] = "reciprocal") -> NDArray[np.float32]:
    """Metres for every raw value 0..2047 (0 for 2047 and for raw > 1023)."""
    raw = np.arange(2048, dtype=np.float64)
    if model == "reciprocal":
        with np.errstate(divide="ignore"):
            z = 1.0 / (raw * -0.0030711016 + 3.3309495161)
    elif model == "tangent":
        z = 0.1236 * np.tan(raw / 2842.5 + 1.1863)
    else:
        raise ValueError(f"unknown disparity model {model!r} (reciprocal, tangent)")
    z[RAW_MAX_VALID + 1 :] = 0.0
    z[~np.isfinite(z) | (z < 0)] = 0.0
    return z.astype(np.float32)


_LUTS = {m: disparity_lut(m) for m in ("reciprocal", "tangent")}  # type: ignore[arg-type]


def raw_to_metres(
    raw: NDArray[np.integer[Any]], model: Literal["reciprocal", "tangent"] = "reciprocal"
) -> NDArray[np.float32]:
    """Raw 11-bit disparity -> float32 metres, 0 where there is no measurement (see module doc)."""
    r = np.asarray(raw)
    lut = _LUTS[model]
    out = lut[np.clip(r, 0, 2047).astype(np.intp)]
    return np.where((r >= 0) & (r <= RAW_MAX_VALID), out, np.float32(0.0)).astype(np.float32)


def load_freenect() -> Any:
    """Import the ``freenect`` bindings or raise :class:`MissingDependencyError` saying how to install."""
    try:
        return importlib.import_module("freenect")
    except ImportError as exc:
        raise MissingDependencyError(f"{INSTALL_HINT} (import failed: {exc})") from None


class DepthRegistration(BaseModel):
    """The depth (IR) camera's calibration, to register raw depth to the colour image here.

    No defaults: every Kinect has its own (ROS kinect_calibration, or the factory values read from
    the device); the colour camera's intrinsics are the camera's ``fx, fy, cx, cy``.
    """

    model_config = ConfigDict(extra="forbid")
    fx: PositiveFloat = Field(description="depth camera focal length x at 640x480 (px)")
    fy: PositiveFloat = Field(description="depth camera focal length y at 640x480 (px)")
    cx: float = Field(description="depth camera principal point x at 640x480 (px), IR-depth shift included")
    cy: float = Field(description="depth camera principal point y at 640x480 (px)")
    color_T_depth: TransformConfig = Field(
        description="pose of the depth camera in the colour camera frame (x right, y down, z forward; "
        "about 2.5 cm along x on a Kinect v1)"
    )


class KinectParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    index: int = Field(0, ge=0, description="libfreenect device index")
    resolution: Literal["640x480", "320x240"] = Field(
        "640x480", description="640x480, or 320x240 sampled every second pixel"
    )
    depth_format: Literal["registered", "11bit", "mm"] = Field(
        "registered",
        description="registered: libfreenect's DEPTH_REGISTERED (mm at the colour pixels); 11bit: raw "
        "disparity converted here; mm: libfreenect's DEPTH_MM (unregistered mm)",
    )
    registration: DepthRegistration | None = Field(
        None, description="register 11bit/mm depth to colour here with this calibration"
    )
    disparity_model: Literal["reciprocal", "tangent"] = Field(
        "reciprocal", description="raw-to-metres formula (REFERENCE.md, Kinect v1)"
    )
    color: bool = Field(True, description="also grab the RGB image")
    fx: PositiveFloat = Field(525.0, description="focal length x at 640x480 (px)")
    fy: PositiveFloat = Field(525.0, description="focal length y at 640x480 (px)")
    cx: float = Field(319.5, description="principal point x at 640x480 (px)")
    cy: float = Field(239.5, description="principal point y at 640x480 (px)")
    distortion: tuple[float, ...] = Field((), description="distortion coefficients")
    min_depth_m: float = Field(0.0, ge=0.0, description="depths below this become 0 (no measurement)")
    max_depth_m: PositiveFloat = Field(10.0, description="depths above this become 0 (no measurement)")
    read_timeout_s: PositiveFloat = Field(0.1, description="longest time read() waits for a fresh frame")
    stale_after_s: PositiveFloat = Field(0.25, description="a frame older than this is stale")
    rate_hz: PositiveFloat = Field(30.0, description="nominal frame rate")
    frame_id: str = Field("camera", description="frame id of the frames")

    @model_validator(mode="after")
    def _one_registration(self) -> KinectParams:
        if self.depth_format == "registered" and self.registration is not None:
            raise ValueError(
                "registration is for 11bit/mm depth: depth_format 'registered' is registered already"
            )
        return self

    @property
    def registered(self) -> bool:
        return self.depth_format == "registered" or self.registration is not None


class KinectCamera(GrabberCamera):
    """Kinect v1 via libfreenect: depth registered to colour (or raw), colour, background reader."""

    Params: ClassVar[type[KinectParams]] = KinectParams

    def __init__(
        self, name: str, params: KinectParams | None = None, clock: Clock | None = None, bindings: Any = None
    ) -> None:
        super().__init__(name, clock)
        self.params = params or KinectParams()
        self.freenect = bindings if bindings is not None else load_freenect()
        native = CameraIntrinsics(
            self.params.fx, self.params.fy, self.params.cx, self.params.cy,
            NATIVE_WIDTH, NATIVE_HEIGHT, tuple(self.params.distortion),
        )
        self._step = 2 if self.params.resolution == "320x240" else 1
        self._intrinsics = native if self._step == 1 else native.scaled(320, 240)
        self._depth_format = {
            "registered": getattr(self.freenect, "DEPTH_REGISTERED", _DEPTH_REGISTERED),
            "mm": getattr(self.freenect, "DEPTH_MM", _DEPTH_MM),
            "11bit": getattr(self.freenect, "DEPTH_11BIT", _DEPTH_11BIT),
        }[self.params.depth_format]
        self._native = native
        reg = self.params.registration
        self._depth_native = (
            None if reg is None
            else CameraIntrinsics(reg.fx, reg.fy, reg.cx, reg.cy, NATIVE_WIDTH, NATIVE_HEIGHT)
        )
        self._color_T_depth = None if reg is None else reg.color_T_depth.matrix()
        self._video_format = getattr(self.freenect, "VIDEO_RGB", _VIDEO_RGB)
        self._last_device_stamp: object = None

    @property
    def registered_depth(self) -> bool:
        """Depth at colour pixels: libfreenect's registered mode or a ``registration`` calibration."""
        return bool(self.params.registered)

    # -- lifecycle ---------------------------------------------------------------------------
    def _deactivate(self) -> None:
        super()._deactivate()
        stop = getattr(self.freenect, "sync_stop", None)
        if callable(stop):
            stop()

    # -- conversion --------------------------------------------------------------------------
    def depth_from_raw(self, raw: NDArray[np.integer[Any]]) -> NDArray[np.float32]:
        """A native 480x640 raw depth array -> metres at the configured resolution (registered to
        colour with the ``registration`` calibration when there is one)."""
        software = self._depth_native is not None and self._color_T_depth is not None
        r = raw if software else raw[:: self._step, :: self._step]  # register at full resolution
        if self.params.depth_format == "11bit":
            z = raw_to_metres(r, self.params.disparity_model)
        else:
            z = r.astype(np.float32) / np.float32(1000.0)
        if self._depth_native is not None and self._color_T_depth is not None:
            z = register_depth(z, self._depth_native, self._native, self._color_T_depth)
            z = z[:: self._step, :: self._step]
        bad = (z < self.params.min_depth_m) | (z > self.params.max_depth_m)
        return np.where(bad, np.float32(0.0), z).astype(np.float32)

    def _grab(self) -> DepthFrame | None:
        got = self.freenect.sync_get_depth(self.params.index, self._depth_format)
        if got is None:
            return None
        raw, device_stamp = got
        shape_ok = isinstance(raw, np.ndarray) and raw.shape == (NATIVE_HEIGHT, NATIVE_WIDTH)
        if not shape_ok or raw.dtype.kind not in "ui":
            self.count("bad_frames")
            log.debug("%s: dropped a depth array of %s", self.name, getattr(raw, "shape", type(raw)))
            return None
        if device_stamp is not None and device_stamp == self._last_device_stamp:
            self.count("duplicate_frames")
            return None
        self._last_device_stamp = device_stamp
        color = self._grab_color() if self.params.color else None
        self._sequence += 1
        return DepthFrame(
            depth=self.depth_from_raw(raw),
            intrinsics=self._intrinsics,
            timestamp=self.clock.now(),
            frame_id=self.params.frame_id,
            sequence=self._sequence,
            color=color,
        )

    def _grab_color(self) -> NDArray[np.uint8] | None:
        got = self.freenect.sync_get_video(self.params.index, self._video_format)
        if got is None:
            self.count("color_failures")
            return None
        rgb = got[0]
        if not isinstance(rgb, np.ndarray) or rgb.shape != (NATIVE_HEIGHT, NATIVE_WIDTH, 3):
            self.count("bad_color_frames")
            return None
        return np.ascontiguousarray(rgb[:: self._step, :: self._step].astype(np.uint8, copy=False))

