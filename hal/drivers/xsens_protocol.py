"""Xsens MTi Xbus protocol (MT low-level communication protocol), pure encode / decode.

Facts (../shared/REFERENCE.md): a message is 0xFA (preamble), 0xFF (bus id), MID, LEN, DATA, CHK;
LEN 0xFF means a 2-byte big-endian extended length follows; every byte from the bus id through CHK
sums to 0 mod 256; fields are big-endian. MIDs: GoToConfig 0x30, GoToMeasurement 0x10, Reset
0x40, SetOutputConfiguration 0xC0 (N x [uint16 data id, uint16 rate in Hz]), MTData2 0x36, Error
0x42; the acknowledgement of a command is MID + 1. MTData2 is a list of items
[uint16 data id, uint8 size, payload]: rate of turn 0x8020 (3 float32, rad/s), acceleration 0x4020
(3 float32, m/s^2), quaternion 0x2010 (4 float32, w x y z), Euler angles 0x2030, packet counter
0x1020 (uint16), sample time fine 0x1060 (uint32, 10 kHz ticks). The low nibble of an id selects
the number format; only float32 (0) is accepted here.

:class:`XbusParser` reads a byte stream: it finds preambles, checks lengths and checksums, and
counts and drops what it cannot use (``bad_frames``; a checksum error resynchronises one byte
later), so a parser never raises on input.
"""

from __future__ import annotations

import struct
from collections import Counter
from dataclasses import dataclass, field

from depthservo.hal.errors import ProtocolError

PREAMBLE = 0xFA
BUS_ID = 0xFF
MID_GOTO_CONFIG = 0x30
MID_GOTO_MEASUREMENT = 0x10
MID_RESET = 0x40
MID_SET_OUTPUT_CONFIGURATION = 0xC0
MID_MTDATA2 = 0x36
MID_ERROR = 0x42
ID_PACKET_COUNTER = 0x1020
ID_SAMPLE_TIME_FINE = 0x1060
ID_QUATERNION = 0x2010
ID_EULER = 0x2030
ID_ACCELERATION = 0x4020
ID_RATE_OF_TURN = 0x8020
MAX_LENGTH = 2048
DEVICE = "xsens"


@dataclass(frozen=True)
class Message:
    mid: int
    data: bytes = b""


def checksum(body: bytes) -> int:
    """CHK such that (sum(body) + CHK) % 256 == 0; ``body`` = bus id .. data."""
    return (-sum(body)) & 0xFF


def encode(mid: int, data: bytes = b"") -> bytes:
    """One Xbus message (standard or extended length)."""
    if not 0 <= mid <= 0xFF:
        raise ProtocolError(DEVICE, f"MID {mid} out of range")
    if len(data) > MAX_LENGTH:
        raise ProtocolError(DEVICE, f"{len(data)} data bytes, at most {MAX_LENGTH}")
    if len(data) < 0xFF:
        body = bytes([BUS_ID, mid, len(data)]) + data
    else:
        body = bytes([BUS_ID, mid, 0xFF]) + struct.pack(">H", len(data)) + data
    return bytes([PREAMBLE]) + body + bytes([checksum(body)])


def decode(raw: bytes) -> Message:
    """One complete message (ProtocolError if it is not exactly one valid message)."""
    parser = XbusParser()
    out = parser.feed(raw)
    if len(out) != 1 or parser.pending or parser.counters:
        raise ProtocolError(DEVICE, f"not one valid Xbus message ({dict(parser.counters)})")
    return out[0]


@dataclass
class XbusParser:
    """Stream parser (module doc). ``feed(bytes)`` returns the complete messages."""

    counters: Counter[str] = field(default_factory=Counter)
    _buf: bytearray = field(default_factory=bytearray)

    @property
    def pending(self) -> int:
        return len(self._buf)

    def feed(self, data: bytes) -> list[Message]:
        self._buf += data
        out: list[Message] = []
        buf = self._buf
        while True:
            start = buf.find(bytes([PREAMBLE, BUS_ID]))
            if start < 0:
                keep = 1 if buf[-1:] == bytes([PREAMBLE]) else 0
                if len(buf) - keep > 0:
                    self.counters["skipped_bytes"] += len(buf) - keep
                del buf[: len(buf) - keep]
                break
            if start > 0:
                self.counters["skipped_bytes"] += start
                del buf[:start]
            if len(buf) < 4:
                break
            length, head = buf[3], 4
            if length == 0xFF:
                if len(buf) < 6:
                    break
                length, head = struct.unpack(">H", bytes(buf[4:6]))[0], 6
                if length > MAX_LENGTH:
                    self.counters["bad_frames"] += 1
                    del buf[:1]
                    continue
            total = head + length + 1
            if len(buf) < total:
                break
            if sum(buf[1:total]) & 0xFF != 0:
                self.counters["bad_frames"] += 1
                del buf[:1]  # resynchronise on the next preamble
                continue
            out.append(Message(buf[2], bytes(buf[head : head + length])))
            del buf[:total]
        return out


def encode_output_configuration(items: list[tuple[int, int]]) -> bytes:
    """SetOutputConfiguration data: (data id, rate Hz; 0xFFFF = with every packet) pairs."""
    return b"".join(struct.pack(">HH", i & 0xFFFF, r & 0xFFFF) for i, r in items)


def decode_output_configuration(data: bytes) -> list[tuple[int, int]]:
    if len(data) % 4:
        raise ProtocolError(DEVICE, f"output configuration of {len(data)} bytes is not N x 4")
    return [struct.unpack(">HH", data[i : i + 4]) for i in range(0, len(data), 4)]


def encode_mtdata2(items: list[tuple[int, bytes]]) -> bytes:
    """MTData2 data from (data id, payload) items."""
    out = b""
    for data_id, payload in items:
        if len(payload) > 0xFF:
            raise ProtocolError(DEVICE, "an MTData2 item holds at most 255 bytes")
        out += struct.pack(">HB", data_id, len(payload)) + payload
    return out


def decode_mtdata2(data: bytes) -> dict[int, bytes]:
    """data id -> payload of one MTData2 message (ProtocolError on a truncated item)."""
    items: dict[int, bytes] = {}
    i = 0
    while i < len(data):
        if i + 3 > len(data):
            raise ProtocolError(DEVICE, "truncated MTData2 item header")
        data_id, size = struct.unpack(">HB", data[i : i + 3])
        if i + 3 + size > len(data):
            raise ProtocolError(DEVICE, f"MTData2 item 0x{data_id:04X} runs past the message")
        items[data_id] = data[i + 3 : i + 3 + size]
        i += 3 + size
    return items


def floats(payload: bytes, n: int, data_id: int) -> tuple[float, ...]:
    """n big-endian float32 (ProtocolError on a wrong size or a non-finite value)."""
    if len(payload) != 4 * n:
        raise ProtocolError(DEVICE, f"item 0x{data_id:04X}: {len(payload)} bytes, expected {4 * n}")
    values = struct.unpack(f">{n}f", payload)
    if not all(v == v and abs(v) != float("inf") for v in values):
        raise ProtocolError(DEVICE, f"item 0x{data_id:04X} holds NaN or infinity")
    return values


@dataclass(frozen=True)
class MtSample:
    """What one MTData2 packet carried (None where the item was absent)."""

    rate_of_turn: tuple[float, float, float] | None = None
    acceleration: tuple[float, float, float] | None = None
    quaternion_wxyz: tuple[float, float, float, float] | None = None
    packet_counter: int | None = None
    sample_time_fine: int | None = None


def parse_sample(data: bytes) -> MtSample:
    """The items of one MTData2 message this driver uses (others are ignored)."""
    items = decode_mtdata2(data)
    rot = floats(items[ID_RATE_OF_TURN], 3, ID_RATE_OF_TURN) if ID_RATE_OF_TURN in items else None
    acc = floats(items[ID_ACCELERATION], 3, ID_ACCELERATION) if ID_ACCELERATION in items else None
    quat = floats(items[ID_QUATERNION], 4, ID_QUATERNION) if ID_QUATERNION in items else None
    counter = stf = None
    if ID_PACKET_COUNTER in items:
        if len(items[ID_PACKET_COUNTER]) != 2:
            raise ProtocolError(DEVICE, "packet counter must be 2 bytes")
        counter = struct.unpack(">H", items[ID_PACKET_COUNTER])[0]
    if ID_SAMPLE_TIME_FINE in items:
        if len(items[ID_SAMPLE_TIME_FINE]) != 4:
            raise ProtocolError(DEVICE, "sample time fine must be 4 bytes")
        stf = struct.unpack(">I", items[ID_SAMPLE_TIME_FINE])[0]
    for data_id in items:
        if data_id & 0xF and data_id >> 4 in (ID_RATE_OF_TURN >> 4, ID_ACCELERATION >> 4, ID_QUATERNION >> 4):
            raise ProtocolError(DEVICE, f"item 0x{data_id:04X}: only float32 output is supported")
    return MtSample(rot, acc, quat, counter, stf)  # type: ignore[arg-type]


def sample_message(sample: MtSample) -> bytes:
    """The MTData2 message of a sample (for the simulated MTi)."""
    items: list[tuple[int, bytes]] = []
    if sample.packet_counter is not None:
        items.append((ID_PACKET_COUNTER, struct.pack(">H", sample.packet_counter & 0xFFFF)))
    if sample.sample_time_fine is not None:
        items.append((ID_SAMPLE_TIME_FINE, struct.pack(">I", sample.sample_time_fine & 0xFFFFFFFF)))
    if sample.quaternion_wxyz is not None:
        items.append((ID_QUATERNION, struct.pack(">4f", *sample.quaternion_wxyz)))
    if sample.acceleration is not None:
        items.append((ID_ACCELERATION, struct.pack(">3f", *sample.acceleration)))
    if sample.rate_of_turn is not None:
        items.append((ID_RATE_OF_TURN, struct.pack(">3f", *sample.rate_of_turn)))
    return encode(MID_MTDATA2, encode_mtdata2(items))
