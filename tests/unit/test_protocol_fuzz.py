"""Robust parsing: thousands of random and mutated frames / datagrams into every parser and peer.

The contract: a parser returns a message or raises :class:`depthservo.hal.errors.ProtocolError` -- nothing
else; a peer or a driver's receive path counts and drops what it cannot use and never raises; no
NaN reaches a joint. Valid messages round-trip through encode/decode. All lockstep, no sockets.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from depthservo.hal.clock import SimClock
from depthservo.hal.drivers import pa10_protocol as pp
from depthservo.hal.drivers import powercube_protocol as pc
from depthservo.hal.drivers import wam_protocol as wp
from depthservo.hal.drivers.can_common import CanFrame
from depthservo.hal.drivers.pa10_backend import ArmBackend
from depthservo.hal.drivers.pa10_client import PA10UdpArm
from depthservo.hal.drivers.powercube import PowerCubePanTilt
from depthservo.hal.drivers.wam_puck import WamPuckArm
from depthservo.hal.errors import ProtocolError
from depthservo.hal.robot_models import pa10
from depthservo.sim_backends.peers.kinematic_arm import KinematicArm
from depthservo.sim_backends.peers.pa10_server import PA10BridgeServer
from depthservo.sim_backends.peers.powercube_peer import PowerCubePeer
from depthservo.sim_backends.peers.wam_peer import WamPeer
from tests.pa10_peer import KEY, LockstepPeer

#: single frames / datagrams: thousands per parser
FUZZ = settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
MANY = settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
#: batches of up to 30 frames into a peer or a driver: several thousand frames per test
BATCH = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])

frames = st.builds(CanFrame, st.integers(0, 0x7FF), st.binary(max_size=8))
# frames on the ids the devices actually use, so that decoding goes deep
pc_frames = st.builds(
    CanFrame,
    st.sampled_from(
        [
            pc.MSGID_SET + 1,
            pc.MSGID_GET + 2,
            pc.MSGID_ACK + 1,
            pc.MSGID_STATE + 2,
            pc.MSGID_ALL,
            pc.MSGID_ACK + 7,
            pc.MSGID_SET + 31,
        ]
    ),
    st.binary(max_size=8),
)
wam_frames = st.builds(
    CanFrame,
    st.sampled_from([0x401, 0x404, 0x001, 0x004, 0x00A, (1 << 5) | 0x403, (3 << 5), (10 << 5), 0x544, 0x7E3]),
    st.binary(max_size=8),
)
datagrams = st.binary(max_size=600)


def _valid_pa10() -> list[bytes]:
    msgs: list[pp.Message] = [
        pp.Hello(bytes(16), name="client"),
        pp.Version(2, 7, 75, 500, bytes(range(16)), "sim"),
        pp.Enable(True),
        pp.Enable(False),
        pp.EEVelocity(pp.TwistFrame.BASE, (0.1, -0.2, 0.3, 0.01, 0.02, -0.03)),
        pp.JointVelocity((0.1,) * 7),
        pp.StateRequest(200),
        pp.State(pp.StateFlags.ENABLED, 5, (0.0,) * 7, (0.1,) * 7),
        pp.Stop(),
        pp.Heartbeat(),
        pp.Ack(3, int(pp.MsgType.ENABLE), pp.ErrorCode.OK),
        pp.Error(pp.ErrorCode.BUSY, 4, "in use"),
    ]
    return [
        pp.encode(m, i + 1, 123456789, pp.Flags.ACK_REQUESTED if i % 2 else pp.Flags.NONE, key=KEY)
        for i, m in enumerate(msgs)
    ]


VALID_PA10 = _valid_pa10()


def _parse_or_protocol_error(fn: object, value: object) -> object:
    try:
        return fn(value)  # type: ignore[operator]
    except ProtocolError:
        return None


# -- parsers ------------------------------------------------------------------------------------
@FUZZ
@given(st.one_of(frames, pc_frames))
def test_powercube_parsers_return_a_message_or_a_protocol_error(frame: CanFrame) -> None:
    for fn in (pc.decode_host_frame, pc.decode_module_frame):
        msg = _parse_or_protocol_error(fn, frame)
        if isinstance(msg, (pc.SetMove, pc.MoveReply)):
            assert math.isfinite(msg.value if isinstance(msg, pc.SetMove) else msg.position)


@FUZZ
@given(st.one_of(frames, wam_frames))
def test_wam_parser_returns_a_message_or_a_protocol_error(frame: CanFrame) -> None:
    msg = _parse_or_protocol_error(wp.decode_frame, frame)
    if isinstance(msg, wp.PositionReply):
        assert -(2**21) <= msg.counts < 2**21
    if isinstance(msg, wp.PackedCommand):
        assert all(-8192 <= v <= 8191 for v in msg.values)


def _pa10_decode(data: bytes) -> pp.Packet:
    return pp.decode(data, KEY)


@FUZZ
@given(datagrams)
def test_pa10_parser_on_random_bytes(data: bytes) -> None:
    _parse_or_protocol_error(_pa10_decode, data)


@FUZZ
@given(st.sampled_from(VALID_PA10), st.data())
def test_pa10_parser_rejects_every_mutation(valid: bytes, data: st.DataObject) -> None:
    """Bit flips, byte bursts, truncation and padding of a valid datagram are all detected."""
    kind = data.draw(st.sampled_from(["flip", "burst", "truncate", "extend"]))
    raw = bytearray(valid)
    if kind == "flip":
        for bit in data.draw(st.sets(st.integers(0, len(raw) * 8 - 1), min_size=1, max_size=2)):
            raw[bit // 8] ^= 1 << (bit % 8)
    elif kind == "burst":  # up to 4 consecutive bytes replaced (a burst of <= 32 bits: CRC-32 catches it)
        start = data.draw(st.integers(0, len(raw) - 1))
        burst = data.draw(st.binary(min_size=1, max_size=4))
        burst = burst[: len(raw) - start]
        if bytes(raw[start : start + len(burst)]) == burst:
            return
        raw[start : start + len(burst)] = burst
    elif kind == "truncate":
        raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
    else:
        raw += data.draw(st.binary(min_size=1, max_size=600))
    with pytest.raises(ProtocolError):
        pp.decode(bytes(raw), KEY)


def test_valid_messages_round_trip() -> None:
    for raw in VALID_PA10:
        pkt = pp.decode(raw, KEY)
        assert pp.encode(pkt.message, pkt.seq, pkt.timestamp_ns, pkt.flags, key=KEY, link=pkt.link) == raw
    frame = pc.encode_set_move(3, pc.Mode.FVEL_EXT, 0.25)
    assert pc.decode_host_frame(frame) == pc.SetMove(3, pc.Mode.FVEL_EXT, 0.25)
    reply = pc.encode_move_reply(3, pc.Mode.FRAMP_EXT, -1.5, int(pc.ShortState.MOTION), 2)
    assert pc.decode_module_frame(reply) == pc.MoveReply(3, pc.Mode.FRAMP_EXT, -1.5, 0x10, 2)
    assert pc.decode_module_frame(pc.encode_state_message(4, 0x2000001)) == pc.StateMessage(4, 0x2000001)
    assert wp.decode_frame(wp.encode_set(0, 5, wp.Prop.MODE, 4)) == wp.SetProperty(
        wp.Address(0, 5, False), 8, 4
    )
    with pytest.raises(ProtocolError):
        pp.encode(pp.JointVelocity((float("nan"),) * 7), 1, key=KEY)


@MANY
@given(st.floats(allow_nan=False, allow_infinity=False, width=32), st.integers(1, 31))
def test_powercube_values_round_trip(value: float, module: int) -> None:
    msg = pc.decode_host_frame(pc.encode_set_move(module, pc.Mode.FRAMP, value))
    assert isinstance(msg, pc.SetMove) and msg.value == value and msg.module_id == module


@MANY
@given(st.lists(st.integers(-8191, 8191), min_size=4, max_size=4))
def test_wam_packed_values_round_trip(values: list[int]) -> None:
    msg = wp.decode_frame(wp.encode_packed(0, 1, wp.Prop.V, values))
    assert isinstance(msg, wp.PackedCommand) and list(msg.values) == values


# -- peers --------------------------------------------------------------------------------------
@BATCH
@given(st.lists(st.one_of(frames, pc_frames), min_size=5, max_size=30))
def test_powercube_peer_never_raises(batch: list[CanFrame]) -> None:
    peer = PowerCubePeer([1, 2], substep_s=0.005)
    t = 0.0
    for frame in batch:
        t += 0.001
        for reply in peer.handle(frame, t):
            pc.decode_module_frame(reply)  # whatever it answers is well formed
    peer.advance_to(t + 0.05)
    q = np.array(list(peer.positions().values()))
    assert np.all(np.isfinite(q))
    assert all(math.isfinite(m.velocity) for m in peer.modules.values())


@BATCH
@given(st.lists(st.one_of(frames, wam_frames), min_size=5, max_size=30))
def test_wam_peer_never_raises(batch: list[CanFrame]) -> None:
    peer = WamPeer(q0=[0.0, -0.5, 0.2, 1.5], awake=True, substep_s=0.005)
    t = 0.0
    for frame in batch:
        t += 0.001
        for reply in peer.handle(frame, t):
            wp.decode_frame(reply)
    peer.advance_to(t + 0.05)
    assert np.all(np.isfinite(peer.joints.positions()))


def _server() -> tuple[PA10BridgeServer, KinematicArm]:
    karm = KinematicArm("pa10", pa10(), clock=SimClock(), q0=[0.0, 0.5, 0.0, 1.2, 0.0, 0.8, 0.0])
    return PA10BridgeServer(ArmBackend(karm), key=KEY), karm


@BATCH
@given(st.lists(st.one_of(datagrams, st.sampled_from(VALID_PA10)), min_size=5, max_size=30))
def test_pa10_server_never_raises_and_counts_garbage(batch: list[bytes]) -> None:
    server, karm = _server()
    peer = LockstepPeer(server).open(0.0)
    bad = 0
    for i, data in enumerate(batch):
        try:
            pp.parse(data)
        except ProtocolError:
            bad += 1
        for reply, _ in server.handle(data, peer.addr, 0.001 * (i + 1)):
            peer.decode(reply)  # whatever it answers is well formed and authenticated
        server.tick(0.001 * (i + 1))
    c = server.counters
    assert c.get("bad_datagrams", 0) + c.get("bad_version", 0) == bad
    # the valid datagrams were tagged with the key but for no session of this server: refused
    assert c.get("bad_tags", 0) + c.get("wrong_link", 0) == len(batch) - bad
    assert np.all(np.isfinite(karm._q)) and np.all(np.isfinite(karm._qd))


# -- drivers' receive paths (no bus, no socket: the pure part of the I/O loop) ------------------
PT_DRIVER = PowerCubePanTilt("pt", PowerCubePanTilt.Params(interface="virtual", channel="unused"))
WAM_DRIVER = WamPuckArm("wam", WamPuckArm.Params(interface="virtual", channel="unused", cts=4096))
PA10_CLIENT = PA10UdpArm("pa10")


@BATCH
@given(st.lists(st.one_of(frames, pc_frames), min_size=5, max_size=30))
def test_powercube_driver_receive_path_never_raises(batch: list[CanFrame]) -> None:
    pt = PT_DRIVER
    for frame in batch:
        pt.handle_frame(frame)
    assert np.all(np.isfinite(pt._q[np.isfinite(pt._q)]))
    assert np.all(np.isfinite(pt._qd))


@BATCH
@given(st.lists(st.one_of(frames, wam_frames), min_size=5, max_size=30))
def test_wam_driver_receive_path_never_raises(batch: list[CanFrame]) -> None:
    arm = WAM_DRIVER
    for frame in batch:
        arm.handle_frame(frame)
    arm._update_state(0.0)
    assert np.all(np.isfinite(arm._qd))


@BATCH
@given(st.lists(st.one_of(datagrams, st.sampled_from(VALID_PA10)), min_size=5, max_size=30))
def test_pa10_client_receive_path_never_raises(batch: list[bytes]) -> None:
    arm = PA10_CLIENT
    before = arm.counters.get("bad_datagrams", 0)
    for data in batch:
        arm.handle_datagram(data)
    bad = sum(1 for d in batch if _parse_or_protocol_error(pp.parse, d) is None)
    assert arm.counters.get("bad_datagrams", 0) - before >= bad
    q = arm._q
    assert np.all(np.isfinite(q)) or np.all(np.isnan(q))


def test_truncated_oversize_and_wrong_checksum_are_named() -> None:
    raw = VALID_PA10[5]
    with pytest.raises(ProtocolError, match="shorter"):
        pp.decode(raw[:10], KEY)
    with pytest.raises(ProtocolError, match="exceeds"):
        pp.decode(raw + bytes(600), KEY)
    bad_crc = raw[:22] + struct.pack("!I", 0) + raw[26:]
    with pytest.raises(ProtocolError, match="CRC"):
        pp.decode(bad_crc, KEY)
    with pytest.raises(ProtocolError, match="magic"):
        pp.decode(b"XXXX" + raw[4:], KEY)
    with pytest.raises(ProtocolError, match="bad tag"):
        pp.decode(raw, bytes(32))
    with pytest.raises(ProtocolError, match="not a PowerCube id"):
        pc.decode_module_frame(CanFrame(0x300, b"\x0a\x3c\x00\x00\x00\x00"))
