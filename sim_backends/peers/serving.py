"""Serve simulated CAN peers around a rig's simulated devices, in lockstep or in real time.

The timing follows the rig's clock, so that the choice is explicit in the rig file:

* ``clock: {type: sim}`` -> lockstep: the rig's CAN drivers run on the rig's
  :class:`~depthservo.hal.clock.SimClock` (their ``build`` takes it), and the peers run on the same
  clock without a thread (:class:`~depthservo.sim_backends.peers.can_runner.CanPeerRunner` with
  ``clock``); the world must step in lockstep (not ``simulation.realtime``).
* ``clock: {type: wall}`` -> real time: the drivers' I/O threads, a peer thread, and the simulated
  world stepping itself at wall-clock pace (the peers only forward commands to its devices).

:func:`serve_powercube_modules` is what the PBVS app of seed 002 runs around its simulated PW70;
:func:`serve_wam_pantilt` (WAM pucks and the wrist PowerCube modules around a simulated WAM +
pan-tilt) what the two-phase experiment of seed 001 runs around its simulated arm.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any

from depthservo.hal.clock import SimClock
from depthservo.hal.errors import ConfigError
from depthservo.hal.interfaces import Arm, JointVelocityDevice, PanTilt
from depthservo.sim_backends.peers.can_runner import CanPeer, CanPeerRunner
from depthservo.sim_backends.peers.joint_models import DeviceJoints
from depthservo.sim_backends.peers.powercube_peer import PowerCubePeer
from depthservo.sim_backends.peers.wam_peer import WamPeer

log = logging.getLogger(__name__)


def lockstep_clock(rig: Any, key: str = "clock") -> SimClock | None:
    """The rig's SimClock when its peers must run in lockstep, None for real time (a wall clock).

    A SimClock whose world steps itself in real time (``simulation.realtime: true``) is refused:
    lockstep needs the world to be stepped by whoever advances the clock.
    """
    clock = rig.clock
    if not isinstance(clock, SimClock):
        return None
    world = rig.resource("sim.world")
    if world is not None and not getattr(world, "lockstep", True):
        raise ConfigError(
            rig.context.source, key, "lockstep CAN peers need a lockstep world: drop simulation.realtime, "
            "or use `clock: {type: wall}` to run everything in real time"
        )
    return clock


def peer_runner(
    rig: Any, peer: CanPeer, interface: str, channel: str, name: str, tick_s: float = 0.002
) -> CanPeerRunner:
    """A runner for ``peer`` on the rig's timing (see the module docstring); not started yet."""
    return CanPeerRunner(peer, interface, channel, tick_s=tick_s, name=name, clock=lockstep_clock(rig))


@contextmanager
def serve_powercube_modules(
    rig: Any,
    serve: str,
    interface: str,
    channel: str,
    module_ids: Sequence[int] = (1, 2),
    *,
    max_acc: float = 8.0,
    watchdog_timeout_s: float = 0.1,
    substep_s: float = 0.002,
    key: str = "simulated_modules",
) -> Iterator[CanPeerRunner]:
    """Simulated PowerCube modules on ``interface:channel`` moving the joints of the rig device
    ``serve`` (a simulated pan-tilt), while the block runs.

    The modules take the device's joint and speed limits (ACT_FMINPOS, ACT_FMAXPOS, ACT_FMAXVEL)
    and ``max_acc`` (ACT_FMAXACC, rad/s^2). On leaving, the rig's other pan-tilts (the drivers)
    are closed before the modules go away, so that the host stops commanding first.
    """
    if serve not in rig.devices:
        raise ConfigError(rig.context.source, f"{key}.serve", f"{serve!r} is not a device of this rig")
    body = rig[serve]
    if not isinstance(body, JointVelocityDevice) or len(module_ids) != body.limits.dof:
        raise ConfigError(
            rig.context.source, f"{key}.serve",
            f"{serve!r} must be a simulated joint device with {len(module_ids)} joints (one per module)",
        )
    body.connect()
    body.activate()
    lim = body.limits
    peer = PowerCubePeer(
        list(module_ids), DeviceJoints(body), min_pos=lim.q_min.tolist(), max_pos=lim.q_max.tolist(),
        max_vel=lim.qd_max.tolist(), max_acc=max_acc, watchdog_timeout_s=watchdog_timeout_s,
        substep_s=substep_s,
    )
    runner = peer_runner(rig, peer, interface, channel, f"{serve}-modules", tick_s=substep_s).start()
    log.info("simulated PowerCube modules %s on %s:%s move %s (%s)", list(module_ids), interface, channel,
             serve, "lockstep" if runner.lockstep else "real time")
    try:
        yield runner
    finally:
        for dev in rig.devices.values():  # the host stops commanding before the modules go away
            if dev is not body and isinstance(dev, PanTilt):
                dev.close()
        runner.stop()


@contextmanager
def serve_wam_pantilt(
    rig: Any,
    serve: str,
    interface: str,
    channel: str,
    pan_tilt_ids: Sequence[int] = (12, 13),
    *,
    max_acc: float = 8.0,
    heartbeat_timeout_s: float = 0.1,
    watchdog_timeout_s: float = 0.1,
    substep_s: float = 0.002,
    key: str = "simulated_arm",
) -> Iterator[tuple[CanPeerRunner, CanPeerRunner]]:
    """Simulated WAM pucks 1-4 (with the safety module) and the wrist pan-tilt's PowerCube modules
    on ``interface:channel``, moving joints 1-4 and 5-6 of the rig device ``serve`` (a simulated
    WAM 4-DoF + pan-tilt, ``sim.wam_pantilt``), while the block runs: what the
    ``wam.pantilt_composite`` driver talks to in simulation.

    The modules take the device's pan and tilt limits; the pucks use the driver's default
    transmission. On leaving, the rig's other arms (the drivers) are closed before the peers go
    away, so that the host stops commanding first.
    """
    if serve not in rig.devices:
        raise ConfigError(rig.context.source, f"{key}.serve", f"{serve!r} is not a device of this rig")
    body = rig[serve]
    if not isinstance(body, Arm) or body.limits.dof != 6:
        raise ConfigError(
            rig.context.source, f"{key}.serve", f"{serve!r} must be a simulated 6-joint WAM + pan-tilt arm"
        )
    body.connect()
    body.activate()
    lim = body.limits
    joints_wam = DeviceJoints(body, indices=[0, 1, 2, 3])
    joints_pt = DeviceJoints(body, indices=[4, 5], share_with=joints_wam)
    pucks = WamPeer(joints_wam, heartbeat_timeout_s=heartbeat_timeout_s, substep_s=substep_s)
    modules = PowerCubePeer(
        list(pan_tilt_ids), joints_pt, min_pos=lim.q_min[4:].tolist(), max_pos=lim.q_max[4:].tolist(),
        max_vel=lim.qd_max[4:].tolist(), max_acc=max_acc, watchdog_timeout_s=watchdog_timeout_s,
        substep_s=substep_s,
    )
    runners = (
        peer_runner(rig, pucks, interface, channel, f"{serve}-pucks", tick_s=substep_s).start(),
        peer_runner(rig, modules, interface, channel, f"{serve}-modules", tick_s=substep_s).start(),
    )
    log.info("simulated WAM pucks and PowerCube modules %s on %s:%s move %s (%s)", list(pan_tilt_ids),
             interface, channel, serve, "lockstep" if runners[0].lockstep else "real time")
    try:
        yield runners
    finally:
        for dev in rig.devices.values():  # the host stops commanding before the peers go away
            if dev is not body and isinstance(dev, Arm):
                dev.close()
        for runner in runners:
            runner.stop()
