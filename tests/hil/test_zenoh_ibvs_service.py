"""Seed 003 across processes: the simulated PA-10 + Kinect served by ``depthservo serve``, the IBVS
controller (``ibvs_points``) served by ``depthservo run`` on a rig of Zenoh proxies (the generic
controller service), driven from this test: retarget with the desired features, start, watch.

The start pose and the desired features come from the paper's scenario (controllers/ibvs_scenario.py,
the desired features projected at the goal pose as with ``acquire_goal: false``), computed here on a
local copy of the simulated rig; the served arm starts there.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest
import yaml

from depthservo.controllers.service import ControllerClient
from depthservo.hal.config import TransportConfig, parse_rig
from depthservo.hal.interfaces import Arm, DepthCamera
from depthservo.hal.rig import build_rig
from depthservo.hal.transport.session import open_session
from depthservo.tools.experiments.ibvs_points.params import IbvsExperimentParams
from depthservo.tools.experiments.ibvs_points.setup import scenario_for, solve_poses
from tests.hil import zenoh_fakes as zf

pytestmark = [pytest.mark.hil, pytest.mark.timeout(180)]
NS = "hil_ibvs"
ROOT = Path(__file__).resolve().parents[2]


def _served_rig(port: int) -> tuple[dict[str, Any], Any, list[list[float]], list[float]]:
    """The served rig (arm at the scenario's start pose) and the reference (pixels, depths)."""
    data = yaml.safe_load((ROOT / "configs" / "pa10_kinect_ibvs_sim.yaml").read_text())
    data["devices"]["camera"]["params"].update(width=320, height=240)
    data["devices"]["arm"]["watchdog_timeout_s"] = 0.5  # a loaded machine delays commands
    exp = IbvsExperimentParams.model_validate(data["experiment"]["params"])
    local = build_rig(parse_rig({k: v for k, v in data.items() if k not in ("controller", "experiment")}))
    try:
        arm, camera = cast(Arm, local["arm"]), cast(DepthCamera, local["camera"])
        sc = scenario_for(exp, camera)
        poses = solve_poses(arm, sc, exp)
        pixels, depths = sc.project(sc.world_T_goal_camera)
    finally:
        local.close()
    served = {k: data[k] for k in ("name", "clock", "simulation", "devices")}
    served["devices"]["arm"]["params"]["initial_q"] = [float(q) for q in poses.q_start]
    served["transport"] = {"type": "zenoh", "namespace": NS, "listen": [zf.endpoint(port)]}
    controller = dict(data["controller"])
    controller["params"] = {**controller["params"], "period_s": 0.1}
    controller["params"]["law"] = {**controller["params"]["law"], "gain": 1.5}  # wall time: keep it short
    remote = {
        "name": "ibvs_remote",
        "clock": {"type": "wall"},
        "devices": {
            "arm": {"kind": "arm", "backend": "zenoh.arm"},
            "camera": {"kind": "depth_camera", "backend": "zenoh.depth_camera",
                       "mount": data["devices"]["camera"]["mount"]},
        },
        "controller": controller,
        "transport": {"type": "zenoh", "namespace": NS, "connect": [zf.endpoint(port)]},
    }
    return served, remote, np.asarray(pixels).tolist(), np.asarray(depths).tolist()


def test_ibvs_controller_service_converges_on_served_devices(tmp_path: Path) -> None:
    port = zf.free_port()
    served, remote, pixels, depths = _served_rig(port)
    (tmp_path / "served.yaml").write_text(yaml.safe_dump(served))
    (tmp_path / "remote.yaml").write_text(yaml.safe_dump(remote))
    with zf.children() as procs:
        procs.append(zf.spawn_cli("serve", str(tmp_path / "served.yaml"), log_path=tmp_path / "server.log"))
        procs.append(zf.spawn_cli("run", str(tmp_path / "remote.yaml"), log_path=tmp_path / "controller.log"))
        session = open_session(TransportConfig(type="zenoh", namespace=NS, connect=[zf.endpoint(port)]))
        try:
            client = ControllerClient(session, NS, "ibvs_points", timeout_s=5.0)
            statuses: list[dict[str, Any]] = []
            client.subscribe_status(statuses.append)

            def ready() -> bool:
                try:
                    return client.status()["state"] == "stopped"
                except Exception:
                    return False

            assert zf.wait_for(ready, 60.0, 0.1), (tmp_path / "controller.log").read_text()[-3000:]
            assert client.retarget({"pixels": pixels, "depths": depths})["ok"]
            assert client.start()["state"] == "running"
            assert zf.wait_for(
                lambda: bool(statuses) and statuses[-1]["state"] in ("finished", "failed"), 120.0, 0.1
            ), statuses[-1:] or "no status"
        finally:
            session.close()
    final = statuses[-1]
    assert final["state"] == "finished" and final["reason"] == "converged", final
    assert final["info"]["residual"] < 0.5  # px, the policy's floor
    running = [s["status"] for s in statuses[:-1] if s["state"] == "running" and s["status"] != "idle"]
    assert running and all(status == "ok" for status in running), set(running)
