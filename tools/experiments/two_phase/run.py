"""The seed-001 experiment: target view, large start error (the target sometimes out of view),
search, targeted and dense modes back to it -- on the simulated arm directly, or through the WAM's
CAN protocol (``wam.pantilt_composite`` against simulated pucks and PowerCube modules)."""

from __future__ import annotations

import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path
from typing import Any, ClassVar, cast

from depthservo.controllers.controller import controller_params, controller_spec, role_devices
from depthservo.controllers.dense_depth import DenseDepthLaw
from depthservo.controllers.loop import RunResult
from depthservo.controllers.search import SearchLaw
from depthservo.controllers.specs import dense_policy
from depthservo.controllers.two_phase import FrameLaw, TwoPhaseLaw
from depthservo.hal.config import RigConfig
from depthservo.hal.errors import ConfigError
from depthservo.hal.interfaces import Arm, DepthCamera
from depthservo.hal.rig import Rig, build_rig
from depthservo.tools.experiments.base import RunContext
from depthservo.tools.experiments.dense_servo import report as dense_report
from depthservo.tools.experiments.dense_servo.metrics import summarise
from depthservo.tools.experiments.two_phase import report, sweep
from depthservo.tools.experiments.two_phase.metrics import TwoPhaseResult, phase_fields
from depthservo.tools.experiments.two_phase.params import SimulatedArm, TwoPhaseParams
from depthservo.tools.experiments.two_phase.setup import TwoPhaseSetup

Row = dict[str, Any]


def two_phase_law(law: Any) -> TwoPhaseLaw | None:
    """The two-phase law inside a controller's law (bare or wrapped by the search mode)."""
    inner = law.inner if isinstance(law, SearchLaw) else law
    return inner if isinstance(inner, TwoPhaseLaw) else None


@contextmanager
def simulated_arm(rig: Rig, sim: SimulatedArm | None) -> Iterator[Arm | None]:
    """The simulated arm the peers move (for the set-up's teleports), with its peers served while
    the block runs; None (nothing served) on a rig without ``simulated_arm``."""
    if sim is None:
        yield None
        return
    from depthservo.sim_backends.peers.serving import serve_wam_pantilt

    with serve_wam_pantilt(
        rig, sim.serve, sim.interface, sim.channel, sim.pan_tilt_ids,
        heartbeat_timeout_s=sim.heartbeat_timeout_s, watchdog_timeout_s=sim.watchdog_timeout_s,
        substep_s=sim.substep_s, key="experiment.params.simulated_arm",
    ):
        yield cast(Arm, rig[sim.serve])


class TwoPhaseExperiment:
    """Seed 001 (see the package doc). ``dense_only`` runs phase two alone from the same start."""

    controller_types: ClassVar[tuple[str, ...]] = ("two_phase",)
    Params: ClassVar[type[TwoPhaseParams]] = TwoPhaseParams

    def __init__(self, params: TwoPhaseParams | None = None) -> None:
        self.params = params or TwoPhaseParams.model_validate({})
        #: the set-up of the last run (target view, start), kept for callers that compare runs
        self.setup: TwoPhaseSetup | None = None
        self._phase1 = "image"
        self._switch_threshold: float | None = None

    def start_box(self) -> tuple[tuple[float, float], tuple[float, float], str]:
        """The start range of a sweep's basin figure: |t| (m) and the rotation angle (deg)."""
        p = self.params
        (t0, t1), (r0, r1) = p.translation_m, p.rotation_deg
        label = f"start range: {t0 * 100:g}-{t1 * 100:g} cm, {r0:g}-{r1:g} deg"
        return p.translation_m, p.rotation_deg, label

    def sweep_plan(self, config: RigConfig, source: str) -> dict[str, RigConfig]:
        """``depthservo sweep``: the layouts x two-phase (per switch threshold) / dense alone."""
        return sweep.sweep_variants(config, source)

    def sweep_report(self, variants: Mapping[str, Sequence[Row]]) -> dict[str, Any]:
        return sweep.sweep_report(variants)

    def plot_sweep(self, out: Path, report: Mapping[str, Any], variants: Mapping[str, Sequence[Row]],
                   box: Any, title: str) -> list[Path]:
        return sweep.plot_sweep(out, report, variants, box, title)

    def adapt_law(self, law: Any) -> Any:
        """The law the run uses: the controller's, or its phase two alone (``dense_only``)."""
        tp = two_phase_law(law)
        if tp is not None:
            self._phase1 = tp.params.phase1
            self._switch_threshold = tp.params.switch_threshold
        if self.params.dense_only and tp is not None:
            return FrameLaw(DenseDepthLaw(tp.params.dense))
        return law

    def execute(self, context: RunContext) -> tuple[RunResult, float]:
        """Build the rig (serving the simulated peers of a CAN rig), set up, servo; the run and its
        wall time. The set-up moves the simulated arm (the peers' body on a CAN rig); the
        controller commands its own ``arm`` device (the driver on a CAN rig)."""
        config, source = context.config, context.source
        if self.params.occlusion:
            raise ConfigError(
                source, "experiment.params.occlusion", "the two-phase experiment has no occlusion script"
            )
        spec = controller_spec(config, source)
        cparams = controller_params(spec, config, source)
        wall0 = time.perf_counter()
        rig = build_rig(config, source=source)
        try:
            with simulated_arm(rig, self.params.simulated_arm) as body:
                rig.activate()
                devices = role_devices(spec, config, rig.devices, source)
                task = spec.build(cparams, devices)
                task.law = self.adapt_law(task.law)
                if self.params.dense_only:  # the dense law alone gets the dense controller's budget
                    own = dense_policy()  # (or the rig's, when it asks for fewer iterations)
                    task.policy = task.policy.model_copy(update={
                        "max_iterations": min(own.max_iterations, task.policy.max_iterations),
                        "time_budget_s": own.time_budget_s,
                    })
                arm, camera = cast(Arm, devices["arm"]), cast(DepthCamera, devices["camera"])
                self.setup = setup = TwoPhaseSetup(rig, body or arm, camera, self.params)
                reference = setup.take_reference()
                setup.go_to_start()
                loop = task.loop(rig.clock, pose_error=setup.goal_T_camera, observers=list(context.observers))
                result = loop.run(reference, stop=context.stop.is_set)
        finally:
            rig.close()
        return result, time.perf_counter() - wall0

    def run(self, context: RunContext) -> TwoPhaseResult:
        result, wall = self.execute(context)
        return self.result(context, result, wall)

    def result(self, context: RunContext, result: RunResult, wall: float) -> TwoPhaseResult:
        base = summarise(result, self.params, wall)
        setup = self.setup
        out = TwoPhaseResult(
            **asdict(base),
            **phase_fields(result, self.params.dense_only),  # type: ignore[arg-type]
            phase1=self._phase1,
            switch_threshold=self._switch_threshold,
            layout=str(setup.scene.info.get("layout", setup.scene.name)) if setup else "",
            target_in_view_at_start=setup.start_in_view if setup else True,
            protocol_path=self.params.simulated_arm is not None,
        )
        if context.out is not None:
            dense_report.write_result(context.out, out.summary(), result)
            dense_report.plot_convergence(context.out, result)
            report.plot_phase_timeline(context.out, result, self.params.dense_only)
        return out
