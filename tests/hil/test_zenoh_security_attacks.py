"""The attacks on the Zenoh transport of issue 15, replayed over real Zenoh: each must fail.

Users (a Zenoh usrpwd dictionary): ``device`` (the server), ``controller`` (may command) and
``viewer`` (may connect and watch, may not command nor publish device data). The device server is
``depthservo serve`` in a child process with the fake rig of :mod:`tests.hil.zenoh_fakes`; the
controller's proxies run in this process, in the documented mesh (the controller listens too, and
the viewer connects to both). Waits are on conditions with generous deadlines; nothing is timed.
"""

from __future__ import annotations

import json
import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from depthservo.controllers.service import ControllerClient, ControllerService, StepReport
from depthservo.hal.config import TransportConfig, load_rig
from depthservo.hal.errors import DepthServoError, ProtocolError
from depthservo.hal.rig import build_rig
from depthservo.hal.transport import wire
from depthservo.hal.transport.proxy import RemoteParams
from depthservo.hal.transport.security import Signer
from depthservo.hal.transport.session import DeviceKeys, open_session
from depthservo.hal.transport.wire import Kind
from depthservo.hal.types import CameraIntrinsics, DepthFrame, JointState
from tests.hil import zenoh_fakes as zf

pytestmark = [pytest.mark.hil, pytest.mark.timeout(180)]
PASSWORDS = {"device": "dev-pw", "controller": "ctl-pw", "viewer": "view-pw"}
FORGED_Q = np.full(6, 1.0)


def _users(tmp: Path) -> Path:
    path = tmp / "users.txt"
    path.write_text("".join(f"{u}:{p}\n" for u, p in PASSWORDS.items()))
    return path


def _access(zenoh_rules: bool, max_age_s: float = 5.0) -> dict[str, Any]:
    return {
        "command_publishers": ["controller"],
        "device_publishers": ["device"],
        "zenoh_rules": zenoh_rules,
        "max_command_age_s": max_age_s,
    }


def _served(tmp: Path, ns: str, port: int, zenoh_rules: bool, max_age_s: float = 5.0) -> Path:
    transport = {
        "auth": {"user": "device", "password": PASSWORDS["device"], "dictionary_file": str(_users(tmp))},
        "access_control": _access(zenoh_rules, max_age_s),
    }
    return zf.served_config(tmp / f"served_{ns}.yaml", ns, port, transport=transport)


def _controller_rig(
    tmp: Path, ns: str, port: int, ctl_port: int, zenoh_rules: bool, max_age_s: float = 5.0
) -> Any:
    transport = {
        "auth": {
            "user": "controller",
            "password": PASSWORDS["controller"],
            "dictionary_file": str(_users(tmp)),
        },
        "access_control": _access(zenoh_rules, max_age_s),
    }
    path = zf.remote_config(
        tmp / f"controller_{ns}.yaml", ns, port, transport=transport, listen_port=ctl_port
    )
    return build_rig(load_rig(path), source=str(path))


def _viewer(*ports: int) -> zenoh.Session:
    auth = {"user": "viewer", "password": PASSWORDS["viewer"]}
    return open_session(TransportConfig(connect=[zf.endpoint(p) for p in ports], auth=auth))


def _health(session: zenoh.Session, ns: str) -> dict[str, Any]:
    for reply in session.get(DeviceKeys(ns, "arm").query("health"), timeout=5.0):
        if reply.ok is not None:
            return dict(wire.decode_json(wire.decode(reply.ok.payload.to_bytes())))
    raise AssertionError("no health reply")


def _forge(session: zenoh.Session, ns: str, stop: threading.Event, sent: list[int]) -> None:
    """The viewer publishes forged joint states and depth frames as fast as it can."""
    keys = DeviceKeys(ns, "arm")
    cam = DeviceKeys(ns, "camera")
    pub_state = session.declare_publisher(keys.state("joint_state"))
    pub_depth = session.declare_publisher(cam.state("depth"))
    intr = CameraIntrinsics(28.8, 28.8, 15.5, 11.5, 32, 24)
    seq = 0
    while not stop.is_set():
        seq += 1
        pub_state.put(bytes(wire.encode_joint_state(JointState(FORGED_Q, np.zeros(6), time.time()), seq)))
        frame = DepthFrame(np.full((24, 32), 7.0, np.float32), intr, time.time(), "camera", seq)
        pub_depth.put(bytes(wire.encode_depth_frame(frame)))
        sent[0] += 1
        time.sleep(0.002)
    pub_state.undeclare()
    pub_depth.undeclare()


@pytest.mark.parametrize("zenoh_rules", [True, False], ids=["acl-and-signatures", "signatures-only"])
def test_a_viewer_cannot_feed_the_controller_forged_states_or_frames(
    tmp_path: Path, zenoh_rules: bool
) -> None:
    ns = f"hil_forge_{int(zenoh_rules)}"
    port, ctl_port = zf.free_port(), zf.free_port()
    with zf.children() as procs:
        procs.append(
            zf.spawn("serve", str(_served(tmp_path, ns, port, zenoh_rules)), log_path=tmp_path / "srv.log")
        )
        rig = _controller_rig(tmp_path, ns, port, ctl_port, zenoh_rules)
        viewer = _viewer(port, ctl_port)
        stop, sent = threading.Event(), [0]
        forger = threading.Thread(target=_forge, args=(viewer, ns, stop, sent), daemon=True)
        try:
            arm, camera = rig["arm"], rig["camera"]
            rig.activate()
            arm.stop()
            forger.start()
            assert zf.wait_for(lambda: sent[0] > 50, 10.0)
            states = [arm.joint_state().position for _ in range(100) if not time.sleep(0.005)]
            frames = [camera.read(timeout=5.0) for _ in range(20)]
            assert zf.wait_for(lambda: sent[0] > 500, 30.0)  # the forger kept going throughout
            # the proxy returned only the device's states and frames, never the forgeries
            assert not any(np.allclose(q, FORGED_Q) for q in states)
            assert all(float(f.depth.mean()) < 5.0 for f in frames)
            health = arm.health().counters
            if not zenoh_rules:  # what reached the proxy was dropped by its signature check, counted
                assert health.get("unauthenticated_samples", 0) > 0
                assert camera.health().counters.get("unauthenticated_samples", 0) > 0
            # and the controller's commands still move the arm (the proxy's state is the real one)
            q0 = arm.joint_state().position.copy()
            moving = _commanding(
                arm, [0.2, 0, 0, 0, 0, 0], lambda: arm.joint_state().position[0] > q0[0] + 0.01
            )
            assert zf.wait_for(moving, 10.0)
            arm.stop()
        finally:
            stop.set()
            forger.join(5.0)
            viewer.close()
            rig.close()


def test_a_command_captured_before_a_restart_is_refused_after_it(tmp_path: Path) -> None:
    ns = "hil_replay_restart"
    port, ctl_port = zf.free_port(), zf.free_port()
    # a long max age, so that only the epoch can refuse the replay (not its age)
    served = _served(tmp_path, ns, port, zenoh_rules=False, max_age_s=300.0)
    with zf.children() as procs:
        procs.append(zf.spawn("serve", str(served), log_path=tmp_path / "srv1.log"))
        rig = _controller_rig(tmp_path, ns, port, ctl_port, zenoh_rules=False, max_age_s=300.0)
        snoop = _viewer(port, ctl_port)
        try:
            arm = rig["arm"]
            arm.connect()
            arm.activate()
            keys = DeviceKeys(ns, "arm")
            captured: list[bytes] = []
            sub = snoop.declare_subscriber(
                keys.cmd("joint_velocity"), lambda s: captured.append(s.payload.to_bytes())
            )
            assert zf.wait_for(lambda: _sends_and_sees(arm, captured), 10.0)
            arm.stop()
            # the device restarts (a new process: a new epoch)
            zf.kill(procs.pop(), signal.SIGTERM)
            procs.append(zf.spawn("serve", str(served), log_path=tmp_path / "srv2.log"))
            assert zf.wait_for(lambda: arm.counters.get("recovered", 0) >= 1, 60.0)  # the proxy came back
            seen: list[np.ndarray] = []
            states = snoop.declare_subscriber(
                keys.state("joint_state"),
                lambda s: seen.append(
                    wire.decode_joint_state(wire.decode(s.payload.to_bytes())).velocity.copy()
                ),
            )
            assert zf.wait_for(lambda: len(seen) > 5, 10.0)
            snoop.put(keys.cmd("joint_velocity"), captured[-1])  # the replay, well within its max age
            assert zf.wait_for(
                lambda: _health(snoop, ns)["counters"].get("unauthorized_commands", 0) == 1, 10.0
            )
            n = len(seen)
            assert zf.wait_for(lambda: len(seen) > n + 10, 10.0)
            assert all(np.all(v == 0.0) for v in seen), "the replayed command moved the arm"
            assert "signed for another run" in (tmp_path / "srv2.log").read_text()
            # the controller re-read the new run's epoch: its own commands are accepted
            moving = _commanding(arm, [0.2, 0, 0, 0, 0, 0], lambda: bool(seen) and seen[-1][0] > 0.1)
            assert zf.wait_for(moving, 10.0)
            arm.stop()
            sub.undeclare()
            states.undeclare()
        finally:
            snoop.close()
            rig.close()


def _sends_and_sees(arm: Any, captured: list[bytes]) -> bool:
    arm.set_joint_velocity([0.2, 0, 0, 0, 0, 0])
    return len(captured) >= 2


def test_a_flood_of_junk_commands_does_not_starve_the_controller(tmp_path: Path) -> None:
    ns = "hil_cmd_flood"
    port, ctl_port = zf.free_port(), zf.free_port()
    with zf.children() as procs:
        procs.append(
            zf.spawn(
                "serve", str(_served(tmp_path, ns, port, zenoh_rules=False)), log_path=tmp_path / "s.log"
            )
        )
        rig = _controller_rig(tmp_path, ns, port, ctl_port, zenoh_rules=False)
        viewer = _viewer(port)
        try:
            arm = rig["arm"]
            arm.connect()
            arm.activate()
            arm.stop()
            before = _health(viewer, ns)["counters"]
            key = DeviceKeys(ns, "arm").cmd("joint_velocity")
            junk_pub = viewer.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            intruder = Signer("viewer", PASSWORDS["viewer"])
            junk = [
                bytes(wire.command(Kind.JOINT_VELOCITY, velocity=np.full(6, 0.5), stamp=time.time())),
                bytes(intruder.sign(wire.command(Kind.JOINT_VELOCITY, velocity=np.full(6, 0.5)), key)),
                bytes(range(200)),
            ]
            n_junk, sent = 20_000, [0]

            def flood() -> None:
                for i in range(n_junk):
                    junk_pub.put(junk[i % 3])

            flooder = threading.Thread(target=flood, daemon=True)
            flooder.start()
            while flooder.is_alive():  # the controller commands throughout the flood
                arm.set_joint_velocity([0.0] * 6)
                sent[0] += 1
                time.sleep(0.01)
            flooder.join()
            junk_pub.undeclare()

            def counted() -> dict[str, int]:
                return dict(_health(viewer, ns)["counters"])

            refused = ("unauthorized_commands", "bad_commands")
            assert zf.wait_for(
                lambda: sum(counted().get(c, 0) - before.get(c, 0) for c in refused) == n_junk, 60.0
            )
            after = counted()
            # every one of the controller's commands was applied (each sent with BLOCK: none lost)
            assert zf.wait_for(
                lambda: counted().get("remote_commands", 0) - before.get("remote_commands", 0) >= sent[0],
                30.0,
            )
            assert after.get("dropped_commands", 0) == 0
            assert (
                after.get("remote_commands", 0) - before.get("remote_commands", 0) <= sent[0] + 5
            )  # no junk
        finally:
            viewer.close()
            rig.close()


def test_deep_json_is_a_typed_error_for_the_service_and_the_proxy() -> None:
    port = zf.free_port()
    a = open_session(TransportConfig(listen=[zf.endpoint(port)]))
    b = open_session(TransportConfig(connect=[zf.endpoint(port)]))
    steps: list[Any] = []
    svc = ControllerService(a, "hil_json", "svc", lambda ref: steps.append(ref) or StepReport())
    svc.run_in_thread()
    deep = "[" * 5000 + "]" * 5000
    queryable = a.declare_queryable(DeviceKeys("hil_json", "arm").query("info"))
    stop = threading.Event()

    def answer_deep() -> None:
        while not stop.is_set():
            q = queryable.try_recv()
            if q is None:
                time.sleep(0.01)
                continue
            with q:
                raw = np.frombuffer(deep.encode(), np.uint8)
                q.reply(str(queryable.key_expr), bytes(wire.encode(Kind.JSON, {wire.Role.TEXT: raw})))

    answering = threading.Thread(target=answer_deep, daemon=True)
    answering.start()
    try:
        assert zf.wait_for(lambda: bool(b.info.peers_zid()), 10.0)
        client = ControllerClient(b, "hil_json", "svc", timeout_s=10.0)
        assert zf.wait_for(lambda: _status_ok(client), 10.0)
        message = wire.encode(Kind.JSON, {wire.Role.TEXT: np.frombuffer(deep.encode(), np.uint8)})
        with pytest.raises(DepthServoError, match="nested deeper"):
            client._call("retarget", message)
        assert client.status()["state"] == "stopped"  # the service goes on
        # a proxy's query of a server answering deep JSON: the typed error, no RecursionError
        from depthservo.hal.transport.proxy import RemoteLink

        link = RemoteLink(b, DeviceKeys("hil_json", "arm"), RemoteParams(query_timeout_s=10.0), None, "arm")
        try:
            with pytest.raises(ProtocolError, match="nested deeper"):
                link.query("info")
        finally:
            link.close()
        assert json.loads("[1]") == [1] and not steps
    finally:
        stop.set()
        answering.join(5.0)
        queryable.undeclare()
        svc.close()
        b.close()
        a.close()


def _commanding(arm: Any, qd: list[float], pred: Any) -> Any:
    """A wait predicate that sends ``qd`` again before each check (the watchdog stops a pause)."""

    def check() -> bool:
        arm.set_joint_velocity(qd)
        return bool(pred())

    return check


def _status_ok(client: ControllerClient) -> bool:
    try:
        return client.status()["state"] == "stopped"
    except DepthServoError:
        return False
