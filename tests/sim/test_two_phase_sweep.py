"""``depthservo sweep`` of the seed-001 experiment: its plan (layouts x two-phase / dense alone, the
switch-threshold study of the thesis's sec. 5.1) and a tiny sweep through the command line."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from depthservo.hal.config import RigConfig, parse_rig
from depthservo.hal.errors import ConfigError
from depthservo.sim_backends.scenes.grasp import LAYOUTS
from depthservo.tools.experiments.sweep import SUMMARY_FIELDS
from depthservo.tools.experiments.two_phase.sweep import sweep_variants
from tests.cli import run_cli

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "wam_kinect_two_phase.yaml"


def rig(**params: object) -> RigConfig:
    data = yaml.safe_load(CONFIG.read_text())
    data["experiment"]["params"].update(params)
    return parse_rig(data, str(CONFIG))


def test_plan_is_layouts_by_mode_from_the_same_rig() -> None:
    plan = sweep_variants(rig())
    assert list(plan) == [f"{lay}/{mode}" for lay in LAYOUTS for mode in ("two_phase", "dense_only")]
    for name, config in plan.items():
        layout, mode = name.split("/")
        assert config.simulation is not None and config.simulation["options"]["layout"] == layout
        assert config.experiment is not None
        assert config.experiment.params["dense_only"] == (mode == "dense_only")
        assert config.experiment.params["seed"] == 0  # the same starts in every variant


def test_threshold_study_is_one_two_phase_variant_per_threshold() -> None:
    plan = sweep_variants(rig(sweep_layouts="rig", sweep_switch_thresholds="0.01, 0.05",
                              sweep_dense_beside=False))
    assert list(plan) == ["poster/two_phase@0.01", "poster/two_phase@0.05"]
    law = plan["poster/two_phase@0.05"].controller.params["law"]
    assert law["switch_threshold"] == 0.05 and law["phase1"] == "image"  # the rig's other law keys kept
    with pytest.raises(ConfigError, match="sweep_switch_thresholds"):
        sweep_variants(rig(sweep_switch_thresholds="0.01,-1"))
    with pytest.raises(ConfigError, match="unknown layouts"):
        sweep_variants(rig(sweep_layouts="plain,kitchen"))


def test_tiny_sweep_through_the_command(tmp_path: Path) -> None:
    """Two starts (seed 0 out of view, seed 1 in view) x (two thresholds, dense alone), 80x60,
    20 iterations: nothing converges, and the report says so with every field."""
    proc = run_cli("sweep", str(CONFIG), "--starts", "2", "--workers", "2", "--resolution", "80x60",
                   "--max-iterations", "20", "--sweep-layouts", "rig",
                   "--sweep-switch-thresholds", "0.02,0.05",
                   "--out", str(tmp_path), "--quiet", timeout=600.0)
    assert proc.returncode == 0, proc.stderr  # no false convergence
    report = json.loads((tmp_path / "sweep.json").read_text())
    names = ["poster/two_phase@0.02", "poster/two_phase@0.05", "poster/dense_only"]
    assert list(report["variants"]) == names and report["totals_of"] == names[:2]
    for key in (*SUMMARY_FIELDS, "out_of_view_fraction", "success_rate_out_of_view", "max_search_time_s",
                "median_targeted_iterations", "median_dense_iterations", "median_phase_switch_iteration",
                "median_switch_translation_mm", "median_switch_rotation_deg"):
        assert key in report, key
        assert all(key in v for v in report["variants"].values()), key
    assert report["runs"] == 4 and report["out_of_view_fraction"] == 0.5
    assert report["success_rate"] == 0.0 and report["false_converged"] == 0
    rows = {name: report["variants"][name]["rows"] for name in names}
    for name, variant_rows in rows.items():
        assert [r["seed"] for r in variant_rows] == [0, 1]
        assert [r["target_in_view_at_start"] for r in variant_rows] == [False, True]
        for r in variant_rows:
            assert r["iterations"] == 20 and r["reason"] == "max_iterations" and r["layout"] == "poster"
            assert r["mode"] == ("dense_only" if name.endswith("dense_only") else "two_phase")
    assert [r["switch_threshold"] for r in rows["poster/two_phase@0.05"]] == [0.05, 0.05]
    # the same start in every variant
    for seed in (0, 1):
        starts = {(r["initial_translation_error_m"], r["initial_rotation_error_deg"])
                  for variant_rows in rows.values() for r in variant_rows if r["seed"] == seed}
        assert len(starts) == 1, starts
    assert rows["poster/two_phase@0.02"][0]["search_iterations"] > 0  # out of view: it searched
    for figure in ("basin.png", "scenes.png"):
        assert (tmp_path / figure).stat().st_size > 10_000
    assert "poster/dense_only: success 0" in proc.stdout
