"""KURT2 CAN driver against a simulated KURT2 on a python-can virtual bus (real bytes, real threads,
real time; every wait has a generous deadline)."""

from __future__ import annotations

import math
import time
import uuid
from collections.abc import Iterator
from typing import Any

import pytest

from depthservo.hal.config import parse_rig
from depthservo.hal.drivers import kurt2_protocol as kp
from depthservo.hal.drivers.can_common import CanFrame, message_from_frame, open_bus, shutdown_bus
from depthservo.hal.drivers.kurt2 import Kurt2Base
from depthservo.hal.errors import CommandRejected, DeviceTimeout
from depthservo.hal.interfaces import LifecycleState
from depthservo.hal.rig import build_rig
from depthservo.sim_backends.peers.can_runner import CanPeerRunner
from depthservo.sim_backends.peers.kurt2_peer import Kurt2Peer

pytestmark = pytest.mark.hil


def _channel() -> str:
    return f"kurt-{uuid.uuid4().hex[:10]}"


def _wait(pred: Any, timeout: float, period: float = 0.005) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(period)
    return bool(pred())


@pytest.fixture
def setup() -> Iterator[tuple[Kurt2Base, Kurt2Peer, CanPeerRunner]]:
    channel = _channel()
    peer = Kurt2Peer()
    runner = CanPeerRunner(peer, "virtual", channel, tick_s=0.002, name="kurt2-peer").start()
    base = Kurt2Base(
        "base",
        Kurt2Base.Params(interface="virtual", channel=channel, encoder_timeout_s=0.3),
        watchdog_timeout=0.3,
    )
    base.connect()
    base.activate()
    yield base, peer, runner
    base.close()
    runner.stop()


def test_drives_and_integrates_the_odometry(setup: Any) -> None:
    base, peer, _ = setup
    t_end = time.monotonic() + 1.0
    while time.monotonic() < t_end:
        base.set_velocity(0.3, 0.2)
        time.sleep(0.02)
    base.stop()
    assert _wait(lambda: abs(peer.speed).max() < 1e-3, 2.0)
    time.sleep(0.05)
    odo = base.odometry()
    x, y, yaw = peer.pose
    # the odometry integrates the peer's tick deltas: equal to its motion within a tick's rounding
    assert odo.x == pytest.approx(x, abs=2e-3) and odo.y == pytest.approx(y, abs=2e-3)
    assert odo.yaw == pytest.approx(yaw, abs=2e-3)
    assert 0.15 < math.hypot(x, y) < 0.4  # about 1 s at 0.3 m/s (a loaded machine may cut it short)
    assert peer.counters["speed_commands"] > 20 and base.counters.get("bad_frames", 0) == 0
    assert base.gyro is not None and base.gyro.angle_rad == pytest.approx(yaw, abs=1e-3)


def test_watchdog_stops_the_base_when_commands_stop(setup: Any) -> None:
    base, peer, _ = setup
    base.set_velocity(0.4, 0.0)
    assert _wait(lambda: peer.speed.min() > 0.2, 2.0)
    # no more set_velocity: the interface watchdog (0.3 s) stops the base, which sends hard stops
    assert _wait(lambda: abs(peer.target).max() == 0.0, 3.0)
    assert base.counters["watchdog_stops"] >= 1
    assert peer.counters["stops"] > 0


def test_limits_and_nan_are_refused_at_the_interface(setup: Any) -> None:
    base, peer, _ = setup
    sent = base.set_velocity(3.0, 0.0)  # above max_linear 1.0: scaled, and ramped (1 m/s^2) from rest
    assert 0.0 < sent[0] < 1.0
    # repeated, the command ramps up to the speed limit and no further
    assert _wait(lambda: base.set_velocity(3.0, 0.0)[0] == pytest.approx(1.0), 5.0)
    with pytest.raises(CommandRejected):
        base.set_velocity(float("nan"), 0.0)
    assert _wait(lambda: abs(peer.target).max() == 0.0, 2.0)  # a rejected command stops


def test_malformed_frames_are_counted_and_dropped(setup: Any) -> None:
    base, peer, runner = setup
    bus = open_bus("virtual", runner.channel)
    try:
        for frame in (
            CanFrame(kp.ID_ENCODER, b"\x01"),
            CanFrame(kp.ID_GYRO, b"\x00" * 3),
            CanFrame(kp.ID_INFO, b"\x00"),
            CanFrame(kp.ID_CONTROL, b"\x00\x07" + b"\x00" * 6),
        ):
            bus.send(message_from_frame(frame))
        assert _wait(lambda: base.counters.get("bad_frames", 0) >= 3, 2.0)
        assert _wait(lambda: peer.counters.get("bad_frames", 0) >= 1, 2.0)
        assert base.state == LifecycleState.ACTIVE
        base.odometry()
    finally:
        shutdown_bus(bus)


def test_silent_base_is_a_typed_timeout_within_100ms() -> None:
    channel = _channel()
    runner = CanPeerRunner(Kurt2Peer(), "virtual", channel, tick_s=0.002).start()
    base = Kurt2Base("base", Kurt2Base.Params(interface="virtual", channel=channel))  # 50 ms
    try:
        base.connect()
        base.activate()
        base.odometry()
        t_mute = time.monotonic()
        runner.mute()
        assert _wait(lambda: base.health().state == LifecycleState.ERROR, 2.0, 0.001)
        # the driver declared the silence within 100 ms of the last frame (its own clock: this test's
        # thread may be scheduled late on a loaded machine, so its wall time is only a loose check)
        assert base.silence_detected_after_s is not None and base.silence_detected_after_s < 0.1
        assert time.monotonic() - t_mute < 1.0
        assert isinstance(base.fault, DeviceTimeout) and "silent" in (base.health().last_error or "")
        with pytest.raises(DeviceTimeout):
            base.odometry()
        runner.mute(False)
        base.recover()
        base.activate()
        assert _wait(lambda: base.odometry() is not None, 1.0)
    finally:
        base.close()
        runner.stop()


def test_connect_without_a_base_is_a_typed_timeout() -> None:
    base = Kurt2Base("base", Kurt2Base.Params(interface="virtual", channel=_channel(), connect_timeout_s=0.2))
    with pytest.raises(DeviceTimeout, match="no encoder frames"):
        base.connect()
    base.close()


def test_built_from_a_rig_file() -> None:
    channel = _channel()
    runner = CanPeerRunner(Kurt2Peer(), "virtual", channel).start()
    try:
        rig = build_rig(
            parse_rig(
                {
                    "name": "kurt2_can",
                    "clock": {"type": "wall"},
                    "devices": {
                        "base": {
                            "kind": "wheeled_base",
                            "backend": "kurt2.can",
                            "params": {"interface": "virtual", "channel": channel},
                            "watchdog_timeout_s": 0.2,
                        }
                    },
                }
            )
        )
        with rig:
            assert isinstance(rig["base"], Kurt2Base) and rig["base"].watchdog.timeout == 0.2
            rig["base"].odometry()
    finally:
        runner.stop()
