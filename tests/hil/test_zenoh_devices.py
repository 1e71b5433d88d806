"""Devices served by another process over Zenoh: the proxies behave like local devices, and bad
payloads are rejected, counted and logged while the device stays still."""

from __future__ import annotations

import itertools
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from depthservo.hal.config import TransportConfig, load_rig
from depthservo.hal.errors import DeviceTimeout, EStopActive
from depthservo.hal.interfaces import Arm, DepthCamera
from depthservo.hal.rig import Rig, build_rig
from depthservo.hal.transport import wire
from depthservo.hal.transport.proxy import RemoteArm, RemoteDepthCamera
from depthservo.hal.transport.session import DeviceKeys, open_session
from depthservo.hal.transport.wire import Kind
from depthservo.hal.types import Frame, Twist
from tests.hil import zenoh_fakes as zf
from tests.hil.timing import own_time_rate

pytestmark = [pytest.mark.hil, pytest.mark.timeout(60)]
NS = "hil_dev"


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    d = tmp_path_factory.mktemp("zenoh_devices")
    port = zf.free_port()
    cfg = zf.served_config(d / "served.yaml", NS, port)
    log = d / "server.log"
    proc = zf.spawn("serve", str(cfg), log_path=log)
    try:
        yield {"port": port, "dir": d, "log": log, "proc": proc}
    finally:
        zf.kill(proc)


def _remote(served: dict[str, Any], name: str = "remote.yaml") -> Rig:
    path = zf.remote_config(served["dir"] / name, NS, served["port"])
    return build_rig(load_rig(path), source=str(path))


def _watch_joint_states(session: zenoh.Session, key: str) -> tuple[list[tuple[float, np.ndarray]], Any]:
    seen: list[tuple[float, np.ndarray]] = []

    def on_state(sample: zenoh.Sample) -> None:
        js = wire.decode_joint_state(wire.decode(sample.payload.to_bytes()))
        seen.append((time.monotonic(), js.velocity.copy()))

    return seen, session.declare_subscriber(key, on_state)


def test_remote_camera_and_arm_behave_like_local_devices(served: dict[str, Any]) -> None:
    rig = _remote(served)
    try:
        rig.activate()
        cam, arm = rig["camera"], rig["arm"]
        assert isinstance(cam, RemoteDepthCamera) and isinstance(cam, DepthCamera)
        assert isinstance(arm, RemoteArm) and isinstance(arm, Arm)
        # the description: intrinsics and rate of the fake camera, the Viper 650 model and limits
        assert cam.intrinsics.shape == (24, 32) and cam.intrinsics.fx == pytest.approx(28.8)
        assert cam.rate_hz == 30.0
        assert arm.model.name == "viper650" and arm.model.dof == 6
        local = zf.FakeArm("local", zf.SimClock())
        np.testing.assert_allclose(arm.limits.qd_max, local.limits.qd_max)
        np.testing.assert_allclose(arm.model.forward(local.q), local.model.forward(local.q))
        # each read returns a newer frame, stamped later in the device's clock (the frame rate is
        # a benchmark figure: depthservo bench transport)
        first = cam.read(timeout=1.0)
        frames = [cam.read(timeout=1.0) for _ in range(9)]
        seqs = [f.sequence for f in frames]
        assert seqs == sorted(seqs) and seqs[0] > first.sequence and len(set(seqs)) == 9
        stamps = [first.timestamp] + [f.timestamp for f in frames]
        assert all(b > a for a, b in itertools.pairwise(stamps))
        np.testing.assert_allclose(first.depth, 1.0)
        # set_twist resolves the twist locally through the remote model, exactly as a local arm
        e_T_c = np.eye(4)
        e_T_c[:3, 3] = [0.0, 0.0, 0.05]
        arm.set_camera_mount(e_T_c)
        local.set_camera_mount(e_T_c)
        local.activate()
        local.q = arm.joint_state().position.copy()
        twist = Twist(np.array([0.0, 0.01, 0.02, 0.0, 0.0, 0.05]), Frame.CAMERA)
        np.testing.assert_allclose(arm.set_twist(twist), local.set_twist(twist), atol=1e-12)
        arm.stop()
        # joint 1 velocity commands move the served arm at 0.25 rad/s (in the device's own clock:
        # the joint states' stamps), and the camera sees it
        q0 = arm.joint_state().position[0]
        times, q1 = [], []
        for _ in range(20):
            arm.set_joint_velocity([0.25, 0, 0, 0, 0, 0])
            cam.read(timeout=1.0)
            js = arm.joint_state()
            if js.velocity[0] > 0.0:
                times.append(js.timestamp)
                q1.append(js.position[0])
        arm.stop()
        assert own_time_rate(times, q1, 0.02) == pytest.approx(0.25, rel=0.1)
        assert zf.wait_for(lambda: arm.joint_state().velocity[0] == 0.0, 1.0)
        moved = arm.joint_state().position[0] - q0
        assert moved > 0.05
        assert zf.wait_for(
            lambda: abs(float(np.mean(cam.read(timeout=1.0).depth)) - (1.0 + 0.5 * moved)) < 0.01, 1.0
        )
        health = arm.remote_health()
        assert health["state"] == "active" and health["counters"].get("bad_commands", 0) == 0
        # an e-stop latches on the served device too, until reset
        arm.estop("hil test")
        assert zf.wait_for(lambda: arm.remote_health()["estop"] == "hil test", 1.0)
        with pytest.raises(EStopActive):
            arm.set_joint_velocity([0.1, 0, 0, 0, 0, 0])
        arm.reset_estop()
        assert zf.wait_for(lambda: arm.remote_health()["estop"] is None, 1.0)
        moving = zf.commanding(arm, [0.1, 0, 0, 0, 0, 0], lambda: arm.joint_state().velocity[0] > 0.05)
        assert zf.wait_for(moving, 1.0)
        arm.stop()
    finally:
        rig.close()


def test_malformed_payloads_are_rejected_counted_and_logged(served: dict[str, Any]) -> None:
    rig = _remote(served, "remote_bad.yaml")
    session = open_session(TransportConfig(connect=[zf.endpoint(served["port"])]))
    try:
        rig.activate()
        arm = rig["arm"]
        assert isinstance(arm, RemoteArm)
        arm.stop()
        before = arm.remote_health()["counters"]
        keys = DeviceKeys(NS, "arm")
        seen, sub = _watch_joint_states(session, keys.state("joint_state"))
        good = bytes(wire.command(Kind.JOINT_VELOCITY, velocity=[0.5, 0, 0, 0, 0, 0]))
        future = bytearray(good)
        future[2] = 9  # unknown header version
        wrong_dof = bytes(wire.command(Kind.JOINT_VELOCITY, velocity=[0.5, 0.0]))
        nan = bytes(wire.command(Kind.JOINT_VELOCITY, velocity=[np.nan, 0, 0, 0, 0, 0]))
        bad = {
            "garbage": b"\x00\x13\x37 not a message",
            "pickle": b"\x80\x04\x95\x10\x00\x00\x00\x00\x00\x00\x00]\x94.",
            "truncated": good[:-8],
            "oversize": good + bytes(20_000),
            "future_version": bytes(future),
            "wrong_key": good,  # a velocity command on the stop key
        }
        vel_key = keys.cmd("joint_velocity")
        for name, payload in bad.items():
            session.put(keys.cmd("stop") if name == "wrong_key" else vel_key, payload)
        for payload in (wrong_dof, nan):  # well-formed, refused by the interface (held still)
            session.put(vel_key, payload)
        # a lifecycle query that does not name the key exactly is refused too
        replies = list(
            session.get(
                f"{NS}/arm/cmd/*",
                payload=bytes(
                    wire.encode(Kind.LIFECYCLE, {wire.Role.TEXT: np.frombuffer(b"deactivate", np.uint8)})
                ),
                timeout=1.0,
            )
        )
        assert replies and all(r.err is not None for r in replies)

        def counted() -> bool:
            c = arm.remote_health()["counters"]
            return c.get("bad_commands", 0) - before.get("bad_commands", 0) >= len(bad) + 1

        assert zf.wait_for(counted, 3.0, 0.05)
        after = arm.remote_health()
        c = after["counters"]
        assert c.get("bad_commands", 0) - before.get("bad_commands", 0) == len(bad) + 1
        assert c.get("rejected_commands", 0) - before.get("rejected_commands", 0) == 2
        assert after["state"] == "active"
        assert zf.wait_for(lambda: len(seen) > 10, 1.0)  # a few more states
        assert all(np.all(v == 0.0) for _, v in seen), "the arm moved"
        log = Path(served["log"]).read_text()
        for text in (
            "bad commands rejected",
            "unknown header version 9",
            "oversize payload",
            "truncated payload",
            f"expected {NS}/arm/cmd/joint_velocity",
            "contains NaN",
        ):
            assert text in log, f"not logged: {text}"
        sub.undeclare()
        # the device still takes good commands afterwards
        moving = zf.commanding(arm, [0.2, 0, 0, 0, 0, 0], lambda: arm.joint_state().velocity[0] > 0.1)
        assert zf.wait_for(moving, 1.0)
        arm.stop()
    finally:
        session.close()
        rig.close()


def test_a_proxy_times_out_cleanly_when_no_device_is_served(tmp_path: Path) -> None:
    path = zf.remote_config(tmp_path / "nobody.yaml", "hil_nobody", zf.free_port())
    cfg = load_rig(path)
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout, match="no device at hil_nobody/arm"):
        build_rig(
            cfg.model_copy(
                update={
                    "devices": {
                        "arm": cfg.devices["arm"].model_copy(update={"params": {"connect_timeout_s": 0.3}})
                    }
                }
            )
        )
    assert time.monotonic() - t0 < 30.0  # it does not hang (the 0.3 s is the proxy's rule)


def test_frames_flow_with_no_loss_in_the_quick_transport_benchmark() -> None:
    from depthservo.tools.bench.transport import run

    result = run(quick=True)
    assert result["lost"] == 0 and result["raw_lost"] == 0
    assert result["frames"] == 45 + 500
    assert result["publisher_exit_code"] == 0
    # latency and frame rate are the benchmark's figures, not checked here (machines differ)
    assert float(result["median_latency_ms"]) > 0.0 and float(result["max_fps"]) > 0.0


def test_the_example_split_rigs_agree() -> None:
    root = Path(__file__).resolve().parents[2] / "configs"
    served = load_rig(root / "viper650_kinect_dense_served.yaml")
    remote = load_rig(root / "viper650_kinect_dense_remote.yaml")
    assert served.transport.namespace == remote.transport.namespace
    port = served.transport.listen[0].rsplit(":", 1)[-1]
    assert any(ep.endswith(f":{port}") for ep in remote.transport.connect)
    assert set(served.devices) == set(remote.devices)
    for name, dev in remote.devices.items():
        assert dev.backend == f"zenoh.{dev.kind}" and served.devices[name].kind == dev.kind
    # the hand-eye transform the arm proxy learns from the mount is the served one
    assert remote.devices["camera"].mount == served.devices["camera"].mount
