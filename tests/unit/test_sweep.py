"""The sweep machinery (depthservo.tools.experiments.sweep): parallel seeded jobs and their figures."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from depthservo.hal.errors import DepthServoError
from depthservo.tools.experiments.sweep import SUMMARY_FIELDS, plot_basin, run_parallel, sweep_summary


def fake_run(seed: int) -> dict[str, Any]:
    """A run's summary as an experiment gives it: seed 2 is a false convergence, 3 cannot start."""
    if seed == 3:
        raise DepthServoError("start 3: out of reach")
    return {
        "converged": seed != 1, "success": seed in (0, 4), "reason": "converged" if seed != 1 else "stalled",
        "iterations": 100 + seed, "initial_translation_error_m": 0.1,
        "initial_rotation_error_deg": 10.0 + seed,
        "initial_rotation_max_component_deg": 8.0, "final_translation_error_m": 0.001 * (1 + seed),
        "final_rotation_error_deg": 0.1 * (1 + seed),
    }


def test_run_parallel_rows_by_seed_with_errors_as_failures() -> None:
    rows = run_parallel(fake_run, range(5), workers=2)
    assert [r["seed"] for r in rows] == [0, 1, 2, 3, 4]
    assert rows[3]["reason"] == "error" and "out of reach" in rows[3]["detail"] and not rows[3]["success"]
    assert [r["false_converged"] for r in rows] == [False, False, True, False, False]


def test_summary_has_exactly_the_issue_fields(tmp_path: Path) -> None:
    rows = [{**fake_run(s), "seed": s, "false_converged": s == 2} for s in (0, 1, 2, 4)]
    summary = sweep_summary(rows)
    assert list(summary) == [*SUMMARY_FIELDS, "rows"]
    assert summary["runs"] == 4 and summary["success_rate"] == 0.5 and summary["false_converged"] == 1
    assert summary["median_final_translation_mm"] == pytest.approx(2.5)  # 1, 2, 3, 5 mm
    assert summary["p95_final_rotation_deg"] == pytest.approx(0.47)  # numpy linear percentile
    assert summary["median_iterations"] == pytest.approx(101.5)
    assert plot_basin(tmp_path, rows, ((0.05, 0.15), (5.0, 22.0), "paper's range")).stat().st_size > 10_000


def test_each_start_watches_into_its_own_files() -> None:
    from depthservo.tools.experiments.watch import Watch

    assert not Watch().any and Watch(viewer=True).any
    watch = Watch(viewer_save=Path("runs/sweep.rrd"), record=Path("runs/bags"), record_format="tum")
    start = watch.for_start(7)
    assert start.viewer_save == Path("runs/sweep_seed7.rrd") and start.record == Path("runs/bags/seed_7")
    assert start.record_format == "tum" and not start.viewer
    assert Watch(viewer=True).for_start(3) == Watch(viewer=True)  # live: one viewer, nothing to rename
