"""Mitsubishi PA-10 (7 DoF) behind the UDP bridge of seed 003: a hal :class:`Arm` over UDP.

Protocol: docs/pa10_udp_protocol.md (:mod:`depthservo.hal.drivers.pa10_protocol`, version 2). The server is
``depthservo pa10-bridge`` (:mod:`depthservo.sim_backends.peers.pa10_server`) beside the arm's controller.

* authentication (:mod:`depthservo.hal.drivers.pa10_auth`): the pre-shared key is read from
  ``key_file`` (never from the rig file itself); ``insecure: true`` runs without one, with a
  warning. Only datagrams from the server's address whose tag verifies with the session key are
  taken (counters ``foreign_datagrams``, ``bad_tags``, ``replayed``, ``seq_out_of_window``);
* connect: HELLO (a fresh nonce, version negotiation) until an authenticated VERSION, then a state
  stream at ``state_rate_hz``; the joint state is the newest STATE datagram (older, duplicated or
  reordered ones are dropped by sequence number);
* activate: ENABLE until acknowledged; deactivate: STOP and ENABLE(0);
* ``set_joint_velocity`` sends JOINT_VELOCITY; ``set_twist`` sends END-EFFECTOR VELOCITY (the PA-10
  controller's own Cartesian velocity command, ``twist_mode = "server"``, the default) after the
  Cartesian speed limit, with camera-frame twists mapped to the end effector by eVc (the hand-eye
  twist matrix); ``twist_mode = "joint"`` resolves twists here instead (damped least squares);
* a heartbeat every ``heartbeat_period_s`` (default 10 ms); the server stops the arm when the
  client goes quiet for its heartbeat timeout (75 ms by default);
* no state for ``state_timeout_s`` (default 100 ms), or the server reporting that it lost our
  heartbeat, is a :class:`depthservo.hal.errors.DeviceTimeout`; a backend fault a
  :class:`depthservo.hal.errors.DeviceFault`; so is a state stream that reports none of our motion
  commands applied for ``command_ack_timeout_s`` (they are being dropped as stale, or lost).
  After a fault the client sends nothing more (so the server's heartbeat timeout stops the arm
  too); ``recover()`` and ``activate()`` resume with a new session (a new handshake).
"""

from __future__ import annotations

import logging
import random
import socket
import threading
from collections import OrderedDict
from collections.abc import Callable
from typing import Any, Literal, Unpack

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from depthservo.hal.drivers import pa10_auth as pa
from depthservo.hal.drivers import pa10_protocol as pp
from depthservo.hal.errors import (
    CommandRejected,
    ConfigError,
    DeviceError,
    DeviceFault,
    DeviceLost,
    DeviceTimeout,
    ProtocolError,
)
from depthservo.hal.interfaces import Arm, LifecycleState
from depthservo.hal.kinematics import damped_pinv, twist_matrix
from depthservo.hal.rig import BuiltFromParams, DeviceOptions
from depthservo.hal.robot_models import pa10
from depthservo.hal.types import Frame, JointState, Twist

log = logging.getLogger(__name__)


class PA10UdpArm(BuiltFromParams, Arm):
    """Mitsubishi PA-10 over the UDP bridge protocol (joint and end-effector velocity)."""

    wall_time = True

    class Params(BaseModel):
        model_config = ConfigDict(extra="forbid")
        host: str = Field("127.0.0.1", description="bridge server address")
        port: int = Field(50010, ge=1, le=65535, description="bridge server UDP port")
        local_port: int = Field(0, ge=0, le=65535, description="local UDP port (0: any)")
        state_rate_hz: int = Field(200, ge=1, le=1000, description="state stream rate asked of the server")
        heartbeat_period_s: float = Field(0.01, gt=0.0, le=0.05, description="heartbeat period")
        state_timeout_s: float = Field(
            0.1, gt=0.0, le=5.0, description="no state for this long: DeviceTimeout"
        )
        connect_timeout_s: float = Field(1.0, gt=0.0, description="time allowed for HELLO and ENABLE")
        retry_period_s: float = Field(0.05, gt=0.0, description="resend period of HELLO / ENABLE")
        twist_mode: Literal["server", "joint"] = Field(
            "server", description="server: the bridge's end-effector velocity command; joint: resolve here"
        )
        ack_commands: bool = Field(False, description="ask the server to acknowledge every command")
        key_file: str | None = Field(
            None, description="file holding the bridge's pre-shared key (hex); never the key itself here"
        )
        insecure: bool = Field(False, description="no key: datagrams are not authenticated (warns)")
        command_ack_timeout_s: float = Field(
            0.5, gt=0.0, le=10.0, description="commands not applied by the bridge for this long: DeviceFault"
        )
        client_name: str = Field("depthservo", max_length=64, description="name sent in HELLO")
        q_min: list[float] | None = Field(None, description="joint minima (rad); default PA-10")
        q_max: list[float] | None = Field(None, description="joint maxima (rad); default PA-10")
        qd_max: list[float] | None = Field(None, description="joint speed limits (rad/s)")

    def __init__(
        self,
        name: str,
        params: Params | None = None,
        sock: Any = None,
        key: bytes | None = None,
        **options: Unpack[DeviceOptions],
    ) -> None:
        p = params or PA10UdpArm.Params()
        model = pa10(q_min=p.q_min, q_max=p.q_max, qd_max=p.qd_max)
        super().__init__(name, model, **options)
        self.params = p
        self._given_sock = sock
        self._sock: Any = None
        self._server = (p.host, p.port)
        self._server_addr: tuple[str, int] | None = None  # resolved: datagrams from elsewhere are dropped
        self._cond = threading.Condition()
        self._seq = random.randrange(pp.SEQ_MOD)
        self._psk: bytes | None = key
        self._hello_key = b""
        self._nonce = b""
        self._key: bytes | None = None  # the session key, once VERSION verified
        self._refusal_key = b""
        self._rx = pa.ReplayWindow()
        self._rehandshake = False
        self._motion_sent: OrderedDict[int, float] = OrderedDict()  # our motion seqs not yet applied
        self._last_applied_report = 0  # last_command_seq of the newest state
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._linked = False
        self._commanding = False
        self.server_version: pp.Version | None = None
        self._acks: dict[int, pp.Ack] = {}
        self._ack_server_seq: dict[int, int] = {}
        self._errors: list[tuple[int, pp.Error]] = []
        self._q = np.full(model.dof, np.nan)
        self._qd = np.zeros(model.dof)
        self._t_state = -np.inf
        self._state_seq: int | None = None
        self._state_flags = pp.StateFlags.NONE
        self._epoch_seq: int | None = None  # server seq of the ENABLE ack: later reports count
        self._last_heartbeat = -np.inf
        self.fault: DeviceError | None = None

    def use_key(self, key: bytes) -> None:
        """Use ``key`` (e.g. a fresh one shared with a bridge in this process) instead of ``key_file``."""
        if len(key) < pa.MIN_KEY_SIZE:
            raise ConfigError("", f"devices.{self.name}", f"a bridge key is at least {pa.MIN_KEY_SIZE} bytes")
        self._psk = bytes(key)

    def _load_key(self) -> bytes:
        p = self.params
        if self._psk is not None:
            return self._psk
        if p.key_file is not None and p.insecure:
            raise ConfigError("", f"devices.{self.name}.params", "give key_file or insecure: true, not both")
        if p.key_file is not None:
            return pa.read_key(p.key_file, f"devices.{self.name}.params.key_file")
        if p.insecure:
            log.warning(
                "%s: INSECURE PA-10 link to %s:%d: no pre-shared key, anyone on the network path can take "
                "the session over (set key_file, see docs/security.md)",
                self.name, p.host, p.port,
            )
            return b""
        raise ConfigError(
            "", f"devices.{self.name}.params",
            "the PA-10 bridge needs key_file (a file holding its pre-shared key, made with `depthservo "
            "pa10-bridge --new-key FILE`; see docs/security.md) or an explicit insecure: true",
        )

    def _resolve(self) -> tuple[str, int]:
        p = self.params
        try:
            info = socket.getaddrinfo(p.host, p.port, socket.AF_INET, socket.SOCK_DGRAM)
        except (OSError, UnicodeError) as exc:
            where = f"devices.{self.name}.params.host"
            raise ConfigError("", where, f"{p.host!r} does not resolve: {exc}") from None
        return str(info[0][4][0]), int(info[0][4][1])

    # -- sending ---------------------------------------------------------------------------
    def _send(self, msg: pp.Message, ack: bool = False) -> int:
        hello = isinstance(msg, pp.Hello)
        with self._cond:
            key = self._hello_key if hello else self._key
            if key is None:
                self.count("unsent_no_session")
                return -1
            self._seq = (self._seq + 1) % pp.SEQ_MOD
            seq = self._seq
            if msg.__class__ in (pp.JointVelocity, pp.EEVelocity, pp.Stop) and self._commanding:
                self._motion_sent[seq] = self.clock.now()
                while len(self._motion_sent) > 1024:
                    self._motion_sent.popitem(last=False)
        data = pp.encode(
            msg, seq, int(self.clock.now() * 1e9), pp.Flags.ACK_REQUESTED if ack else pp.Flags.NONE, key=key
        )
        try:
            self._sock.sendto(data, self._server)
            self.count("datagrams_out")
        except OSError as exc:
            self.count("send_errors")
            log.debug("%s: send: %s", self.name, exc)
        return seq

    def _exchange(
        self, make: Callable[[], pp.Message], done: Callable[[set[int]], bool], what: str, timeout: float
    ) -> set[int]:
        """Send (and resend every retry period) until ``done(sent_seqs)`` or a timeout."""
        sent: set[int] = set()
        deadline = self.clock.now() + timeout
        next_send = self.clock.now()
        with self._cond:
            while True:
                if done(sent):
                    return sent
                now = self.clock.now()
                if now >= deadline:
                    hint = " and does its key match key_file (it ignores others)" if what == "HELLO" else ""
                    raise DeviceTimeout(
                        self.name,
                        f"no answer to {what} from the PA-10 bridge at {self._server[0]}:{self._server[1]} "
                        f"within {timeout} s; is `depthservo pa10-bridge` running{hint}?",
                    )
                if now >= next_send:
                    self._cond.release()
                    try:
                        sent.add(self._send(make(), ack=True))
                    finally:
                        self._cond.acquire()
                    next_send = now + self.params.retry_period_s
                self._cond.wait(max(0.0, min(next_send, deadline) - now))

    def _error_for(self, seqs: set[int]) -> pp.Error | None:
        for _, err in self._errors:
            if err.seq in seqs:
                return err
        return None

    # -- lifecycle -------------------------------------------------------------------------
    def _connect(self) -> None:
        p = self.params
        psk = self._load_key()
        self._server_addr = self._resolve()
        with self._cond:
            self._psk, self._hello_key = psk, pa.handshake_key(psk)
        if self._given_sock is not None:
            self._sock = self._given_sock
        else:
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._sock.bind(
                ("127.0.0.1" if self._server_addr[0].startswith("127.") else "0.0.0.0", p.local_port)
            )
        self._sock.settimeout(min(0.005, p.heartbeat_period_s / 2))
        with self._cond:
            self.fault = None
        self._running.set()
        self._thread = threading.Thread(target=self._rx_loop, name=f"{self.name}-rx", daemon=True)
        self._thread.start()
        try:
            v = self._handshake()
        except DeviceError:
            self._shutdown()
            raise
        log.info(
            "%s: bridge %s (%s, %d joints, heartbeat timeout %d ms)%s",
            self.name,
            self._server,
            v.backend,
            v.dof,
            v.heartbeat_timeout_ms,
            " INSECURE" if not psk else "",
        )

    def _handshake(self) -> pp.Version:
        """HELLO with a fresh nonce until an authenticated VERSION, then the state stream."""
        p = self.params
        with self._cond:
            self.server_version = None
            self._errors.clear()
            self._state_seq = None
            self._t_state = -np.inf
            self._key = None
            self._nonce = pa.new_nonce()
            self._refusal_key = pa.refusal_key(self._psk or b"", self._nonce)
            self._rx = pa.ReplayWindow()
            self._motion_sent.clear()
            self._rehandshake = False
        hello = pp.Hello(self._nonce, pp.VERSION, pp.VERSION, p.client_name)

        def answered(seqs: set[int]) -> bool:
            err = self._error_for(seqs)
            if err is not None and err.code != pp.ErrorCode.BUSY:  # BUSY: retry, the session may end
                raise DeviceFault(
                    self.name, f"bridge refused the session: {err.code.name}: {err.message}"
                )
            return self.server_version is not None

        try:
            self._exchange(lambda: hello, answered, "HELLO", p.connect_timeout_s)
        except DeviceTimeout:
            with self._cond:
                busy = next((e for _, e in self._errors if e.code == pp.ErrorCode.BUSY), None)
            if busy is not None:
                raise DeviceFault(
                    self.name, f"bridge refused the session: BUSY: {busy.message}"
                ) from None
            if self.counters.get("bad_tags", 0):
                raise DeviceTimeout(
                    self.name,
                    f"no authenticated answer to HELLO from {self._server[0]}:{self._server[1]} "
                    f"({self.counters['bad_tags']} datagrams with bad tags): does this key_file hold "
                    "the bridge's key (or are both sides insecure)?",
                ) from None
            raise
        v = self.server_version
        if v is None:
            raise DeviceFault(self.name, "the bridge answered HELLO without a VERSION")
        if v.dof != self.model.dof:
            raise DeviceFault(
                self.name,
                f"bridge arm {v.backend!r} has {v.dof} joints, the PA-10 model {self.model.dof}",
            )
        self._linked = True
        self._exchange(
            lambda: pp.StateRequest(p.state_rate_hz),
            lambda _: self._state_seq is not None,
            "STATE_REQUEST",
            p.connect_timeout_s,
        )
        return v

    def _activate(self) -> None:
        p = self.params
        with self._cond:
            self.fault = None
            self._errors.clear()
            rehandshake = self._rehandshake
        if rehandshake:  # after a fault: a new session (the bridge may have restarted meanwhile)
            self._handshake()

        def enabled(seqs: set[int]) -> bool:
            err = self._error_for(seqs)
            if err is not None:
                raise DeviceFault(self.name, f"bridge refused ENABLE: {err.code.name}: {err.message}")
            return any(s in self._acks for s in seqs)

        seqs = self._exchange(lambda: pp.Enable(True), enabled, "ENABLE", p.connect_timeout_s)
        with self._cond:
            acked = [self._ack_server_seq[s] for s in seqs if s in self._ack_server_seq]
            # reports the server sent after this ack describe the new enable; older ones do not
            self._epoch_seq = acked[-1] if acked else self._state_seq
            self._commanding = True
            self._motion_sent.clear()
            self._last_heartbeat = -np.inf

    def _deactivate(self) -> None:
        super()._deactivate()  # STOP through the interface layer
        with self._cond:
            self._commanding = False
            self._motion_sent.clear()
        if self._linked and self.fault is None:
            try:
                self._exchange(
                    lambda: pp.Enable(False),
                    lambda seqs: any(s in self._acks for s in seqs),
                    "ENABLE(0)",
                    min(0.3, self.params.connect_timeout_s),
                )
            except DeviceError as exc:
                log.warning("%s: disable not acknowledged: %s", self.name, exc)

    def _close(self) -> None:
        if self._linked:
            self._send(pp.Bye())  # end the session now, so that the next client need not wait
        self._shutdown()

    def _shutdown(self) -> None:
        self._linked = False
        self._running.clear()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(1.0)
        self._thread = None
        if self._sock is not None and self._given_sock is None:
            self._sock.close()
        self._sock = None

    # -- interface hooks -------------------------------------------------------------------
    def _read_joint_state(self) -> JointState:
        with self._cond:
            if self.fault is not None:
                raise self.fault
            q, qd, t = self._q.copy(), self._qd.copy(), self._t_state
        age = self.clock.now() - t
        if not np.all(np.isfinite(q)) or age > self.params.state_timeout_s:
            raise DeviceTimeout(self.name, f"no state from the PA-10 bridge for {age * 1e3:.0f} ms")
        return JointState(q, qd, float(t))

    def _write_joint_velocity(self, qd: np.ndarray) -> None:
        with self._cond:
            if not self._commanding or self.fault is not None:
                return
        if not np.any(qd != 0.0):
            self._send(pp.Stop(), ack=self.params.ack_commands)
        else:
            self._send(pp.JointVelocity(tuple(float(v) for v in qd)), ack=self.params.ack_commands)

    def set_twist(self, twist: Twist) -> np.ndarray:
        """Command a twist. ``twist_mode = "server"``: one END-EFFECTOR VELOCITY datagram; the bridge
        resolves it (the arm's joint limits apply there). Returns the joint velocities this twist
        corresponds to at the last measured state (q_dot = J^+ v within the joint limits, for
        information)."""
        if self.params.twist_mode == "joint":
            return super().set_twist(twist)
        with self._lock:
            if not isinstance(twist, Twist):
                self.count("rejected_commands")
                self._halt()
                raise CommandRejected(self.name, f"set_twist needs a Twist, got {type(twist).__name__}")
            self._check_command_allowed()
            limited, factor = self.cartesian_limits.scale_twist(twist.vector)
            if factor < 1.0:
                self.count("limited_twists")
            if twist.frame == Frame.CAMERA:
                v, frame = twist_matrix(self.e_T_c) @ limited, pp.TwistFrame.END_EFFECTOR
            elif twist.frame == Frame.END_EFFECTOR:
                v, frame = limited, pp.TwistFrame.END_EFFECTOR
            else:
                v, frame = limited, pp.TwistFrame.BASE
            with self._cond:
                if not self._commanding or self.fault is not None:
                    raise self.fault or DeviceLost(self.name, "not commanding")
            self._send(pp.EEVelocity(frame, tuple(float(x) for x in v)), ack=self.params.ack_commands)
            self._moving = bool(np.any(v != 0.0))
            self.watchdog.kick()
            q = self._read_joint_state().position
            jac = self.model.jacobian(q, "base" if frame == pp.TwistFrame.BASE else "flange")
            qd, _ = self.limits.limit_velocity(damped_pinv(jac) @ v, q)
            return qd

    # -- receiving -------------------------------------------------------------------------
    def _fault(self, error: DeviceError) -> None:
        with self._cond:
            if self.fault is not None:
                return
            self.fault = error
            self._commanding = False
            self._rehandshake = True
            self._motion_sent.clear()
            self._cond.notify_all()
        self.count("faults")
        self.fail(error)

    def _authenticate(self, data: bytes, source: tuple[str, int] | None) -> pp.Packet | None:
        """The packet, if it comes from the server and verifies (else counted and None)."""
        if source is not None and self._server_addr is not None and source != self._server_addr:
            self.count("foreign_datagrams")
            return None
        try:
            d = pp.parse(data)
        except ProtocolError:
            self.count("bad_datagrams")
            return None
        try:
            with self._cond:
                if d.link == pa.Link.REFUSAL and self._key is None and self._nonce:
                    pp.verify(d, self._refusal_key)
                    return pp.message_of(d)
                if d.link != pa.Link.SERVER:
                    raise pa.AuthenticationError(pp.DEVICE, f"a {d.link.name} datagram to the client")
                key = self._key
                handshake = key is None and d.msg_type == pp.MsgType.VERSION and self._psk is not None
                if handshake:  # the server's nonce is in the VERSION it signed with the session key
                    offered = pp.message_of(d).message
                    assert isinstance(offered, pp.Version)
                    key = pa.session_key(self._psk or b"", self._nonce, offered.nonce)
                if key is None:
                    raise pa.AuthenticationError(pp.DEVICE, "no session yet")
                pp.verify(d, key)
                verdict = self._rx.check(d.seq)
                if verdict != "ok":
                    self.count("seq_out_of_window" if verdict == "too_far" else "replayed")
                    return None
                pkt = pp.message_of(d)
                self._rx.accept(d.seq)
                if handshake:
                    self._key = key
                return pkt
        except pa.AuthenticationError:
            self.count("bad_tags")
        except ProtocolError:
            self.count("bad_datagrams")
        return None

    def handle_datagram(self, data: bytes, source: tuple[str, int] | None = None) -> None:
        """Take one datagram (from ``source``); foreign, forged and malformed ones are counted and dropped."""
        pkt = self._authenticate(data, source)
        if pkt is None:
            return
        self.count("datagrams_in")
        msg = pkt.message
        fault: DeviceError | None = None
        with self._cond:
            if isinstance(msg, pp.State):
                if len(msg.q) != self.model.dof:
                    self.count("bad_datagrams")
                    return
                if self._state_seq is not None and not pp.seq_newer(pkt.seq, self._state_seq):
                    self.count("stale_states")
                    return
                self._state_seq = pkt.seq
                self._applied(msg.last_command_seq)
                self._q = np.array(msg.q)
                self._qd = np.array(msg.qd)
                self._t_state = self.clock.now()
                self._state_flags = msg.flags
                if (
                    self._commanding
                    and msg.flags & pp.StateFlags.HEARTBEAT_LOST
                    and not msg.flags & pp.StateFlags.ENABLED
                    and self._after_epoch(pkt.seq)
                ):
                    fault = DeviceTimeout(
                        self.name, "the bridge lost this client's heartbeat and stopped the arm"
                    )
            elif isinstance(msg, pp.Version):
                self.server_version = msg
            elif isinstance(msg, pp.Ack):
                self._acks[msg.seq] = msg
                self._ack_server_seq[msg.seq] = pkt.seq
                if len(self._acks) > 256:
                    for k in list(self._acks)[:128]:
                        self._acks.pop(k, None)
                        self._ack_server_seq.pop(k, None)
            elif isinstance(msg, pp.Error):
                self._errors.append((pkt.seq, msg))
                del self._errors[:-32]
                if self._commanding and self._after_epoch(pkt.seq):
                    fault = self._fault_for(msg)
            else:
                self.count("unexpected_datagrams")
            self._cond.notify_all()
        if fault is not None:
            self._fault(fault)

    def _applied(self, seq: int) -> None:
        """The bridge reports motion command ``seq`` as its newest: ours up to it are settled."""
        self._last_applied_report = seq
        if seq not in self._motion_sent:
            return
        while self._motion_sent:
            first = next(iter(self._motion_sent))
            self._motion_sent.popitem(last=False)
            if first == seq:
                return

    def _after_epoch(self, server_seq: int) -> bool:
        return self._epoch_seq is None or pp.seq_newer(server_seq, self._epoch_seq)

    def _fault_for(self, err: pp.Error) -> DeviceError | None:
        code = err.code
        if code == pp.ErrorCode.HEARTBEAT_TIMEOUT:
            return DeviceTimeout(self.name, f"the bridge stopped the arm: {err.message}")
        if code == pp.ErrorCode.NO_SESSION:
            return DeviceLost(self.name, f"the bridge forgot this session (restarted?): {err.message}")
        if code in (pp.ErrorCode.BACKEND_FAULT, pp.ErrorCode.ESTOP, pp.ErrorCode.NOT_ENABLED):
            return DeviceFault(self.name, f"bridge: {code.name}: {err.message}")
        if code == pp.ErrorCode.BAD_PAYLOAD:
            self.count("rejected_by_bridge")
        return None

    def _rx_loop(self) -> None:
        while self._running.is_set():
            sock = self._sock
            if sock is None:
                break
            source: Any = None
            try:
                data, source = sock.recvfrom(pp.MAX_DATAGRAM + 1)
            except (TimeoutError, BlockingIOError):
                data = None
            except OSError as exc:
                if not self._running.is_set():
                    break
                log.debug("%s: recv: %s", self.name, exc)
                data = None
            if data is not None:
                self.handle_datagram(data, (str(source[0]), int(source[1])))
            try:
                self._periodic()
            except Exception:  # the receive loop must survive anything
                log.exception("%s: periodic work failed", self.name)

    def _periodic(self) -> None:
        now = self.clock.now()
        if not self._linked or self.fault is not None:
            return
        if now - self._last_heartbeat >= self.params.heartbeat_period_s:
            self._last_heartbeat = now
            self._send(pp.Heartbeat())
        if now - self._t_state > self.params.state_timeout_s and self._state_seq is not None:
            self._fault(
                DeviceTimeout(
                    self.name,
                    f"no state from the PA-10 bridge for {(now - self._t_state) * 1e3:.0f} ms "
                    f"(limit {self.params.state_timeout_s * 1e3:.0f} ms); stopped commanding",
                )
            )
            return
        with self._cond:
            oldest = next(iter(self._motion_sent.items()), None) if self._commanding else None
        # at least three state periods: the report of an applied command comes with the stream
        ack_timeout = max(self.params.command_ack_timeout_s, 3.0 / self.params.state_rate_hz)
        if oldest is not None and now - oldest[1] > ack_timeout:
            self.count("unacknowledged_commands")
            quiet_ms = (now - oldest[1]) * 1e3
            self._fault(
                DeviceFault(
                    self.name,
                    f"the bridge has applied none of this client's commands for {quiet_ms:.0f} "
                    f"ms (its state reports command {self._last_applied_report}, the oldest unapplied is "
                    f"{oldest[0]}): they are dropped as stale or lost; stopped commanding",
                )
            )
            return
        if self.state == LifecycleState.ACTIVE and self._lock.acquire(blocking=False):
            try:
                self.poll()
            finally:
                self._lock.release()
