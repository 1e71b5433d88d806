"""The PA-10 UDP bridge server (protocol v2: docs/pa10_udp_protocol.md, hal.drivers.pa10_protocol).

It runs beside the arm's controller and drives a :class:`depthservo.hal.drivers.pa10_backend.PA10Backend`:
the vendor-library adapter on the controller PC, or :class:`~depthservo.hal.drivers.pa10_backend.ArmBackend`
around any hal Arm (the simulated PA-10 ``sim.pa10``, or :class:`.kinematic_arm.KinematicArm`).
Started by ``depthservo pa10-bridge``.

Rules it enforces:

* authentication (:mod:`depthservo.hal.drivers.pa10_auth`): a HELLO must be tagged with the
  pre-shared key; it is answered with VERSION (the server's nonce) and opens a *pending* session,
  which replaces the live one only when the client proves it holds the new session key (its first
  datagram tagged with it). Nothing that does not verify is answered: forged datagrams, replayed
  HELLOs (they only ever open a pending session), senders with a forged address (they never see
  the nonce), so the state stream only ever goes to an authenticated session (no amplification);
* one controlling session at a time; a HELLO from another address while the session is live is
  refused with ERROR BUSY;
* replay protection per link (:class:`~depthservo.hal.drivers.pa10_auth.ReplayWindow`): a
  sequence number is accepted once, and at most ``seq_window_ahead`` ahead of the newest;
* motion messages (EE_VELOCITY, JOINT_VELOCITY, STOP) one not newer than the newest motion message
  applied is stale (a late, reordered datagram) and is dropped -- except STOP, always obeyed;
* liveness: any authenticated datagram of the session counts as a heartbeat; when none arrives
  for ``heartbeat_timeout_s`` (default 75 ms) the server stops the arm, disables motion until the
  next ENABLE, and tells the client (ERROR HEARTBEAT_TIMEOUT); when motion commands stop for
  ``command_timeout_s`` while moving, it stops the arm (the backend's own watchdog too);
* cost of junk: datagrams that are not from the live session's address spend a token of their
  source's bucket (``source_rate_hz``, ``source_burst``) and of a global one before anything is
  parsed; without a token they are dropped and counted (``rate_limited``); every source is
  counted (:attr:`PA10BridgeServer.sources`). Malformed datagrams (truncated, oversize, bad magic,
  CRC, length, payload) are counted and dropped; nothing a client sends can raise in the loop.
"""

from __future__ import annotations

import ipaddress
import logging
import math
import socket
import threading
import time
from collections import Counter, OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from depthservo.hal.drivers import pa10_auth as pa
from depthservo.hal.drivers import pa10_protocol as pp
from depthservo.hal.drivers.pa10_backend import PA10Backend
from depthservo.hal.errors import ConfigError, DepthServoError, ProtocolError
from depthservo.hal.ratelog import RateLimitedLog

log = logging.getLogger(__name__)
Address = tuple[str, int]
Outgoing = list[tuple[bytes, Address]]
_MAX_PENDING = 16
_MAX_SOURCES = 4096
_RCVBUF = 1 << 20


@dataclass
class Session:
    """The live, authenticated session."""

    addr: Address
    client_nonce: bytes
    server_nonce: bytes
    key: bytes
    last_seen: float
    name: str = ""
    tx_seq: int = 0
    rx: pa.ReplayWindow = field(default_factory=pa.ReplayWindow)
    enabled: bool = False
    last_motion_seq: int | None = None
    last_motion_t: float = 0.0
    moving: bool = False
    state_period: float = 0.0
    next_state_t: float = 0.0
    heartbeat_lost: bool = False


@dataclass
class Pending:
    """A session offered in VERSION, not yet confirmed by a datagram tagged with its key."""

    addr: Address
    client_nonce: bytes
    server_nonce: bytes
    key: bytes
    created: float
    name: str
    tx_seq: int


@dataclass
class SourceStats:
    """What one source address sent (bounded table, least recently seen evicted)."""

    datagrams: int = 0
    rate_limited: int = 0
    bad: int = 0
    tokens: float = 0.0
    t: float = 0.0


def check_host(host: str, what: str = "--host") -> str:
    """An IPv4/IPv6 address or a host name that resolves; a one-line ConfigError otherwise."""
    if not isinstance(host, str) or not host or len(host) > 253:
        raise ConfigError("", what, f"{host!r} is not a host name or address")
    try:
        ipaddress.ip_address(host)
        return host
    except ValueError:
        pass
    labels = host.split(".")
    if all(label.isdigit() for label in labels):
        raise ConfigError("", what, f"{host!r} is not a valid IP address (each part 0..255)")
    try:
        socket.getaddrinfo(host, None, socket.AF_INET, socket.SOCK_DGRAM)
    except (OSError, UnicodeError) as exc:
        raise ConfigError("", what, f"{host!r} does not resolve: {exc}") from None
    return host


def _number(value: object, what: str, lo: float, hi: float, unit: str, integer: bool = False) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if ok and integer:
        ok = float(value).is_integer()  # type: ignore[arg-type]
    if not ok or not lo <= value <= hi:  # type: ignore[operator]
        kind = "an integer" if integer else "a number"
        raise ConfigError("", what, f"must be {kind} of {unit} in [{lo:g}, {hi:g}], got {value!r}")
    return float(value)  # type: ignore[arg-type]


class PA10BridgeServer:
    """UDP bridge server; ``handle``/``tick`` are the pure core, ``start`` runs it on a socket.

    ``key``: the pre-shared key (:func:`depthservo.hal.drivers.pa10_auth.read_key`); or
    ``insecure=True`` (no key: logged as a warning, see the module doc of pa10_auth).
    """

    def __init__(
        self,
        backend: PA10Backend,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        key: bytes | None = None,
        insecure: bool = False,
        heartbeat_timeout_s: float = 0.075,
        command_timeout_s: float = 0.1,
        session_timeout_s: float = 1.0,
        tick_s: float = 0.002,
        max_state_rate_hz: int = 500,
        source_rate_hz: float = 100.0,
        source_burst: int = 50,
        global_rate_hz: float = 2000.0,
        seq_window_ahead: int = 4096,
        sock: Any = None,
        name: str = "pa10-bridge",
    ) -> None:
        self.heartbeat_timeout_s = _number(heartbeat_timeout_s, "heartbeat timeout", 0.005, 10.0, "seconds")
        self.command_timeout_s = _number(command_timeout_s, "command timeout", 0.001, 60.0, "seconds")
        self.session_timeout_s = _number(session_timeout_s, "session timeout", 0.01, 3600.0, "seconds")
        self.tick_s = _number(tick_s, "tick", 1e-4, 1.0, "seconds")
        self.max_state_rate_hz = int(_number(max_state_rate_hz, "state rate", 1, 1000, "Hz", integer=True))
        self.source_rate_hz = _number(source_rate_hz, "source rate", 1.0, 1e6, "datagrams/s")
        self.source_burst = int(_number(source_burst, "source burst", 1, 1e6, "datagrams", integer=True))
        self.global_rate_hz = _number(global_rate_hz, "global rate", 1.0, 1e7, "datagrams/s")
        self.seq_window_ahead = int(_number(seq_window_ahead, "sequence window", 1, 2**31 - 1, "", True))
        if sock is None:
            check_host(host)
            _number(port, "port", 0, 65535, "a UDP port", integer=True)
        if insecure and key is not None:
            raise ConfigError("", "pa10-bridge", "give a key or insecure, not both")
        if not insecure and key is None:
            raise ConfigError(
                "", "pa10-bridge", "needs a pre-shared key (--key-file FILE; docs/security.md) or insecure"
            )
        if key is not None and len(key) < pa.MIN_KEY_SIZE:
            raise ConfigError("", "pa10-bridge key", f"is {len(key)} bytes; at least {pa.MIN_KEY_SIZE}")
        self.insecure = insecure
        self._psk = b"" if key is None else bytes(key)
        self._hello_key = pa.handshake_key(self._psk)
        self.backend = backend
        self.host, self.port = host, port
        self.name = name
        self.session: Session | None = None
        self.counters: Counter[str] = Counter()
        self.sources: OrderedDict[Address, SourceStats] = OrderedDict()
        self._pending: OrderedDict[Address, Pending] = OrderedDict()
        self._global_tokens = float(self.source_burst)
        self._global_t = 0.0
        self._warn = RateLimitedLog(log, period_s=5.0, burst=3)
        self._sock = sock
        self._own_socket = sock is None
        self._refusal_seq = _random_seq()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.RLock()

    # -- running ---------------------------------------------------------------------------
    @property
    def address(self) -> Address:
        if self._sock is None:
            return (self.host, self.port)
        name = self._sock.getsockname()
        return (str(name[0]), int(name[1]))

    def start(self) -> PA10BridgeServer:
        if self._thread is not None:
            return self
        if self._sock is None:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF)  # absorb bursts
                sock.bind((self.host, self.port))
            except OSError as exc:
                sock.close()
                why = f"cannot listen on udp://{self.host}:{self.port}: {exc.strerror or exc}"
                raise ConfigError("", "pa10-bridge", why) from None
            self._sock = sock
        self._sock.settimeout(self.tick_s)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
        self._thread.start()
        if self.insecure:
            log.warning(
                "%s: INSECURE: no pre-shared key; anyone who can reach udp://%s:%d can open a session "
                "and move the arm (see docs/security.md)",
                self.name,
                *self.address,
            )
        log.info("%s: serving %s on udp://%s:%d", self.name, self.backend.name, *self.address)
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        with self._lock:
            try:
                self.backend.stop()
            except DepthServoError as exc:
                log.warning("%s: stop on shutdown: %s", self.name, exc)
        if self._sock is not None and self._own_socket:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> PA10BridgeServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def serve_forever(self) -> None:
        """Run in the calling thread until KeyboardInterrupt (the command-line server)."""
        self.start()
        try:
            while self._thread is not None and self._thread.is_alive():
                self._thread.join(0.5)
        finally:
            self.stop()

    def _run(self) -> None:
        sock = self._sock
        next_tick = time.monotonic()
        while not self._stop.is_set():
            try:
                data, addr = sock.recvfrom(pp.MAX_DATAGRAM + 1)
            except (TimeoutError, BlockingIOError):
                data, addr = None, None
            except OSError as exc:
                if self._stop.is_set():
                    break
                log.debug("%s: recv: %s", self.name, exc)
                data, addr = None, None
            now = time.monotonic()
            out: Outgoing = []
            try:
                if data is not None:
                    out += self.handle(data, addr, now)
                if now >= next_tick:
                    out += self.tick(now)
                    next_tick = now + self.tick_s
            except Exception:  # the server loop must survive anything
                log.exception("%s: internal error", self.name)
            for payload, dest in out:
                try:
                    sock.sendto(payload, dest)
                    self.counters["datagrams_out"] += 1
                except OSError as exc:
                    self.counters["send_errors"] += 1
                    log.debug("%s: send: %s", self.name, exc)

    # -- cost of junk ----------------------------------------------------------------------
    def _source(self, addr: Address, now: float) -> SourceStats:
        src = self.sources.get(addr)
        if src is None:
            src = SourceStats(tokens=float(self.source_burst), t=now)
            self.sources[addr] = src
            if len(self.sources) > _MAX_SOURCES:
                self.sources.popitem(last=False)
        else:
            self.sources.move_to_end(addr)
        src.datagrams += 1
        return src

    def _spend(self, src: SourceStats, now: float) -> str | None:
        """Spend a token of the source's bucket and of the global one; else the counter that says
        which budget is exhausted (``rate_limited``: this source's, ``rate_limited_global``)."""
        src.tokens = min(float(self.source_burst), src.tokens + (now - src.t) * self.source_rate_hz)
        src.t = now
        self._global_tokens = min(
            float(self.source_burst) * 4, self._global_tokens + (now - self._global_t) * self.global_rate_hz
        )
        self._global_t = now
        if src.tokens < 1.0:
            return "rate_limited"
        if self._global_tokens < 1.0:
            return "rate_limited_global"
        src.tokens -= 1.0
        self._global_tokens -= 1.0
        return None

    def top_sources(self, n: int = 5) -> list[tuple[Address, SourceStats]]:
        """The sources that sent the most, for reports."""
        return sorted(self.sources.items(), key=lambda kv: -kv[1].datagrams)[:n]

    # -- pure core -------------------------------------------------------------------------
    def _out(self, s: Session | Pending, msg: pp.Message, now: float) -> bytes:
        s.tx_seq = (s.tx_seq + 1) % pp.SEQ_MOD
        return pp.encode(msg, s.tx_seq, int(now * 1e9), key=s.key, link=pa.Link.SERVER)

    def _refuse(self, nonce: bytes, code: pp.ErrorCode, seq: int, text: str, now: float) -> bytes:
        self._refusal_seq = (self._refusal_seq + 1) % pp.SEQ_MOD
        return pp.encode(
            pp.Error(code, seq, text),
            self._refusal_seq,
            int(now * 1e9),
            key=pa.refusal_key(self._psk, nonce),
            link=pa.Link.REFUSAL,
        )

    def _refused(self, counter: str, addr: Address, why: str, src: SourceStats | None = None) -> None:
        """Count a refused datagram; log the 1st, 2nd, 4th, ... and then every 10,000th of each kind."""
        n = self.counters[counter] + 1
        self.counters[counter] = n
        if src is not None:
            src.bad += 1
        if n & (n - 1) == 0 or n % 10_000 == 0:
            self._warn.warning(counter, "%s: %s from %s:%d (%d so far)", self.name, why, addr[0], addr[1], n)

    def handle(self, data: bytes, addr: Address, now: float) -> Outgoing:
        """Process one datagram from ``addr`` at time ``now``; returns the datagrams to send."""
        with self._lock:
            self.counters["datagrams_in"] += 1
            s = self.session
            from_session = s is not None and s.addr == addr
            src = self._source(addr, now)
            if not from_session:
                verdict = self._spend(src, now)
                if verdict is not None:
                    src.rate_limited += 1
                    budget = "this source's" if verdict == "rate_limited" else "the global"
                    self._refused(verdict, addr, f"unauthenticated datagrams over {budget} budget, dropped")
                    return []
            try:
                dgram = pp.parse(data)
            except pp.VersionMismatch as exc:
                self._refused("bad_version", addr, f"another protocol version ({exc}); upgrade it", src)
                return []
            except ProtocolError:
                self._refused("bad_datagrams", addr, "malformed datagram", src)
                return []
            if dgram.link == pa.Link.HELLO:
                return self._hello(dgram, addr, src, now)
            if dgram.link != pa.Link.CLIENT:  # the server's own links: reflected, or a confused peer
                self._refused("wrong_link", addr, f"a {dgram.link.name} datagram sent to the server", src)
                return []
            if s is not None and from_session and self._verifies(dgram, s.key):
                return self._session_datagram(s, dgram, now)
            pending = self._pending.get(addr)
            if pending is not None and self._verifies(dgram, pending.key):
                promoted = self._promote(pending, now)
                return self._session_datagram(promoted, dgram, now) if promoted is not None else []
            self._refused("bad_tags", addr, "unauthenticated datagram (forged, or another session)", src)
            return []

    @staticmethod
    def _verifies(dgram: pp.Datagram, key: bytes) -> bool:
        return pp.authentic(dgram, key)

    def _hello(self, dgram: pp.Datagram, addr: Address, src: SourceStats, now: float) -> Outgoing:
        try:
            pp.verify(dgram, self._hello_key)
            pkt = pp.message_of(dgram)
        except pa.AuthenticationError:
            self._refused("bad_tags", addr, "HELLO with a bad tag (another key, or one side insecure)", src)
            return []
        except ProtocolError:
            self._refused("bad_datagrams", addr, "malformed HELLO", src)
            return []
        msg = pkt.message
        if not isinstance(msg, pp.Hello):
            self.counters["bad_datagrams"] += 1
            return []
        if not msg.min_version <= pp.VERSION <= msg.max_version:
            self.counters["bad_version"] += 1
            text = f"server speaks version {pp.VERSION}, client {msg.min_version}..{msg.max_version}"
            return [(self._refuse(msg.nonce, pp.ErrorCode.BAD_VERSION, pkt.seq, text, now), addr)]
        s = self.session
        if s is not None and s.addr != addr and now - s.last_seen < self.session_timeout_s:
            self.counters["busy"] += 1
            text = f"bridge in use by {s.addr[0]}:{s.addr[1]}"
            return [(self._refuse(msg.nonce, pp.ErrorCode.BUSY, pkt.seq, text, now), addr)]
        if s is not None and s.addr == addr and s.client_nonce == msg.nonce:
            return [(self._out(s, self._version(s.server_nonce), now), addr)]  # a resent HELLO
        pending = self._pending.get(addr)
        if pending is None or pending.client_nonce != msg.nonce:
            server_nonce = pa.new_nonce()
            key = pa.session_key(self._psk, msg.nonce, server_nonce)
            pending = Pending(addr, msg.nonce, server_nonce, key, now, msg.name, _random_seq())
            self._pending[addr] = pending
            self.counters["handshakes"] += 1
            self._expire_pending(now)
        return [(self._out(pending, self._version(pending.server_nonce), now), addr)]

    def _version(self, nonce: bytes) -> pp.Version:
        return pp.Version(
            pp.VERSION,
            self.backend.dof,
            round(self.heartbeat_timeout_s * 1e3),
            self.max_state_rate_hz,
            nonce,
            self.backend.name,
        )

    def _expire_pending(self, now: float) -> None:
        for addr in [a for a, p in self._pending.items() if now - p.created > 5.0]:
            del self._pending[addr]
        while len(self._pending) > _MAX_PENDING:
            self._pending.popitem(last=False)

    def _promote(self, p: Pending, now: float) -> Session | None:
        """The client proved it holds the pending session's key: it becomes the live session."""
        s = self.session
        if s is not None and s.addr != p.addr and now - s.last_seen < self.session_timeout_s:
            self.counters["busy"] += 1
            return None
        if s is not None and s.enabled:
            self._stop_backend()
        del self._pending[p.addr]
        window = pa.ReplayWindow(ahead=self.seq_window_ahead)
        self.session = Session(p.addr, p.client_nonce, p.server_nonce, p.key, now, p.name, p.tx_seq, window)
        self.counters["sessions"] += 1
        log.info(
            "%s: session %s from %s:%d (%s)%s",
            self.name, p.client_nonce[:4].hex(), *p.addr, p.name, " INSECURE" if self.insecure else "",
        )
        return self.session

    def _session_datagram(self, s: Session, dgram: pp.Datagram, now: float) -> Outgoing:
        verdict = s.rx.check(dgram.seq)
        if verdict != "ok":
            self.counters["seq_out_of_window" if verdict == "too_far" else "replayed"] += 1
            return []
        s.rx.accept(dgram.seq)
        s.last_seen = now
        try:
            pkt = pp.message_of(dgram)
        except ProtocolError:
            self.counters["bad_payload"] += 1
            return []
        msg = pkt.message
        code = self._dispatch(s, pkt, msg, now)
        out: Outgoing = []
        if isinstance(code, pp.Error):
            out.append((self._out(s, code, now), s.addr))
            code = code.code
        if pkt.ack_requested:
            out.append((self._out(s, pp.Ack(pkt.seq, int(pkt.msg_type), code), now), s.addr))
        if isinstance(msg, pp.StateRequest) and msg.rate_hz == 0:
            out.append((self._state(s, now), s.addr))
        return out

    def _dispatch(self, s: Session, pkt: pp.Packet, msg: pp.Message, now: float) -> pp.ErrorCode | pp.Error:
        if isinstance(msg, pp.Heartbeat):
            return pp.ErrorCode.OK
        if isinstance(msg, pp.Bye):
            if s.enabled:
                self._stop_backend()
            self.session = None
            self.counters["byes"] += 1
            log.info("%s: session %s from %s:%d ended", self.name, s.client_nonce[:4].hex(), *s.addr)
            return pp.ErrorCode.OK
        if isinstance(msg, pp.StateRequest):
            rate = min(msg.rate_hz, self.max_state_rate_hz)
            s.state_period = 1.0 / rate if rate > 0 else 0.0
            s.next_state_t = now
            return pp.ErrorCode.OK
        if isinstance(msg, pp.Enable):
            return self._enable(s, msg.enable, pkt.seq)
        if pkt.msg_type in pp.MOTION_TYPES:
            return self._motion(s, pkt, msg, now)
        self.counters["unsupported"] += 1
        return pp.Error(pp.ErrorCode.UNSUPPORTED, pkt.seq, f"{pkt.msg_type.name} is server -> client")

    def _enable(self, s: Session, enable: bool, seq: int) -> pp.ErrorCode | pp.Error:
        try:
            if enable:
                self.backend.enable()
                s.enabled, s.heartbeat_lost, s.moving = True, False, False
            else:
                self._stop_backend()
                self.backend.disable()
                s.enabled = False
        except DepthServoError as exc:
            s.enabled = False
            self.counters["backend_faults"] += 1
            return pp.Error(pp.ErrorCode.BACKEND_FAULT, seq, str(exc))
        return pp.ErrorCode.OK

    def _motion(self, s: Session, pkt: pp.Packet, msg: pp.Message, now: float) -> pp.ErrorCode | pp.Error:
        is_stop = isinstance(msg, pp.Stop)
        fresh = s.last_motion_seq is None or pp.seq_newer(pkt.seq, s.last_motion_seq)
        if fresh:
            s.last_motion_seq = pkt.seq
        if is_stop:
            self._stop_backend()
            s.moving = False
            self.counters["stops"] += 1
            return pp.ErrorCode.OK
        if not fresh:
            self.counters["stale_commands"] += 1
            return pp.ErrorCode.STALE
        if not s.enabled:
            self.counters["not_enabled"] += 1
            why = "heartbeat was lost; send ENABLE" if s.heartbeat_lost else "send ENABLE first"
            return pp.Error(pp.ErrorCode.NOT_ENABLED, pkt.seq, why)
        try:
            if isinstance(msg, pp.JointVelocity):
                if len(msg.qd) != self.backend.dof:
                    self.counters["bad_payload"] += 1
                    return pp.Error(
                        pp.ErrorCode.BAD_PAYLOAD, pkt.seq, f"{len(msg.qd)} joints, arm has {self.backend.dof}"
                    )
                qd = np.array(msg.qd)
                self.backend.set_joint_velocity(qd)
                s.moving = bool(np.any(qd != 0.0))
            elif isinstance(msg, pp.EEVelocity):
                frame = "base" if msg.frame == pp.TwistFrame.BASE else "end_effector"
                twist = np.array(msg.twist)
                self.backend.set_end_effector_velocity(twist, frame)
                s.moving = bool(np.any(twist != 0.0))
        except DepthServoError as exc:
            self.counters["backend_faults"] += 1
            self._stop_backend()
            s.moving = False
            return pp.Error(pp.ErrorCode.BACKEND_FAULT, pkt.seq, str(exc))
        s.last_motion_t = now
        self.counters["commands"] += 1
        return pp.ErrorCode.OK

    def _stop_backend(self) -> None:
        try:
            self.backend.stop()
        except DepthServoError as exc:
            self.counters["backend_faults"] += 1
            log.error("%s: stop failed: %s", self.name, exc)

    def _state(self, s: Session, now: float) -> bytes:
        q, qd = self.backend.joint_state()
        st = self.backend.status()
        flags = pp.StateFlags.NONE
        if s.enabled and st.enabled:
            flags |= pp.StateFlags.ENABLED
        if st.moving or s.moving:
            flags |= pp.StateFlags.MOVING
        if st.fault:
            flags |= pp.StateFlags.FAULT
        if st.estop:
            flags |= pp.StateFlags.ESTOP
        if s.heartbeat_lost:
            flags |= pp.StateFlags.HEARTBEAT_LOST
        last = s.last_motion_seq or 0
        return self._out(s, pp.State(flags, last, tuple(q.tolist()), tuple(qd.tolist())), now)

    def tick(self, now: float) -> Outgoing:
        """Periodic work: liveness and command timeouts, the backend's poll, the state stream."""
        with self._lock:
            out: Outgoing = []
            s = self.session
            if s is not None and s.enabled and now - s.last_seen > self.heartbeat_timeout_s:
                self._stop_backend()
                s.enabled, s.moving, s.heartbeat_lost = False, False, True
                self.counters["heartbeat_timeouts"] += 1
                log.warning(
                    "%s: no datagram from %s:%d for %.0f ms: arm stopped",
                    self.name,
                    *s.addr,
                    (now - s.last_seen) * 1e3,
                )
                text = f"no datagram for {(now - s.last_seen) * 1e3:.0f} ms; arm stopped, send ENABLE"
                out.append((self._out(s, pp.Error(pp.ErrorCode.HEARTBEAT_TIMEOUT, 0, text), now), s.addr))
            if s is not None and s.moving and now - s.last_motion_t > self.command_timeout_s:
                self._stop_backend()
                s.moving = False
                self.counters["command_timeouts"] += 1
            try:
                self.backend.poll(now)
            except DepthServoError as exc:
                log.warning("%s: backend poll: %s", self.name, exc)
            if s is not None and s.state_period > 0 and now >= s.next_state_t:
                if now - s.last_seen > self.session_timeout_s:
                    s.state_period = 0.0  # the client is gone: stop streaming
                else:
                    try:
                        out.append((self._state(s, now), s.addr))
                    except DepthServoError as exc:
                        log.warning("%s: state: %s", self.name, exc)
                    s.next_state_t = max(s.next_state_t + s.state_period, now - s.state_period)
            return out


def _random_seq() -> int:
    return int.from_bytes(pa.new_nonce()[:4], "big")
