"""Seed 001 (Hojaij 2013) in simulation: search mode, targeted mode, dense finish, in lockstep.

WAM 4-DoF + wrist pan-tilt (one 6-DoF arm) with an eye-in-hand Kinect over the textured grasp
scene, 160x120 with the Kinect noise model (the figures of the README are at 320x240, from
30-60 cm / 20-45 deg: ``depthservo sweep``). At 160x120 the scene gives a few dozen salient SIFT
matches, so the tests ask for 6 consistent ones (``law.min_inliers``) and start 10-15 cm /
30-40 deg away: far enough for the target to be out of view, near enough for the small images.

Honest comparison (issue 12): the dense app's one-level law alone moves away from the goal from
some starts on this scene, while the coarse-to-fine dense law (three pyramid levels, the tuned
default and phase two here) gets nearer from the same start; the dense-alone test checks both.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from depthservo.controllers.dense_depth_pyramid import CoarseToFine
from depthservo.controllers.specs import tuned_dense_params
from depthservo.hal.config import RigConfig, parse_rig
from depthservo.tools.experiments.base import RunContext
from depthservo.tools.experiments.two_phase.metrics import TwoPhaseResult, phase_of
from depthservo.tools.experiments.two_phase.params import TwoPhaseParams
from depthservo.tools.experiments.two_phase.run import TwoPhaseExperiment
from tests.cli import run_cli

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "wam_kinect_two_phase.yaml"
T_TOL_M = 0.003
R_TOL_DEG = 0.4
SMALL = {"translation_m": [0.10, 0.15], "rotation_deg": [30.0, 40.0]}


def rig_config(
    seed: int, law: dict[str, Any] | None = None, search: dict[str, Any] | None = None,
    options: dict[str, Any] | None = None, max_iterations: int | None = None, **experiment: Any,
) -> RigConfig:
    data = yaml.safe_load(CONFIG.read_text())
    data["simulation"]["seed"] = seed
    data["simulation"]["options"].update(options or {})
    data["experiment"]["params"].update(seed=seed, **{**SMALL, **experiment})
    data["devices"]["camera"]["params"].update(width=160, height=120)
    params = data["controller"]["params"]
    params["law"].update(min_inliers=6, **(law or {}))
    params["search"].update(search or {})
    if max_iterations is not None:
        params["policy"] = {**(params.get("policy") or {}), "max_iterations": max_iterations}
    return parse_rig(data, str(CONFIG))


def run(config: RigConfig, out: Path | None) -> TwoPhaseResult:
    assert config.experiment is not None
    exp = TwoPhaseExperiment(TwoPhaseParams.model_validate(config.experiment.params))
    return exp.run(RunContext(config, "<test>", out))


def test_out_of_view_start_searches_then_targets_then_converges(tmp_path: Path) -> None:
    summary = run(rig_config(1, out_of_view_every=1), tmp_path)
    assert not summary.target_in_view_at_start  # nothing textured in the first image
    assert summary.initial_rotation_error_deg >= 30.0
    assert summary.converged and summary.success, summary
    assert summary.final_translation_error_m < T_TOL_M and summary.final_rotation_error_deg < R_TOL_DEG
    assert summary.search_iterations > 30 and summary.search_time_s > 1.0
    assert summary.targeted_iterations > 10 and summary.dense_iterations > 10
    steps = json.loads((tmp_path / "steps.json").read_text())
    statuses = [s["status"] for s in steps]
    assert statuses[0] == "no_features" and "searching" in statuses
    # search mode, then the targeted mode as soon as matches appear (the scan stops at once; at
    # the image border they may drop below 6 again for a while), then phase two
    first_search = statuses.index("searching")
    first_target = next(i for i, s in enumerate(steps) if s["status"] == "ok")
    assert first_search < first_target and steps[first_target]["info"]["inliers"] >= 6
    assert steps[first_target - 1]["status"] == "searching"
    last_search = max(i for i, s in enumerate(statuses) if s == "searching")
    assert summary.phase_switch_iteration is not None and summary.phase_switch_iteration > last_search
    assert all("salient_matches" in s["info"] for s in steps)  # per iteration, in every phase
    assert steps[-1]["info"]["phase_dense"] == 1 and statuses[-1] == "ok"
    written = json.loads((tmp_path / "result.json").read_text())
    for key in ("phase_switch_iteration", "search_iterations", "targeted_iterations", "dense_iterations",
                "search_time_s", "target_in_view_at_start", "converged", "success", "reason"):
        assert key in written
    assert (tmp_path / "phase_timeline.png").stat().st_size > 10_000


def test_no_features_at_all_ends_with_search_exhausted() -> None:
    """A bare table: no salient match anywhere, so the raster runs out of its 2 s budget."""
    config = rig_config(0, options={"layout": "plain", "objects": 0}, search={"budget_s": 2.0},
                        out_of_view_every=1)
    summary = run(config, None)
    assert summary.reason == "search_exhausted" and not summary.converged, summary
    assert summary.phase_switch_iteration is None and summary.dense_iterations == 0
    assert summary.targeted_iterations == 0
    assert 2.0 <= summary.search_time_s < 2.5
    assert summary.searches == 1


@pytest.mark.parametrize("phase1", ["image", "pose"])
def test_in_view_start_converges_with_either_phase_one(phase1: str) -> None:
    summary = run(rig_config(2, law={"phase1": phase1}, out_of_view_every=0), None)
    assert summary.target_in_view_at_start and summary.phase1 == phase1
    assert summary.converged and summary.success, summary
    assert summary.search_iterations == 0 and summary.switch_count == 1
    assert summary.switch_translation_error_m is not None and summary.switch_translation_error_m < 0.05


def test_dense_alone_fails_honestly_from_an_out_of_view_start() -> None:
    summary = run(rig_config(1, out_of_view_every=1, dense_only=True), None)
    assert summary.mode == "dense_only" and summary.phase_switch_iteration is None
    assert not summary.success and not summary.converged, summary  # no false convergence
    assert summary.reason in ("stalled", "diverged", "target_lost", "max_iterations"), summary


def test_phases_of_records() -> None:
    from depthservo.controllers.loop import StepRecord

    def rec(status: str, dense: float) -> StepRecord:
        return StepRecord(0, 0.0, status, np.nan, np.nan, np.nan, np.nan, [], [], info={"phase_dense": dense})

    assert phase_of(rec("no_features", 0.0)) == "search"
    assert phase_of(rec("searching", 0.0)) == "search"
    assert phase_of(rec("ok", 0.0)) == "targeted"
    assert phase_of(rec("ok", 1.0)) == "dense"
    assert phase_of(rec("ok", 0.0), dense_only=True) == "dense"


def test_dense_alone_from_the_same_start() -> None:
    """Issue 12's honest comparison, from an in-view 20-30 cm / 20-30 deg start (seed 2, 206 mm,
    21.9 deg): in 40 iterations the one-level dense law moves away (to ~0.31 m), the coarse-to-fine
    one (the default, phase two here) gets nearer (~0.08 m)."""
    start = {"out_of_view_every": 0, "translation_m": (0.2, 0.3), "rotation_deg": (20.0, 30.0)}
    one_level = tuned_dense_params().model_copy(update={"coarse_to_fine": CoarseToFine()})
    law = {"dense": one_level.model_dump(mode="json")}
    summary = run(rig_config(2, max_iterations=40, dense_only=True, law=law, **start), None)
    assert not summary.converged and not summary.success
    assert summary.phase_switch_iteration is None and summary.iterations == 40
    assert summary.final_translation_error_m > summary.initial_translation_error_m + 0.05, summary
    pyramid = run(rig_config(2, max_iterations=40, dense_only=True, **start), None)  # the default dense law
    assert pyramid.final_translation_error_m < 0.5 * pyramid.initial_translation_error_m, pyramid


def test_run_command_writes_result_and_exit_code(tmp_path: Path) -> None:
    proc = run_cli("run", str(CONFIG), "--out", str(tmp_path), "--resolution", "80x60",
                   "--max-iterations", "3", "--law-phase1", "pose", "--law-switch-threshold", "0.02",
                   "--quiet")
    assert proc.returncode == 1, proc.stderr  # three iterations cannot converge
    result = json.loads((tmp_path / "result.json").read_text())
    assert result["iterations"] == 3 and result["converged"] is False
    assert result["reason"] == "max_iterations" and result["phase1"] == "pose"
    assert result["phase_switch_iteration"] is None  # still in phase one


def test_bench_two_phase_prints_its_figures() -> None:
    proc = run_cli("bench", "two-phase", "--quick", "--json")
    assert proc.returncode == 0, proc.stderr
    figures = json.loads(proc.stdout.strip().splitlines()[-1])
    for key in ("phase1_ms_640x480", "phase1_ms_320x240", "phase1_cpu_ms_640x480", "phase1_orb_ms_320x240",
                "phase1_pose_ms_320x240", "load_average"):
        assert figures[key] > 0, key
    assert figures["inliers_320x240"] >= 30  # the step really matched the two views
