"""The seed-001 experiment: target view, large start error (the target sometimes out of view),
search, targeted and dense modes back to it."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any, ClassVar

from depthservo.controllers.dense_depth import DenseDepthLaw
from depthservo.controllers.loop import RunResult
from depthservo.controllers.search import SearchLaw
from depthservo.controllers.two_phase import FrameLaw, TwoPhaseLaw
from depthservo.hal.interfaces import Arm, DepthCamera
from depthservo.tools.experiments.base import RunContext
from depthservo.tools.experiments.dense_servo import report as dense_report
from depthservo.tools.experiments.dense_servo.metrics import summarise
from depthservo.tools.experiments.dense_servo.run import DenseServoExperiment
from depthservo.tools.experiments.dense_servo.setup import SimSetup
from depthservo.tools.experiments.two_phase import report
from depthservo.tools.experiments.two_phase.metrics import TwoPhaseResult, phase_fields
from depthservo.tools.experiments.two_phase.params import TwoPhaseParams
from depthservo.tools.experiments.two_phase.setup import TwoPhaseSetup


def two_phase_law(law: Any) -> TwoPhaseLaw | None:
    """The two-phase law inside a controller's law (bare or wrapped by the search mode)."""
    inner = law.inner if isinstance(law, SearchLaw) else law
    return inner if isinstance(inner, TwoPhaseLaw) else None


class TwoPhaseExperiment(DenseServoExperiment):
    """Seed 001 (see the package doc). ``dense_only`` runs phase two alone from the same start."""

    controller_types: ClassVar[tuple[str, ...]] = ("two_phase",)
    Params: ClassVar[type[TwoPhaseParams]] = TwoPhaseParams
    params: TwoPhaseParams

    def __init__(self, params: TwoPhaseParams | None = None) -> None:
        super().__init__(params or TwoPhaseParams())
        #: the set-up of the last run (target view, start), kept for callers that compare runs
        self.setup: TwoPhaseSetup | None = None
        self._phase1 = "image"

    def make_setup(self, rig: Any, arm: Arm, camera: DepthCamera) -> SimSetup:
        self.setup = TwoPhaseSetup(rig, arm, camera, self.params)
        return self.setup

    def adapt_law(self, law: Any) -> Any:
        tp = two_phase_law(law)
        if tp is not None:
            self._phase1 = tp.params.phase1
        if self.params.dense_only and tp is not None:
            return FrameLaw(DenseDepthLaw(tp.params.dense))
        return law

    def run(self, context: RunContext) -> TwoPhaseResult:
        result, _, _, wall = self.execute(context)
        return self.result(context, result, wall)

    def result(self, context: RunContext, result: RunResult, wall: float) -> TwoPhaseResult:
        base = summarise(result, self.params, wall)
        setup = self.setup
        out = TwoPhaseResult(
            **asdict(base),
            **phase_fields(result, self.params.dense_only),  # type: ignore[arg-type]
            phase1=self._phase1,
            layout=str(setup.scene.info.get("layout", setup.scene.name)) if setup else "",
            target_in_view_at_start=setup.start_in_view if setup else True,
        )
        if context.out is not None:
            dense_report.write_result(context.out, out.summary(), result)
            dense_report.plot_convergence(context.out, result)
            report.plot_phase_timeline(context.out, result, self.params.dense_only)
        return out
