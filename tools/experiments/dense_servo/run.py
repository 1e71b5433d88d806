"""The seed-000 experiment: take Z* at the desired pose, start 5-15 cm / 5-22 deg away, servo back."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, ClassVar, cast

import numpy as np

from depthservo.controllers.base import LawOutput
from depthservo.controllers.controller import controller_params, controller_spec, role_devices
from depthservo.controllers.loop import RunResult, StepRecord
from depthservo.hal.interfaces import Arm, DepthCamera
from depthservo.hal.rig import build_rig
from depthservo.hal.types import DepthFrame
from depthservo.tools.experiments.base import RunContext
from depthservo.tools.experiments.dense_servo import report
from depthservo.tools.experiments.dense_servo.metrics import DenseServoResult, summarise
from depthservo.tools.experiments.dense_servo.params import DenseServoParams
from depthservo.tools.experiments.dense_servo.setup import SceneEvent, SimSetup, occlusion_events

#: Iterations (1-based, as the paper's figure 8 numbers its frames) whose images the occlusion
#: experiment writes, besides the last one.
FIGURE8_ITERATIONS = (1, 15, 69)


@dataclass
class ImageCapture:
    """Keeps the first and last depth maps and Tukey weight images of a run (for the figures),
    and those of the iterations in ``keep`` (1-based: the occlusion experiment's figure 8)."""

    keep: tuple[int, ...] = ()
    first: dict[str, Any] = field(default_factory=dict)
    last: dict[str, Any] = field(default_factory=dict)
    kept: dict[int, dict[str, Any]] = field(default_factory=dict)

    def __call__(self, record: StepRecord, out: LawOutput, measurement: Any) -> None:
        if not isinstance(measurement, DepthFrame):
            return
        images = {"depth": measurement.depth, "weights": out.info.get("weights")}
        if record.iteration == 0:
            self.first = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in images.items()}
        if record.iteration + 1 in self.keep:
            self.kept[record.iteration + 1] = images
        self.last = images


@dataclass
class SceneScript:
    """Runs the scene events of the experiment at their iterations."""

    events: dict[int, SceneEvent]

    def __call__(self, record: StepRecord, out: LawOutput, measurement: Any) -> None:
        event = self.events.get(record.iteration)
        if event is not None:
            event()


class DenseServoExperiment:
    """Seed 000 (see the package doc)."""

    controller_types: ClassVar[tuple[str, ...]] = ("dense_depth",)
    Params: ClassVar[type[DenseServoParams]] = DenseServoParams

    def __init__(self, params: DenseServoParams | None = None) -> None:
        self.params = params or DenseServoParams.model_validate({})
        #: Z* of the current run, once taken (observers may read it)
        self.reference: DepthFrame | None = None
        #: fraction of Z*'s valid pixels in view from the start of the current run
        self.start_view_fraction = float("nan")

    def start_box(self) -> tuple[tuple[float, float], tuple[float, float], str]:
        """The start range drawn in a sweep's basin figure: |t| (m), rotation (deg), its label."""
        p = self.params
        (t0, t1), (r0, r1) = p.translation_m, p.rotation_deg
        label = f"paper's range: {t0 * 100:g}-{t1 * 100:g} cm, {r0:g}-{r1:g} deg"
        return p.translation_m, p.rotation_deg, label

    def make_setup(self, rig: Any, arm: Arm, camera: DepthCamera) -> SimSetup:
        return SimSetup(rig, arm, camera, self.params)

    def adapt_law(self, law: Any) -> Any:
        """The law the experiment runs (subclasses swap it, e.g. for a comparison)."""
        return law

    def execute(self, context: RunContext) -> tuple[RunResult, ImageCapture, DepthFrame, float]:
        """Build the rig, set up, servo; returns the run, the images, Z* and the wall time."""
        config, source = context.config, context.source
        spec = controller_spec(config, source)
        cparams = controller_params(spec, config, source)
        wall0 = time.perf_counter()
        with build_rig(config, source=source) as rig:
            devices = role_devices(spec, config, rig.devices, source)
            task = spec.build(cparams, devices)
            task.law = self.adapt_law(task.law)
            # role_devices checked the kinds
            arm, camera = cast(Arm, devices["arm"]), cast(DepthCamera, devices["camera"])
            setup = self.make_setup(rig, arm, camera)
            reference = self.reference = setup.take_reference()
            setup.go_to_start()
            self.start_view_fraction = setup.start_view_fraction
            events = occlusion_events(setup) if self.params.occlusion else {}
            capture = ImageCapture(keep=FIGURE8_ITERATIONS if self.params.occlusion else ())
            if events:
                last_event = max(events)
                task.policy = task.policy.model_copy(
                    update={"min_iterations": max(task.policy.min_iterations,
                                                  last_event + task.policy.settle_steps)}
                )
            loop = task.loop(
                rig.clock, pose_error=setup.goal_T_camera,
                observers=[SceneScript(events), capture, *context.observers],
            )
            result = loop.run(reference, stop=context.stop.is_set)
        return result, capture, reference, time.perf_counter() - wall0

    def run(self, context: RunContext) -> DenseServoResult:
        result, capture, reference, wall = self.execute(context)
        summary = summarise(result, self.params, wall, self.start_view_fraction)
        if context.out is not None:
            report.write_result(context.out, summary.summary(), result)
            report.plot_convergence(context.out, result)
            if capture.first:
                report.plot_depth_maps(
                    context.out, reference.depth, capture.first["depth"], capture.last["depth"],
                    capture.first.get("weights"), capture.last.get("weights"),
                )
            if capture.kept:
                frames = {**capture.kept, result.iterations: capture.last}
                report.write_figure8(context.out, reference.depth, frames)
        return summary
