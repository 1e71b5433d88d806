"""KURT2 wheeled base CAN protocol (as the uos ``kurt_driver`` speaks it), pure encode / decode.

Facts (../shared/REFERENCE.md, uos kurt_driver ``kurt.h`` / ``kurt.cc``): SocketCAN at 1 Mbit/s,
11-bit ids, big-endian fields.

* 0x001 control, 8 bytes: bytes 0-1 the control mode (0 RAW PWM, 2 SPEED_CM).
  SPEED_CM: int16 left and right wheel speed in cm/s (bytes 2-3, 4-5), then the turn rate field
  (bytes 6-7) = (|omega| * 100 / pi) << 2 | sign << 1 | anti_windup.
  RAW: per wheel a direction / brake byte (dir << 1 | brake) and a 16-bit PWM (1023 = zero); the
  hard stop is PWM 1023 with the brake on for both wheels.
* 0x004 info: hardware id (2 bytes), firmware version (2), loop count (4).
* 0x009 encoders, every 10 ms: int16 tick delta of the left and right wheel (bytes 0-1, 2-3);
  21950 ticks a wheel turn, wheel perimeter 0.379 m, axis length 0.28 m (indoor KURT2).
* 0x00E gyro: int32 angle, degrees = raw / 4992511 (bytes 0-3), int32 variance, deg = raw / 1e4.

Every decoder raises :class:`depthservo.hal.errors.ProtocolError` on a frame it cannot use.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from depthservo.hal.drivers.can_common import CanFrame
from depthservo.hal.errors import ProtocolError

ID_CONTROL = 0x001
ID_INFO = 0x004
ID_ENCODER = 0x009
ID_GYRO = 0x00E
MODE_RAW = 0
MODE_SPEED_CM = 2
PWM_ZERO = 1023
GYRO_RAW_PER_DEG = 4992511.0
TICKS_PER_TURN = 21950
WHEEL_PERIMETER_M = 0.379
AXIS_LENGTH_M = 0.28
ENCODER_PERIOD_S = 0.01
DEVICE = "kurt2"


@dataclass(frozen=True)
class SpeedCommand:
    """SPEED_CM control: wheel speeds (cm/s, integers as on the wire) and the turn-rate field."""

    left_cm_s: int
    right_cm_s: int
    omega: float = 0.0  # rad/s (resolution pi / 100)
    anti_windup: bool = False


@dataclass(frozen=True)
class RawCommand:
    """RAW control: PWM per wheel (1023 = zero), direction and brake bits."""

    left_pwm: int
    left_dir: int
    left_brake: bool
    right_pwm: int
    right_dir: int
    right_brake: bool

    @property
    def stop(self) -> bool:
        return (self.left_pwm >= PWM_ZERO or self.left_brake) and (
            self.right_pwm >= PWM_ZERO or self.right_brake
        )


@dataclass(frozen=True)
class GyroReading:
    angle_rad: float
    variance_deg: float


@dataclass(frozen=True)
class Info:
    hardware_id: int
    firmware: int
    loop: int


def _clip16(v: int) -> int:
    return max(-32768, min(32767, int(v)))


def encode_speed(v_left: float, v_right: float, omega: float = 0.0, anti_windup: bool = False) -> CanFrame:
    """SPEED_CM control frame for wheel speeds in m/s (rounded to cm/s) and a turn rate (rad/s)."""
    for value in (v_left, v_right, omega):
        if not math.isfinite(value):
            raise ProtocolError(DEVICE, "speed command is not finite")
    om = min(int(abs(omega) * 100.0 / math.pi), 0x3FFF)
    field = (om << 2) | ((1 if omega < 0 else 0) << 1) | int(anti_windup)
    data = struct.pack(
        ">HhhH", MODE_SPEED_CM, _clip16(round(v_left * 100)), _clip16(round(v_right * 100)), field
    )
    return CanFrame(ID_CONTROL, data)


def encode_hard_stop() -> CanFrame:
    """RAW control with PWM 1023 (zero) and the brakes on, both wheels (kurt_driver's hard stop)."""
    return CanFrame(ID_CONTROL, struct.pack(">HBHBH", MODE_RAW, 1, PWM_ZERO, 1, PWM_ZERO))


def decode_control(frame: CanFrame) -> SpeedCommand | RawCommand:
    if frame.arbitration_id != ID_CONTROL:
        raise ProtocolError(DEVICE, f"id 0x{frame.arbitration_id:03X} is not a control frame")
    if len(frame.data) != 8:
        raise ProtocolError(DEVICE, f"control frame of {len(frame.data)} bytes, expected 8")
    mode = struct.unpack(">H", frame.data[:2])[0]
    if mode == MODE_SPEED_CM:
        _, left, right, field = struct.unpack(">HhhH", frame.data)
        omega = (field >> 2) * math.pi / 100.0 * (-1.0 if field & 0x2 else 1.0)
        return SpeedCommand(left, right, omega, bool(field & 0x1))
    if mode == MODE_RAW:
        _, ldb, lpwm, rdb, rpwm = struct.unpack(">HBHBH", frame.data)
        if lpwm > PWM_ZERO or rpwm > PWM_ZERO or ldb > 3 or rdb > 3:
            raise ProtocolError(DEVICE, "RAW control out of range")
        return RawCommand(lpwm, ldb >> 1, bool(ldb & 1), rpwm, rdb >> 1, bool(rdb & 1))
    raise ProtocolError(DEVICE, f"unknown control mode {mode}")


def encode_encoders(left_ticks: int, right_ticks: int) -> CanFrame:
    return CanFrame(ID_ENCODER, struct.pack(">hh", _clip16(left_ticks), _clip16(right_ticks)))


def decode_encoders(frame: CanFrame) -> tuple[int, int]:
    """(left, right) tick deltas of one 10 ms encoder frame."""
    if frame.arbitration_id != ID_ENCODER:
        raise ProtocolError(DEVICE, f"id 0x{frame.arbitration_id:03X} is not an encoder frame")
    if len(frame.data) < 4:
        raise ProtocolError(DEVICE, f"encoder frame of {len(frame.data)} bytes, expected 4")
    left, right = struct.unpack(">hh", frame.data[:4])
    return int(left), int(right)


def encode_gyro(angle_rad: float, variance_deg: float = 0.0) -> CanFrame:
    raw = round(math.degrees(angle_rad) * GYRO_RAW_PER_DEG)
    raw = max(-(2**31), min(2**31 - 1, raw))
    return CanFrame(ID_GYRO, struct.pack(">iI", raw, max(0, min(2**32 - 1, int(variance_deg * 1e4)))))


def decode_gyro(frame: CanFrame) -> GyroReading:
    if frame.arbitration_id != ID_GYRO or len(frame.data) != 8:
        raise ProtocolError(DEVICE, "gyro frame must be id 0x00E with 8 bytes")
    raw, var = struct.unpack(">iI", frame.data)
    return GyroReading(math.radians(raw / GYRO_RAW_PER_DEG), var / 1e4)


def encode_info(hardware_id: int, firmware: int, loop: int) -> CanFrame:
    return CanFrame(ID_INFO, struct.pack(">HHI", hardware_id & 0xFFFF, firmware & 0xFFFF, loop & 0xFFFFFFFF))


def decode_info(frame: CanFrame) -> Info:
    if frame.arbitration_id != ID_INFO or len(frame.data) != 8:
        raise ProtocolError(DEVICE, "info frame must be id 0x004 with 8 bytes")
    return Info(*struct.unpack(">HHI", frame.data))


def ticks_to_motion(
    left: int,
    right: int,
    ticks_per_turn: int = TICKS_PER_TURN,
    perimeter: float = WHEEL_PERIMETER_M,
    axis_length: float = AXIS_LENGTH_M,
) -> tuple[float, float]:
    """(forward distance m, heading change rad) of one pair of tick deltas (differential drive)."""
    dl = left / ticks_per_turn * perimeter
    dr = right / ticks_per_turn * perimeter
    return (dl + dr) / 2.0, (dr - dl) / axis_length
