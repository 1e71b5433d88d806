"""The seed-001 experiment: target view, large start error, two-phase servoing back."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any, ClassVar

from depthservo.controllers.dense_depth import DenseDepthLaw
from depthservo.controllers.loop import RunResult
from depthservo.controllers.two_phase import TwoPhaseLaw
from depthservo.hal.interfaces import Arm, DepthCamera
from depthservo.tools.experiments.base import RunContext
from depthservo.tools.experiments.dense_servo import report
from depthservo.tools.experiments.dense_servo.metrics import summarise
from depthservo.tools.experiments.dense_servo.run import DenseServoExperiment
from depthservo.tools.experiments.dense_servo.setup import SimSetup
from depthservo.tools.experiments.two_phase.metrics import TwoPhaseResult, phase_fields
from depthservo.tools.experiments.two_phase.params import TwoPhaseParams
from depthservo.tools.experiments.two_phase.setup import TwoPhaseSetup


class TwoPhaseExperiment(DenseServoExperiment):
    """Seed 001 (see the package doc). ``dense_only`` runs phase two alone from the same start."""

    controller_types: ClassVar[tuple[str, ...]] = ("two_phase",)
    Params: ClassVar[type[TwoPhaseParams]] = TwoPhaseParams
    params: TwoPhaseParams

    def __init__(self, params: TwoPhaseParams | None = None) -> None:
        super().__init__(params or TwoPhaseParams.model_validate({}))

    def make_setup(self, rig: Any, arm: Arm, camera: DepthCamera) -> SimSetup:
        return TwoPhaseSetup(rig, arm, camera, self.params)

    def adapt_law(self, law: Any) -> Any:
        if self.params.dense_only and isinstance(law, TwoPhaseLaw):
            return DenseDepthLaw(law.params.dense)
        return law

    def run(self, context: RunContext) -> TwoPhaseResult:
        result, _, _, wall = self.execute(context)
        return self.result(context, result, wall)

    def result(self, context: RunContext, result: RunResult, wall: float) -> TwoPhaseResult:
        base = summarise(result, self.params, wall)
        out = TwoPhaseResult(**asdict(base), **phase_fields(result, self.params.dense_only))  # type: ignore[arg-type]
        if context.out is not None:
            report.write_result(context.out, out.summary(), result)
            report.plot_convergence(context.out, result)
        return out
