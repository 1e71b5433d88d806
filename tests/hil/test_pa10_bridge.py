"""PA-10 UDP bridge: the client Arm against the bridge server on 127.0.0.1, with the pybullet PA-10
(``sim.pa10`` from configs/pa10_bridge_sim.yaml) or a kinematic arm behind it.

Real sockets and real time. The lossy-link test injects 10 % loss, 10 % duplication and 10 %
reordering in both directions with a socket wrapper. The server's rules (sessions, stale commands,
timeouts, with their exact bounds) are tested in lockstep through its pure core. The wall-time
tests check behaviour, not speed: motion rates are measured in the arm's own clock (the time it
integrates in), and every wait is on a condition with a generous deadline (:data:`DEADLINE_S`),
so that a loaded machine's stalls cannot fail them; latencies belong in ``depthservo bench``.
"""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from depthservo.hal.clock import SimClock
from depthservo.hal.config import load_rig
from depthservo.hal.drivers import pa10_protocol as pp
from depthservo.hal.drivers.pa10_backend import ArmBackend, PA10Backend
from depthservo.hal.drivers.pa10_client import PA10UdpArm
from depthservo.hal.errors import DeviceFault, DeviceTimeout
from depthservo.hal.interfaces import LifecycleState
from depthservo.hal.kinematics import make_transform, so3_log, twist_matrix
from depthservo.hal.rig import build_rig
from depthservo.hal.robot_models import pa10
from depthservo.hal.types import Frame, Twist
from depthservo.sim_backends.peers.kinematic_arm import KinematicArm
from depthservo.sim_backends.peers.pa10_server import PA10BridgeServer
from tests.cli import run_cli
from tests.conformance import check_arm
from tests.hil.timing import Timing, own_time_rate
from tests.pa10_peer import CLIENT, KEY, LockstepPeer

pytestmark = pytest.mark.hil

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
#: Server heartbeat timeout and client state timeout of the functional tests (a loaded machine
#: stalls threads, sometimes for hundreds of ms); the exact 75 ms / 100 ms rules are tested in
#: lockstep below.
SLACK_S = 1.0
#: Deadline of condition waits in wall time (s): generous, a loaded 2-core machine stalls threads.
DEADLINE_S = 10.0
WALL = Timing()  # wall time: waits on conditions
Q0 = [0.0, 0.5, 0.0, 1.2, 0.0, 0.8, 0.0]
#: Seed 003, equation (3): the camera-to-end-effector twist matrix T_EC, translations in mm.
SEED_T_EC_MM = np.array(
    [
        [0, 0, 1, 0, -155, 0],
        [-1, 0, 0, 0, -15, 0],
        [0, -1, 0, 15, 0, -155],
        [0, 0, 0, 0, 0, 1],
        [0, 0, 0, -1, 0, 0],
        [0, 0, 0, 0, -1, 0],
    ],
    dtype=float,
)


class LossySocket:
    """A UDP socket whose ``sendto`` drops, duplicates and reorders datagrams (seeded)."""

    def __init__(
        self, sock: socket.socket, loss: float = 0.0, dup: float = 0.0, reorder: float = 0.0, seed: int = 0
    ) -> None:
        self._sock = sock
        self.loss, self.dup, self.reorder = loss, dup, reorder
        self._rng = np.random.default_rng(seed)
        self._held: tuple[bytes, Any] | None = None
        self._lock = threading.Lock()
        self.silent = False
        self.stats = {"sent": 0, "dropped": 0, "duplicated": 0, "reordered": 0}

    def sendto(self, data: bytes, addr: Any) -> int:
        with self._lock:
            if self.silent:
                return len(data)
            out: list[tuple[bytes, Any]] = []
            if self._rng.random() < self.loss:
                self.stats["dropped"] += 1
            else:
                out.append((data, addr))
                if self._rng.random() < self.dup:
                    out.append((data, addr))
                    self.stats["duplicated"] += 1
            if self._held is not None:  # a held datagram goes out after a newer one: reordered
                out.append(self._held)
                self._held = None
            elif out and self._rng.random() < self.reorder:
                self._held = out.pop(0)
                self.stats["reordered"] += 1
            for d, a in out:
                self._sock.sendto(d, a)
                self.stats["sent"] += 1
        return len(data)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._sock, name)


def _udp() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def _sim_pa10() -> tuple[Any, Any]:
    pytest.importorskip("pybullet")
    rig = build_rig(load_rig(CONFIGS / "pa10_bridge_sim.yaml"))
    return rig, rig["arm"]


def _client(server: PA10BridgeServer, sock: Any = None, **kw: Any) -> PA10UdpArm:
    host, port = server.address
    kw.setdefault("state_timeout_s", SLACK_S)
    return PA10UdpArm("pa10", PA10UdpArm.Params(host=host, port=port, **kw), sock=sock, key=KEY)


def _true_flange(backend: ArmBackend) -> np.ndarray:
    with backend.lock:
        return backend.arm.model.forward(backend.arm.joint_state().position)


def _true_sample(backend: ArmBackend) -> tuple[float, np.ndarray, np.ndarray]:
    """(time in the arm's own clock, joints, flange pose) of the arm behind the bridge."""
    with backend.lock:
        q = np.array(backend.arm.joint_state().position)
        return backend.arm.clock.now(), q, backend.arm.model.forward(q)


def _command_and_sample(
    backend: ArmBackend, command: Any, n: int = 40, skip: int = 5
) -> tuple[list[float], list[np.ndarray], list[np.ndarray]]:
    """Send ``command()`` ``n`` times, 20 ms apart; the arm's own (time, q, flange) after ``skip``."""
    times: list[float] = []
    qs: list[np.ndarray] = []
    flanges: list[np.ndarray] = []
    for k in range(n):
        command()
        if k >= skip:
            t, q, f = _true_sample(backend)
            times.append(t)
            qs.append(q)
            flanges.append(f)
        time.sleep(0.02)
    return times, qs, flanges


def test_end_effector_velocity_over_udp_moves_the_simulated_arm() -> None:
    rig, sim_arm = _sim_pa10()
    backend = ArmBackend(sim_arm)
    server = PA10BridgeServer(backend, key=KEY, heartbeat_timeout_s=SLACK_S).start()
    arm = _client(server)
    try:
        arm.connect()
        arm.activate()
        start = _true_flange(backend)
        v = np.array([0.05, -0.03, 0.02])
        twist = Twist(np.concatenate([v, np.zeros(3)]), Frame.BASE)
        times, _, flanges = _command_and_sample(backend, lambda: arm.set_twist(twist), n=50)
        arm.stop()
        # the arm moved as commanded: its flange velocity in its own (simulated) time within 10 %
        rate = own_time_rate(times, [f[:3, 3] for f in flanges])
        assert np.linalg.norm(rate - v) < 0.1 * np.linalg.norm(v), rate
        assert WALL.wait(lambda: np.allclose(backend.joint_state()[1], 0.0, atol=1e-3), DEADLINE_S)  # stopped
        end = _true_flange(backend)
        angle = np.linalg.norm(so3_log(start[:3, :3].T @ end[:3, :3]))
        assert angle < math.radians(1.0)
        # the client's view (the state stream) agrees with the simulated arm
        assert WALL.wait(
            lambda: np.allclose(arm.end_effector_pose().matrix, _true_flange(backend), atol=2e-3), DEADLINE_S
        )
        assert server.counters["commands"] > 30 and server.counters.get("bad_datagrams", 0) == 0
    finally:
        arm.close()
        server.stop()
        rig.close()


def test_camera_frame_twist_with_the_seed_hand_eye_transform() -> None:
    """Seed 003 eq. (3): e_T_c whose twist matrix is T_EC; a camera twist along the optical axis."""
    e_T_c = make_transform(np.array([-0.015, 0.155, 0.0]), np.zeros(3))
    e_T_c[:3, :3] = SEED_T_EC_MM[:3, :3]
    expected = SEED_T_EC_MM.copy()
    expected[:3, 3:] /= 1000.0
    assert np.allclose(twist_matrix(e_T_c), expected)
    backend = ArmBackend(KinematicArm("pa10", pa10(), q0=Q0))
    server = PA10BridgeServer(backend, key=KEY, heartbeat_timeout_s=SLACK_S).start()
    arm = _client(server)
    arm.set_camera_mount(e_T_c)
    try:
        with arm:
            c0 = arm.camera_pose().matrix.copy()
            twist = Twist(np.array([0.0, 0.0, 0.04, 0.0, 0.0, 0.0]), Frame.CAMERA)
            times, _, flanges = _command_and_sample(backend, lambda: arm.set_twist(twist))
            arm.stop()
            # the camera's velocity in the arm's own time: 0.04 m/s along its optical axis (10 %)
            rate = own_time_rate(times, [(f @ e_T_c)[:3, 3] for f in flanges])
            assert rate @ c0[:3, 2] == pytest.approx(0.04, rel=0.1)
            assert np.linalg.norm(rate - (rate @ c0[:3, 2]) * c0[:3, 2]) < 0.1 * 0.04
            # and the client's view of the camera moved along its axis
            assert WALL.wait(
                lambda: np.allclose(arm.camera_pose().matrix, _true_flange(backend) @ e_T_c, atol=1e-3),
                DEADLINE_S,
            )
            moved = arm.camera_pose().matrix[:3, 3] - c0[:3, 3]
            along = moved @ c0[:3, 2]
            assert along > 0.01 and np.linalg.norm(moved - along * c0[:3, 2]) < 0.1 * along
    finally:
        server.stop()


def test_joint_velocity_over_udp() -> None:
    backend = ArmBackend(KinematicArm("pa10", pa10(), q0=Q0))
    server = PA10BridgeServer(backend, key=KEY, heartbeat_timeout_s=SLACK_S).start()
    try:
        with _client(server) as arm:
            qd = np.array([0.1, -0.05, 0.08, 0.1, -0.1, 0.05, 0.2])
            q0 = arm.joint_state().position
            times, qs, _ = _command_and_sample(backend, lambda: arm.set_joint_velocity(qd), n=30)
            arm.stop()
            assert np.allclose(own_time_rate(times, qs), qd, rtol=0.1, atol=0.005)  # the arm's own time
            # the client's joint states follow the arm, which moved the commanded way
            assert WALL.wait(
                lambda: np.allclose(arm.joint_state().position, _true_sample(backend)[1], atol=1e-3),
                DEADLINE_S,
            )
            assert np.all(np.sign(arm.joint_state().position - q0) == np.sign(qd))
    finally:
        server.stop()


def test_servo_converges_through_a_lossy_reordering_link() -> None:
    """10 % loss, 10 % duplication, 10 % reordering both ways: a P-law twist servo still converges."""
    rig, sim_arm = _sim_pa10()
    backend = ArmBackend(sim_arm)
    server_sock = LossySocket(_udp(), loss=0.1, dup=0.1, reorder=0.1, seed=1)
    client_sock = LossySocket(_udp(), loss=0.1, dup=0.1, reorder=0.1, seed=2)
    # this test is about loss, duplication and reordering, not timing: generous timeouts keep a
    # loaded CI machine's thread stalls from counting as link failures
    server = PA10BridgeServer(backend, key=KEY, sock=server_sock, heartbeat_timeout_s=SLACK_S).start()
    arm = _client(server, sock=client_sock)
    try:
        with arm:
            b_T_e = arm.end_effector_pose().matrix
            target = b_T_e @ make_transform(np.array([0.06, -0.04, 0.05]), np.radians([6.0, -5.0, 8.0]))
            gain, converged = 2.0, False
            t0 = time.monotonic()
            while time.monotonic() - t0 < 3 * DEADLINE_S:
                cur = arm.end_effector_pose().matrix
                e_p = target[:3, 3] - cur[:3, 3]
                e_w = so3_log(target[:3, :3] @ cur[:3, :3].T)  # rotation error in the base frame
                if np.linalg.norm(e_p) < 0.002 and np.linalg.norm(e_w) < math.radians(0.5):
                    converged = True
                    break
                arm.set_twist(Twist(gain * np.concatenate([e_p, e_w]), Frame.BASE))
                time.sleep(0.02)
            arm.stop()
            assert converged, (np.linalg.norm(e_p), np.degrees(np.linalg.norm(e_w)))
            truth = _true_flange(backend)
            assert np.linalg.norm(truth[:3, 3] - target[:3, 3]) < 0.004
            assert arm.health().state == LifecycleState.ACTIVE  # no spurious heartbeat timeout
        # the link really was lossy, and both ends dropped what was stale
        for stats in (client_sock.stats, server_sock.stats):
            assert stats["dropped"] >= 5 and stats["duplicated"] >= 5 and stats["reordered"] >= 5, stats
        # duplicates are refused as replays, late datagrams as stale
        assert server.counters["replayed"] > 0 and arm.counters["replayed"] > 0
        assert arm.counters["stale_states"] > 0
        assert server.counters.get("heartbeat_timeouts", 0) == 0
    finally:
        server.stop()
        rig.close()


def test_heartbeat_loss_stops_the_arm() -> None:
    """The link dies: the server stops the arm and tells the client. Wall time, behaviour only: the
    75 ms bound is :func:`test_heartbeat_and_command_timeouts_in_lockstep`'s (exact, lockstep)."""
    rig, sim_arm = _sim_pa10()
    backend = ArmBackend(sim_arm)
    server = PA10BridgeServer(backend, key=KEY, heartbeat_timeout_s=0.5).start()
    client_sock = LossySocket(_udp())
    arm = _client(server, sock=client_sock)
    try:
        arm.connect()
        arm.activate()
        for _ in range(20):
            arm.set_joint_velocity([0.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
            time.sleep(0.01)
        client_sock.silent = True  # the link dies: no heartbeat, no command reaches the server
        assert WALL.wait(lambda: server.session is not None and not server.session.enabled, DEADLINE_S, 0.001)
        with backend.lock:
            commanded = np.array(sim_arm.joints.u)  # the simulated arm's velocity command
        assert np.allclose(commanded, 0.0)
        assert WALL.wait(lambda: abs(backend.joint_state()[1][0]) < 1e-3, DEADLINE_S)  # and it came to rest
        assert server.counters["heartbeat_timeouts"] == 1
        # the client learns it from the server (ERROR HEARTBEAT_TIMEOUT) as a typed timeout
        assert WALL.wait(lambda: arm.fault is not None, DEADLINE_S)
        assert isinstance(arm.fault, DeviceTimeout)
        with pytest.raises(DeviceTimeout):
            arm.joint_state()
        # once the link is back, recover() + activate() resume
        client_sock.silent = False
        arm.recover()
        arm.activate()
        assert server.session.enabled
    finally:
        arm.close()
        server.stop()
        rig.close()


def test_server_gone_is_a_typed_timeout_on_the_client() -> None:
    backend = ArmBackend(KinematicArm("pa10", pa10(), q0=Q0))
    server = PA10BridgeServer(backend, key=KEY, heartbeat_timeout_s=SLACK_S).start()
    arm = _client(server)
    try:
        arm.connect()
        arm.activate()
        server.stop()
        assert WALL.wait(lambda: arm.fault is not None, DEADLINE_S, 0.001)  # after the state timeout
        assert isinstance(arm.fault, DeviceTimeout)
        with pytest.raises(DeviceTimeout):
            arm.joint_state()
    finally:
        arm.close()


def test_connect_to_nothing_is_a_typed_timeout() -> None:
    free = _udp()
    port = free.getsockname()[1]
    free.close()
    arm = PA10UdpArm("pa10", PA10UdpArm.Params(port=port, connect_timeout_s=0.2), key=KEY)
    with pytest.raises(DeviceTimeout, match="pa10-bridge"):
        arm.connect()
    arm.close()


def test_a_second_client_is_refused_while_the_first_is_live() -> None:
    backend = ArmBackend(KinematicArm("pa10", pa10(), q0=Q0))
    server = PA10BridgeServer(backend, key=KEY, heartbeat_timeout_s=SLACK_S).start()
    try:
        with _client(server):
            other = _client(server, connect_timeout_s=0.3)  # retries while BUSY, then gives up
            with pytest.raises(DeviceFault, match="BUSY"):
                other.connect()
            other.close()
    finally:
        server.stop()


# -- the server's rules in lockstep (pure core: handle / tick with chosen times) ----------------
def _lockstep_server(**kw: Any) -> tuple[PA10BridgeServer, KinematicArm, SimClock]:
    clock = SimClock()
    karm = KinematicArm("pa10", pa10(), clock=clock, q0=Q0)
    return PA10BridgeServer(ArmBackend(karm), key=KEY, **kw), karm, clock


def _open(server: PA10BridgeServer, t: float = 0.0) -> LockstepPeer:
    return LockstepPeer(server).open(t)


def test_stale_duplicate_and_reordered_commands_are_dropped() -> None:
    server, karm, clock = _lockstep_server()
    peer = _open(server)
    a, b = (0.1,) * 7, (0.2,) * 7

    def send(msg: pp.Message, seq: int) -> pp.ErrorCode | None:
        out = peer.send(msg, 0.01, seq=seq, ack=True)
        return next((m.code for m in out if isinstance(m, pp.Ack)), None)

    assert send(pp.JointVelocity(a), 1010) == pp.ErrorCode.OK
    assert np.allclose(karm._qd, 0.1)
    assert send(pp.JointVelocity(b), 1010) is None  # a duplicate: refused as a replay, unanswered
    assert send(pp.JointVelocity(b), 1009) == pp.ErrorCode.STALE  # late (reordered)
    assert np.allclose(karm._qd, 0.1)
    clock.advance(0.1)  # time for the acceleration limit (3 rad/s^2) to allow the change
    assert send(pp.JointVelocity(b), 1012) == pp.ErrorCode.OK
    assert np.allclose(karm._qd, 0.2)
    assert send(pp.Stop(), 1011) == pp.ErrorCode.OK  # an old STOP still stops
    assert np.allclose(karm._qd, 0.0)
    assert send(pp.JointVelocity(a), 1011) is None  # a replay cannot restart the arm
    assert send(pp.JointVelocity(a), 1008) == pp.ErrorCode.STALE  # nor can an older command
    assert np.allclose(karm._qd, 0.0)
    assert server.counters["stale_commands"] == 2 and server.counters["replayed"] == 2
    # sequence numbers wrap around (serial-number arithmetic)
    assert pp.seq_newer(3, pp.SEQ_MOD - 2) and not pp.seq_newer(pp.SEQ_MOD - 2, 3)


def test_bye_ends_the_session_at_once() -> None:
    server, karm, _ = _lockstep_server(session_timeout_s=1.0)
    peer = _open(server)
    peer.send(pp.JointVelocity((0.1,) * 7), 0.0)
    peer.send(pp.Bye(), 0.01)
    assert server.session is None and np.allclose(karm._qd, 0.0)
    other = LockstepPeer(server, ("127.0.0.1", 40001))
    assert isinstance(other.hello(0.02)[0], pp.Version)


def test_heartbeat_and_command_timeouts_in_lockstep() -> None:
    server, karm, _ = _lockstep_server(heartbeat_timeout_s=0.075, command_timeout_s=0.1)
    peer = _open(server)
    peer.send(pp.JointVelocity((0.1,) * 7), 0.0)
    assert server.tick(0.05) == [] and np.allclose(karm._qd, 0.1)
    out = peer.read(server.tick(0.08))  # 80 ms without any datagram
    assert np.allclose(karm._qd, 0.0)
    assert any(isinstance(m, pp.Error) and m.code == pp.ErrorCode.HEARTBEAT_TIMEOUT for m in out)
    # motion stays refused until a new ENABLE
    out = peer.send(pp.JointVelocity((0.1,) * 7), 0.09)
    assert any(isinstance(m, pp.Error) and m.code == pp.ErrorCode.NOT_ENABLED for m in out)
    assert np.allclose(karm._qd, 0.0)
    peer.send(pp.Enable(True), 0.1)
    peer.send(pp.JointVelocity((0.1,) * 7), 0.1)
    # heartbeats keep the session alive, but without commands the arm is stopped after 100 ms
    for k in range(1, 12):
        t = 0.1 + 0.01 * k
        peer.send(pp.Heartbeat(), t)
        server.tick(t)
    assert np.allclose(karm._qd, 0.0) and server.counters["command_timeouts"] == 1
    assert server.session is not None and server.session.enabled


def test_sessions_versions_and_strangers() -> None:
    server, _, _ = _lockstep_server(session_timeout_s=1.0)
    peer = LockstepPeer(server)
    # a command before HELLO: no session key, so nothing verifies; the server stays silent
    assert server.handle(peer.datagram(pp.Heartbeat(), key=bytes(32)), CLIENT, 0.0) == []
    assert server.counters["bad_tags"] == 1
    # a client speaking only versions 3..4
    out = peer.hello(0.0, 3, 4)
    assert isinstance(out[0], pp.Error) and out[0].code == pp.ErrorCode.BAD_VERSION
    # a datagram of another version entirely: counted, not answered
    raw = bytearray(peer.datagram(pp.Heartbeat(), key=bytes(32)))
    raw[4] = 1
    assert server.handle(bytes(raw), CLIENT, 0.0) == [] and server.counters["bad_version"] == 2
    peer.open(0.0)
    other = LockstepPeer(server, ("127.0.0.1", 40001))
    out = other.hello(0.5)
    assert isinstance(out[0], pp.Error) and out[0].code == pp.ErrorCode.BUSY
    # the first client went quiet long ago: the second takes over (and the arm was stopped)
    assert isinstance(other.hello(2.0)[0], pp.Version)
    other.send(pp.Heartbeat(), 2.0)  # the session is confirmed by its first authenticated datagram
    assert server.session is not None and server.session.addr == other.addr and not server.session.enabled
    # server -> client messages sent to the server are refused
    out = other.send(pp.Ack(1, 1), 2.0)
    assert isinstance(out[0], pp.Error) and out[0].code == pp.ErrorCode.UNSUPPORTED


def test_bridge_command_line_serves_a_client(tmp_path: Path) -> None:
    free = _udp()
    port = free.getsockname()[1]
    free.close()
    key_file = tmp_path / "pa10.key"
    assert run_cli("pa10-bridge", "--new-key", str(key_file)).returncode == 0
    bridge = subprocess.Popen(
        [sys.executable, "-m", "depthservo.tools.cli", "pa10-bridge", "--kinematic", "--port", str(port),
         "--duration", "8", "--heartbeat-timeout-ms", "1000", "--key-file", str(key_file)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    params = PA10UdpArm.Params(port=port, connect_timeout_s=5.0, key_file=str(key_file))
    arm = PA10UdpArm("pa10", params)  # HELLO until it is up
    try:
        arm.connect()
        arm.activate()
        q0 = arm.joint_state().position

        def turning() -> bool:
            arm.set_joint_velocity([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3])
            return bool(arm.joint_state().position[6] > q0[6] + 0.02)

        assert WALL.wait(turning, 2.5, 0.01)  # within the bridge's 3 s run
    finally:
        arm.close()
    out, _ = bridge.communicate(timeout=30.0)
    assert bridge.returncode == 0, out


def test_vendor_adapter_protocol_is_what_the_server_needs() -> None:
    backend = ArmBackend(KinematicArm("pa10", pa10(), q0=Q0))
    assert isinstance(backend, PA10Backend)
    assert not isinstance(object(), PA10Backend)


def test_arm_conformance() -> None:
    """The interface contract in wall time: the client's watchdog at 1 s and the server's command
    timeout above it (a loaded machine's stalls are far below), deadlines with 2 s of slack."""
    backend = ArmBackend(KinematicArm("pa10", pa10(), q0=Q0, watchdog_timeout=1.5))
    server = PA10BridgeServer(backend, key=KEY, heartbeat_timeout_s=SLACK_S, command_timeout_s=1.5).start()
    host, port = server.address
    try:

        def factory() -> PA10UdpArm:
            params = PA10UdpArm.Params(host=host, port=port, state_timeout_s=SLACK_S)
            return PA10UdpArm("pa10", params, key=KEY, watchdog_timeout=1.0)

        check_arm(factory, settle=0.2, slack=2.0)  # the kinematic arm stops at once
    finally:
        server.stop()
