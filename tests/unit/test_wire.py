"""The Zenoh wire format, command signatures and the Zenoh configuration built from a rig."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from depthservo.hal.config import TransportConfig
from depthservo.hal.errors import ConfigError, ProtocolError
from depthservo.hal.transport import wire
from depthservo.hal.transport.security import AccessDenied, Signer, Verifier, read_dictionary
from depthservo.hal.transport.session import DeviceKeys, command_access, zenoh_access_control, zenoh_config
from depthservo.hal.transport.wire import Kind, Role
from depthservo.hal.types import CameraIntrinsics, DepthFrame, ImuSample, JointState, WheelOdometry

INTR = CameraIntrinsics(52.5, 52.0, 31.5, 23.5, 64, 48, (0.01, -0.002))


def _frame(**kw: object) -> DepthFrame:
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.5, 4.0, INTR.shape).astype(np.float32)
    depth[0, :5] = 0.0
    return DepthFrame(depth, INTR, 12.5, "kinect_depth", 42, **kw)  # type: ignore[arg-type]


def test_depth_frame_round_trip_keeps_every_field() -> None:
    amp = np.linspace(0, 1, INTR.width * INTR.height, dtype=np.float32).reshape(INTR.shape)
    color = np.zeros((*INTR.shape, 3), dtype=np.uint8)
    color[..., 1] = 200
    frame = _frame(amplitude=amp, color=color)
    data = bytes(wire.encode_depth_frame(frame))
    assert data[:2] == b"DZ" and data[2] == wire.WIRE_VERSION
    out = wire.decode_depth_frame(wire.decode(data, copy=True))
    np.testing.assert_array_equal(out.depth, frame.depth)
    np.testing.assert_array_equal(out.amplitude, amp)
    np.testing.assert_array_equal(out.color, color)
    assert out.intrinsics == INTR
    assert (out.timestamp, out.frame_id, out.sequence) == (12.5, "kinect_depth", 42)
    out.depth[0, 0] = 1.0  # copy=True gives writable arrays
    ro = wire.decode_depth_frame(wire.decode(data))
    assert not ro.depth.flags.writeable


def test_arrays_are_raw_little_endian_after_the_header() -> None:
    qd = np.array([0.1, -0.2, 0.3])
    data = bytes(wire.command(Kind.JOINT_VELOCITY, velocity=qd, sequence=7, stamp=1.5))
    magic, version, kind, flags, n, fid_len, seq, stamp, payload_len, _ = wire.HEADER.unpack_from(data)
    assert (magic, version, kind, flags, n, fid_len, seq, stamp) == (
        b"DZ",
        1,
        Kind.JOINT_VELOCITY,
        0,
        1,
        0,
        7,
        1.5,
    )
    assert payload_len == 24
    assert data[-24:] == struct.pack("<3d", *qd)
    big_endian = wire.command(Kind.JOINT_VELOCITY, velocity=qd.astype(">f8"))
    np.testing.assert_array_equal(wire.decode(bytes(big_endian)).arrays[Role.VELOCITY], qd)


def test_state_messages_round_trip() -> None:
    js = JointState(np.array([0.1, 0.2]), np.array([-1.0, 1.0]), 3.0, np.array([0.5, 0.6]), ("pan", "tilt"))
    back = wire.decode_joint_state(wire.decode(bytes(wire.encode_joint_state(js, 9))))
    np.testing.assert_array_equal(back.position, js.position)
    np.testing.assert_array_equal(back.effort, js.effort)
    assert back.names == ("pan", "tilt") and back.timestamp == 3.0
    odo = WheelOdometry((10, -20), 1.0, 2.0, 0.3, 0.4, 0.05, 7.0, {"gyro_z": 0.01})
    assert wire.decode_odometry(wire.decode(bytes(wire.encode_odometry(odo)))) == odo
    samples = [
        ImuSample(np.array([0.0, 0.1, 0.2]), np.array([0.0, 0.0, 9.81]), 1.0),
        ImuSample(
            np.array([0.3, 0.1, 0.2]), np.array([0.0, 0.1, 9.81]), 1.01, np.array([0.0, 0.0, 0.0, 1.0])
        ),
    ]
    back_s = wire.decode_imu_samples(wire.decode(bytes(wire.encode_imu_samples(samples))))
    assert back_s[0].orientation_xyzw is None
    np.testing.assert_array_equal(back_s[1].orientation_xyzw, [0, 0, 0, 1])
    np.testing.assert_array_equal(back_s[1].angular_velocity, samples[1].angular_velocity)
    assert wire.decode_json(wire.decode(bytes(wire.encode_json({"a": [1, 2], "b": None})))) == {
        "a": [1, 2],
        "b": None,
    }


def test_every_truncation_is_a_protocol_error() -> None:
    data = bytes(wire.encode_depth_frame(_frame()))
    for cut in [0, 1, 5, 31, 32, 37, 40, 60, len(data) // 2, len(data) - 1]:
        with pytest.raises(ProtocolError):
            wire.decode(data[:cut])
    with pytest.raises(ProtocolError, match="trailing"):
        wire.decode(data + b"\0")


def test_unknown_version_oversize_and_wrong_kinds_are_refused() -> None:
    data = bytearray(wire.command(Kind.STOP))
    data[2] = 2
    with pytest.raises(ProtocolError, match="unknown header version 2"):
        wire.decode(bytes(data))
    big = bytes(wire.encode_depth_frame(_frame()))
    with pytest.raises(ProtocolError, match="oversize"):
        wire.decode(big, max_size=4096)
    with pytest.raises(ProtocolError, match="unexpected message kind"):
        wire.decode(big, kinds=wire.COMMAND_KINDS)
    with pytest.raises(ProtocolError, match="bad magic"):
        wire.decode(b"\x80\x04" + bytes(40))  # e.g. a pickle
    # a declared shape larger than the data, and an array in the wrong dtype for its role
    msg = bytearray(wire.command(Kind.JOINT_VELOCITY, velocity=np.zeros(6)))
    struct.pack_into("<I", msg, wire.HEADER_SIZE + 4, 10**6)
    with pytest.raises(ProtocolError):
        wire.decode(bytes(msg))
    wrong = wire.encode(Kind.JOINT_VELOCITY, {Role.VELOCITY: np.zeros(6, dtype=np.float32)})
    with pytest.raises(ProtocolError, match="VELOCITY"):
        wire.decode(bytes(wrong))
    with pytest.raises(ProtocolError, match="lacks VELOCITY"):
        wire.decode(bytes(wire.encode(Kind.JOINT_VELOCITY, {})))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200), st.integers(0, 60))
def test_random_bytes_never_raise_anything_but_protocol_errors(noise: bytes, keep: int) -> None:
    valid = bytes(wire.command(Kind.POSITION, position=[0.1, 0.2], speed=[1.0, 1.0]))
    for data in (noise, valid[:keep] + noise, b"DZ\x01" + noise):
        try:
            msg = wire.decode(data, max_size=wire.COMMAND_MAX_SIZE)
        except ProtocolError:
            continue
        assert msg.kind in Kind


def test_signed_commands_verify_and_replays_are_refused() -> None:
    users = {"controller": "c-secret", "intruder": "i-secret"}
    verifier = Verifier(users, ["controller"], max_age_s=5.0)
    signer = Signer("controller", "c-secret")
    key = "rig/arm/cmd/joint_velocity"
    cmd = wire.command(Kind.JOINT_VELOCITY, velocity=np.zeros(6), sequence=1)
    signed = bytes(signer.sign(cmd, key, verifier.epoch))  # for this run of the device
    msg = wire.decode(signed, max_size=wire.COMMAND_MAX_SIZE)
    assert verifier.verify(msg, key) == "controller"
    with pytest.raises(AccessDenied, match="replayed"):
        verifier.verify(msg, key)
    with pytest.raises(AccessDenied, match="bad signature"):  # replayed onto another device
        verifier.verify(wire.decode(signed), "rig/other_arm/cmd/joint_velocity")
    forged = bytearray(signed)
    forged[-30] ^= 0x01  # flip a bit of the payload
    with pytest.raises(AccessDenied):
        verifier.verify(wire.decode(bytes(forged)), key)
    intruder = Signer("intruder", "i-secret")
    stop = "rig/arm/cmd/stop"
    m2 = wire.decode(bytes(intruder.sign(wire.command(Kind.STOP, sequence=1), stop, verifier.epoch)))
    with pytest.raises(AccessDenied, match="may not command"):
        verifier.verify(m2, "rig/arm/cmd/stop")
    liar = Signer("controller", "guessed")
    m3 = wire.decode(bytes(liar.sign(wire.command(Kind.STOP, sequence=1), stop, verifier.epoch)))
    with pytest.raises(AccessDenied, match="bad signature"):
        verifier.verify(m3, "rig/arm/cmd/stop")
    with pytest.raises(AccessDenied, match="unsigned"):
        verifier.verify(wire.decode(bytes(wire.command(Kind.STOP))), "rig/arm/cmd/stop")


def test_zenoh_config_from_a_rig_transport(tmp_path: object) -> None:
    from pathlib import Path

    d = Path(str(tmp_path)) / "users.txt"
    d.write_text("# users\ncontroller:cpw\ndevice:dpw\nviewer:vpw\n")
    assert read_dictionary(d) == {"controller": "cpw", "device": "dpw", "viewer": "vpw"}
    tr = TransportConfig(
        type="zenoh",
        namespace="lab/rig1",
        listen=["tcp/127.0.0.1:7447"],
        auth={"user": "device", "password": "dpw", "dictionary_file": str(d)},
        tls={
            "root_ca_certificate": "ca.pem",
            "listen_certificate": "dev.pem",
            "listen_private_key": "dev.key",
        },
        access_control={"command_publishers": ["controller"], "device_publishers": ["device"]},
    )
    cfg = zenoh_config(tr)
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(cfg.get_json("transport/auth/usrpwd/user")) == "device"
    assert json.loads(cfg.get_json("transport/link/tls/root_ca_certificate")) == "ca.pem"
    acl = json.loads(cfg.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "allow"
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["depthservo-deny-commands"]["key_exprs"] == ["lab/rig1/**/cmd/**"]
    assert all(r["permission"] == "deny" and r["flows"] == ["ingress"] for r in rules.values())
    # only the device server may publish device data, answer device queries, declare its token
    assert "lab/rig1/*/joint_state" in rules["depthservo-deny-device-data"]["key_exprs"]
    assert "lab/rig1/*/depth" in rules["depthservo-deny-device-data"]["key_exprs"]
    answers = rules["depthservo-deny-device-answers"]
    assert {"reply", "declare_queryable", "liveliness_token"} == set(answers["messages"])
    assert "lab/rig1/*/health" in answers["key_exprs"] and "lab/rig1/*/alive" in answers["key_exprs"]
    assert rules["depthservo-deny-controller-data"]["key_exprs"] == ["lab/rig1/ctl/**"]
    subjects = {x["id"]: x["usernames"] for x in acl["subjects"]}
    assert subjects["depthservo-not-commanders"] == ["device", "viewer"]  # everyone but the controller
    assert subjects["depthservo-not-devices"] == ["controller", "viewer"]  # everyone but the device
    assert command_access(tr) is not None
    raw = TransportConfig(access_control={"default_permission": "deny", "rules": []})
    assert zenoh_access_control(raw) == {"enabled": True, "default_permission": "deny", "rules": []}
    with pytest.raises(ConfigError, match="command_publishers"):
        command_access(TransportConfig(access_control={"command_publisher": ["x"]}))
    peer = zenoh_config(TransportConfig(connect=["tcp/127.0.0.1:7447"]))
    assert json.loads(peer.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]


def test_key_layout_rejects_wildcards() -> None:
    k = DeviceKeys("lab/rig1", "arm")
    assert k.cmd("joint_velocity") == "lab/rig1/arm/cmd/joint_velocity"
    assert k.state("joint_state") == "lab/rig1/arm/joint_state"
    for bad in ("a*", "a/b", "", "$x", "ctl"):
        with pytest.raises(ConfigError):
            DeviceKeys("lab", bad)
    with pytest.raises(ConfigError):
        DeviceKeys("lab/**", "arm")
