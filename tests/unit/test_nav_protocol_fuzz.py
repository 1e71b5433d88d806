"""Robust parsing of the KURT2 CAN and Xsens Xbus protocols: random and mutated input into every
decoder, the stream parser and the peers. The contract (as for the other protocols): a decoder
returns a value or raises ProtocolError; a stream parser and a peer count and drop, never raise;
valid messages round-trip. Lockstep, no bus, no port."""

from __future__ import annotations

import contextlib
import math
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from depthservo.hal.drivers import kurt2_protocol as kp
from depthservo.hal.drivers import xsens_protocol as xp
from depthservo.hal.drivers.can_common import CanFrame
from depthservo.hal.errors import ProtocolError
from depthservo.sim_backends.peers.kurt2_peer import Kurt2Peer
from depthservo.sim_backends.peers.xsens_peer import XsensPeer

FUZZ = settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
BATCH = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
kurt_frames = st.builds(
    CanFrame,
    st.sampled_from([kp.ID_CONTROL, kp.ID_ENCODER, kp.ID_GYRO, kp.ID_INFO, 0x7FF]),
    st.binary(max_size=8),
)
KURT_DECODERS = (kp.decode_control, kp.decode_encoders, kp.decode_gyro, kp.decode_info)


@FUZZ
@given(kurt_frames)
def test_kurt2_decoders_raise_only_protocol_errors(frame: CanFrame) -> None:
    for decode in KURT_DECODERS:
        with contextlib.suppress(ProtocolError):
            decode(frame)


@BATCH
@given(st.lists(kurt_frames, max_size=30))
def test_kurt2_peer_counts_and_drops(frames: list[CanFrame]) -> None:
    peer = Kurt2Peer()
    t = 0.0
    for f in frames:
        t += 0.003
        assert peer.handle(f, t) == []
        out = peer.advance_to(t)
        assert all(isinstance(o, CanFrame) for o in out)
    assert all(math.isfinite(v) for v in peer.pose)


@FUZZ
@given(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(-5.0, 5.0))
def test_kurt2_speed_round_trip(vl: float, vr: float, omega: float) -> None:
    cmd = kp.decode_control(kp.encode_speed(vl, vr, omega))
    assert isinstance(cmd, kp.SpeedCommand)
    assert cmd.left_cm_s == round(vl * 100) and cmd.right_cm_s == round(vr * 100)
    assert cmd.omega == pytest.approx(omega, abs=math.pi / 100 + 1e-9)


@FUZZ
@given(st.integers(-32768, 32767), st.integers(-32768, 32767), st.floats(-6.0, 6.0))
def test_kurt2_sensor_round_trips(left: int, right: int, angle: float) -> None:
    assert kp.decode_encoders(kp.encode_encoders(left, right)) == (left, right)
    assert kp.decode_gyro(kp.encode_gyro(angle)).angle_rad == pytest.approx(angle, abs=1e-6)
    stop = kp.decode_control(kp.encode_hard_stop())
    assert isinstance(stop, kp.RawCommand) and stop.stop


def _valid_xbus() -> list[bytes]:
    return [
        xp.encode(xp.MID_GOTO_CONFIG),
        xp.encode(
            xp.MID_SET_OUTPUT_CONFIGURATION, xp.encode_output_configuration([(xp.ID_RATE_OF_TURN, 100)])
        ),
        xp.sample_message(xp.MtSample((0.1, -0.2, 0.3), (0.0, 0.0, 9.8), (1.0, 0.0, 0.0, 0.0), 7, 1234)),
        xp.encode(0x99, bytes(300)),  # extended length
    ]


@FUZZ
@given(st.binary(max_size=400))
def test_xbus_stream_parser_never_raises(data: bytes) -> None:
    parser = xp.XbusParser()
    for msg in parser.feed(data):
        assert 0 <= msg.mid <= 0xFF
    with contextlib.suppress(ProtocolError):
        xp.decode(data)


@FUZZ
@given(st.sampled_from(_valid_xbus()), st.integers(0, 400), st.integers(0, 255), st.binary(max_size=20))
def test_xbus_mutated_messages(raw: bytes, pos: int, value: int, junk: bytes) -> None:
    mutated = bytearray(raw)
    mutated[pos % len(mutated)] = value
    parser = xp.XbusParser()
    messages = parser.feed(junk + bytes(mutated) + raw)  # a good copy after the damage
    assert xp.decode(raw) in messages or parser.pending  # resynchronised on the intact copy
    for msg in messages:
        if msg.mid == xp.MID_MTDATA2:
            with contextlib.suppress(ProtocolError):
                xp.parse_sample(msg.data)


@FUZZ
@given(st.binary(max_size=60))
def test_mtdata2_parser_raises_only_protocol_errors(data: bytes) -> None:
    try:
        s = xp.parse_sample(data)
    except ProtocolError:
        return
    for v in (s.rate_of_turn, s.acceleration, s.quaternion_wxyz):
        assert v is None or all(math.isfinite(x) for x in v)


@BATCH
@given(st.lists(st.tuples(st.integers(0, 255), st.binary(max_size=24)), max_size=20))
def test_xsens_peer_answers_anything(messages: list[tuple[int, bytes]]) -> None:
    peer = XsensPeer()
    t = 0.0
    for mid, data in messages:
        t += 0.01
        for reply in peer.handle(xp.Message(mid, data), t) + peer.advance_to(t):
            assert xp.decode(reply).mid in range(256)


def test_xbus_checksum_and_lengths() -> None:
    raw = xp.encode(xp.MID_GOTO_MEASUREMENT)
    assert raw == bytes([0xFA, 0xFF, 0x10, 0x00, 0xF1])  # 0xFF + 0x10 + 0x00 + 0xF1 = 0x200
    big = xp.encode(0x36, bytes(300))
    assert big[3] == 0xFF and struct.unpack(">H", big[4:6])[0] == 300 and xp.decode(big).data == bytes(300)
    with pytest.raises(ProtocolError):
        xp.decode(raw[:-1] + b"\x00")
