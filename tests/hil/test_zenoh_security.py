"""Authentication and access rules: only the controller's identity may command the served devices.

Users (a Zenoh usrpwd dictionary): ``device`` (the server), ``controller`` (may command) and
``intruder`` (may connect and watch, may not command). Two layers are checked: Zenoh's access
control drops the intruder's commands at the network layer, and the device's own check (signed
commands) refuses, counts and logs whatever reaches it.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from depthservo.hal.config import TransportConfig, load_rig
from depthservo.hal.errors import DepthServoError, DeviceTimeout
from depthservo.hal.rig import build_rig
from depthservo.hal.transport import wire
from depthservo.hal.transport.proxy import RemoteArm
from depthservo.hal.transport.security import Signer
from depthservo.hal.transport.session import DeviceKeys, open_session
from depthservo.hal.transport.wire import Kind, Role
from tests.hil import zenoh_fakes as zf

pytestmark = [pytest.mark.hil, pytest.mark.timeout(60)]
PASSWORDS = {"device": "dev-pw", "controller": "ctl-pw", "intruder": "int-pw"}


def _users(tmp: Path) -> Path:
    path = tmp / "users.txt"
    path.write_text("".join(f"{u}:{p}\n" for u, p in PASSWORDS.items()))
    return path


def _auth(user: str, password: str | None = None) -> dict[str, Any]:
    return {"user": user, "password": password or PASSWORDS[user]}


def _serve(tmp: Path, ns: str, procs: list[Any], *, zenoh_rules: bool) -> tuple[int, Path]:
    port = zf.free_port()
    users = _users(tmp)
    transport = {
        "auth": {**_auth("device"), "dictionary_file": str(users)},
        "access_control": {
            "command_publishers": ["controller"],
            "device_publishers": ["device"],
            "zenoh_rules": zenoh_rules,
        },
    }
    cfg = zf.served_config(tmp / f"served_{ns}.yaml", ns, port, transport=transport)
    log = tmp / f"server_{ns}.log"
    procs.append(zf.spawn("serve", str(cfg), log_path=log))
    return port, log


def _controller_arm(
    tmp: Path,
    ns: str,
    port: int,
    user: str = "controller",
    password: str | None = None,
    timeout_s: float = 10.0,
    listen_port: int | None = None,
) -> tuple[Any, RemoteArm]:
    auth = _auth(user, password)
    if listen_port is not None:  # peers that connect to this one must authenticate too
        auth["dictionary_file"] = str(_users(tmp))
    path = zf.remote_config(
        tmp / f"{user}_{ns}.yaml", ns, port, transport={"auth": auth}, listen_port=listen_port
    )
    cfg = load_rig(path)
    devices = {"arm": cfg.devices["arm"].model_copy(update={"params": {"connect_timeout_s": timeout_s}})}
    rig = build_rig(cfg.model_copy(update={"devices": devices}), source=str(path))
    arm = rig["arm"]
    assert isinstance(arm, RemoteArm)
    return rig, arm


def _intruder(*ports: int) -> zenoh.Session:
    return open_session(TransportConfig(connect=[zf.endpoint(p) for p in ports], auth=_auth("intruder")))


def _health(session: zenoh.Session, ns: str) -> dict[str, Any]:
    for reply in session.get(DeviceKeys(ns, "arm").query("health"), timeout=2.0):
        if reply.ok is not None:
            return dict(wire.decode_json(wire.decode(reply.ok.payload.to_bytes())))
    raise AssertionError("no health reply")


def _intrude(session: zenoh.Session, ns: str) -> int:
    """Everything the intruder tries; returns how many attempts reach the device's command path."""
    keys = DeviceKeys(ns, "arm")
    key = keys.cmd("joint_velocity")
    cmd = wire.command(Kind.JOINT_VELOCITY, velocity=[0.5, 0, 0, 0, 0, 0], stamp=time.time(), sequence=1)
    session.put(key, bytes(cmd))  # unsigned
    signed = Signer("intruder", PASSWORDS["intruder"]).sign(bytearray(cmd), key)
    session.put(key, bytes(signed))  # signed, but by a user that may not command
    lifecycle = Signer("intruder", PASSWORDS["intruder"]).sign(
        wire.encode(Kind.LIFECYCLE, {Role.TEXT: np.frombuffer(b"deactivate", np.uint8)}, sequence=2),
        keys.lifecycle,
    )
    list(session.get(keys.lifecycle, payload=bytes(lifecycle), timeout=1.0))
    return 3


def _still(states: list[np.ndarray]) -> bool:
    return len(states) > 5 and all(np.all(v == 0.0) for v in states)


def _more_states(states: list[np.ndarray], n: int = 10) -> bool:
    """Wait until ``n`` more joint states arrived (the device had time to act on what it got)."""
    have = len(states)
    return zf.wait_for(lambda: len(states) >= have + n, 10.0)


def _watch(session: zenoh.Session, ns: str) -> tuple[list[np.ndarray], Any]:
    seen: list[np.ndarray] = []
    sub = session.declare_subscriber(
        DeviceKeys(ns, "arm").state("joint_state"),
        lambda s: seen.append(wire.decode_joint_state(wire.decode(s.payload.to_bytes())).velocity.copy()),
    )
    return seen, sub


def test_zenoh_access_control_lets_only_the_controller_command(tmp_path: Path) -> None:
    ns = "hil_acl"
    with zf.children() as procs:
        port, _log = _serve(tmp_path, ns, procs, zenoh_rules=True)
        rig, arm = _controller_arm(tmp_path, ns, port)
        intruder = _intruder(port)
        try:
            arm.connect()
            arm.activate()
            arm.stop()
            seen, sub = _watch(intruder, ns)  # watching is allowed
            _intrude(intruder, ns)
            assert _more_states(seen)
            assert _still(seen), "the intruder moved the arm"
            health = _health(intruder, ns)
            assert health["state"] == "active"  # its 'deactivate' never arrived
            assert health["counters"].get("unauthorized_commands", 0) == 0  # dropped by Zenoh itself
            # the intruder's own proxy cannot even activate the arm (its query is denied)
            irig, iarm = _controller_arm(tmp_path, ns, port, user="intruder")
            with pytest.raises(DepthServoError):
                iarm.activate()
            irig.close()
            # a wrong password does not get a session with the device at all
            with pytest.raises(DeviceTimeout):
                _controller_arm(tmp_path, ns, port, user="controller", password="guess", timeout_s=1.0)
            # the controller does command it
            moving = zf.commanding(arm, [0.3, 0, 0, 0, 0, 0], lambda: bool(seen) and seen[-1][0] > 0.2)
            assert zf.wait_for(moving, 1.0)
            arm.stop()
            sub.undeclare()
        finally:
            intruder.close()
            rig.close()


def test_commands_reaching_the_device_are_checked_counted_and_logged(tmp_path: Path) -> None:
    ns = "hil_sig"
    with zf.children() as procs:
        port, log = _serve(tmp_path, ns, procs, zenoh_rules=False)  # only the device's own check
        ctl_port = zf.free_port()
        rig, arm = _controller_arm(tmp_path, ns, port, listen_port=ctl_port)
        intruder = _intruder(port, ctl_port)  # on the same network as the controller: it can snoop
        try:
            arm.connect()
            arm.activate()
            arm.stop()
            keys = DeviceKeys(ns, "arm")
            captured: list[bytes] = []
            snoop = intruder.declare_subscriber(keys.cmd_all, lambda s: captured.append(s.payload.to_bytes()))
            seen, sub = _watch(intruder, ns)
            assert _more_states(seen, 2)  # the subscriptions are up
            moving = zf.commanding(arm, [0.3, 0, 0, 0, 0, 0], lambda: bool(seen) and seen[-1][0] > 0.2)
            assert zf.wait_for(moving, 1.0)  # the controller: accepted
            arm.stop()
            assert zf.wait_for(lambda: bool(seen) and seen[-1][0] == 0.0, 1.0)
            assert zf.wait_for(lambda: len(captured) >= 2, 1.0)
            seen.clear()
            attempts = _intrude(intruder, ns)
            replayed = next(c for c in captured if wire.decode(c).kind == Kind.JOINT_VELOCITY)
            intruder.put(keys.cmd("joint_velocity"), replayed)  # a replay of the controller's command
            attempts += 1

            def counted() -> int:
                return int(_health(intruder, ns)["counters"].get("unauthorized_commands", 0))

            assert zf.wait_for(lambda: counted() >= attempts, 3.0, 0.05)
            assert counted() == attempts
            assert _more_states(seen)
            assert _still(seen), "a refused command moved the arm"
            assert _health(intruder, ns)["state"] == "active"
            text = log.read_text()
            for reason in (
                "unauthorized commands rejected",
                "unsigned command",
                "'intruder' may not command",
                "replayed command from 'controller'",
            ):
                assert reason in text, f"not logged: {reason}"
            snoop.undeclare()
            sub.undeclare()
        finally:
            intruder.close()
            rig.close()


def _certificates(d: Path) -> dict[str, str]:
    """A throw-away CA and a certificate for localhost / 127.0.0.1 (openssl)."""
    import shutil
    import subprocess

    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True, timeout=30)

    run(
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-days",
        "2",
        "-keyout",
        "ca.key",
        "-out",
        "ca.pem",
        "-subj",
        "/CN=depthservo-test-ca",
    )
    run(
        "req",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "node.key",
        "-out",
        "node.csr",
        "-subj",
        "/CN=localhost",
    )
    (d / "san.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    run(
        "x509",
        "-req",
        "-in",
        "node.csr",
        "-CA",
        "ca.pem",
        "-CAkey",
        "ca.key",
        "-CAcreateserial",
        "-days",
        "2",
        "-out",
        "node.pem",
        "-extfile",
        "san.ext",
    )
    return {"ca": str(d / "ca.pem"), "cert": str(d / "node.pem"), "key": str(d / "node.key")}


def test_tls_and_mutual_tls_links_from_the_rig_transport(tmp_path: Path) -> None:
    c = _certificates(tmp_path)
    identity = {
        "root_ca_certificate": c["ca"],
        "listen_certificate": c["cert"],
        "listen_private_key": c["key"],
        "connect_certificate": c["cert"],
        "connect_private_key": c["key"],
    }
    server_only = {
        "root_ca_certificate": c["ca"],
        "listen_certificate": c["cert"],
        "listen_private_key": c["key"],
    }
    sessions: list[zenoh.Session] = []
    try:
        # server-authenticated TLS: the client checks the device against the CA
        port = zf.free_port()
        dev = open_session(TransportConfig(listen=[f"tls/localhost:{port}"], tls=server_only))
        sessions.append(dev)
        got: list[bytes] = []
        dev.declare_subscriber("hil_tls/x", lambda s: got.append(s.payload.to_bytes()))
        cli = open_session(
            TransportConfig(connect=[f"tls/localhost:{port}"], tls={"root_ca_certificate": c["ca"]})
        )
        sessions.append(cli)
        assert zf.wait_for(lambda: bool(cli.info.peers_zid()), 5.0)
        assert all(str(link.dst).startswith("tls/") for link in cli.info.links())
        cli.put("hil_tls/x", b"over tls")
        assert zf.wait_for(lambda: got == [b"over tls"], 2.0)
        # mutual TLS: a client without a certificate of the CA gets no link
        port2 = zf.free_port()
        sessions.append(open_session(TransportConfig(listen=[f"tls/localhost:{port2}"], tls=identity)))
        good = open_session(
            TransportConfig(
                listen=[f"tls/localhost:{zf.free_port()}"], connect=[f"tls/localhost:{port2}"], tls=identity
            )
        )
        bare = open_session(
            TransportConfig(connect=[f"tls/localhost:{port2}"], tls={"root_ca_certificate": c["ca"]})
        )
        sessions += [good, bare]
        assert zf.wait_for(lambda: bool(good.info.peers_zid()), 5.0)
        time.sleep(0.3)
        assert bare.info.peers_zid() == []
    finally:
        for s in sessions:
            s.close()
