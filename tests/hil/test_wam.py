"""Barrett WAM puck driver (and the 6-DoF WAM + pan-tilt composite) against simulated pucks.

Simulated pucks and safety module on a python-can virtual bus; joints from the pucks' own
integrator or from the pybullet WAM (``sim.wam_pantilt``). Two timings (tests/hil/timing.py):
lockstep (driver, pucks, modules and the pybullet world on one SimClock: deterministic, no
wall-clock wait) for every check of accuracy, rates and timeouts; wall time (the drivers' I/O
threads and the peers' threads, as on the real arm) for behaviour only, every wait on a condition
with a generous deadline. Tolerances: joint velocity tracked within 2 % (velocity mode) and 5 %
(torque mode, the driver's PI loop).
"""

from __future__ import annotations

import math
import uuid
from typing import Any

import numpy as np
import pytest

from depthservo.hal.clock import SimClock
from depthservo.hal.config import parse_rig
from depthservo.hal.drivers import powercube_protocol as pc
from depthservo.hal.drivers import wam_protocol as wp
from depthservo.hal.drivers.can_common import CanFrame
from depthservo.hal.drivers.wam_composite import WamPanTiltArm
from depthservo.hal.drivers.wam_puck import WamPuckArm
from depthservo.hal.errors import ConfigError, DeviceFault, DeviceTimeout
from depthservo.hal.interfaces import LifecycleState
from depthservo.hal.rig import build_rig
from depthservo.hal.types import Frame, Twist
from depthservo.sim_backends.peers.can_runner import CanPeerRunner
from depthservo.sim_backends.peers.joint_models import DeviceJoints, IntegratorJoints
from depthservo.sim_backends.peers.powercube_peer import PowerCubePeer
from depthservo.sim_backends.peers.wam_peer import WamPeer
from tests.conformance import check_arm
from tests.hil.timing import Timing

pytestmark = pytest.mark.hil

Q0 = [0.0, -0.5, 0.2, 1.5]
#: Safety-module heartbeat timeout of the functional tests in wall time (a loaded machine stalls
#: threads, sometimes for hundreds of ms); lockstep and the heartbeat tests use 100 ms.
SAFETY_S = 1.0
PW70 = dict(
    min_pos=[-7 * math.pi / 3, -4 * math.pi / 6],
    max_pos=[7 * math.pi / 3, 4 * math.pi / 6],
    max_vel=[2 * math.pi, 4.1],
    max_acc=[8.0, 8.0],
)


def _channel() -> str:
    return f"wam-{uuid.uuid4().hex[:10]}"


@pytest.fixture(params=["lockstep", "wall"])
def timing(request: pytest.FixtureRequest) -> Timing:
    return Timing.lockstep() if request.param == "lockstep" else Timing()


def _safety_s(timing: Timing) -> float:
    return 0.1 if timing.is_lockstep else SAFETY_S


def _params(channel: str, timing: Timing, **kw: Any) -> WamPuckArm.Params:
    """Driver parameters: 1 s of silence tolerated in wall time (a loaded machine), the default
    50 ms in lockstep."""
    if not timing.is_lockstep:
        kw.setdefault("reply_timeout_s", 1.0)
    return WamPuckArm.Params(interface="virtual", channel=channel, rate_hz=kw.pop("rate_hz", 250), **kw)


def _arm(params: WamPuckArm.Params, timing: Timing) -> WamPuckArm:
    return WamPuckArm("wam", params, clock=timing.clock)


def _track(
    dev: Any, qd: np.ndarray, seconds: float, timing: Timing, settle: float = 0.25, truth: Any = None
) -> np.ndarray:
    """Command ``qd`` for ``seconds``; the joint rate fitted to the positions after ``settle``.

    By default the driver's measured joint states; with ``truth`` (a callable returning (time, q)
    of a simulated model in its own clock) the model's.
    """
    samples: list[tuple[float, np.ndarray]] = []
    t_settle = timing.now() + settle

    def step() -> None:
        dev.set_joint_velocity(qd)
        if truth is None:
            js = dev.joint_state()
            samples.append((js.timestamp, js.position.copy()))
        elif timing.now() > t_settle:
            samples.append(truth())

    timing.repeat(seconds, step)
    dev.stop()
    ts = np.array([s[0] for s in samples])
    qs = np.array([s[1] for s in samples])
    late = ts > ts[0] + settle if truth is None else np.ones(ts.shape, dtype=bool)
    return np.polyfit(ts[late], qs[late], 1)[0]


def test_transmission_counts_and_radians() -> None:
    A = np.array(wp.WAM4_JOINT_FROM_MOTOR)
    n1, n2, n3, n4 = wp.WAM4_RATIOS
    # q = A m with the J2/J3 differential: motor 2 alone moves joints 2 and 3
    q = A @ np.array([0.0, 1.0, 0.0, 0.0])
    assert q[1] == pytest.approx(0.5 / n2) and q[2] == pytest.approx(-0.5 * wp.WAM4_DIFFERENTIAL_N3 / n2)
    assert q[0] == 0.0 and q[3] == 0.0
    assert (A @ np.array([1.0, 0.0, 0.0, 1.0]))[[0, 3]] == pytest.approx([-1.0 / n1, -1.0 / n4])
    # the inverse (joint -> motor) of OWD's jpos2mpos: m2 = q2 N2 - q3 N2 / n3, m3 = -q2 N3 - q3 N3 / n3
    qj = np.array([0.1, 0.2, 0.3, 0.4])
    m = np.linalg.solve(A, qj)
    assert m[1] == pytest.approx(qj[1] * n2 - qj[2] * n2 / wp.WAM4_DIFFERENTIAL_N3)
    assert m[2] == pytest.approx(-qj[1] * n3 - qj[2] * n3 / wp.WAM4_DIFFERENTIAL_N3)
    # counts <-> radians through CTS
    arm = WamPuckArm("wam", WamPuckArm.Params(cts=4096))
    counts = np.round(m * 4096 / (2 * math.pi))
    assert np.allclose(arm.joints_from_counts(counts), qj, atol=2 * math.pi / 4096 / 17.0)
    assert np.allclose(A @ arm.motor_velocity_for(qj), qj)


def test_packed_and_position_frames_round_trip() -> None:
    frame = wp.encode_packed(wp.HOST, wp.GROUP_LOWER, wp.Prop.T, [100, -8191, 9000, -1])
    assert frame.arbitration_id == 0x401 and frame.data[0] == wp.Prop.T | 0x80 and len(frame.data) == 8
    msg = wp.decode_frame(frame)
    assert isinstance(msg, wp.PackedCommand) and msg.values == (100, -8191, 8191, -1)  # saturated
    for counts in (0, 1, -1, 123456, -(2**21), 2**21 - 1):
        reply = wp.decode_frame(wp.encode_position_reply(3, counts))
        assert isinstance(reply, wp.PositionReply) and reply.puck == 3 and reply.counts == counts
    assert wp.encode_position_reply(3, 0).arbitration_id == (3 << 5) | 0x403


@pytest.mark.parametrize("cts", [4096, 8192])
def test_connect_wakes_the_pucks_and_reads_cts(cts: int, timing: Timing) -> None:
    channel = _channel()
    lsb = 4.0 * cts / 4096  # the packed velocity field must hold the fastest motor speed
    peer = WamPeer(q0=Q0, cts=cts, awake=False, velocity_lsb=lsb, heartbeat_timeout_s=_safety_s(timing))
    assert all(s == wp.Status.RESET for s in peer.status.values())
    with timing.runner(peer, channel):
        arm = _arm(_params(channel, timing, velocity_lsb_counts_s=lsb), timing)
        arm.connect()
        try:
            assert all(s == wp.Status.READY for s in peer.status.values())
            assert np.all(arm.cts == cts)
            assert np.allclose(arm.joint_state().position, Q0, atol=1e-3)
            assert all(m == wp.PuckMode.IDLE for m in peer.mode.values())
            arm.activate()
            assert all(m == wp.PuckMode.VELOCITY for m in peer.mode.values())
        finally:
            arm.close()
        assert timing.wait(lambda: all(m == wp.PuckMode.IDLE for m in peer.mode.values()))  # left idle


@pytest.mark.parametrize(
    ("mode", "rtol", "seconds", "settle"), [("velocity", 0.02, 1.2, 0.25), ("torque", 0.05, 1.6, 0.6)]
)
def test_joint_velocity_tracking_through_the_pucks(
    mode: str, rtol: float, seconds: float, settle: float
) -> None:
    """Lockstep: the rates of the driver's joint states (simulated time) against the command."""
    timing = Timing.lockstep()
    channel = _channel()
    peer = WamPeer(q0=Q0, heartbeat_timeout_s=0.1)
    qd = np.array([0.2, -0.15, 0.25, 0.3])
    with (
        timing.runner(peer, channel),
        _arm(_params(channel, timing, control_mode=mode, rate_hz=500), timing) as arm,
    ):
        rate = _track(arm, qd, seconds, timing, settle)
        assert np.allclose(rate, qd, rtol=rtol, atol=0.004), rate
        assert timing.wait(lambda: np.all(np.abs(peer.motor_velocity) < 1e-3))  # stopped
        assert timing.wait(
            lambda: np.allclose(arm.joint_state().position, peer.joints.positions(), atol=2e-3)
        ), (arm.joint_state().position, peer.joints.positions())
        assert arm.counters["frames_in"] > 300 and arm.counters.get("bad_frames", 0) == 0
        assert peer.counters["heartbeats"] > 20  # the safety module saw the host alive


def test_joint_velocity_through_the_pucks_in_wall_time() -> None:
    """The threaded path moves the joints the commanded way and stops them (no rate check)."""
    timing = Timing()
    channel = _channel()
    peer = WamPeer(q0=Q0, heartbeat_timeout_s=SAFETY_S)
    qd = np.array([0.2, -0.15, 0.25, 0.3])
    with timing.runner(peer, channel), _arm(_params(channel, timing, rate_hz=500), timing) as arm:

        def moved() -> bool:
            arm.set_joint_velocity(qd)
            return bool(np.all(np.sign(arm.joint_state().position - Q0) == np.sign(qd)))

        assert timing.wait(moved, step=0.01)
        arm.stop()
        assert timing.wait(lambda: np.all(np.abs(peer.motor_velocity) < 1e-3))
        assert timing.wait(
            lambda: np.allclose(arm.joint_state().position, peer.joints.positions(), atol=2e-3)
        )
        assert peer.counters["heartbeats"] > 0


def test_velocity_range_check_is_a_config_error(timing: Timing) -> None:
    channel = _channel()
    with timing.runner(WamPeer(q0=Q0, heartbeat_timeout_s=_safety_s(timing)), channel):
        arm = _arm(_params(channel, timing, velocity_lsb_counts_s=0.5), timing)
        with pytest.raises(ConfigError, match="velocity_lsb_counts_s"):
            arm.connect()
        arm.close()


def test_silent_pucks_give_a_typed_timeout_after_reply_timeout_s_and_the_safety_module_idles() -> None:
    """Lockstep: the timeout is the 50 ms limit plus at most one 2 ms cycle, in simulated time."""
    timing = Timing.lockstep()
    channel = _channel()
    peer = WamPeer(q0=Q0, heartbeat_timeout_s=0.1)
    runner = timing.runner(peer, channel).start()
    arm = _arm(_params(channel, timing, rate_hz=500), timing)
    try:
        arm.connect()
        arm.activate()
        timing.repeat(0.2, lambda: arm.set_joint_velocity([0.2, 0.0, 0.0, 0.0]))
        t0 = timing.now()
        runner.mute()
        assert timing.wait(lambda: arm.health().state == LifecycleState.ERROR, 0.5, 0.001)
        assert 0.05 <= timing.now() - t0 <= 0.05 + 0.002 + 1e-9, timing.now() - t0
        assert isinstance(arm.fault, DeviceTimeout)
        with pytest.raises(DeviceTimeout):
            arm.joint_state()
        commands, heartbeats = arm.counters["command_frames"], arm.counters["heartbeats"]
        assert commands > 10 and heartbeats > 5
        timing.sleep(0.25)
        # the driver stopped commanding: no packed commands, no heartbeats (it only keeps polling) ...
        assert arm.counters["command_frames"] == commands and arm.counters["heartbeats"] == heartbeats
        # ... so the safety module idled the pucks on its own
        assert peer.safety_mode == wp.SafetyMode.IDLE
        assert all(m == wp.PuckMode.IDLE for m in peer.mode.values())
        assert np.allclose(peer.motor_velocity, 0.0)
    finally:
        arm.close()
        runner.stop()


def test_silent_pucks_give_a_typed_timeout_in_wall_time() -> None:
    timing = Timing()
    channel = _channel()
    peer = WamPeer(q0=Q0, heartbeat_timeout_s=0.1)
    runner = timing.runner(peer, channel).start()
    arm = _arm(_params(channel, timing, rate_hz=500), timing)
    try:
        arm.connect()
        arm.activate()
        arm.set_joint_velocity([0.2, 0.0, 0.0, 0.0])
        runner.mute()
        assert timing.wait(lambda: arm.health().state == LifecycleState.ERROR)
        assert isinstance(arm.fault, DeviceTimeout)
        assert timing.wait(lambda: peer.safety_mode == wp.SafetyMode.IDLE)  # no heartbeat any more
        assert timing.wait(lambda: np.allclose(peer.motor_velocity, 0.0))
    finally:
        arm.close()
        runner.stop()


def test_heartbeat_loss_idles_the_wam_and_is_a_typed_fault(timing: Timing) -> None:
    channel = _channel()
    peer = WamPeer(q0=Q0, heartbeat_timeout_s=0.1)
    with timing.runner(peer, channel):
        arm = _arm(_params(channel, timing, heartbeat_period_s=0.5), timing)  # too slow for the module
        with arm:

            def faulted() -> bool:
                if arm.fault is None:
                    arm.set_joint_velocity([0.1, 0.0, 0.0, 0.0])
                return arm.fault is not None

            assert timing.wait(faulted, step=0.005)
            if timing.is_lockstep:  # tripped 0.1 s after the pucks started driving
                assert arm.counters["heartbeats"] == 1
            assert isinstance(arm.fault, DeviceFault)
            assert "safety module" in str(arm.fault)
            assert arm.health().state == LifecycleState.ERROR
            assert peer.safety_mode == wp.SafetyMode.IDLE and peer.counters["heartbeat_trips"] == 1
            # activation is refused until someone presses Shift+Activate
            arm.recover()
            with pytest.raises(DeviceFault, match="Shift\\+Activate"):
                arm.activate()
            peer.press_activate()
            arm.recover()
            arm.activate()
            assert arm.state == LifecycleState.ACTIVE


def test_garbage_frames_are_counted_and_dropped(timing: Timing) -> None:
    channel = _channel()
    peer = WamPeer(q0=Q0, heartbeat_timeout_s=_safety_s(timing))
    rng = np.random.default_rng(5)
    with timing.runner(peer, channel), _arm(_params(channel, timing), timing) as arm:
        for _ in range(200):
            aid = int(rng.choice([0x403 | (1 << 5), 0x020, 0x543, 0x7FF, 0x404 | (10 << 5)]))
            data = rng.integers(0, 256, size=int(rng.integers(0, 9)), dtype=np.uint8).tobytes()
            arm.handle_frame(CanFrame(aid, data))
        assert arm.counters["bad_frames"] > 20
        arm.set_joint_velocity([0.1, 0.0, 0.0, 0.0])
        assert np.all(np.isfinite(arm.joint_state().position))


def _composite_setup(
    channel: str, timing: Timing, joints_wam: Any = None, joints_pt: Any = None
) -> tuple[WamPeer, PowerCubePeer, list[CanPeerRunner], WamPanTiltArm.Params]:
    wam_peer = WamPeer(
        joints_wam,
        q0=None if joints_wam is not None else Q0,
        substep_s=0.002 if joints_wam is not None else 0.0005,
        heartbeat_timeout_s=_safety_s(timing),
    )
    slow = joints_pt is not None  # the pybullet model: coarser steps
    pt_peer = PowerCubePeer(
        [12, 13],
        joints_pt,
        substep_s=0.002 if slow else 0.001,
        watchdog_timeout_s=_safety_s(timing),
        **PW70,
    )
    runners = [timing.runner(wam_peer, channel).start(), timing.runner(pt_peer, channel).start()]
    timeout = 0.05 if timing.is_lockstep else 1.0
    params = WamPanTiltArm.Params(
        wam={"interface": "virtual", "channel": channel, "rate_hz": 250, "reply_timeout_s": timeout},
        pantilt={
            "interface": "virtual",
            "channel": channel,
            "pan_id": 12,
            "tilt_id": 13,
            "reply_timeout_s": timeout,
        },
    )
    return wam_peer, pt_peer, runners, params


def _composite(params: WamPanTiltArm.Params, timing: Timing) -> WamPanTiltArm:
    return WamPanTiltArm("arm", params, clock=timing.clock)


def test_composite_six_dof_arm_on_one_bus() -> None:
    """Lockstep: the 6-DoF arm's joint rates, a camera twist, a part's fault (in simulated time)."""
    timing = Timing.lockstep()
    channel = _channel()
    wam_peer, pt_peer, runners, params = _composite_setup(channel, timing)
    try:
        with _composite(params, timing) as arm:
            assert arm.lockstep
            assert arm.model.name == "wam4_pantilt" and arm.model.dof == 6
            qd = np.array([0.15, -0.1, 0.2, 0.2, 0.5, -0.3])
            rate = _track(arm, qd, 1.0, timing)
            assert np.allclose(rate, qd, rtol=0.03, atol=0.005), rate
            # the two id spaces share the bus without confusing either peer or driver
            assert wam_peer.counters.get("bad_frames", 0) == 0 and pt_peer.counters.get("bad_frames", 0) == 0
            assert (
                arm.wam.counters.get("bad_frames", 0) == 0 and arm.pantilt.counters.get("bad_frames", 0) == 0
            )
            # a camera-frame twist is resolved through the 6-DoF Jacobian and moves the camera
            p0 = arm.camera_pose().translation.copy()
            forward = Twist(np.array([0.0, 0.0, 0.05, 0.0, 0.0, 0.0]), Frame.CAMERA)
            timing.repeat(0.5, lambda: arm.set_twist(forward))
            arm.stop()
            moved = arm.camera_pose().translation - p0
            z_cam = arm.camera_pose().rotation[:, 2]
            assert moved @ z_cam > 0.01
            # a fault of one part is a fault of the whole arm, within a cycle of the state message
            t0 = timing.now()
            pt_peer.inject_fault(13, pc.State.TOW_ERROR)
            assert timing.wait(lambda: arm.health().state == LifecycleState.ERROR, 0.5, 0.001)
            assert timing.now() - t0 <= 0.01 + 1e-9
            assert isinstance(arm.fault, pc.TowError)
            with pytest.raises(pc.TowError):
                arm.joint_state()
            assert "pantilt.faults" in arm.health().counters
    finally:
        for r in runners:
            r.stop()


def test_composite_on_one_bus_in_wall_time() -> None:
    """The threaded path of the composite: both parts move, a part's fault stops the whole arm."""
    timing = Timing()
    channel = _channel()
    _, pt_peer, runners, params = _composite_setup(channel, timing)
    try:
        with _composite(params, timing) as arm:
            assert not arm.lockstep
            q0 = arm.joint_state().position.copy()
            qd = np.array([0.15, -0.1, 0.2, 0.2, 0.5, -0.3])

            def moved() -> bool:
                arm.set_joint_velocity(qd)
                return bool(np.all(np.sign(arm.joint_state().position - q0) == np.sign(qd)))

            assert timing.wait(moved, step=0.01)
            arm.stop()
            pt_peer.inject_fault(13, pc.State.TOW_ERROR)
            assert timing.wait(lambda: arm.health().state == LifecycleState.ERROR)
            assert isinstance(arm.fault, pc.TowError)
    finally:
        for r in runners:
            r.stop()


def test_composite_moves_the_pybullet_wam() -> None:
    """HIL with the pybullet model, in lockstep: the pucks and modules drive ``sim.wam_pantilt``'s
    joints as the world steps; the driver's joint rates and its final joint state against the model."""
    pytest.importorskip("pybullet")
    rig = build_rig(
        parse_rig(
            {
                "name": "wam-hil",
                "clock": {"type": "sim"},
                "simulation": {"scene": "empty"},
                "devices": {
                    "wam": {
                        "kind": "arm",
                        "backend": "sim.wam_pantilt",
                        "params": {"initial_q": [*Q0, 0.0, 0.0], "visual": False, "time_constant_s": 0.0},
                    }
                },
            }
        )
    )
    assert isinstance(rig.clock, SimClock)
    timing = Timing.lockstep(rig.clock)
    sim_arm = rig["wam"]
    sim_arm.connect()
    sim_arm.activate()
    joints_wam = DeviceJoints(sim_arm, rig.clock, indices=[0, 1, 2, 3])
    joints_pt = DeviceJoints(sim_arm, rig.clock, indices=[4, 5], share_with=joints_wam)
    channel = _channel()
    _, _, runners, params = _composite_setup(channel, timing, joints_wam, joints_pt)
    try:
        with _composite(params, timing) as arm:
            q_start = np.array(sim_arm.joint_state().position)
            qd = np.array([0.2, 0.1, -0.15, 0.2, 0.4, 0.3])

            def truth() -> tuple[float, np.ndarray]:
                return rig.clock.now(), np.array(sim_arm.joint_state().position)

            rate = _track(arm, qd, 1.2, timing, settle=0.3, truth=truth)
            assert np.allclose(rate, qd, rtol=0.03, atol=0.005), rate
            rate = _track(arm, -qd, 1.2, timing, settle=0.3)  # and back, in the driver's joint states
            assert np.allclose(rate, -qd, rtol=0.03, atol=0.005), rate
            # after the stop the driver's joint state and the model agree
            assert timing.wait(lambda: np.allclose(arm.joint_state().position, truth()[1], atol=3e-3), 1.0), (
                arm.joint_state().position,
                truth()[1],
            )
            q_sim = truth()[1]
            # out and back: within 0.08 rad. The legs are not symmetric to the millisecond: from rest
            # the safety layer lets a command jump by one watchdog window of acceleration, a command
            # towards zero is ramped at the joints' acceleration limits (hal/safety.py RampReference)
            assert np.allclose(q_sim, q_start, atol=0.08)
            assert arm.wam.counters.get("bad_frames", 0) == 0
            assert arm.pantilt.counters.get("bad_frames", 0) == 0
    finally:
        for r in runners:
            r.stop()
        rig.close()


def _wam_rig(channel: str, clock_type: str, interface: str = "virtual") -> Any:
    return parse_rig(
        {
            "name": "wam",
            "clock": {"type": clock_type},
            "devices": {
                "arm": {
                    "kind": "arm",
                    "backend": "wam.can",
                    "params": {"interface": interface, "channel": channel, "reply_timeout_s": 1.0},
                }
            },
        }
    )


def test_built_from_a_rig_by_backend_name() -> None:
    """``clock: {type: wall}``: the driver runs its I/O thread, as on the real arm."""
    channel = _channel()
    with (
        CanPeerRunner(WamPeer(q0=Q0, heartbeat_timeout_s=SAFETY_S), "virtual", channel),
        build_rig(_wam_rig(channel, "wall")) as rig,
    ):
        assert isinstance(rig["arm"], WamPuckArm) and not rig["arm"].lockstep
        assert np.allclose(rig["arm"].joint_state().position, Q0, atol=1e-3)


def test_built_on_a_simulated_clock_runs_in_lockstep() -> None:
    channel = _channel()
    clock = SimClock()
    with (
        CanPeerRunner(WamPeer(q0=Q0), "virtual", channel, clock=clock),
        build_rig(_wam_rig(channel, "sim"), clock=clock) as rig,
    ):
        arm = rig["arm"]
        assert isinstance(arm, WamPuckArm) and arm.lockstep and arm.clock is clock
        assert np.allclose(arm.joint_state().position, Q0, atol=1e-3)
    with pytest.raises(ConfigError, match="lockstep CAN needs 'virtual'"):
        build_rig(_wam_rig("can0", "sim", interface="socketcan"))


def test_connect_without_pucks_is_a_typed_timeout(timing: Timing) -> None:
    arm = _arm(_params(_channel(), timing, connect_timeout_s=0.2), timing)
    t0 = timing.now()
    with pytest.raises(DeviceTimeout, match="pucks do not answer"):
        arm.connect()
    if timing.is_lockstep:  # the connect timeout, in simulated time
        assert timing.now() - t0 == pytest.approx(0.2, abs=0.005)
    arm.close()


def test_arm_conformance() -> None:
    """The interface contract (tests/conformance.py) in lockstep: its default ``advance`` steps
    the driver's SimClock, and with it the driver and the pucks."""
    timing = Timing.lockstep()
    channel = _channel()
    with timing.runner(WamPeer(q0=Q0, heartbeat_timeout_s=0.1), channel):
        check_arm(lambda: _arm(_params(channel, timing), timing), settle=0.2)  # velocity mode stops at once


def test_composite_conformance() -> None:
    timing = Timing.lockstep()
    channel = _channel()
    _, _, runners, params = _composite_setup(channel, timing)
    try:
        check_arm(lambda: _composite(params, timing), settle=0.2)  # velocity mode stops at once
    finally:
        for r in runners:
            r.stop()


def test_integrator_joint_model_is_exact() -> None:
    j = IntegratorJoints([0.0], lag_s=0.1)
    j.command(np.array([1.0]))
    j.advance_to(0.3)
    tau = 0.1
    expected = 0.3 - tau * (1 - math.exp(-3.0))
    assert j.positions()[0] == pytest.approx(expected, rel=1e-12)
    assert j.velocities()[0] == pytest.approx(1 - math.exp(-3.0), rel=1e-12)
