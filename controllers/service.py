"""Controllers as services over Zenoh: start, stop, re-target and query a running control loop.

:class:`ControllerService` wraps any loop body ``step_fn(reference)`` (one iteration: read the
sensors, run the pure law, command the devices) into a service that other programs drive::

    ns/ctl/<name>/cmd/start      query: start stepping (``on_start`` runs first)
    ns/ctl/<name>/cmd/stop       query: stop stepping (``on_stop`` runs: stop the devices)
    ns/ctl/<name>/cmd/retarget   query: new reference (JSON, or a depth frame) -> ``decode_reference``
    ns/ctl/<name>/info           query: the current status (state, step count, last step status)
    ns/ctl/<name>/status         published after every step and every state change (JSON)
    ns/ctl/<name>/alive          liveliness token

A runner uses it like this (``depthservo run`` with ``transport: {type: zenoh}``)::

    def step(reference):                       # one loop iteration, returns a LawOutput
        frame = camera.read(timeout=1.0)
        out = law.step(frame, reference)
        arm.set_twist(out.twist) if out.moving else arm.stop()
        return out

    with ControllerService(rig.config.transport, ns, "servo", step,
                           reference=initial_reference, on_stop=arm.stop,
                           decode_reference=my_decoder, autostart=True) as service:
        service.spin()                         # until SIGINT / service.shutdown()

Failures: a step raising :class:`depthservo.hal.errors.DeviceLost` or
:class:`depthservo.hal.errors.DeviceTimeout` puts
the service in ``holding`` (``on_stop`` runs, the status says why) and the step is retried every
``retry_s`` until the device is back, then the service carries on by itself; any other error puts
it in ``failed`` until the next ``start``. A step may return ``StepReport(done=True)`` (or a
LawOutput whose status is ``converged`` when ``stop_on_converged``) to finish the run.

:class:`ControllerClient` is the other side: start/stop/retarget/status and a status subscriber.
When the rig restricts command publishers (``transport.access_control.command_publishers``) every
query must be signed (the client signs with the rig's ``auth`` user) for this run of the service
(the ``epoch`` in its status: a command captured before a restart is refused after it), and the
service refuses, counts and logs the others, as devices do (:mod:`depthservo.hal.transport.security`).
With a signer the service signs its status samples (attachment) and its replies.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from depthservo.controllers.base import LawOutput, StepStatus, scalar_info
from depthservo.controllers.controller import RetargetRequest, ServoTask
from depthservo.controllers.loop import ServoLoop
from depthservo.hal.clock import Clock, WallClock
from depthservo.hal.config import RigConfig, TransportConfig
from depthservo.hal.errors import ConfigError, DepthServoError, DeviceLost, DeviceTimeout, ProtocolError
from depthservo.hal.transport import wire
from depthservo.hal.transport.security import (
    AccessDenied,
    NodeSecurity,
    PublishedCheck,
    Signer,
    Verifier,
    epoch_of,
    new_epoch,
)
from depthservo.hal.transport.session import (
    ControllerKeys,
    answer_queries,
    close_at_exit,
    node_security,
    open_session,
)
from depthservo.hal.transport.wire import Kind, Role
from depthservo.hal.types import DepthFrame

log = logging.getLogger(__name__)

VERBS = ("start", "stop", "retarget")


class ServiceState(StrEnum):
    STOPPED = "stopped"
    RUNNING = "running"
    HOLDING = "holding"
    FAILED = "failed"
    FINISHED = "finished"


@dataclass
class StepReport:
    """What a step returns when it is not a :class:`LawOutput`: a status, an error, scalars, and
    (``done``) whether the run is over and why (``reason``, a StopReason value)."""

    status: str = StepStatus.OK.value
    error_norm: float = float("nan")
    info: dict[str, float] = field(default_factory=dict)
    done: bool = False
    reason: str | None = None


StepFn = Callable[[Any], LawOutput | StepReport | Mapping[str, Any] | None]


def _default_decode(request: RetargetRequest) -> Any:
    return request.frame if request.frame is not None else request.json


def _report(result: LawOutput | StepReport | Mapping[str, Any] | None) -> StepReport:
    if result is None:
        return StepReport()
    if isinstance(result, StepReport):
        return result
    if isinstance(result, LawOutput):
        return StepReport(result.status.value, float(result.error_norm), scalar_info(result.info))
    if isinstance(result, Mapping):
        return StepReport(
            str(result.get("status", "ok")),
            float(result.get("error_norm", math.nan)),
            dict(result.get("info", {})),
            bool(result.get("done", False)),
        )
    raise TypeError(f"step_fn returned {type(result).__name__}; expected LawOutput, StepReport or a mapping")


class ControllerService:
    """Run ``step_fn`` as a Zenoh service (see the module doc)."""

    def __init__(
        self,
        session_config: zenoh.Session | zenoh.Config | TransportConfig,
        namespace: str,
        name: str,
        step_fn: StepFn,
        *,
        reference: Any = None,
        decode_reference: Callable[[RetargetRequest], Any] | None = None,
        on_start: Callable[[], None] | None = None,
        on_stop: Callable[[], None] | None = None,
        period_s: float | None = None,
        clock: Clock | None = None,
        autostart: bool = False,
        retry_s: float = 0.1,
        stop_on_converged: bool = False,
        verifier: Verifier | None = None,
        signer: Signer | None = None,
    ) -> None:
        self.keys = ControllerKeys(namespace, name)
        self.name = name
        self.step_fn = step_fn
        self.reference = reference
        self.decode_reference = decode_reference or _default_decode
        self.on_start = on_start
        self.on_stop = on_stop
        self.period_s = period_s
        self.clock = clock or WallClock()
        self.retry_s = retry_s
        self.stop_on_converged = stop_on_converged
        self.counters: Counter[str] = Counter()
        self.state = ServiceState.STOPPED
        self.steps = 0
        self.last = StepReport(status="idle")
        self.last_error: str | None = None
        self._shutdown = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._own_session = not isinstance(session_config, zenoh.Session)
        if isinstance(session_config, zenoh.Session):
            self.session = session_config
        elif isinstance(session_config, TransportConfig):
            self.session = open_session(session_config)
            security = node_security(session_config)
            verifier = verifier if verifier is not None else security.commands
            signer = signer if signer is not None else security.signer
        else:
            self.session = zenoh.open(session_config)
            close_at_exit(self.session)
        self.verifier = verifier
        self.signer = signer
        #: this run of the service: commands must be signed for it (announced in the status)
        epoch = verifier.epoch if verifier is not None else signer.epoch if signer is not None else None
        self.epoch = epoch or new_epoch()
        self._wall = WallClock()
        self._status_pub = self.session.declare_publisher(
            self.keys.status,
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.DATA_HIGH,
        )
        self._queryables = [self.session.declare_queryable(self.keys.cmd(v)) for v in VERBS]
        self._queryables.append(self.session.declare_queryable(self.keys.info))
        self._token = self.session.liveliness().declare_token(self.keys.alive)
        self._seq = 0
        if autostart:
            self.start()

    # -- local control (also what the queries do) ------------------------------------------------
    def start(self) -> None:
        if self.on_start is not None:
            self.on_start()
        self.state = ServiceState.RUNNING
        self.last_error = None
        self._next_t: float | None = None
        self._publish_status()
        self._wake.set()
        log.info("controller %s started", self.name)

    def stop(self) -> None:
        self._halt()
        self.state = ServiceState.STOPPED
        self._publish_status()
        log.info("controller %s stopped", self.name)

    def retarget(self, reference: Any) -> None:
        self.reference = reference
        self.counters["retargets"] += 1
        self._publish_status()

    def status(self) -> dict[str, Any]:
        last = self.last
        return {
            "name": self.name,
            "state": self.state.value,
            "steps": self.steps,
            "status": last.status,
            "error_norm": wire.finite_or_none(last.error_norm),
            "reason": last.reason,
            "info": {k: wire.finite_or_none(v) for k, v in scalar_info(last.info).items()},
            "last_error": self.last_error,
            "counters": dict(self.counters),
            "time": time.time(),
            "epoch": self.epoch.hex(),
        }

    def _halt(self) -> None:
        if self.on_stop is not None:
            try:
                self.on_stop()
            except DepthServoError as exc:
                log.warning("controller %s: on_stop failed: %s", self.name, exc)

    # -- the loop ------------------------------------------------------------------------------
    def spin(
        self, stop: threading.Event | None = None, duration: float | None = None, max_steps: int | None = None
    ) -> None:
        """Serve queries and step while running, until ``shutdown()``/``stop`` or a budget ends."""
        t_end = None if duration is None else self._wall.now() + duration
        steps0 = self.steps
        while not self._shutdown.is_set() and not (stop is not None and stop.is_set()):
            self.handle_queries()
            if t_end is not None and self._wall.now() >= t_end:
                break
            if max_steps is not None and self.steps - steps0 >= max_steps:
                break
            if self.state in (ServiceState.RUNNING, ServiceState.HOLDING):
                self.step_once()
            else:
                self._wake.wait(0.01)  # idle: poll the queryables at 100 Hz
                self._wake.clear()

    def step_once(self) -> None:
        """One iteration: step, publish the status, handle failures (see the module doc)."""
        try:
            report = _report(self.step_fn(self.reference))
        except (DeviceLost, DeviceTimeout) as exc:
            self.counters["device_lost" if isinstance(exc, DeviceLost) else "device_timeouts"] += 1
            if self.state != ServiceState.HOLDING:
                log.warning("controller %s holding: %s", self.name, exc)
            self.state = ServiceState.HOLDING
            self.last_error = str(exc)
            self.last = StepReport(status="device_lost" if isinstance(exc, DeviceLost) else "device_timeout")
            self._halt()
            self._publish_status()
            self._shutdown.wait(self.retry_s)
            return
        except Exception as exc:
            log.exception("controller %s failed", self.name)
            self.counters["failures"] += 1
            self.state = ServiceState.FAILED
            self.last_error = f"{type(exc).__name__}: {exc}"
            self.last = StepReport(status="error")
            self._halt()
            self._publish_status()
            return
        if self.state == ServiceState.HOLDING:
            log.info("controller %s resumed", self.name)
        self.state = ServiceState.RUNNING
        self.steps += 1
        self.last = report
        if report.done or (self.stop_on_converged and report.status == StepStatus.CONVERGED.value):
            self._halt()
            self.state = ServiceState.FINISHED
        self._publish_status()
        if self.period_s is not None:
            now = self.clock.now()
            self._next_t = now + self.period_s if self._next_t is None else self._next_t + self.period_s
            if self._next_t < now:
                self._next_t = now
            self.clock.sleep_until(self._next_t)

    def _publish_status(self) -> None:
        self._seq += 1
        try:
            msg = wire.encode_json(self.status(), stamp=time.time(), sequence=self._seq)
            if self.signer is None:
                self._status_pub.put(msg)
            else:
                self._status_pub.put(msg, attachment=self.signer.attachment(msg, self.keys.status))
        except Exception as exc:  # a closing session
            log.debug("status publish failed: %s", exc)

    # -- queries -------------------------------------------------------------------------------
    def handle_queries(self) -> None:
        answer_queries(self._queryables, self._answer)

    def _answer(self, query: zenoh.Query, key: str) -> None:
        try:
            if key == self.keys.info:
                reply = self.status()
            else:
                verb = key.rsplit("/", 1)[-1]
                msg = self._checked(query, key)
                if verb == "start":
                    self.start()
                elif verb == "stop":
                    self.stop()
                else:
                    self.retarget(self.decode_reference(_retarget_request(msg)))
                reply = {"ok": True, **self.status()}
            query.reply(key, self._signed_json(reply, key))
        except Exception as exc:  # a bad request or a failing decode_reference: the service goes on
            if not isinstance(exc, (DepthServoError, ValueError, TypeError)):
                log.exception("controller %s: %s query failed", self.name, key)
            query.reply_err(self._signed_json({"error": str(exc), "type": type(exc).__name__}, key))

    def _signed_json(self, value: Any, key: str) -> bytes:
        msg = wire.encode_json(value)
        return bytes(self.signer.sign(msg, key) if self.signer is not None else msg)

    def _reject(self, counter: str, reason: str) -> None:
        self.counters[counter] += 1
        log.warning("controller %s: %s: %s", self.name, counter.replace("_", " "), reason)

    def _checked(self, query: zenoh.Query, key: str) -> wire.Message | None:
        """Decode (and authenticate) a command query; None when it has no payload and needs none."""
        if str(query.key_expr) != key:
            self._reject("bad_commands", f"query on {query.key_expr} must name {key} exactly")
            raise AccessDenied(self.name, "command queries must name the key exactly")
        payload = query.payload
        if payload is None:
            if self.verifier is not None:
                self._reject("unauthorized_commands", f"unsigned {key}")
                raise AccessDenied(self.name, "this service requires signed commands")
            return None
        try:
            msg = wire.decode(payload.to_bytes(), source=self.name)
        except ProtocolError as exc:
            self._reject("bad_commands", str(exc))
            raise
        if self.verifier is not None:
            try:
                self.verifier.verify(msg, key, self.name)
            except AccessDenied as exc:
                self._reject("unauthorized_commands", str(exc))
                raise
        return msg

    # -- lifetime ------------------------------------------------------------------------------
    def run_in_thread(self) -> threading.Thread:
        """``spin()`` in a background thread (stopped by :meth:`shutdown`)."""
        self._thread = threading.Thread(target=self.spin, name=f"controller-{self.name}", daemon=True)
        self._thread.start()
        return self._thread

    def shutdown(self) -> None:
        self._shutdown.set()
        self._wake.set()

    def close(self) -> None:
        self.shutdown()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(2.0)
        if self.state in (ServiceState.RUNNING, ServiceState.HOLDING):
            self._halt()
            self.state = ServiceState.STOPPED
            self._publish_status()
        declared: list[Any] = [self._token, self._status_pub, *self._queryables]
        for obj in declared:
            try:
                obj.undeclare()
            except Exception as exc:
                log.debug("undeclare: %s", exc)
        if self._own_session:
            self.session.close()

    def __enter__(self) -> ControllerService:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _retarget_request(msg: wire.Message | None) -> RetargetRequest:
    if msg is None:
        raise ProtocolError("controller", "retarget needs a payload (a JSON reference or a depth frame)")
    if msg.kind == Kind.JSON:
        return RetargetRequest(json=wire.decode_json(msg))
    if msg.kind == Kind.DEPTH_FRAME:
        copy = wire.Message(
            msg.kind, {r: a.copy() for r, a in msg.arrays.items()}, msg.stamp, msg.frame_id, msg.sequence
        )
        return RetargetRequest(frame=wire.decode_depth_frame(copy))
    raise ProtocolError("controller", f"retarget takes JSON or a depth frame, not {msg.kind.name}")


class ControllerClient:
    """Drive a :class:`ControllerService` from another program.

    With a ``signer`` its commands are signed for the service's current run (the ``epoch`` of its
    status, asked before each command); with a ``check`` (the rig's controllers check) only replies
    and statuses that a controller signed are taken.
    """

    def __init__(
        self,
        session: zenoh.Session,
        namespace: str,
        name: str,
        *,
        signer: Signer | None = None,
        timeout_s: float = 2.0,
        check: PublishedCheck | None = None,
    ) -> None:
        self.session = session
        self.keys = ControllerKeys(namespace, name)
        self.signer = signer
        self.timeout_s = timeout_s
        self.check = check

    @classmethod
    def for_transport(
        cls,
        session: zenoh.Session,
        transport: TransportConfig,
        name: str,
        security: NodeSecurity | None = None,
    ) -> ControllerClient:
        sec = security or node_security(transport)
        return cls(session, transport.namespace, name, signer=sec.signer, check=sec.controllers)

    def _payload(self, message: bytearray, key: str) -> bytes:
        if self.signer is None:
            return bytes(message)
        return bytes(self.signer.sign(message, key, epoch_of(self._call("info"))))

    def _decode(self, payload: bytes, key: str) -> dict[str, Any] | None:
        msg = wire.decode(payload)
        if self.check is not None:
            try:
                self.check.reply(msg, key, f"controller {self.keys.name}", None)
            except AccessDenied as exc:
                log.warning("controller %s: unauthenticated reply dropped: %s", self.keys.name, exc)
                return None
        return dict(wire.decode_json(msg))

    def _call(self, verb: str, message: bytearray | None = None) -> dict[str, Any]:
        key = self.keys.cmd(verb) if verb in VERBS else self.keys.info
        if message is None and verb in VERBS:
            message = wire.encode(
                Kind.LIFECYCLE, {Role.TEXT: np.frombuffer(verb.encode(), np.uint8)}, stamp=time.time()
            )
        payload = self._payload(message, key) if message is not None else None
        for reply in self.session.get(key, payload=payload, timeout=self.timeout_s):
            sample = reply.ok if reply.ok is not None else reply.err
            value = self._decode(sample.payload.to_bytes(), key) if sample is not None else {}
            if value is None:
                continue
            if reply.ok is not None:
                return value
            raise DepthServoError(f"controller {self.keys.name}: {verb} refused: {value.get('error', value)}")
        raise DeviceTimeout(f"controller {self.keys.name}", f"no reply to {verb} within {self.timeout_s} s")

    def start(self) -> dict[str, Any]:
        return self._call("start")

    def stop(self) -> dict[str, Any]:
        return self._call("stop")

    def status(self) -> dict[str, Any]:
        return self._call("info")

    def retarget(self, reference: Any) -> dict[str, Any]:
        """New reference: a JSON-able value, or a :class:`DepthFrame` (a desired depth map)."""
        if isinstance(reference, DepthFrame):
            message = wire.encode_depth_frame(reference)
        else:
            message = wire.encode_json(reference, stamp=time.time())
        return self._call("retarget", message)

    def subscribe_status(self, callback: Callable[[dict[str, Any]], None]) -> Any:
        """Call ``callback(status)`` for every published status (only those a controller signed,
        with a ``check``); returns the subscriber (undeclare it)."""
        key = self.keys.status

        def on_sample(sample: zenoh.Sample) -> None:
            payload = sample.payload.to_bytes()
            try:
                if self.check is not None:
                    att = sample.attachment
                    self.check.sample(payload, att.to_bytes() if att is not None else None, key, key, None)
                callback(dict(wire.decode_json(wire.decode(payload))))
            except (ProtocolError, AccessDenied) as exc:
                log.warning("bad controller status: %s", exc)

        return self.session.declare_subscriber(key, on_sample)


def controller_step(task: ServoTask, loop: ServoLoop[Any]) -> StepFn:
    """The service's step for a :class:`ServoTask`: one loop iteration and the stop policy."""

    def step(reference: Any) -> StepReport:
        if reference is None:
            task.actuator.stop()
            return StepReport(StepStatus.NO_REFERENCE.value)
        out, _, _ = loop.step(reference)
        decision = loop.monitor.update(out)
        lin, ang = out.speeds()
        info = scalar_info(out.info)
        info.update(v=lin, w=ang, residual=out.residual, inlier_fraction=out.inlier_fraction,
                    valid_fraction=out.valid_fraction)
        return StepReport(
            out.status.value, float(out.error_norm), info, done=decision is not None,
            reason=decision.value if decision is not None else None,
        )

    return step


def serve_controller(
    config: RigConfig,
    source: str = "<rig>",
    reference: Any = None,
    stop: threading.Event | None = None,
    on_ready: Callable[[ControllerService], None] | None = None,
    reference_file: Path | None = None,
) -> None:
    """Serve the rig's controller (any registered type) over Zenoh until ``stop`` is set.

    The rig's devices are built (typically Zenoh proxies to devices another process serves), the
    controller spec builds its :class:`ServoTask`, and a :class:`ControllerService` named after the
    controller type runs it under ``<namespace>/ctl/<type>/``. With a ``reference`` it starts at
    once (``reference_file`` is read by the spec against the rig's devices, e.g. a depth PNG);
    otherwise it waits for a ``retarget`` (decoded by the spec) and a ``start``. A run ends
    when the stop policy says so (its reason is in the published status). Signal handling is the
    caller's: set ``stop`` to end.
    """
    from depthservo.controllers.controller import controller_params, controller_spec, role_devices
    from depthservo.hal.rig import build_rig

    spec = controller_spec(config, source)
    params = controller_params(spec, config, source)
    rig = build_rig(config, source=source)
    try:
        rig.activate()
        task = spec.build(params, role_devices(spec, config, rig.devices, source))
        loop = task.loop(rig.clock)
        if reference is None and reference_file is not None:
            reference = spec.reference_from_file(reference_file, task)

        def restart() -> None:
            loop.monitor.reset()
            task.law.reset()

        session = next(
            (v for k, v in rig.context.resources.items() if k.startswith("zenoh.session")), config.transport
        )
        security = rig.context.resource("zenoh.security", lambda: node_security(config.transport))
        if security.commands is not None and security.signer is None:
            raise ConfigError(
                source, "transport.auth.password",
                "with access_control the controller signs its commands and status: give its own password",
            )
        name = config.controller.type if config.controller is not None else "controller"
        with ControllerService(
            session, config.transport.namespace, name, controller_step(task, loop),
            reference=reference, on_start=restart, on_stop=task.actuator.stop, period_s=loop.period_s,
            autostart=reference is not None, verifier=security.commands, signer=security.signer,
            decode_reference=lambda request: spec.decode_reference(request, task),
        ) as service:
            log.info("controller %s served under %s", name, config.transport.namespace)
            if on_ready is not None:
                on_ready(service)
            service.spin(stop)
    finally:
        rig.close()
