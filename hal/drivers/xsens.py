"""Xsens MTi inertial unit over the Xbus protocol on a serial port (pyserial).

``connect()`` opens the port, puts the MTi in configuration mode (GoToConfig, ack 0x31) and sets
its output (SetOutputConfiguration: packet counter, sample time fine, quaternion, acceleration and
rate of turn at ``rate_hz``; ack 0xC1); ``activate()`` starts measuring (GoToMeasurement, ack 0x11);
``deactivate()`` goes back to configuration mode. A reader thread owns the port: it parses the
byte stream (:class:`~depthservo.hal.drivers.xsens_protocol.XbusParser`), turns MTData2 packets
into :class:`~depthservo.hal.types.ImuSample` (angular rate in rad/s and specific force in
m/s^2 in the sensor frame, orientation as x y z w) and queues them for ``read()``; malformed
frames and unusable packets are counted (``bad_frames``) and dropped, Error messages (0x42)
counted (``device_errors``).

Timestamps: the host clock at the first packet plus the MTi's own sample time fine (10 kHz,
uint32, unwrapped) since it, so that the samples keep the sensor's spacing.

A unit that stops sending for ``data_timeout_s`` (default 50 ms, five samples at 100 Hz) is a
:class:`~depthservo.hal.errors.DeviceTimeout`: ``read()`` raises it and ``health()`` shows it.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from typing import Any, Unpack

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from depthservo.hal.drivers import xsens_protocol as xp
from depthservo.hal.errors import DeviceError, DeviceTimeout, MissingDependencyError, ProtocolError
from depthservo.hal.interfaces import Imu, LifecycleState
from depthservo.hal.rig import BuiltFromParams, DeviceOptions
from depthservo.hal.types import ImuSample

log = logging.getLogger(__name__)


class XsensMti(BuiltFromParams, Imu):
    """Xsens MTi over Xbus (module doc)."""

    wall_time = True  # its reader thread runs in wall time, whatever the rig's clock

    class Params(BaseModel):
        model_config = ConfigDict(extra="forbid")
        port: str = Field("/dev/ttyUSB0", description="serial device of the MTi")
        baudrate: int = Field(115200, gt=0, description="serial speed (the MTi's default 115200)")
        rate_hz: int = Field(100, gt=0, le=2000, description="output rate of the measurements (Hz)")
        reply_timeout_s: float = Field(0.5, gt=0, description="time allowed for an acknowledgement")
        data_timeout_s: float = Field(
            0.05, gt=0, le=5.0, description="silence in measurement mode that is a fault"
        )
        queue_size: int = Field(2000, gt=0, description="samples kept between reads")

    def __init__(
        self, name: str, params: XsensMti.Params | None = None, **options: Unpack[DeviceOptions]
    ) -> None:
        super().__init__(name, **options)
        self.params = params or XsensMti.Params()
        self._serial: Any = None
        self._parser = xp.XbusParser()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._acks: deque[xp.Message] = deque(maxlen=32)
        self._queue: deque[ImuSample] = deque(maxlen=self.params.queue_size)
        self._measuring = False
        self._last_data = -math.inf
        self._stf0: int | None = None
        self._stf_last = 0
        self._stf_wraps = 0
        self._t0 = 0.0
        self.fault: DeviceError | None = None
        #: how long after the last packet the silence was declared (s)
        self.silence_detected_after_s: float | None = None

    # -- lifecycle ---------------------------------------------------------------------------------
    def _connect(self) -> None:
        try:
            import serial
        except ImportError:  # pragma: no cover - pyserial is a declared dependency
            raise MissingDependencyError(
                "pyserial is needed for the Xsens driver: pip install pyserial"
            ) from None
        p = self.params
        try:
            self._serial = serial.Serial(p.port, p.baudrate, timeout=0.005, write_timeout=1.0)
        except (OSError, serial.SerialException) as exc:
            raise DeviceTimeout(
                self.name, f"cannot open {p.port}: {exc}; check the cable and permissions"
            ) from None
        self.fault = None
        self._stop.clear()
        self._thread = threading.Thread(target=self._reader, name=f"{self.name}-rx", daemon=True)
        self._thread.start()
        try:
            self._command(xp.MID_GOTO_CONFIG)
            config = [
                (xp.ID_PACKET_COUNTER, 0xFFFF),
                (xp.ID_SAMPLE_TIME_FINE, 0xFFFF),
                (xp.ID_QUATERNION, p.rate_hz),
                (xp.ID_ACCELERATION, p.rate_hz),
                (xp.ID_RATE_OF_TURN, p.rate_hz),
            ]
            self._command(xp.MID_SET_OUTPUT_CONFIGURATION, xp.encode_output_configuration(config))
        except DeviceTimeout:
            self._shutdown()
            raise

    def _activate(self) -> None:
        with self._cond:
            self._queue.clear()
            self._stf0 = None
            self._last_data = self.clock.now() + self.params.reply_timeout_s  # grace for the first packet
            self.fault = None
        self._command(xp.MID_GOTO_MEASUREMENT)
        self._measuring = True

    def _deactivate(self) -> None:
        self._measuring = False
        if self._serial is not None:
            try:
                self._command(xp.MID_GOTO_CONFIG)
            except DeviceTimeout as exc:
                log.warning("%s: %s", self.name, exc)

    def _close(self) -> None:
        self._shutdown()

    def _shutdown(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(1.0)
        self._thread = None
        if self._serial is not None:
            try:
                self._serial.close()
            except OSError as exc:  # pragma: no cover - closing must not raise
                log.debug("%s: close: %s", self.name, exc)
            self._serial = None

    # -- commands ----------------------------------------------------------------------------------
    def _command(self, mid: int, data: bytes = b"") -> xp.Message:
        """Send a message and wait for its acknowledgement (MID + 1)."""
        with self._cond:
            self._acks.clear()
        try:
            self._serial.write(xp.encode(mid, data))
        except OSError as exc:
            raise DeviceTimeout(self.name, f"write failed: {exc}") from None
        deadline = self.clock.now() + self.params.reply_timeout_s
        with self._cond:
            while True:
                for msg in self._acks:
                    if msg.mid == mid + 1:
                        return msg
                    if msg.mid == xp.MID_ERROR:
                        raise DeviceTimeout(self.name, f"MTi refused 0x{mid:02X}: error {msg.data.hex()}")
                left = deadline - self.clock.now()
                if left <= 0:
                    raise DeviceTimeout(
                        self.name,
                        f"no acknowledgement of 0x{mid:02X} within {self.params.reply_timeout_s} s; "
                        f"is an MTi on {self.params.port} at {self.params.baudrate} baud?",
                    )
                self._cond.wait(min(left, 0.01))

    # -- reception ---------------------------------------------------------------------------------
    def _reader(self) -> None:
        while not self._stop.is_set():
            try:
                chunk = self._serial.read(4096)
            except Exception as exc:  # a closed or vanished port
                if not self._stop.is_set():
                    self.count("recv_errors")
                    log.debug("%s: read failed: %s", self.name, exc)
                self._stop.wait(0.01)
                continue
            bad = self._parser.counters["bad_frames"]
            messages = self._parser.feed(chunk) if chunk else []
            if self._parser.counters["bad_frames"] > bad:
                self.count("bad_frames", self._parser.counters["bad_frames"] - bad)
            for msg in messages:
                self._on_message(msg)
            self._check_silence()

    def _on_message(self, msg: xp.Message) -> None:
        if msg.mid == xp.MID_MTDATA2:
            try:
                sample = xp.parse_sample(msg.data)
                if sample.rate_of_turn is None or sample.acceleration is None:
                    raise ProtocolError(self.name, "MTData2 without rate of turn and acceleration")
                self._queue_sample(sample)
            except ProtocolError as exc:
                self.count("bad_frames")
                log.debug("%s: dropped MTData2: %s", self.name, exc)
            return
        if msg.mid == xp.MID_ERROR:
            self.count("device_errors")
            log.warning("%s: MTi error message %s", self.name, msg.data.hex())
        with self._cond:
            self._acks.append(msg)
            self._cond.notify_all()

    def _queue_sample(self, s: xp.MtSample) -> None:
        now = self.clock.now()
        if s.sample_time_fine is not None:
            if self._stf0 is None:
                self._stf0, self._stf_last, self._stf_wraps, self._t0 = (
                    s.sample_time_fine,
                    s.sample_time_fine,
                    0,
                    now,
                )
            if s.sample_time_fine < self._stf_last:
                self._stf_wraps += 1
            self._stf_last = s.sample_time_fine
            stamp = self._t0 + (s.sample_time_fine + (self._stf_wraps << 32) - self._stf0) / 1e4
        else:
            stamp = now
        quat = None
        if s.quaternion_wxyz is not None:
            w, x, y, z = s.quaternion_wxyz
            q = np.array([x, y, z, w])
            n = float(np.linalg.norm(q))
            quat = q / n if n > 0.5 else None
        sample = ImuSample(np.array(s.rate_of_turn), np.array(s.acceleration), stamp, quat, self.name)
        with self._cond:
            if not self._measuring:
                return
            if len(self._queue) == self._queue.maxlen:
                self.count("dropped_samples")
            self._queue.append(sample)
            self._last_data = now
            self.count("samples")

    def _check_silence(self) -> None:
        if not self._measuring or self.fault is not None:
            return
        if self.clock.now() - self._last_data > self.params.data_timeout_s:
            self.silence_detected_after_s = self.clock.now() - self._last_data
            self.fault = DeviceTimeout(
                self.name, f"no data for more than {self.params.data_timeout_s * 1e3:.0f} ms (unit silent)"
            )
            if self.state == LifecycleState.ACTIVE:
                self.fail(self.fault)

    def _read_samples(self) -> list[ImuSample]:
        with self._cond:
            out = list(self._queue)
            self._queue.clear()
            fault = self.fault
        if fault is not None and not out:
            raise fault
        return out

    def read(self) -> list[ImuSample]:
        """The samples since the last call; raises the fault of a silent unit."""
        if self.fault is not None and self.state == LifecycleState.ERROR:
            raise self.fault
        return super().read()
