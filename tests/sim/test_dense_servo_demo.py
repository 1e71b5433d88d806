"""Seed 000 end to end in lockstep simulation: the paper's accuracy from 5-15 cm / 5-22 deg.

Teulière & Marchand (IROS 2012) report < 3 mm and < 0.4 deg final error with a Kinect on an ADEPT
Viper, from starts with rotation components up to 22 deg. These tests run the same experiment
with the Kinect noise model at 160x120 (for speed) from the paper's range and assert those
bounds, with and without the scene changes of its figure 8; that a false convergence of the
paper's law is now reported as a stall; and that the sweep command writes its figures.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from depthservo.controllers.base import LawOutput
from depthservo.controllers.loop import StepRecord
from depthservo.hal.config import RigConfig, load_rig, parse_rig
from depthservo.tools.experiments.base import RunContext
from depthservo.tools.experiments.dense_servo.params import DenseServoParams
from depthservo.tools.experiments.dense_servo.run import DenseServoExperiment
from depthservo.tools.experiments.sweep import ROW_FIELDS, SUMMARY_FIELDS
from tests.cli import run_cli

REPO = Path(__file__).resolve().parents[2]
DEMO_RIG = REPO / "tools" / "experiments" / "dense_servo" / "demo_rig.yaml"
PAPER_T_M, PAPER_R_DEG = 0.003, 0.4


def rig_config(seed: int, width: int = 160, height: int = 120, **experiment: object) -> RigConfig:
    rig: dict[str, Any] = copy.deepcopy(yaml.safe_load(DEMO_RIG.read_text()))
    rig["simulation"]["seed"] = seed
    rig["devices"]["camera"]["params"].update(width=width, height=height)
    rig["experiment"]["params"] = {"seed": seed, **experiment}
    return parse_rig(rig, f"<demo seed {seed}>")


def test_demo_rig_file_matches_the_packaged_demo_rig() -> None:
    from_file = load_rig(REPO / "configs" / "viper650_kinect_dense.yaml")
    assert from_file.model_dump() == load_rig(DEMO_RIG).model_dump()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_nominal_experiment_reaches_papers_accuracy(seed: int, tmp_path: Path) -> None:
    config = rig_config(seed)
    assert config.experiment is not None
    exp = DenseServoExperiment(DenseServoParams.model_validate(config.experiment.params))
    summary = exp.run(RunContext(config, "<test>", tmp_path))
    assert 0.05 <= summary.initial_translation_error_m <= 0.15
    assert 5.0 <= summary.initial_rotation_max_component_deg <= 22.0  # the paper's range (fig. 6)
    assert summary.initial_view_fraction >= 0.6
    assert summary.converged and summary.reason == "converged", summary
    assert summary.success and not summary.false_converged
    assert summary.final_translation_error_m < PAPER_T_M, summary
    assert summary.final_rotation_error_deg < PAPER_R_DEG, summary
    assert summary.valid_pixel_fraction > 0.5
    assert summary.final_inlier_fraction > 0.95
    assert (tmp_path / "convergence.png").stat().st_size > 10_000
    assert (tmp_path / "depth_maps.png").stat().st_size > 10_000
    written = json.loads((tmp_path / "result.json").read_text())
    assert written["converged"] is True and written["reason"] == "converged" and written["success"] is True


def test_a_paper_range_start_with_20_deg_on_one_axis_converges(tmp_path: Path) -> None:
    """11 cm and 20 deg about the camera's y axis, 66 % of Z* in view: the one-level tuned law of
    before issue 12 slid 27 cm away from here; the coarse-to-fine law converges."""
    start = (0.06, 0.08, -0.05, 0.0, -20.0, 0.0)
    config = rig_config(0, start=list(start))
    exp = DenseServoExperiment(DenseServoParams(seed=0, start=start))
    summary = exp.run(RunContext(config, "<test>", None))
    assert summary.initial_rotation_max_component_deg == pytest.approx(20.0)
    assert summary.initial_view_fraction >= 0.6
    assert summary.converged and summary.success, summary


class HandWeights:
    """Mean Tukey weight on the pixels where something stands >= 10 cm above the reference."""

    def __init__(self, experiment: DenseServoExperiment) -> None:
        self.experiment = experiment
        self.raised: list[float] = []
        self.other: list[float] = []

    def __call__(self, record: StepRecord, out: LawOutput, frame: Any) -> None:
        w = out.info.get("weights")
        reference = self.experiment.reference
        if reference is None or w is None or out.info.get("level", 0) != 0:
            return
        raised = (frame.depth > 0) & (reference.depth - frame.depth > 0.10) & np.isfinite(w)
        rest = np.isfinite(w) & ~raised
        if raised.sum() > 20:
            self.raised.append(float(np.mean(w[raised])))
            self.other.append(float(np.mean(w[rest])))


def test_occlusion_experiment_as_the_papers_figure_8(tmp_path: Path) -> None:
    """A hand moves through the view, removes the bear and the ball and puts them back, then takes
    the bear for good; the weight images of iterations 1, 15, 69 and the last are written."""
    config = rig_config(7, occlusion=True)
    exp = DenseServoExperiment(DenseServoParams(seed=7, occlusion=True))
    hand = HandWeights(exp)
    summary = exp.run(RunContext(config, "<test>", tmp_path, [hand]))
    assert summary.converged and summary.success and not summary.false_converged, summary
    assert summary.iterations > 126  # not before the hand has gone
    assert len(hand.raised) >= 15
    assert np.mean(hand.raised) < 0.05  # the hand is rejected (figure 8, third row)
    assert np.mean(hand.other) > 0.5
    for it in (1, 15, 69, summary.iterations):
        assert (tmp_path / f"weights_{it:04d}.png").stat().st_size > 500
    assert (tmp_path / "figure8.png").stat().st_size > 20_000


def test_a_false_convergence_of_the_papers_law_is_reported_stalled(tmp_path: Path) -> None:
    """Issue 12: the paper's law from the demo's old seed-0 start (320x240) settled 40 mm / 0.73 deg
    from the goal and was reported converged; the stop rule now sees that Tukey rejects 13 % of
    the map there: stalled, exit status 1."""
    out = tmp_path / "stall"
    proc = run_cli("demo", "--law", "paper", "--start-range", "easy", "--seed", "0", "--quiet",
                   "--out", str(out))
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "NOT converged (stalled" in proc.stdout
    result = json.loads((out / "result.json").read_text())
    assert result["reason"] == "stalled" and result["converged"] is False
    assert result["success"] is False and result["false_converged"] is False
    assert result["final_translation_error_m"] > 0.01


def test_demo_command_writes_result_json(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    proc = run_cli("demo", "--resolution", "80x60", "--max-iterations", "3", "--quiet", "--out", str(out))
    assert proc.returncode == 1, proc.stderr  # three iterations cannot converge: the exit code says so
    assert "NOT converged (max_iterations" in proc.stdout
    result = json.loads((out / "result.json").read_text())
    for key in ("converged", "reason", "success", "iterations", "initial_translation_error_m",
                "initial_rotation_error_deg", "final_translation_error_m", "final_rotation_error_deg",
                "valid_pixel_fraction", "wall_time_s", "sim_time_s"):
        assert key in result
    assert result["iterations"] == 3 and result["converged"] is False and result["reason"] == "max_iterations"
    assert (out / "convergence.png").exists() and (out / "depth_maps.png").exists()


def test_sweep_command_writes_its_fields(tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    rig = str(REPO / "configs" / "viper650_kinect_dense.yaml")
    proc = run_cli("sweep", rig, "--starts", "3", "--seed", "4", "--resolution", "80x60",
                   "--max-iterations", "40", "--quiet", "--out", str(out))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "3 runs: success rate" in proc.stdout
    sweep = json.loads((out / "sweep.json").read_text())
    assert set(sweep) == {*SUMMARY_FIELDS, "rows"}
    assert sweep["runs"] == 3 and [r["seed"] for r in sweep["rows"]] == [4, 5, 6]
    for row in sweep["rows"]:
        assert set(ROW_FIELDS) <= set(row) and "false_converged" in row
        assert 0.05 <= row["initial_translation_error_m"] <= 0.15
    assert 0.0 <= sweep["success_rate"] <= 1.0 and sweep["false_converged"] == 0
    assert (out / "basin.png").stat().st_size > 10_000


def test_law_and_start_range_flags_come_from_the_params() -> None:
    proc = run_cli("run", str(REPO / "configs" / "viper650_kinect_dense.yaml"), "--help")
    assert proc.returncode == 0, proc.stderr
    for flag in ("--law {tuned,paper}", "--start-range {paper,easy}", "--occlusion", "--start START"):
        assert flag in proc.stdout


def test_bad_resolution_option_is_a_clear_error() -> None:
    proc = run_cli("demo", "--resolution", "big", "--out", "/tmp/unused")
    assert proc.returncode == 1
    assert "--resolution" in proc.stderr and "Traceback" not in proc.stderr


def test_sweep_records_every_start_in_its_own_folder(tmp_path: Path) -> None:
    rig = str(REPO / "configs" / "viper650_kinect_dense.yaml")
    bags = tmp_path / "bags"
    proc = run_cli("sweep", rig, "--starts", "2", "--seed", "4", "--resolution", "80x60",
                   "--max-iterations", "5", "--quiet", "--record", str(bags), "--record-format", "tum",
                   "--out", str(tmp_path / "s"))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    for seed in (4, 5):
        listed = (bags / f"seed_{seed}" / "depth.txt").read_text().splitlines()
        assert len([line for line in listed if not line.startswith("#")]) >= 5  # one frame a step


def test_sweep_refuses_an_unwritable_recording_folder_before_it_starts(tmp_path: Path) -> None:
    rig = str(REPO / "configs" / "viper650_kinect_dense.yaml")
    proc = run_cli("sweep", rig, "--starts", "2", "--record", "/proc/forbidden/bags", "--quiet",
                   "--out", str(tmp_path / "s"))
    assert proc.returncode == 1 and "--record: cannot write there" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "s" / "sweep.json").exists()
