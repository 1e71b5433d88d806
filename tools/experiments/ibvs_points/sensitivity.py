"""Why two of the paper's seed-003 findings do not reproduce: how they depend on the start pose.

The simulation (``depthservo run configs/pa10_kinect_ibvs_sim.yaml --compare``) reproduces the
paper's image-space findings but not two of its other claims: that the end-effector path with the
current depth is less straight than with the desired depth (4.2), and that the current depth takes
longer (section 5). Neither is a property of the laws alone:

* with the current depth, s - s* decays exactly as exp(-lambda t) (continuous time), so the
  iterations to reach a threshold are ln(e0 / eps) / (lambda T) whatever the start; with the desired
  or the mean matrix the decay is exp(-lambda L L-hat^+ t), faster or slower depending on where the
  start lies (L L-hat^+ != I away from the goal);
* the Cartesian path of each law is curved by the coupling of rotation and translation in L, and
  which one is straighter changes with the start rotation.

The paper reports one run from one start pose, which we know only by its four image points
(equation 4); our start pose is the PnP pose of those points for marks on a board parallel to the
goal image plane (controllers/ibvs_scenario.py). :func:`start_pose_sweep` perturbs that start pose
and counts how often each claim holds, on exactly projected points with a kinematic camera
(c_T_c' = exp(v T), no noise, no arm): if a claim holds for some starts and not for others, a
single run cannot settle it. It checks that the goal distance (not given in the paper; ours is
0.85 m) changes no verdict, and finds the depth-scale error of the sensor (measured depth =
scale x true depth, desired depth exact as the paper's calibration) under which the current depth
becomes the slowest. ``depthservo bench ibvs-findings --json`` prints the figures.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from depthservo.controllers.base import StepStatus
from depthservo.controllers.ibvs import IbvsLaw, IbvsReference, PointFeatures
from depthservo.controllers.ibvs_scenario import IbvsScenario, paper_e_T_c, paper_scenario
from depthservo.controllers.task import ConvergenceMonitor, InteractionMode, StopPolicy
from depthservo.hal.kinematics import se3_exp, transform_inverse
from depthservo.hal.types import FloatArray
from depthservo.tools.experiments.ibvs_points.metrics import max_deviation_from_chord_m, path_deviation_px


@dataclass(frozen=True)
class PointRun:
    """One kinematic run: iterations to the stop rule, image and end-effector path figures."""

    converged: bool
    iterations: int
    image_path_deviation_px: float
    end_effector_deviation_m: float


def servo_points(
    scenario: IbvsScenario, law: IbvsLaw, world_T_start: FloatArray, period_s: float, policy: StopPolicy,
    depth_scale: float = 1.0,
) -> PointRun:
    """The law on exactly projected points from ``world_T_start`` (kinematic camera, no arm).

    ``depth_scale`` multiplies the measured depths (a depth-calibration error of the sensor); the
    desired depths stay exact (the paper's off-line calibrated Z*).
    """
    k = scenario.intrinsics
    gpx, gz = scenario.project(scenario.world_T_goal_camera)
    ref = IbvsReference(gpx, gz, k)
    c_T_e = transform_inverse(paper_e_T_c())
    monitor = ConvergenceMonitor(policy)
    w_T_c = np.array(world_T_start, dtype=np.float64)
    pixels, ee = [], []
    reason = None
    for _ in range(policy.max_iterations):
        px, z = scenario.project(w_T_c)
        pixels.append(px)
        ee.append((w_T_c @ c_T_e)[:3, 3])
        if np.any(z <= 0.0):
            break
        out = law.step(PointFeatures(px, z * depth_scale, k), ref)
        reason = monitor.update(out)
        if out.status != StepStatus.OK or reason is not None or out.twist is None:
            break
        w_T_c = w_T_c @ se3_exp(out.twist.vector, period_s)
    traj = np.array(pixels)
    return PointRun(
        converged=reason is not None and reason.value == "converged",
        iterations=len(pixels),
        image_path_deviation_px=path_deviation_px(traj, gpx),
        end_effector_deviation_m=max_deviation_from_chord_m(np.array(ee)),
    )


def _claims(runs: dict[str, PointRun]) -> dict[str, bool]:
    d, c, m = runs["desired"], runs["current"], runs["mean"]
    return {
        "image_current_straighter_than_desired": c.image_path_deviation_px < d.image_path_deviation_px,
        "ee_current_less_straight_than_desired": c.end_effector_deviation_m > d.end_effector_deviation_m,
        "ee_mean_straighter_than_current": m.end_effector_deviation_m < c.end_effector_deviation_m,
        "current_takes_longest": c.iterations > d.iterations and c.iterations > m.iterations,
    }


def _three(
    scenario: IbvsScenario, world_T_start: FloatArray, period_s: float, gain: float, depth_scale: float = 1.0
) -> dict[str, PointRun]:
    policy = StopPolicy(residual_floor=0.5, settle_steps=3, linear_velocity_m_s=2e-3,
                        angular_velocity_rad_s=5e-3, max_iterations=3000)
    return {
        mode.value: servo_points(
            scenario, IbvsLaw(IbvsLaw.Params(depth=mode, gain=gain)), world_T_start, period_s, policy,
            depth_scale,
        )
        for mode in InteractionMode
    }


def start_pose_sweep(
    count: int = 40, period_s: float = 0.11, gain: float = 0.5, rotation_deg: float = 10.0,
    translation_m: float = 0.08, seed: int = 0,
) -> dict[str, float]:
    """The paper's claims from the paper's start pose and from ``count`` perturbed ones.

    A perturbed start is the paper's start camera moved by a random rotation (axis uniform, angle
    up to ``rotation_deg``) and translation (each axis up to ``translation_m``); starts from which
    a mark leaves the 640x480 image are skipped. Returns, per claim, its verdict from the paper's
    start (1/0) and the fraction of perturbed starts where it holds.
    """
    sc = paper_scenario()
    out: dict[str, float] = {}
    at_paper = _three(sc, sc.world_T_start_camera, period_s, gain)
    for claim, ok in _claims(at_paper).items():
        out[f"paper_start_{claim}"] = float(ok)
    for mode, run in at_paper.items():
        out[f"paper_start_{mode}_iterations"] = float(run.iterations)
        out[f"paper_start_{mode}_ee_deviation_mm"] = run.end_effector_deviation_m * 1000.0
    rng = np.random.default_rng(seed)
    held: dict[str, int] = {}
    used = 0
    for _ in range(count):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        twist = np.concatenate((rng.uniform(-translation_m, translation_m, 3),
                                axis * np.radians(rng.uniform(0.0, rotation_deg))))
        start = sc.world_T_start_camera @ se3_exp(twist, 1.0)
        px, z = sc.project(start)
        k = sc.intrinsics
        margin = 20
        if np.any(z <= 0.8) or px.min() < margin or px[:, 0].max() > k.width - margin \
                or px[:, 1].max() > k.height - margin:
            continue
        runs = _three(sc, start, period_s, gain)
        if not all(r.converged for r in runs.values()):
            continue
        used += 1
        for claim, ok in _claims(runs).items():
            held[claim] = held.get(claim, 0) + int(ok)
    out["perturbed_starts"] = float(used)
    for claim, n in held.items():
        out[f"fraction_{claim}"] = n / used if used else float("nan")
    # the goal distance (the paper's depths are not given): IBVS with exact depths is invariant to
    # the scale of the scene, so no verdict may change with it
    same = all(
        _claims(_three(scaled, scaled.world_T_start_camera, period_s, gain)) == _claims(at_paper)
        for scaled in (paper_scenario(goal_distance_m=0.6), paper_scenario(goal_distance_m=1.6))
    )
    out["verdicts_same_at_goal_distance_0_6_and_1_6_m"] = float(same)
    # a sensor that under-reads depth slows the laws that use it (current, mean) and not the
    # calibrated desired one: the largest scale (from 1 down by 1 %) at which current is the slowest
    out["depth_scale_at_which_current_takes_longest"] = float("nan")
    for pct in range(100, 79, -1):
        runs = _three(sc, sc.world_T_start_camera, period_s, gain, pct / 100.0)
        if _claims(runs)["current_takes_longest"]:
            out["depth_scale_at_which_current_takes_longest"] = pct / 100.0
            break
    return out
