"""A RealSense camera made of librealsense's own ``software_device``, fed with known frames.

Nothing here is a mock: the frames go through librealsense's sensor, queues, syncer, filters and
alignment exactly as a USB camera's do. :class:`SoftwareRealSense` is one device (serial, a depth
sensor with its depth units and modes, optionally a colour sensor); :class:`LockstepFeeder` streams
a list of frames on a :class:`~depthservo.hal.clock.SimClock`: frame ``k`` is pushed once the clock
has reached ``k / fps`` after the stream started, and advancing the clock waits until the camera's
reader has taken every frame that became due (so tests stay lockstep and never assert timings).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest

from depthservo.hal.clock import SimClock

rs = None
try:  # the realsense extra (part of the test extra on x86_64 Linux)
    from depthservo.hal.cameras.realsense import load_pyrealsense2

    rs = load_pyrealsense2()
except ImportError:  # MissingDependencyError is an ImportError
    pass

requires_realsense = pytest.mark.skipif(rs is None, reason="pyrealsense2 not installed (extra 'realsense')")


def rs_intrinsics(width: int, height: int, fx: float, fy: float, cx: float, cy: float,
                  coeffs: Sequence[float] = (0.0,) * 5) -> Any:
    k = rs.intrinsics()
    k.width, k.height, k.fx, k.fy, k.ppx, k.ppy = width, height, fx, fy, cx, cy
    k.model = rs.distortion.brown_conrady
    k.coeffs = [float(c) for c in coeffs]
    return k


class SoftwareRealSense:
    """One software camera: serial number, depth units, depth modes (and a colour sensor)."""

    def __init__(
        self,
        serial: str = "SW-0001",
        width: int = 64,
        height: int = 48,
        fps: int = 30,
        depth_units: float = 0.001,
        focal: tuple[float, float] = (52.0, 51.0),
        center: tuple[float, float] | None = None,
        coeffs: Sequence[float] = (0.0,) * 5,
        color: bool = False,
        extra_modes: Sequence[tuple[int, int, int]] = ((32, 24, 15),),
    ) -> None:
        self.width, self.height, self.fps = width, height, fps
        self.device = rs.software_device()
        self.device.register_info(rs.camera_info.serial_number, serial)
        self.depth_sensor = self.device.add_sensor("Stereo Module")
        self.depth_sensor.add_read_only_option(rs.option.depth_units, depth_units)
        cx, cy = center if center is not None else ((width - 1) / 2.0, (height - 1) / 2.0)
        self.rs_intrinsics = rs_intrinsics(width, height, *focal, cx, cy, coeffs)
        uid = 0
        for w, h, f in ((width, height, fps), *extra_modes):
            s = rs.video_stream()
            s.type, s.index, s.uid = rs.stream.depth, 0, uid
            s.width, s.height, s.fps, s.bpp, s.fmt = w, h, f, 2, rs.format.z16
            s.intrinsics = self.rs_intrinsics if (w, h) == (width, height) else rs_intrinsics(
                w, h, focal[0] * w / width, focal[1] * h / height, (w - 1) / 2.0, (h - 1) / 2.0
            )
            profile = self.depth_sensor.add_video_stream(s)
            if (w, h, f) == (width, height, fps):
                self.depth_profile = profile.as_video_stream_profile()
            uid += 1
        self.color_sensor = None
        if color:
            self.color_sensor = self.device.add_sensor("RGB Camera")
            s = rs.video_stream()
            s.type, s.index, s.uid = rs.stream.color, 0, uid
            s.width, s.height, s.fps, s.bpp, s.fmt = width, height, fps, 3, rs.format.rgb8
            s.intrinsics = self.rs_intrinsics
            self.color_profile = self.color_sensor.add_video_stream(s).as_video_stream_profile()
            identity = rs.extrinsics()
            identity.rotation, identity.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0.0, 0.0, 0.0]
            self.depth_profile.register_extrinsics_to(self.color_profile, identity)
        self.pushed = 0

    @property
    def streaming(self) -> bool:
        return bool(self.depth_sensor.get_active_streams())

    def push(self, raw: np.ndarray, number: int, stamp_ms: float, color: np.ndarray | None = None) -> None:
        """One z16 frame (and its colour image) with a frame number and a device stamp."""
        raw = np.ascontiguousarray(raw, dtype=np.uint16)
        f = rs.software_video_frame()
        f.pixels, f.stride, f.bpp = raw, raw.shape[1] * 2, 2
        f.timestamp, f.domain, f.frame_number = stamp_ms, rs.timestamp_domain.global_time, number
        f.profile = self.depth_profile
        self.depth_sensor.on_video_frame(f)
        if self.color_sensor is not None:
            rgb = np.ascontiguousarray(color if color is not None else np.zeros((*raw.shape, 3), np.uint8))
            c = rs.software_video_frame()
            c.pixels, c.stride, c.bpp = rgb, rgb.shape[1] * 3, 3
            c.timestamp, c.domain, c.frame_number = stamp_ms, rs.timestamp_domain.global_time, number
            c.profile = self.color_profile
            self.color_sensor.on_video_frame(c)
        self.pushed += 1


class LockstepFeeder:
    """Streams ``frames`` (z16 arrays, cycled) from ``camera`` on a SimClock (see the module doc).

    Register it as the clock's stepper; ``reader`` is the backend under test, whose reader thread
    must have taken a frame before the clock moves on.
    """

    def __init__(self, camera: SoftwareRealSense, clock: SimClock, frames: Sequence[np.ndarray],
                 stamp0_ms: float = 5000.0, colors: Sequence[np.ndarray] | None = None,
                 wait: bool = True) -> None:
        self.camera, self.clock, self.frames, self.colors = camera, clock, list(frames), colors
        self.stamp0_ms = stamp0_ms
        self.wait = wait
        self.reader: Any = None
        self.paused = False
        self._k = 0
        self._start: float | None = None
        self._k0 = 0
        self._pushed_at = 0.0
        self._grabbed0 = 0
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, daemon=True, name="software-realsense")
        clock.set_stepper(self.step_to)
        self._thread.start()

    def stamp_ms(self, k: int) -> float:
        return self.stamp0_ms + k * 1000.0 / self.camera.fps

    def _due(self) -> int:
        assert self._start is not None
        return math.floor((self.clock.now() - self._start) * self.camera.fps + 1e-9) + 1

    def _pump(self) -> None:
        with self._lock:
            if not self.camera.streaming:
                self._start = None
                return
            if self._start is None:
                self._start, self._k0 = self.clock.now(), self._k
                grabber = getattr(self.reader, "_grabber", None)
                self._grabbed0 = grabber.frames_grabbed if grabber is not None else 0
            elif self._k > self._k0 and self.first_frame_lost():
                k = self._k - 1  # pushed between the sensor's open() and start(): push it again
                self.camera.push(self.frames[k % len(self.frames)], k, self.stamp_ms(k), self._color(k))
                self._pushed_at = time.monotonic()
            while not self.paused and self._k - self._k0 < self._due():
                k = self._k
                self.camera.push(self.frames[k % len(self.frames)], k, self.stamp_ms(k), self._color(k))
                self._pushed_at = time.monotonic()
                self._k += 1

    def _color(self, k: int) -> np.ndarray | None:
        return self.colors[k % len(self.colors)] if self.colors else None

    def first_frame_lost(self, after_s: float = 0.2) -> bool:
        """The stream's first frame went untaken for ``after_s``: librealsense drops frames that
        arrive after a sensor's open() but before its start()."""
        return (self.reader is not None and getattr(self.reader, "_last_number", 0) is None
                and time.monotonic() - self._pushed_at > after_s)

    def _run(self) -> None:
        while not self._stop.wait(0.002):
            self._pump()

    def step_to(self, t: float) -> None:
        self.clock.set(t)
        self._pump()
        self.wait_taken()

    def wait_taken(self, deadline_s: float = 20.0) -> None:
        """Wait until the backend's reader has taken the newest pushed frame (if it is reading)."""
        reader = self.reader
        grabber = getattr(reader, "_grabber", None)
        if grabber is None or self._k == 0 or not self.wait:
            return
        end = time.monotonic() + deadline_s
        while grabber.running and self.camera.streaming and grabber.frames_grabbed < self._grabbed0 + (
            self._k - self._k0
        ):
            if time.monotonic() > end:
                raise AssertionError(f"the reader did not take frame {self._k - 1} within {deadline_s} s")
            time.sleep(0.002)

    def attach(self, reader: Any) -> None:
        """The backend under test (its reader thread is waited for when the clock advances); its
        stream starts anew (frame 0 when it starts streaming)."""
        with self._lock:
            self.reader = reader
            self._start = None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.clock.set_stepper(None)
