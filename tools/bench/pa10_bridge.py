"""``depthservo bench pa10-bridge``: round trip of a command through the PA-10 UDP bridge.

A bridge server (depthservo.sim_backends.peers.pa10_server) serves a kinematic PA-10 on 127.0.0.1; a client
socket opens an authenticated session (HELLO, VERSION, ENABLE; protocol v2, every datagram tagged)
and then sends commands with ACK_REQUESTED one at a time, timing each from ``sendto`` to the
matching ACK (time.perf_counter). Two commands are measured: JOINT_VELOCITY (``median_rtt_ms``,
``p99_rtt_ms``) and END-EFFECTOR VELOCITY, which the server resolves through the damped Jacobian
inverse (``ee_median_rtt_ms``, ``ee_p99_rtt_ms``). Goal: a median command round trip <= 1 ms on
loopback (the seed measured 9.14 ms of network transmission per step, Table 1 of 003).

The cost of junk, in the server's pure core (no socket): microseconds of ``handle`` per datagram
of a flood from one stranger (``flood_stranger_us``: rate limited before parsing), of forged but
well-formed datagrams from the session's own address (``flood_forged_us``: one CRC and one HMAC
each), and of random datagrams from spoofed sources (``flood_spoofed_us``: the global budget).
"""

from __future__ import annotations

import socket
import time

import numpy as np

from depthservo.hal.drivers import pa10_auth as pa
from depthservo.hal.drivers import pa10_protocol as pp
from depthservo.hal.drivers.pa10_backend import ArmBackend
from depthservo.hal.robot_models import pa10
from depthservo.sim_backends.peers.kinematic_arm import KinematicArm
from depthservo.sim_backends.peers.pa10_server import PA10BridgeServer

Q0 = [0.0, 0.5, 0.0, 1.2, 0.0, 0.8, 0.0]


KEY = bytes(range(32))


class _Client:
    def __init__(self, server: tuple[str, int]) -> None:
        self.server = server
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.seq = 0
        self.lost = 0
        self.nonce = pa.new_nonce()
        self.key: bytes | None = None

    def _decode(self, raw: bytes) -> pp.Packet:
        d = pp.parse(raw)
        if self.key is None and d.msg_type == pp.MsgType.VERSION:
            offer = pp.message_of(d).message
            assert isinstance(offer, pp.Version)
            self.key = pa.session_key(KEY, self.nonce, offer.nonce)
        pp.verify(d, self.key or b"")
        return pp.message_of(d)

    def request(self, msg: pp.Message) -> float | None:
        """Send ``msg`` asking for an ACK; the round trip in seconds, or None when lost."""
        self.seq += 1
        key = pa.handshake_key(KEY) if isinstance(msg, pp.Hello) else self.key
        assert key is not None
        data = pp.encode(msg, self.seq, time.monotonic_ns(), pp.Flags.ACK_REQUESTED, key=key)
        t0 = time.perf_counter()
        self.sock.sendto(data, self.server)
        while True:
            try:
                raw, _ = self.sock.recvfrom(pp.MAX_DATAGRAM + 1)
            except TimeoutError:
                self.lost += 1
                return None
            try:
                pkt = self._decode(raw)
            except pp.ProtocolError:
                continue
            if isinstance(pkt.message, pp.Ack) and pkt.message.seq == self.seq:
                return time.perf_counter() - t0
            if isinstance(pkt.message, pp.Version) and isinstance(msg, pp.Hello):
                return time.perf_counter() - t0

    def close(self) -> None:
        self.sock.close()


def _stats(samples: list[float]) -> tuple[float, float]:
    arr = np.array(samples) * 1e3
    return float(np.median(arr)), float(np.percentile(arr, 99))


def flood_cost_us(n: int) -> dict[str, float]:
    """Microseconds of the server's ``handle`` per junk datagram (pure core, simulated time)."""
    from depthservo.hal.clock import SimClock

    arm = KinematicArm("pa10", pa10(), clock=SimClock(), q0=Q0)
    server = PA10BridgeServer(ArmBackend(arm), key=KEY, heartbeat_timeout_s=1.0)
    me = ("127.0.0.1", 40000)
    nonce = pa.new_nonce()
    out = server.handle(pp.encode(pp.Hello(nonce, name="bench"), 1, key=pa.handshake_key(KEY)), me, 0.0)
    key = _session(out[0][0], nonce)
    pp.decode(out[0][0], key)  # the VERSION verifies with the session key
    server.handle(pp.encode(pp.Heartbeat(), 2, key=key), me, 0.0)  # confirms the session
    rng = np.random.default_rng(0)
    junk = [bytes(rng.integers(0, 256, 60, dtype=np.uint8)) for _ in range(64)]
    forged = [pp.encode(pp.JointVelocity((0.5,) * 7), 10 + i, key=bytes(32)) for i in range(64)]
    cases = {
        "flood_stranger_us": [(junk[i % 64], ("10.0.0.9", 5000)) for i in range(n)],
        "flood_forged_us": [(forged[i % 64], me) for i in range(n)],
        "flood_spoofed_us": [(junk[i % 64], (f"10.1.{i // 250 % 250}.{i % 250}", 5000)) for i in range(n)],
    }
    costs: dict[str, float] = {}
    t = 0.01
    for name, datagrams in cases.items():
        t0 = time.perf_counter()
        for data, addr in datagrams:
            server.handle(data, addr, t)
            t += 1.0 / 15000.0  # the flood of the attack: 15,000 datagrams/s
        costs[name] = (time.perf_counter() - t0) / n * 1e6
    arm.close()
    return costs


def _session(version_datagram: bytes, nonce: bytes) -> bytes:
    offer = pp.message_of(pp.parse(version_datagram)).message
    assert isinstance(offer, pp.Version)
    return pa.session_key(KEY, nonce, offer.nonce)


def run(quick: bool = False) -> dict[str, object]:
    n = 300 if quick else 3000
    arm = KinematicArm("pa10", pa10(), q0=Q0)
    server = PA10BridgeServer(ArmBackend(arm), "127.0.0.1", 0, key=KEY, heartbeat_timeout_s=1.0).start()
    client = _Client(server.address)
    try:
        client.request(pp.Hello(client.nonce, name="bench"))
        client.request(pp.Enable(True))
        joint, ee = [], []
        for i in range(n + 20):
            s = 0.05 * np.sin(i / 50.0)
            rtt = client.request(pp.JointVelocity((s, -s, s, -s, s, -s, s)))
            if rtt is not None and i >= 20:  # skip warm-up
                joint.append(rtt)
            rtt = client.request(pp.EEVelocity(pp.TwistFrame.BASE, (s, 0.0, -s, 0.0, 0.0, 0.0)))
            if rtt is not None and i >= 20:
                ee.append(rtt)
        client.request(pp.Stop())
        med, p99 = _stats(joint)
        ee_med, ee_p99 = _stats(ee)
        return {
            "median_rtt_ms": med,
            "p99_rtt_ms": p99,
            "ee_median_rtt_ms": ee_med,
            "ee_p99_rtt_ms": ee_p99,
            "mean_rtt_ms": float(np.mean(joint) * 1e3),
            "max_rtt_ms": float(np.max(joint) * 1e3),
            "commands": len(joint) + len(ee),
            "lost": client.lost,
            "goal_median_rtt_ms": 1.0,
            "seed_network_ms": 9.14,
            **flood_cost_us(2000 if quick else 15000),
        }
    finally:
        client.close()
        server.stop()
        arm.close()
