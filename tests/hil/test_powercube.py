"""PowerCube pan-tilt driver against simulated PW070 modules on a python-can virtual bus.

Real bytes on a real (in-process) bus. Two timings (tests/hil/timing.py):

* lockstep: driver, modules and (when used) the pybullet world on one SimClock -- deterministic,
  no thread, no wall-clock wait; every check of accuracy, rates and timeouts runs here, with the
  exact simulated-time figures;
* wall time: the driver's I/O thread and a peer thread, as on the real unit -- these tests check
  behaviour only, each wait on a condition with a generous deadline.

The simulated modules move their own joint integrator or the pybullet PW70 (``sim.pantilt``).
Tolerances: velocity moves reach the target angle within 0.01 rad, ramps within 1e-3 rad.
"""

from __future__ import annotations

import math
import uuid
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from depthservo.hal.clock import SimClock
from depthservo.hal.config import parse_rig
from depthservo.hal.drivers import powercube_protocol as pc
from depthservo.hal.drivers.can_common import (
    CanFrame,
    message_from_frame,
    open_bus,
    shutdown_bus,
    socketcan_available,
)
from depthservo.hal.drivers.powercube import PowerCubePanTilt
from depthservo.hal.errors import ConfigError, DeviceTimeout, ProtocolError
from depthservo.hal.interfaces import LifecycleState
from depthservo.hal.rig import build_rig
from depthservo.sim_backends.peers.can_runner import CanPeerRunner
from depthservo.sim_backends.peers.joint_models import DeviceJoints, IntegratorJoints
from depthservo.sim_backends.peers.powercube_peer import PowerCubePeer
from tests.conformance import check_pan_tilt
from tests.hil.timing import Timing

pytestmark = pytest.mark.hil

PW70_LIMITS = dict(
    watchdog_timeout_s=1.0,  # the modules' own watchdog: generous for wall time (a loaded machine)
    min_pos=[-7 * math.pi / 3, -4 * math.pi / 6],
    max_pos=[7 * math.pi / 3, 4 * math.pi / 6],
    max_vel=[2 * math.pi, 4.1],
    max_acc=[8.0, 8.0],
)
HOST_MOTION = (b"\x0b", b"\x07")  # first data byte of SETMOVE and WATCHDOG frames


def _channel() -> str:
    return f"pc-{uuid.uuid4().hex[:10]}"


def _params(channel: str, timing: Timing, **kw: Any) -> PowerCubePanTilt.Params:
    """Driver parameters: in wall time 1 s of silence tolerated (a loaded machine stalls
    threads), in lockstep the default 50 ms."""
    if not timing.is_lockstep:
        kw.setdefault("reply_timeout_s", 1.0)
    return PowerCubePanTilt.Params(interface="virtual", channel=channel, **kw)


def _driver(name: str, params: PowerCubePanTilt.Params, timing: Timing) -> PowerCubePanTilt:
    return PowerCubePanTilt(name, params, clock=timing.clock)


def _pybullet_joints() -> tuple[Any, DeviceJoints]:
    """The pan and tilt joints of the pybullet PW70 (``sim.pantilt``), built through hal.rig."""
    pytest.importorskip("pybullet")
    device = {
        "kind": "pan_tilt",
        "backend": "sim.pantilt",
        "params": {"visual": False, "time_constant_s": 0.0},
    }
    rig = build_rig(
        parse_rig(
            {
                "name": "pc-hil",
                "clock": {"type": "sim"},
                "simulation": {"scene": "empty"},
                "devices": {"unit": device},
            }
        )
    )
    dev = rig["unit"]
    dev.connect()
    dev.activate()
    return rig, DeviceJoints(dev, rig.clock)


@pytest.fixture(params=["lockstep", "wall"])
def timing(request: pytest.FixtureRequest) -> Timing:
    return Timing.lockstep() if request.param == "lockstep" else Timing()


Setup = tuple[PowerCubePanTilt, PowerCubePeer, CanPeerRunner, Timing]


def _setup(kind: str) -> Iterator[Setup]:
    rig = None
    if kind == "lockstep-pybullet":
        rig, joints = _pybullet_joints()
        timing, substep = Timing.lockstep(rig.clock), 0.002
    else:
        joints = IntegratorJoints([0.0, 0.0])
        timing = Timing.lockstep() if kind == "lockstep-integrator" else Timing()
        substep = 0.001
    channel = _channel()
    peer = PowerCubePeer([1, 2], joints, substep_s=substep, **PW70_LIMITS)
    runner = timing.runner(peer, channel, tick_s=substep).start()
    pt = _driver("pantilt", _params(channel, timing), timing)
    pt.connect()
    pt.activate()
    try:
        yield pt, peer, runner, timing
    finally:
        pt.close()
        runner.stop()
        if rig is not None:
            rig.close()


@pytest.fixture(params=["lockstep-integrator", "lockstep-pybullet", "wall-integrator"])
def setup(request: pytest.FixtureRequest) -> Iterator[Setup]:
    yield from _setup(request.param)


@pytest.fixture(params=["lockstep-integrator", "lockstep-pybullet"])
def lockstep_setup(request: pytest.FixtureRequest) -> Iterator[Setup]:
    yield from _setup(request.param)


def test_velocity_servo_reaches_commanded_angles(setup: Setup) -> None:
    pt, peer, _, timing = setup
    target = np.array([0.8, -0.5])

    def servo() -> bool:
        q = pt.joint_state().position
        if np.all(np.abs(target - q) < 0.005):
            return True
        pt.set_velocity(*np.clip(3.0 * (target - q), -1.5, 1.5))
        return False

    assert timing.wait(servo, step=0.01)
    pt.stop()
    truth = lambda: np.array([peer.positions()[1], peer.positions()[2]])  # noqa: E731
    assert timing.wait(lambda: np.all(np.abs(peer.joints.velocities()) < 1e-6))  # stopped
    assert timing.wait(lambda: np.allclose(pt.joint_state().position, truth(), atol=1e-4))  # driver agrees
    q = pt.joint_state().position
    assert np.all(np.abs(q - target) < 0.01), q
    assert np.all(np.abs(truth() - target) < 0.01), truth()
    assert pt.counters["frames_in"] > 50 and pt.counters.get("bad_frames", 0) == 0


def test_constant_velocity_is_tracked(lockstep_setup: Setup) -> None:
    """Past the acceleration phase (8 rad/s^2: < 0.1 s) the rate is the command within 1 %, in the
    driver's measurements and in the model's own joints (lockstep: both in simulated time)."""
    pt, peer, _, timing = lockstep_setup
    qd = np.array([0.6, -0.4])
    samples, truth = [], []

    def command_and_sample() -> None:
        pt.set_velocity(*qd)
        js = pt.joint_state()
        samples.append((js.timestamp, js.position.copy()))
        truth.append((timing.now(), peer.joints.positions()))

    timing.repeat(1.2, command_and_sample)
    pt.stop()
    for series in (samples, truth):
        ts = np.array([s[0] for s in series])
        qs = np.array([s[1] for s in series])
        late = ts > ts[0] + 0.3
        rate = np.polyfit(ts[late], qs[late], 1)[0]
        assert np.allclose(rate, qd, rtol=0.01), rate


def test_ramp_reaches_position_at_the_requested_speed(setup: Setup) -> None:
    pt, peer, _, timing = setup
    target, speed = np.array([1.0, 0.6]), 1.5
    pt.move_to(*target, speed=speed)
    speeds = []

    def arrived() -> bool:
        js = pt.joint_state()
        speeds.append(np.abs(js.velocity).max())
        return bool(np.all(np.abs(js.position - target) < 1e-3))

    assert timing.wait(arrived)
    assert timing.wait(lambda: np.all(np.abs(np.array(list(peer.positions().values())) - target) < 1e-3))
    assert max(speeds) <= speed * 1.02  # FRAMP velocity parameter honoured
    assert max(speeds) > 0.8 * speed  # and actually used
    assert peer.modules[1].ramp_vel == pytest.approx(speed, rel=1e-6)


def test_move_to_is_clipped_to_the_joint_limits(timing: Timing) -> None:
    channel = _channel()
    peer = PowerCubePeer([1, 2], **PW70_LIMITS)
    with timing.runner(peer, channel):
        params = _params(channel, timing, q_min=(-1.0, -0.3), q_max=(1.0, 0.3))
        with _driver("pt", params, timing) as pt:
            sent = pt.move_to(0.5, 2.0, speed=2.0)
            assert sent[1] == pytest.approx(0.3)
            assert pt.counters["limited_commands"] == 1
            assert timing.wait(lambda: abs(pt.joint_state().position[1] - 0.3) < 1e-3)
            # the driver wrote its limits into the modules' soft limits (ACT_FMINPOS / ACT_FMAXPOS)
            assert peer.modules[2].max_pos == pytest.approx(0.3, abs=1e-6)
            assert peer.modules[1].min_pos == pytest.approx(-1.0, abs=1e-6)


def _host_motion_frames(bus: Any) -> int:
    """Drain a sniffer bus; the number of SETMOVE / WATCHDOG frames the host sent."""
    n = 0
    while (msg := bus.recv(timeout=0.0)) is not None:
        aid = msg.arbitration_id
        host = pc.MSGID_SET < aid <= pc.MSGID_SET + 31 or aid == pc.MSGID_ALL
        n += host and bytes(msg.data)[:1] in HOST_MOTION
    return n


def test_silent_modules_give_a_typed_timeout_after_reply_timeout_s_and_commanding_stops() -> None:
    """Lockstep: the timeout is the 50 ms limit plus at most one 10 ms cycle, in simulated time."""
    timing = Timing.lockstep()
    channel = _channel()
    peer = PowerCubePeer([1, 2], **{**PW70_LIMITS, "watchdog_timeout_s": 0.1})
    sniffer = open_bus("virtual", channel)
    runner = timing.runner(peer, channel).start()
    pt = _driver("pt", PowerCubePanTilt.Params(interface="virtual", channel=channel), timing)  # 50 ms
    try:
        pt.connect()
        pt.activate()
        timing.repeat(0.2, lambda: pt.set_velocity(0.5, 0.2))
        t_mute = timing.now()
        runner.mute()
        assert timing.wait(lambda: pt.health().state == LifecycleState.ERROR, 0.5, 0.001)
        elapsed = timing.now() - t_mute
        assert 0.05 <= elapsed <= 0.05 + 0.01 + 1e-9, elapsed
        assert isinstance(pt.fault, DeviceTimeout)
        assert "silent" in (pt.health().last_error or "")
        with pytest.raises(DeviceTimeout):
            pt.joint_state()
        assert _host_motion_frames(sniffer) > 20  # commands and watchdog refreshes before the fault
        timing.sleep(0.2)
        # no motion command and no watchdog refresh after the fault
        assert _host_motion_frames(sniffer) == 0
        # so the modules' own watchdog stopped them (COMM_ERROR), even though they got no HALT
        assert all(m.state & pc.State.COMM_ERROR for m in peer.modules.values())
        assert all(m.velocity == 0.0 for m in peer.modules.values())
    finally:
        pt.close()
        runner.stop()
        shutdown_bus(sniffer)


def test_silent_modules_give_a_typed_timeout_in_wall_time() -> None:
    """The threaded path: the fault comes (no bound on when: a loaded machine), commanding stops."""
    timing = Timing()
    channel = _channel()
    peer = PowerCubePeer([1, 2], **{**PW70_LIMITS, "watchdog_timeout_s": 0.1})
    runner = timing.runner(peer, channel).start()
    pt = _driver("pt", _params(channel, timing), timing)
    try:
        pt.connect()
        pt.activate()
        pt.set_velocity(0.5, 0.2)
        runner.mute()
        assert timing.wait(lambda: pt.health().state == LifecycleState.ERROR)
        assert isinstance(pt.fault, DeviceTimeout)
        with pytest.raises(DeviceTimeout):
            pt.joint_state()
        assert timing.wait(lambda: all(m.state & pc.State.COMM_ERROR for m in peer.modules.values()))
    finally:
        pt.close()
        runner.stop()


@pytest.mark.parametrize(
    ("flag", "error"),
    [
        (pc.State.POWERFAULT, pc.PowerFault),
        (pc.State.TOW_ERROR, pc.TowError),
        (pc.State.BEYOND_SOFT, pc.BeyondSoftLimit),
        (pc.State.BEYOND_HARD, pc.BeyondHardLimit),
        (pc.State.COMM_ERROR, pc.CommunicationError),
    ],
)
def test_state_flags_decode_to_typed_errors(flag: pc.State, error: type) -> None:
    fault = pc.fault_from_state("pt", 2, int(flag | pc.State.ERROR))
    assert isinstance(fault, error) and fault.module_id == 2
    assert pc.fault_from_state("pt", 2, int(pc.State.HOME | pc.State.MOTION)) is None
    assert isinstance(pc.fault_from_state("pt", 1, int(pc.State.ERROR)), pc.ModuleError)
    # the most severe cause wins
    assert isinstance(
        pc.fault_from_state("pt", 1, int(pc.State.POWERFAULT | pc.State.BEYOND_SOFT)), pc.PowerFault
    )


def test_module_fault_is_reported_typed_then_recovered(timing: Timing) -> None:
    channel = _channel()
    peer = PowerCubePeer([1, 2], **PW70_LIMITS)
    with timing.runner(peer, channel), _driver("pt", _params(channel, timing), timing) as pt:
        pt.set_velocity(0.3, 0.0)
        timing.sleep(0.05)
        t0 = timing.now()
        peer.inject_fault(2, pc.State.POWERFAULT)
        assert timing.wait(lambda: pt.fault is not None, step=0.001)
        if timing.is_lockstep:  # the state message of the module is read in the next cycle
            assert timing.now() - t0 <= 0.01 + 1e-9
        assert isinstance(pt.fault, pc.PowerFault) and pt.fault.module_id == 2
        assert "power fault" in (pt.health().last_error or "")
        with pytest.raises(pc.PowerFault):
            pt.joint_state()
        # while the cause persists, activating again reports the same typed fault
        pt.recover()
        with pytest.raises(pc.PowerFault):
            pt.activate()
        peer.clear_fault(2)
        pt.recover()
        pt.activate()
        q0 = pt.joint_state().position[1]

        def tilting() -> bool:
            pt.set_velocity(0.0, 0.5)
            return bool(pt.joint_state().position[1] > q0 + 0.05)

        assert timing.wait(tilting, step=0.01)


def test_interface_watchdog_stops_the_unit_when_commands_stop() -> None:
    """Lockstep: one command, then silence: the 0.1 s interface watchdog stops the unit."""
    timing = Timing.lockstep()
    channel = _channel()
    peer = PowerCubePeer([1, 2], **PW70_LIMITS)
    with timing.runner(peer, channel), _driver("pt", _params(channel, timing), timing) as pt:
        pt.set_velocity(1.0, 0.0)  # one command, then silence
        timing.sleep(0.4)
        assert pt.counters["watchdog_stops"] == 1
        assert peer.modules[1].velocity == pytest.approx(0.0, abs=1e-6)
        q = peer.positions()[1]
        # it moved for about the 0.1 s watchdog timeout (+ a cycle, + braking at 8 rad/s^2), not 0.4 s
        assert 0.05 < q < 0.2, q
        assert pt.health().state == LifecycleState.ACTIVE  # a watchdog stop is not a fault


def test_interface_watchdog_stops_the_unit_in_wall_time() -> None:
    timing = Timing()
    channel = _channel()
    peer = PowerCubePeer([1, 2], **PW70_LIMITS)
    with timing.runner(peer, channel), _driver("pt", _params(channel, timing), timing) as pt:
        pt.set_velocity(1.0, 0.0)  # one command, then silence
        assert timing.wait(lambda: pt.counters["watchdog_stops"] >= 1)
        assert timing.wait(lambda: abs(peer.modules[1].velocity) < 1e-6)
        assert pt.health().state == LifecycleState.ACTIVE


def test_home_halt_and_reset(timing: Timing) -> None:
    channel = _channel()
    peer = PowerCubePeer([1, 2], IntegratorJoints([0.4, -0.3]), **PW70_LIMITS)
    with timing.runner(peer, channel), _driver("pt", _params(channel, timing), timing) as pt:
        pt.home(timeout=3.0 if timing.is_lockstep else 10.0)
        assert np.allclose(pt.joint_state().position, 0.0, atol=1e-3)
        assert all(m.state & pc.State.HOME for m in peer.modules.values())
        pt.halt()
        assert timing.wait(lambda: all(m.state & pc.State.HALT for m in peer.modules.values()))
        pt.set_velocity(0.5, 0.5)
        assert timing.wait(lambda: peer.counters["refused_moves"] > 0)  # the modules got it ...
        assert peer.modules[1].velocity == 0.0  # ... and refused: halted modules do not move
        pt.reset()

        def moving() -> bool:
            pt.set_velocity(0.5, 0.0)
            return peer.modules[1].velocity > 0.1

        assert timing.wait(moving, step=0.01)


def test_garbage_on_the_bus_is_counted_and_dropped(timing: Timing) -> None:
    channel = _channel()
    peer = PowerCubePeer([1, 2], **PW70_LIMITS)
    noise = open_bus("virtual", channel)
    rng = np.random.default_rng(3)
    with timing.runner(peer, channel), _driver("pt", _params(channel, timing), timing) as pt:
        for i in range(60):
            pt.set_velocity(0.3, 0.0)
            # malformed replies on the driver's ids, replies of unknown modules, random bytes
            for aid in (pc.MSGID_ACK + 1, pc.MSGID_ACK + 9, pc.MSGID_STATE + 2, 0x0E1, 0x3FF):
                data = rng.integers(0, 256, size=int(rng.integers(0, 9)), dtype=np.uint8).tobytes()
                noise.send(message_from_frame(CanFrame(aid, data)))
            if i % 10 == 0:
                noise.send(message_from_frame(CanFrame(pc.MSGID_ACK + 1, b"\x0a\x3c\x00\x00\xc0\x7f")))  # NaN
            timing.sleep(0.01)

        def moved() -> bool:
            pt.set_velocity(0.3, 0.0)
            return bool(pt.joint_state().position[0] > 0.1)

        assert timing.wait(moved, step=0.01)
        assert timing.wait(lambda: pt.counters["bad_frames"] > 20 and peer.counters["bad_frames"] > 0)
        assert pt.health().state == LifecycleState.ACTIVE
        assert pt.counters["wrong_id_frames"] > 0
        assert np.all(np.isfinite(pt.joint_state().position))
    shutdown_bus(noise)


def test_built_from_a_rig_by_backend_name() -> None:
    """``clock: {type: wall}``: the driver runs its I/O thread, as on the real unit."""
    channel = _channel()
    with CanPeerRunner(PowerCubePeer([5, 6], **PW70_LIMITS), "virtual", channel):
        rig = build_rig(
            parse_rig(
                {
                    "name": "pt",
                    "clock": {"type": "wall"},
                    "devices": {
                        "pt": {
                            "kind": "pan_tilt",
                            "backend": "powercube.pantilt",
                            "params": {
                                "interface": "virtual",
                                "channel": channel,
                                "pan_id": 5,
                                "reply_timeout_s": 1.0,
                                "tilt_id": 6,
                            },
                            "watchdog_timeout_s": 0.2,
                        }
                    },
                }
            )
        )
        with rig:
            pt = rig["pt"]
            assert isinstance(pt, PowerCubePanTilt) and pt.watchdog.timeout == 0.2
            assert not pt.lockstep
            assert pt.joint_state().names == ("pan", "tilt")


def _sim_clock_rig(channel: str, interface: str = "virtual") -> Any:
    return parse_rig(
        {
            "name": "pt",
            "clock": {"type": "sim"},
            "devices": {
                "pt": {
                    "kind": "pan_tilt",
                    "backend": "powercube.pantilt",
                    "params": {"interface": interface, "channel": channel, "pan_id": 5, "tilt_id": 6},
                }
            },
        }
    )


def test_built_on_a_simulated_clock_runs_in_lockstep() -> None:
    """``clock: {type: sim}``: the driver runs on the rig's SimClock, its modules on the same clock."""
    channel = _channel()
    clock = SimClock()
    rig = build_rig(_sim_clock_rig(channel), clock=clock)
    peer = PowerCubePeer([5, 6], **PW70_LIMITS)
    with CanPeerRunner(peer, "virtual", channel, clock=clock), rig:
        pt = rig["pt"]
        assert isinstance(pt, PowerCubePanTilt) and pt.lockstep and pt.clock is clock
        pt.move_to(0.2, -0.1, speed=1.0)
        timing = Timing.lockstep(clock)
        assert timing.wait(lambda: np.allclose(pt.joint_state().position, [0.2, -0.1], atol=1e-3), 1.0)
    with pytest.raises(ConfigError, match="clock: \\{type: wall\\}"):
        build_rig(_sim_clock_rig("can0", interface="socketcan"))


def test_connect_without_modules_is_a_typed_timeout(timing: Timing) -> None:
    """Lockstep: the wait passes in simulated time (no wall-clock wait): the modules' silence
    (50 ms) or the 0.2 s connect timeout, whichever comes first."""
    pt = _driver(
        "pt", PowerCubePanTilt.Params(interface="virtual", channel=_channel(), connect_timeout_s=0.2), timing
    )
    t0 = timing.now()
    with pytest.raises(DeviceTimeout, match="no answer"):
        pt.connect()
    if timing.is_lockstep:
        assert 0.05 <= timing.now() - t0 <= 0.2 + 0.011
    assert pt.health().state == LifecycleState.ERROR
    pt.close()


def test_pan_tilt_conformance() -> None:
    """The interface contract shared with the simulated pan-tilts (tests/conformance.py), in lockstep:
    the default ``advance`` steps the driver's SimClock, and with it the driver and the modules."""
    channel = _channel()
    clock = SimClock()
    params = PowerCubePanTilt.Params(interface="virtual", channel=channel)
    with CanPeerRunner(PowerCubePeer([1, 2], **PW70_LIMITS), "virtual", channel, clock=clock):

        def factory() -> PowerCubePanTilt:
            return PowerCubePanTilt("pt", params, clock=clock)

        check_pan_tilt(factory, settle=0.2, reach_time=1.5)  # the modules stop within 50 ms


@pytest.mark.skipif(not socketcan_available("vcan0"), reason="no SocketCAN vcan0 on this machine")
def test_same_driver_on_socketcan_vcan0() -> None:
    peer = PowerCubePeer([1, 2], **PW70_LIMITS)
    with (
        CanPeerRunner(peer, "socketcan", "vcan0"),
        PowerCubePanTilt("pt", PowerCubePanTilt.Params(interface="socketcan", channel="vcan0")) as pt,
    ):
        pt.move_to(0.3, -0.2, speed=1.0)
        assert Timing().wait(lambda: np.allclose(pt.joint_state().position, [0.3, -0.2], atol=1e-3))


def test_protocol_rejects_bad_frames_explicitly() -> None:
    with pytest.raises(ProtocolError):
        pc.decode_module_frame(CanFrame(pc.MSGID_ACK + 1, b"\x0b\x11\x00"))  # truncated FVEL_EXT reply
    with pytest.raises(ProtocolError):
        pc.decode_host_frame(CanFrame(pc.MSGID_SET + 1, b"\x0b\x07\x00\x00\xc0\x7f"))  # NaN velocity
    with pytest.raises(ProtocolError):
        pc.encode_set_move(1, pc.Mode.FVEL, float("nan"))
