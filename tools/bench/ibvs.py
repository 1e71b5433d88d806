"""``depthservo bench ibvs``: run time of the seed-003 law and image processing.

The paper (003_0162cc40ab6a33d5.txt, Table 1) measured 0.80 ms for the visual servoing law and
100.58 ms for image processing per iteration; the goals here are <= 0.1 ms and <= 10 ms.

* ``law_median_ms``: one :meth:`depthservo.controllers.ibvs.IbvsLaw.step` (four points, measured depths,
  L^+ by SVD), median over repetitions, for each depth choice (the largest is reported, with the
  three also given).
* ``image_median_ms_640x480``: one :meth:`depthservo.controllers.point_features.MarkTracker.update` on a
  640x480 colour + depth frame of the paper's start view (threshold, components, moments, ordering,
  per-mark depth median).
* ``loop_ms_640x480``: one whole iteration as Table 1 counts it (image processing + visual
  servoing + network transmission): the tracker on a 640x480 frame, the law, the camera twist
  through the mount's twist matrix (equation 3) and one END-EFFECTOR VELOCITY datagram to the
  PA-10 UDP bridge (a kinematic PA-10 behind it on 127.0.0.1) until its ACK; median over the
  iterations, next to the paper's 110.52 ms (100.58 + 0.80 + 9.14). The frame is synthetic
  (acquisition is not counted, as the paper's image processing did not count the Kinect's 33 ms).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from depthservo.controllers.ibvs import IbvsLaw, IbvsReference, PointFeatures
from depthservo.controllers.ibvs_scenario import paper_e_T_c, paper_scenario, synthetic_frame
from depthservo.controllers.point_features import MarkTracker
from depthservo.controllers.task import InteractionMode


def _median_ms(fn: Callable[[], object], repeats: int) -> float:
    for _ in range(max(3, repeats // 20)):  # warm-up
        fn()
    times = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        fn()
        times[i] = time.perf_counter() - t0
    return float(np.median(times) * 1000.0)


def loop_ms_640x480(iterations: int) -> dict[str, float]:
    """Median ms of image + law + bridge round trip per iteration, and of each part (see module doc)."""
    from depthservo.hal.drivers import pa10_protocol as pp
    from depthservo.hal.drivers.pa10_backend import ArmBackend
    from depthservo.hal.kinematics import twist_matrix
    from depthservo.hal.robot_models import pa10
    from depthservo.sim_backends.peers.kinematic_arm import KinematicArm
    from depthservo.sim_backends.peers.pa10_server import PA10BridgeServer
    from depthservo.tools.bench.pa10_bridge import KEY, Q0
    from depthservo.tools.bench.pa10_bridge import _Client as BridgeClient  # the bare timed client

    sc = paper_scenario()
    gpx, gz = sc.project(sc.world_T_goal_camera)
    ref = IbvsReference(gpx, gz, sc.intrinsics)
    frame = synthetic_frame(sc, sc.world_T_start_camera)
    tracker = MarkTracker(template=sc.paper_start_px)
    law = IbvsLaw(IbvsLaw.Params(depth=InteractionMode.CURRENT))
    e_V_c = twist_matrix(paper_e_T_c())
    arm = KinematicArm("pa10", pa10(), q0=Q0)
    server = PA10BridgeServer(ArmBackend(arm), "127.0.0.1", 0, key=KEY, heartbeat_timeout_s=1.0).start()
    client = BridgeClient(server.address)
    parts: dict[str, list[float]] = {"image": [], "law": [], "network": [], "loop": []}
    try:
        client.request(pp.Hello(client.nonce, name="bench-ibvs"))
        client.request(pp.Enable(True))
        for i in range(iterations + 5):
            t0 = time.perf_counter()
            feats = tracker.update(frame)
            t1 = time.perf_counter()
            out = law.step(feats, ref)
            v_c = out.twist.vector if out.twist is not None else np.zeros(6)
            vx, vy, vz, wx, wy, wz = (float(x) for x in e_V_c @ v_c * 1e-3)  # tiny: the arm barely moves
            t2 = time.perf_counter()
            rtt = client.request(pp.EEVelocity(pp.TwistFrame.END_EFFECTOR, (vx, vy, vz, wx, wy, wz)))
            t3 = time.perf_counter()
            if i < 5 or rtt is None:  # warm-up, or a lost datagram (counted by the client)
                continue
            parts["image"].append(t1 - t0)
            parts["law"].append(t2 - t1)
            parts["network"].append(t3 - t2)
            parts["loop"].append(t3 - t0)
        client.request(pp.Stop())
    finally:
        client.close()
        server.stop()
        arm.close()
    med = {k: float(np.median(v) * 1e3) if v else float("nan") for k, v in parts.items()}
    return {
        "loop_ms_640x480": med["loop"],
        "loop_image_ms_640x480": med["image"],
        "loop_law_ms": med["law"],
        "loop_network_ms": med["network"],
        "loop_lost_datagrams": float(client.lost),
    }


def run(quick: bool = False) -> dict[str, object]:
    sc = paper_scenario()
    k = sc.intrinsics
    gpx, gz = sc.project(sc.world_T_goal_camera)
    spx, sz = sc.project(sc.world_T_start_camera)
    ref = IbvsReference(gpx, gz, k)
    meas = PointFeatures(spx, sz, k)
    law_repeats = 300 if quick else 3000
    per_choice = {}
    for choice in InteractionMode:
        law = IbvsLaw(IbvsLaw.Params(depth=choice))
        per_choice[choice.value] = _median_ms(lambda law=law: law.step(meas, ref), law_repeats)

    frame = synthetic_frame(sc, sc.world_T_start_camera)
    tracker = MarkTracker(template=sc.paper_start_px)
    image_ms = _median_ms(lambda: tracker.update(frame), 30 if quick else 200)
    small = sc.at_resolution(320, 240)
    frame_small = synthetic_frame(small, small.world_T_start_camera)
    tracker_small = MarkTracker(template=small.paper_start_px)
    image_small_ms = _median_ms(lambda: tracker_small.update(frame_small), 30 if quick else 200)
    return {
        "law_median_ms": max(per_choice.values()),
        "law_desired_median_ms": per_choice["desired"],
        "law_current_median_ms": per_choice["current"],
        "law_mean_median_ms": per_choice["mean"],
        "image_median_ms_640x480": image_ms,
        "image_median_ms_320x240": image_small_ms,
        **loop_ms_640x480(30 if quick else 300),
        "paper_loop_ms": 110.52,
        "paper_network_ms": 9.14,
        "paper_law_ms": 0.80,
        "paper_image_ms": 100.58,
        "goal_law_ms": 0.1,
        "goal_image_ms": 10.0,
    }


def findings(quick: bool = False) -> dict[str, object]:
    """``depthservo bench ibvs-findings``: the paper's claims against the start pose, the loop
    period and a depth-scale error (:mod:`depthservo.tools.experiments.ibvs_points.sensitivity`)."""
    from depthservo.tools.experiments.ibvs_points.sensitivity import start_pose_sweep

    out: dict[str, object] = {}
    for period in (0.05, 0.11):
        tag = f"{round(period * 1000)}ms"
        for key, value in start_pose_sweep(count=10 if quick else 60, period_s=period).items():
            out[f"{key}_{tag}"] = value
    return out
