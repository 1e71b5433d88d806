"""Serve a rig's devices over Zenoh: state and frames out, commands and queries in.

One :class:`RigServer` runs one loop thread that owns the devices: every tick it answers queued
queries, applies queued commands, advances the rig clock, polls every motion device (its watchdog
stops it when remote commands stop), and publishes state and the frames that are due. Zenoh
callbacks never touch a device, so no device is ever touched from two threads.

Commands are admitted in the Zenoh callback, before they take a queue slot: size-checked, decoded,
on the right key and, when the rig restricts command publishers, authenticated (signed by a
command publisher, for this server's epoch, not a replay; :mod:`depthservo.hal.transport.security`).
What is refused is counted and logged; what is admitted waits in a bounded queue *per sender*, so
a flood from one publisher can cost it its own commands but never another's. With access rules
the server signs what it publishes (the trailer as the sample's attachment) and its replies, and
announces its epoch and signing user in ``info``.

Time: with a :class:`depthservo.hal.clock.SimClock` the server owns time. It advances the rig clock in real
time, ``clock.sleep_until(sim0 + (wall - wall0))``, so that remote clients see a live device.
With a :class:`depthservo.hal.clock.WallClock` (hardware) cameras are read by one thread each.

Publishing never blocks the loop: messages go through a bounded outbox per device, sent by its own
thread with congestion control BLOCK (Zenoh never drops them); when a slow link fills the outbox
the oldest message is dropped and counted (``publish_overruns``), never silently.
"""

from __future__ import annotations

import itertools
import logging
import math
import queue
import threading
from collections import Counter, deque
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from depthservo.hal.clock import Clock, SimClock, WallClock
from depthservo.hal.errors import (
    CommandRejected,
    ConfigError,
    DepthServoError,
    DeviceError,
    EStopActive,
    LifecycleError,
    ProtocolError,
)
from depthservo.hal.interfaces import (
    Arm,
    DepthCamera,
    Device,
    Imu,
    JointVelocityDevice,
    LifecycleState,
    MotionDevice,
    PanTilt,
    WheeledBase,
)
from depthservo.hal.kinematics import DHChain
from depthservo.hal.ratelog import RateLimitedLog
from depthservo.hal.rig import Rig
from depthservo.hal.transport import wire
from depthservo.hal.transport.security import AccessDenied, NodeSecurity, Signer, Verifier
from depthservo.hal.transport.session import DeviceKeys, answer_queries
from depthservo.hal.transport.wire import Kind, Role
from depthservo.hal.types import DepthFrame

log = logging.getLogger(__name__)

LIFECYCLE_TRANSITIONS = ("activate", "deactivate", "recover", "reset_estop", "estop", "stop")
#: Admitted commands waiting per sender (user; "" without access rules), and senders at most.
_PER_SENDER_QUEUE = 64
_MAX_SENDERS = 32
_OUTBOX = 4


class Outbox:
    """A bounded queue of (publisher, payload) sent by one thread; overruns drop the oldest.

    A payload is bytes, or a :class:`DepthFrame` that the outbox thread encodes into a buffer it
    reuses for every frame of that publisher (Zenoh copies the payload during ``put``). With a
    ``signer`` every sample carries its signature trailer as the Zenoh attachment, computed over the
    buffer where it lies.
    """

    def __init__(self, name: str, on_overrun: Callable[[], None], signer: Signer | None = None) -> None:
        self._q: queue.Queue[tuple[zenoh.Publisher, bytes | bytearray | DepthFrame] | None] = queue.Queue(
            _OUTBOX
        )
        self._on_overrun = on_overrun
        self._signer = signer
        self._keys: dict[int, str] = {}
        self._buffers: dict[int, bytearray] = {}
        self._thread = threading.Thread(target=self._run, name=f"outbox-{name}", daemon=True)
        self._thread.start()

    def put(self, publisher: zenoh.Publisher, payload: bytes | bytearray | DepthFrame) -> None:
        while True:
            try:
                self._q.put_nowait((publisher, payload))
                return
            except queue.Full:
                try:
                    self._q.get_nowait()
                    self._on_overrun()
                except queue.Empty:
                    pass

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            pub, payload = item
            try:
                data: bytes | bytearray
                if isinstance(payload, DepthFrame):
                    buf = wire.encode_depth_frame(payload, self._buffers.get(id(pub)))
                    self._buffers[id(pub)] = buf
                    data = buf
                else:
                    data = payload
                if self._signer is None:
                    pub.put(data)
                else:
                    key = self._keys.get(id(pub))
                    if key is None:
                        key = self._keys[id(pub)] = str(pub.key_expr)
                    pub.put(data, attachment=self._signer.attachment(data, key))
            except Exception as exc:  # a closed session while shutting down
                log.debug("outbox: put failed: %s", exc)

    def close(self, timeout: float = 1.0) -> None:
        try:
            self._q.put(None, timeout=timeout)
        except queue.Full:
            return
        self._thread.join(timeout)


def chain_to_dict(model: DHChain) -> dict[str, Any]:
    """A DH chain as JSON (the proxy rebuilds it exactly, see hal.transport.proxy)."""
    return {
        "name": model.name,
        "joints": [
            {
                "a": j.a,
                "d": j.d,
                "alpha": j.alpha,
                "theta_offset": j.theta_offset,
                "q_min": j.q_min,
                "q_max": j.q_max,
                "qd_max": j.qd_max,
            }
            for j in model.joints
        ],
        "base_T_0": model.base_T_0.tolist(),
        "n_T_flange": model.n_T_flange.tolist(),
    }


def describe(device: Device, backend: str = "", rig: str = "") -> dict[str, Any]:
    """The info reply of a device: kind, limits, model, intrinsics, rate, watchdog."""
    info: dict[str, Any] = {
        "name": device.name,
        "kind": device.kind,
        "backend": backend,
        "rig": rig,
        "wire_version": wire.WIRE_VERSION,
        "state": device.state.value,
    }
    if isinstance(device, DepthCamera):
        k = device.intrinsics
        info["intrinsics"] = {
            "fx": k.fx,
            "fy": k.fy,
            "cx": k.cx,
            "cy": k.cy,
            "width": k.width,
            "height": k.height,
            "distortion": list(k.distortion),
        }
        info["rate_hz"] = float(device.rate_hz)
    if isinstance(device, MotionDevice):
        info["watchdog_timeout_s"] = device.watchdog.timeout
    if isinstance(device, JointVelocityDevice):
        lim = device.limits
        info["limits"] = {
            "q_min": lim.q_min.tolist(),
            "q_max": lim.q_max.tolist(),
            "qd_max": lim.qd_max.tolist(),
            "qdd_max": None if lim.qdd_max is None else lim.qdd_max.tolist(),
        }
        info["dof"] = lim.dof
    if isinstance(device, Arm):
        info["model"] = chain_to_dict(device.model)
        info["cartesian_limits"] = {
            "linear_speed": device.cartesian_limits.linear_speed,
            "angular_speed": device.cartesian_limits.angular_speed,
        }
    if isinstance(device, WheeledBase):
        info["max_linear"] = device.max_linear
        info["max_angular"] = device.max_angular
    return info


class DeviceServer:
    """One served device: publishers, command subscriber, queryables and a liveliness token."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: DeviceKeys,
        device: Device,
        *,
        backend: str = "",
        rig_name: str = "",
        verifier: Verifier | None = None,
        security: NodeSecurity | None = None,
    ) -> None:
        self.session = session
        self.keys = keys
        self.device = device
        self.backend = backend
        self.rig_name = rig_name
        if security is None:
            security = NodeSecurity(verifier.epoch, None, verifier) if verifier else NodeSecurity.open()
        self.security = security
        self.verifier = security.commands
        self.signer = security.signer
        #: what ``info`` adds (e.g. the clock of a simulated rig, set by :class:`RigServer`)
        self.extra_info: dict[str, Any] = {}
        self._log = RateLimitedLog(log)
        self._queues: dict[str, deque[wire.Message]] = {}
        self._tally_lock = threading.Lock()
        self._tally: Counter[str] = Counter()
        self._state_seq = 0
        self._next_frame_t: float | None = None
        self._frame_t0: float | None = None
        self._last_frame_stamp: tuple[float, int] | None = None
        self._declared: list[Any] = []
        self._token: zenoh.LivelinessToken | None = None
        self.outbox = Outbox(device.name, self._overrun, self.signer)
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._queryables: list[zenoh.Queryable[Any]] = []
        self._camera_thread: threading.Thread | None = None
        self._stop = threading.Event()

    @property
    def epoch(self) -> bytes:
        """This server's run (commands must be signed for it; announced in ``info``)."""
        return self.security.epoch

    # -- declaration -----------------------------------------------------------------------
    def declare(self) -> None:
        s, k, dev = self.session, self.keys, self.device
        block = zenoh.CongestionControl.BLOCK
        if isinstance(dev, DepthCamera):
            self._pubs["depth"] = s.declare_publisher(
                k.state("depth"), congestion_control=block, priority=zenoh.Priority.DATA, express=False
            )
        if isinstance(dev, JointVelocityDevice):
            self._pubs["joint_state"] = s.declare_publisher(
                k.state("joint_state"), congestion_control=block, priority=zenoh.Priority.DATA_HIGH
            )
        if isinstance(dev, WheeledBase):
            self._pubs["odometry"] = s.declare_publisher(
                k.state("odometry"), congestion_control=block, priority=zenoh.Priority.DATA_HIGH
            )
        if isinstance(dev, Imu):
            self._pubs["imu"] = s.declare_publisher(
                k.state("imu"), congestion_control=block, priority=zenoh.Priority.DATA_HIGH
            )
        if isinstance(dev, MotionDevice):
            self._declared.append(s.declare_subscriber(k.cmd_all, self._on_command))
        for what in ("info", "intrinsics", "limits", "health"):
            self._queryables.append(s.declare_queryable(k.query(what)))
        self._queryables.append(s.declare_queryable(k.lifecycle))
        self._token = s.liveliness().declare_token(k.alive)
        log.info("serving %s (%s) under %s", dev.name, dev.kind, k.base)

    def _overrun(self) -> None:
        with self._tally_lock:
            self._tally["publish_overruns"] += 1

    def _refuse(self, counter: str, reason: str) -> None:
        """Count (for the loop thread to report) and log a refused command, from any thread."""
        with self._tally_lock:
            self._tally[counter] += 1
        self._log.warning(counter, "%s: %s rejected: %s", self.device.name, counter.replace("_", " "), reason)

    def _on_command(self, sample: zenoh.Sample) -> None:
        """Zenoh callback: admit a command (size, decoding, key, signature) before it takes a slot,
        then queue it for the loop thread in its sender's own bounded queue."""
        key = str(sample.key_expr)
        size = len(sample.payload)
        if size > wire.COMMAND_MAX_SIZE:
            self._refuse("bad_commands", f"oversize payload of {size} bytes on {key}")
            return
        admitted = self.admit(sample.payload.to_bytes(), key)
        if admitted is None:
            return
        sender, msg = admitted
        with self._tally_lock:
            q = self._queues.get(sender)
            if q is None:
                if len(self._queues) >= _MAX_SENDERS:  # drop the longest-idle empty queue
                    idle = next((u for u, qq in self._queues.items() if not qq), None)
                    if idle is None:
                        self._tally["dropped_commands"] += 1
                        return
                    del self._queues[idle]
                q = self._queues[sender] = deque()
            if len(q) >= _PER_SENDER_QUEUE:
                q.popleft()  # this sender's oldest: a newer command supersedes it
                self._tally["dropped_commands"] += 1
            q.append(msg)

    def admit(self, payload: bytes, key: str) -> tuple[str, wire.Message] | None:
        """(sender, message) of an acceptable command on ``key``, or None (refused, counted, logged)."""
        dev = self.device
        try:
            msg = wire.decode(
                payload, max_size=wire.COMMAND_MAX_SIZE, kinds=wire.COMMAND_KINDS, source=dev.name
            )
        except ProtocolError as exc:
            self._refuse("bad_commands", f"{exc} (on {key})")
            return None
        expected = self.keys.cmd(_COMMAND_TOPICS[msg.kind])
        if key != expected:
            self._refuse("bad_commands", f"{msg.kind.name} on {key}, expected {expected}")
            return None
        if self.verifier is None:
            return "", msg
        try:
            return self.verifier.verify(msg, key, dev.name), msg
        except AccessDenied as exc:
            self._refuse("unauthorized_commands", str(exc))
            return None

    # -- loop-thread work ------------------------------------------------------------------
    def _flush_counters(self) -> None:
        with self._tally_lock:
            tally, self._tally = self._tally, Counter()
        for counter, n in tally.items():
            self.device.count(counter, n)
        if tally.get("dropped_commands"):
            self._log.warning(
                "dropped", "%s: a sender's command queue was full, %d commands dropped",
                self.device.name, tally["dropped_commands"],
            )

    def handle_commands(self) -> None:
        """Apply the admitted commands, the senders' queues in turn (each in its own order)."""
        self._flush_counters()
        with self._tally_lock:
            batches = [list(q) for q in self._queues.values() if q]
            for q in self._queues.values():
                q.clear()
        for turn in itertools.zip_longest(*batches):
            for msg in turn:
                if msg is not None:
                    self._run_command(msg)

    def _run_command(self, msg: wire.Message) -> None:
        dev = self.device
        try:
            self._execute(msg)
            dev.count("remote_commands")
        except (CommandRejected, EStopActive, ProtocolError) as exc:
            # already counted (by the base classes, which also held the device still, or _execute)
            self._log.warning("exec", "%s: command %s refused: %s", dev.name, msg.kind.name, exc)
        except DepthServoError as exc:  # not active, device fault
            dev.count("rejected_commands")
            self._log.warning("exec", "%s: command %s refused: %s", dev.name, msg.kind.name, exc)

    def _reject(self, counter: str, reason: str) -> None:
        self.device.count(counter)
        self._log.warning(counter, "%s: %s rejected: %s", self.device.name, counter.replace("_", " "), reason)

    def _authenticate(self, msg: wire.Message, key: str) -> bool:
        if self.verifier is None:
            return True
        try:
            self.verifier.verify(msg, key, self.device.name)
            return True
        except AccessDenied as exc:
            self._reject("unauthorized_commands", str(exc))
            return False

    def _execute(self, msg: wire.Message) -> None:
        dev = self.device
        kind = msg.kind
        if not isinstance(dev, MotionDevice):
            dev.count("rejected_commands")
            raise ProtocolError(dev.name, f"a {dev.kind} takes no {kind.name} commands")
        if kind == Kind.STOP:
            dev.stop()
        elif kind == Kind.ESTOP:
            dev.estop(msg.text() or "remote e-stop")
        elif kind == Kind.RESET_ESTOP:
            dev.reset_estop()
        elif kind == Kind.JOINT_VELOCITY and isinstance(dev, JointVelocityDevice):
            dev.set_joint_velocity(msg.arrays[Role.VELOCITY])
        elif kind == Kind.POSITION and isinstance(dev, PanTilt):
            target, speed = msg.arrays[Role.POSITION], msg.arrays[Role.SPEED]
            if target.shape != (2,) or speed.shape != (2,) or not np.all(np.isfinite(speed)):
                dev.count("rejected_commands")
                raise ProtocolError(dev.name, "position command needs 2 targets and 2 finite speeds")
            dev.move_to(float(target[0]), float(target[1]), speed=float(np.max(np.abs(speed))))
        elif kind == Kind.BASE_VELOCITY and isinstance(dev, WheeledBase):
            v = msg.arrays[Role.VELOCITY]
            if v.shape != (2,):
                dev.count("rejected_commands")
                raise ProtocolError(dev.name, f"base velocity needs (v, omega), got shape {v.shape}")
            dev.set_velocity(float(v[0]), float(v[1]))
        else:
            dev.count("rejected_commands")
            raise ProtocolError(dev.name, f"a {dev.kind} does not take {kind.name} commands")

    def handle_queries(self) -> None:
        answer_queries(self._queryables, self._answer)

    def _signed_json(self, value: Any, key: str) -> bytes:
        msg = wire.encode_json(value)
        return bytes(self.signer.sign(msg, key) if self.signer is not None else msg)

    def _answer(self, query: zenoh.Query, key: str) -> None:
        dev = self.device
        try:
            if key == self.keys.lifecycle:
                reply = self._lifecycle(query)
            else:
                what = key.rsplit("/", 1)[-1]
                info = describe(dev, self.backend, self.rig_name)
                if what == "info":
                    signed_by = self.signer.user if self.signer is not None else None
                    reply = {**info, **self.extra_info, "epoch": self.epoch.hex(), "signed_by": signed_by}
                elif what == "health":
                    reply = dev.health().to_dict()
                elif what == "intrinsics":
                    reply = info.get("intrinsics") or {}
                else:
                    reply = {
                        k: info[k]
                        for k in (
                            "limits",
                            "cartesian_limits",
                            "max_linear",
                            "max_angular",
                            "watchdog_timeout_s",
                        )
                        if k in info
                    }
            query.reply(key, self._signed_json(reply, key))
        except DepthServoError as exc:
            query.reply_err(self._signed_json({"error": str(exc), "type": type(exc).__name__}, key))

    def _lifecycle(self, query: zenoh.Query) -> dict[str, Any]:
        dev = self.device
        if str(query.key_expr) != self.keys.lifecycle:
            self._reject("bad_commands", f"lifecycle query on {query.key_expr} (must name the key exactly)")
            raise AccessDenied(dev.name, "lifecycle queries must name the lifecycle key exactly")
        payload = query.payload
        if payload is None or len(payload) > wire.COMMAND_MAX_SIZE:
            self._reject("bad_commands", "lifecycle query without a valid payload")
            raise ProtocolError(dev.name, "lifecycle query needs a LIFECYCLE message")
        try:
            msg = wire.decode(
                payload.to_bytes(),
                max_size=wire.COMMAND_MAX_SIZE,
                kinds=frozenset({Kind.LIFECYCLE}),
                source=dev.name,
            )
        except ProtocolError as exc:
            self._reject("bad_commands", str(exc))
            raise
        if not self._authenticate(msg, self.keys.lifecycle):
            raise AccessDenied(dev.name, "lifecycle transition refused by the access rules")
        transition = msg.text()
        if transition not in LIFECYCLE_TRANSITIONS:
            self._reject("bad_commands", f"unknown transition {transition!r}")
            raise ProtocolError(
                dev.name, f"unknown transition {transition!r} (allowed: {LIFECYCLE_TRANSITIONS})"
            )
        log.info("%s: remote %s", dev.name, transition)
        if transition == "activate":
            if dev.state == LifecycleState.ERROR:  # fail closed: only an explicit recover clears it
                raise LifecycleError(
                    dev.name,
                    f"is in ERROR ({dev.last_error}); fix the cause, then recover() and activate() again",
                )
            dev.activate()
        elif transition == "deactivate":
            dev.deactivate()
        elif transition == "recover":
            dev.recover()
        elif isinstance(dev, MotionDevice):
            if transition == "reset_estop":
                dev.reset_estop()
            elif transition == "estop":
                dev.estop("remote e-stop")
            else:
                dev.stop()
        return {"ok": True, "state": dev.state.value, "health": dev.health().to_dict()}

    def poll(self) -> None:
        if isinstance(self.device, MotionDevice):
            self.device.poll()

    def publish_state(self) -> None:
        dev = self.device
        if dev.state in (LifecycleState.UNCONFIGURED, LifecycleState.CLOSED):
            return
        try:
            if isinstance(dev, JointVelocityDevice):
                self._state_seq += 1
                self.outbox.put(
                    self._pubs["joint_state"], wire.encode_joint_state(dev.joint_state(), self._state_seq)
                )
            elif isinstance(dev, WheeledBase):
                self._state_seq += 1
                self.outbox.put(self._pubs["odometry"], wire.encode_odometry(dev.odometry(), self._state_seq))
            elif isinstance(dev, Imu) and dev.state == LifecycleState.ACTIVE:
                samples = dev.read()
                if samples:
                    self._state_seq += 1
                    self.outbox.put(self._pubs["imu"], wire.encode_imu_samples(samples, self._state_seq))
        except DepthServoError as exc:
            self._log.warning("state", "%s: reading state failed: %s", dev.name, exc)

    def publish_frame_if_due(self, now: float) -> None:
        """Read and publish a frame when one is due (simulated rigs, loop thread)."""
        cam = self.device
        if not isinstance(cam, DepthCamera) or cam.state != LifecycleState.ACTIVE:
            return
        rate = max(cam.rate_hz, 1e-3)
        if self._frame_t0 is None:
            self._frame_t0 = now
            self._next_frame_t = now
        if self._next_frame_t is not None and now + 1e-9 < self._next_frame_t:
            return
        k = math.floor((now - self._frame_t0) * rate + 1e-6)
        self._next_frame_t = self._frame_t0 + (k + 1) / rate
        self._publish_frame(timeout=0.0)

    def _camera(self) -> DepthCamera:
        if not isinstance(self.device, DepthCamera):
            raise DeviceError(self.device.name, f"is a {self.device.kind}, not a depth camera: no frames")
        return self.device

    def _publish_frame(self, timeout: float | None) -> None:
        cam = self._camera()
        try:
            frame = cam.read(timeout=timeout)
        except DepthServoError as exc:
            self._log.warning("frame", "%s: no frame: %s", cam.name, exc)
            return
        stamp = (frame.timestamp, frame.sequence)
        if stamp == self._last_frame_stamp:
            return  # the camera had no new frame yet
        self._last_frame_stamp = stamp
        self.outbox.put(self._pubs["depth"], frame)

    def start_camera_thread(self) -> None:
        """Hardware cameras block in read(): give each its own thread."""
        cam = self._camera()

        def run() -> None:
            while not self._stop.is_set():
                if cam.state != LifecycleState.ACTIVE:
                    self._stop.wait(0.05)
                    continue
                self._publish_frame(timeout=1.0)

        self._camera_thread = threading.Thread(target=run, name=f"camera-{cam.name}", daemon=True)
        self._camera_thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._camera_thread is not None:
            self._camera_thread.join(2.0)
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception as exc:
                log.debug("undeclare token: %s", exc)
            self._token = None
        self.outbox.close()
        for obj in [*self._declared, *self._queryables, *self._pubs.values()]:
            try:
                obj.undeclare()
            except Exception as exc:
                log.debug("undeclare: %s", exc)
        self._declared.clear()
        self._queryables.clear()
        self._pubs.clear()


_COMMAND_TOPICS: dict[Kind, str] = {
    Kind.JOINT_VELOCITY: "joint_velocity",
    Kind.STOP: "stop",
    Kind.POSITION: "position",
    Kind.BASE_VELOCITY: "base_velocity",
    Kind.ESTOP: "estop",
    Kind.RESET_ESTOP: "reset_estop",
}


def command_topic(kind: Kind) -> str:
    """The key suffix (under ``<ns>/<device>/cmd/``) that carries commands of ``kind``."""
    return _COMMAND_TOPICS[kind]


class RigServer:
    """Serve devices of a built rig over one Zenoh session."""

    def __init__(
        self,
        rig: Rig,
        session: zenoh.Session,
        *,
        namespace: str,
        devices: list[str] | None = None,
        verifier: Verifier | None = None,
        security: NodeSecurity | None = None,
        tick_s: float = 0.005,
        state_period_s: float = 0.01,
        activate_all: bool = False,
    ) -> None:
        for what, value in (("tick_s", tick_s), ("state_period_s", state_period_s)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and 0.0 < value <= 60.0):
                raise ConfigError("", f"RigServer {what}", f"must be a period in (0, 60] s, got {value!r}")
        self.rig = rig
        self.session = session
        self.namespace = namespace
        self.tick_s = tick_s
        self.state_period_s = state_period_s
        self.activate_all = activate_all
        names = list(devices) if devices else list(rig.devices)
        unknown = [n for n in names if n not in rig.devices]
        if unknown:
            raise DepthServoError(
                f"serve: no device {unknown} in rig {rig.config.name!r} (devices: {', '.join(rig.devices)})"
            )
        self.servers = [
            DeviceServer(
                session,
                DeviceKeys(namespace, n),
                rig.devices[n],
                backend=rig.config.devices[n].backend,
                rig_name=rig.config.name,
                verifier=verifier,
                security=security,
            )
            for n in names
        ]
        self._wall = WallClock()
        self._wall0 = 0.0
        self._sim0 = 0.0
        self._next_state = 0.0
        self._started = False

    @property
    def clock(self) -> Clock:
        return self.rig.clock

    @property
    def simulated(self) -> bool:
        return isinstance(self.rig.clock, SimClock)

    def start(self) -> None:
        """Connect the devices, activate sensors (motion devices wait for a remote 'activate')."""
        for srv in self.servers:
            dev = srv.device
            dev.connect()
            if self.activate_all or not isinstance(dev, MotionDevice):
                dev.activate()
        for srv in self.servers:
            srv.declare()
            if not self.simulated and isinstance(srv.device, DepthCamera):
                srv.start_camera_thread()
        self._wall0 = self._wall.now()
        self._sim0 = self.clock.now()
        if self.simulated:  # a stamp s of this rig is monotonic time s + offset (CLOCK_MONOTONIC)
            clock = {"type": "sim", "monotonic_offset_s": self._wall0 - self._sim0}
            for srv in self.servers:
                srv.extra_info["clock"] = clock
        self._started = True

    def tick(self) -> None:
        """One loop iteration (see the module doc)."""
        for srv in self.servers:
            srv.handle_queries()
            srv.handle_commands()
        if self.simulated:
            target = self._sim0 + (self._wall.now() - self._wall0)
            if target > self.clock.now():
                self.clock.sleep_until(target)
        for srv in self.servers:
            srv.poll()
        now = self.clock.now()
        if now >= self._next_state:
            self._next_state = now + self.state_period_s
            for srv in self.servers:
                srv.publish_state()
        if self.simulated:
            for srv in self.servers:
                srv.publish_frame_if_due(now)

    def serve(
        self,
        stop: threading.Event | None = None,
        duration: float | None = None,
        on_tick: Callable[[], None] | None = None,
    ) -> None:
        """Run ticks in real time until ``stop`` is set or ``duration`` (wall seconds) has passed.

        ``on_tick`` runs in the loop thread after every tick (extra queryables of a tool or test
        that must not touch the devices from another thread).
        """
        if not self._started:
            self.start()
        stop = stop or threading.Event()
        t_end = None if duration is None else self._wall.now() + duration
        next_tick = self._wall.now()
        while not stop.is_set():
            self.tick()
            if on_tick is not None:
                on_tick()
            now = self._wall.now()
            if t_end is not None and now >= t_end:
                break
            next_tick = max(next_tick + self.tick_s, now)
            self._wall.sleep_until(next_tick)

    def close(self) -> None:
        for srv in self.servers:
            srv.close()
