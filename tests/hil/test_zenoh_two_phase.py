"""Seed 001 over Zenoh: the simulated WAM + pan-tilt + Kinect served by one process, the two-phase
controller in another (the real command line, ``depthservo run`` on a rig whose transport is
zenoh: the generic controller service), reaches the accuracy of the same run in-process.

The reference (colour image and depth map at the target view) goes to the controller through the
service's ``retarget``; the controller's measurement carries the arm's joints (for the search
mode), read through the arm's proxy. 160x120, a start in view 10-15 cm / 30-40 deg away.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from depthservo.controllers.service import ControllerClient
from depthservo.hal.config import TransportConfig, parse_rig
from depthservo.hal.interfaces import Arm
from depthservo.hal.kinematics import so3_log, transform_inverse
from depthservo.hal.rig import build_rig
from depthservo.hal.transport import wire
from depthservo.hal.transport.session import open_session
from depthservo.hal.types import CameraIntrinsics, DepthFrame
from depthservo.tools.experiments.base import RunContext
from depthservo.tools.experiments.two_phase.params import TwoPhaseParams
from depthservo.tools.experiments.two_phase.run import TwoPhaseExperiment
from tests.hil import zenoh_fakes as zf

pytestmark = [pytest.mark.hil, pytest.mark.timeout(300)]
REPO = Path(__file__).resolve().parents[2]
CONFIG = REPO / "configs" / "wam_kinect_two_phase.yaml"
SEED = 2


def rigs(port: int, ctl_port: int, ns: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """(served rig, controller rig) of the seed-001 experiment split over Zenoh."""
    served = yaml.safe_load(CONFIG.read_text())
    served["simulation"]["seed"] = SEED
    served["devices"]["arm"]["watchdog_timeout_s"] = 0.5
    served["devices"]["camera"]["params"].update(width=160, height=120)
    served["controller"]["params"]["law"]["min_inliers"] = 6
    served["experiment"]["params"].update(
        seed=SEED, translation_m=[0.10, 0.15], rotation_deg=[30.0, 40.0], out_of_view_every=0
    )
    served["transport"] = {"type": "zenoh", "namespace": ns, "listen": [zf.endpoint(port)]}
    remote = json.loads(json.dumps(served))
    remote["name"] = served["name"] + "_remote"
    for key in ("simulation", "experiment"):
        remote.pop(key)
    remote["clock"] = {"type": "wall"}
    remote["devices"] = {
        "arm": {"kind": "arm", "backend": "zenoh.arm"},
        "camera": {"kind": "depth_camera", "backend": "zenoh.depth_camera", "mount": {"parent": "arm"}},
    }
    remote["transport"] = {
        "type": "zenoh", "namespace": ns, "connect": [zf.endpoint(port)], "listen": [zf.endpoint(ctl_port)],
    }
    return served, remote


def _spawn_server(config: Path, reference: Path, log_path: Path) -> subprocess.Popen[bytes]:
    out = open(log_path, "wb")  # noqa: SIM115 - closed by zf.kill
    proc = subprocess.Popen(
        [sys.executable, "-m", "tests.hil.two_phase_serve", str(config), "--reference-out", str(reference)],
        cwd=REPO, stdout=out, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    proc._log_file = out  # type: ignore[attr-defined]
    return proc


def _errors(goal_T_cam: np.ndarray) -> tuple[float, float]:
    return float(np.linalg.norm(goal_T_cam[:3, 3])), math.degrees(
        float(np.linalg.norm(so3_log(goal_T_cam[:3, :3])))
    )


def _query(session: Any, key: str) -> Any:
    for reply in session.get(key, timeout=5.0):
        if reply.ok is not None:
            return wire.decode_json(wire.decode(reply.ok.payload.to_bytes()))
    raise AssertionError(f"no reply on {key}")


def _camera_pose(remote: dict[str, Any]) -> np.ndarray:
    """base_T_camera of the served arm, read through its Zenoh proxy (another session)."""
    watcher = json.loads(json.dumps(remote))
    watcher["transport"].pop("listen")
    watcher["name"] = "watcher"
    watcher.pop("controller")
    with build_rig(parse_rig(watcher)) as rig:
        arm = rig["arm"]
        assert isinstance(arm, Arm)
        return arm.camera_pose().matrix


def _ready(client: ControllerClient) -> bool:
    try:
        return client.status()["state"] == "stopped"
    except Exception:
        return False


def test_two_phase_over_zenoh_reaches_the_in_process_accuracy(tmp_path: Path) -> None:
    ns = "hil_two_phase"
    port, ctl_port = zf.free_port(), zf.free_port()
    served, remote = rigs(port, ctl_port, ns)
    served_path, remote_path = tmp_path / "served.yaml", tmp_path / "remote.yaml"
    served_path.write_text(yaml.safe_dump(served))
    remote_path.write_text(yaml.safe_dump(remote))
    ref_path = tmp_path / "reference.npz"
    with zf.children() as procs:
        procs.append(_spawn_server(served_path, ref_path, tmp_path / "server.log"))
        procs.append(zf.spawn_cli("run", str(remote_path), log_path=tmp_path / "controller.log"))
        # meanwhile, the same experiment in-process (lockstep simulated time)
        local_config = parse_rig({**served, "transport": {"type": "local"}})
        assert local_config.experiment is not None
        experiment = TwoPhaseExperiment(TwoPhaseParams.model_validate(local_config.experiment.params))
        local = experiment.run(RunContext(local_config, "<in-process>", None))
        assert local.converged and local.success, local
        assert experiment.setup is not None
        goal_T_base = transform_inverse(experiment.setup.world_T_goal) @ experiment.setup.arm.world_T_base
        session = open_session(TransportConfig(connect=[zf.endpoint(port), zf.endpoint(ctl_port)]))
        try:
            assert zf.wait_for(ref_path.exists, 60.0, 0.05), (tmp_path / "server.log").read_text()[-2000:]
            time.sleep(0.2)
            ref = np.load(ref_path)
            client = ControllerClient(session, ns, "two_phase", timeout_s=5.0)
            statuses: list[dict[str, Any]] = []
            client.subscribe_status(statuses.append)
            assert zf.wait_for(lambda: _ready(client), 60.0, 0.1), (tmp_path / "controller.log").read_text()[
                -2000:
            ]
            info = _query(session, f"{ns}/camera/intrinsics")
            intr = CameraIntrinsics(
                info["fx"], info["fy"], info["cx"], info["cy"], info["width"], info["height"]
            )
            reference = DepthFrame(
                ref["depth"], intr, float(ref["timestamp"]), "reference", int(ref["sequence"]),
                color=ref["color"],
            )
            assert client.retarget(reference)["ok"]
            assert client.start()["state"] == "running"
            assert zf.wait_for(
                lambda: bool(statuses) and statuses[-1]["state"] in ("finished", "failed"), 200.0, 0.1
            ), statuses[-1:] or "no status"
            final = statuses[-1]
            assert final["state"] == "finished" and final["reason"] == "converged", final
            phases = {int(s.get("info", {}).get("phase_dense", 0)) for s in statuses if s.get("info")}
            assert phases == {0, 1}  # phase one, then phase two, over the wire too
            t_err, r_err = _errors(goal_T_base @ _camera_pose(remote))
        finally:
            session.close()
    t_local, r_local = local.final_translation_error_m, local.final_rotation_error_deg
    print(
        f"\nin-process: {t_local * 1e3:.2f} mm {r_local:.3f} deg after {local.iterations} iterations; "
        f"over Zenoh: {t_err * 1e3:.2f} mm {r_err:.3f} deg after {final['steps']} steps"
    )
    # the same accuracy as in-process: within 2 mm and 0.2 deg (plus 2 %) of its final errors
    assert abs(t_err - t_local) <= 2e-3 + 0.02 * t_local
    assert abs(r_err - r_local) <= 0.2 + 0.02 * r_local
