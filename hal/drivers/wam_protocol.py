"""Barrett WAM puck CAN messages: pure encode and decode.

Facts (../shared/REFERENCE.md after libbarrett; the group numbers and the bit layouts as used by the
open WAM driver OWD, personalrobotics/owd ``openwam/CANbus.cc``):

* 11-bit id = (from << 5) | to; the host is node 0, WAM pucks 1..7, the safety module 10. With bit
  0x400 set the low 5 bits name a group: group 1 = pucks 1-4 (packed torques, id 0x401), group 3 =
  position replies (a puck answering a group position request sends to (puck << 5) | 0x403),
  group 4 = the whole WAM (0x404).
* GET = 1 byte (property id, bit 7 clear). SET = 6 bytes ``[prop | 0x80, 0, int32 little-endian]``;
  property replies to the host are SET-shaped.
* Position reply: 3 bytes, 22-bit two's complement, MSB first, with bit 7 of byte 0 set (SET):
  ``[0x80 | (p >> 16) & 0x3F, (p >> 8) & 0xFF, p & 0xFF]`` (6 bytes when a joint encoder follows).
* Packed torque: one 8-byte frame to a group of up to 4 pucks, ``[T | 0x80]`` then four 14-bit two's
  complement values concatenated MSB first (puck order 1..4), each saturated to +-8191.
* Properties (firmware >= 64): VERS 0, ROLE 1, SN 2, ID 3, ERROR 4, STAT 5, MODE 8, T 42, V 44,
  P 48. MODE: IDLE 0, TORQUE 2, PID 3, VELOCITY 4, TRAPEZOIDAL 5. STAT: RESET 0, ERR 1, READY 2.
* Radians per motor count = 2 pi / CTS (counts per motor revolution, read from the puck).

Choices of ours (configurable, see docs/can_drivers.md): the property ids of CTS and of the safety
module heartbeat are not in the reference, so they are parameters (defaults :data:`DEFAULT_CTS_PROP`
and :data:`DEFAULT_HEARTBEAT_PROP`); velocity commands use the packed layout with property V and a
configurable resolution (counts/s per unit).
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum

from depthservo.hal.drivers.can_common import CanFrame
from depthservo.hal.errors import ProtocolError

DEVICE = "wam"

HOST = 0
SAFETY_MODULE = 10
GROUP_BIT = 0x400
GROUP_LOWER = 1
GROUP_POSITION_REPLY = 3
GROUP_WAM = 4
SET_BIT = 0x80
PACKED_MAX = 8191  # 14-bit two's complement
POSITION_BITS = 22


class Prop(IntEnum):
    VERS = 0
    ROLE = 1
    SN = 2
    ID = 3
    ERROR = 4
    STAT = 5
    MODE = 8
    T = 42
    V = 44
    P = 48


class PuckMode(IntEnum):
    IDLE = 0
    TORQUE = 2
    PID = 3
    VELOCITY = 4
    TRAPEZOIDAL = 5


class Status(IntEnum):
    RESET = 0
    ERR = 1
    READY = 2


class SafetyMode(IntEnum):
    """Mode of the safety module (libbarrett SafetyModule: ESTOP, IDLE, ACTIVE)."""

    ESTOP = 0
    IDLE = 1
    ACTIVE = 2


#: WAM 4-DoF gear ratios and J2/J3 differential (OWD openwam WAM.hh / WAM.cc ``mpos2jpos``):
#: N1 = 41.782, N2 = N3 = 27.836, N4 = 17.860, n3 = 1.68.
WAM4_RATIOS = (41.782, 27.836, 27.836, 17.860)
WAM4_DIFFERENTIAL_N3 = 1.68


def wam4_joint_from_motor(
    ratios: tuple[float, float, float, float] = WAM4_RATIOS, n3: float = WAM4_DIFFERENTIAL_N3
) -> list[list[float]]:
    """Transmission A with q = A m (joint and motor angles in rad) of the 4-DoF WAM.

    q1 = -m1 / N1
    q2 = m2 / (2 N2) - m3 / (2 N3)           (J2/J3 differential: motors 2 and 3 drive both)
    q3 = -n3 m2 / (2 N2) - n3 m3 / (2 N3)
    q4 = -m4 / N4
    """
    n1, n2, n3r, n4 = ratios
    return [
        [-1.0 / n1, 0.0, 0.0, 0.0],
        [0.0, 0.5 / n2, -0.5 / n3r, 0.0],
        [0.0, -0.5 * n3 / n2, -0.5 * n3 / n3r, 0.0],
        [0.0, 0.0, 0.0, -1.0 / n4],
    ]


WAM4_JOINT_FROM_MOTOR: list[list[float]] = wam4_joint_from_motor()

#: Property id of CTS (counts per motor revolution): not in the reference; configurable.
DEFAULT_CTS_PROP = 68
#: Property id the host sets on the safety module as its heartbeat: our convention; configurable.
DEFAULT_HEARTBEAT_PROP = 127


@dataclass(frozen=True)
class Address:
    """Decoded identifier: sender node, receiver node or group."""

    src: int
    dst: int
    group: bool


@dataclass(frozen=True)
class GetProperty:
    address: Address
    prop: int


@dataclass(frozen=True)
class SetProperty:
    address: Address
    prop: int
    value: int


@dataclass(frozen=True)
class PositionReply:
    puck: int
    counts: int
    joint_counts: int | None = None


@dataclass(frozen=True)
class PackedCommand:
    address: Address
    prop: int
    values: tuple[int, int, int, int]


WamMessage = GetProperty | SetProperty | PositionReply | PackedCommand


def node_id(src: int, dst: int) -> int:
    """Identifier of a frame from node ``src`` to node ``dst``."""
    _check_node(src)
    _check_node(dst)
    return (src << 5) | dst


def group_id(src: int, group: int) -> int:
    """Identifier of a frame from node ``src`` to group ``group``."""
    _check_node(src)
    _check_node(group)
    return (src << 5) | GROUP_BIT | group


def split_id(arbitration_id: int) -> Address:
    if not 0 <= arbitration_id <= 0x7FF:
        raise ProtocolError(DEVICE, f"identifier 0x{arbitration_id:X} is not 11-bit")
    return Address((arbitration_id >> 5) & 0x1F, arbitration_id & 0x1F, bool(arbitration_id & GROUP_BIT))


def _check_node(n: int) -> None:
    if not 0 <= n <= 31:
        raise ProtocolError(DEVICE, f"node/group {n} outside 0..31")


def _check_prop(prop: int) -> None:
    if not 0 <= prop <= 0x7F:
        raise ProtocolError(DEVICE, f"property {prop} outside 0..127")


def _int32(value: int) -> int:
    if not -(2**31) <= value < 2**31:
        raise ProtocolError(DEVICE, f"value {value} does not fit int32")
    return int(value)


def encode_get(src: int, dst: int, prop: int, group: bool = False) -> CanFrame:
    _check_prop(prop)
    aid = group_id(src, dst) if group else node_id(src, dst)
    return CanFrame(aid, bytes([prop]))


def encode_set(src: int, dst: int, prop: int, value: int, group: bool = False) -> CanFrame:
    _check_prop(prop)
    aid = group_id(src, dst) if group else node_id(src, dst)
    return CanFrame(aid, bytes([prop | SET_BIT, 0]) + struct.pack("<i", _int32(value)))


def _to_bits(value: int, bits: int) -> int:
    return value & ((1 << bits) - 1)


def _from_bits(raw: int, bits: int) -> int:
    sign = 1 << (bits - 1)
    return (raw & (sign - 1)) - (raw & sign)


def encode_position_reply(puck: int, counts: int) -> CanFrame:
    """A puck's answer to a group position request (22-bit counts, wrapped to the field)."""
    raw = _to_bits(int(counts), POSITION_BITS)
    data = bytes([SET_BIT | ((raw >> 16) & 0x3F), (raw >> 8) & 0xFF, raw & 0xFF])
    return CanFrame(group_id(puck, GROUP_POSITION_REPLY), data)


def saturate14(value: float) -> int:
    """Round and saturate to the packed 14-bit range +-8191."""
    v = round(value)
    return int(max(-PACKED_MAX, min(PACKED_MAX, v)))


def encode_packed(src: int, group: int, prop: int, values: Sequence[float]) -> CanFrame:
    """Four 14-bit values (pucks 1..4 of the group, missing ones 0) in one 8-byte frame; each is
    rounded and saturated (:func:`saturate14`)."""
    _check_prop(prop)
    vals = [saturate14(v) for v in values]
    if len(vals) > 4:
        raise ProtocolError(DEVICE, f"a packed frame holds 4 values, got {len(vals)}")
    vals += [0] * (4 - len(vals))
    packed = 0
    for v in vals:
        packed = (packed << 14) | _to_bits(v, 14)
    return CanFrame(group_id(src, group), bytes([prop | SET_BIT]) + packed.to_bytes(7, "big"))


def decode_frame(frame: CanFrame) -> WamMessage:
    """Decode any WAM bus frame; ProtocolError when it is not a valid puck message."""
    addr = split_id(frame.arbitration_id)
    data = frame.data
    if not data:
        raise ProtocolError(DEVICE, f"empty frame on 0x{frame.arbitration_id:03X}")
    head = data[0]
    prop = head & 0x7F
    if not head & SET_BIT:
        if len(data) != 1:
            raise ProtocolError(DEVICE, f"GET is 1 byte, got {len(data)}")
        return GetProperty(addr, prop)
    if addr.group and addr.dst == GROUP_POSITION_REPLY:
        if len(data) not in (3, 6):
            raise ProtocolError(DEVICE, f"position reply is 3 or 6 bytes, got {len(data)}")
        if addr.src == HOST:
            raise ProtocolError(DEVICE, "position reply from the host node")
        raw = ((data[0] & 0x3F) << 16) | (data[1] << 8) | data[2]
        joint = None
        if len(data) == 6:
            joint = _from_bits(((data[3] & 0x3F) << 16) | (data[4] << 8) | data[5], POSITION_BITS)
        return PositionReply(addr.src, _from_bits(raw, POSITION_BITS), joint)
    if len(data) == 8:
        if not addr.group:
            raise ProtocolError(DEVICE, "packed command sent to a single node")
        packed = int.from_bytes(data[1:8], "big")
        values = tuple(_from_bits((packed >> (14 * (3 - i))) & 0x3FFF, 14) for i in range(4))
        return PackedCommand(addr, prop, values)  # type: ignore[arg-type]
    if len(data) != 6:
        raise ProtocolError(DEVICE, f"SET is 6 bytes, got {len(data)}")
    if data[1] != 0:
        raise ProtocolError(DEVICE, f"SET byte 1 must be 0, got 0x{data[1]:02X}")
    return SetProperty(addr, prop, int(struct.unpack("<i", data[2:6])[0]))
