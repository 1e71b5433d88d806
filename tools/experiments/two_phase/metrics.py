"""The figures of one seed-001 run: the dense experiment's, plus the phases (search, targeted, dense)."""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass

from depthservo.controllers.base import StepStatus
from depthservo.controllers.loop import RunResult, StepRecord
from depthservo.tools.experiments.dense_servo.metrics import DenseServoResult

#: Phase-one statuses of the search mode: too few salient matches (waiting ``start_after_s``),
#: scanning, or out of search time.
SEARCH_STATUSES = frozenset(
    {StepStatus.NO_FEATURES.value, StepStatus.SEARCHING.value, StepStatus.SEARCH_EXHAUSTED.value}
)


def phase_of(record: StepRecord, dense_only: bool = False) -> str:
    """"search" (phase one without salient matches), "targeted" (phase one with) or "dense"
    (phase two) for one step."""
    if dense_only or record.info.get("phase_dense", 0.0) >= 0.5:
        return "dense"
    if record.status in SEARCH_STATUSES:
        return "search"
    return "targeted"


@dataclass
class TwoPhaseResult(DenseServoResult):
    mode: str = "two_phase"
    phase1: str = "image"
    switch_threshold: float | None = None
    layout: str = ""
    target_in_view_at_start: bool = True
    phase_switch_iteration: int | None = None
    switch_count: int = 0
    switch_translation_error_m: float | None = None
    switch_rotation_error_deg: float | None = None
    search_iterations: int = 0
    targeted_iterations: int = 0
    dense_iterations: int = 0
    searches: int = 0
    search_time_s: float = 0.0
    protocol_path: bool = False

    def summary(self) -> dict[str, object]:
        return asdict(self)

    def headline(self) -> str:
        phases = (
            f"\n  phases: {self.search_iterations} search ({self.search_time_s:.1f} s), "
            f"{self.targeted_iterations} targeted, {self.dense_iterations} dense iterations; "
            f"switch to phase two at iteration {self.phase_switch_iteration}"
        )
        return super().headline() + ("" if self.mode == "dense_only" else phases)


def phase_fields(result: RunResult, dense_only: bool) -> dict[str, object]:
    """Per-phase iteration counts and search time, the first phase-two step and the error there."""
    recs = result.records
    phases = [phase_of(r, dense_only) for r in recs]
    first_dense = None if dense_only else next((i for i, p in enumerate(phases) if p == "dense"), None)
    at = recs[first_dense] if first_dense is not None else None
    dense_flags = [p == "dense" for p in phases]
    times = [r.time_s for r in recs]
    dt = [b - a for a, b in itertools.pairwise(times)] + [0.0]
    return {
        "mode": "dense_only" if dense_only else "two_phase",
        "phase_switch_iteration": first_dense,
        "switch_count": 0 if dense_only else sum(1 for a, b in itertools.pairwise(dense_flags) if a != b),
        "switch_translation_error_m": at.translation_error_m if at else None,
        "switch_rotation_error_deg": at.rotation_error_deg if at else None,
        "search_iterations": phases.count("search"),
        "targeted_iterations": phases.count("targeted"),
        "dense_iterations": phases.count("dense"),
        "searches": sum(1 for a, b in itertools.pairwise(["", *phases]) if b == "search" and a != "search"),
        "search_time_s": float(sum(d for d, p in zip(dt, phases, strict=True) if p == "search")),
    }
