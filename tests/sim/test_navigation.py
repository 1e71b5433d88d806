"""Seed 004 in simulation: the paper's DVG on rendered corridor frames, and a shortened navigation
run through the command line (lockstep, 160x120).

The 61 m loop itself is ``depthservo run configs/kurt2_corridor_navigation.yaml`` and
``depthservo bench navigation`` (minutes on this machine, beyond the suite's budget)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from depthservo.estimation.dvg import ManhattanHeading
from depthservo.estimation.heading import DvgStatus
from depthservo.estimation.vp_gyro import VanishingPointDvg
from tests.cli import run_cli
from tests.sim.helpers import rig_config

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "kurt2_corridor_navigation.yaml"
MOUNT = {"translation": [0.10, 0.0, 0.45], "rpy_deg": [-90, 0, -90]}
DEVICES = {
    "base": {"kind": "wheeled_base", "backend": "sim.kurt2", "params": {"visual": False}},
    "camera": {
        "kind": "depth_camera",
        "backend": "sim.kinect",
        "params": {"width": 160, "height": 120, "noise": True, "rate_hz": 5.0},
        "mount": {"parent": "base", "transform": MOUNT},
    },
}
#: measured at 160x120 over 210 poses of this corridor: RMS 0.17 deg, largest 1.0 deg (paper DVG);
#: RMS 0.34 deg, largest 2.3 deg (normals). The bounds leave room for other seeds.
MAX_ERR_DEG, MAX_RMS_DEG = 1.5, 0.4


def test_dvgs_recover_known_yaws_on_rendered_corridor_frames(make_rig) -> None:
    rig = make_rig(rig_config("corridor", DEVICES, seed=4))
    base, cam = rig["base"], rig["camera"]
    b_T_c = rig.config.devices["camera"].mount.transform.matrix()
    vp, normals = VanishingPointDvg(b_T_c), ManhattanHeading(b_T_c[:3, :3])
    errs, nerrs, tried = [], [], 0
    for x in (2.5, 6.0, 9.5, 13.0):
        for yaw_deg in (-20.0, -8.0, 0.0, 6.0, 18.0):
            tried += 1
            base.teleport(x, 0.2, math.radians(yaw_deg))
            frame = cam.capture()
            r = vp.update(frame)
            if r.status is DvgStatus.FOUND:
                errs.append(math.degrees(r.yaw_rel) - yaw_deg)
            n = normals.update(frame)
            if n.ok:
                nerrs.append(math.degrees(n.yaw_rel) - yaw_deg)
    assert len(errs) >= 0.9 * tried and len(nerrs) >= 0.9 * tried
    assert max(abs(e) for e in errs) < MAX_ERR_DEG and float(np.sqrt(np.mean(np.square(errs)))) < MAX_RMS_DEG
    assert max(abs(e) for e in nerrs) < 2 * MAX_ERR_DEG


def test_shortened_loop_through_the_command_line(tmp_path: Path) -> None:
    """A 21 m loop (6 m x 4.5 m), stopped after 7 m and one turn: result.json has the issue's fields,
    the figures and the map are written, the DVG changes its reference once and the full filter's
    heading beats the encoders' and the filter without the DVG."""
    out = tmp_path / "nav"
    proc = run_cli(
        "run",
        str(CONFIG),
        "--out",
        str(out),
        "--resolution",
        "160x120",
        "--max-distance-m",
        "7",
        "--speed-m-s",
        "0.5",
        "--quiet",
        "--set",
        "simulation.options.length_x=6",
        "--set",
        "simulation.options.length_y=4.5",
        "--set",
        "experiment.params.methods=[encoders,encoders_imu,no_dvg,full]",
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "navigation:" in proc.stdout
    result = json.loads((out / "result.json").read_text())
    for key in (
        "distance_m",
        "frames",
        "end_error_m",
        "heading_rms_deg",
        "dvg_success_rate",
        "icp_rejected",
        "wall_time_s",
    ):
        assert key in result, key
    assert set(result["end_error_m"]) == {"encoders", "encoders_imu", "no_dvg", "full"}
    assert result["distance_m"] == pytest.approx(7.0, abs=0.3) and result["frames"] > 60
    assert result["dvg_success_rate"] > 0.6 and result["reference_changes"] == 1
    rms = result["heading_rms_deg"]
    assert rms["full"] < 1.0 and rms["full"] < rms["encoders"] and rms["full"] < rms["no_dvg"]
    assert result["end_error_m"]["full"] < result["end_error_m"]["encoders"]
    for name in ("heading.png", "trajectories.png", "map.png", "trace.json"):
        assert (out / name).stat().st_size > 1000, name
    head = (out / "map.ply").read_bytes()[:400].decode("ascii", errors="replace")
    assert head.startswith("ply\nformat binary_little_endian 1.0") and "element vertex" in head
