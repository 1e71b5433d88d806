"""Wire format of depthservo over Zenoh: a small versioned header and raw little-endian arrays.

Never pickle: every message is parsed field by field and checked against hard bounds before any
array is built, so a malformed, truncated, oversize or future-version payload raises
:class:`depthservo.hal.errors.ProtocolError` (which callers count and drop) instead of reaching a device.

Layout (all integers little-endian)::

    offset size  field
    0      2     magic b"DZ"
    2      1     version (WIRE_VERSION = 1)
    3      1     kind (:class:`Kind`)
    4      1     flags (bit 0: an authentication trailer follows the arrays)
    5      1     number of arrays n (<= MAX_ARRAYS)
    6      2     frame id length f (<= MAX_FRAME_ID)
    8      8     sequence number (uint64)
    16     8     stamp (float64 seconds; the sender's clock)
    24     4     payload length p: bytes of array data after the descriptors (uint32)
    28     4     reserved (0)
    32     f     frame id (UTF-8)
    ...    n*    array descriptors: dtype code u8, ndim u8, role u8, reserved u8, ndim * u32 dims
    ...    p     array data, C order, in descriptor order
    ...          optional trailer (flag bit 0), see :mod:`depthservo.hal.transport.security`

A message has at most one array per role; which roles a kind needs is in :data:`SCHEMAS`.
"""

from __future__ import annotations

import json
import math
import re
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

import numpy as np
from numpy.typing import NDArray

from depthservo.hal.errors import ProtocolError
from depthservo.hal.types import CameraIntrinsics, DepthFrame, ImuSample, JointState, WheelOdometry

MAGIC = b"DZ"
WIRE_VERSION = 1
HEADER = struct.Struct("<2sBBBBHQdII")
HEADER_SIZE = HEADER.size  # 32
DESCRIPTOR = struct.Struct("<BBBB")
_SHAPES = [struct.Struct(f"<{n}I") for n in range(5)]
MAX_ARRAYS = 8
MAX_NDIM = 4
MAX_FRAME_ID = 256
#: Default bound on a whole message (bytes); a 640x480 frame with amplitude and colour is ~3.5 MB.
DEFAULT_MAX_SIZE = 64 * 1024 * 1024
#: Bound for commands and queries: a few vectors, a short text.
COMMAND_MAX_SIZE = 16 * 1024
FLAG_SIGNED = 0x01


class Kind(IntEnum):
    """Message kinds."""

    DEPTH_FRAME = 1
    JOINT_STATE = 2
    ODOMETRY = 3
    IMU_SAMPLES = 4
    JOINT_VELOCITY = 10
    STOP = 11
    POSITION = 12
    BASE_VELOCITY = 13
    ESTOP = 14
    RESET_ESTOP = 15
    LIFECYCLE = 16
    JSON = 20


class Role(IntEnum):
    """What an array of a message holds."""

    DEPTH = 1
    INTRINSICS = 2
    AMPLITUDE = 3
    COLOR = 4
    POSITION = 5
    VELOCITY = 6
    EFFORT = 7
    NAMES = 8
    TICKS = 9
    VALUES = 10
    EXTRA_NAMES = 11
    EXTRA_VALUES = 12
    ANGULAR_VELOCITY = 13
    LINEAR_ACCELERATION = 14
    TIMES = 15
    ORIENTATION = 16
    SPEED = 17
    TEXT = 18


DTYPES: dict[int, np.dtype[Any]] = {
    1: np.dtype("<f4"),
    2: np.dtype("<f8"),
    3: np.dtype("u1"),
    4: np.dtype("<u2"),
    5: np.dtype("<i4"),
    6: np.dtype("<i8"),
    7: np.dtype("<u4"),
}
_DTYPE_CODES = {dt.str: code for code, dt in DTYPES.items()}


@dataclass(frozen=True)
class ArraySpec:
    """Allowed dtype and number of dimensions of one role; ``required`` roles must be present."""

    dtype: str
    ndim: int
    required: bool = True

    @property
    def np_dtype(self) -> np.dtype[Any]:
        return np.dtype(self.dtype)


SCHEMAS: dict[Kind, dict[Role, ArraySpec]] = {
    Kind.DEPTH_FRAME: {
        Role.DEPTH: ArraySpec("<f4", 2),
        Role.INTRINSICS: ArraySpec("<f8", 1),
        Role.AMPLITUDE: ArraySpec("<f4", 2, False),
        Role.COLOR: ArraySpec("u1", 3, False),
    },
    Kind.JOINT_STATE: {
        Role.POSITION: ArraySpec("<f8", 1),
        Role.VELOCITY: ArraySpec("<f8", 1),
        Role.EFFORT: ArraySpec("<f8", 1, False),
        Role.NAMES: ArraySpec("u1", 1, False),
    },
    Kind.ODOMETRY: {
        Role.TICKS: ArraySpec("<i8", 1),
        Role.VALUES: ArraySpec("<f8", 1),
        Role.EXTRA_NAMES: ArraySpec("u1", 1, False),
        Role.EXTRA_VALUES: ArraySpec("<f8", 1, False),
    },
    Kind.IMU_SAMPLES: {
        Role.ANGULAR_VELOCITY: ArraySpec("<f8", 2),
        Role.LINEAR_ACCELERATION: ArraySpec("<f8", 2),
        Role.TIMES: ArraySpec("<f8", 1),
        Role.ORIENTATION: ArraySpec("<f8", 2, False),
    },
    Kind.JOINT_VELOCITY: {Role.VELOCITY: ArraySpec("<f8", 1)},
    Kind.STOP: {},
    Kind.POSITION: {Role.POSITION: ArraySpec("<f8", 1), Role.SPEED: ArraySpec("<f8", 1)},
    Kind.BASE_VELOCITY: {Role.VELOCITY: ArraySpec("<f8", 1)},
    Kind.ESTOP: {Role.TEXT: ArraySpec("u1", 1, False)},
    Kind.RESET_ESTOP: {},
    Kind.LIFECYCLE: {Role.TEXT: ArraySpec("u1", 1)},
    Kind.JSON: {Role.TEXT: ArraySpec("u1", 1)},
}
_KIND_BY_CODE = {int(k): k for k in Kind}
_ROLE_BY_CODE = {int(r): r for r in Role}
#: kind -> role code -> (dtype, ndim); and the required role codes of each kind
_SPEC_FAST: dict[Kind, dict[int, tuple[np.dtype[Any], int]]] = {
    kind: {int(r): (spec.np_dtype, spec.ndim) for r, spec in schema.items()}
    for kind, schema in SCHEMAS.items()
}
_REQUIRED: dict[Kind, frozenset[int]] = {
    kind: frozenset(int(r) for r, spec in schema.items() if spec.required) for kind, schema in SCHEMAS.items()
}
#: Kinds a device accepts on its command keys.
COMMAND_KINDS = frozenset(
    {Kind.JOINT_VELOCITY, Kind.STOP, Kind.POSITION, Kind.BASE_VELOCITY, Kind.ESTOP, Kind.RESET_ESTOP}
)


@dataclass
class Message:
    """A decoded message. ``signed_end`` is the offset where the authentication trailer starts."""

    kind: Kind
    arrays: dict[Role, NDArray[Any]]
    stamp: float = 0.0
    frame_id: str = ""
    sequence: int = 0
    flags: int = 0
    trailer: bytes = b""
    signed_part: bytes = field(default=b"", repr=False)

    def text(self) -> str:
        arr = self.arrays.get(Role.TEXT)
        if arr is None:
            return ""
        try:
            return arr.tobytes().decode("utf-8")
        except UnicodeDecodeError:
            raise ProtocolError("wire", "text field is not valid UTF-8") from None


# -- encoding ------------------------------------------------------------------------------------
def encode(
    kind: Kind,
    arrays: Mapping[Role, NDArray[Any]] | None = None,
    *,
    stamp: float = 0.0,
    frame_id: str = "",
    sequence: int = 0,
    flags: int = 0,
    out: bytearray | None = None,
) -> bytearray:
    """Encode a message (without trailer). Arrays are written C-contiguous little-endian.

    ``out``: a buffer to reuse when it has exactly the right size (saves allocating and
    page-faulting a fresh buffer for every frame); the returned buffer is then ``out``.
    """
    if not math.isfinite(stamp):
        raise ProtocolError("wire", "stamp must be finite")
    blobs: list[NDArray[Any]] = []
    shapes: list[tuple[int, int, str, tuple[int, ...]]] = []
    for role, arr in (arrays or {}).items():
        a = np.asarray(arr)
        code = _DTYPE_CODES.get(a.dtype.str)
        if code is None:
            code = _DTYPE_CODES.get(a.dtype.newbyteorder("<").str)
            if code is None:
                raise ProtocolError("wire", f"dtype {a.dtype} cannot be sent")
        if not (a.flags.c_contiguous and a.dtype.str == DTYPES[code].str):
            a = np.ascontiguousarray(a, dtype=DTYPES[code])
        blobs.append(a)
        shapes.append((int(role), code, a.dtype.str, a.shape))
    key = (int(kind), flags, frame_id, tuple(shapes))
    prefix = _PREFIX_CACHE.get(key)
    if prefix is None:
        prefix = _prefix(kind, flags, frame_id, shapes, sum(b.nbytes for b in blobs))
    total = len(prefix) + sum(b.nbytes for b in blobs)
    if out is None or len(out) != total or out[: len(prefix)] != prefix:
        if out is None or len(out) != total:
            out = bytearray(total)
        out[: len(prefix)] = prefix
    _SEQ_STAMP.pack_into(out, 8, sequence, stamp)
    pos = len(prefix)
    view = memoryview(out)
    for b in blobs:
        n = b.nbytes
        if n:
            view[pos : pos + n] = b.reshape(-1).view(np.uint8)
        pos += n
    view.release()
    return out


_SEQ_STAMP = struct.Struct("<Qd")
#: (kind, flags, frame id, array layout) -> header (sequence and stamp zero), frame id, descriptors
_PREFIX_CACHE: dict[tuple[Any, ...], bytes] = {}


def _prefix(
    kind: Kind,
    flags: int,
    frame_id: str,
    shapes: list[tuple[int, int, str, tuple[int, ...]]],
    payload_len: int,
) -> bytes:
    fid = frame_id.encode("utf-8")
    if len(fid) > MAX_FRAME_ID:
        raise ProtocolError("wire", f"frame id longer than {MAX_FRAME_ID} bytes")
    if len(shapes) > MAX_ARRAYS:
        raise ProtocolError("wire", f"more than {MAX_ARRAYS} arrays")
    out = bytearray(
        HEADER.pack(MAGIC, WIRE_VERSION, int(kind), flags, len(shapes), len(fid), 0, 0.0, payload_len, 0)
    )
    out += fid
    for role, code, _dt, shape in shapes:
        if len(shape) > MAX_NDIM:
            raise ProtocolError("wire", f"arrays have at most {MAX_NDIM} dimensions")
        out += DESCRIPTOR.pack(code, len(shape), role, 0)
        out += _SHAPES[len(shape)].pack(*shape)
    prefix = bytes(out)
    if len(_PREFIX_CACHE) > 256:
        _PREFIX_CACHE.clear()
    _PREFIX_CACHE[(int(kind), flags, frame_id, tuple(shapes))] = prefix
    return prefix


# -- decoding ------------------------------------------------------------------------------------
def peek_version(data: bytes) -> int | None:
    """Header version of ``data`` when it starts with the magic, else None."""
    if len(data) >= 3 and data[:2] == MAGIC:
        return data[2]
    return None


_Descs = list[tuple[np.dtype[Any], tuple[int, ...], int, int]]
#: (kind, n arrays, frame id length, payload length) -> (frame id + descriptor bytes, frame id, layout, end)
_LAYOUT_CACHE: dict[tuple[int, int, int, int], tuple[bytes, str, _Descs, int]] = {}


def _parse_layout(
    buf: bytes | memoryview,
    size: int,
    kind: Kind,
    n_arrays: int,
    fid_len: int,
    payload_len: int,
    max_size: int,
    source: str,
) -> tuple[str, _Descs, int]:
    """Frame id and array descriptors, checked against the kind's schema and the size bounds."""
    pos = HEADER_SIZE
    if pos + fid_len > size:
        raise ProtocolError(source, "truncated frame id")
    try:
        frame_id = bytes(buf[pos : pos + fid_len]).decode("utf-8") if fid_len else ""
    except UnicodeDecodeError:
        raise ProtocolError(source, "frame id is not valid UTF-8") from None
    pos += fid_len
    descs: _Descs = []
    seen: set[int] = set()
    total = 0
    schema = _SPEC_FAST[kind]
    for _ in range(n_arrays):
        if pos + DESCRIPTOR.size > size:
            raise ProtocolError(source, "truncated array descriptor")
        code, ndim, role_code, _r = DESCRIPTOR.unpack_from(buf, pos)
        pos += DESCRIPTOR.size
        dt = DTYPES.get(code)
        if dt is None or ndim > MAX_NDIM:
            raise ProtocolError(source, f"bad array descriptor (dtype code {code}, ndim {ndim})")
        if pos + 4 * ndim > size:
            raise ProtocolError(source, "truncated array shape")
        shape = _SHAPES[ndim].unpack_from(buf, pos)
        pos += 4 * ndim
        spec = schema.get(role_code)
        if spec is None:
            role = _ROLE_BY_CODE.get(role_code)
            raise ProtocolError(source, f"{kind.name} has no {role.name if role else role_code} array")
        if role_code in seen:
            raise ProtocolError(source, f"duplicate {_ROLE_BY_CODE[role_code].name} array")
        seen.add(role_code)
        if dt != spec[0] or ndim != spec[1]:
            raise ProtocolError(
                source, f"{_ROLE_BY_CODE[role_code].name}: {dt}/{ndim}-D, expected {spec[0]}/{spec[1]}-D"
            )
        count = 1
        for d in shape:
            count *= d
        total += count * dt.itemsize
        if total > max_size:
            raise ProtocolError(source, "declared arrays exceed the size limit")
        descs.append((dt, shape, role_code, count))
    if not _REQUIRED[kind] <= seen:
        missing = ", ".join(_ROLE_BY_CODE[r].name for r in sorted(_REQUIRED[kind] - seen))
        raise ProtocolError(source, f"{kind.name} lacks {missing}")
    if total != payload_len:
        raise ProtocolError(source, f"payload length {payload_len} differs from arrays ({total} bytes)")
    return frame_id, descs, pos


def decode(
    data: bytes | bytearray | memoryview,
    *,
    max_size: int = DEFAULT_MAX_SIZE,
    kinds: frozenset[Kind] | None = None,
    copy: bool = False,
    source: str = "wire",
) -> Message:
    """Parse and validate one message; raises :class:`ProtocolError` naming what is wrong.

    ``max_size`` bounds the whole message (checked first), ``kinds`` the accepted kinds. With
    ``copy`` the arrays own writable memory; otherwise they are read-only views of ``data``.
    """
    buf = memoryview(data).cast("B") if not isinstance(data, bytes) else data
    size = len(buf)
    if size > max_size:
        raise ProtocolError(source, f"oversize message: {size} bytes > limit {max_size}")
    if size < HEADER_SIZE:
        raise ProtocolError(source, f"truncated header: {size} bytes < {HEADER_SIZE}")
    magic, version, kind_code, flags, n_arrays, fid_len, seq, stamp, payload_len, _ = HEADER.unpack_from(buf)
    if magic != MAGIC:
        raise ProtocolError(source, f"bad magic {bytes(magic)!r} (not a depthservo message)")
    if version != WIRE_VERSION:
        raise ProtocolError(source, f"unknown header version {version} (this build speaks {WIRE_VERSION})")
    kind = _KIND_BY_CODE.get(kind_code)
    if kind is None:
        raise ProtocolError(source, f"unknown message kind {kind_code}")
    if kinds is not None and kind not in kinds:
        raise ProtocolError(source, f"unexpected message kind {kind.name}")
    if flags & ~FLAG_SIGNED:
        raise ProtocolError(source, f"unknown flags 0x{flags:02x}")
    if n_arrays > MAX_ARRAYS or fid_len > MAX_FRAME_ID:
        raise ProtocolError(source, "header counts out of bounds")
    if not math.isfinite(stamp):
        raise ProtocolError(source, "stamp is not finite")
    lkey = (kind_code, n_arrays, fid_len, payload_len)
    cached = _LAYOUT_CACHE.get(lkey)
    if cached is not None and size >= cached[3] and buf[HEADER_SIZE : cached[3]] == cached[0]:
        _, frame_id, descs, pos = cached  # the same layout as a message already validated
    else:
        frame_id, descs, pos = _parse_layout(
            buf, size, kind, n_arrays, fid_len, payload_len, max_size, source
        )
        if len(_LAYOUT_CACHE) > 256:
            _LAYOUT_CACHE.clear()
        _LAYOUT_CACHE[lkey] = (bytes(buf[HEADER_SIZE:pos]), frame_id, descs, pos)
    end = pos + payload_len
    if end > size:
        raise ProtocolError(source, f"truncated payload: {size - pos} of {payload_len} bytes")
    signed = bool(flags & FLAG_SIGNED)
    if end != size and not signed:
        raise ProtocolError(source, f"{size - end} trailing bytes after the payload")
    arrays: dict[Role, NDArray[Any]] = {}
    for dt, shape, role_code, count in descs:
        arr = np.frombuffer(buf, dtype=dt, count=count, offset=pos).reshape(shape)
        arrays[_ROLE_BY_CODE[role_code]] = arr.copy() if copy else arr
        pos += count * dt.itemsize
    trailer = bytes(buf[end:]) if signed else b""
    signed_part = bytes(buf[:end]) if signed else b""
    return Message(kind, arrays, stamp, frame_id, seq, flags, trailer, signed_part)


# -- typed helpers -------------------------------------------------------------------------------
def _text(s: str) -> NDArray[np.uint8]:
    return np.frombuffer(s.encode("utf-8"), dtype=np.uint8)


def encode_depth_frame(frame: DepthFrame, out: bytearray | None = None) -> bytearray:
    k = frame.intrinsics
    arrays: dict[Role, NDArray[Any]] = {
        Role.DEPTH: frame.depth,
        Role.INTRINSICS: np.array([k.fx, k.fy, k.cx, k.cy, *k.distortion], dtype=np.float64),
    }
    if frame.amplitude is not None:
        arrays[Role.AMPLITUDE] = frame.amplitude
    if frame.color is not None:
        arrays[Role.COLOR] = frame.color
    return encode(
        Kind.DEPTH_FRAME,
        arrays,
        stamp=frame.timestamp,
        frame_id=frame.frame_id,
        sequence=frame.sequence,
        out=out,
    )


_INTRINSICS_CACHE: dict[tuple[bytes, tuple[int, ...]], CameraIntrinsics] = {}


def decode_depth_frame(msg: Message, source: str = "wire") -> DepthFrame:
    if msg.kind != Kind.DEPTH_FRAME:
        raise ProtocolError(source, f"expected a depth frame, got {msg.kind.name}")
    depth = msg.arrays[Role.DEPTH]
    k = msg.arrays[Role.INTRINSICS]
    if k.shape[0] < 4:
        raise ProtocolError(source, "intrinsics need fx, fy, cx, cy")
    try:
        key = (k.tobytes(), depth.shape)
        intr = _INTRINSICS_CACHE.get(key)
        if intr is None:
            intr = CameraIntrinsics(
                float(k[0]),
                float(k[1]),
                float(k[2]),
                float(k[3]),
                int(depth.shape[1]),
                int(depth.shape[0]),
                tuple(float(d) for d in k[4:]),
            )
            if len(_INTRINSICS_CACHE) > 16:
                _INTRINSICS_CACHE.clear()
            _INTRINSICS_CACHE[key] = intr
        return DepthFrame(
            depth,
            intr,
            msg.stamp,
            msg.frame_id,
            msg.sequence,
            msg.arrays.get(Role.AMPLITUDE),
            msg.arrays.get(Role.COLOR),
        )
    except ValueError as exc:  # ValidationError is a ValueError
        raise ProtocolError(source, f"invalid depth frame: {exc}") from None


def encode_joint_state(state: JointState, sequence: int = 0) -> bytearray:
    arrays: dict[Role, NDArray[Any]] = {Role.POSITION: state.position, Role.VELOCITY: state.velocity}
    if state.effort is not None:
        arrays[Role.EFFORT] = state.effort
    if state.names:
        arrays[Role.NAMES] = _text("\n".join(state.names))
    return encode(Kind.JOINT_STATE, arrays, stamp=state.timestamp, sequence=sequence)


def decode_joint_state(msg: Message, source: str = "wire") -> JointState:
    if msg.kind != Kind.JOINT_STATE:
        raise ProtocolError(source, f"expected a joint state, got {msg.kind.name}")
    names_arr = msg.arrays.get(Role.NAMES)
    try:
        names = tuple(names_arr.tobytes().decode("utf-8").split("\n")) if names_arr is not None else ()
        return JointState(
            msg.arrays[Role.POSITION],
            msg.arrays[Role.VELOCITY],
            msg.stamp,
            msg.arrays.get(Role.EFFORT),
            names,
        )
    except (ValueError, UnicodeDecodeError) as exc:
        raise ProtocolError(source, f"invalid joint state: {exc}") from None


def encode_odometry(odo: WheelOdometry, sequence: int = 0) -> bytearray:
    arrays: dict[Role, NDArray[Any]] = {
        Role.TICKS: np.array(odo.ticks, dtype=np.int64),
        Role.VALUES: np.array([odo.x, odo.y, odo.yaw, odo.v, odo.omega], dtype=np.float64),
    }
    if odo.extra:
        arrays[Role.EXTRA_NAMES] = _text("\n".join(odo.extra))
        arrays[Role.EXTRA_VALUES] = np.array(list(odo.extra.values()), dtype=np.float64)
    return encode(Kind.ODOMETRY, arrays, stamp=odo.timestamp, sequence=sequence)


def decode_odometry(msg: Message, source: str = "wire") -> WheelOdometry:
    if msg.kind != Kind.ODOMETRY:
        raise ProtocolError(source, f"expected odometry, got {msg.kind.name}")
    ticks, values = msg.arrays[Role.TICKS], msg.arrays[Role.VALUES]
    if ticks.shape != (2,) or values.shape != (5,):
        raise ProtocolError(source, "odometry needs 2 ticks and 5 values")
    extra: dict[str, float] = {}
    if Role.EXTRA_NAMES in msg.arrays:
        names = msg.arrays[Role.EXTRA_NAMES].tobytes().decode("utf-8", errors="replace").split("\n")
        vals = msg.arrays.get(Role.EXTRA_VALUES, np.zeros(0))
        if len(names) != vals.shape[0]:
            raise ProtocolError(source, "odometry extra names and values differ in length")
        extra = {n: float(v) for n, v in zip(names, vals, strict=True)}
    try:
        return WheelOdometry(
            (int(ticks[0]), int(ticks[1])),
            *(float(v) for v in values),
            msg.stamp,
            extra,  # type: ignore[arg-type]
        )
    except ValueError as exc:
        raise ProtocolError(source, f"invalid odometry: {exc}") from None


def encode_imu_samples(samples: list[ImuSample], sequence: int = 0) -> bytearray:
    n = len(samples)
    gyro = np.array([s.angular_velocity for s in samples], dtype=np.float64).reshape(n, 3)
    acc = np.array([s.linear_acceleration for s in samples], dtype=np.float64).reshape(n, 3)
    times = np.array([s.timestamp for s in samples], dtype=np.float64)
    arrays: dict[Role, NDArray[Any]] = {
        Role.ANGULAR_VELOCITY: gyro,
        Role.LINEAR_ACCELERATION: acc,
        Role.TIMES: times,
    }
    if any(s.orientation_xyzw is not None for s in samples):
        arrays[Role.ORIENTATION] = np.array(
            [s.orientation_xyzw if s.orientation_xyzw is not None else [np.nan] * 4 for s in samples],
            dtype=np.float64,
        ).reshape(n, 4)
    frame_id = samples[0].frame_id if samples else "imu"
    return encode(
        Kind.IMU_SAMPLES, arrays, stamp=float(times[-1]) if n else 0.0, frame_id=frame_id, sequence=sequence
    )


def decode_imu_samples(msg: Message, source: str = "wire") -> list[ImuSample]:
    if msg.kind != Kind.IMU_SAMPLES:
        raise ProtocolError(source, f"expected IMU samples, got {msg.kind.name}")
    gyro, acc, times = (msg.arrays[r] for r in (Role.ANGULAR_VELOCITY, Role.LINEAR_ACCELERATION, Role.TIMES))
    quat = msg.arrays.get(Role.ORIENTATION)
    n = times.shape[0]
    if gyro.shape != (n, 3) or acc.shape != (n, 3) or (quat is not None and quat.shape != (n, 4)):
        raise ProtocolError(source, "IMU sample arrays differ in length")
    out = []
    try:
        for i in range(n):
            q = None if quat is None or not np.all(np.isfinite(quat[i])) else quat[i]
            out.append(ImuSample(gyro[i], acc[i], float(times[i]), q, msg.frame_id))
    except ValueError as exc:
        raise ProtocolError(source, f"invalid IMU sample: {exc}") from None
    return out


def encode_json(value: Any, *, stamp: float = 0.0, sequence: int = 0) -> bytearray:
    """A JSON document (query replies, status) inside the versioned header."""
    return encode(
        Kind.JSON,
        {Role.TEXT: _text(json.dumps(value, allow_nan=False, default=_json_default))},
        stamp=stamp,
        sequence=sequence,
    )


#: Deepest nesting of arrays and objects a JSON document may have (replies, status, references).
MAX_JSON_DEPTH = 64
_JSON_NESTING = re.compile(r'"(?:[^"\\]|\\.)*"|[\[\]{}]')


def check_json_depth(text: str, source: str = "wire", limit: int = MAX_JSON_DEPTH) -> None:
    """ProtocolError when ``text`` nests arrays or objects deeper than ``limit`` (brackets inside
    strings do not count): checked before parsing, so no document can exhaust the parser's stack."""
    depth = 0
    for token in _JSON_NESTING.finditer(text):
        c = token.group()
        if c in "[{":
            depth += 1
            if depth > limit:
                raise ProtocolError(source, f"JSON nested deeper than {limit} levels")
        elif c in "]}":
            depth -= 1


def decode_json(msg: Message, source: str = "wire") -> Any:
    if msg.kind != Kind.JSON:
        raise ProtocolError(source, f"expected JSON, got {msg.kind.name}")
    text = msg.text()
    check_json_depth(text, source)
    try:
        return json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise ProtocolError(source, f"invalid JSON: {exc}") from None


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def finite_or_none(x: float) -> float | None:
    """JSON has no NaN: send None instead."""
    return float(x) if math.isfinite(x) else None


def command(
    kind: Kind,
    *,
    velocity: Any = None,
    position: Any = None,
    speed: Any = None,
    text: str | None = None,
    stamp: float = 0.0,
    sequence: int = 0,
    flags: int = 0,
) -> bytearray:
    """Encode a device command."""
    arrays: dict[Role, NDArray[Any]] = {}
    if velocity is not None:
        arrays[Role.VELOCITY] = np.asarray(velocity, dtype=np.float64)
    if position is not None:
        arrays[Role.POSITION] = np.asarray(position, dtype=np.float64)
    if speed is not None:
        arrays[Role.SPEED] = np.asarray(speed, dtype=np.float64)
    if text is not None:
        arrays[Role.TEXT] = _text(text)
    return encode(kind, arrays, stamp=stamp, sequence=sequence, flags=flags)
