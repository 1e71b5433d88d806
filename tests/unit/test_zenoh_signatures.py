"""Zenoh-side authentication without Zenoh: signatures and epochs, published-data checks, the
per-sender command queues of a device server under a flood, bounded JSON nesting. Deterministic
(no sockets, no threads that matter, simulated time)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from depthservo.hal.clock import SimClock
from depthservo.hal.config import TransportConfig
from depthservo.hal.errors import ConfigError, ProtocolError
from depthservo.hal.robot_models import MODELS
from depthservo.hal.transport import wire
from depthservo.hal.transport.security import (
    NO_EPOCH,
    AccessDenied,
    NodeSecurity,
    PublishedCheck,
    Signer,
    Verifier,
    WrongEpoch,
    epoch_of,
)
from depthservo.hal.transport.server import DeviceServer
from depthservo.hal.transport.session import DeviceKeys, node_security
from depthservo.hal.transport.wire import Kind
from tests.unit.core_fakes import IntegratingArm

USERS = {"controller": "c-pw", "device": "d-pw", "viewer": "v-pw", "intruder": "i-pw"}
KEY = "rig/arm/cmd/joint_velocity"


def test_a_command_signed_before_a_restart_is_refused_after_it() -> None:
    first_run = Verifier(USERS, ["controller"])
    restarted = Verifier(USERS, ["controller"])  # the same device, started again: a new epoch
    assert first_run.epoch != restarted.epoch
    signer = Signer("controller", "c-pw")
    captured = bytes(signer.sign(wire.command(Kind.STOP), KEY, first_run.epoch))
    assert first_run.verify(wire.decode(captured), KEY) == "controller"
    with pytest.raises(WrongEpoch, match="another run"):
        restarted.verify(wire.decode(captured), KEY)
    # unbound (receiver epoch zero) commands are refused too: a sender must sign for the run
    with pytest.raises(WrongEpoch):
        restarted.verify(wire.decode(bytes(signer.sign(wire.command(Kind.STOP), KEY))), KEY)
    # signed for the new run: accepted
    fresh = bytes(signer.sign(wire.command(Kind.STOP), KEY, restarted.epoch))
    assert restarted.verify(wire.decode(fresh), KEY) == "controller"


def test_published_samples_are_checked_for_their_server_and_run() -> None:
    device = Signer("device", "d-pw")
    check = PublishedCheck(USERS, ["device"])
    key = "rig/arm/joint_state"
    state = bytes(wire.encode_joint_state(_state([0.1] * 6), 1))
    att = device.attachment(state, key)
    sig = check.sample(state, att, key, "proxy", device.epoch)
    assert sig.user == "device" and sig.epoch == device.epoch
    with pytest.raises(AccessDenied, match="replayed"):
        check.sample(state, att, key, "proxy", device.epoch)  # the same sample again
    forged = bytes(wire.encode_joint_state(_state([1.0] * 6), 2))
    with pytest.raises(AccessDenied, match="unsigned"):
        check.sample(forged, None, key, "proxy", device.epoch)
    with pytest.raises(AccessDenied, match="bad signature"):  # a genuine trailer on other data
        check.sample(forged, device.attachment(state, key), key, "proxy", device.epoch)
    viewer = Signer("viewer", "v-pw")
    with pytest.raises(AccessDenied, match="'viewer' may not publish"):
        check.sample(forged, viewer.attachment(forged, key), key, "proxy", device.epoch)
    with pytest.raises(AccessDenied, match="bad signature"):  # signed for another key (device)
        check.sample(state, device.attachment(state, "rig/other/joint_state"), key, "proxy", device.epoch)
    impostor = Signer("device", "d-pw")  # a second (or old) server of the same user
    with pytest.raises(WrongEpoch, match="another server run"):
        check.sample(state, impostor.attachment(state, key), key, "proxy", device.epoch)
    # a frame: signed where it lies (bytearray, memoryview), checked on the received bytes
    frame = wire.encode(Kind.JSON, {wire.Role.TEXT: np.zeros(300_000, np.uint8)})
    att = device.attachment(memoryview(frame), "rig/cam/depth")
    check.sample(bytes(frame), att, "rig/cam/depth", "proxy", device.epoch)


def test_signed_replies_and_the_epoch_they_announce() -> None:
    device = Signer("device", "d-pw")
    check = PublishedCheck(USERS, ["device"])
    key = "rig/arm/info"
    reply = wire.decode(bytes(device.sign(wire.encode_json({"epoch": device.epoch.hex()}), key)))
    assert check.reply(reply, key, "proxy", None).epoch == device.epoch
    assert epoch_of(wire.decode_json(reply)) == device.epoch
    assert epoch_of({"epoch": "zz"}) == NO_EPOCH and epoch_of({}) == NO_EPOCH and epoch_of(3) == NO_EPOCH
    with pytest.raises(AccessDenied, match="unsigned reply"):
        check.reply(wire.decode(bytes(wire.encode_json({"ok": True}))), key, "proxy", None)


def test_node_security_from_the_rig_transport(tmp_path: Path) -> None:
    users = tmp_path / "users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    access = {"command_publishers": ["controller"], "device_publishers": ["device"]}
    sec = node_security(
        TransportConfig(
            auth={"user": "device", "password": "d-pw", "dictionary_file": str(users)}, access_control=access
        )
    )
    assert sec.signer is not None and sec.signer.epoch == sec.epoch == sec.commands.epoch  # type: ignore[union-attr]
    assert sec.devices is not None and sec.devices.allowed == {"device"}
    assert sec.controllers is not None and sec.controllers.allowed == {"controller"}
    assert node_security(TransportConfig()).commands is None
    with pytest.raises(ConfigError, match="dictionary"):
        node_security(TransportConfig(auth={"user": "x", "password": "y"}, access_control=access))
    with pytest.raises(ConfigError, match="device_publishers"):
        node_security(TransportConfig(access_control={"command_publishers": ["controller"]}))


def test_a_flood_from_one_publisher_cannot_starve_the_controller() -> None:
    """20,000 junk commands (unsigned, badly signed, signed by a user who may not command, replays,
    random bytes) between the controller's: every one of the controller's is applied, none of the
    junk, nothing of the controller's dropped, and all the junk is counted."""
    clock = SimClock()
    arm = IntegratingArm("arm", MODELS["viper650"](), clock, watchdog_timeout=10.0)
    arm.connect()
    arm.activate()
    verifier = Verifier(USERS, ["controller"], max_age_s=3600.0)
    security = NodeSecurity(verifier.epoch, None, verifier)
    server = DeviceServer(None, DeviceKeys("rig", "arm"), arm, security=security)  # type: ignore[arg-type]
    controller, intruder = Signer("controller", "c-pw"), Signer("intruder", "i-pw")
    liar = Signer("controller", "a guess")
    zero = np.zeros(6)

    def cmd(signer: Signer | None, v: np.ndarray) -> bytes:
        msg = wire.command(Kind.JOINT_VELOCITY, velocity=v, stamp=time.time())
        return bytes(signer.sign(msg, KEY, verifier.epoch)) if signer is not None else bytes(msg)

    replayed = cmd(controller, zero)
    junk = [
        cmd(None, np.full(6, 0.5)),
        cmd(intruder, np.full(6, 0.5)),
        cmd(liar, np.full(6, 0.5)),
        bytes(np.random.default_rng(0).integers(0, 256, 200, dtype=np.uint8)),
        bytes(wire.command(Kind.JOINT_VELOCITY, velocity=np.full(6, 0.5)))[:-3],
        replayed,
    ]
    server._on_command(_Sample(KEY, replayed))  # once genuine
    real_sent = 1
    for i in range(20_000):
        server._on_command(_Sample(KEY, junk[i % len(junk)]))
        if i % 100 == 99:
            server._on_command(_Sample(KEY, cmd(controller, zero)))
            real_sent += 1
        if i % 2000 == 1999:  # the server loop's ticks: far fewer than the flood's samples
            server.handle_commands()
            clock.advance(0.005)
    server.handle_commands()
    c = arm.health().counters
    assert c["remote_commands"] == real_sent == len(arm.writes)  # all the controller's, and only them
    assert all(np.all(w == 0.0) for w in arm.writes)  # the junk's 0.5 rad/s never reached the arm
    assert c.get("dropped_commands", 0) == 0
    assert c["unauthorized_commands"] + c["bad_commands"] == 20_000
    assert c["bad_commands"] == sum(1 for i in range(20_000) if i % len(junk) in (3, 4))  # undecodable


def test_one_senders_flood_costs_only_that_sender() -> None:
    """A command publisher that floods (a runaway controller) loses its own oldest commands; a
    second allowed sender's are all applied."""
    clock = SimClock()
    arm = IntegratingArm("arm", MODELS["viper650"](), clock, watchdog_timeout=10.0)
    arm.connect()
    arm.activate()
    verifier = Verifier(USERS, ["controller", "device"], max_age_s=3600.0)
    server = DeviceServer(None, DeviceKeys("rig", "arm"), arm, verifier=verifier)  # type: ignore[arg-type]
    runaway, other = Signer("controller", "c-pw"), Signer("device", "d-pw")
    stop = "rig/arm/cmd/stop"
    for i in range(1000):
        server._on_command(_Sample(stop, bytes(runaway.sign(wire.command(Kind.STOP), stop, verifier.epoch))))
        if i % 100 == 0:
            msg = wire.command(Kind.JOINT_VELOCITY, velocity=np.zeros(6), stamp=time.time())
            server._on_command(_Sample(KEY, bytes(other.sign(msg, KEY, verifier.epoch))))
    server.handle_commands()
    c = arm.health().counters
    assert c["dropped_commands"] == 1000 - 64  # the runaway's, beyond its newest 64: none of the other's
    assert c["remote_commands"] == len(arm.writes) == 10 + 64


def test_json_nesting_is_bounded_with_the_typed_error() -> None:
    for doc in ("[" * 100_000 + "]" * 100_000, '{"a":' * 5000 + "1" + "}" * 5000, "[" * 65 + "]" * 65):
        with pytest.raises(ProtocolError, match="nested deeper than 64"):
            wire.decode_json(_json_message(doc))
    brackets_in_strings = {"a": [1, {"b": "[" * 100}], "c": "\\"}
    assert wire.decode_json(_json_message(json.dumps(brackets_in_strings))) == brackets_in_strings
    wire.check_json_depth("[" * 64 + "]" * 64)
    # a megabyte of an unterminated string of brackets and escapes: refused, quickly
    t0 = time.perf_counter()
    with pytest.raises(ProtocolError):
        wire.decode_json(_json_message('"' + "[\\" * 500_000))
    assert time.perf_counter() - t0 < 30.0  # a bound against a hang, not a speed figure


def _json_message(text: str) -> wire.Message:
    raw = np.frombuffer(text.encode(), np.uint8)
    return wire.decode(bytes(wire.encode(Kind.JSON, {wire.Role.TEXT: raw})))


class _Sample:
    """What the command callback reads of a Zenoh sample."""

    def __init__(self, key: str, payload: bytes, key_expr: str | None = None) -> None:
        self.key_expr = key_expr or key
        self.payload = _Payload(payload)


class _Payload:
    def __init__(self, data: bytes) -> None:
        self._data = data

    def __len__(self) -> int:
        return len(self._data)

    def to_bytes(self) -> bytes:
        return self._data


def _state(q: list[float]) -> Any:
    from depthservo.hal.types import JointState

    return JointState(np.array(q), np.zeros(len(q)), 0.0)
