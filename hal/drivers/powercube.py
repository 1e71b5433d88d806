"""Schunk PW070 pan-tilt unit: two PowerCube modules driven over CAN with the M5 protocol.

One I/O loop owns the bus. Every cycle (``cycle_hz``, default 100 Hz) it sends, per
module, either the velocity command as SETMOVE FVEL_EXT (whose reply carries the position and the
short state byte) or a GETPARAM ACT_FPOS, then GETPARAM ACT_FVEL, every ``state_every`` cycles
GETPARAM ACT_STATE, and one WATCHDOG to all modules; it waits for the replies (at most 60 % of the
period), checks that every module answered within ``reply_timeout_s``, and calls ``poll()`` (the
interface watchdog). Position moves are ramps: SETPARAM ACT_FRAMPVEL and ACT_FRAMPACC, then SETMOVE
FRAMP_EXT.

Safety, on top of the interface layer (limits, NaN, watchdog, e-stop in hal.interfaces):

* the modules' own watchdog is armed and refreshed; if this host dies, the modules halt;
* state words are decoded into typed faults (:class:`~depthservo.hal.drivers.powercube_protocol.PowerFault`,
  ``TowError``, ``BeyondSoftLimit``, ``BeyondHardLimit``, ``CommunicationError``);
* a module that stays silent for ``reply_timeout_s`` (default 50 ms) is a
  :class:`depthservo.hal.errors.DeviceTimeout`. After any fault the driver stops commanding at once (no
  motion command, no watchdog refresh, so the modules' watchdog stops them too) and ``health()``
  shows the fault; ``joint_state()`` raises it. ``recover()`` then ``activate()`` resets the modules.

Bus interface and channel are parameters: ``virtual`` (python-can, in-process) for the simulated
modules of :mod:`depthservo.sim_backends.peers.powercube_peer`, ``socketcan`` on ``can0``/``vcan0`` for real
ones. See docs/can_drivers.md.

Timing: with a wall clock (real hardware, ``clock: {type: wall}``) the I/O loop is a background
thread; with a :class:`~depthservo.hal.clock.SimClock` (``clock: {type: sim}``, virtual bus only) it
runs in lockstep: cycles are scheduled in simulated time, the simulated modules answer during
``send``, and every timeout (replies, connect, the watchdogs) is simulated time
(:class:`~depthservo.hal.drivers.can_common.IOLoop`, :class:`~depthservo.hal.drivers.can_common.CanLink`).
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Unpack

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from depthservo.hal.drivers import powercube_protocol as pc
from depthservo.hal.drivers.can_common import CanFrame, CanLink, IOLoop, check_lockstep_bus
from depthservo.hal.errors import ConfigError, DeviceError, DeviceTimeout, ProtocolError
from depthservo.hal.interfaces import LifecycleState, PanTilt
from depthservo.hal.rig import BuiltFromParams, DeviceContext, DeviceOptions
from depthservo.hal.robot_models import pan_tilt_unit
from depthservo.hal.types import FloatArray, JointState

log = logging.getLogger(__name__)


@dataclass
class _Request:
    """Frames sent by the I/O thread; ``expect`` = (module, command, parameter) replies awaited."""

    frames: list[CanFrame]
    expect: set[tuple[int, int, int | None]]
    command: bool
    done: threading.Event = field(default_factory=threading.Event)
    error: DeviceError | None = None


class PowerCubePanTilt(BuiltFromParams, PanTilt):
    """Schunk PW070 pan-tilt over CAN (PowerCube M5 protocol): velocity mode and ramps."""

    wall_time = False  # lockstep on a rig's SimClock (virtual bus only), threads on a wall clock

    class Params(BaseModel):
        model_config = ConfigDict(extra="forbid")
        interface: str = Field("socketcan", description="python-can interface: socketcan, virtual, pcan, ...")
        channel: str = Field("can0", description="bus channel: can0, vcan0, or a virtual bus name")
        bitrate: int | None = Field(
            250_000, description="bit/s for interfaces that set it (PowerCube default)"
        )
        pan_id: int = Field(1, ge=1, le=31, description="PowerCube module id of the pan axis")
        tilt_id: int = Field(2, ge=1, le=31, description="PowerCube module id of the tilt axis")
        cycle_hz: float = Field(100.0, gt=0.0, le=1000.0, description="I/O cycle rate")
        reply_timeout_s: float = Field(0.05, gt=0.0, le=2.0, description="silence that is a DeviceTimeout")
        connect_timeout_s: float = Field(1.0, gt=0.0, description="time allowed for the first answers")
        state_every: int = Field(5, ge=1, description="read the full state word every n cycles")
        velocity_acceleration: tuple[float, float] = Field(
            (8.0, 8.0), description="ACT_FMAXACC (rad/s^2) used by velocity mode, pan and tilt"
        )
        ramp_acceleration: tuple[float, float] = Field(
            (4.0, 4.0), description="ACT_FRAMPACC (rad/s^2) of position ramps, pan and tilt"
        )
        module_watchdog: bool = Field(True, description="arm and refresh the modules' own watchdog")
        home_on_activate: bool = Field(False, description="send HOME and wait for it on activate()")
        home_timeout_s: float = Field(10.0, gt=0.0, description="time allowed for homing")
        q_min: tuple[float, float] | None = Field(None, description="joint minima (rad); default PW70")
        q_max: tuple[float, float] | None = Field(None, description="joint maxima (rad); default PW70")
        qd_max: tuple[float, float] | None = Field(None, description="speed limits (rad/s); default PW70")

        @model_validator(mode="after")
        def _distinct_ids(self) -> PowerCubePanTilt.Params:
            if self.pan_id == self.tilt_id:
                raise ValueError(f"pan_id and tilt_id must differ (both {self.pan_id})")
            return self

    def __init__(self, name: str, params: Params | None = None, **options: Unpack[DeviceOptions]) -> None:
        p = params or PowerCubePanTilt.Params()
        chain = pan_tilt_unit(q_min=p.q_min, q_max=p.q_max, qd_max=p.qd_max)
        super().__init__(name, chain.joint_limits(), **options)
        self.params = p
        self.module_ids: tuple[int, int] = (p.pan_id, p.tilt_id)
        self._index = {mid: i for i, mid in enumerate(self.module_ids)}
        self._link: CanLink | None = None
        self._loop = IOLoop(f"{name}-io", 1.0 / p.cycle_hz, self._cycle, self.clock)
        self._data = threading.Lock()
        self._q = np.full(2, np.nan)
        self._qd = np.zeros(2)
        self._t_state = -np.inf
        self._last_reply = dict.fromkeys(self.module_ids, -np.inf)
        self.module_state: dict[int, int] = dict.fromkeys(self.module_ids, 0)
        self.short_state: dict[int, int] = dict.fromkeys(self.module_ids, 0)
        self._vel_cmd: FloatArray | None = None
        self._stopping = False
        self._requests: deque[_Request] = deque()
        self._waiting: list[_Request] = []
        self._commanding = False
        self._linked = False
        self._cycle_no = 0
        self._state_wanted = False
        self.fault: DeviceError | None = None
        self.cycle_hooks: list[Any] = []

    @classmethod
    def build(cls, name: str, params: PowerCubePanTilt.Params, context: DeviceContext) -> PowerCubePanTilt:
        """On the rig's clock: lockstep with ``clock: {type: sim}``, a wall-time thread otherwise."""
        check_lockstep_bus(context, name, params.interface)
        return super().build(name, params, context)  # type: ignore[no-any-return]

    @property
    def lockstep(self) -> bool:
        """True when the I/O runs in simulated time (the driver was given a SimClock)."""
        return self._loop.lockstep

    # -- public extras ---------------------------------------------------------------------
    @property
    def stats(self) -> Any:
        """Durations of the recent I/O cycles (:class:`depthservo.hal.drivers.can_common.CycleStats`)."""
        return self._loop.stats

    def halt(self) -> None:
        """HALT both modules (they brake and refuse motion until reset())."""
        with self._data:
            self._vel_cmd = None
        self._submit([pc.encode_simple(m, pc.Cmd.HALT) for m in self.module_ids], set(), command=True)

    def reset(self, timeout: float | None = None) -> None:
        """RESET both modules (clears HALT and errors whose cause is gone) and wait for the acks."""
        frames = [pc.encode_simple(m, pc.Cmd.RESET) for m in self.module_ids]
        self._request(frames, {(m, pc.Cmd.RESET, None) for m in self.module_ids}, timeout, command=True)

    def home(self, timeout: float | None = None) -> None:
        """HOME both modules and wait until both report the HOME flag."""
        self.require_active()
        self._home(timeout)

    def _home(self, timeout: float | None) -> None:
        frames = [pc.encode_simple(m, pc.Cmd.HOME) for m in self.module_ids]
        self._request(frames, {(m, pc.Cmd.HOME, None) for m in self.module_ids}, None, command=True)
        deadline = self.clock.now() + (timeout or self.params.home_timeout_s)
        while self.clock.now() < deadline:
            states = self._read_states()
            if all(s & pc.State.HOME for s in states.values()):
                return
            self._loop.let_time_pass(self._loop.period_s)  # lockstep: the modules move meanwhile
        raise DeviceTimeout(
            self.name, f"homing did not finish within {timeout or self.params.home_timeout_s} s"
        )

    # -- lifecycle -------------------------------------------------------------------------
    def _connect(self) -> None:
        p = self.params
        filters = [
            {"can_id": pc.MSGID_ACK, "can_mask": 0x7E0, "extended": False},
            {"can_id": pc.MSGID_STATE, "can_mask": 0x7E0, "extended": False},
        ]
        try:
            self._link = CanLink(self, p.interface, p.channel, p.bitrate, filters, self._loop.lockstep)
        except ValueError as exc:
            raise ConfigError("", f"{self.name}.params.interface", str(exc)) from None
        with self._data:
            self.fault = None
            now = self.clock.now()
            self._last_reply = dict.fromkeys(self.module_ids, now)
        self._linked = True
        self._loop.start()
        try:
            self._read_states(p.connect_timeout_s)
        except DeviceTimeout:
            self._shutdown_link()
            raise DeviceTimeout(
                self.name,
                f"no answer from PowerCube modules {self.module_ids} on {p.interface}:{p.channel} "
                f"within {p.connect_timeout_s} s; check power, ids and bitrate",
            ) from None

    def _activate(self) -> None:
        p = self.params
        with self._data:
            self.fault = None
            self._vel_cmd = None
            now = self.clock.now()
            self._last_reply = dict.fromkeys(self.module_ids, now)
        frames: list[CanFrame] = []
        expect: set[tuple[int, int, int | None]] = set()
        for i, mid in enumerate(self.module_ids):
            frames.append(pc.encode_simple(mid, pc.Cmd.RESET))
            expect.add((mid, pc.Cmd.RESET, None))
            for param, value in (
                (pc.Param.ACT_FMINPOS, self.limits.q_min[i]),
                (pc.Param.ACT_FMAXPOS, self.limits.q_max[i]),
                (pc.Param.ACT_FMAXVEL, self.limits.qd_max[i]),
                (pc.Param.ACT_FMAXACC, p.velocity_acceleration[i]),
                (pc.Param.ACT_FRAMPACC, p.ramp_acceleration[i]),
            ):
                frames.append(pc.encode_set_param(mid, param, float(value)))
                expect.add((mid, pc.Cmd.SETPARAM, int(param)))
        try:
            # RESET and the limits first; only then command (and judge the state words): replies
            # still in flight from before the RESET must not count as faults of this activation
            self._request(frames, expect, None, command=False)
            with self._data:
                self._commanding = True
            for mid, state in self._read_states().items():
                fault = pc.fault_from_state(self.name, mid, state)
                if fault is not None:
                    raise fault
            if p.home_on_activate:
                self._home(None)
        except DeviceError as exc:
            self._fault(exc)
            raise

    def _deactivate(self) -> None:
        super()._deactivate()  # zero velocity through the interface layer
        if self.fault is None and self._linked:
            frames = [pc.encode_set_move(m, pc.Mode.FVEL_EXT, 0.0) for m in self.module_ids]
            try:
                self._request(
                    frames, {(m, pc.Cmd.SETMOVE, pc.Mode.FVEL_EXT) for m in self.module_ids}, None, True
                )
            except DeviceError as exc:
                log.warning("%s: stop on deactivate not acknowledged: %s", self.name, exc)
        with self._data:
            self._commanding = False
            self._vel_cmd = None

    def _close(self) -> None:
        self._shutdown_link()

    def _shutdown_link(self) -> None:
        self._linked = False
        self._loop.stop()
        if self._link is not None:
            self._link.close()
            self._link = None
        with self._data:
            self._fail_requests(DeviceTimeout(self.name, "link closed"))

    # -- interface hooks -------------------------------------------------------------------
    def _read_joint_state(self) -> JointState:
        with self._data:
            if self.fault is not None:
                raise self.fault
            q, qd, t = self._q.copy(), self._qd.copy(), self._t_state
        age = self.clock.now() - t
        if not np.all(np.isfinite(q)) or age > 2.0 * self.params.reply_timeout_s:
            raise DeviceTimeout(
                self.name, f"no fresh position from the modules (last {age * 1e3:.0f} ms ago)"
            )
        return JointState(q, qd, float(t), names=("pan", "tilt"))

    def _write_joint_velocity(self, qd: FloatArray) -> None:
        with self._data:
            if not self._commanding:
                return
            self._vel_cmd = np.array(qd, dtype=np.float64)
            self._stopping = not np.any(self._vel_cmd != 0.0)
        self._loop.wake()

    def _write_position(self, target: FloatArray, speed: FloatArray) -> None:
        frames: list[CanFrame] = []
        for i, mid in enumerate(self.module_ids):
            frames.append(pc.encode_set_param(mid, pc.Param.ACT_FRAMPVEL, float(max(speed[i], 1e-6))))
            frames.append(
                pc.encode_set_param(mid, pc.Param.ACT_FRAMPACC, float(self.params.ramp_acceleration[i]))
            )
            frames.append(pc.encode_set_move(mid, pc.Mode.FRAMP_EXT, float(target[i])))
        with self._data:
            self._vel_cmd = None
            self._stopping = False
        self._submit(frames, set(), command=True)

    # -- requests --------------------------------------------------------------------------
    def _submit(
        self, frames: list[CanFrame], expect: set[tuple[int, int, int | None]], command: bool
    ) -> _Request:
        req = _Request(frames, set(expect), command)
        with self._data:
            self._requests.append(req)
        self._loop.wake()
        return req

    def _request(
        self,
        frames: list[CanFrame],
        expect: set[tuple[int, int, int | None]],
        timeout: float | None,
        command: bool,
    ) -> None:
        if not self._linked:
            raise DeviceTimeout(self.name, "not connected")
        req = self._submit(frames, expect, command)
        wait = (
            timeout
            if timeout is not None
            else max(4 * self.params.reply_timeout_s, 4.0 / self.params.cycle_hz)
        )
        if self._loop.lockstep:  # simulated time passes, cycle by cycle, until the replies are in
            answered = self._loop.run_until(req.done.is_set, wait)
        else:
            answered = req.done.wait(wait)
        if not answered:
            with self._data:
                missing = sorted(req.expect, key=str)
                if req in self._waiting:
                    self._waiting.remove(req)
            raise DeviceTimeout(self.name, f"no reply within {wait * 1e3:.0f} ms to {missing}")
        if req.error is not None:
            raise req.error

    def _read_states(self, timeout: float | None = None) -> dict[int, int]:
        frames = [pc.encode_get_param(m, pc.Param.ACT_STATE) for m in self.module_ids]
        frames += [pc.encode_get_param(m, pc.Param.ACT_FPOS) for m in self.module_ids]
        expect = {(m, pc.Cmd.GETPARAM, int(pc.Param.ACT_STATE)) for m in self.module_ids}
        expect |= {(m, pc.Cmd.GETPARAM, int(pc.Param.ACT_FPOS)) for m in self.module_ids}
        self._request(frames, expect, timeout, command=False)
        with self._data:
            return dict(self.module_state)

    def _fail_requests(self, error: DeviceError) -> None:
        for req in list(self._requests) + self._waiting:
            req.error = error
            req.done.set()
        self._requests.clear()
        self._waiting.clear()

    # -- I/O thread ------------------------------------------------------------------------
    def _fault(self, error: DeviceError) -> None:
        with self._data:
            if self.fault is not None:
                return
            self.fault = error
            self._commanding = False
            self._vel_cmd = None
            self._fail_requests(error)
        self.count("faults")
        self.fail(error)

    def _send(self, frames: list[CanFrame]) -> None:
        if self._link is not None:
            self._link.send(frames)

    def _receive(self, timeout: float) -> CanFrame | None:
        return self._link.receive(timeout) if self._link is not None else None

    def handle_frame(self, frame: CanFrame) -> None:
        """Take one received frame into the driver state; malformed ones are counted and dropped."""
        aid = frame.arbitration_id
        if not pc.is_powercube_id(aid) or not (
            pc.MSGID_ACK < aid <= pc.MSGID_ACK + pc.MAX_MODULE_ID
            or pc.MSGID_STATE < aid <= pc.MSGID_STATE + pc.MAX_MODULE_ID
        ):
            self.count("ignored_frames")  # another device on a shared bus
            return
        try:
            msg = pc.decode_module_frame(frame)
        except ProtocolError:
            self.count("bad_frames")
            return
        mid = msg.module_id
        i = self._index.get(mid)
        if i is None:
            self.count("wrong_id_frames")
            return
        self.count("frames_in")
        now = self.clock.now()
        state_to_check: int | None = None
        with self._data:
            self._last_reply[mid] = now
            key: tuple[int, int, int | None] | None = None
            if isinstance(msg, pc.MoveReply):
                self._q[i] = msg.position
                self._t_state = now
                self.short_state[mid] = msg.short_state
                if msg.short_state & pc.ShortState.ERROR:
                    self._state_wanted = True
                key = (mid, pc.Cmd.SETMOVE, int(msg.mode))
            elif isinstance(msg, pc.ParamReply):
                if msg.param == pc.Param.ACT_FPOS:
                    self._q[i] = float(msg.value)
                    self._t_state = now
                elif msg.param == pc.Param.ACT_FVEL:
                    self._qd[i] = float(msg.value)
                elif msg.param == pc.Param.ACT_STATE:
                    self.module_state[mid] = int(msg.value)
                    state_to_check = int(msg.value)
                key = (mid, pc.Cmd.GETPARAM, int(msg.param))
            elif isinstance(msg, pc.StateMessage):
                self.module_state[mid] = msg.state
                state_to_check = msg.state
            elif isinstance(msg, pc.Ack):
                key = (mid, int(msg.cmd), msg.param)
            if key is not None:
                for req in list(self._waiting):
                    req.expect.discard(key)
                    if not req.expect:
                        self._waiting.remove(req)
                        req.done.set()
            commanding = self._commanding
        if state_to_check is not None and commanding:
            fault = pc.fault_from_state(self.name, mid, state_to_check)
            if fault is not None:
                self._fault(fault)

    def _cycle(self) -> None:
        if self._link is None:
            return
        period = self._loop.period_s
        start = self.clock.now()
        while (frame := self._receive(0.0)) is not None:
            self.handle_frame(frame)
        self._cycle_no += 1
        frames: list[CanFrame] = []
        with self._data:
            healthy = self.fault is None
            commanding = self._commanding and healthy
            while self._requests:
                req = self._requests.popleft()
                if req.command and not commanding:
                    req.error = self.fault or DeviceError(self.name, "not active: command dropped")
                    req.done.set()
                    continue
                frames.extend(req.frames)
                if req.expect:
                    self._waiting.append(req)
                else:
                    req.done.set()
            vel = self._vel_cmd if commanding else None
            want_state = self._state_wanted or self._cycle_no % self.params.state_every == 0
            self._state_wanted = False
        for i, mid in enumerate(self.module_ids):
            if vel is not None:
                frames.append(pc.encode_set_move(mid, pc.Mode.FVEL_EXT, float(vel[i])))
            else:
                frames.append(pc.encode_get_param(mid, pc.Param.ACT_FPOS))
            frames.append(pc.encode_get_param(mid, pc.Param.ACT_FVEL))
            if want_state:
                frames.append(pc.encode_get_param(mid, pc.Param.ACT_STATE))
        if healthy and self.params.module_watchdog:
            frames.append(pc.encode_simple(0, pc.Cmd.WATCHDOG))
        self._send(frames)
        # wait for the replies of this cycle (positions and velocities), within 60 % of the period
        deadline = start + 0.6 * period
        expected = 2 * len(self.module_ids)
        got = 0
        while got < expected:
            remaining = deadline - self.clock.now()
            if remaining <= 0:
                break
            frame = self._receive(remaining)
            if frame is None:
                break
            self.handle_frame(frame)
            got += 1
        now = self.clock.now()
        with self._data:
            silent = [m for m, t in self._last_reply.items() if now - t > self.params.reply_timeout_s]
            if vel is not None and self._stopping and np.all(np.abs(self._qd) < 1e-3):
                self._vel_cmd = None  # stopped: go back to polling positions
                self._stopping = False
        if silent and healthy:
            p = self.params
            age = max(now - self._last_reply[m] for m in silent)
            self._fault(
                DeviceTimeout(
                    self.name,
                    f"PowerCube module(s) {silent} silent for {age * 1e3:.0f} ms "
                    f"(limit {p.reply_timeout_s * 1e3:.0f} ms) on {p.interface}:{p.channel}; "
                    "stopped commanding",
                )
            )
        self._poll_watchdog()
        for hook in self.cycle_hooks:
            hook()

    def _poll_watchdog(self) -> None:
        if self.state != LifecycleState.ACTIVE:
            return
        if self._lock.acquire(blocking=False):  # never block the I/O thread on a user call
            try:
                self.poll()
            finally:
                self._lock.release()
