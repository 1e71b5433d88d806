"""Seed 001 through the WAM's CAN protocol, in lockstep: the two-phase controller commands the
``wam.pantilt_composite`` driver, whose frames simulated WAM pucks and PowerCube modules answer on a
python-can virtual bus while they move the pybullet WAM carrying the Kinect
(configs/wam_kinect_two_phase_can.yaml). From the same start it reaches the accuracy of the run
that servoes the pybullet arm directly (configs/wam_kinect_two_phase.yaml), deterministically.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from depthservo.hal.config import parse_rig
from depthservo.tools.experiments.base import RunContext
from depthservo.tools.experiments.two_phase.metrics import TwoPhaseResult
from depthservo.tools.experiments.two_phase.params import TwoPhaseParams
from depthservo.tools.experiments.two_phase.run import TwoPhaseExperiment

pytestmark = pytest.mark.hil
CONFIGS = Path(__file__).resolve().parents[2] / "configs"
SEED = 3  # a start in view, 348 mm / 32 deg away


def run(name: str) -> TwoPhaseResult:
    path = CONFIGS / name
    data = yaml.safe_load(path.read_text())
    data["devices"]["camera"]["params"].update(width=160, height=120)
    data["controller"]["params"]["law"]["min_inliers"] = 6
    data["experiment"]["params"]["seed"] = SEED
    config = parse_rig(data, str(path))
    assert config.experiment is not None
    exp = TwoPhaseExperiment(TwoPhaseParams.model_validate(config.experiment.params))
    return exp.run(RunContext(config, str(path), None))


def test_can_path_reaches_the_accuracy_of_the_simulated_path() -> None:
    can, direct = run("wam_kinect_two_phase_can.yaml"), run("wam_kinect_two_phase.yaml")
    assert can.protocol_path and not direct.protocol_path
    assert can.initial_translation_error_m == pytest.approx(direct.initial_translation_error_m, abs=1e-6)
    assert can.initial_translation_error_m > 0.3 and can.initial_rotation_error_deg > 30.0
    for r in (can, direct):
        assert r.converged and r.success, r
        assert r.phase_switch_iteration is not None and r.dense_iterations > 10
    # the same accuracy through the protocol path: within 1 mm and 0.1 deg of the direct run
    assert abs(can.final_translation_error_m - direct.final_translation_error_m) < 1e-3
    assert abs(can.final_rotation_error_deg - direct.final_rotation_error_deg) < 0.1
    # and the same course: phase one hands over at (nearly) the same iteration
    assert abs(can.phase_switch_iteration - direct.phase_switch_iteration) <= 5  # type: ignore[operator]
    # lockstep: the protocol path gives the same run again, to the last bit
    again = run("wam_kinect_two_phase_can.yaml")
    assert again.iterations == can.iterations
    assert again.final_translation_error_m == can.final_translation_error_m
