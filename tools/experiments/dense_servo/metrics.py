"""The figures of one seed-000 run (result.json)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from depthservo.controllers.loop import RunResult
from depthservo.controllers.task import StopReason
from depthservo.tools.experiments.dense_servo.params import DenseServoParams


@dataclass
class DenseServoResult:
    """How a run ended (``converged`` and ``reason`` from what the law could see) and, in
    simulation, whether it truly reached the goal (``success``, from ground truth): a run with
    ``converged`` and not ``success`` is a false convergence."""

    converged: bool
    reason: str
    detail: str
    success: bool
    iterations: int
    initial_translation_error_m: float
    initial_rotation_error_deg: float
    initial_rotation_max_component_deg: float
    initial_view_fraction: float
    final_translation_error_m: float
    final_rotation_error_deg: float
    final_residual_m: float
    final_inlier_fraction: float
    valid_pixel_fraction: float
    sim_time_s: float
    wall_time_s: float
    seed: int
    start_range: str
    occlusion: bool

    @property
    def false_converged(self) -> bool:
        return self.converged and not self.success

    @property
    def exit_code(self) -> int:
        return 0 if self.converged else 1

    def summary(self) -> dict[str, object]:
        return {**asdict(self), "false_converged": self.false_converged}

    def headline(self) -> str:
        verdict = "converged" if self.converged else f"NOT converged ({self.reason}: {self.detail})"
        truth = "" if math.isnan(self.final_translation_error_m) else (
            f"; ground truth {'success' if self.success else 'FAILURE'}"
        )
        return (
            f"{verdict} after {self.iterations} iterations, {self.sim_time_s:.2f} s simulated, "
            f"{self.wall_time_s:.1f} s wall{truth}\n"
            f"  initial error: {self.initial_translation_error_m * 1000:.1f} mm, "
            f"{self.initial_rotation_error_deg:.2f} deg\n"
            f"  final error:   {self.final_translation_error_m * 1000:.3f} mm, "
            f"{self.final_rotation_error_deg:.3f} deg (residual {self.final_residual_m * 1000:.2f} mm, "
            f"inliers {self.final_inlier_fraction:.2f})"
        )


def summarise(
    result: RunResult, params: DenseServoParams, wall_time_s: float, view_fraction: float = math.nan
) -> DenseServoResult:
    """The result of a run; ``view_fraction``: of Z*'s pixels in view from the start."""
    first, last = result.first, result.last
    nan = math.nan
    t_final = last.translation_error_m if last else nan
    r_final = last.rotation_error_deg if last else nan
    success = (
        math.isfinite(t_final)
        and t_final < params.success_translation_m
        and r_final < params.success_rotation_deg
    )
    return DenseServoResult(
        converged=result.reason == StopReason.CONVERGED,
        reason=result.reason.value,
        detail=result.detail,
        success=bool(success),
        iterations=result.iterations,
        initial_translation_error_m=first.translation_error_m if first else nan,
        initial_rotation_error_deg=first.rotation_error_deg if first else nan,
        initial_rotation_max_component_deg=(
            max(abs(c) for c in first.rotation_error_thetau_deg)
            if first and first.rotation_error_thetau_deg else nan
        ),
        initial_view_fraction=view_fraction,
        final_translation_error_m=t_final,
        final_rotation_error_deg=r_final,
        final_residual_m=last.residual if last else nan,
        final_inlier_fraction=last.inlier_fraction if last else nan,
        valid_pixel_fraction=last.valid_fraction if last else nan,
        sim_time_s=result.sim_time_s,
        wall_time_s=wall_time_s,
        seed=params.seed,
        start_range="explicit" if params.start is not None else params.start_range,
        occlusion=params.occlusion,
    )
