"""Seed 000 hardware-in-the-loop: the simulated Viper 650 + Kinect served by one process, the dense
depth law in another, over Zenoh on loopback, reaches the accuracy of the same run in-process.

The server process sets the experiment up as the in-process demo does (the reference depth map Z*
at the desired pose, then the seeded initial displacement), runs the simulation in real time and
answers the ground-truth pose error; the controller process gets Z* through the service's
``retarget`` (a depth frame over the wire), is started through ``start`` and servoes until the
camera twist stays below the demo's convergence thresholds. The controller process is the real
command line, ``depthservo run`` on a rig whose transport is zenoh.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from depthservo.controllers.service import ControllerClient
from depthservo.hal.config import TransportConfig, parse_rig
from depthservo.hal.kinematics import so3_log
from depthservo.hal.transport import wire
from depthservo.hal.transport.session import open_session
from depthservo.hal.types import CameraIntrinsics, DepthFrame
from depthservo.tools.experiments.base import RunContext
from depthservo.tools.experiments.dense_servo.params import DenseServoParams
from depthservo.tools.experiments.dense_servo.run import DenseServoExperiment
from tests.hil import zenoh_fakes as zf

pytestmark = [pytest.mark.hil, pytest.mark.timeout(120)]
W, H = 160, 120


def _errors(goal_T_cam: np.ndarray) -> tuple[float, float]:
    return float(np.linalg.norm(goal_T_cam[:3, 3])), math.degrees(
        float(np.linalg.norm(so3_log(goal_T_cam[:3, :3])))
    )


def test_seed000_over_zenoh_reaches_the_in_process_accuracy(tmp_path: Path) -> None:
    ns = "hil_seed000"
    port, ctl_port = zf.free_port(), zf.free_port()
    served, remote = zf.seed000_rigs(port, ns, W, H, noise=False)
    remote["transport"]["listen"] = [zf.endpoint(ctl_port)]
    served_path, remote_path = tmp_path / "served.yaml", tmp_path / "remote.yaml"
    served_path.write_text(yaml.safe_dump(served))
    remote_path.write_text(yaml.safe_dump(remote))
    ref_path = tmp_path / "reference.npz"
    with zf.children() as procs:
        procs.append(
            zf.spawn(
                "seed000-serve",
                str(served_path),
                "--reference-out",
                str(ref_path),
                log_path=tmp_path / "server.log",
            )
        )
        # the controller is the real command line: `depthservo run` on a rig with transport zenoh
        procs.append(zf.spawn_cli("run", str(remote_path), log_path=tmp_path / "controller.log"))
        # meanwhile, the same experiment in-process (lockstep simulated time)
        local_config = parse_rig({**served, "transport": {"type": "local"}})
        local = DenseServoExperiment(DenseServoParams(seed=0)).run(
            RunContext(local_config, "<in-process>", tmp_path / "in_process")
        )
        assert local.converged and local.success, local
        session = open_session(TransportConfig(connect=[zf.endpoint(port), zf.endpoint(ctl_port)]))
        try:
            assert zf.wait_for(ref_path.exists, 30.0, 0.05), (tmp_path / "server.log").read_text()[-2000:]
            assert zf.wait_for(lambda: _loadable(ref_path), 10.0, 0.05)  # written completely
            ref = np.load(ref_path)
            client = ControllerClient(session, ns, "dense_depth", timeout_s=5.0)
            statuses: list[dict[str, Any]] = []
            client.subscribe_status(statuses.append)
            assert zf.wait_for(lambda: _ready(client), 30.0, 0.1), (tmp_path / "controller.log").read_text()[
                -2000:
            ]
            info = _query(session, f"{ns}/camera/intrinsics")
            intr = CameraIntrinsics(
                info["fx"], info["fy"], info["cx"], info["cy"], info["width"], info["height"]
            )
            reference = DepthFrame(
                ref["depth"], intr, float(ref["timestamp"]), "reference", int(ref["sequence"])
            )
            assert client.retarget(reference)["ok"]
            t0 = time.monotonic()
            assert client.start()["state"] == "running"
            assert zf.wait_for(
                lambda: bool(statuses) and statuses[-1]["state"] in ("finished", "failed"), 60.0, 0.1
            ), statuses[-1:] or "no status"
            wall = time.monotonic() - t0
            final = statuses[-1]
            assert final["state"] == "finished", final
            assert final["reason"] == "converged", final
            t_err, r_err = _errors(np.array(_query(session, f"{ns}/truth/goal_T_camera")))
        finally:
            session.close()
    t_local, r_local = local.final_translation_error_m, local.final_rotation_error_deg
    print(
        f"\nin-process: {t_local * 1e3:.2f} mm {r_local:.3f} deg after {local.iterations} iterations; "
        f"over Zenoh: {t_err * 1e3:.2f} mm {r_err:.3f} deg after {final['steps']} steps, {wall:.1f} s"
    )
    # the same accuracy as in-process: within 2 mm and 0.2 deg (plus 2 %) of its final errors
    assert abs(t_err - t_local) <= 2e-3 + 0.02 * t_local
    assert abs(r_err - r_local) <= 0.2 + 0.02 * r_local


def _loadable(path: Path) -> bool:
    try:
        with np.load(path) as data:
            return "depth" in data.files
    except (OSError, ValueError, EOFError):
        return False


def _query(session: Any, key: str) -> Any:
    for reply in session.get(key, timeout=5.0):
        if reply.ok is not None:
            return wire.decode_json(wire.decode(reply.ok.payload.to_bytes()))
    raise AssertionError(f"no reply on {key}")


def _ready(client: ControllerClient) -> bool:
    try:
        return client.status()["state"] == "stopped"
    except Exception:
        return False
