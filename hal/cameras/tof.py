"""``tof.swissranger``: a SwissRanger-class time-of-flight camera (Mesa SR-3000 / SR-4000).

The chip gives a distance and an amplitude image (and on the SR-4000 a confidence map) per frame,
176 x 144 pixels (../shared/REFERENCE.md, "Time-of-flight camera"). Raw distances are uint16 over
the unambiguous range of the modulation frequency ``f``::

    R = c / (2 f)            (20 MHz -> 7.49 m, 30 MHz -> 5.0 m, 15 MHz -> 9.99 m)
    d = raw * R / 0xFFFF     (0xFFFF = the range itself: saturated / wrapped, no measurement)

raw 0 is also "no measurement" (the vendor library zeroes pixels below its amplitude threshold).
The distance is measured along the pixel's ray; the depth a :class:`depthservo.hal.types.DepthFrame` holds is
``z = d / sqrt(1 + x^2 + y^2)`` with (x, y) the pixel's normalised coordinates. Pixels whose
amplitude is below ``amplitude_threshold`` or whose confidence (0xFFFF = highest, scaled to 0..1)
is below ``confidence_threshold`` are masked to 0: noise grows as the amplitude falls.

The vendor library is reached through :class:`ToFAdapter`; :class:`LibMesaSRAdapter` implements it
with ctypes on libmesasr (MESA Imaging's driver). Integration time is set in seconds and turned
into the camera's register: SR-3000 ``(N + 1) * 0.2 ms``, SR-4000 ``0.3 ms + N * 0.1 ms``, N in 0..255.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import math
from dataclasses import dataclass
from typing import Any, ClassVar, Literal, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, PositiveFloat, PositiveInt

from depthservo.hal.cameras.grabber import GrabberCamera
from depthservo.hal.clock import Clock
from depthservo.hal.errors import ConfigError, DeviceError, MissingDependencyError
from depthservo.hal.registry import import_target
from depthservo.hal.types import CameraIntrinsics, DepthFrame

log = logging.getLogger(__name__)

SPEED_OF_LIGHT = 299_792_458.0
RAW_FULL_SCALE = 0xFFFF

Model = Literal["sr3000", "sr4000"]

# libmesasr's enum ModulationFrq (libMesaSR.h / definesSR.h): frequency (Hz) -> enum value.
MODULATION_CODES: dict[float, int] = {
    40e6: 0, 30e6: 1, 21e6: 2, 20e6: 3, 19e6: 4, 60e6: 5, 15e6: 6, 10e6: 7,
    29e6: 8, 31e6: 9, 14.5e6: 10, 15.5e6: 11,
}
DEFAULT_MODULATION_HZ: dict[str, float] = {"sr3000": 20e6, "sr4000": 30e6}
# libmesasr AcquireMode flags.
AM_COR_FIX_PTRN, AM_MEDIAN, AM_CONF_MAP, AM_DENOISE_ANF = 0x01, 0x04, 0x0100, 0x0800
DEFAULT_ACQUIRE_MODE: dict[str, int] = {
    "sr3000": AM_COR_FIX_PTRN | AM_MEDIAN,
    "sr4000": AM_COR_FIX_PTRN | AM_DENOISE_ANF | AM_CONF_MAP,
}
IT_DISTANCE, IT_AMPLITUDE, IT_CONF_MAP = 0, 1, 8  # ImgEntry::ImgType

INSTALL_HINT = (
    "the tof.swissranger backend needs MESA Imaging's libmesasr (libmesasr.so, from the SwissRanger "
    "driver package for Linux, libmesasr-dev .deb) on the library path; or name another vendor "
    "wrapper with the 'adapter' parameter ('module:factory' returning a hal.cameras.tof.ToFAdapter)"
)


# -- pure conversions ---------------------------------------------------------------------------
def unambiguous_range(modulation_hz: float) -> float:
    """R = c / (2 f): the distance at which the phase wraps (metres)."""
    if not (math.isfinite(modulation_hz) and modulation_hz > 0):
        raise ValueError(f"modulation frequency must be positive, got {modulation_hz}")
    return SPEED_OF_LIGHT / (2.0 * modulation_hz)


def raw_distance_to_metres(raw: NDArray[np.integer[Any]], modulation_hz: float) -> NDArray[np.float32]:
    """uint16 raw distance -> metres along the ray; 0 and 0xFFFF give 0 (no measurement)."""
    r = np.asarray(raw)
    d = r.astype(np.float64) * (unambiguous_range(modulation_hz) / RAW_FULL_SCALE)
    return np.where((r > 0) & (r < RAW_FULL_SCALE), d, 0.0).astype(np.float32)


def radial_to_depth(distance: NDArray[np.floating[Any]], intrinsics: CameraIntrinsics) -> NDArray[np.float32]:
    """Distance along each pixel's ray -> depth z = d / sqrt(1 + x^2 + y^2)."""
    x, y = intrinsics.normalised_grid()
    return (np.asarray(distance, dtype=np.float64) / np.sqrt(1.0 + x * x + y * y)).astype(np.float32)


def integration_register(model: Model, seconds: float) -> int:
    """Integration time (s) -> the camera's register N (nearest step); ValueError outside 0..255."""
    ms = seconds * 1e3
    n = round(ms / 0.2 - 1.0) if model == "sr3000" else round((ms - 0.3) / 0.1)
    if not 0 <= n <= 255:
        lo, hi = (integration_time(model, 0), integration_time(model, 255))
        raise ValueError(
            f"integration time {seconds * 1e3:.2f} ms is outside the {model}'s "
            f"{lo * 1e3:.1f}-{hi * 1e3:.1f} ms"
        )
    return int(n)


def integration_time(model: Model, register: int) -> float:
    """The camera's register N -> integration time (s)."""
    return (register + 1) * 0.2e-3 if model == "sr3000" else 0.3e-3 + register * 0.1e-3


# -- the vendor library -------------------------------------------------------------------------
@dataclass(frozen=True)
class ToFRawFrame:
    """What a ToF chip delivers per frame (uint16 images, rows x cols)."""

    distance: NDArray[np.uint16]
    amplitude: NDArray[np.uint16]
    confidence: NDArray[np.uint16] | None = None


@runtime_checkable
class ToFAdapter(Protocol):
    """The calls the camera needs from a vendor library (libmesasr or another wrapper)."""

    def open(self) -> tuple[int, int]:
        """Open the device; returns the image size (rows, cols)."""

    def set_modulation_frequency(self, hz: float) -> None: ...

    def set_integration_time(self, seconds: float) -> None: ...

    def acquire(self) -> ToFRawFrame | None:
        """Block until the next frame (at most the adapter's own timeout); None on failure."""

    def close(self) -> None: ...


class _ImgEntry(ctypes.Structure):
    _pack_ = 4
    _fields_ = (
        ("imgType", ctypes.c_int),
        ("dataType", ctypes.c_int),
        ("data", ctypes.c_void_p),
        ("width", ctypes.c_uint16),
        ("height", ctypes.c_uint16),
    )


def _load_libmesasr() -> Any:
    name = ctypes.util.find_library("mesasr")
    if name is None:
        raise MissingDependencyError(f"{INSTALL_HINT} (libmesasr not found)")
    try:
        return ctypes.CDLL(name)
    except OSError as exc:
        raise MissingDependencyError(f"{INSTALL_HINT} (loading {name} failed: {exc})") from None


class LibMesaSRAdapter:
    """:class:`ToFAdapter` over libmesasr with ctypes (SR_OpenUSB/SR_OpenETH, SR_Acquire, SR_GetImage...).

    ``lib`` defaults to the system's libmesasr; anything with the same functions can stand in.
    """

    def __init__(
        self,
        model: Model = "sr4000",
        connection: Literal["usb", "eth"] = "usb",
        serial: int = 0,
        ip: str | None = None,
        timeout_ms: int = 1000,
        acquire_mode: int | None = None,
        lib: Any = None,
    ) -> None:
        self.model = model
        self.connection = connection
        self.serial = serial
        self.ip = ip
        self.timeout_ms = timeout_ms
        self.acquire_mode = DEFAULT_ACQUIRE_MODE[model] if acquire_mode is None else acquire_mode
        self.lib = lib if lib is not None else _load_libmesasr()
        if isinstance(self.lib, ctypes.CDLL):
            self._declare(self.lib)
        self._cam = ctypes.c_void_p()
        self.shape = (0, 0)

    @staticmethod
    def _declare(lib: ctypes.CDLL) -> None:
        cam, pcam = ctypes.c_void_p, ctypes.POINTER(ctypes.c_void_p)
        protos: dict[str, tuple[Any, list[Any]]] = {
            "SR_OpenUSB": (ctypes.c_int, [pcam, ctypes.c_uint]),
            "SR_OpenETH": (ctypes.c_int, [pcam, ctypes.c_char_p]),
            "SR_Close": (ctypes.c_int, [cam]),
            "SR_SetMode": (ctypes.c_int, [cam, ctypes.c_int]),
            "SR_SetTimeout": (None, [cam, ctypes.c_int]),
            "SR_GetRows": (ctypes.c_uint, [cam]),
            "SR_GetCols": (ctypes.c_uint, [cam]),
            "SR_Acquire": (ctypes.c_int, [cam]),
            "SR_GetImage": (ctypes.c_void_p, [cam, ctypes.c_ubyte]),
            "SR_GetImageList": (ctypes.c_int, [cam, ctypes.POINTER(ctypes.POINTER(_ImgEntry))]),
            "SR_SetIntegrationTime": (ctypes.c_int, [cam, ctypes.c_ubyte]),
            "SR_SetModulationFrequency": (ctypes.c_int, [cam, ctypes.c_int]),
        }
        for fname, (restype, argtypes) in protos.items():
            fn = getattr(lib, fname)
            fn.restype, fn.argtypes = restype, argtypes

    def open(self) -> tuple[int, int]:
        if self.connection == "eth":
            if not self.ip:
                raise ConfigError("", "ip", "connection 'eth' needs the camera's ip address")
            n = self.lib.SR_OpenETH(ctypes.byref(self._cam), self.ip.encode())
            where = f"at {self.ip}"
        else:
            n = self.lib.SR_OpenUSB(ctypes.byref(self._cam), ctypes.c_uint(self.serial))
            where = f"on USB (serial {self.serial:#x})" if self.serial else "on USB"
        if n <= 0:
            raise DeviceError("libmesasr", f"no SwissRanger camera {where} (SR_Open returned {n})")
        self.lib.SR_SetTimeout(self._cam, self.timeout_ms)
        self.lib.SR_SetMode(self._cam, self.acquire_mode)
        self.shape = (int(self.lib.SR_GetRows(self._cam)), int(self.lib.SR_GetCols(self._cam)))
        return self.shape

    def set_modulation_frequency(self, hz: float) -> None:
        code = MODULATION_CODES.get(float(hz))
        if code is None:
            known = ", ".join(f"{f / 1e6:g}" for f in sorted(MODULATION_CODES))
            raise ConfigError(
                "", "modulation_frequency_hz", f"{hz / 1e6:g} MHz is not a libmesasr frequency ({known} MHz)"
            )
        if self.lib.SR_SetModulationFrequency(self._cam, code) < 0:
            raise DeviceError("libmesasr", f"the {self.model} refused {hz / 1e6:g} MHz")

    def set_integration_time(self, seconds: float) -> None:
        try:
            n = integration_register(self.model, seconds)
        except ValueError as exc:
            raise ConfigError("", "integration_time_s", str(exc)) from None
        if self.lib.SR_SetIntegrationTime(self._cam, n) < 0:
            raise DeviceError("libmesasr", f"SR_SetIntegrationTime({n}) failed")

    def _image(self, address: int | None) -> NDArray[np.uint16] | None:
        if not address:
            return None
        rows, cols = self.shape
        buf = (ctypes.c_uint16 * (rows * cols)).from_address(address)
        return np.ctypeslib.as_array(buf).reshape(rows, cols).copy()

    def acquire(self) -> ToFRawFrame | None:
        if self.lib.SR_Acquire(self._cam) < 0:
            return None
        distance = self._image(self.lib.SR_GetImage(self._cam, IT_DISTANCE))
        amplitude = self._image(self.lib.SR_GetImage(self._cam, IT_AMPLITUDE))
        if distance is None or amplitude is None:
            return None
        confidence = None
        if self.acquire_mode & AM_CONF_MAP:
            entries = ctypes.POINTER(_ImgEntry)()
            n = self.lib.SR_GetImageList(self._cam, ctypes.byref(entries))
            for k in range(max(0, int(n))):
                if entries[k].imgType == IT_CONF_MAP:
                    confidence = self._image(entries[k].data)
        return ToFRawFrame(distance, amplitude, confidence)

    def close(self) -> None:
        if self._cam:
            self.lib.SR_Close(self._cam)
            self._cam = ctypes.c_void_p()


# -- the camera ---------------------------------------------------------------------------------
class SwissRangerParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    model: Model = Field("sr4000", description="sr3000 or sr4000 (integration-time register, defaults)")
    connection: Literal["usb", "eth"] = Field("usb", description="how libmesasr reaches the camera")
    serial: int = Field(0, ge=0, description="USB serial number (0: the first camera found)")
    ip: str | None = Field(None, description="camera IP address for connection 'eth'")
    modulation_frequency_hz: PositiveFloat | None = Field(
        None, description="LED modulation frequency; default 20 MHz (sr3000) / 30 MHz (sr4000)"
    )
    integration_time_s: PositiveFloat | None = Field(
        None, description="integration time (s); None keeps the camera's setting"
    )
    amplitude_threshold: float = Field(
        0.0, ge=0.0, description="pixels with a lower raw amplitude get depth 0"
    )
    confidence_threshold: float = Field(
        0.0, ge=0.0, le=1.0, description="pixels with a lower confidence (0..1) get depth 0"
    )
    distance_is_radial: bool = Field(True, description="raw distance is along the ray (converted to z)")
    width: PositiveInt = Field(176, description="image width (px)")
    height: PositiveInt = Field(144, description="image height (px)")
    fx: PositiveFloat = Field(250.3, description="focal length x (px), a published SR calibration")
    fy: PositiveFloat | None = Field(None, description="focal length y (px); default fx")
    cx: float = Field(89.2, description="principal point x (px)")
    cy: float = Field(70.0, description="principal point y (px)")
    min_depth_m: float = Field(0.0, ge=0.0, description="depths below this become 0")
    max_depth_m: PositiveFloat | None = Field(None, description="depths above this become 0")
    read_timeout_s: PositiveFloat = Field(0.1, description="longest time read() waits for a fresh frame")
    stale_after_s: PositiveFloat = Field(0.25, description="a frame older than this is stale")
    rate_hz: PositiveFloat = Field(30.0, description="nominal frame rate")
    adapter: str | None = Field(None, description="'module:factory(params) -> ToFAdapter'; default libmesasr")
    frame_id: str = Field("camera", description="frame id of the frames")


class SwissRangerCamera(GrabberCamera):
    """SwissRanger-class ToF camera: distance + amplitude, masking, unambiguous-range scaling."""

    Params: ClassVar[type[SwissRangerParams]] = SwissRangerParams

    def __init__(
        self,
        name: str,
        params: SwissRangerParams | None = None,
        clock: Clock | None = None,
        adapter: ToFAdapter | None = None,
    ) -> None:
        super().__init__(name, clock)
        p = params or SwissRangerParams()
        self.params = p
        self.modulation_hz = p.modulation_frequency_hz or DEFAULT_MODULATION_HZ[p.model]
        self.range_m = unambiguous_range(self.modulation_hz)
        self._intrinsics = CameraIntrinsics(p.fx, p.fy or p.fx, p.cx, p.cy, p.width, p.height)
        self.adapter: ToFAdapter = adapter if adapter is not None else self._make_adapter()
        self._warned_no_confidence = False

    def _make_adapter(self) -> ToFAdapter:
        p = self.params
        if p.adapter is not None:
            factory = import_target(p.adapter)
            return factory(p)  # type: ignore[no-any-return]
        return LibMesaSRAdapter(p.model, p.connection, p.serial, p.ip)

    # -- lifecycle ---------------------------------------------------------------------------
    def _connect(self) -> None:
        rows, cols = self.adapter.open()
        if (rows, cols) != self._intrinsics.shape:
            self.adapter.close()
            raise ConfigError(
                "", f"devices.{self.name}.params",
                f"the camera delivers {cols}x{rows} images; set width: {cols}, height: {rows} "
                "(and its intrinsics)",
            )
        self.adapter.set_modulation_frequency(self.modulation_hz)
        if self.params.integration_time_s is not None:
            self.adapter.set_integration_time(self.params.integration_time_s)

    def _close(self) -> None:
        self.adapter.close()

    # -- conversion --------------------------------------------------------------------------
    def convert(self, raw: ToFRawFrame) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """Raw images -> (depth z in metres with masking, amplitude as float32 raw counts)."""
        p = self.params
        d = raw_distance_to_metres(raw.distance, self.modulation_hz)
        z = radial_to_depth(d, self._intrinsics) if p.distance_is_radial else d
        amplitude = raw.amplitude.astype(np.float32)
        mask = amplitude < p.amplitude_threshold
        if p.confidence_threshold > 0:
            if raw.confidence is not None:
                mask |= raw.confidence.astype(np.float32) / RAW_FULL_SCALE < p.confidence_threshold
            elif not self._warned_no_confidence:
                self._warned_no_confidence = True
                log.warning("%s: confidence_threshold set but the camera gives no confidence map", self.name)
        mask |= z < p.min_depth_m
        if p.max_depth_m is not None:
            mask |= z > p.max_depth_m
        return np.where(mask, np.float32(0.0), z).astype(np.float32), amplitude

    def _grab(self) -> DepthFrame | None:
        raw = self.adapter.acquire()
        if raw is None:
            return None
        shape = self._intrinsics.shape
        ok = (
            isinstance(raw.distance, np.ndarray) and isinstance(raw.amplitude, np.ndarray)
            and raw.distance.shape == shape and raw.amplitude.shape == shape
            and raw.distance.dtype == np.uint16 and raw.amplitude.dtype == np.uint16
            and (raw.confidence is None or raw.confidence.shape == shape)
        )
        if not ok:
            self.count("bad_frames")
            return None
        depth, amplitude = self.convert(raw)
        self._sequence += 1
        return DepthFrame(
            depth=depth,
            intrinsics=self._intrinsics,
            timestamp=self.clock.now(),
            frame_id=self.params.frame_id,
            sequence=self._sequence,
            amplitude=amplitude,
        )

