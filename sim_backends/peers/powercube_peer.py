"""Simulated Schunk PW070 PowerCube modules speaking the M5 CAN protocol.

Each module id maps to one joint of a :class:`~depthservo.sim_backends.peers.joint_models.JointModel`. Per
sub-step h the module computes its joint velocity v from its motion mode and commands the joints:

* FVEL / FVEL_EXT (velocity mode): v -> clip(v_cmd, +-v_max) at most a_max h per step
  (ACT_FMAXVEL, ACT_FMAXACC).
* FRAMP / FRAMP_EXT (ramp to a position): trapezoidal profile, speed towards the target
  s' = min(s + a h, v_ramp, sqrt(2 a |d|), |d| / h), d = target - q, v_ramp = min(ACT_FRAMPVEL,
  ACT_FMAXVEL), a = min(ACT_FRAMPACC, ACT_FMAXACC) (braking at a first when moving away); the
  last term lands on the target without overshoot; RAMP_END when |d| < 1e-6 rad and at rest.
* HOME: a ramp to 0 that sets the HOME flag on arrival.
* HALT, any ERROR: v = 0 at once; motion commands are refused until RESET.
* Software limits ACT_FMINPOS / ACT_FMAXPOS: moving out of range stops the module with
  BEYOND_SOFT + ERROR; ``hard_margin`` past them BEYOND_HARD + ERROR.
* Module watchdog: the first WATCHDOG message arms it; when no WATCHDOG arrives for
  ``watchdog_timeout_s`` the module halts with COMM_ERROR + ERROR (our model of the M5 watchdog;
  the timeout is a parameter, the reference gives no value).
* ``inject_fault(id, flags)`` sets POWERFAULT / TOW_ERROR / ... for fault tests (``persistent``
  faults survive RESET until ``clear_fault``).

A new error is announced with an unsolicited state message on 0x060 + id. Plain commands sent to
all modules (0x100) are executed without acknowledgement, to keep the bus quiet.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from depthservo.hal.drivers import powercube_protocol as pc
from depthservo.hal.drivers.can_common import CanFrame
from depthservo.hal.errors import ProtocolError
from depthservo.sim_backends.peers.joint_models import IntegratorJoints, JointModel

log = logging.getLogger(__name__)

ERROR_FLAGS = (
    pc.State.POWERFAULT
    | pc.State.TOW_ERROR
    | pc.State.COMM_ERROR
    | pc.State.BEYOND_HARD
    | (pc.State.BEYOND_SOFT)
)


class MotionMode(StrEnum):
    IDLE = "idle"
    VELOCITY = "velocity"
    RAMP = "ramp"
    HOME = "home"


@dataclass
class ModuleSim:
    """The state of one simulated module (all SI: rad, rad/s, rad/s^2)."""

    module_id: int
    index: int
    min_pos: float
    max_pos: float
    max_vel: float
    max_acc: float
    ramp_vel: float
    ramp_acc: float
    state: int = 0
    mode: MotionMode = MotionMode.IDLE
    vel_cmd: float = 0.0
    target: float = 0.0
    velocity: float = 0.0
    ramp_end: bool = False
    done: bool = False
    watchdog_armed: bool = False
    last_watchdog: float = 0.0
    persistent_fault: int = 0
    announced: int = 0
    dio: int = 0
    commands: Counter[str] = field(default_factory=Counter)

    def short_state(self) -> int:
        s = 0
        if self.state & pc.State.ERROR:
            s |= pc.ShortState.ERROR
        if abs(self.velocity) > 1e-6:
            s |= pc.ShortState.MOTION
        if self.ramp_end:
            s |= pc.ShortState.RAMP_END
        if self.mode in (MotionMode.RAMP, MotionMode.HOME):
            s |= pc.ShortState.INPROGRESS
        return s

    @property
    def blocked(self) -> bool:
        return bool(self.state & (pc.State.ERROR | pc.State.HALT))


class PowerCubePeer:
    """Pure logic of a set of PowerCube modules on one bus (see the module docstring)."""

    def __init__(
        self,
        module_ids: Sequence[int],
        joints: JointModel | None = None,
        *,
        min_pos: Sequence[float] | float = -math.pi,
        max_pos: Sequence[float] | float = math.pi,
        max_vel: Sequence[float] | float = 2.0,
        max_acc: Sequence[float] | float = 8.0,
        watchdog_timeout_s: float = 0.1,
        hard_margin: float = 0.05,
        substep_s: float = 0.001,
    ) -> None:
        ids = list(module_ids)
        if len(set(ids)) != len(ids):
            raise ValueError(f"PowerCubePeer: duplicate module ids {ids}")
        for mid in ids:
            if not pc.MIN_MODULE_ID <= mid <= pc.MAX_MODULE_ID:
                raise ValueError(f"PowerCubePeer: module id {mid} outside 1..31")
        n = len(ids)
        self.joints: JointModel = joints if joints is not None else IntegratorJoints(np.zeros(n))
        if self.joints.dof != n:
            raise ValueError(f"PowerCubePeer: {n} modules but the joint model has {self.joints.dof} joints")

        def vec(v: Sequence[float] | float) -> list[float]:
            arr = np.broadcast_to(np.asarray(v, dtype=np.float64), (n,))
            return [float(x) for x in arr]

        lo, hi, vmax, amax = vec(min_pos), vec(max_pos), vec(max_vel), vec(max_acc)
        self.modules: dict[int, ModuleSim] = {
            mid: ModuleSim(mid, i, lo[i], hi[i], vmax[i], amax[i], vmax[i], amax[i])
            for i, mid in enumerate(ids)
        }
        self.watchdog_timeout_s = watchdog_timeout_s
        self.hard_margin = hard_margin
        self.substep_s = substep_s
        self.t = 0.0
        self.counters: Counter[str] = Counter()

    # -- peer interface --------------------------------------------------------------------
    def accepts(self, arbitration_id: int) -> bool:
        if arbitration_id == pc.MSGID_ALL:
            return True
        return any(arbitration_id - base in self.modules for base in (pc.MSGID_SET, pc.MSGID_GET))

    def handle(self, frame: CanFrame, t: float) -> list[CanFrame]:
        """Execute one host frame at time ``t``; returns the replies. Bad frames are counted."""
        out = self.advance_to(t)
        try:
            msg = pc.decode_host_frame(frame)
        except ProtocolError as exc:
            self.counters["bad_frames"] += 1
            log.debug("powercube peer: dropped %r: %s", frame, exc)
            return out
        if msg.module_id == 0:  # a broadcast: only simple commands (RESET, HALT, ...) may be one
            if not isinstance(msg, pc.SimpleCommand):
                self.counters["bad_frames"] += 1
                log.debug("powercube peer: dropped a broadcast %s", type(msg).__name__)
                return out
            for module in self.modules.values():
                self._simple(module, msg.cmd, t)
            return out + self._announce()
        module = self.modules.get(msg.module_id)
        if module is None:
            self.counters["wrong_id"] += 1
            return out
        self.counters["commands"] += 1
        if isinstance(msg, pc.SimpleCommand):
            self._simple(module, msg.cmd, t)
            out.append(pc.encode_ack(module.module_id, msg.cmd))
        elif isinstance(msg, pc.SetParam):
            if self._set_param(module, msg.param, msg.value):
                out.append(pc.encode_ack(module.module_id, pc.Cmd.SETPARAM, msg.param))
        elif isinstance(msg, pc.GetParam):
            value = self._get_param(module, msg.param)
            if value is not None:
                out.append(pc.encode_param_reply(module.module_id, msg.param, value))
        elif isinstance(msg, pc.SetMove):
            out.extend(self._set_move(module, msg.mode, msg.value))
        return out + self._announce()

    def advance_to(self, t: float) -> list[CanFrame]:
        """Move every module up to ``t`` in sub-steps; returns state messages for new errors."""
        while self.t < t - 1e-12:
            h = min(self.substep_s, t - self.t)
            self._step(h)
        return self._announce()

    # -- test hooks ------------------------------------------------------------------------
    def inject_fault(self, module_id: int, flags: int, persistent: bool = True) -> None:
        """Raise a module error (POWERFAULT, TOW_ERROR, ...): the module stops and reports it."""
        module = self.modules[module_id]
        module.state |= int(flags) | pc.State.ERROR
        if persistent:
            module.persistent_fault |= int(flags)
        self._stop_motion(module)

    def clear_fault(self, module_id: int) -> None:
        self.modules[module_id].persistent_fault = 0

    def positions(self) -> dict[int, float]:
        q = self.joints.positions()
        return {mid: float(q[m.index]) for mid, m in self.modules.items()}

    # -- internals -------------------------------------------------------------------------
    def _announce(self) -> list[CanFrame]:
        out = []
        for m in self.modules.values():
            new = m.state & ERROR_FLAGS & ~m.announced
            if new:
                out.append(pc.encode_state_message(m.module_id, m.state))
                self.counters["state_messages"] += 1
            m.announced = m.state & ERROR_FLAGS
        return out

    def _stop_motion(self, module: ModuleSim) -> None:
        module.mode = MotionMode.IDLE
        module.vel_cmd = 0.0
        module.velocity = 0.0

    def _simple(self, module: ModuleSim, cmd: pc.Cmd, t: float) -> None:
        module.commands[cmd.name] += 1
        if cmd == pc.Cmd.WATCHDOG:
            module.watchdog_armed = True
            module.last_watchdog = t
        elif cmd == pc.Cmd.RESET:
            module.state &= ~(pc.State.ERROR | pc.State.HALT | ERROR_FLAGS)
            module.state |= module.persistent_fault
            if module.persistent_fault:
                module.state |= pc.State.ERROR
            module.announced = module.state & ERROR_FLAGS
            module.last_watchdog = t
            self._stop_motion(module)
        elif cmd == pc.Cmd.HALT:
            module.state |= pc.State.HALT
            self._stop_motion(module)
        elif cmd == pc.Cmd.HOME and not module.blocked:
            module.state &= ~pc.State.HOME
            module.mode = MotionMode.HOME
            module.target = 0.0
            module.ramp_end = False
        # SAVEPOS and STARTMOVE are accepted and have no effect in this model

    def _set_param(self, module: ModuleSim, param: pc.Param, value: float | int) -> bool:
        v = float(value)
        writable = {
            pc.Param.ACT_FMINPOS: "min_pos",
            pc.Param.ACT_FMAXPOS: "max_pos",
            pc.Param.ACT_FMAXVEL: "max_vel",
            pc.Param.ACT_FMAXACC: "max_acc",
            pc.Param.ACT_FRAMPVEL: "ramp_vel",
            pc.Param.ACT_FRAMPACC: "ramp_acc",
        }
        attr = writable.get(param)
        if attr is None:
            self.counters["read_only_param"] += 1
            return False
        if attr in ("max_vel", "max_acc", "ramp_vel", "ramp_acc") and v <= 0:
            self.counters["rejected_param"] += 1
            return False
        setattr(module, attr, v)
        return True

    def _get_param(self, module: ModuleSim, param: pc.Param) -> float | int | None:
        q = float(self.joints.positions()[module.index])
        values: dict[pc.Param, float | int] = {
            pc.Param.ACT_STATE: module.state | (pc.State.MOTION if abs(module.velocity) > 1e-6 else 0),
            pc.Param.ACT_FPOS: q,
            pc.Param.ACT_FVEL: module.velocity,
            pc.Param.ACT_FCUR: 0.0,
            pc.Param.ACT_FMINPOS: module.min_pos,
            pc.Param.ACT_FMAXPOS: module.max_pos,
            pc.Param.ACT_FMAXVEL: module.max_vel,
            pc.Param.ACT_FMAXACC: module.max_acc,
            pc.Param.ACT_FRAMPVEL: module.ramp_vel,
            pc.Param.ACT_FRAMPACC: module.ramp_acc,
        }
        return values.get(param)

    def _set_move(self, module: ModuleSim, mode: pc.Mode, value: float) -> list[CanFrame]:
        module.commands[mode.name] += 1
        if mode in (pc.Mode.FSTEP, pc.Mode.FCUR):
            self.counters["unsupported_mode"] += 1
            return [pc.encode_ack(module.module_id, pc.Cmd.SETMOVE, mode)]
        if module.blocked:
            self.counters["refused_moves"] += 1
        elif mode in (pc.Mode.FVEL, pc.Mode.FVEL_EXT):
            module.mode = MotionMode.VELOCITY
            module.vel_cmd = value
            module.ramp_end = False
        else:
            module.mode = MotionMode.RAMP
            module.target = min(max(value, module.min_pos), module.max_pos)
            module.ramp_end = False
        if mode in pc.EXTENDED_MODES:
            q = float(self.joints.positions()[module.index])
            return [pc.encode_move_reply(module.module_id, mode, q, module.short_state(), module.dio)]
        return [pc.encode_ack(module.module_id, pc.Cmd.SETMOVE, mode)]

    def _module_velocity(self, m: ModuleSim, q: float, h: float) -> float:
        if m.blocked or m.mode == MotionMode.IDLE:
            return 0.0
        if m.mode == MotionMode.VELOCITY:
            v_des = min(max(m.vel_cmd, -m.max_vel), m.max_vel)
            dv = min(max(v_des - m.velocity, -m.max_acc * h), m.max_acc * h)
            return m.velocity + dv
        a = max(min(m.ramp_acc, m.max_acc), 1e-9)
        v_lim = min(m.ramp_vel, m.max_vel)
        d = m.target - q
        if abs(d) < 1e-6 and abs(m.velocity) <= a * h:
            m.done = True
            return 0.0
        s = math.copysign(1.0, d)
        toward = m.velocity * s
        if toward < 0.0:  # moving away from the target: brake first
            return m.velocity + s * min(a * h, -toward)
        # accelerate at a up to v_ramp; follow the braking curve sqrt(2 a d); never step past the target
        return s * min(toward + a * h, v_lim, math.sqrt(2.0 * a * abs(d)), abs(d) / h)

    def _step(self, h: float) -> None:
        t_next = self.t + h
        q = self.joints.positions()
        cmd = np.zeros(len(self.modules))
        for m in self.modules.values():
            if (
                m.watchdog_armed
                and t_next - m.last_watchdog > self.watchdog_timeout_s
                and not (m.state & pc.State.COMM_ERROR)
            ):
                m.state |= pc.State.COMM_ERROR | pc.State.ERROR
                self._stop_motion(m)
                self.counters["watchdog_trips"] += 1
            qi = float(q[m.index])
            beyond_hard = qi > m.max_pos + self.hard_margin or qi < m.min_pos - self.hard_margin
            if beyond_hard and not m.state & pc.State.BEYOND_HARD:
                m.state |= pc.State.BEYOND_HARD | pc.State.ERROR
                self._stop_motion(m)
            v = self._module_velocity(m, qi, h)
            if m.done:
                m.done = False
                if m.mode == MotionMode.HOME:
                    m.state |= pc.State.HOME
                m.mode = MotionMode.IDLE
                m.ramp_end = True
            q_next = qi + v * h
            outward = (q_next > m.max_pos and v > 0) or (q_next < m.min_pos and v < 0)
            if outward and m.mode == MotionMode.VELOCITY:
                m.state |= pc.State.BEYOND_SOFT | pc.State.ERROR
                self._stop_motion(m)
                v = 0.0
            m.velocity = v
            cmd[m.index] = v
        self.joints.command(cmd)
        self.joints.advance_to(t_next)
        self.t = t_next
