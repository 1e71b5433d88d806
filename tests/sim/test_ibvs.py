"""Seed 003 in simulation: the PA-10 with a Kinect servoing on four marks from the paper's start.

The rigs are configs/pa10_kinect_ibvs_sim.yaml (direct) and configs/pa10_kinect_ibvs.yaml (through
the UDP bridge), run at 320x240 for speed (the paper's pixels scaled with the intrinsics) except
one run at 640x480. Sensor noise is on (Kinect depth model). The marks are put where the scenario
wants them (controllers/ibvs_scenario.py) by moving the scene's mark objects before the run.
"""

from __future__ import annotations

import json
import socket
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

pytest.importorskip("pybullet")

from depthservo.controllers.base import StepStatus
from depthservo.controllers.ibvs_scenario import IbvsScenario
from depthservo.controllers.loop import StepRecord
from depthservo.hal.config import RigConfig, parse_rig
from depthservo.hal.errors import ConfigError
from depthservo.hal.rig import Rig
from depthservo.sim_backends.scenes.core import Box
from depthservo.sim_backends.scenes.geometry import pose
from depthservo.tools.experiments.base import RunContext
from depthservo.tools.experiments.ibvs_points.metrics import (
    IbvsResult,
    max_deviation_from_chord_m,
    path_deviation_px,
    path_length_m,
)
from depthservo.tools.experiments.ibvs_points.params import IbvsExperimentParams
from depthservo.tools.experiments.ibvs_points.run import IbvsComparison, IbvsExperiment
from tests.cli import run_cli

ROOT = Path(__file__).resolve().parents[2]
RIG_SIM = ROOT / "configs" / "pa10_kinect_ibvs_sim.yaml"
RIG_UDP = ROOT / "configs" / "pa10_kinect_ibvs.yaml"


def rig_config(
    path: Path, width: int = 320, law: dict[str, Any] | None = None, experiment: dict[str, Any] | None = None,
    **params: Any,
) -> RigConfig:
    data = yaml.safe_load(path.read_text())
    data["devices"]["camera"]["params"].update(width=width, height=width * 3 // 4)
    data["controller"]["params"].update(params)
    data["controller"]["params"]["law"].update(law or {})
    data["experiment"]["params"].update(experiment or {})
    return parse_rig(data, str(path))


def experiment(config: RigConfig, prepare: Any = None) -> IbvsExperiment:
    assert config.experiment is not None
    return IbvsExperiment(IbvsExperimentParams.model_validate(config.experiment.params), prepare)


def place_marks(rig: Rig, scenario: IbvsScenario) -> None:
    """Move the scene's four marks (2 mm discs, top face on the board) to the scenario's centres."""
    scene = rig.resource("sim.world").scene
    for i, centre in enumerate(scenario.world_P_marks):
        scene.move_object(f"mark{i}", pose(centre - np.array([0.0, 0.0, 0.001])))


@pytest.fixture(scope="module")
def three_runs(tmp_path_factory) -> tuple[dict, Path]:
    out = tmp_path_factory.mktemp("ibvs_compare")
    config = rig_config(RIG_SIM, period_s=0.15, experiment={"compare": True})  # gain 0.5; ~0.11 s a loop
    result = experiment(config, place_marks).run(RunContext(config, str(RIG_SIM), out))
    assert isinstance(result, IbvsComparison)
    return result.runs, out


def test_the_rigs_reproduce_the_paper_images(three_runs) -> None:
    outcomes, _ = three_runs
    for o in outcomes.values():
        s = o.figures
        # images at the goal and at the start show the paper's pixels (eq. 4, scaled to 320x240)
        assert s["goal_vs_paper_px"] < 1.0
        assert s["start_vs_paper_px"] < 1.0
        assert s["start_feature_error_px"] > 80.0
        np.testing.assert_allclose(s["desired_depths_m"], 0.85, atol=0.01)  # Kinect median per mark


@pytest.mark.parametrize("choice", ["desired", "current", "mean"])
def test_every_depth_choice_converges_from_the_paper_start(three_runs, choice: str) -> None:
    outcomes, out = three_runs
    s = outcomes[choice].figures
    assert s["converged"] and s["reason"] == "converged", s["detail"]
    assert s["success"] and s["final_feature_error_px"] < 1.0
    assert s["frames_with_lost_marks"] == 0
    assert s["final_translation_error_m"] < 0.005 and s["final_rotation_error_deg"] < 0.5
    written = json.loads((out / choice / "result.json").read_text())
    for key in (
        "converged",
        "iterations",
        "final_feature_error_px",
        "max_image_path_deviation_px",
        "cartesian_path_length_m",
    ):
        assert written[key] == s[key]
    for plot in ("image_trajectories.png", "end_effector_path.png", "error_velocity.png"):
        assert (out / choice / plot).stat().st_size > 10_000


def test_measured_depth_gives_straighter_image_paths(three_runs) -> None:
    """Section 4: with the depth of each feature the image paths are straight lines (4.2), not
    with the depth fixed at the goal (4.1); the mean matrix lies between (4.3)."""
    outcomes, out = three_runs
    dev = {k: o.figures["max_image_path_deviation_px"] for k, o in outcomes.items()}
    assert dev["current"] < 1.0  # at 320x240, with Kinect noise
    assert dev["desired"] > 4.0 * dev["current"]
    assert dev["current"] < dev["mean"] < dev["desired"]
    report = (out / "compare.md").read_text()
    assert "| image path deviation (px) |" in report
    assert "| current depth gives straighter image paths than desired (4.2 vs 4.1) |" in report
    assert "px | confirmed |" in report
    assert (out / "compare_image_trajectories.png").stat().st_size > 10_000


def test_cartesian_paths_against_the_paper(three_runs) -> None:
    """What the simulation says of the paper's Cartesian claims (reported, see compare.md).

    Paper 4.2: the end-effector path with measured depth is less straight than with the depth at
    the goal; 4.3: the mean matrix improves on it. Here the mean matrix gives the straightest
    end-effector path (confirmed), but measured and desired depth deviate about equally from the
    straight line (~28 mm each: the paper's 4.2 remark is not reproduced); every path stays within a
    few cm of the straight line and within 10 % of its length.
    """
    outcomes, _ = three_runs
    dev = {k: o.figures["end_effector_max_deviation_from_line_m"] for k, o in outcomes.items()}
    length = {k: o.figures["cartesian_path_length_m"] for k, o in outcomes.items()}
    straight = outcomes["current"].figures["end_effector_straight_distance_m"]
    assert dev["mean"] < 0.8 * dev["current"] and dev["mean"] < 0.8 * dev["desired"]
    assert all(0.05 > d > 0.005 for d in dev.values())
    assert all(straight < v < 1.1 * straight for v in length.values())


def test_converges_at_640x480() -> None:
    # lambda 2 instead of 0.5 for a shorter test: a quarter of the iterations (renders at 640x480)
    config = rig_config(RIG_SIM, width=640, period_s=0.1, law={"gain": 2.0, "depth": "current"})
    result = experiment(config, place_marks).run(RunContext(config, str(RIG_SIM)))
    assert isinstance(result, IbvsResult)
    s = result.figures
    assert s["resolution"] == [640, 480]
    assert s["goal_vs_paper_px"] < 2.0 and s["start_vs_paper_px"] < 2.0
    assert s["converged"] and s["final_feature_error_px"] < 1.0
    assert s["max_image_path_deviation_px"] < 2.0


def test_paper_variant_one_calibrated_desired_depth_converges() -> None:
    """Section 4.1 as the paper ran it: one off-line calibrated depth for the four marks
    (``--law-depth desired --law-desired-depth-m 0.85``), not the Kinect's depth per mark."""
    config = rig_config(RIG_SIM, period_s=0.1, law={"gain": 1.5, "depth": "desired", "desired_depth_m": 0.85})
    result = experiment(config, place_marks).run(RunContext(config, str(RIG_SIM)))
    assert isinstance(result, IbvsResult)
    s = result.figures
    assert s["converged"] and s["final_feature_error_px"] < 1.0, s["detail"]
    assert s["final_translation_error_m"] < 0.005
    assert s["max_image_path_deviation_px"] > 3.0  # the fixed matrix bends the image paths (4.1)


def test_hidden_mark_stops_the_arm_then_servoing_resumes() -> None:
    """A sheet slid over mark 3 mid-run: FEATURE_LOST, zero velocity, the arm stops and stays."""
    config = rig_config(RIG_SIM, period_s=0.1, law={"depth": "current"}, policy={"max_iterations": 40})
    state: dict[str, Any] = {}

    def prepare(rig: Rig, scenario: IbvsScenario) -> None:
        place_marks(rig, scenario)
        state["scene"] = rig.resource("sim.world").scene
        state["arm"] = rig["arm"]
        state["mark"] = scenario.world_P_marks[2]

    cam_positions: list[np.ndarray] = []

    def on_step(rec: StepRecord, out: Any, frame: Any) -> None:
        cam_positions.append(state["arm"].camera_pose().translation.copy())
        if rec.iteration == 10:  # a white sheet 10 cm above the mark
            state["scene"].add_object(
                "sheet", Box((0.04, 0.04, 0.001)), pose(state["mark"] + [0, 0, 0.1]), "white_paper"
            )
        if rec.iteration == 25:
            state["scene"].remove_object("sheet")

    outcome = experiment(config, prepare).run(RunContext(config, str(RIG_SIM), None, [on_step]))
    assert isinstance(outcome, IbvsResult)
    status = outcome.trajectory.status
    twists = np.array(outcome.trajectory.camera_twist)
    qd = np.array(outcome.trajectory.joint_velocity)
    assert status[:11] == ["ok"] * 11
    assert status[11:26] == [StepStatus.FEATURE_LOST.value] * 15
    assert not np.any(twists[11:26]) and not np.any(qd[11:26])
    cams = np.array(cam_positions)
    moving_speed = np.linalg.norm(cams[10] - cams[9]) / 0.1
    assert moving_speed > 0.01  # it was moving before the sheet came
    # stopped at once: first-order joints (20 ms) coast ~0.2 of a period's travel; then no motion at all
    assert np.linalg.norm(cams[12] - cams[11]) < 0.35 * moving_speed * 0.1
    assert np.linalg.norm(cams[25] - cams[12]) < 1e-4
    # the sheet gone, tracking resumes where it was lost and the error keeps falling smoothly
    assert status[26:] == ["ok"] * (len(status) - 26)
    err = np.array(outcome.trajectory.error_px).max(axis=1)
    assert err[-1] < err[10] < err[0]
    assert np.all(np.abs(twists[26:, :3]).max(axis=1) <= np.abs(twists[:11, :3]).max() + 1e-9)
    assert outcome.figures["frames_with_lost_marks"] == 15


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_converges_through_the_udp_bridge() -> None:
    """The same task with the PA-10 behind the UDP bridge (real client, real server, wall time)."""
    data = yaml.safe_load(RIG_UDP.read_text())
    data["devices"]["camera"]["params"].update(width=320, height=240)
    data["devices"]["arm"]["params"].update(port=_free_udp_port(), state_timeout_s=1.0)
    # wall time on a possibly loaded machine: timeouts of a second, so that a stalled thread is not a
    # link failure (the protocol's own timeouts are tested in lockstep, tests/hil/test_pa10_bridge.py)
    for name in ("arm", "pa10_sim"):
        data["devices"][name]["watchdog_timeout_s"] = 1.0
    data["experiment"]["params"]["bridge"].update(heartbeat_timeout_s=1.0, command_timeout_s=1.0)
    data["controller"]["params"].update(period_s=0.1)  # real time: keep the test short
    data["controller"]["params"]["law"].update(gain=1.5, depth="current")
    config = parse_rig(data, str(RIG_UDP))
    seen: dict[str, Any] = {}

    def prepare(rig: Rig, scenario: IbvsScenario) -> None:
        place_marks(rig, scenario)
        seen["client"] = rig["arm"]

    result = experiment(config, prepare).run(RunContext(config, str(RIG_UDP)))
    assert isinstance(result, IbvsResult)
    s = result.figures
    assert s["converged"], s["detail"]
    assert s["final_feature_error_px"] < 1.0
    # wall time: the latency of a loaded machine bends the image path a little (1.56 px seen at a load
    # average of 14 on 2 cores); the paper's straight paths (< 1 px) are asserted in lockstep above,
    # and the fixed desired depth would bend it by > 4 px
    assert s["max_image_path_deviation_px"] < 3.0
    client = seen["client"]
    assert type(client).__name__ == "PA10UdpArm"
    assert client.health().counters["datagrams_out"] > s["iterations"]


def test_command_line_options_and_parameters(tmp_path: Path) -> None:
    """`depthservo run RIG --law-depth/--compare/--law-gain`: options are derived from the Params
    models; a bad value is a one-line error naming its key."""
    proc = run_cli("run", str(RIG_SIM), "--help")
    assert proc.returncode == 0
    for option in ("--law-depth", "--compare", "--goal-distance-m", "--seed", "--set"):
        assert option in proc.stdout, option
    bad = run_cli("run", str(RIG_SIM), "--law-depth", "guess", "--out", str(tmp_path))
    assert bad.returncode == 2 and "invalid choice" in bad.stderr
    neg = run_cli("run", str(RIG_SIM), "--set", "controller.params.law.gain=-1", "--out", str(tmp_path))
    assert neg.returncode == 1 and "controller.params.law.gain" in neg.stderr
    assert "Traceback" not in neg.stderr
    with pytest.raises(ConfigError, match=r"controller\.params"):
        rig_config(RIG_SIM, depth_guess=1)


def test_path_metrics() -> None:
    t = np.linspace(0.0, 1.0, 11)
    straight = np.stack([np.column_stack((10 * t, 20 * t))] * 2, axis=1)  # (T, 2 features, 2)
    assert path_deviation_px(straight, straight[-1]) == pytest.approx(0.0, abs=1e-12)
    bent = straight.copy()
    bent[5, 1] += [3.0, 0.0]  # 3 px off at the middle, one feature
    bent[6, 0] = np.nan  # a lost frame is skipped
    assert path_deviation_px(bent, bent[-1]) == pytest.approx(3.0 * 20 / np.hypot(10, 20))
    arc = np.column_stack((np.cos(np.pi * t), np.sin(np.pi * t), np.zeros_like(t)))
    assert path_length_m(arc) == pytest.approx(np.pi, rel=0.01)
    assert max_deviation_from_chord_m(arc) == pytest.approx(1.0)
