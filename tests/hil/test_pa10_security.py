"""The attacks on the PA-10 UDP bridge of issue 15, replayed against protocol v2: each must fail.

Most run in lockstep through the server's pure core (``handle`` / ``tick`` at chosen times: exact,
no sockets, no timing), with :class:`tests.pa10_peer.LockstepPeer` as the real client and an
attacker who does not hold the key (and, being off the path, never sees what the server sends to
others). The client-side ones use the real client and server on 127.0.0.1 and wait on conditions
with generous deadlines. Each asserts that the arm stayed still (or stayed the real client's), that
the attempt was counted, and that nothing was answered to it.
"""

from __future__ import annotations

import contextlib
import os
import socket
import threading
import time
from typing import Any

import numpy as np
import pytest

from depthservo.hal.clock import SimClock
from depthservo.hal.drivers import pa10_auth as pa
from depthservo.hal.drivers import pa10_protocol as pp
from depthservo.hal.drivers.pa10_backend import ArmBackend
from depthservo.hal.drivers.pa10_client import PA10UdpArm
from depthservo.hal.errors import ConfigError, DeviceFault
from depthservo.hal.interfaces import LifecycleState
from depthservo.hal.robot_models import pa10
from depthservo.sim_backends.peers.kinematic_arm import KinematicArm
from depthservo.sim_backends.peers.pa10_server import PA10BridgeServer
from tests.cli import run_cli
from tests.pa10_peer import CLIENT, KEY, LockstepPeer

pytestmark = pytest.mark.hil

Q0 = [0.0, 0.5, 0.0, 1.2, 0.0, 0.8, 0.0]
ATTACKER = ("127.0.0.1", 45000)
#: Deadline of condition waits in wall time (s): a loaded 2-core machine stalls threads.
DEADLINE_S = 10.0
WRONG = bytes(32)  # the attacker's guess at the key
FAST = (0.3,) * 7


def _lockstep(insecure: bool = False, **kw: Any) -> tuple[PA10BridgeServer, KinematicArm, SimClock]:
    clock = SimClock()
    karm = KinematicArm("pa10", pa10(), clock=clock, q0=Q0)
    key = None if insecure else KEY
    return PA10BridgeServer(ArmBackend(karm), key=key, insecure=insecure, **kw), karm, clock


def _peer(server: PA10BridgeServer, insecure: bool = False, addr: tuple[str, int] = CLIENT) -> LockstepPeer:
    return LockstepPeer(server, addr, psk=b"" if insecure else KEY)


def _sent_to(out: list[tuple[bytes, Any]], addr: tuple[str, int]) -> int:
    return sum(len(d) for d, dest in out if dest == addr)


@pytest.mark.parametrize("insecure", [False, True], ids=["keyed", "insecure"])
def test_forged_source_and_blind_sequence_guesses_do_not_move_the_arm(insecure: bool) -> None:
    server, karm, _ = _lockstep(insecure)
    peer = _peer(server, insecure).open(0.0)
    peer.send(pp.Stop(), 0.0)
    # the attacker forges the client's address and guesses sequence numbers around the client's;
    # it has no session key: not in keyed mode (no pre-shared key), not in insecure mode (the
    # server's nonce went to the client, off the attacker's path)
    guesses = [peer.seq + d for d in (1, 2, 3, 10, 100, 1000)] + [peer.seq - 1, peer.seq + 2**31 - 1]
    answered = []
    for i, seq in enumerate(guesses):
        guessed_keys = (WRONG, pa.session_key(b"", peer.nonce, bytes(16)), pa.handshake_key(peer.psk))
        for key in guessed_keys:
            forged = peer.datagram(pp.JointVelocity(FAST), seq=seq, key=key)
            answered += server.handle(forged, CLIENT, 0.001 * (i + 1))
    assert answered == []  # nothing is answered to what does not verify
    assert np.allclose(karm._qd, 0.0)  # the arm is still
    assert server.counters["bad_tags"] == 3 * len(guesses) and server.counters["commands"] == 0
    # and the real client still commands it
    peer.send(pp.JointVelocity((0.01,) * 7), 0.01)
    assert np.all(karm._qd > 0)


@pytest.mark.parametrize("insecure", [False, True], ids=["keyed", "insecure"])
def test_forged_bye_then_the_attackers_hello_and_enable_do_not_hand_the_arm_over(insecure: bool) -> None:
    server, karm, _ = _lockstep(insecure, session_timeout_s=1.0)
    peer = _peer(server, insecure).open(0.0)
    session = server.session
    # a forged BYE from the client's address (the attacker cannot tag it with the session key)
    out = server.handle(peer.datagram(pp.Bye(), key=WRONG), CLIENT, 0.01)
    assert out == [] and server.session is session and session is not None and session.enabled
    # the attacker's own HELLO and ENABLE
    attacker = _peer(server, insecure, ATTACKER)
    attacker.psk = WRONG if not insecure else b""  # keyed: it does not have the key
    replies = attacker.hello(0.02)
    if insecure:  # anyone may say HELLO, but the session is live: BUSY
        assert isinstance(replies[0], pp.Error) and replies[0].code == pp.ErrorCode.BUSY
    else:  # a HELLO without the key is not even answered
        assert replies == [] and server.counters["bad_tags"] == 2
    enable = attacker.datagram(pp.Enable(True), key=pa.session_key(attacker.psk, attacker.nonce, bytes(16)))
    assert server.handle(enable, ATTACKER, 0.03) == []
    attacker.key = pa.session_key(attacker.psk, attacker.nonce, bytes(16))
    assert server.handle(attacker.datagram(pp.JointVelocity(FAST)), ATTACKER, 0.03) == []
    # the session is still the client's, and the arm obeys only it
    assert server.session is session and session.addr == CLIENT
    assert np.allclose(karm._qd, 0.0)
    peer.send(pp.JointVelocity((0.01,) * 7), 0.04)
    assert np.all(karm._qd > 0) and server.counters["sessions"] == 1


def test_replayed_and_forged_hellos_do_not_reset_the_live_session() -> None:
    server, karm, _ = _lockstep()
    old = _peer(server).open(0.0)
    old_hello = old.datagram(pp.Hello(old.nonce, name="lockstep"), seq=1)  # as an eavesdropper saw it
    old.send(pp.Bye(), 0.01)
    peer = _peer(server).open(0.02)
    session = server.session
    peer.send(pp.JointVelocity((0.01,) * 7), 0.03)
    # a HELLO of an earlier session, replayed from the client's address: it verifies (it was the
    # client's), but only offers a pending session that the attacker cannot confirm
    out = server.handle(old_hello, CLIENT, 0.04)
    assert len(out) == 1 and server.session is session and session is not None and session.enabled
    # the same HELLO again and again: one pending session, the live one untouched
    for k in range(20):
        server.handle(old_hello, CLIENT, 0.05 + 0.001 * k)
    assert server.counters["handshakes"] == 3  # old, peer, the replayed one (re-offered, not re-made)
    # a forged HELLO with a new nonce (no key): not answered
    forged = peer.datagram(pp.Hello(pa.new_nonce()), key=WRONG)
    assert server.handle(forged, CLIENT, 0.08) == []
    # the session and its commands are intact
    assert server.session is session and np.all(karm._qd > 0)
    peer.send(pp.Stop(), 0.09)
    assert np.allclose(karm._qd, 0.0) and server.counters["sessions"] == 2


def test_a_sequence_jump_is_refused_and_the_real_commands_keep_going() -> None:
    server, karm, clock = _lockstep()
    peer = _peer(server).open(0.0)
    # even tagged with the session key (a confused or compromised client), a STOP 2^31 - 1 ahead
    # is beyond the window: refused, so it cannot make every later command look stale
    jump = peer.datagram(pp.Stop(), seq=(peer.seq + 2**31 - 1) % pp.SEQ_MOD, ack=True)
    assert peer.read(server.handle(jump, CLIENT, 0.0)) == []
    assert server.counters["seq_out_of_window"] == 1
    applied = 0
    for k in range(20):
        clock.advance(0.01)
        replies = peer.send(pp.JointVelocity((0.01 * (k + 1),) * 7), 0.01 * (k + 1), ack=True)
        applied += sum(1 for m in replies if isinstance(m, pp.Ack) and m.code == pp.ErrorCode.OK)
    assert applied == 20 and server.counters["stale_commands"] == 0
    assert np.all(karm._qd > 0)


@pytest.mark.parametrize("insecure", [False, True], ids=["keyed", "insecure"])
def test_no_state_stream_for_a_forged_source_no_amplification(insecure: bool) -> None:
    server, _, _ = _lockstep(insecure)
    victim = ("127.0.0.1", 46000)
    attacker = _peer(server, insecure, victim)  # forges the victim's address
    if not insecure:
        attacker.psk = WRONG
    sent = 0
    hello = attacker.datagram(pp.Hello(attacker.nonce))
    guessed = pa.session_key(attacker.psk, attacker.nonce, bytes(16))  # it never saw the server's nonce
    request = attacker.datagram(pp.StateRequest(500), key=guessed)
    to_victim = 0
    for data in (hello, request):
        sent += len(data)
        to_victim += _sent_to(server.handle(data, victim, 0.0), victim)
    for k in range(1, 1001):  # one second of the server's ticks
        to_victim += _sent_to(server.tick(0.001 * k), victim)
    assert server.session is None  # never confirmed: the attacker did not see the server's nonce
    if insecure:  # one VERSION answers a HELLO anyone can make: about 1x, never a stream
        assert 0 < to_victim <= 1.5 * sent
    else:  # a HELLO without the key is not answered at all
        assert to_victim == 0


def test_a_flood_costs_little_and_leaves_the_real_session_alone() -> None:
    """15,000 junk datagrams in one second (simulated): from one stranger, from spoofed sources,
    and forged from the client's own address; the client's heartbeats and commands keep going."""
    server, karm, clock = _lockstep(heartbeat_timeout_s=0.075)
    peer = _peer(server).open(0.0)
    rng = np.random.default_rng(0)
    junk = [bytes(rng.integers(0, 256, int(rng.integers(20, 120)), dtype=np.uint8)) for _ in range(32)]
    forged = [peer.datagram(pp.JointVelocity(FAST), seq=peer.seq + 5 + i, key=WRONG) for i in range(32)]
    answered_to_junk = 0
    n = 15_000
    for i in range(n):
        t = i / n
        if i % 3 == 0:
            data, addr = junk[i % 32], ATTACKER
        elif i % 3 == 1:
            data, addr = junk[i % 32], (f"10.{i % 200}.{i // 200 % 200}.1", 4000)
        else:
            data, addr = forged[i % 32], CLIENT
        answered_to_junk += len(server.handle(data, addr, t))
        if i % 150 == 0:  # every 10 ms the real client: a command (a heartbeat too), and the tick
            clock.set(t)
            peer.send(pp.JointVelocity((0.01,) * 7), t)
            server.tick(t)
    c = server.counters
    assert answered_to_junk == 0
    assert c["heartbeat_timeouts"] == 0 and server.session is not None and server.session.enabled
    assert c["commands"] == n // 150 and np.all(karm._qd > 0)
    # most junk from strangers is dropped before it is even parsed; every datagram is counted
    assert c["rate_limited"] + c["rate_limited_global"] >= 2 * n // 3 - 2 * 50 - 2000
    refused = c["rate_limited"] + c["rate_limited_global"] + c["bad_datagrams"] + c["bad_tags"]
    refused += c["wrong_link"] + c["bad_version"]
    assert refused == n
    stranger = server.sources[ATTACKER]
    assert stranger.datagrams == n // 3 and stranger.rate_limited >= n // 3 - 150


# -- the client side (real sockets on 127.0.0.1) -------------------------------------------------
def _wait(pred: Any, timeout: float = DEADLINE_S) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.005)
    return bool(pred())


def _live_pair(**client: Any) -> tuple[PA10BridgeServer, ArmBackend, PA10UdpArm]:
    backend = ArmBackend(KinematicArm("pa10", pa10(), q0=Q0))
    server = PA10BridgeServer(backend, key=KEY, heartbeat_timeout_s=1.0, command_timeout_s=1.0).start()
    host, port = server.address
    params = PA10UdpArm.Params(host=host, port=port, state_timeout_s=1.0, **client)
    arm = PA10UdpArm("pa10", params, key=KEY)
    arm.connect()
    arm.activate()
    return server, backend, arm


def test_the_client_drops_strangers_forgeries_and_sequence_jumps() -> None:
    server, _, arm = _live_pair()
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger.bind(("127.0.0.1", 0))
    try:
        client_addr = arm._sock.getsockname()
        bogus = pp.State(pp.StateFlags.ENABLED, 0, (9.0,) * 7, (0.0,) * 7)
        # a stranger's STATE, even well formed and tagged: not from the server's address
        for key in (WRONG, KEY):
            stranger.sendto(pp.encode(bogus, 1, key=key), client_addr)
        assert _wait(lambda: arm.counters["foreign_datagrams"] >= 2)
        # what a forged source address would deliver (the server's address): nothing verifies
        server_addr = arm._server_addr
        forged = [
            pp.encode(bogus, (arm._rx.newest or 0) + 1, key=WRONG),  # the next sequence number
            pp.encode(bogus, (arm._rx.newest or 0) + 2**31 - 1, key=WRONG),  # a sequence jump
            pp.encode(pp.Error(pp.ErrorCode.NO_SESSION, 0, "forged"), 5, key=WRONG),
            pp.encode(pp.Error(pp.ErrorCode.HEARTBEAT_TIMEOUT, 0, "forged"), 6, key=WRONG),
        ]
        for data in forged:
            arm.handle_datagram(data, server_addr)
        assert arm.counters["bad_tags"] == len(forged)
        # the client goes on: no fault, its states are the server's, its commands still applied
        assert arm.fault is None and arm.state == LifecycleState.ACTIVE
        q0 = arm.joint_state().position
        assert np.all(q0 < 5.0)

        def moving() -> bool:
            arm.set_joint_velocity([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3])
            return bool(arm.joint_state().position[6] > q0[6] + 0.01)

        assert _wait(moving)
        arm.stop()
    finally:
        stranger.close()
        arm.close()
        server.stop()


def test_the_client_notices_when_its_commands_stop_being_applied() -> None:
    """The v1 attack's effect (a forged jump made every real command STALE at the server, silently)
    reproduced in the server's state: the client sees its commands unapplied in the state stream
    and stops with a typed error."""
    server, backend, arm = _live_pair(command_ack_timeout_s=0.3)
    try:
        arm.set_joint_velocity([0.0] * 7)
        with server._lock:
            s = server.session
            assert s is not None
            s.last_motion_seq = (arm._seq + 2**31 - 1) % pp.SEQ_MOD  # every later command is stale

        def faulted() -> bool:
            if arm.fault is None:
                with contextlib.suppress(Exception):  # the fault may race the command
                    arm.set_joint_velocity([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.2])
            return arm.fault is not None

        assert _wait(faulted)
        assert isinstance(arm.fault, DeviceFault) and "applied none" in str(arm.fault)
        assert arm.counters["unacknowledged_commands"] == 1
        assert server.counters["stale_commands"] > 0 and server.counters["commands"] == 0
        assert np.allclose(backend.joint_state()[1], 0.0)  # the stale commands never moved it
        # recover() + activate(): a new session (new handshake), commands applied again
        arm.recover()
        arm.activate()
        q0 = arm.joint_state().position

        def moving() -> bool:
            arm.set_joint_velocity([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3])
            return bool(arm.joint_state().position[6] > q0[6] + 0.01)

        assert _wait(moving) and server.counters["sessions"] == 2
        arm.stop()
    finally:
        arm.close()
        server.stop()


def test_a_real_flood_keeps_the_arm_safe_and_is_counted() -> None:
    """15,000 junk datagrams as fast as this machine sends them, while the client commands: the
    arm is either still commanded by the client or stopped by the server; nothing answers the junk."""
    server, backend, arm = _live_pair()
    flooder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    flooder.bind(("127.0.0.1", 0))
    flood_addr = flooder.getsockname()
    stop = threading.Event()
    sent = [0]

    def flood() -> None:
        junk = [os.urandom(64) for _ in range(16)]
        for i in range(15_000):
            if stop.is_set():
                break
            try:
                flooder.sendto(junk[i % 16], server.address)
                sent[0] += 1
            except OSError:
                pass

    thread = threading.Thread(target=flood, daemon=True)
    try:
        thread.start()
        while thread.is_alive():
            try:
                arm.set_joint_velocity([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.05])
            except Exception:  # a heartbeat lost to the flood is a typed fault: the arm stops
                break
            time.sleep(0.01)
        thread.join(DEADLINE_S)
        # whatever happened, it is safe: commanded by the client, or stopped by the server
        if arm.fault is not None:
            assert _wait(lambda: np.allclose(backend.joint_state()[1], 0.0, atol=1e-6))
        else:
            assert arm.state == LifecycleState.ACTIVE
        arm.stop()
        assert _wait(lambda: flood_addr in server.sources and server.sources[flood_addr].datagrams > 0)
        src = server.sources[flood_addr]
        assert src.rate_limited + src.bad == src.datagrams  # every one refused and counted
        assert src.datagrams <= sent[0] == 15_000
    finally:
        stop.set()
        flooder.close()
        arm.close()
        server.stop()


# -- options ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "args, flag",
    [
        (["--heartbeat-timeout-ms", "nan"], "--heartbeat-timeout-ms"),
        (["--heartbeat-timeout-ms", "-5"], "--heartbeat-timeout-ms"),
        (["--heartbeat-timeout-ms", "inf"], "--heartbeat-timeout-ms"),
        (["--heartbeat-timeout-ms", "1e9"], "--heartbeat-timeout-ms"),
        (["--state-rate-max", "-1"], "--state-rate-max"),
        (["--port", "70000"], "--port"),
        (["--host", "999.1.1.1"], "--host"),
        (["--duration", "nan"], "--duration"),
        ([], "--key-file FILE"),
    ],
)
def test_every_bridge_option_is_checked_with_a_one_line_error(args: list[str], flag: str) -> None:
    extra = [] if not args else ["--insecure"]
    proc = run_cli("pa10-bridge", "--kinematic", *extra, *args, timeout=60.0)
    assert proc.returncode == 1, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and flag in lines[0] and "Traceback" not in proc.stderr, proc.stderr


def test_a_client_without_key_or_insecure_is_refused_and_insecure_warns(
    caplog: pytest.LogCaptureFixture,
) -> None:
    arm = PA10UdpArm("pa10", PA10UdpArm.Params(port=9))
    with pytest.raises(ConfigError, match="key_file"):
        arm.connect()
    arm.close()
    with pytest.raises(ConfigError, match="not both"):
        PA10UdpArm("pa10", PA10UdpArm.Params(port=9, insecure=True, key_file="x")).connect()
    backend = ArmBackend(KinematicArm("pa10", pa10(), q0=Q0))
    server = PA10BridgeServer(backend, insecure=True, heartbeat_timeout_s=1.0).start()
    host, port = server.address
    try:
        with caplog.at_level("WARNING"):
            params = PA10UdpArm.Params(host=host, port=port, insecure=True, state_timeout_s=1.0)
            client = PA10UdpArm("pa10", params)
            client.connect()
        assert "INSECURE" in caplog.text and "anyone" in caplog.text
        assert client.joint_state().position.shape == (7,)
        client.close()
    finally:
        server.stop()
    with pytest.raises(ConfigError, match="pre-shared key"):
        PA10BridgeServer(backend)
    with pytest.raises(ConfigError, match="not both"):
        PA10BridgeServer(backend, key=KEY, insecure=True)
