"""PA-10 UDP bridge protocol, version 2: pure encode, decode and authentication (specification:
docs/pa10_udp_protocol.md).

The PA-10's own controller speaks ARCNET; the seed paper (003, section 3) drives it through a
UDP client-server bridge beside the vendor controller. This is our bridge protocol, specified and
versioned here. Every datagram is one message, authenticated (:mod:`.pa10_auth`):

    offset  size field
    0       4    magic          b"PA10"
    4       1    version        2
    5       1    message type   (:class:`MsgType`)
    6       2    flags          bit 0: ACK_REQUESTED
    8       4    sequence       per-link counter, serial-number arithmetic mod 2^32 (replay check)
    12      8    timestamp_ns   sender's monotonic clock (ns, diagnostics)
    20      2    payload length n
    22      4    crc32          zlib CRC-32 of bytes 0..21 followed by the payload
    26      n    payload        big-endian fields, per message type
    26+n    1    link id        :class:`~.pa10_auth.Link`: which key tags the datagram
    27+n    16   tag            HMAC-SHA256(key, bytes 0 .. 26+n)[:16]

All multi-byte fields are big-endian (network order), floats IEEE-754 float64. A datagram is at
most :data:`MAX_DATAGRAM` bytes. :func:`parse` checks the structure and the CRC (cheap, before
any key is chosen), :func:`verify` the tag, :func:`decode` does both and the payload; they raise
:class:`depthservo.hal.errors.ProtocolError` (or its subclasses :class:`VersionMismatch`,
:class:`~.pa10_auth.AuthenticationError`) for anything malformed or forged; receivers count and
drop.
"""

from __future__ import annotations

import hmac
import math
import struct
import zlib
from dataclasses import dataclass
from enum import IntEnum, IntFlag

import numpy as np

from depthservo.hal.drivers.pa10_auth import NONCE_SIZE, TAG_SIZE, AuthenticationError, Link, tag
from depthservo.hal.errors import ProtocolError

DEVICE = "pa10-udp"
MAGIC = b"PA10"
VERSION = 2
HEADER = struct.Struct("!4sBBHIQH")
CRC = struct.Struct("!I")
HEADER_SIZE = HEADER.size + CRC.size  # 26
TRAILER_SIZE = 1 + TAG_SIZE  # link id + tag
MAX_DATAGRAM = 512
MAX_PAYLOAD = MAX_DATAGRAM - HEADER_SIZE - TRAILER_SIZE
MAX_DOF = 16
MAX_TEXT = 128
SEQ_MOD = 1 << 32


class MsgType(IntEnum):
    HELLO = 0x01
    VERSION = 0x02
    ENABLE = 0x03
    EE_VELOCITY = 0x04
    JOINT_VELOCITY = 0x05
    STATE_REQUEST = 0x06
    STATE = 0x07
    STOP = 0x08
    HEARTBEAT = 0x09
    ACK = 0x0A
    ERROR = 0x0B
    BYE = 0x0C


class Flags(IntFlag):
    NONE = 0
    ACK_REQUESTED = 0x1


class ErrorCode(IntEnum):
    OK = 0
    BAD_VERSION = 1
    NOT_ENABLED = 2
    BUSY = 3
    STALE = 4
    BAD_PAYLOAD = 5
    LIMITED = 6
    BACKEND_FAULT = 7
    ESTOP = 8
    HEARTBEAT_TIMEOUT = 9
    UNSUPPORTED = 10
    NO_SESSION = 11


class StateFlags(IntFlag):
    NONE = 0
    ENABLED = 0x01
    MOVING = 0x02
    FAULT = 0x04
    ESTOP = 0x08
    HEARTBEAT_LOST = 0x10


class TwistFrame(IntEnum):
    BASE = 0
    END_EFFECTOR = 1


class VersionMismatch(ProtocolError):
    """A well-formed header of a protocol version this side does not speak."""

    def __init__(self, version: int) -> None:
        self.version = version
        super().__init__(DEVICE, f"protocol version {version}, this side speaks {VERSION}")


# -- messages -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Hello:
    """Client -> server: open a session (versions the client speaks, its fresh 16-byte nonce)."""

    nonce: bytes
    min_version: int = VERSION
    max_version: int = VERSION
    name: str = ""


@dataclass(frozen=True)
class Version:
    """Server -> client: the session is offered; what the server speaks and expects, its nonce."""

    version: int
    dof: int
    heartbeat_timeout_ms: int
    max_state_rate_hz: int
    nonce: bytes
    backend: str = ""


@dataclass(frozen=True)
class Enable:
    enable: bool


@dataclass(frozen=True)
class EEVelocity:
    """End-effector twist (vx, vy, vz, wx, wy, wz) in m/s, rad/s, expressed in ``frame``."""

    frame: TwistFrame
    twist: tuple[float, float, float, float, float, float]


@dataclass(frozen=True)
class JointVelocity:
    qd: tuple[float, ...]


@dataclass(frozen=True)
class StateRequest:
    """Stream the state at ``rate_hz`` (0: send one state now and stop streaming)."""

    rate_hz: int


@dataclass(frozen=True)
class State:
    flags: StateFlags
    last_command_seq: int
    q: tuple[float, ...]
    qd: tuple[float, ...]


@dataclass(frozen=True)
class Stop:
    pass


@dataclass(frozen=True)
class Heartbeat:
    pass


@dataclass(frozen=True)
class Bye:
    """Client -> server: the session ends now (the arm is stopped and disabled)."""


@dataclass(frozen=True)
class Ack:
    seq: int
    msg_type: int
    code: ErrorCode = ErrorCode.OK


@dataclass(frozen=True)
class Error:
    code: ErrorCode
    seq: int
    message: str = ""


Message = (
    Hello
    | Version
    | Enable
    | EEVelocity
    | JointVelocity
    | StateRequest
    | State
    | Stop
    | Heartbeat
    | Bye
    | Ack
    | Error
)

_TYPE_OF: dict[type, MsgType] = {
    Hello: MsgType.HELLO,
    Version: MsgType.VERSION,
    Enable: MsgType.ENABLE,
    EEVelocity: MsgType.EE_VELOCITY,
    JointVelocity: MsgType.JOINT_VELOCITY,
    StateRequest: MsgType.STATE_REQUEST,
    State: MsgType.STATE,
    Stop: MsgType.STOP,
    Heartbeat: MsgType.HEARTBEAT,
    Bye: MsgType.BYE,
    Ack: MsgType.ACK,
    Error: MsgType.ERROR,
}

#: Client -> server messages whose order matters: older sequence numbers are stale.
MOTION_TYPES = frozenset({MsgType.EE_VELOCITY, MsgType.JOINT_VELOCITY, MsgType.STOP})
#: Messages a client sends (the others are the server's).
CLIENT_TYPES = frozenset(
    {
        MsgType.HELLO,
        MsgType.ENABLE,
        MsgType.EE_VELOCITY,
        MsgType.JOINT_VELOCITY,
        MsgType.STATE_REQUEST,
        MsgType.STOP,
        MsgType.HEARTBEAT,
        MsgType.BYE,
    }
)


@dataclass(frozen=True)
class Packet:
    """A decoded, authenticated datagram: header fields, the link that signed it and the message."""

    msg_type: MsgType
    flags: Flags
    seq: int
    timestamp_ns: int
    message: Message
    link: Link = Link.CLIENT

    @property
    def ack_requested(self) -> bool:
        return bool(self.flags & Flags.ACK_REQUESTED)


@dataclass(frozen=True)
class Datagram:
    """A datagram whose structure and CRC are valid, before its tag is checked (:func:`parse`)."""

    raw: bytes
    msg_type: int
    flags: int
    seq: int
    timestamp_ns: int
    link: Link

    @property
    def payload(self) -> bytes:
        return self.raw[HEADER_SIZE:-TRAILER_SIZE]


def seq_newer(a: int, b: int) -> bool:
    """True when sequence number ``a`` is newer than ``b`` (RFC 1982 serial arithmetic, 32 bit)."""
    d = (a - b) % SEQ_MOD
    return 0 < d < SEQ_MOD // 2


# -- encoding -----------------------------------------------------------------------------------
def _text(s: str) -> bytes:
    raw = s.encode("utf-8")[:MAX_TEXT]
    return raw.decode("utf-8", "ignore").encode("utf-8")


def _floats(values: tuple[float, ...] | list[float] | np.ndarray, what: str) -> tuple[float, ...]:
    out = tuple(float(v) for v in values)
    if not all(math.isfinite(v) for v in out):
        raise ProtocolError(DEVICE, f"{what}: non-finite value")
    return out


def encode_payload(msg: Message) -> bytes:
    if isinstance(msg, Hello):
        return struct.pack("!BB", msg.min_version, msg.max_version) + _nonce(msg.nonce) + _text(msg.name)
    if isinstance(msg, Version):
        head = struct.pack("!BBHH", msg.version, msg.dof, msg.heartbeat_timeout_ms, msg.max_state_rate_hz)
        return head + _nonce(msg.nonce) + _text(msg.backend)
    if isinstance(msg, Enable):
        return struct.pack("!B", 1 if msg.enable else 0)
    if isinstance(msg, EEVelocity):
        return struct.pack("!B6d", int(msg.frame), *_floats(msg.twist, "twist"))
    if isinstance(msg, JointVelocity):
        qd = _floats(msg.qd, "joint velocity")
        if not 1 <= len(qd) <= MAX_DOF:
            raise ProtocolError(DEVICE, f"{len(qd)} joints (1..{MAX_DOF})")
        return struct.pack(f"!B{len(qd)}d", len(qd), *qd)
    if isinstance(msg, StateRequest):
        return struct.pack("!H", msg.rate_hz)
    if isinstance(msg, State):
        q, qd = _floats(msg.q, "q"), _floats(msg.qd, "qd")
        if len(q) != len(qd) or not 1 <= len(q) <= MAX_DOF:
            raise ProtocolError(DEVICE, "state: q and qd must have the same length 1..16")
        n = len(q)
        return struct.pack(f"!BBI{2 * n}d", n, int(msg.flags), msg.last_command_seq & 0xFFFFFFFF, *q, *qd)
    if isinstance(msg, (Stop, Heartbeat, Bye)):
        return b""
    if isinstance(msg, Ack):
        return struct.pack("!IBH", msg.seq & 0xFFFFFFFF, int(msg.msg_type), int(msg.code))
    if isinstance(msg, Error):
        return struct.pack("!HI", int(msg.code), msg.seq & 0xFFFFFFFF) + _text(msg.message)
    raise ProtocolError(DEVICE, f"cannot encode {type(msg).__name__}")


def _nonce(nonce: bytes) -> bytes:
    if len(nonce) != NONCE_SIZE:
        raise ProtocolError(DEVICE, f"a nonce is {NONCE_SIZE} bytes, got {len(nonce)}")
    return bytes(nonce)


def default_link(msg: Message) -> Link:
    """The link a message travels on unless it is a refusal (HELLO: handshake; others: the session)."""
    mtype = _TYPE_OF[type(msg)]
    if mtype == MsgType.HELLO:
        return Link.HELLO
    return Link.CLIENT if mtype in CLIENT_TYPES else Link.SERVER


def encode(
    msg: Message,
    seq: int,
    timestamp_ns: int = 0,
    flags: Flags = Flags.NONE,
    *,
    key: bytes,
    link: Link | None = None,
) -> bytes:
    """One datagram carrying ``msg``, tagged with ``key`` on ``link`` (default: :func:`default_link`)."""
    payload = encode_payload(msg)
    if len(payload) > MAX_PAYLOAD:
        raise ProtocolError(DEVICE, f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    head = HEADER.pack(
        MAGIC, VERSION, _TYPE_OF[type(msg)], int(flags), seq % SEQ_MOD, timestamp_ns % (1 << 64), len(payload)
    )
    crc = zlib.crc32(head + payload) & 0xFFFFFFFF
    signed = head + CRC.pack(crc) + payload + bytes([int(link if link is not None else default_link(msg))])
    return signed + tag(key, signed)


# -- decoding -----------------------------------------------------------------------------------
def _finite(values: tuple[float, ...], what: str) -> tuple[float, ...]:
    if not all(math.isfinite(v) for v in values):
        raise ProtocolError(DEVICE, f"{what}: non-finite value")
    return values


def _utf8(raw: bytes, what: str) -> str:
    if len(raw) > MAX_TEXT:
        raise ProtocolError(DEVICE, f"{what}: {len(raw)} bytes of text (max {MAX_TEXT})")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ProtocolError(DEVICE, f"{what}: not UTF-8") from None


def _exact(payload: bytes, size: int, what: str) -> None:
    if len(payload) != size:
        raise ProtocolError(DEVICE, f"{what} payload is {size} bytes, got {len(payload)}")


def decode_payload(msg_type: MsgType, payload: bytes) -> Message:
    n = len(payload)
    if msg_type == MsgType.HELLO:
        if n < 2 + NONCE_SIZE:
            raise ProtocolError(DEVICE, "HELLO payload too short")
        lo, hi = payload[0], payload[1]
        if lo > hi:
            raise ProtocolError(DEVICE, f"HELLO versions {lo}..{hi} are empty")
        nonce = bytes(payload[2 : 2 + NONCE_SIZE])
        return Hello(nonce, lo, hi, _utf8(payload[2 + NONCE_SIZE :], "HELLO name"))
    if msg_type == MsgType.VERSION:
        if n < 6 + NONCE_SIZE:
            raise ProtocolError(DEVICE, "VERSION payload too short")
        version, dof, hb, rate = struct.unpack("!BBHH", payload[:6])
        if not 1 <= dof <= MAX_DOF:
            raise ProtocolError(DEVICE, f"VERSION: {dof} joints")
        nonce = bytes(payload[6 : 6 + NONCE_SIZE])
        return Version(version, dof, hb, rate, nonce, _utf8(payload[6 + NONCE_SIZE :], "VERSION backend"))
    if msg_type == MsgType.ENABLE:
        _exact(payload, 1, "ENABLE")
        if payload[0] not in (0, 1):
            raise ProtocolError(DEVICE, f"ENABLE value {payload[0]} (0 or 1)")
        return Enable(bool(payload[0]))
    if msg_type == MsgType.EE_VELOCITY:
        _exact(payload, 49, "EE_VELOCITY")
        frame, *twist = struct.unpack("!B6d", payload)
        if frame not in (0, 1):
            raise ProtocolError(DEVICE, f"EE_VELOCITY frame {frame} (0 base, 1 end effector)")
        return EEVelocity(TwistFrame(frame), _finite(tuple(twist), "twist"))  # type: ignore[arg-type]
    if msg_type == MsgType.JOINT_VELOCITY:
        if n < 1:
            raise ProtocolError(DEVICE, "JOINT_VELOCITY payload empty")
        dof = payload[0]
        if not 1 <= dof <= MAX_DOF:
            raise ProtocolError(DEVICE, f"JOINT_VELOCITY: {dof} joints")
        _exact(payload, 1 + 8 * dof, "JOINT_VELOCITY")
        return JointVelocity(_finite(struct.unpack(f"!{dof}d", payload[1:]), "joint velocity"))
    if msg_type == MsgType.STATE_REQUEST:
        _exact(payload, 2, "STATE_REQUEST")
        return StateRequest(struct.unpack("!H", payload)[0])
    if msg_type == MsgType.STATE:
        if n < 6:
            raise ProtocolError(DEVICE, "STATE payload too short")
        dof, flags, last = struct.unpack("!BBI", payload[:6])
        if not 1 <= dof <= MAX_DOF:
            raise ProtocolError(DEVICE, f"STATE: {dof} joints")
        _exact(payload, 6 + 16 * dof, "STATE")
        values = _finite(struct.unpack(f"!{2 * dof}d", payload[6:]), "state")
        return State(StateFlags(flags & 0x1F), last, values[:dof], values[dof:])
    if msg_type == MsgType.STOP:
        _exact(payload, 0, "STOP")
        return Stop()
    if msg_type == MsgType.HEARTBEAT:
        _exact(payload, 0, "HEARTBEAT")
        return Heartbeat()
    if msg_type == MsgType.BYE:
        _exact(payload, 0, "BYE")
        return Bye()
    if msg_type == MsgType.ACK:
        _exact(payload, 7, "ACK")
        seq, acked, code = struct.unpack("!IBH", payload)
        return Ack(seq, acked, _code(code))
    if msg_type == MsgType.ERROR:
        if n < 6:
            raise ProtocolError(DEVICE, "ERROR payload too short")
        code, seq = struct.unpack("!HI", payload[:6])
        return Error(_code(code), seq, _utf8(payload[6:], "ERROR message"))
    raise ProtocolError(DEVICE, f"unknown message type {msg_type}")  # pragma: no cover - MsgType is closed


def _code(code: int) -> ErrorCode:
    try:
        return ErrorCode(code)
    except ValueError:
        raise ProtocolError(DEVICE, f"unknown error code {code}") from None


_LINKS = {int(v): v for v in Link}


def parse(data: bytes) -> Datagram:
    """Check a datagram's structure and CRC (no key needed): ProtocolError for truncated, oversize,
    corrupt, another version's (:class:`VersionMismatch`) or an unknown link's."""
    size = len(data)
    if size < HEADER_SIZE + TRAILER_SIZE:
        raise ProtocolError(
            DEVICE, f"datagram of {size} bytes is shorter than the {HEADER_SIZE + TRAILER_SIZE} bytes of "
            "header and trailer"
        )
    if size > MAX_DATAGRAM:
        raise ProtocolError(DEVICE, f"datagram of {size} bytes exceeds {MAX_DATAGRAM}")
    magic, version, msg_type, flags, seq, ts, length = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise ProtocolError(DEVICE, f"bad magic {magic!r}")
    if version != VERSION:  # checked first: another version may lay out the rest differently
        raise VersionMismatch(version)
    if length != size - HEADER_SIZE - TRAILER_SIZE:
        raise ProtocolError(
            DEVICE, f"payload length field {length}, datagram carries {size - HEADER_SIZE - TRAILER_SIZE}"
        )
    (crc,) = CRC.unpack_from(data, HEADER.size)
    end = HEADER_SIZE + length
    if zlib.crc32(data[HEADER_SIZE:end], zlib.crc32(data[: HEADER.size])) & 0xFFFFFFFF != crc:
        raise ProtocolError(DEVICE, "CRC-32 mismatch")
    link = _LINKS.get(data[end])
    if link is None:
        raise ProtocolError(DEVICE, f"unknown link id {data[end]}")
    return Datagram(bytes(data), msg_type, flags, seq, ts, link)


def authentic(dgram: Datagram, key: bytes) -> bool:
    """Whether the tag verifies with ``key`` (constant-time comparison)."""
    return hmac.compare_digest(tag(key, dgram.raw[:-TAG_SIZE]), dgram.raw[-TAG_SIZE:])


def verify(dgram: Datagram, key: bytes) -> None:
    """Check the tag with ``key``: :class:`AuthenticationError` when it does not verify."""
    if not authentic(dgram, key):
        raise AuthenticationError(
            DEVICE, f"{dgram.link.name} datagram with a bad tag (forged, or another key)"
        )


def message_of(dgram: Datagram) -> Packet:
    """The message of a datagram (after :func:`verify`)."""
    try:
        mtype = MsgType(dgram.msg_type)
    except ValueError:
        raise ProtocolError(DEVICE, f"unknown message type 0x{dgram.msg_type:02X}") from None
    if dgram.flags & ~int(Flags.ACK_REQUESTED):
        raise ProtocolError(DEVICE, f"reserved flag bits set: 0x{dgram.flags:04X}")
    msg = decode_payload(mtype, dgram.payload)
    return Packet(mtype, Flags(dgram.flags), dgram.seq, dgram.timestamp_ns, msg, dgram.link)


def decode(data: bytes, key: bytes) -> Packet:
    """Parse, authenticate with ``key`` and decode one datagram (ProtocolError when anything fails)."""
    dgram = parse(data)
    verify(dgram, key)
    return message_of(dgram)
