"""Seed 001 (Hojaij 2013) in simulation: the two-phase controller from a large initial error.

WAM 4-DoF + wrist pan-tilt (one 6-DoF arm) with an eye-in-hand Kinect over the textured grasp
scene, 160x120 with the Kinect noise model. From a 20-30 cm / 20-30 deg start, the feature phase
brings the camera within the switch thresholds, the dense phase finishes below 3 mm / 0.4 deg.

Honest comparison: with the dense app's tuned one-level law (interaction matrix at the mean map,
adaptive gain, Tukey scale floor) the dense law alone converged from most such starts on this
scene (seeds 1-9 of the default ranges at 160x120); seed 0 (245 mm, 28.5 deg) is one where it
moves away from the goal, which the second test checks. Since issue 12 the tuned dense law is
coarse-to-fine (three pyramid levels) and converges alone from seed 0 too (94 iterations, 0.4 mm):
the second test keeps the one-level law for the comparison and checks both.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import yaml

from depthservo.controllers.dense_depth_pyramid import CoarseToFine
from depthservo.controllers.specs import TwoPhaseController, tuned_dense_params
from depthservo.hal.config import RigConfig, parse_rig
from depthservo.tools.experiments.base import RunContext
from depthservo.tools.experiments.two_phase.params import TwoPhaseParams
from depthservo.tools.experiments.two_phase.run import TwoPhaseExperiment
from tests.cli import run_cli

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "wam_kinect_two_phase.yaml"
T_TOL_M = 0.003
R_TOL_DEG = 0.4


def rig_config(
    seed: int, max_iterations: int | None = None, law: dict[str, Any] | None = None, **experiment: Any
) -> RigConfig:
    data = yaml.safe_load(CONFIG.read_text())
    data["simulation"]["seed"] = seed
    data["experiment"]["params"].update(seed=seed, **experiment)
    data["devices"]["camera"]["params"].update(width=160, height=120)
    if max_iterations is not None:
        data["controller"]["params"] = {"policy": {"max_iterations": max_iterations}}
    if law is not None:
        data["controller"]["params"] = {**(data["controller"].get("params") or {}), "law": law}
    return parse_rig(data, str(CONFIG))


def run(config: RigConfig, out: Path | None):
    assert config.experiment is not None
    exp = TwoPhaseExperiment(TwoPhaseParams.model_validate(config.experiment.params))
    return exp.run(RunContext(config, "<test>", out))


def test_two_phase_converges_from_large_error(tmp_path: Path) -> None:
    summary = run(rig_config(0), tmp_path)
    assert summary.initial_translation_error_m >= 0.20
    assert summary.initial_rotation_error_deg >= 20.0
    assert summary.converged and summary.success, summary
    assert summary.final_translation_error_m < T_TOL_M, summary
    assert summary.final_rotation_error_deg < R_TOL_DEG, summary
    # the switch happened, once, after a feature phase, near the goal
    law = TwoPhaseController.Params().law
    assert summary.switch_iteration is not None and summary.switch_iteration > 10
    assert summary.switch_count == 1
    assert summary.switch_translation_error_m is not None and summary.switch_rotation_error_deg is not None
    assert summary.switch_translation_error_m < 2 * law.switch_translation_m
    assert summary.switch_rotation_error_deg < 2 * law.switch_rotation_deg
    written = json.loads((tmp_path / "result.json").read_text())
    for key in ("converged", "reason", "success", "iterations", "switch_iteration",
                "initial_translation_error_m", "initial_rotation_error_deg",
                "final_translation_error_m", "final_rotation_error_deg"):
        assert key in written
    steps = json.loads((tmp_path / "steps.json").read_text())
    phases = [s["info"]["phase_dense"] for s in steps]
    assert phases[0] == 0 and phases[-1] == 1


def test_dense_alone_from_the_same_start() -> None:
    one_level = tuned_dense_params().model_copy(update={"coarse_to_fine": CoarseToFine()})
    law = {"dense": one_level.model_dump(mode="json")}
    summary = run(rig_config(0, max_iterations=40, dense_only=True, law=law), None)
    assert not summary.converged and not summary.success
    assert summary.switch_iteration is None
    assert summary.final_translation_error_m > summary.initial_translation_error_m + 0.05, summary
    pyramid = run(rig_config(0, max_iterations=40, dense_only=True), None)  # the default dense law
    assert pyramid.final_translation_error_m < 0.5 * pyramid.initial_translation_error_m, pyramid


def test_run_command_writes_result_and_exit_code(tmp_path: Path) -> None:
    proc = run_cli("run", str(CONFIG), "--out", str(tmp_path), "--resolution", "80x60",
                   "--max-iterations", "3", "--quiet")
    assert proc.returncode == 1, proc.stderr  # three iterations cannot converge
    result = json.loads((tmp_path / "result.json").read_text())
    assert result["iterations"] == 3 and result["converged"] is False
    assert result["reason"] == "max_iterations"
    assert result["switch_iteration"] is None  # still in the feature phase
