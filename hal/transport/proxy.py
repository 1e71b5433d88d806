"""Remote proxies: the hal interfaces for devices that another process serves over Zenoh.

A rig names ``backend: zenoh.arm`` (or ``zenoh.depth_camera``, ``zenoh.pan_tilt``,
``zenoh.wheeled_base``, ``zenoh.imu``) instead of a local backend and nothing else changes: the
proxy is a :class:`depthservo.hal.interfaces.Arm` (or DepthCamera, ...) whose ``_read_*`` methods return the
newest state received from the server and whose ``_write_*`` methods publish commands (priority
REAL_TIME, express, congestion control BLOCK). Validation, limits and the local watchdog run in
the base classes as for any backend, and again on the device side.

Building a proxy asks the device for its description (the ``info`` query): kind, limits,
intrinsics, frame rate and, for an arm, its DH model, from which ``set_twist`` resolves twists
locally exactly as a local arm does.

Authentication: when the rig restricts publishers (``transport.access_control``), a proxy takes
only what a device server signed (:mod:`depthservo.hal.transport.security`): samples whose
attachment verifies for a device publisher and the server run it reached (the epoch in the
server's signed ``info``), and signed replies; everything else is dropped and counted
(``unauthenticated_samples``, ``stale_epoch_samples``). Its commands are signed for that epoch.

Loss and recovery: the server declares a liveliness token; when its process dies Zenoh reports
the token's DELETE at once (the TCP link closes). From then on every read or command raises
:class:`depthservo.hal.errors.DeviceLost` (a blocked ``read`` wakes up) and ``health()`` reports the loss;
``stop()`` stays safe (the device's own watchdog stops it). When the token comes back the proxy
re-reads the description, re-activates the device if the proxy is active, and carries on by itself.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np
import zenoh
from pydantic import BaseModel, ConfigDict, Field

from depthservo.hal.clock import Clock
from depthservo.hal.config import TransportConfig
from depthservo.hal.errors import (
    DepthServoError,
    DeviceError,
    DeviceLost,
    DeviceTimeout,
    LifecycleError,
    ProtocolError,
)
from depthservo.hal.interfaces import (
    Arm,
    DepthCamera,
    Device,
    Health,
    Imu,
    LifecycleState,
    PanTilt,
    WheeledBase,
)
from depthservo.hal.kinematics import DHChain, DHJoint
from depthservo.hal.ratelog import RateLimitedLog
from depthservo.hal.rig import DeviceContext
from depthservo.hal.safety import CartesianLimits, JointLimits
from depthservo.hal.transport import wire
from depthservo.hal.transport.security import (
    NO_EPOCH,
    AccessDenied,
    NodeSecurity,
    Signature,
    WrongEpoch,
    epoch_of,
)
from depthservo.hal.transport.server import command_topic
from depthservo.hal.transport.session import DeviceKeys, node_security, open_session
from depthservo.hal.transport.wire import Kind
from depthservo.hal.types import (
    CameraIntrinsics,
    DepthFrame,
    FloatArray,
    ImuSample,
    JointState,
    WheelOdometry,
)

log = logging.getLogger(__name__)


class RemoteParams(BaseModel):
    """Where the served device is: its name, the rig namespace, endpoints, timeouts."""

    model_config = ConfigDict(extra="forbid")

    device: str | None = Field(
        None, description="name of the device on the server (default: this device's name)"
    )
    namespace: str | None = Field(None, description="rig namespace (default: transport.namespace of the rig)")
    connect: list[str] | None = Field(
        None, description="endpoints of the server, e.g. tcp/127.0.0.1:7447 (default: transport.connect)"
    )
    listen: list[str] | None = Field(
        None, description="this node's listen endpoints (default: transport.listen)"
    )
    connect_timeout_s: float = Field(10.0, gt=0.0, description="wait this long for the device to appear")
    query_timeout_s: float = Field(2.0, gt=0.0, description="timeout of info / lifecycle queries")
    frame_timeout_s: float = Field(1.0, gt=0.0, description="read() without a timeout waits this long")
    stale_timeout_s: float = Field(0.5, gt=0.0, description="state older than this is a DeviceTimeout")
    deactivate_on_close: bool = Field(False, description="close() also deactivates the served device")
    writable_frames: bool = Field(
        False,
        description="copy received frames into writable arrays (default: read-only views, one copy less)",
    )


def session_resource(ctx: DeviceContext, transport: TransportConfig, params: RemoteParams) -> zenoh.Session:
    """One Zenoh session per rig and endpoint set, shared by the rig's proxies."""
    connect = params.connect if params.connect is not None else list(transport.connect)
    listen = params.listen if params.listen is not None else list(transport.listen)
    key = "zenoh.session:" + json.dumps([sorted(connect), sorted(listen)])
    return ctx.resource(key, lambda: open_session(transport, listen=listen, connect=connect), _close_session)  # type: ignore[no-any-return]


def _close_session(session: zenoh.Session) -> None:
    try:
        session.close()
    except Exception as exc:
        log.debug("closing zenoh session: %s", exc)


def chain_from_dict(d: dict[str, Any], device: str = "zenoh") -> DHChain:
    """Rebuild the served arm's DH chain from its description (``server.chain_to_dict``).

    A description that does not rebuild is a :class:`ProtocolError`: the proxy never falls back
    to a default model of the same name (its limits or geometry could differ from the arm's).
    """
    try:
        joints = [
            DHJoint(
                j["a"],
                j["d"],
                j["alpha"],
                j["theta_offset"],
                q_min=j["q_min"],
                q_max=j["q_max"],
                qd_max=j["qd_max"],
            )
            for j in d["joints"]
        ]
        return DHChain(d["name"], joints, np.array(d["base_T_0"]), np.array(d["n_T_flange"]))
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise ProtocolError(
            device, f"the served arm sent an unusable kinematic model ({type(exc).__name__}: {exc}); "
            "is the server a compatible depthservo version?"
        ) from None


def remote_error(device: str, what: str, reply: object) -> DeviceError:
    """The typed error of a query the server refused: the :class:`DeviceError` its reply names
    (``LifecycleError``, ``EStopActive``, ...), else a plain DeviceError."""
    if isinstance(reply, dict):
        text, kind = str(reply.get("error", reply)), str(reply.get("type", ""))
    else:
        text, kind = str(reply), ""
    known: dict[str, type[DeviceError]] = {}
    todo: list[type[DeviceError]] = [DeviceError]
    while todo:
        cls = todo.pop()
        known[cls.__name__] = cls
        todo.extend(cls.__subclasses__())
    return known.get(kind, DeviceError)(device, f"remote {what} refused: {text[:500]}")


class RemoteLink:
    """The Zenoh side of one proxy: liveliness, queries, one state subscription, commands."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: DeviceKeys,
        params: RemoteParams,
        security: NodeSecurity | None,
        name: str,
    ) -> None:
        self.session = session
        self.keys = keys
        self.params = params
        self.security = security or NodeSecurity.open()
        self.signer = self.security.signer
        self.data_check = self.security.devices
        #: the run of the server reached (from its signed ``info``): commands are signed for it
        self.server_epoch = NO_EPOCH
        #: called with the counter and the reason of every sample or reply dropped as unauthentic
        self.on_reject: Callable[[str, str], None] | None = None
        self._reject_log = RateLimitedLog(log, period_s=5.0, burst=3)
        self.name = name
        self.endpoints: list[str] = []
        self.cond = threading.Condition()
        self.alive = False
        self.lost = False
        self.lost_at: float | None = None
        self.generation = 0
        self._seqs: dict[str, int] = {}
        self._send_lock = threading.Lock()
        self._closed = False
        self._subs: list[Any] = []
        self._pubs: dict[str, zenoh.Publisher] = {}
        self.on_back: Callable[[], None] | None = None
        self.on_lost: Callable[[], None] | None = None
        self._resync = threading.Event()
        self._liveliness = session.liveliness().declare_subscriber(
            keys.alive, self._on_liveliness, history=True
        )
        self._thread = threading.Thread(target=self._supervise, name=f"zenoh-link-{name}", daemon=True)
        self._thread.start()

    # -- liveliness ----------------------------------------------------------------------------
    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        with self.cond:
            if sample.kind == zenoh.SampleKind.DELETE:
                was_alive = self.alive
                self.alive = False
                if was_alive or not self.lost:
                    self.lost = True
                    self.lost_at = time.monotonic()
                    log.warning("%s: remote device %s lost", self.name, self.keys.base)
                callback = self.on_lost
            else:
                self.alive = True
                self.generation += 1
                self._resync.set()
                callback = None
            self.cond.notify_all()
        if callback is not None:
            callback()

    def wait_alive(self, timeout: float) -> None:
        with self.cond:
            if not self.cond.wait_for(lambda: self.alive, timeout):
                raise DeviceTimeout(
                    self.name,
                    f"no device at {self.keys.base} within {timeout:.1f} s; is `depthservo serve` "
                    f"running and reachable (connect endpoints {self.endpoints})?",
                )

    def _supervise(self) -> None:
        """After the token (re)appears: run ``on_back`` (re-read info, re-activate), then clear ``lost``."""
        while not self._closed:
            if not self._resync.wait(0.2):
                continue
            self._resync.clear()
            if self._closed:
                return
            with self.cond:
                if not self.lost:
                    continue  # first appearance: nothing to recover
                generation = self.generation
            while not self._closed and self.alive:
                try:
                    if self.on_back is not None:
                        self.on_back()
                except DepthServoError as exc:
                    log.info("%s: device back but not ready yet (%s); retrying", self.name, exc)
                    self._resync.wait(0.1)  # background retry: wall time, not simulated time
                    continue
                with self.cond:
                    if self.alive and self.generation == generation:
                        log.info("%s: remote device %s recovered", self.name, self.keys.base)
                        self.lost = False
                        self.lost_at = None
                        self.cond.notify_all()
                    else:
                        self._resync.set()  # it went and came back meanwhile: once more
                break

    def check(self) -> None:
        """Raise :class:`DeviceLost` while the device is gone (or coming back)."""
        if self.lost:
            raise DeviceLost(
                self.name,
                f"remote device {self.keys.base} is gone (its server stopped or the "
                f"link closed); waiting for it to come back",
            )

    # -- authentication ----------------------------------------------------------------------
    def reject(self, counter: str, reason: str) -> None:
        """Count and log (rate-limited) a sample or reply dropped as not from this link's server."""
        if self.on_reject is not None:
            self.on_reject(counter, reason)
        if counter != "stale_epoch_samples" or not self.lost:
            self._reject_log.warning(counter, "%s: dropped: %s", self.name, reason)

    def _checked_reply(self, payload: bytes, key: str, what: str) -> tuple[Any, Signature | None] | None:
        """The JSON of a reply and its signature; None when it is unauthentic (dropped, counted)."""
        try:
            msg = wire.decode(payload, source=self.name)
        except ProtocolError:
            return {"error": repr(payload[:200])}, None
        sig = None
        if self.data_check is not None:
            try:
                epoch = None if what == "info" else self.server_epoch  # info: any run, then learnt
                sig = self.data_check.reply(msg, key, self.name, epoch)
            except AccessDenied as exc:
                self.reject("unauthenticated_replies", str(exc))
                return None
        return wire.decode_json(msg, self.name), sig

    # -- queries -------------------------------------------------------------------------------
    def query(self, what: str, payload: bytes | bytearray | None = None, key: str | None = None) -> Any:
        key = key or self.keys.query(what)
        timeout = self.params.query_timeout_s
        dropped = 0
        try:
            replies = self.session.get(
                key, payload=bytes(payload) if payload is not None else None, timeout=timeout
            )
            for reply in replies:
                sample = reply.ok if reply.ok is not None else reply.err
                raw = sample.payload.to_bytes() if sample is not None else b""
                checked = self._checked_reply(raw, key, what)
                if checked is None:
                    dropped += 1
                    continue
                value, sig = checked
                if reply.ok is None:
                    raise remote_error(self.name, what, value)
                if what == "info":
                    self.server_epoch = sig.epoch if sig is not None else epoch_of(value)
                return value
        except zenoh.ZError as exc:
            raise DeviceTimeout(self.name, f"query {key} failed: {exc}") from None
        unsigned = f" ({dropped} unauthenticated replies dropped)" if dropped else ""
        raise DeviceTimeout(self.name, f"no reply to {key} within {timeout:.1f} s{unsigned}")

    def lifecycle(self, transition: str) -> dict[str, Any]:
        msg = self._signed(
            wire.encode(
                Kind.LIFECYCLE,
                {wire.Role.TEXT: np.frombuffer(transition.encode(), np.uint8)},
                stamp=time.time(),
                sequence=self._next_seq(self.keys.lifecycle),
            ),
            self.keys.lifecycle,
        )
        reply = self.query("lifecycle", msg, key=self.keys.lifecycle)
        return reply if isinstance(reply, dict) else {}

    # -- subscriptions and commands --------------------------------------------------------------
    def subscribe(
        self,
        topic: str,
        callback: Callable[[bytes], None],
        max_size: Callable[[], int] | None = None,
        on_oversize: Callable[[int], None] | None = None,
    ) -> None:
        """``callback(payload)`` for every sample on ``topic`` that this link's server signed (when
        the rig checks signatures); samples above ``max_size()`` go to ``on_oversize`` uncopied."""
        key = self.keys.state(topic)

        def on_sample(sample: zenoh.Sample) -> None:
            size = len(sample.payload)
            if max_size is not None and size > max_size():
                if on_oversize is not None:
                    on_oversize(size)
                return
            payload = sample.payload.to_bytes()
            if self.data_check is not None:
                att = sample.attachment
                trailer = att.to_bytes() if att is not None else None
                try:
                    self.data_check.sample(payload, trailer, key, self.name, self.server_epoch)
                except WrongEpoch as exc:
                    self.reject("stale_epoch_samples", str(exc))
                    return
                except AccessDenied as exc:
                    self.reject("unauthenticated_samples", str(exc))
                    return
            callback(payload)

        self._subs.append(self.session.declare_subscriber(key, on_sample))

    def _next_seq(self, key: str) -> int:
        """Header sequence numbers count the commands sent on each key (replays are caught by the
        signature trailer, see hal.transport.security)."""
        with self._send_lock:
            self._seqs[key] = seq = self._seqs.get(key, 0) + 1
            return seq

    def _signed(self, message: bytearray, key: str) -> bytearray:
        """Signed for the server run this link reached (refused by any other run)."""
        return self.signer.sign(message, key, self.server_epoch) if self.signer is not None else message

    def send(self, kind: Kind, **fields: Any) -> None:
        topic = command_topic(kind)
        key = self.keys.cmd(topic)
        pub = self._pubs.get(topic)
        if pub is None:
            pub = self.session.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.REAL_TIME,
                express=True,
            )
            self._pubs[topic] = pub
        msg = wire.command(kind, stamp=time.time(), sequence=self._next_seq(key), **fields)
        pub.put(bytes(self._signed(msg, key)))

    def close(self) -> None:
        self._closed = True
        self._resync.set()
        for obj in [self._liveliness, *self._subs, *self._pubs.values()]:
            try:
                obj.undeclare()
            except Exception as exc:
                log.debug("undeclare: %s", exc)
        self._subs.clear()
        self._pubs.clear()
        self._thread.join(1.0)


class _Latest:
    """Newest raw payload of a subscription, with an arrival counter and time."""

    def __init__(self) -> None:
        self.payload: bytes | None = None
        self.count = 0
        self.arrived = 0.0
        self.cond = threading.Condition()

    def update(self, payload: bytes) -> None:
        with self.cond:
            self.payload = payload
            self.count += 1
            self.arrived = time.monotonic()
            self.cond.notify_all()

    def get(self, first_wait_s: float) -> tuple[bytes | None, int, float]:
        """(payload, count, arrival time); waits up to ``first_wait_s`` for the very first one."""
        with self.cond:
            if self.payload is None:
                self.cond.wait_for(lambda: self.payload is not None, first_wait_s)
            return self.payload, self.count, self.arrived


class _RemoteMixin:
    """Lifecycle and health of a proxy (used by every Remote* class)."""

    Params: ClassVar[type[BaseModel]] = RemoteParams
    link: RemoteLink
    info: dict[str, Any]
    name: str
    state: LifecycleState
    last_error: str | None
    _closing: bool

    def _init_remote(self, link: RemoteLink, info: dict[str, Any]) -> None:
        self.link = link
        self.info = info
        self._closing = False
        self._reject_lock = threading.Lock()
        link.on_back = self._on_back
        link.on_lost = self._on_lost
        link.on_reject = self._on_reject

    def _on_reject(self, counter: str, reason: str) -> None:
        with self._reject_lock:  # Zenoh callback threads
            self.count(counter)  # type: ignore[attr-defined]

    def _on_lost(self) -> None:
        self.count("lost")  # type: ignore[attr-defined]

    def _on_back(self) -> None:
        info = self.link.query("info")
        if not isinstance(info, dict) or info.get("kind") != self.kind:  # type: ignore[attr-defined]
            raise ProtocolError(self.name, f"the device that came back is not a {self.kind}")  # type: ignore[attr-defined]
        self.info = info
        if self.state == LifecycleState.ACTIVE:
            self._remote_transition("activate")
        self.count("recovered")  # type: ignore[attr-defined]

    def _remote_transition(self, transition: str) -> None:
        reply = self.link.lifecycle(transition)
        if not reply.get("ok"):
            raise LifecycleError(self.name, f"remote {transition} failed: {str(reply)[:500]}")

    def _connect(self) -> None:
        self.link.wait_alive(self.link.params.connect_timeout_s)

    def _activate(self) -> None:
        self.link.check()
        self._remote_transition("activate")

    def _deactivate(self) -> None:
        """The local hook (a motion device stops), then the served device unless closing."""
        super()._deactivate()  # type: ignore[misc]
        self._remote_deactivate()

    def _remote_deactivate(self) -> None:
        if self.link.alive and (not self._closing or self.link.params.deactivate_on_close):
            try:
                self._remote_transition("deactivate")
            except DepthServoError as exc:
                log.warning("%s: remote deactivate failed: %s", self.name, exc)

    def recover(self) -> None:
        """Leave ERROR here and on the served device (``recover`` there), once the cause is fixed."""
        self.link.check()
        self._remote_transition("recover")
        super().recover()  # type: ignore[misc]

    def _close(self) -> None:
        self.link.close()

    def close(self) -> None:
        self._closing = True
        super().close()  # type: ignore[misc]

    def health(self) -> Health:
        h: Health = super().health()  # type: ignore[misc]
        if self.link.lost:
            lost = f"remote device {self.link.keys.base} lost"
            return h.replace(state=LifecycleState.ERROR, last_error=lost)
        return h

    @classmethod
    def build(cls, name: str, params: RemoteParams, context: DeviceContext) -> Any:
        """Reach the served device (liveliness, ``info`` query), then the proxy; the link is closed
        again if the description is unusable. The proxy's own watchdog takes the rig's
        ``watchdog_timeout_s`` (in place of the served device's in ``info``)."""
        link, info = _link_for(name, params, context, cls.kind)  # type: ignore[attr-defined]
        try:
            factory: Any = cls
            described = {**info, "watchdog_timeout_s": context.watchdog_timeout_s}
            return factory(name, link, described, context.clock)
        except BaseException:
            link.close()
            raise

    def remote_health(self) -> dict[str, Any]:
        """The served device's own health report (counters of rejected commands, ...)."""
        self.link.check()
        reply = self.link.query("health")
        return reply if isinstance(reply, dict) else {}


def _link_for(
    name: str, params: RemoteParams, ctx: DeviceContext, kind: str
) -> tuple[RemoteLink, dict[str, Any]]:
    transport: TransportConfig = ctx.rig.transport
    session = session_resource(ctx, transport, params)
    security: NodeSecurity = ctx.resource("zenoh.security", lambda: node_security(transport))
    keys = DeviceKeys(params.namespace or transport.namespace, params.device or name)
    link = RemoteLink(session, keys, params, security, name)
    link.endpoints = list(params.connect if params.connect is not None else transport.connect)
    try:
        link.wait_alive(params.connect_timeout_s)
        info = link.query("info")
    except DepthServoError:
        link.close()
        raise
    if not isinstance(info, dict) or info.get("kind") != kind:
        link.close()
        got = info.get("kind") if isinstance(info, dict) else info
        raise ctx.error("backend", f"{keys.base} is a {got!r}, not a {kind}")
    if info.get("wire_version") != wire.WIRE_VERSION:
        link.close()
        raise ctx.error(
            "", f"{keys.base} speaks wire version {info.get('wire_version')}, this build {wire.WIRE_VERSION}"
        )
    if security.devices is None and info.get("signed_by"):
        log.warning(
            "%s: %s signs its data as %r but this rig does not check it (add transport.access_control "
            "and auth.dictionary_file; docs/security.md)", name, keys.base, info.get("signed_by"),
        )
    return link, info


# -- motion proxies ----------------------------------------------------------------------------------
class _MotionMixin(_RemoteMixin):
    """Stop and e-stop of a remote motion device."""

    def estop(self, reason: str = "e-stop requested") -> None:
        """Latch the e-stop here *and* on the served device (which then refuses every command)."""
        super().estop(reason)  # type: ignore[misc]
        if self.link.alive and not self.link.lost:
            try:
                self.link.send(Kind.ESTOP, text=reason)
            except Exception as exc:  # the local latch and the stop already hold
                log.warning("%s: forwarding the e-stop failed: %s", self.name, exc)

    def reset_estop(self) -> None:
        super().reset_estop()  # type: ignore[misc]
        self.link.check()
        self.link.send(Kind.RESET_ESTOP)

    def _on_back(self) -> None:
        super()._on_back()
        latch = self.estop_latch  # type: ignore[attr-defined]
        if latch.active:  # a restarted device latches again what this side still holds
            self.link.send(Kind.ESTOP, text=latch.reason or "e-stop")

    def _write_stop(self) -> None:
        self._send_stop()

    def _send_stop(self) -> None:
        if self.link.lost or not self.link.alive:
            return  # nothing to reach; the device's own watchdog has stopped it
        try:
            self.link.send(Kind.STOP)
        except Exception as exc:  # stopping never raises to the caller
            log.warning("%s: sending stop failed: %s", self.name, exc)


class _JointStateMixin(_MotionMixin):
    _js: _Latest

    def _init_joint_state(self) -> None:
        self._js = _Latest()
        self._js_value: tuple[int, JointState] | None = None
        self.link.subscribe("joint_state", self._js.update)

    def _latest_joint_state(self) -> JointState:
        self.link.check()
        payload, count, arrived = self._js.get(self.link.params.stale_timeout_s)
        if payload is None:
            raise DeviceTimeout(self.name, "no joint state received yet")
        age = time.monotonic() - arrived
        if age > self.link.params.stale_timeout_s:
            raise DeviceTimeout(self.name, f"joint state is {age:.2f} s old (server stalled?)")
        cached = self._js_value
        if cached is not None and cached[0] == count:
            return cached[1]
        try:
            value = wire.decode_joint_state(
                wire.decode(payload, max_size=wire.COMMAND_MAX_SIZE * 4, source=self.name), self.name
            )
        except ProtocolError:
            self.count("bad_states")  # type: ignore[attr-defined]
            raise
        self._js_value = (count, value)
        return value

    # the joint-commanded devices' backend hooks (Arm, PanTilt)
    def _read_joint_state(self) -> JointState:
        return self._latest_joint_state()

    def _write_joint_velocity(self, qd: FloatArray) -> None:
        self.link.check()
        self.link.send(Kind.JOINT_VELOCITY, velocity=qd)


def _watchdog(info: dict[str, Any]) -> float:
    """The watchdog timeout of a motion proxy (the rig's, see ``build``)."""
    try:
        return float(info.get("watchdog_timeout_s", 0.1))
    except (TypeError, ValueError):
        return 0.1


def _joint_limits(info: dict[str, Any], name: str) -> JointLimits:
    try:
        lim = info["limits"]
        return JointLimits(
            np.array(lim["q_min"]),
            np.array(lim["q_max"]),
            np.array(lim["qd_max"]),
            None if lim.get("qdd_max") is None else np.array(lim["qdd_max"]),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ProtocolError(name, f"the device sent unusable joint limits: {exc}") from None


class RemoteArm(_JointStateMixin, Arm):
    """An arm served by another process (``depthservo serve``), reached over Zenoh."""

    def __init__(self, name: str, link: RemoteLink, info: dict[str, Any], clock: Clock | None = None) -> None:
        model = chain_from_dict(info.get("model"), name)  # type: ignore[arg-type]
        cl = info.get("cartesian_limits") or {}
        super().__init__(
            name,
            model,
            clock,
            _watchdog(info),
            CartesianLimits(float(cl.get("linear_speed", 0.2)), float(cl.get("angular_speed", 0.7))),
            _joint_limits(info, name),
        )
        self._init_remote(link, info)
        self._init_joint_state()


class RemotePanTilt(_JointStateMixin, PanTilt):
    """A pan-tilt unit served by another process, reached over Zenoh."""

    def __init__(self, name: str, link: RemoteLink, info: dict[str, Any], clock: Clock | None = None) -> None:
        super().__init__(name, _joint_limits(info, name), clock, _watchdog(info))
        self._init_remote(link, info)
        self._init_joint_state()

    def _write_position(self, target: FloatArray, speed: FloatArray) -> None:
        self.link.check()
        self.link.send(Kind.POSITION, position=target, speed=speed)


class RemoteWheeledBase(_MotionMixin, WheeledBase):
    """A differential-drive base served by another process, reached over Zenoh."""

    def __init__(self, name: str, link: RemoteLink, info: dict[str, Any], clock: Clock | None = None) -> None:
        try:
            v_max, w_max = float(info.get("max_linear", 1.0)), float(info.get("max_angular", 1.5))
        except (TypeError, ValueError) as exc:
            raise ProtocolError(name, f"the device sent unusable speed limits: {exc}") from None
        super().__init__(name, clock, _watchdog(info), v_max, w_max)
        self._init_remote(link, info)
        self._odo = _Latest()
        link.subscribe("odometry", self._odo.update)

    def _read_odometry(self) -> WheelOdometry:
        self.link.check()
        payload, _count, arrived = self._odo.get(self.link.params.stale_timeout_s)
        if payload is None:
            raise DeviceTimeout(self.name, "no odometry received yet")
        if time.monotonic() - arrived > self.link.params.stale_timeout_s:
            raise DeviceTimeout(self.name, "odometry is stale (server stalled?)")
        try:
            return wire.decode_odometry(
                wire.decode(payload, max_size=wire.COMMAND_MAX_SIZE, source=self.name), self.name
            )
        except ProtocolError:
            self.count("bad_states")
            raise

    def _write_velocity(self, v: float, omega: float) -> None:
        self.link.check()
        self.link.send(Kind.BASE_VELOCITY, velocity=[v, omega])


class RemoteDepthCamera(_RemoteMixin, DepthCamera):
    """A depth camera served by another process, reached over Zenoh.

    ``read(timeout)`` returns the next frame that arrived after the previous ``read`` (it waits for
    one, up to ``timeout``, default ``frame_timeout_s``), decoded into a :class:`DepthFrame` whose
    arrays are read-only views of the received message (``writable_frames: true`` copies them).
    Malformed frames are counted (``bad_frames``) and skipped.
    """

    def __init__(self, name: str, link: RemoteLink, info: dict[str, Any], clock: Clock | None = None) -> None:
        super().__init__(name, clock)
        self._init_remote(link, info)
        self._intrinsics = self._parse_intrinsics(info)
        self._frame = _Latest()
        self._returned = 0
        link.subscribe("depth", self._on_frame, lambda: self.max_frame_bytes, self._on_oversize)

    def _parse_intrinsics(self, info: dict[str, Any]) -> CameraIntrinsics:
        try:
            k = info["intrinsics"]
            return CameraIntrinsics(
                float(k["fx"]),
                float(k["fy"]),
                float(k["cx"]),
                float(k["cy"]),
                int(k["width"]),
                int(k["height"]),
                tuple(k.get("distortion", ())),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ProtocolError(self.name, f"the device sent unusable intrinsics: {exc}") from None

    def _on_back(self) -> None:
        super()._on_back()
        self._intrinsics = self._parse_intrinsics(self.info)

    def _on_lost(self) -> None:
        super()._on_lost()
        with self.link.cond:
            self.link.cond.notify_all()

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intrinsics

    @property
    def rate_hz(self) -> float:
        return float(self.info.get("rate_hz", 30.0))

    @property
    def max_frame_bytes(self) -> int:
        k = self._intrinsics
        # depth + amplitude (float32) + colour (3 x uint8) + header and descriptors
        return k.width * k.height * 11 + 4096

    def _on_oversize(self, size: int) -> None:
        with self.link.cond:
            self.count("bad_frames")
        log.warning("%s: oversize frame of %d bytes dropped", self.name, size)

    def _on_frame(self, payload: bytes) -> None:
        with self.link.cond:
            self._frame.payload = payload
            self._frame.count += 1
            self._frame.arrived = time.monotonic()
            self.link.cond.notify_all()

    def _read_frame(self, timeout: float | None) -> DepthFrame:
        wait = self.link.params.frame_timeout_s if timeout is None else max(0.0, timeout)
        deadline = time.monotonic() + wait
        while True:
            with self.link.cond:
                ok = self.link.cond.wait_for(
                    lambda: self.link.lost or self._frame.count > self._returned,
                    max(0.0, deadline - time.monotonic()),
                )
                self.link.check()
                if not ok:
                    raise DeviceTimeout(self.name, f"no new frame within {wait:.2f} s")
                payload, self._returned = self._frame.payload, self._frame.count
            if payload is None:  # count > returned implies a payload; never here
                continue
            try:
                msg = wire.decode(
                    payload,
                    max_size=self.max_frame_bytes,
                    kinds=frozenset({Kind.DEPTH_FRAME}),
                    copy=self.link.params.writable_frames,
                    source=self.name,
                )
                frame = wire.decode_depth_frame(msg, self.name)
            except ProtocolError as exc:
                self.count("bad_frames")
                log.warning("%s: bad frame dropped: %s", self.name, exc)
                continue
            if frame.depth.shape != self._intrinsics.shape:
                self.count("bad_frames")
                log.warning(
                    "%s: frame of shape %s, expected %s; dropped",
                    self.name,
                    frame.depth.shape,
                    self._intrinsics.shape,
                )
                continue
            return frame


class RemoteImu(_RemoteMixin, Imu):
    """An IMU served by another process; ``read()`` drains the samples received since the last call."""

    MAX_BUFFERED = 10_000

    def __init__(self, name: str, link: RemoteLink, info: dict[str, Any], clock: Clock | None = None) -> None:
        super().__init__(name, clock)
        self._init_remote(link, info)
        self._samples: deque[ImuSample] = deque()
        self._imu_lock = threading.Lock()
        link.subscribe("imu", self._on_samples)

    def _on_samples(self, payload: bytes) -> None:
        try:
            samples = wire.decode_imu_samples(
                wire.decode(payload, max_size=8 * 1024 * 1024, source=self.name), self.name
            )
        except ProtocolError as exc:
            with self._imu_lock:
                self.count("bad_frames")
            log.warning("%s: bad IMU message dropped: %s", self.name, exc)
            return
        with self._imu_lock:
            self._samples.extend(samples)
            extra = len(self._samples) - self.MAX_BUFFERED
            if extra > 0:
                for _ in range(extra):
                    self._samples.popleft()
                self.count("dropped_samples", extra)

    def _read_samples(self) -> list[ImuSample]:
        self.link.check()
        with self._imu_lock:
            out = list(self._samples)
            self._samples.clear()
        return out


REMOTE_CLASSES: dict[str, type[Device]] = {
    cls.kind: cls for cls in (RemoteArm, RemotePanTilt, RemoteWheeledBase, RemoteDepthCamera, RemoteImu)
}
