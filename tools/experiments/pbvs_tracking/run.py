"""The seed-002 experiment: a sphere off the optical axis (static or moving), PBVS back onto it."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar, cast

from depthservo.controllers.base import CameraJointsView, LawOutput
from depthservo.controllers.controller import controller_params, controller_spec, role_devices
from depthservo.controllers.loop import StepRecord
from depthservo.controllers.pbvs import PbvsReference
from depthservo.hal.interfaces import DepthCamera, PanTilt
from depthservo.hal.rig import Rig, build_rig
from depthservo.tools.experiments.base import RunContext
from depthservo.tools.experiments.motion import move_pan_tilt_to
from depthservo.tools.experiments.pbvs_tracking import report
from depthservo.tools.experiments.pbvs_tracking.metrics import TrackingResult, TrackStep, summarise
from depthservo.tools.experiments.pbvs_tracking.params import PbvsTrackingParams
from depthservo.tools.experiments.pbvs_tracking.setup import (
    simulated_modules,
    true_offsets,
    with_moving_sphere,
)


@dataclass
class TrackRecorder:
    """Turns loop steps into :class:`TrackStep` rows (detection, joints, rates, ground truth)."""

    rig: Rig
    camera: DepthCamera
    steps: list[TrackStep] = field(default_factory=list)

    def __call__(self, record: StepRecord, out: LawOutput, measurement: Any) -> None:
        step = TrackStep(t=record.time_s, status=record.status, step_ms=record.law_ms)
        if isinstance(measurement, CameraJointsView):
            step.pan, step.tilt = (float(x) for x in measurement.q)
        if len(record.joint_velocity) == 2:
            step.pan_rate, step.tilt_rate = record.joint_velocity
        for key in ("u", "v", "X", "Y", "Z", "delta_pan", "delta_tilt"):
            if key in record.info:
                setattr(step, key, float(record.info[key]))
        truth = true_offsets(self.rig, self.camera)
        if truth is not None:
            step.true_delta_pan, step.true_delta_tilt = truth
        self.steps.append(step)


class PbvsTrackingExperiment:
    """Seed 002 (see the package doc)."""

    controller_types: ClassVar[tuple[str, ...]] = ("pbvs_tracking",)
    Params: ClassVar[type[PbvsTrackingParams]] = PbvsTrackingParams

    def __init__(
        self, params: PbvsTrackingParams | None = None, prepare: Callable[[Rig], None] | None = None
    ) -> None:
        self.params = params or PbvsTrackingParams()
        #: called with the built rig before it is activated (tests change the scene with it)
        self.prepare = prepare
        #: the simulated CAN modules of the last run (a CanPeerRunner), if the rig had them
        self.modules: Any = None

    def run(self, context: RunContext, plots: bool = True) -> TrackingResult:
        p, source = self.params, context.source
        config = context.config
        if p.moving:
            config = with_moving_sphere(config, p.moving_scene_options, source)
        spec = controller_spec(config, source)
        cparams = controller_params(spec, config, source)
        rig = build_rig(config, source=source)
        wall0 = time.perf_counter()
        try:
            if self.prepare is not None:
                self.prepare(rig)
            with simulated_modules(rig, p.simulated_modules, source) as self.modules:
                rig.activate()
                devices = role_devices(spec, config, rig.devices, source)
                task = spec.build(cparams, devices)
                unit, camera = cast(PanTilt, devices["pan_tilt"]), cast(DepthCamera, devices["camera"])
                # the loop runs on the commanded unit's clock: the rig's lockstep clock for a simulated
                # unit, wall time for a driver whose simulated modules pace the world in real time
                clock = unit.clock
                if p.start_position is not None:
                    move_pan_tilt_to(unit, clock, p.start_position)
                task.policy = task.policy.model_copy(update={
                    "time_budget_s": p.moving_duration_s if p.moving else p.duration_s,
                    "stop_on_convergence": not p.moving,
                })
                recorder = TrackRecorder(rig, camera)
                loop = task.loop(clock, observers=[recorder, *context.observers])
                t0 = clock.now()
                result = loop.run(PbvsReference(), stop=context.stop.is_set)
                sim_s = clock.now() - t0
                size = (camera.intrinsics.width, camera.intrinsics.height)
                camera_rate = float(camera.rate_hz)
        finally:
            rig.close()
        law_params = cparams.law
        tracking = summarise(
            recorder.steps, config.name, cparams.form, law_params.hold_band_rad, p.moving,
            result.reason.value, result.detail, sim_s, time.perf_counter() - wall0,
        )
        tracking.image_size = size
        tracking.camera_rate_hz = camera_rate
        if context.out is not None:
            report.write_outputs(tracking, context.out, plots=plots)
        return tracking
