"""Seed 002 in simulation: PBVS sphere tracking with the ToF camera on the PW70 pan-tilt.

Rigs: configs/pantilt_tof_tracking_sim.yaml (the pybullet pan-tilt commanded directly, lockstep
time) and configs/pantilt_tof_tracking.yaml (the PowerCube CAN driver against simulated modules
on a python-can virtual bus: lockstep with its ``clock: {type: sim}``, also run in wall time).
The sphere starts at pan and tilt offsets of -20 deg, 1.2 m away (scene sphere_pole); ToF noise,
flying pixels and wrap-around are on.
"""

from __future__ import annotations

import json
import math
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

pytest.importorskip("pybullet")

from depthservo.controllers.sphere_detection import SphereDetector
from depthservo.hal.config import RigConfig, parse_rig
from depthservo.hal.registry import backends
from depthservo.hal.rig import Rig, build_rig
from depthservo.sim_backends.scenes.core import Box
from depthservo.tools.experiments.base import RunContext
from depthservo.tools.experiments.pbvs_tracking.metrics import TrackingResult
from depthservo.tools.experiments.pbvs_tracking.params import PbvsTrackingParams
from depthservo.tools.experiments.pbvs_tracking.run import PbvsTrackingExperiment
from tests.cli import run_cli

ROOT = Path(__file__).resolve().parents[2]
RIG_SIM = ROOT / "configs" / "pantilt_tof_tracking_sim.yaml"
RIG_CAN = ROOT / "configs" / "pantilt_tof_tracking.yaml"
BAND = 0.02  # rad, the paper's hold band


def _merge(into: dict[str, Any], update: dict[str, Any]) -> None:
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(into.get(key), dict):
            _merge(into[key], value)
        else:
            into[key] = value


def rig_config(
    path: Path,
    scene: dict[str, Any] | None = None,
    clock: str | None = None,
    devices: dict[str, Any] | None = None,
    law: dict[str, Any] | None = None,
    **experiment: Any,
) -> RigConfig:
    """The rig file with scene options, the clock type, device settings, law and experiment
    parameters updated (nested dicts merged)."""
    data = yaml.safe_load(path.read_text())
    data["simulation"]["options"].update(scene or {})
    if clock is not None:
        data["clock"] = {"type": clock}
    _merge(data["devices"], devices or {})
    _merge(data["controller"]["params"].setdefault("law", {}), law or {})
    _merge(data["experiment"]["params"], experiment)
    if "pan_tilt_sim" in data["devices"]:  # a bus of its own for every CAN test
        channel = f"pbvs-{uuid.uuid4().hex[:8]}"
        data["devices"]["pan_tilt"]["params"]["channel"] = channel
        data["experiment"]["params"]["simulated_modules"]["channel"] = channel
    return parse_rig(data, str(path))


def run(config: RigConfig, prepare: Any = None) -> TrackingResult:
    assert config.experiment is not None
    params = PbvsTrackingParams.model_validate(config.experiment.params)
    return PbvsTrackingExperiment(params, prepare).run(RunContext(config, str(config.name)))


def true_pixel(rig: Rig) -> tuple[float, float]:
    """Where the sphere centre projects in the camera now (ground truth)."""
    cam = rig["camera"]
    w_T_c = cam.true_pose().matrix
    p_w = rig.resource("sim.world").scene.objects["sphere"].position
    p_c = w_T_c[:3, :3].T @ (p_w - w_T_c[:3, 3])
    k = cam.intrinsics
    return k.fx * p_c[0] / p_c[2] + k.cx, k.fy * p_c[1] / p_c[2] + k.cy


def test_regulates_the_paper_offsets_in_under_half_a_second() -> None:
    """From -20/-20 deg: < 0.02 rad in < 1 s at >= 17.5 Hz (paper); we get ~0.33 s at 30.3 Hz."""
    result = run(rig_config(RIG_SIM))
    assert result.initial_offsets_rad[0] == pytest.approx(math.radians(20), abs=0.02)
    assert result.initial_offsets_rad[1] == pytest.approx(math.radians(20), abs=0.03)
    assert result.converged and result.reason == "converged"
    assert result.time_to_converge_s is not None and result.time_to_converge_s < 0.5
    assert result.control_rate_hz >= 30.0  # the camera's 30.3 Hz, in lockstep time
    # the paper: no overshoot. With the PW70's 8 rad/s^2 acceleration limit (enforced by the safety
    # layer) the sphere crosses the axis by a fraction of a degree, inside the 0.02 rad hold band
    # (the true offsets; the measured ones also cross by a few mrad of detection noise)
    assert result.overshoot_rad < BAND
    assert result.measured_crossing_rad < BAND
    assert result.detections == result.iterations
    assert result.true_final_error_rad is not None and result.true_final_error_rad < BAND
    # the unit turned right and down (negative pan and tilt) by about the offsets
    last = result.steps[-1]
    assert last.pan == pytest.approx(math.radians(-19), abs=math.radians(2.5))
    assert last.tilt == pytest.approx(math.radians(-19), abs=math.radians(2.5))


def test_regulates_at_the_papers_17_5_hz() -> None:
    """The paper's rate (configs/pantilt_tof_tracking_paper.yaml: camera 18 Hz, control 17.5 Hz),
    here on the pybullet unit in lockstep time: < 0.02 rad in < 1 s ("about 15 control steps"),
    no overshoot beyond the hold band."""
    paper = yaml.safe_load((ROOT / "configs" / "pantilt_tof_tracking_paper.yaml").read_text())
    data = yaml.safe_load(RIG_SIM.read_text())
    data["devices"]["camera"]["params"] = paper["devices"]["camera"]["params"]
    data["controller"]["params"]["rate_hz"] = paper["controller"]["params"]["rate_hz"]
    result = run(parse_rig(data, str(RIG_SIM)))
    assert result.control_rate_hz == pytest.approx(17.5, rel=1e-6)
    assert result.converged and result.time_to_converge_s is not None and result.time_to_converge_s < 1.0
    assert result.steps_to_converge is not None and result.steps_to_converge <= 15
    # "without any overshooting": with the PW70's acceleration limit the true offsets cross zero by
    # a fraction of a degree, inside the hold band (as at 30.3 Hz)
    assert result.overshoot_rad < BAND and result.measured_crossing_rad < BAND
    assert result.true_final_error_rad is not None and result.true_final_error_rad < BAND


def test_tracks_a_sphere_moving_at_0_2_m_s() -> None:
    result = run(rig_config(RIG_SIM, moving=True, moving_duration_s=3.0))
    assert result.moving and result.reason == "duration"
    assert result.time_to_converge_s is not None and result.time_to_converge_s < 0.5
    assert result.detections >= 0.95 * result.iterations
    # a proportional law lags by omega / k = (0.2 m/s / 1.2 m) / 7 = 0.024 rad
    assert result.mean_tracking_error_rad is not None and result.mean_tracking_error_rad < 0.035
    assert result.max_tracking_error_rad is not None and result.max_tracking_error_rad < 0.06
    truth = [max(abs(s.true_delta_pan), abs(s.true_delta_tilt)) for s in result.steps if s.t > 0.5]
    assert max(truth) < 0.06
    pans = [s.pan for s in result.steps]
    assert pans[-1] - min(pans) > 0.3  # it followed the sphere 0.6 m to the left


def test_scene_without_sphere_gives_no_detection_and_no_motion() -> None:
    def no_sphere(rig: Rig) -> None:
        rig.resource("sim.world").scene.remove_object("sphere")

    result = run(rig_config(RIG_SIM, duration_s=0.5), no_sphere)
    q = [result.steps[-1].pan, result.steps[-1].tilt]
    assert result.detections == 0 and not result.converged
    assert {s.status for s in result.steps} == {"no_features"}
    np.testing.assert_allclose(q, [0.0, 0.0], atol=1e-9)


@pytest.mark.parametrize("distance", [0.8, 1.2])
def test_half_hidden_sphere_is_found(distance: float) -> None:
    """A panel hides the left half of the sphere (0.8 m away: 9.7 px of radius; 1.2 m: 6.4 px, of
    which the ToF's noisy rim leaves ~5 px). The half arc fixes the centre with the radius that the
    measured distance gives (the free circle fit on it was off by 1.2-3.2 px at 1.2 m)."""
    config = rig_config(RIG_SIM, {"distance": distance, "tilt_offset_deg": -5.0})
    with build_rig(config) as rig:
        rig["pan_tilt"].teleport([math.radians(-19.0), math.radians(-5.0)])
        u, v = true_pixel(rig)
        cam_T = rig["camera"].true_pose().matrix
        p_w = rig.resource("sim.world").scene.objects["sphere"].position
        eye = cam_T[:3, 3]
        # a panel half-way to the sphere whose right edge runs through the line of sight to its centre
        panel = np.eye(4)
        panel[:3, :3] = cam_T[:3, :3]
        panel[:3, 3] = eye + 0.5 * (p_w - eye) - 0.15 * cam_T[:3, 0]
        rig.resource("sim.world").scene.add_object("panel", Box((0.15, 0.3, 0.005)), panel, "wood")
        detector = SphereDetector()
        frames = [rig["camera"].capture(sequence=i) for i in range(8)]
    r = round(0.8 * 154.4 * 0.05 / distance)
    left = frames[0].depth[round(v) - r // 2:round(v) + r // 2 + 1, round(u) - r:round(u) - 1]
    assert np.all(left < 0.5 * distance + 0.05)  # the left half of the sphere is behind the panel
    found = [detector.detect(f) for f in frames]
    assert sum(d is not None for d in found) >= (8 if distance < 1.0 else 6)
    errors = sorted(math.hypot(d.u - u, d.v - v) for d in found if d is not None)
    # within 1.5 px (0.01 rad) but for two of the frames: the ToF's 1 cm periodic distance error
    # (wiggling, on by default since the sensor model was calibrated) moves the rim's depths
    assert errors[-3] < 1.5 and errors[-1] < 2.5
    assert all(d.method == "circle" for d in found if d is not None)  # the arc, not the ellipse


def test_wrapped_distances_give_no_false_sphere() -> None:
    """The back wall at 8 m (beyond the 7.5 m unambiguous range) is seen at ~0.5 m."""
    config = rig_config(RIG_SIM, {"wall_distance": 8.0})
    with build_rig(config) as rig:
        rig["pan_tilt"].teleport([math.radians(-19.0), math.radians(-19.5)])
        frames = [rig["camera"].capture(sequence=i) for i in range(6)]
        u, v = true_pixel(rig)
        rig.resource("sim.world").scene.remove_object("sphere")
        rig["pan_tilt"].teleport([0.0, 0.0])  # the wall fills rows 30-87 (3 m high, 8 m away)
        empty = [rig["camera"].capture(sequence=10 + i) for i in range(6)]
    wrapped = empty[0].depth[40:80]
    assert np.mean((wrapped > 0) & (wrapped < 1.5)) > 0.5  # really wrapped to a short distance
    detector = SphereDetector()
    assert all(detector.detect(f) is None for f in empty)
    found = [detector.detect(f) for f in frames]
    assert all(d is not None and math.hypot(d.u - u, d.v - v) < 1.5 for d in found)


def run_through_can(config: RigConfig) -> tuple[Any, dict[str, Any]]:
    """The experiment on a CAN rig with its simulated modules; the result and the bus figures."""
    assert config.experiment is not None
    drivers: list[Any] = []
    params = PbvsTrackingParams.model_validate(config.experiment.params)
    exp = PbvsTrackingExperiment(params, lambda rig: drivers.append(rig["pan_tilt"]))
    result = exp.run(RunContext(config, str(RIG_CAN)))
    driver, runner = drivers[0], exp.modules
    bus = {
        "lockstep": driver.lockstep and runner.lockstep,
        "frames_in": driver.counters["frames_in"],
        "bad": driver.counters.get("bad_frames", 0),
        "module_commands": runner.peer.counters["frames_in"],
        "module_bad": runner.peer.counters.get("bad_frames", 0),
    }
    return result, bus


@pytest.mark.skipif("powercube.pantilt" not in backends, reason="the PowerCube CAN driver is missing")
def test_regulates_through_the_powercube_can_driver() -> None:
    """The same law through CAN frames, in lockstep (the rig's ``clock: {type: sim}``): the
    driver's 100 Hz I/O cycles, the simulated modules and the world all in simulated time, at the
    camera's rate; deterministic, whatever the load of the machine."""
    result, bus = run_through_can(rig_config(RIG_CAN, duration_s=3.0))
    assert bus["lockstep"]
    # it really went through CAN: frames both ways, none malformed
    assert bus["frames_in"] > 50 and bus["bad"] == 0
    assert bus["module_commands"] > 50 and bus["module_bad"] == 0
    assert result.converged and result.reason == "converged"
    assert result.time_to_converge_s is not None and result.time_to_converge_s < 1.0  # the paper
    assert result.control_rate_hz == pytest.approx(30.3, abs=0.1)  # the camera's, in simulated time
    assert result.detections == result.iterations
    assert result.final_error_rad < 1.5 * BAND
    assert result.true_final_error_rad is not None and result.true_final_error_rad < 1.5 * BAND


@pytest.mark.skipif("powercube.pantilt" not in backends, reason="the PowerCube CAN driver is missing")
def test_lockstep_through_can_is_deterministic() -> None:
    """Two runs of the CAN rig in lockstep give the same trajectory, step for step."""
    runs = [run_through_can(rig_config(RIG_CAN, duration_s=1.0))[0] for _ in range(2)]
    a, b = ([(s.t, s.pan, s.tilt, s.delta_pan, s.delta_tilt) for s in r.steps] for r in runs)
    assert a == b and runs[0].time_to_converge_s == runs[1].time_to_converge_s


@pytest.mark.skipif("powercube.pantilt" not in backends, reason="the PowerCube CAN driver is missing")
def test_regulates_through_can_in_wall_time() -> None:
    """``clock: {type: wall}``: the driver's I/O thread, a module thread and the world stepping
    itself in real time, as with the real unit. Behaviour only (no timing: on a loaded machine
    the loop runs slower and threads stall): with watchdogs and reply timeouts of a second and a
    gain low enough for a slow loop, it converges into the band."""
    slow = {"watchdog_timeout_s": 1.0}
    config = rig_config(
        RIG_CAN,
        clock="wall",
        devices={"pan_tilt": {**slow, "params": {"reply_timeout_s": 1.0}}, "pan_tilt_sim": slow},
        law={"k_pan": 2.0, "k_tilt": 2.0},
        duration_s=15.0,
        simulated_modules={"watchdog_timeout_s": 1.0},
    )
    result, bus = run_through_can(config)
    assert not bus["lockstep"]
    assert bus["frames_in"] > 50 and bus["bad"] == 0 and bus["module_bad"] == 0
    assert result.converged, (result.reason, result.final_error_rad)
    assert result.true_final_error_rad is not None and result.true_final_error_rad < 1.5 * BAND


@pytest.mark.skipif("powercube.pantilt" not in backends, reason="the PowerCube CAN driver is missing")
def test_the_papers_rate_through_the_powercube_can_driver() -> None:
    """configs/pantilt_tof_tracking_paper.yaml (17.5 Hz, camera 18 Hz, k = 3, lockstep CAN): the
    paper's figures: < 0.02 rad in under a second, "about 15 control steps", no overshoot."""
    config = rig_config(RIG_CAN.with_name("pantilt_tof_tracking_paper.yaml"))
    result = run(config)
    assert result.converged and result.control_rate_hz == pytest.approx(17.5, rel=1e-6)
    assert result.time_to_converge_s is not None and result.time_to_converge_s < 1.0
    assert result.steps_to_converge is not None and 10 <= result.steps_to_converge <= 18
    # no overshoot of the true offsets; the measured offset may cross by detection noise, inside the band
    assert result.overshoot_rad == 0.0 and result.measured_crossing_rad < BAND
    assert result.true_final_error_rad is not None and result.true_final_error_rad < BAND


def test_depthservo_run_writes_result_and_figures(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = run_cli("run", str(RIG_SIM), "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "result.json").read_text())
    assert summary["converged"] is True
    assert summary["time_to_converge_s"] < 1.0 and summary["control_rate_hz"] >= 17.5
    assert summary["final_error_rad"] < BAND * 1.5
    for name in ("feature_trajectory.png", "cartesian_errors.png", "joint_angles.png", "trace.json"):
        assert (out / name).stat().st_size > 1000
