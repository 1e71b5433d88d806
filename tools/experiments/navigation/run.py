"""The seed-004 experiment: KURT2 once around the corridor loop, every estimator watching the same
drive (see the package doc).

Lockstep, every 10 ms of simulated time: the driver commands the base from its true pose, the
world steps, the IMU samples and the odometry become prediction steps for every method, and each
new depth frame (5 Hz) is processed once (paper DVG, normals DVG, ICP) and offered to every method.
The first ``navigator.standstill_s`` seconds the robot stands still (the gyro bias is measured).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from typing import Any, ClassVar, Protocol

import numpy as np
from numpy.typing import NDArray

from depthservo.controllers.base import LawOutput, StepStatus
from depthservo.controllers.controller import controller_params, controller_spec, role_devices
from depthservo.controllers.loop import StepRecord
from depthservo.estimation.baselines import EncoderOdometry, Gyrodometry
from depthservo.estimation.depth_points import points_in_range, voxel_filter
from depthservo.estimation.paper_navigator import (
    FrameFeatures,
    FrameOutcome,
    FrameProcessor,
    HeadingSource,
    InputSync,
    MotionStep,
    NavigatorSettings,
    PaperNavigator,
)
from depthservo.hal.config import RigConfig
from depthservo.hal.errors import ConfigError
from depthservo.hal.interfaces import DepthCamera, GroundTruth, Imu, WheeledBase
from depthservo.hal.kinematics import make_transform
from depthservo.hal.rig import Rig, build_rig
from depthservo.hal.types import FloatArray
from depthservo.sim_backends.world import WORLD_RESOURCE
from depthservo.tools.experiments.base import RunContext
from depthservo.tools.experiments.navigation import report
from depthservo.tools.experiments.navigation.metrics import FrameRow, NavigationResult, summarise
from depthservo.tools.experiments.navigation.params import NavigationParams
from depthservo.tools.experiments.navigation.setup import RouteDriver, loop_route

log = logging.getLogger(__name__)
TICK_S = 0.01


class Method(Protocol):
    def predict(self, step: MotionStep) -> None: ...

    def on_frame(self, features: FrameFeatures, imu_heading: float) -> FrameOutcome: ...

    def pose(self) -> tuple[float, float, float]: ...


def _check_mount(config: RigConfig, camera: str, base: str, b_T_c: FloatArray, source: str) -> None:
    """The camera rides on the base; the navigator's ``camera_mount`` is what it believes of it (a
    different rig mount is a calibration error: allowed, but logged)."""
    mount = config.devices[camera].mount
    if mount is None or mount.parent != base:
        raise ConfigError(source, f"devices.{camera}.mount.parent", f"must be {base!r} (the base carries it)")
    if not np.allclose(mount.transform.matrix(), b_T_c, atol=1e-6):
        log.warning("the navigator's camera_mount differs from the rig's mount of %s", camera)


#: method -> where its paper navigator takes the heading from
_HEADING_SOURCES: dict[str, HeadingSource] = {"full": "vp", "no_dvg": "none", "normals_dvg": "normals"}


def make_methods(
    names: Sequence[str], settings: NavigatorSettings, b_T_c: FloatArray, inputs: InputSync
) -> dict[str, Method]:
    """The estimators of the run, created once the gyro bias is known."""
    bias = inputs.bias if inputs.bias is not None else np.zeros(3)
    sigma = inputs.bias_sigma
    out: dict[str, Method] = {}
    for name in names:
        if name == "encoders":
            out[name] = EncoderOdometry()
        elif name == "encoders_imu":
            out[name] = Gyrodometry(bias)
        elif name in _HEADING_SOURCES:
            out[name] = PaperNavigator(
                settings, b_T_c, _HEADING_SOURCES[name], icp=settings.use_icp, bias0=bias, bias_sigma0=sigma
            )
    return out


def nav_pose(b0_T_b: FloatArray) -> tuple[float, float, float]:
    return float(b0_T_b[0, 3]), float(b0_T_b[1, 3]), math.atan2(float(b0_T_b[1, 0]), float(b0_T_b[0, 0]))


class MapBuilder:
    """Depth points placed with an estimated trajectory (figure 6 a-c)."""

    def __init__(self, b_T_c: FloatArray, voxel: float, max_range: float = 4.0) -> None:
        self.b_T_c, self.voxel, self.max_range = b_T_c, voxel, max_range
        self.chunks: list[FloatArray] = []

    def add(self, depth: NDArray[np.float32], intrinsics: Any, pose: tuple[float, float, float]) -> None:
        pts = voxel_filter(points_in_range(depth, intrinsics, 0.5, self.max_range), self.voxel)
        w_T_c = make_transform((pose[0], pose[1], 0.0), (0.0, 0.0, pose[2])) @ self.b_T_c
        self.chunks.append(pts @ w_T_c[:3, :3].T + w_T_c[:3, 3])
        if len(self.chunks) > 50:
            self.chunks = [voxel_filter(np.vstack(self.chunks), self.voxel)]

    def points(self) -> FloatArray:
        return voxel_filter(np.vstack(self.chunks), self.voxel) if self.chunks else np.zeros((0, 3))


class NavigationExperiment:
    """Seed 004 (see the package doc)."""

    controller_types: ClassVar[tuple[str, ...]] = ("navigator",)
    Params: ClassVar[type[NavigationParams]] = NavigationParams

    def __init__(self, params: NavigationParams | None = None) -> None:
        self.params = params or NavigationParams()
        self.map_points: FloatArray | None = None

    def run(self, context: RunContext) -> NavigationResult:
        p, config, source = self.params, context.config, context.source
        spec = controller_spec(config, source)
        cparams = controller_params(spec, config, source)
        settings: NavigatorSettings = cparams.law
        settings = settings.model_copy(update={"vp": settings.vp.model_copy(update={"seed": p.seed})})
        names = config.controller.devices if config.controller is not None else {}
        base_name, cam_name = names.get("base", "base"), names.get("camera", "camera")
        b_T_c = cparams.camera_mount.matrix()
        b_R_imu = cparams.imu_mount.matrix()[:3, :3]
        _check_mount(config, cam_name, base_name, b_T_c, source)
        wall0 = time.perf_counter()
        rig = build_rig(config, source=source)
        try:
            devices = role_devices(spec, config, rig.devices, source)
            base, imu, camera = devices["base"], devices["imu"], devices["camera"]
            if not isinstance(base, GroundTruth) or rig.resource(WORLD_RESOURCE) is None:
                raise ConfigError(source, "simulation", "the navigation experiment drives a simulated base")
            # role_devices checked each device against the kind of its role
            assert isinstance(base, WheeledBase) and isinstance(imu, Imu) and isinstance(camera, DepthCamera)
            rig.activate()
            result = self._drive(rig, base, imu, camera, b_T_c, b_R_imu, settings, context)
        finally:
            rig.close()
        result.wall_time_s = time.perf_counter() - wall0
        result.realtime_factor = (
            result.sim_time_s / result.wall_time_s if result.wall_time_s > 0 else math.nan
        )
        if context.out is not None:
            report.write_outputs(result, context.out, self.map_points, plots=p.plots)
        return result

    def _drive(
        self,
        rig: Rig,
        base: WheeledBase,
        imu: Imu | None,
        camera: DepthCamera,
        b_T_c: FloatArray,
        b_R_imu: FloatArray | None,
        settings: NavigatorSettings,
        context: RunContext,
    ) -> NavigationResult:
        p = self.params
        clock = rig.clock
        truth_dev: Any = base
        w_T_b0 = truth_dev.true_pose().matrix.copy()
        scene = rig.resource(WORLD_RESOURCE).scene
        route = loop_route(scene.info["loop_corners"], w_T_b0[:2, 3])
        b0_T_w = np.linalg.inv(w_T_b0)
        route_nav = [(b0_T_w @ np.array([q[0], q[1], 0.0, 1.0]))[:2] for q in route]
        driver = RouteDriver(route_nav, p.speed_m_s, p.turn_rate_rad_s)
        inputs = InputSync(b_R_imu, settings.standstill_s)
        names = list(dict.fromkeys(p.methods))
        processor = FrameProcessor(
            b_T_c,
            settings,
            vp="full" in names,
            normals="normals_dvg" in names,
            icp=bool({"full", "no_dvg", "normals_dvg"} & set(names)) and settings.use_icp,
        )
        mapper = MapBuilder(b_T_c, p.map_voxel_m) if p.map else None
        map_method = next(
            (
                m
                for m in ("full", "normals_dvg", "no_dvg", "encoders_imu", "encoders")
                if m in names
            ),
            None,
        )
        methods: dict[str, Method] = {}
        rows: list[FrameRow] = []
        last_seq = -1
        t0 = clock.now()
        k = 0
        distance = 0.0
        prev_truth = (0.0, 0.0, 0.0)
        completed = False
        phase = "still"
        v = w = 0.0
        while True:
            k += 1
            t = t0 + k * TICK_S
            truth = nav_pose(b0_T_w @ truth_dev.true_pose().matrix)
            distance += math.hypot(truth[0] - prev_truth[0], truth[1] - prev_truth[1])
            prev_truth = truth
            if methods and (p.max_distance_m is None or distance < p.max_distance_m):
                v, w, phase = driver.command(*truth)
            elif methods:
                v, w, phase = 0.0, 0.0, "done"
                driver.done = True
            base.set_velocity(v, w)
            clock.sleep_until(t)
            inputs.add_odometry(base.odometry())
            steps = inputs.add_imu(imu.read()) if imu is not None else inputs.advance(t)
            if not methods and inputs.calibrated:
                methods = make_methods(names, settings, b_T_c, inputs)
                phase = "drive"
            for method in methods.values():
                for step in steps:
                    method.predict(step)
            frame = camera.read()
            if frame.sequence != last_seq:
                last_seq = frame.sequence
                features = processor.process(frame, inputs.take_motion())
                truth = nav_pose(b0_T_w @ truth_dev.true_pose().matrix)
                row = self._row(t - t0, distance, phase, truth, features, methods, inputs.imu_heading)
                rows.append(row)
                if mapper is not None and map_method in methods and len(rows) % p.map_every == 0:
                    mapper.add(frame.depth, frame.intrinsics, methods[map_method].pose())
                self._observe(context, len(rows) - 1, row, frame.valid_fraction, (v, w))
            if driver.done:
                completed = True
                break
            if context.stop.is_set() or t - t0 > p.max_time_s:
                break
        base.stop()
        counters = self._counters(methods)
        if mapper is not None:
            self.map_points = mapper.points()
        k_img = camera.intrinsics
        return summarise(
            rows,
            [m for m in names if m in methods],
            rig.config.name,
            counters,
            completed,
            clock.now() - t0,
            0.0,
            (k_img.width, k_img.height),
        )

    @staticmethod
    def _row(
        t: float,
        distance: float,
        phase: str,
        truth: tuple[float, float, float],
        f: FrameFeatures,
        methods: dict[str, Method],
        imu_heading: float,
    ) -> FrameRow:
        row = FrameRow(
            t=t,
            distance=distance,
            phase=phase,
            truth=truth,
            poses={},
            vp_status=f.vp.status.value if f.vp is not None else "none",
            vp_reason=f.vp.reason if f.vp is not None else "",
            vp_yaw_rel=f.vp.yaw_rel if f.vp is not None else math.nan,
            normals_status=f.normals.status.value if f.normals is not None else "none",
            imu_heading=imu_heading,
            vp_ms=f.vp.ms if f.vp is not None else math.nan,
            normals_ms=f.normals.ms if f.normals is not None else math.nan,
            icp_ms=f.icp_ms,
        )
        for name, method in methods.items():
            outcome = method.on_frame(f, imu_heading)
            if name == "full":
                row.vp_heading, row.vp_used, row.icp = (
                    outcome.heading_abs,
                    outcome.heading_status,
                    outcome.icp,
                )
            row.poses[name] = method.pose()
        return row

    @staticmethod
    def _counters(methods: dict[str, Method]) -> dict[str, int]:
        full = methods.get("full")
        if not isinstance(full, PaperNavigator):
            return {}
        c = full.counters
        return {
            "dvg_used": c.dvg_used,
            "dvg_gated": c.dvg_gated,
            "icp_accepted": c.icp_accepted,
            "icp_rejected": c.icp_rejected,
            "reference_changes": full.reference.changes,
        }

    @staticmethod
    def _observe(
        context: RunContext, i: int, row: FrameRow, valid: float, command: tuple[float, float]
    ) -> None:
        if not context.observers:
            return
        pose = row.poses.get("full")
        rec = StepRecord(
            iteration=i,
            time_s=row.t,
            status=row.vp_status,
            residual=math.nan,
            inlier_fraction=math.nan,
            valid_fraction=valid,
            error_norm=math.nan,
            twist=[],
            joint_velocity=list(command),
            info={"distance_m": row.distance},
        )
        if pose is not None:
            rec.translation_error_m = math.hypot(pose[0] - row.truth[0], pose[1] - row.truth[1])
            rec.rotation_error_deg = abs(
                math.degrees(math.atan2(math.sin(pose[2] - row.truth[2]), math.cos(pose[2] - row.truth[2])))
            )
        out = LawOutput(StepStatus.OK, info={"phase": row.phase, "distance_m": row.distance})
        for observer in context.observers:
            observer(rec, out, None)
