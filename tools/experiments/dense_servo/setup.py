"""The seed-000 experiment on a simulated rig: desired view, reference map, start pose, events.

As in the paper (section IV): the depth map Z* is taken at the desired pose, the arm is moved to a
pose 5-15 cm and 5-22 deg away (seeded) and the law servoes it back. The occlusion experiment
(second experiment of the paper, figure 8) adds scripted scene changes at given iterations.

Start ranges (``start_range``):

* ``paper`` (default): per-axis draws as the paper's figure 6 reports its starts, "an initial error
  of 5 to 15 cm in translation and 5 to 22 deg in rotation" with rotation components up to 22 deg:
  translation components uniform in [-15, 15] cm, kept when |t| is in 5-15 cm; theta-u rotation
  components with one of them (any axis, either sign) uniform in 5-22 deg and the other two
  uniform within +-that value. A draw is kept only if the start still sees the scene: at least
  ``min_view_fraction`` (60 %) of the desired map's valid pixels, back-projected to 3D, land in the
  start image within the sensor's depth range and are not hidden there (checked against an exact
  rendering of the scene from the start pose), and the arm reaches the pose.
* ``easy`` (the draws before issue 12): |t| and the rotation angle uniform in the ranges, kept when
  the point the desired camera fixates stays near the image centre (``max_fixation_offset``); in
  practice 6-9 deg.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from depthservo.hal.errors import ConfigError
from depthservo.hal.interfaces import Arm, DepthCamera, GroundTruth
from depthservo.hal.kinematics import so3_exp, transform_inverse
from depthservo.hal.rig import Rig
from depthservo.hal.types import DepthFrame, FloatArray
from depthservo.sim_backends.world import WORLD_RESOURCE
from depthservo.tools.experiments.dense_servo.params import DenseServoParams, StartPose
from depthservo.tools.experiments.motion import UnreachablePose, camera_joints, place_arm

SceneEvent = Callable[[], None]

#: Draws tried before the paper range is declared impossible for this scene and view.
MAX_DRAWS = 2000
#: A back-projected desired point counts as visible from the start if the scene's depth there is
#: within this of its own depth (m, plus the same fraction of the depth): it is not hidden.
VISIBLE_TOLERANCE_M = 0.02


def displacement(translation_m: Any, thetau_deg: Any) -> FloatArray:
    """c*_T_c0 from a translation (m) and a theta-u rotation vector (deg)."""
    out = np.eye(4)
    out[:3, :3] = so3_exp(np.radians(np.asarray(thetau_deg, dtype=np.float64)))
    out[:3, 3] = np.asarray(translation_m, dtype=np.float64)
    return out


def explicit_start(start: StartPose) -> FloatArray:
    return displacement(start[:3], start[3:])


def paper_displacement(rng: np.random.Generator, exp: DenseServoParams) -> FloatArray:
    """One per-axis draw of the paper's range (module doc), before the view check."""
    t_lo, t_hi = exp.translation_m
    for _ in range(10_000):
        t = rng.uniform(-t_hi, t_hi, size=3)
        if t_lo <= float(np.linalg.norm(t)) <= t_hi:
            break
    else:  # pragma: no cover - the shell holds > 96 % of the cube for any t_lo <= t_hi
        raise ConfigError("<experiment>", "experiment.params.translation_m", "no draw in the range")
    largest = rng.uniform(*exp.rotation_deg)
    thetau = rng.uniform(-largest, largest, size=3)
    thetau[rng.integers(3)] = largest * (1.0 if rng.random() < 0.5 else -1.0)
    return displacement(t, thetau)


def random_displacement(
    rng: np.random.Generator, exp: DenseServoParams, fixation_depth_m: float = 1.0
) -> FloatArray:
    """The ``easy`` draw: c*_T_c0 with |t| and rotation angle drawn uniformly in the ranges.

    A draw is kept only if the point the desired camera fixates (on its optical axis at
    ``fixation_depth_m``) projects within ``exp.max_fixation_offset`` (normalised image
    coordinates) of the initial image centre. Without that, a 20 deg tilt at 1 m would push the
    scene 35 cm out of view.
    """
    fix = np.array([0.0, 0.0, fixation_depth_m, 1.0])
    for _ in range(100_000):
        t_dir = rng.normal(size=3)
        axis = rng.normal(size=3)
        t = t_dir / np.linalg.norm(t_dir) * rng.uniform(*exp.translation_m)
        angle = math.radians(rng.uniform(*exp.rotation_deg))
        out = np.eye(4)
        out[:3, :3] = so3_exp(axis / np.linalg.norm(axis) * angle)
        out[:3, 3] = t
        p0 = transform_inverse(out) @ fix
        if np.hypot(p0[0], p0[1]) / p0[2] <= exp.max_fixation_offset:
            return out
    raise ConfigError(
        "<experiment>", "experiment.params.max_fixation_offset",
        "no initial displacement keeps the scene in view: widen it",
    )


def view_fraction(
    reference: DepthFrame,
    goal_T_start: FloatArray,
    start_depth: np.ndarray | None = None,
    depth_range: tuple[float, float] = (0.0, math.inf),
) -> float:
    """Fraction of the desired map's valid pixels in view from the start pose c*_T_c0.

    Each valid pixel of Z* is back-projected to P* = Z* (x, y, 1) and moved into the start camera,
    P0 = (c*_T_c0)^-1 P*. It is in view when P0 projects inside the image with a depth within
    ``depth_range`` and, when the exact depth ``start_depth`` of the scene seen from the start is
    given, is not hidden there (depth within VISIBLE_TOLERANCE_M + 2 % of it).
    """
    intr = reference.intrinsics
    z = np.asarray(reference.depth, dtype=np.float64)
    valid = np.isfinite(z) & (z > 0)
    n = int(valid.sum())
    if n == 0:
        return 0.0
    x, y = intr.normalised_grid()
    pts = np.stack([x[valid] * z[valid], y[valid] * z[valid], z[valid]])
    start_T_goal = transform_inverse(goal_T_start)
    q = start_T_goal[:3, :3] @ pts + start_T_goal[:3, 3:4]
    lo, hi = depth_range
    ok = (q[2] >= max(lo, 1e-6)) & (q[2] <= hi)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.rint(intr.fx * q[0] / q[2] + intr.cx)
        v = np.rint(intr.fy * q[1] / q[2] + intr.cy)
    ok &= (u >= 0) & (u <= intr.width - 1) & (v >= 0) & (v <= intr.height - 1)
    if start_depth is not None and ok.any():
        seen = np.asarray(start_depth, dtype=np.float64)[v[ok].astype(int), u[ok].astype(int)]
        depth = q[2][ok]
        visible = np.abs(seen - depth) <= VISIBLE_TOLERANCE_M + 0.02 * depth
        ok[np.flatnonzero(ok)[~visible]] = False
    return float(ok.sum()) / n


def _depth_range(camera: Any) -> tuple[float, float]:
    """The camera's measuring range (simulated cameras' params), else everything in front."""
    params = getattr(camera, "params", None)
    lo, hi = getattr(params, "min_range", None), getattr(params, "max_range", None)
    if isinstance(lo, float) and isinstance(hi, float):
        return lo, hi
    return 0.0, math.inf


class SimSetup:
    """Desired view, reference depth map and start pose of the experiment on a simulated rig.

    Use in this order: :meth:`take_reference` (Z* at the desired pose), then :meth:`go_to_start`
    (the start is drawn then, since the paper range's view check needs Z*).
    """

    def __init__(self, rig: Rig, arm: Arm, camera: DepthCamera, exp: DenseServoParams) -> None:
        world = rig.resource(WORLD_RESOURCE)
        if world is None or not hasattr(arm, "teleport") or not isinstance(camera, GroundTruth):
            raise ConfigError(
                rig.context.source, "experiment",
                "this experiment needs a simulated arm and camera (on real hardware, drop the "
                "experiment section and give a reference: depthservo run RIG --reference PNG)",
            )
        self.source = rig.context.source
        self.world, self.arm, self.camera, self.exp = world, arm, camera, exp
        self.ground_truth: GroundTruth = camera
        self.scene = world.scene
        self.world_T_goal = np.asarray(self.scene.views["desired"], dtype=float)
        self.q_goal = camera_joints(arm, self.world_T_goal, np.asarray(arm.joint_state().position))
        self.rng = np.random.default_rng(exp.seed)
        #: Z* once taken
        self.reference: DepthFrame | None = None
        #: fraction of Z*'s valid pixels in view from the start (see :func:`view_fraction`)
        self.start_view_fraction = math.nan
        self._goal_T_start: FloatArray | None = None
        self._q_start: FloatArray | None = None

    @property
    def goal_T_start(self) -> FloatArray:
        """c*_T_c0 of the run (drawn on first use)."""
        if self._goal_T_start is None:
            given = self.exp.start
            start = explicit_start(given) if given is not None else self.draw_start(self.rng)
            self._goal_T_start = start
            self.start_view_fraction = self.view_fraction(start)
        return self._goal_T_start

    @property
    def q_start(self) -> FloatArray:
        if self._q_start is None:
            self._q_start = camera_joints(self.arm, self.world_T_goal @ self.goal_T_start, self.q_goal)
        return self._q_start

    def draw_start(self, rng: np.random.Generator) -> FloatArray:
        """c*_T_c0 drawn in ``exp.start_range`` (subclasses draw other ranges)."""
        if self.exp.start_range == "easy":
            return random_displacement(rng, self.exp, float(self.scene.options.camera_distance))
        if self.reference is None:  # the view check needs Z*
            self.take_reference()
        for _ in range(MAX_DRAWS):
            goal_T_start = paper_displacement(rng, self.exp)
            if self.view_fraction(goal_T_start) < self.exp.min_view_fraction:
                continue
            try:
                camera_joints(self.arm, self.world_T_goal @ goal_T_start, self.q_goal)
            except UnreachablePose:
                continue
            return goal_T_start
        raise ConfigError(
            self.source, "experiment.params.min_view_fraction",
            f"no start in the paper range keeps {self.exp.min_view_fraction:.0%} of the desired map in "
            f"view within {MAX_DRAWS} draws: lower it or narrow the ranges",
        )

    def view_fraction(self, goal_T_start: FloatArray) -> float:
        """Fraction of Z*'s valid pixels in view from c*_T_c0, from an exact rendering of the scene."""
        if self.reference is None:
            return math.nan
        cam: Any = self.camera
        render = self.world.render(cam.spec, self.world_T_goal @ goal_T_start, cam.hidden_bodies())
        return view_fraction(self.reference, goal_T_start, render.z, _depth_range(cam))

    def goal_T_camera(self) -> FloatArray:
        """c*_T_c from ground truth."""
        return transform_inverse(self.world_T_goal) @ self.ground_truth.true_pose().matrix

    def _period(self) -> float:
        return 1.0 / self.camera.rate_hz

    def take_reference(self) -> DepthFrame:
        place_arm(self.arm, self.world.clock, self.q_goal, self._period())
        self.reference = self.camera.read()
        return self.reference

    def go_to_start(self) -> None:
        place_arm(self.arm, self.world.clock, self.q_start, self._period())


#: The occlusion script (iterations, 0-based): the hand reaches for an object from ``approach`` to
#: ``grab`` (where the object is removed or put back), then withdraws until ``leave``.
#: (object, action, approach, grab, leave)
HAND_SCRIPT: tuple[tuple[str, str, int, int, int], ...] = (
    ("bear", "remove", 4, 14, 24),
    ("bear", "return", 30, 40, 50),
    ("ball", "remove", 56, 66, 76),
    ("ball", "return", 80, 90, 100),
    ("bear", "remove", 106, 116, 126),  # gone for good
)
#: Hand (forearm) half extents (m) and height of its axis above the table top (within the Kinect's
#: range from the desired view, 1 m above the table).
HAND_HALF_EXTENTS = (0.20, 0.045, 0.035)
HAND_HEIGHT_M = 0.16
#: Where the hand comes from: this far beyond the table's +y edge (out of the desired view).
HAND_START_Y_M = 0.80


def _chain(*events: SceneEvent) -> SceneEvent:
    def event() -> None:
        for e in events:
            e()
    return event


def occlusion_events(setup: SimSetup) -> dict[int, SceneEvent]:
    """Iteration -> scene change of the paper's second experiment (figure 8).

    "Someone entered the sensor field, removed an object and put it back several times ... at the
    end of the sequence the white bear has been completely removed": a forearm (a box) moves
    through the view from beyond the table's edge to an object, which is removed or put back when
    the hand is over it, and withdraws (:data:`HAND_SCRIPT`: the bear removed and returned, the
    ball removed and returned, the bear removed for good). Objects missing from the scene are
    skipped.
    """
    from depthservo.hal.kinematics import rot_z
    from depthservo.sim_backends.scenes.core import Box

    scene = setup.scene
    table = np.asarray(scene.info["table_center"], dtype=float)
    saved = {n: scene.objects[n] for n in {s[0] for s in HAND_SCRIPT} if n in scene.objects}
    home = table + np.array([0.0, HAND_START_Y_M, HAND_HEIGHT_M])
    events: dict[int, SceneEvent] = {}

    def hand_pose(tip: FloatArray) -> FloatArray:
        """The forearm along the line from ``home`` to its tip, tip at ``tip``."""
        d = tip - home
        yaw = math.atan2(d[1], d[0])
        out = np.eye(4)
        out[:3, :3] = rot_z(yaw)
        out[:3, 3] = tip - out[:3, 0] * HAND_HALF_EXTENTS[0]
        return out

    def move_hand(tip: FloatArray) -> SceneEvent:
        def event() -> None:
            if "hand" in scene.objects:
                scene.move_object("hand", hand_pose(tip))
            else:
                scene.add_object("hand", Box(HAND_HALF_EXTENTS), hand_pose(tip), "white_fabric")
        return event

    def hand_away() -> None:
        if "hand" in scene.objects:
            scene.remove_object("hand")

    def change(name: str, action: str) -> SceneEvent:
        def event() -> None:
            if action == "remove" and name in scene.objects:
                scene.remove_object(name)
            elif action == "return" and name not in scene.objects:
                obj = saved[name]
                scene.add_object(name, obj.parts, obj.world_T_object, obj.material)
        return event

    for name, action, approach, grab, leave in HAND_SCRIPT:
        if name not in saved:
            continue
        target = saved[name].world_T_object[:3, 3].copy()
        target[2] = table[2] + HAND_HEIGHT_M
        for it in range(approach, leave + 1):
            s = (it - approach) / (grab - approach) if it <= grab else (leave - it) / (leave - grab)
            events[it] = move_hand(home + s * (target - home))
        events[grab] = _chain(events[grab], change(name, action))
        events[leave] = _chain(events[leave], hand_away)
    return events
