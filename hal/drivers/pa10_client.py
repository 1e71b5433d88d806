"""Mitsubishi PA-10 (7 DoF) behind the UDP bridge of seed 003: a hal :class:`Arm` over UDP.

Protocol: docs/pa10_udp_protocol.md (:mod:`depthservo.hal.drivers.pa10_protocol`, version 1). The server is
``depthservo pa10-bridge`` (:mod:`depthservo.sim_backends.peers.pa10_server`) beside the arm's controller.

* connect: HELLO (version negotiation) until VERSION, then a state stream at ``state_rate_hz``;
  the joint state is the newest STATE datagram (older, duplicated or reordered ones are dropped by
  sequence number);
* activate: ENABLE until acknowledged; deactivate: STOP and ENABLE(0);
* ``set_joint_velocity`` sends JOINT_VELOCITY; ``set_twist`` sends END-EFFECTOR VELOCITY (the PA-10
  controller's own Cartesian velocity command, ``twist_mode = "server"``, the default) after the
  Cartesian speed limit, with camera-frame twists mapped to the end effector by eVc (the hand-eye
  twist matrix); ``twist_mode = "joint"`` resolves twists here instead (damped least squares);
* a heartbeat every ``heartbeat_period_s`` (default 10 ms); the server stops the arm when the
  client goes quiet for its heartbeat timeout (75 ms by default);
* no state for ``state_timeout_s`` (default 100 ms), or the server reporting that it lost our
  heartbeat, is a :class:`depthservo.hal.errors.DeviceTimeout`; a backend fault a
  :class:`depthservo.hal.errors.DeviceFault`. After a fault the client sends nothing more (so the server's
  heartbeat timeout stops the arm too); ``recover()`` and ``activate()`` resume.
"""

from __future__ import annotations

import logging
import random
import socket
import threading
from collections.abc import Callable
from typing import Any, Literal, Unpack

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from depthservo.hal.drivers import pa10_protocol as pp
from depthservo.hal.errors import (
    CommandRejected,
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
        client_name: str = Field("depthservo", max_length=64, description="name sent in HELLO")
        q_min: list[float] | None = Field(None, description="joint minima (rad); default PA-10")
        q_max: list[float] | None = Field(None, description="joint maxima (rad); default PA-10")
        qd_max: list[float] | None = Field(None, description="joint speed limits (rad/s)")

    def __init__(
        self, name: str, params: Params | None = None, sock: Any = None, **options: Unpack[DeviceOptions]
    ) -> None:
        p = params or PA10UdpArm.Params()
        model = pa10(q_min=p.q_min, q_max=p.q_max, qd_max=p.qd_max)
        super().__init__(name, model, **options)
        self.params = p
        self._given_sock = sock
        self._sock: Any = None
        self._server = (p.host, p.port)
        self._cond = threading.Condition()
        self._seq = random.randrange(pp.SEQ_MOD)
        self._session = random.randrange(1, pp.SEQ_MOD)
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

    # -- sending ---------------------------------------------------------------------------
    def _send(self, msg: pp.Message, ack: bool = False) -> int:
        with self._cond:
            self._seq = (self._seq + 1) % pp.SEQ_MOD
            seq = self._seq
        data = pp.encode(
            msg, seq, int(self.clock.now() * 1e9), pp.Flags.ACK_REQUESTED if ack else pp.Flags.NONE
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
                    raise DeviceTimeout(
                        self.name,
                        f"no answer to {what} from the PA-10 bridge at {self._server[0]}:{self._server[1]} "
                        f"within {timeout} s; is `depthservo pa10-bridge` running?",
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
        if self._given_sock is not None:
            self._sock = self._given_sock
        else:
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._sock.bind(
                ("127.0.0.1" if p.host in ("127.0.0.1", "localhost") else "0.0.0.0", p.local_port)
            )
        self._sock.settimeout(min(0.005, p.heartbeat_period_s / 2))
        with self._cond:
            self.fault = None
            self.server_version = None
            self._errors.clear()
            self._state_seq = None
            self._t_state = -np.inf
        self._running.set()
        self._thread = threading.Thread(target=self._rx_loop, name=f"{self.name}-rx", daemon=True)
        self._thread.start()
        try:
            hello = pp.Hello(pp.VERSION, pp.VERSION, self._session, p.client_name)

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
        except DeviceError:
            self._shutdown()
            raise
        log.info(
            "%s: bridge %s (%s, %d joints, heartbeat timeout %d ms)",
            self.name,
            self._server,
            v.backend,
            v.dof,
            v.heartbeat_timeout_ms,
        )

    def _activate(self) -> None:
        p = self.params
        with self._cond:
            self.fault = None
            self._errors.clear()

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
            self._last_heartbeat = -np.inf

    def _deactivate(self) -> None:
        super()._deactivate()  # STOP through the interface layer
        with self._cond:
            self._commanding = False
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
            self._cond.notify_all()
        self.count("faults")
        self.fail(error)

    def handle_datagram(self, data: bytes) -> None:
        """Take one datagram from the server; malformed ones are counted and dropped."""
        try:
            pkt = pp.decode(data)
        except ProtocolError:
            self.count("bad_datagrams")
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
            try:
                data, _ = sock.recvfrom(pp.MAX_DATAGRAM + 1)
            except (TimeoutError, BlockingIOError):
                data = None
            except OSError as exc:
                if not self._running.is_set():
                    break
                log.debug("%s: recv: %s", self.name, exc)
                data = None
            if data is not None:
                self.handle_datagram(data)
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
        if self.state == LifecycleState.ACTIVE and self._lock.acquire(blocking=False):
            try:
                self.poll()
            finally:
                self._lock.release()
