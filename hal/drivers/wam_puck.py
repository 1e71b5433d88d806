"""Barrett WAM 4-DoF arm driven through its pucks over CAN.

Connect wakes the pucks (SET STAT = READY, then GET STAT until READY), reads CTS from each puck
(unless configured) and sets MODE IDLE. Activate checks that the safety module is ACTIVE and sets
MODE VELOCITY (or TORQUE). An I/O loop then runs at ``rate_hz`` (default 500 Hz, the
WAM's 2 ms control period): GET P to the whole WAM group, collect the four 22-bit position replies
(group 3), compute the joint state, send one packed command frame to group 1, and every
``heartbeat_period_s`` a heartbeat to the safety module; then ``poll()`` (interface watchdog).

Counts and radians: a motor angle is m = 2 pi counts / CTS and the joints are q = A m + q_offset,
with A the motor-to-joint transmission (``joint_from_motor``; default
:data:`depthservo.hal.drivers.wam_protocol.WAM4_JOINT_FROM_MOTOR`: gear ratios N1 = 41.782, N2 = N3 = 27.836,
N4 = 17.860 and the J2/J3 differential n3 = 1.68, as in the open WAM driver OWD). Commands go the
other way: motor velocities w = A^-1 q_dot.

* VELOCITY mode: packed V frames, value = w CTS / (2 pi) / ``velocity_lsb_counts_s``.
* TORQUE mode: a motor-velocity I-P loop in this driver, tau = Ki int(w_cmd - w) dt - Kp w (the
  proportional term on the measurement only: no overshoot on a step of the command), sent as packed
  T frames, value = tau ``torque_counts_per_nm`` (saturated to +-8191).

Safety: the safety module's own heartbeat (it idles the pucks when the host goes quiet); a puck
silent for ``reply_timeout_s`` is a :class:`depthservo.hal.errors.DeviceTimeout` and the driver stops at once
(no commands, no heartbeat); the safety module idling the WAM is a :class:`depthservo.hal.errors.DeviceFault`.

Timing: a background thread with a wall clock (real hardware); lockstep with a
:class:`~depthservo.hal.clock.SimClock` (virtual bus, simulated pucks): cycles scheduled in simulated
time, replies during ``send``, every timeout in simulated time (see
:mod:`depthservo.hal.drivers.can_common` and docs/can_drivers.md).
"""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from collections.abc import Callable
from typing import Any, Literal, Unpack

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from depthservo.hal.drivers import wam_protocol as wp
from depthservo.hal.drivers.can_common import CanFrame, CanLink, IOLoop, check_lockstep_bus
from depthservo.hal.drivers.wam_protocol import WAM4_JOINT_FROM_MOTOR
from depthservo.hal.errors import (
    ConfigError,
    DepthServoError,
    DeviceError,
    DeviceFault,
    DeviceTimeout,
    ProtocolError,
)
from depthservo.hal.interfaces import Arm, LifecycleState
from depthservo.hal.rig import BuiltFromParams, DeviceContext, DeviceOptions
from depthservo.hal.robot_models import wam4
from depthservo.hal.types import JointState

log = logging.getLogger(__name__)

__all__ = ["WAM4_JOINT_FROM_MOTOR", "WamPuckArm"]


class WamPuckArm(BuiltFromParams, Arm):
    """Barrett WAM 4-DoF over CAN (pucks 1-4 + safety module): joint velocity or torque."""

    wall_time = False  # lockstep on a rig's SimClock (virtual bus only), threads on a wall clock

    class Params(BaseModel):
        model_config = ConfigDict(extra="forbid")
        interface: str = Field("socketcan", description="python-can interface: socketcan, virtual, ...")
        channel: str = Field("can0", description="bus channel: can0, vcan0, or a virtual bus name")
        bitrate: int | None = Field(1_000_000, description="bit/s for interfaces that set it (WAM: 1 Mbit/s)")
        puck_ids: tuple[int, int, int, int] = Field((1, 2, 3, 4), description="puck of each motor 1..4")
        rate_hz: float = Field(500.0, gt=0.0, le=1000.0, description="control rate (WAM: 500 Hz)")
        control_mode: Literal["velocity", "torque"] = Field("velocity", description="puck MODE used")
        reply_timeout_s: float = Field(0.05, gt=0.0, le=2.0, description="silence that is a DeviceTimeout")
        connect_timeout_s: float = Field(1.0, gt=0.0, description="time allowed for the first answers")
        wake_timeout_s: float = Field(2.0, gt=0.0, description="time allowed for STAT to become READY")
        cts: int | None = Field(None, gt=0, description="counts per motor revolution; None = read CTS")
        cts_property: int = Field(wp.DEFAULT_CTS_PROP, ge=0, le=127, description="property id of CTS")
        joint_from_motor: list[list[float]] | None = Field(
            None,
            description="4x4 transmission A, q = A m (rad); default: WAM gear ratios and J2/J3 differential",
        )
        joint_offset: tuple[float, float, float, float] = Field(
            (0.0, 0.0, 0.0, 0.0), description="joint angles (rad) at motor counts 0"
        )
        heartbeat_property: int = Field(
            wp.DEFAULT_HEARTBEAT_PROP, ge=0, le=127, description="safety heartbeat id"
        )
        heartbeat_period_s: float = Field(0.02, gt=0.0, description="period of the safety-module heartbeat")
        velocity_lsb_counts_s: float = Field(4.0, gt=0.0, description="counts/s per packed V unit")
        torque_counts_per_nm: float = Field(2472.0, gt=0.0, description="puck torque units per N m (motor)")
        torque_kp: float = Field(
            0.01, ge=0.0, description="torque mode: N m per rad/s of motor speed (damping)"
        )
        torque_ki: float = Field(0.1, ge=0.0, description="torque mode: N m per rad of integrated error")
        velocity_filter_s: float = Field(0.01, ge=0.0, description="time constant of the velocity estimate")
        check_safety_module: bool = Field(True, description="require the safety module ACTIVE on activate()")
        q_min: tuple[float, float, float, float] | None = Field(None, description="joint minima (rad)")
        q_max: tuple[float, float, float, float] | None = Field(None, description="joint maxima (rad)")
        qd_max: tuple[float, float, float, float] | None = Field(None, description="speed limits (rad/s)")

        @field_validator("puck_ids")
        @classmethod
        def _distinct_pucks(cls, v: tuple[int, int, int, int]) -> tuple[int, int, int, int]:
            if len(set(v)) != 4:
                raise ValueError(f"puck ids must be 4 distinct nodes, got {list(v)}")
            return v

        @field_validator("joint_from_motor")
        @classmethod
        def _invertible(cls, v: list[list[float]] | None) -> list[list[float]] | None:
            if v is not None:
                a = np.array(v, dtype=float)
                if a.shape != (4, 4) or not np.all(np.isfinite(a)) or abs(np.linalg.det(a)) < 1e-12:
                    raise ValueError("must be an invertible, finite 4x4 matrix")
            return v

    def __init__(self, name: str, params: Params | None = None, **options: Unpack[DeviceOptions]) -> None:
        p = params or WamPuckArm.Params()
        super().__init__(name, wam4(q_min=p.q_min, q_max=p.q_max, qd_max=p.qd_max), **options)
        self.params = p
        self.A = np.array(
            WAM4_JOINT_FROM_MOTOR if p.joint_from_motor is None else p.joint_from_motor, dtype=float
        )
        self.A_inv = np.linalg.inv(self.A)
        self.offset = np.array(p.joint_offset, dtype=float)
        self.cts = np.full(4, float(p.cts) if p.cts else np.nan)
        self._link: CanLink | None = None
        self._loop = IOLoop(f"{name}-io", 1.0 / p.rate_hz, self._cycle, self.clock)
        self._cond = threading.Condition()
        self._outbox: deque[CanFrame] = deque()
        self._props: dict[tuple[int, int], int] = {}
        self._counts: dict[int, tuple[int, float]] = {}
        self._last_reply: dict[int, float] = {}
        self._q = np.full(4, np.nan)
        self._qd = np.zeros(4)
        self._m_prev: np.ndarray | None = None
        self._t_prev = 0.0
        self._w_est = np.zeros(4)
        self._t_state = -np.inf
        self._poll_sent_at = 0.0
        self._t_last_cmd = 0.0
        self._qd_cmd = np.zeros(4)
        self._integral = np.zeros(4)
        self._polling = False
        self._commanding = False
        self._linked = False
        self._last_heartbeat = -np.inf
        self._heartbeat_no = 0
        self.fault: DeviceError | None = None
        self.cycle_hooks: list[Callable[[], None]] = []

    @classmethod
    def build(cls, name: str, params: WamPuckArm.Params, context: DeviceContext) -> WamPuckArm:
        """On the rig's clock: lockstep with ``clock: {type: sim}``, a wall-time thread otherwise."""
        check_lockstep_bus(context, name, params.interface)
        return super().build(name, params, context)  # type: ignore[no-any-return]

    @property
    def lockstep(self) -> bool:
        """True when the I/O runs in simulated time (the driver was given a SimClock)."""
        return self._loop.lockstep

    @property
    def stats(self) -> Any:
        return self._loop.stats

    # -- conversions -----------------------------------------------------------------------
    def joints_from_counts(self, counts: np.ndarray) -> np.ndarray:
        """q = A (2 pi counts / CTS) + q_offset."""
        return self.A @ (2.0 * math.pi * np.asarray(counts, dtype=float) / self.cts) + self.offset

    def motor_velocity_for(self, qd: np.ndarray) -> np.ndarray:
        """Motor angular velocities (rad/s) for joint velocities: w = A^-1 q_dot."""
        return self.A_inv @ np.asarray(qd, dtype=float)

    # -- lifecycle -------------------------------------------------------------------------
    def _connect(self) -> None:
        p = self.params
        filters = [
            {"can_id": 0x000, "can_mask": 0x41F, "extended": False},  # to the host
            {"can_id": 0x403, "can_mask": 0x41F, "extended": False},  # position replies
            {"can_id": 0x404, "can_mask": 0x41F, "extended": False},  # WAM group (safety idle)
        ]
        try:
            self._link = CanLink(self, p.interface, p.channel, p.bitrate, filters, self._loop.lockstep)
        except ValueError as exc:
            raise ConfigError("", f"{self.name}.params.interface", str(exc)) from None
        self.fault = None
        self._linked = True
        self._loop.start()
        try:
            self._wake(p)
        except DepthServoError:
            self._shutdown_link()
            raise
        now = self.clock.now()
        with self._cond:
            self._last_reply = dict.fromkeys(p.puck_ids, now)
            self._counts.clear()
            self._m_prev = None
            self._polling = True
        if self._loop.lockstep:
            if self._loop.run_until(lambda: bool(np.all(np.isfinite(self._q))), p.connect_timeout_s):
                return
        else:
            deadline = now + p.connect_timeout_s
            while self.clock.now() < deadline:
                with self._cond:
                    if np.all(np.isfinite(self._q)):
                        return
                    self._cond.wait(0.01)
        self._shutdown_link()
        raise DeviceTimeout(
            self.name, f"no position replies from pucks {p.puck_ids} within {p.connect_timeout_s} s"
        )

    def _wake(self, p: WamPuckArm.Params) -> None:
        try:
            stat = self._query(
                [wp.encode_get(wp.HOST, n, wp.Prop.STAT) for n in p.puck_ids],
                [(n, wp.Prop.STAT) for n in p.puck_ids],
                p.connect_timeout_s,
            )
        except DeviceTimeout as exc:
            raise DeviceTimeout(
                self.name, f"pucks do not answer on {p.interface}:{p.channel} ({exc}); is the WAM powered?"
            ) from None
        asleep = [n for n in p.puck_ids if stat[(n, wp.Prop.STAT)] != wp.Status.READY]
        if asleep:
            log.info("%s: waking pucks %s", self.name, asleep)
            self._send_later([wp.encode_set(wp.HOST, n, wp.Prop.STAT, wp.Status.READY) for n in asleep])
            deadline = self.clock.now() + p.wake_timeout_s
            while asleep:
                if self.clock.now() > deadline:
                    raise DeviceTimeout(
                        self.name, f"pucks {asleep} did not become READY in {p.wake_timeout_s} s"
                    )
                stat = self._query(
                    [wp.encode_get(wp.HOST, n, wp.Prop.STAT) for n in asleep],
                    [(n, wp.Prop.STAT) for n in asleep],
                    p.connect_timeout_s,
                )
                asleep = [n for n in asleep if stat[(n, wp.Prop.STAT)] != wp.Status.READY]
        if p.cts is None:
            cts = self._query(
                [wp.encode_get(wp.HOST, n, p.cts_property) for n in p.puck_ids],
                [(n, p.cts_property) for n in p.puck_ids],
                p.connect_timeout_s,
            )
            values = np.array([cts[(n, p.cts_property)] for n in p.puck_ids], dtype=float)
            if np.any(values <= 0):
                raise DeviceFault(self.name, f"pucks report CTS {values.tolist()}; set params.cts explicitly")
            self.cts = values
        self._check_velocity_range()
        self._send_later([wp.encode_set(wp.HOST, n, wp.Prop.MODE, wp.PuckMode.IDLE) for n in p.puck_ids])

    def _check_velocity_range(self) -> None:
        """The packed V field (+-8191 units) must hold the fastest motor speed the limits allow."""
        w_max = np.abs(self.A_inv) @ self.limits.qd_max
        units = w_max * self.cts / (2.0 * math.pi) / self.params.velocity_lsb_counts_s
        if self.params.control_mode == "velocity" and np.any(units > wp.PACKED_MAX):
            raise ConfigError(
                "",
                "params.velocity_lsb_counts_s",
                f"motor speeds up to {units.max():.0f} units exceed the packed range {wp.PACKED_MAX}; "
                "raise velocity_lsb_counts_s or lower qd_max",
            )

    def _activate(self) -> None:
        p = self.params
        if p.check_safety_module:
            mode = self._query(
                [wp.encode_get(wp.HOST, wp.SAFETY_MODULE, wp.Prop.MODE)],
                [(wp.SAFETY_MODULE, wp.Prop.MODE)],
                p.connect_timeout_s,
            )
            safety = mode[(wp.SAFETY_MODULE, wp.Prop.MODE)]
            if safety != wp.SafetyMode.ACTIVE:
                raise DeviceFault(
                    self.name,
                    f"safety module is {wp.SafetyMode(safety).name if safety in (0, 1, 2) else safety}"
                    "; press Shift+Activate on the pendant, then activate() again",
                )
        puck_mode = wp.PuckMode.VELOCITY if p.control_mode == "velocity" else wp.PuckMode.TORQUE
        with self._cond:
            self.fault = None
            self._qd_cmd = np.zeros(4)
            self._integral = np.zeros(4)
            now = self.clock.now()
            self._last_reply = dict.fromkeys(p.puck_ids, now)
        self._send_later([wp.encode_set(wp.HOST, n, wp.Prop.MODE, puck_mode) for n in p.puck_ids])
        modes = self._query(
            [wp.encode_get(wp.HOST, n, wp.Prop.MODE) for n in p.puck_ids],
            [(n, wp.Prop.MODE) for n in p.puck_ids],
            p.connect_timeout_s,
        )
        wrong = {n: modes[(n, wp.Prop.MODE)] for n in p.puck_ids if modes[(n, wp.Prop.MODE)] != puck_mode}
        if wrong:
            raise DeviceFault(
                self.name, f"pucks refused MODE {puck_mode.name}: {wrong} (safety module idle?)"
            )
        with self._cond:
            self._commanding = True

    def _deactivate(self) -> None:
        super()._deactivate()
        with self._cond:
            self._commanding = False
            self._qd_cmd = np.zeros(4)
        if self._linked and self.fault is None:
            self._send_later(
                [wp.encode_set(wp.HOST, n, wp.Prop.MODE, wp.PuckMode.IDLE) for n in self.params.puck_ids]
            )

    def _close(self) -> None:
        self._shutdown_link()

    def _shutdown_link(self) -> None:
        if self._linked and self._link is not None and self.fault is None:  # leave the pucks idle
            idle = wp.PuckMode.IDLE
            self._link.send([wp.encode_set(wp.HOST, n, wp.Prop.MODE, idle) for n in self.params.puck_ids])
        self._linked = False
        self._loop.stop()
        if self._link is not None:
            self._link.close()
            self._link = None
        with self._cond:
            self._polling = False
            self._cond.notify_all()

    # -- interface hooks -------------------------------------------------------------------
    def _read_joint_state(self) -> JointState:
        with self._cond:
            if self.fault is not None:
                raise self.fault
            q, qd, t = self._q.copy(), self._qd.copy(), self._t_state
        age = self.clock.now() - t
        if not np.all(np.isfinite(q)) or age > 2.0 * self.params.reply_timeout_s:
            raise DeviceTimeout(self.name, f"no fresh positions from the pucks (last {age * 1e3:.0f} ms ago)")
        return JointState(q, qd, float(t), names=("j1", "j2", "j3", "j4"))

    def _write_joint_velocity(self, qd: np.ndarray) -> None:
        with self._cond:
            if not self._commanding:
                return
            self._qd_cmd = np.array(qd, dtype=float)
        self._loop.wake()

    # -- requests --------------------------------------------------------------------------
    def _send_later(self, frames: list[CanFrame]) -> None:
        with self._cond:
            self._outbox.extend(frames)
        self._loop.wake()

    def _query(
        self, frames: list[CanFrame], keys: list[tuple[int, int]], timeout: float
    ) -> dict[tuple[int, int], int]:
        """Send GETs through the I/O thread and wait for the property replies."""
        if not self._linked:
            raise DeviceTimeout(self.name, "not connected")
        with self._cond:
            for k in keys:
                self._props.pop(k, None)
            self._outbox.extend(frames)
        self._loop.wake()
        lockstep = self._loop.lockstep
        if lockstep:  # simulated time passes until the replies are in (or the timeout)
            self._loop.run_until(lambda: all(k in self._props for k in keys) or not self._linked, timeout)
        deadline = self.clock.now() + timeout
        with self._cond:
            while not all(k in self._props for k in keys):
                remaining = deadline - self.clock.now()
                if lockstep or remaining <= 0 or not self._linked:
                    missing = [k for k in keys if k not in self._props]
                    raise DeviceTimeout(
                        self.name, f"no reply to GET (node, property) {missing} in {timeout} s"
                    )
                self._cond.wait(min(remaining, 0.05))
            return {k: self._props[k] for k in keys}

    # -- I/O thread ------------------------------------------------------------------------
    def _fault(self, error: DeviceError) -> None:
        with self._cond:
            if self.fault is not None:
                return
            self.fault = error
            self._commanding = False
            self._qd_cmd = np.zeros(4)
            self._cond.notify_all()
        self.count("faults")
        self.fail(error)

    def _send(self, frames: list[CanFrame]) -> None:
        if self._link is not None:
            self._link.send(frames)

    def _receive(self, timeout: float) -> CanFrame | None:
        return self._link.receive(timeout) if self._link is not None else None

    def handle_frame(self, frame: CanFrame) -> bool:
        """Take one received frame into the driver state; returns True for a position reply."""
        try:
            addr = wp.split_id(frame.arbitration_id)
        except ProtocolError:
            self.count("bad_frames")
            return False
        to_host = not addr.group and addr.dst == wp.HOST
        position = addr.group and addr.dst == wp.GROUP_POSITION_REPLY
        wam_group = addr.group and addr.dst == wp.GROUP_WAM
        if not (to_host or position or wam_group) or addr.src == wp.HOST:
            self.count("ignored_frames")
            return False
        try:
            msg = wp.decode_frame(frame)
        except ProtocolError:
            self.count("bad_frames")
            return False
        now = self.clock.now()
        if isinstance(msg, wp.PositionReply):
            if msg.puck not in self.params.puck_ids:
                self.count("wrong_id_frames")
                return False
            with self._cond:
                # stamped with the time of the request it answers (the pucks sample on receipt)
                self._counts[msg.puck] = (msg.counts, self._poll_sent_at)
                self._last_reply[msg.puck] = now
            self.count("frames_in")
            return True
        if isinstance(msg, wp.SetProperty) and to_host:
            if msg.address.src not in self.params.puck_ids and msg.address.src != wp.SAFETY_MODULE:
                self.count("wrong_id_frames")
                return False
            with self._cond:
                self._props[(msg.address.src, msg.prop)] = msg.value
                if msg.address.src in self._last_reply:
                    self._last_reply[msg.address.src] = now
                self._cond.notify_all()
            self.count("frames_in")
            return False
        if isinstance(msg, wp.SetProperty) and wam_group and msg.address.src == wp.SAFETY_MODULE:
            self.count("frames_in")
            if msg.prop == wp.Prop.MODE and msg.value == wp.PuckMode.IDLE and self._commanding:
                self._fault(
                    DeviceFault(
                        self.name,
                        "the safety module idled the WAM (heartbeat lost, e-stop or a limit); "
                        "press Shift+Activate, then recover() and activate()",
                    )
                )
            return False
        self.count("unexpected_frames")
        return False

    def _update_state(self, now: float) -> None:
        """Joint positions from the newest counts, velocity by filtered differentiation."""
        ids = self.params.puck_ids
        with self._cond:
            if not all(n in self._counts for n in ids):
                return
            counts = np.array([self._counts[n][0] for n in ids], dtype=float)
            t = max(self._counts[n][1] for n in ids)
            m = 2.0 * math.pi * counts / self.cts
            if self._m_prev is not None and t > self._t_prev:
                dt = t - self._t_prev
                w_raw = (m - self._m_prev) / dt
                tau = self.params.velocity_filter_s
                alpha = dt / (tau + dt) if tau > 0 else 1.0
                self._w_est = self._w_est + alpha * (w_raw - self._w_est)
            self._m_prev, self._t_prev = m, t
            self._q = self.A @ m + self.offset
            self._qd = self.A @ self._w_est
            self._t_state = t
            self._cond.notify_all()

    def _command_frame(self, dt: float) -> CanFrame | None:
        p = self.params
        with self._cond:
            if not self._commanding or self.fault is not None:
                return None
            w_cmd = self.A_inv @ self._qd_cmd
            if p.control_mode == "velocity":
                units = w_cmd * self.cts / (2.0 * math.pi) / p.velocity_lsb_counts_s
                return wp.encode_packed(wp.HOST, wp.GROUP_LOWER, wp.Prop.V, [float(u) for u in units])
            err = w_cmd - self._w_est
            tau_max = wp.PACKED_MAX / p.torque_counts_per_nm
            self._integral = np.clip(
                self._integral + err * dt, -tau_max / max(p.torque_ki, 1e-9), tau_max / max(p.torque_ki, 1e-9)
            )
            if not np.any(self._qd_cmd):
                self._integral *= 0.9  # bleed the integrator while holding still
            tau = p.torque_ki * self._integral - p.torque_kp * self._w_est
        return wp.encode_packed(
            wp.HOST, wp.GROUP_LOWER, wp.Prop.T, [float(v) for v in tau * p.torque_counts_per_nm]
        )

    def _cycle(self) -> None:
        if self._link is None:
            return
        p = self.params
        start = self.clock.now()
        while (frame := self._receive(0.0)) is not None:
            self.handle_frame(frame)
        with self._cond:
            frames = list(self._outbox)
            self._outbox.clear()
            healthy = self.fault is None
            polling = self._polling
        self._send(frames)
        if polling:
            self._poll_sent_at = self.clock.now()
            self._send([wp.encode_get(wp.HOST, wp.GROUP_WAM, wp.Prop.P, group=True)])
        if polling:
            got: set[int] = set()
            deadline = start + 0.6 * self._loop.period_s
            while len(got) < 4:
                remaining = deadline - self.clock.now()
                if remaining <= 0:
                    break
                frame = self._receive(remaining)
                if frame is None:
                    break
                if self.handle_frame(frame):
                    got.add(frame.arbitration_id >> 5 & 0x1F)
            now = self.clock.now()
            self._update_state(now)
            dt = min(max(now - self._t_last_cmd, 0.0), 5.0 * self._loop.period_s)  # the real period
            self._t_last_cmd = now
            command = self._command_frame(dt)
            out: list[CanFrame] = [command] if command is not None else []
            if healthy and now - self._last_heartbeat >= p.heartbeat_period_s:
                self._heartbeat_no += 1
                out.append(
                    wp.encode_set(
                        wp.HOST, wp.SAFETY_MODULE, p.heartbeat_property, self._heartbeat_no & 0x7FFFFFFF
                    )
                )
                self._last_heartbeat = now
                self.count("heartbeats")
            if out and self.fault is None:
                if command is not None:
                    self.count("command_frames")
                self._send(out)
            with self._cond:
                silent = [n for n, t in self._last_reply.items() if now - t > p.reply_timeout_s]
            if silent and self.fault is None:
                age = max(now - self._last_reply[n] for n in silent)
                self._fault(
                    DeviceTimeout(
                        self.name,
                        f"pucks {silent} silent for {age * 1e3:.0f} ms "
                        f"(limit {p.reply_timeout_s * 1e3:.0f} ms)"
                        f" on {p.interface}:{p.channel}; stopped commanding",
                    )
                )
        self._poll_watchdog()
        for hook in self.cycle_hooks:
            hook()

    def _poll_watchdog(self) -> None:
        if self.state != LifecycleState.ACTIVE:
            return
        if self._lock.acquire(blocking=False):
            try:
                self.poll()
            finally:
                self._lock.release()
