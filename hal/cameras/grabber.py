"""A background reader for cameras whose vendor call blocks until the next frame arrives.

The reader thread calls ``grab()`` in a loop and keeps only the newest frame (with the device clock's
time of arrival). :meth:`FrameGrabber.newest` returns at once when that frame is fresh (not older
than ``stale_after``); otherwise it waits at most ``timeout`` seconds for a fresh one and then raises
:class:`depthservo.hal.errors.DeviceTimeout`, so a control loop is never blocked longer than its timeout by a
stalled or unplugged camera.
"""

from __future__ import annotations

import logging
import threading
import time
from abc import abstractmethod
from collections.abc import Callable
from typing import Any

from depthservo.hal.clock import Clock
from depthservo.hal.errors import DeviceTimeout
from depthservo.hal.interfaces import DepthCamera
from depthservo.hal.rig import BuiltFromParams
from depthservo.hal.types import CameraIntrinsics, DepthFrame

log = logging.getLogger(__name__)


class FrameGrabber:
    """Runs ``grab() -> DepthFrame | None`` in a daemon thread; ``None`` means "no frame this time".

    ``count(counter)`` receives ``grab_errors`` (an exception from ``grab``, logged, retried after
    ``retry_wait`` seconds) and ``grab_failures`` (``grab`` returned ``None``).
    """

    def __init__(
        self,
        name: str,
        grab: Callable[[], DepthFrame | None],
        clock: Clock,
        count: Callable[[str], None],
        retry_wait: float = 0.05,
    ) -> None:
        self.name = name
        self._grab = grab
        self._clock = clock
        self._count = count
        self._retry_wait = retry_wait
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._frame: DepthFrame | None = None
        self._received = float("-inf")
        self.frames_grabbed = 0
        self.last_error: str | None = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> None:
        if self.running:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"{self.name}-reader", daemon=True)
        self._thread.start()

    def stop(self, join_timeout: float = 1.0) -> None:
        """Ask the thread to stop and wait (at most ``join_timeout``) for its current grab to return."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(join_timeout)
            if thread.is_alive():
                log.warning(
                    "%s: reader thread still inside the vendor call after %.1f s", self.name, join_timeout
                )
        with self._cond:
            self._frame = None
            self._received = float("-inf")

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                frame = self._grab()
            except Exception as exc:  # a vendor library may raise anything; keep the thread alive
                self._count("grab_errors")
                self.last_error = f"{type(exc).__name__}: {exc}"
                log.warning("%s: grab failed: %s", self.name, self.last_error)
                self._stop.wait(self._retry_wait)
                continue
            if frame is None:
                self._count("grab_failures")
                self._stop.wait(self._retry_wait / 10)
                continue
            with self._cond:
                self._frame = frame
                self._received = self._clock.now()
                self.frames_grabbed += 1
                self._cond.notify_all()

    def newest(self, timeout: float, stale_after: float) -> DepthFrame:
        """The newest frame if it arrived within ``stale_after`` s (device clock); else wait up to
        ``timeout`` s (wall time) for one, then raise :class:`DeviceTimeout`."""
        deadline = time.monotonic() + max(0.0, timeout)
        with self._cond:
            while True:
                frame = self._frame
                if frame is not None and self._clock.now() - self._received <= stale_after:
                    return frame
                remaining = deadline - time.monotonic()
                if remaining <= 0 or not self.running:
                    break
                self._cond.wait(remaining)
            if frame is None:
                why = "no frame has arrived yet"
            else:
                self._count("stale_frames")
                age = self._clock.now() - self._received
                why = f"newest frame is {age:.3f} s old (stale after {stale_after:.3f} s)"
            if not self.running:
                why += "; the reader is not running"
            if self.last_error:
                why += f"; last grab error: {self.last_error}"
            raise DeviceTimeout(self.name, f"no fresh frame within {timeout:.3f} s: {why}")


class GrabberCamera(BuiltFromParams, DepthCamera):
    """A depth camera read by a :class:`FrameGrabber` thread between ``activate`` and ``deactivate``.

    Subclasses set ``params`` (with ``rate_hz``, ``read_timeout_s`` and ``stale_after_s``) and
    ``_intrinsics`` in their constructor, ``(name, params, clock, ...)``, and implement
    ``_grab() -> DepthFrame | None`` (the blocking vendor call). ``read()`` returns the newest
    frame, waiting at most ``read_timeout_s`` for a fresh one.
    """

    params: Any
    _intrinsics: CameraIntrinsics

    def __init__(self, name: str, clock: Clock | None = None) -> None:
        super().__init__(name, clock)
        self._sequence = 0
        self._grabber = FrameGrabber(name, self._grab, self.clock, self.count)

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intrinsics

    @property
    def rate_hz(self) -> float:
        return float(self.params.rate_hz)

    def _activate(self) -> None:
        self._grabber.start()

    def _deactivate(self) -> None:
        self._grabber.stop()

    def _read_frame(self, timeout: float | None) -> DepthFrame:
        t = self.params.read_timeout_s if timeout is None else timeout
        return self._grabber.newest(t, self.params.stale_after_s)

    @abstractmethod
    def _grab(self) -> DepthFrame | None:
        """One frame from the device (blocking), or None when none came this time."""
