"""Xsens MTi driver against a simulated MTi on a real pseudo-terminal pair (os.openpty): the driver
opens the slave side with pyserial as it would a USB serial adapter. Real bytes and real time;
every wait has a generous deadline."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from depthservo.hal.config import parse_rig
from depthservo.hal.drivers import xsens_protocol as xp
from depthservo.hal.drivers.xsens import XsensMti
from depthservo.hal.errors import DeviceTimeout
from depthservo.hal.interfaces import LifecycleState
from depthservo.hal.rig import build_rig
from depthservo.sim_backends.peers.xsens_peer import PtyXsensRunner, XsensPeer, rotating

pytest.importorskip("serial")
pytestmark = pytest.mark.hil


def _wait(pred: Any, timeout: float, period: float = 0.005) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(period)
    return bool(pred())


@pytest.fixture
def unit() -> Iterator[tuple[XsensMti, XsensPeer, PtyXsensRunner]]:
    peer = XsensPeer(rotating(0.5), gyro_bias=(0.001, -0.002, 0.003))
    runner = PtyXsensRunner(peer).start()
    imu = XsensMti("imu", XsensMti.Params(port=runner.port, data_timeout_s=0.3))
    imu.connect()
    imu.activate()
    yield imu, peer, runner
    imu.close()
    runner.stop()


def test_configures_the_unit_and_streams_samples(unit: Any) -> None:
    imu, peer, _ = unit
    assert peer.rate_hz == 100 and (xp.ID_RATE_OF_TURN, 100) in peer.outputs and peer.measuring
    samples: list[Any] = []
    assert _wait(lambda: samples.extend(imu.read()) or len(samples) >= 50, 5.0)
    s = samples[-1]
    assert s.angular_velocity == pytest.approx([0.001, -0.002, 0.503], abs=1e-6)
    assert s.linear_acceleration[2] == pytest.approx(9.80665, abs=1e-5)
    assert s.orientation_xyzw is not None and abs(np.linalg.norm(s.orientation_xyzw) - 1) < 1e-6
    dts = np.diff([x.timestamp for x in samples])
    assert np.allclose(dts, 0.01, atol=1e-6)  # the unit's own 10 kHz clock spaces the samples
    yaw = 2 * math.atan2(s.orientation_xyzw[2], s.orientation_xyzw[3])
    assert abs(math.remainder(yaw, 2 * math.pi)) <= math.pi
    imu.deactivate()
    assert _wait(lambda: not peer.measuring, 2.0)


def test_malformed_frames_are_counted_and_dropped(unit: Any) -> None:
    imu, _, runner = unit
    good = xp.sample_message(xp.MtSample((0.0, 0.0, 0.0), (0.0, 0.0, 9.8), None, 1, 5))
    bad_checksum = good[:-1] + bytes([(good[-1] + 1) & 0xFF])
    truncated_item = xp.encode(xp.MID_MTDATA2, b"\x80\x20\x0c\x00\x00")
    nan_rate = xp.sample_message(xp.MtSample((float("nan"), 0.0, 0.0), (0.0, 0.0, 9.8)))
    runner.write_raw(b"\x00\x13garbage" + bad_checksum + truncated_item + nan_rate)
    assert _wait(lambda: imu.counters.get("bad_frames", 0) >= 3, 3.0)
    imu.read()
    assert imu.state == LifecycleState.ACTIVE
    assert _wait(lambda: len(imu.read()) > 0, 2.0)  # the stream goes on


def test_silent_unit_is_a_typed_timeout_within_100ms() -> None:
    runner = PtyXsensRunner(XsensPeer()).start()
    imu = XsensMti("imu", XsensMti.Params(port=runner.port))  # 50 ms
    try:
        imu.connect()
        imu.activate()
        assert _wait(lambda: len(imu.read()) > 0, 3.0)
        t_mute = time.monotonic()
        runner.mute()
        assert _wait(lambda: imu.health().state == LifecycleState.ERROR, 2.0, 0.001)
        # declared within 100 ms of the last packet, by the driver's own clock (see test_kurt2)
        assert imu.silence_detected_after_s is not None and imu.silence_detected_after_s < 0.1
        assert time.monotonic() - t_mute < 1.0
        assert "silent" in (imu.health().last_error or "")
        with pytest.raises(DeviceTimeout):
            imu.read()
        runner.mute(False)
        imu.recover()
        imu.activate()
        assert _wait(lambda: len(imu.read()) > 0, 3.0)
    finally:
        imu.close()
        runner.stop()


def test_no_unit_on_the_port_is_a_typed_timeout() -> None:
    runner = PtyXsensRunner(XsensPeer())  # nobody serves the line
    try:
        imu = XsensMti("imu", XsensMti.Params(port=runner.port, reply_timeout_s=0.2))
        with pytest.raises(DeviceTimeout, match="acknowledgement"):
            imu.connect()
        imu.close()
    finally:
        runner.stop()


def test_built_from_a_rig_file() -> None:
    with PtyXsensRunner(XsensPeer()) as runner:
        rig = build_rig(
            parse_rig(
                {
                    "name": "mti",
                    "clock": {"type": "wall"},
                    "devices": {
                        "imu": {"kind": "imu", "backend": "xsens.mti", "params": {"port": runner.port}}
                    },
                }
            )
        )
        with rig:
            assert isinstance(rig["imu"], XsensMti)
            assert _wait(lambda: len(rig["imu"].read()) > 0, 3.0)
