"""KURT2 wheeled base over CAN (the uos kurt_driver protocol: :mod:`.kurt2_protocol`).

One background I/O thread owns the bus (:class:`~depthservo.hal.drivers.can_common.IOLoop`, 100 Hz
by default). Every cycle it drains the received frames -- encoder tick deltas (0x009, every 10 ms
from the base) are integrated into the odometry, gyro frames (0x00E) kept, malformed or foreign
frames counted (``bad_frames``) and dropped -- sends the current wheel-speed command (SPEED_CM, or
the RAW hard stop when stopped), and calls ``poll()`` (the interface watchdog of
:class:`~depthservo.hal.interfaces.MotionDevice`: no ``set_velocity`` for ``watchdog_timeout_s``
and the base is stopped).

Odometry (differential drive, as kurt_driver's): d_i = ticks_i / 21950 * 0.379 m,
ds = (d_l + d_r) / 2, dyaw = (d_r - d_l) / 0.28 m, x += ds cos(yaw + dyaw / 2),
y += ds sin(yaw + dyaw / 2), yaw += dyaw; v = ds / 10 ms, omega = dyaw / 10 ms.

Safety beyond the interface layer: a base whose encoder frames stop for ``encoder_timeout_s``
(default 50 ms: five frames) is a :class:`~depthservo.hal.errors.DeviceTimeout`; the driver then
stops commanding motion (it sends hard stops), ``health()`` shows the fault, ``odometry()`` raises
it; ``recover()`` then ``activate()`` resumes once frames come again.
"""

from __future__ import annotations

import logging
import math
import threading
from typing import Any, Unpack

from pydantic import BaseModel, ConfigDict, Field

from depthservo.hal.drivers import kurt2_protocol as kp
from depthservo.hal.drivers.can_common import IOLoop, open_bus, receive_frame, send_frames, shutdown_bus
from depthservo.hal.errors import DeviceError, DeviceTimeout, ProtocolError
from depthservo.hal.interfaces import LifecycleState, WheeledBase
from depthservo.hal.rig import BuiltFromParams, DeviceOptions
from depthservo.hal.types import WheelOdometry

log = logging.getLogger(__name__)


class Kurt2Base(BuiltFromParams, WheeledBase):
    """KURT2 over CAN (module doc)."""

    wall_time = True  # its I/O thread runs in wall time, whatever the rig's clock

    class Params(BaseModel):
        model_config = ConfigDict(extra="forbid")
        interface: str = Field("socketcan", description="python-can interface: socketcan, virtual, ...")
        channel: str = Field("can0", description="bus channel: can0, vcan0, or a virtual bus name")
        bitrate: int | None = Field(1_000_000, description="bit/s for interfaces that set it")
        wheel_perimeter: float = Field(kp.WHEEL_PERIMETER_M, gt=0, description="wheel perimeter (m)")
        axis_length: float = Field(kp.AXIS_LENGTH_M, gt=0, description="distance between the wheels (m)")
        ticks_per_turn: int = Field(kp.TICKS_PER_TURN, gt=0, description="encoder ticks a wheel turn")
        cycle_hz: float = Field(100.0, gt=0.0, le=1000.0, description="I/O cycle rate")
        encoder_timeout_s: float = Field(0.05, gt=0.0, le=2.0, description="encoder silence that is a fault")
        connect_timeout_s: float = Field(1.0, gt=0.0, description="time allowed for the first encoder frame")
        max_linear: float = Field(1.0, gt=0, description="speed limit (m/s)")
        max_angular: float = Field(1.5, gt=0, description="turn rate limit (rad/s)")

    def __init__(
        self, name: str, params: Kurt2Base.Params | None = None, **options: Unpack[DeviceOptions]
    ) -> None:
        p = params or Kurt2Base.Params()
        super().__init__(name, max_linear=p.max_linear, max_angular=p.max_angular, **options)
        self.params = p
        self._bus: Any = None
        self._loop = IOLoop(f"{name}-io", 1.0 / p.cycle_hz, self._cycle)
        self._data = threading.Lock()
        self._wheels: tuple[float, float] | None = None  # commanded (left, right) m/s; None = stop
        self._omega = 0.0
        self._ticks = [0, 0]
        self._pose = [0.0, 0.0, 0.0]
        self._odo: WheelOdometry | None = None
        self._last_encoder = -math.inf
        self.gyro: kp.GyroReading | None = None
        self.info: kp.Info | None = None
        self.fault: DeviceError | None = None
        #: how long after the last encoder frame the silence was declared (s)
        self.silence_detected_after_s: float | None = None

    @property
    def stats(self) -> Any:
        return self._loop.stats

    # -- lifecycle ---------------------------------------------------------------------------------
    def _connect(self) -> None:
        p = self.params
        self._bus = open_bus(p.interface, p.channel, p.bitrate, self.name)
        with self._data:
            self.fault = None
            self._last_encoder = self.clock.now()
            self._wheels = None
        self._loop.start()
        deadline = self.clock.now() + p.connect_timeout_s
        while self.clock.now() < deadline:
            with self._data:
                if self._odo is not None:
                    return
            self._loop.wake()
            threading.Event().wait(0.005)
        self._shutdown_link()
        raise DeviceTimeout(
            self.name,
            f"no encoder frames from the KURT2 on {p.interface}:{p.channel} within {p.connect_timeout_s} s; "
            "check power, cabling and bitrate (1 Mbit/s)",
        )

    def _activate(self) -> None:
        with self._data:
            if self.fault is not None:
                raise self.fault
            self._last_encoder = self.clock.now()

    def recover(self) -> None:
        with self._data:
            self.fault = None
            self._last_encoder = self.clock.now()
        super().recover()

    def _close(self) -> None:
        self._shutdown_link()

    def _shutdown_link(self) -> None:
        self._loop.stop()
        if self._bus is not None:
            send_frames(self, self._bus, [kp.encode_hard_stop()])
            shutdown_bus(self._bus)
            self._bus = None

    # -- hal hooks ---------------------------------------------------------------------------------
    def _write_velocity(self, v: float, omega: float) -> None:
        half = self.params.axis_length / 2
        with self._data:
            if self.fault is not None and (v != 0.0 or omega != 0.0):
                raise self.fault
            self._wheels = None if v == 0.0 and omega == 0.0 else (v - omega * half, v + omega * half)
            self._omega = omega
        self._loop.wake()

    def _read_odometry(self) -> WheelOdometry:
        with self._data:
            if self.fault is not None:
                raise self.fault
            if self._odo is None:
                raise DeviceTimeout(self.name, "no encoder frame received yet")
            return self._odo

    # -- the I/O cycle -----------------------------------------------------------------------------
    def _cycle(self) -> None:
        bus = self._bus
        if bus is None:
            return
        for _ in range(64):  # drain what arrived since the last cycle
            frame = receive_frame(self, bus, 0.0)
            if frame is None:
                break
            self._handle(frame)
        now = self.clock.now()
        with self._data:
            silent = now - self._last_encoder > self.params.encoder_timeout_s
            if (
                silent
                and self.fault is None
                and self.state in (LifecycleState.ACTIVE, LifecycleState.INACTIVE)
            ):
                self.fault = DeviceTimeout(
                    self.name, f"encoders silent for more than {self.params.encoder_timeout_s * 1e3:.0f} ms"
                )
                self.silence_detected_after_s = now - self._last_encoder
                self._wheels = None
            wheels, omega, faulted = self._wheels, self._omega, self.fault is not None
        if faulted and self.state != LifecycleState.ERROR:
            self.fail(self.fault or "fault")
        if wheels is None or faulted:
            frames = [kp.encode_hard_stop()]
        else:
            frames = [kp.encode_speed(wheels[0], wheels[1], omega)]
        send_frames(self, bus, frames)
        if not faulted and self.state == LifecycleState.ACTIVE and self._lock.acquire(blocking=False):
            try:  # never block the I/O thread on a user call
                self.poll()
            finally:
                self._lock.release()

    def _handle(self, frame: Any) -> None:
        try:
            if frame.arbitration_id == kp.ID_ENCODER:
                self._on_encoders(*kp.decode_encoders(frame))
            elif frame.arbitration_id == kp.ID_GYRO:
                self.gyro = kp.decode_gyro(frame)
            elif frame.arbitration_id == kp.ID_INFO:
                self.info = kp.decode_info(frame)
            elif frame.arbitration_id == kp.ID_CONTROL:
                return  # our own commands (or another host's)
            else:
                self.count("foreign_frames")
                return
            self.count("frames_in")
        except ProtocolError as exc:
            self.count("bad_frames")
            log.debug("%s: dropped %r: %s", self.name, frame, exc)

    def _on_encoders(self, left: int, right: int) -> None:
        p = self.params
        ds, dyaw = kp.ticks_to_motion(left, right, p.ticks_per_turn, p.wheel_perimeter, p.axis_length)
        now = self.clock.now()
        with self._data:
            x, y, yaw = self._pose
            x += ds * math.cos(yaw + dyaw / 2)
            y += ds * math.sin(yaw + dyaw / 2)
            yaw = math.atan2(math.sin(yaw + dyaw), math.cos(yaw + dyaw))
            self._pose = [x, y, yaw]
            self._ticks[0] += left
            self._ticks[1] += right
            dt = kp.ENCODER_PERIOD_S
            self._odo = WheelOdometry((self._ticks[0], self._ticks[1]), x, y, yaw, ds / dt, dyaw / dt, now)
            self._last_encoder = now
