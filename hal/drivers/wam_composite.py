"""The thesis' 6-DoF arm: the WAM 4-DoF (pucks) with a PW70 pan-tilt (PowerCube) on its wrist.

One :class:`~depthservo.hal.interfaces.Arm` with the kinematic model ``wam4_pantilt``
(depthservo.hal.robot_models: joints
1-4 the WAM, 5-6 pan and tilt, flange = camera). Behind it, two drivers on the same or on two CAN
buses: :class:`~depthservo.hal.drivers.wam_puck.WamPuckArm` for q1..q4 and
:class:`~depthservo.hal.drivers.powercube.PowerCubePanTilt` for q5, q6. The two id spaces do not collide on a
shared bus: the 4-DoF WAM uses ids (node << 5) | node and 0x4xx groups, the PowerCube modules
0x060/0x0A0/0x0C0/0x0E0 + id (1..31) and 0x100.

Safety is enforced once, by this composite (limits, NaN, watchdog, e-stop of hal.interfaces); the
parts only carry the commands and their own device mechanisms (safety-module heartbeat, module
watchdog, reply timeouts). A fault of either part is a fault of the whole arm.

Both parts run on the composite's clock: threads in wall time, or lockstep on a
:class:`~depthservo.hal.clock.SimClock` (``clock: {type: sim}``, virtual buses, simulated peers).
"""

from __future__ import annotations

import logging
from typing import Unpack

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from depthservo.hal.drivers.can_common import check_lockstep_bus
from depthservo.hal.drivers.powercube import PowerCubePanTilt
from depthservo.hal.drivers.wam_puck import WamPuckArm
from depthservo.hal.errors import DepthServoError, DeviceError
from depthservo.hal.interfaces import Arm, Health, LifecycleState
from depthservo.hal.rig import BuiltFromParams, DeviceContext, DeviceOptions
from depthservo.hal.robot_models import wam4_pantilt
from depthservo.hal.types import JointState

log = logging.getLogger(__name__)


class WamPanTiltArm(BuiltFromParams, Arm):
    """WAM 4-DoF + PW70 pan-tilt as one 6-DoF arm (WAM pucks + PowerCube modules over CAN)."""

    wall_time = False  # lockstep on a rig's SimClock (virtual bus only), threads on a wall clock

    class Params(BaseModel):
        model_config = ConfigDict(extra="forbid")
        wam: WamPuckArm.Params = Field(default_factory=WamPuckArm.Params, description="the WAM driver")
        pantilt: PowerCubePanTilt.Params = Field(
            default_factory=PowerCubePanTilt.Params, description="the pan-tilt driver"
        )

    def __init__(self, name: str, params: Params | None = None, **options: Unpack[DeviceOptions]) -> None:
        p = params or WamPanTiltArm.Params()
        clock = options.get("clock")
        self.wam = WamPuckArm(f"{name}.wam", p.wam, clock=clock)
        self.pantilt = PowerCubePanTilt(f"{name}.pantilt", p.pantilt, clock=clock)
        q_min = np.concatenate([self.wam.limits.q_min, self.pantilt.limits.q_min])
        q_max = np.concatenate([self.wam.limits.q_max, self.pantilt.limits.q_max])
        qd_max = np.concatenate([self.wam.limits.qd_max, self.pantilt.limits.qd_max])
        super().__init__(name, wam4_pantilt(q_min=q_min, q_max=q_max, qd_max=qd_max), **options)
        self.params = p
        self.wam.cycle_hooks.append(self._supervise)
        self.pantilt.cycle_hooks.append(self._supervise)

    @classmethod
    def build(cls, name: str, params: WamPanTiltArm.Params, context: DeviceContext) -> WamPanTiltArm:
        """On the rig's clock: lockstep with ``clock: {type: sim}``, wall-time threads otherwise."""
        check_lockstep_bus(context, name, params.wam.interface, "params.wam.interface")
        check_lockstep_bus(context, name, params.pantilt.interface, "params.pantilt.interface")
        return super().build(name, params, context)  # type: ignore[no-any-return]

    @property
    def lockstep(self) -> bool:
        """True when both parts run their I/O in simulated time."""
        return self.wam.lockstep and self.pantilt.lockstep

    @property
    def parts(self) -> tuple[WamPuckArm, PowerCubePanTilt]:
        return (self.wam, self.pantilt)

    @property
    def fault(self) -> DeviceError | None:
        return self.wam.fault or self.pantilt.fault

    def health(self) -> Health:
        h = super().health()
        counters = dict(h.counters)
        for part in self.parts:
            for key, value in part.counters.items():
                counters[f"{part.name.rsplit('.', 1)[-1]}.{key}"] = value
        return h.replace(counters=counters)

    # -- lifecycle -------------------------------------------------------------------------
    def _connect(self) -> None:
        self.wam.connect()
        try:
            self.pantilt.connect()
        except DepthServoError:
            self.wam.close()
            raise

    def _activate(self) -> None:
        for part in self.parts:
            if part.state == LifecycleState.ERROR:
                part.recover()
        self.wam.activate()
        try:
            self.pantilt.activate()
        except DepthServoError:
            self.wam.deactivate()
            raise

    def _deactivate(self) -> None:
        super()._deactivate()
        for part in self.parts:
            try:
                part.deactivate()
            except DepthServoError as exc:
                log.warning("%s: deactivating %s: %s", self.name, part.name, exc)

    def _close(self) -> None:
        for part in self.parts:
            part.close()

    # -- interface hooks -------------------------------------------------------------------
    def _read_joint_state(self) -> JointState:
        fault = self.fault
        if fault is not None:
            if self.state == LifecycleState.ACTIVE:
                self.fail(fault)
            raise fault
        a = self.wam._read_joint_state()
        b = self.pantilt._read_joint_state()
        return JointState(
            np.concatenate([a.position, b.position]),
            np.concatenate([a.velocity, b.velocity]),
            min(a.timestamp, b.timestamp),
            names=(*a.names, *b.names),
        )

    def _write_joint_velocity(self, qd: np.ndarray) -> None:
        self.wam._write_joint_velocity(qd[:4])
        self.pantilt._write_joint_velocity(qd[4:])

    def _supervise(self) -> None:
        """Called by both parts' I/O cycles: propagate faults, run the watchdog."""
        if self.state != LifecycleState.ACTIVE:
            return
        fault = self.fault
        if fault is not None:
            self.fail(fault)
            if self._lock.acquire(blocking=False):
                try:
                    self._halt()
                finally:
                    self._lock.release()
            return
        if self._lock.acquire(blocking=False):
            try:
                self.poll()
            finally:
                self._lock.release()
