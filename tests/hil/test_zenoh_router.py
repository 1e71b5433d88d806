"""The multi-machine layout of docs/zenoh_transport.md on one machine: a Zenoh router process, the
device server, the controller service and a viewer, each a *client* of the router.

The devices (a simulated PW70 pan-tilt carrying the ToF camera, sphere 20 deg off in pan and tilt)
are served by ``depthservo serve``; the PBVS controller (seed 002) runs as ``depthservo run`` on a
rig of Zenoh proxies, i.e. the generic controller service; the viewer (this test) watches the
controller's status and the camera's frames through the router and starts the run. Nothing is
peer-to-peer: every process connects to the router only.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
import yaml

from depthservo.controllers.service import ControllerClient
from depthservo.hal.config import TransportConfig, load_rig
from depthservo.hal.rig import build_rig
from depthservo.hal.transport.session import open_session
from tests.hil import zenoh_fakes as zf

pytestmark = [pytest.mark.hil, pytest.mark.timeout(120)]
NS = "hil_router"
ROOT = Path(__file__).resolve().parents[2]


def _rigs(tmp: Path, router: str) -> tuple[Path, Path]:
    sim = yaml.safe_load((ROOT / "configs" / "pantilt_tof_tracking_sim.yaml").read_text())
    client = {"type": "zenoh", "namespace": NS, "mode": "client", "connect": [router]}
    served = {k: sim[k] for k in ("name", "clock", "simulation", "devices")}
    # The unit's 0.1 s watchdog keeps a slow (loaded) controller stable: a command moves the unit for
    # at most 0.1 s, so k * 0.1 < 1 with the gains below (a longer watchdog with k = 7 oscillates).
    served["devices"]["pan_tilt"]["watchdog_timeout_s"] = 0.1
    served["transport"] = client
    remote = {
        "name": "pbvs_remote",
        "clock": {"type": "wall"},
        "devices": {
            "pan_tilt": {"kind": "pan_tilt", "backend": "zenoh.pan_tilt"},
            "camera": {
                "kind": "depth_camera", "backend": "zenoh.depth_camera", "mount": {"parent": "pan_tilt"}
            },
        },
        "controller": {**sim["controller"]},
        "transport": client,
    }
    # the paper's hold band held for 0.5 s ends the run; generous budgets for a loaded machine
    remote["controller"]["params"]["policy"] = {"time_budget_s": 60.0, "hold_converged_steps": 10}
    remote["controller"]["params"]["law"].update(k_pan=4.0, k_tilt=4.0)
    (tmp / "served.yaml").write_text(yaml.safe_dump(served))
    (tmp / "remote.yaml").write_text(yaml.safe_dump(remote))
    return tmp / "served.yaml", tmp / "remote.yaml"


def test_device_controller_and_viewer_as_clients_of_a_router(tmp_path: Path) -> None:
    port = zf.free_port()
    router = zf.endpoint(port)
    served, remote = _rigs(tmp_path, router)
    with zf.children() as procs:
        log = tmp_path / "router.log"
        procs.append(zf.spawn("router", "--port", str(port), log_path=log))
        assert zf.wait_for(lambda: '"router"' in log.read_text(), 30.0, 0.05), log.read_text()
        procs.append(zf.spawn_cli("serve", str(served), "--activate", log_path=tmp_path / "server.log"))
        procs.append(zf.spawn_cli("run", str(remote), log_path=tmp_path / "controller.log"))
        viewer = TransportConfig(type="zenoh", namespace=NS, mode="client", connect=[router])
        session = open_session(viewer)
        frames: list[Any] = []
        try:
            client = ControllerClient(session, NS, "pbvs_tracking", timeout_s=5.0)
            statuses: list[dict[str, Any]] = []
            client.subscribe_status(statuses.append)
            session.declare_subscriber(f"{NS}/camera/depth", lambda sample: frames.append(sample))

            def ready() -> bool:
                try:
                    return client.status()["state"] in ("stopped", "running")
                except Exception:
                    return False

            assert zf.wait_for(ready, 60.0, 0.1), (tmp_path / "controller.log").read_text()[-3000:]
            assert client.retarget({"x": 0.0, "y": 0.0})["ok"]  # the sphere on the optical axis
            assert client.start()["state"] == "running"
            assert zf.wait_for(
                lambda: bool(statuses) and statuses[-1]["state"] in ("finished", "failed"), 60.0, 0.1
            ), statuses[-1:] or "no status"
            final = statuses[-1]
            assert final["state"] == "finished" and final["reason"] == "converged", final
            assert abs(final["info"]["delta_pan"]) < 0.02 and abs(final["info"]["delta_tilt"]) < 0.02
            assert frames, "the viewer saw no camera frame through the router"
        finally:
            session.close()
        # the unit really turned (read through the router by a fresh proxy)
        rig = build_rig(load_rig(remote))
        try:
            rig.activate()
            pan, tilt = rig["pan_tilt"].joint_state().position
        finally:
            rig.close()
    assert pan == pytest.approx(math.radians(-19), abs=math.radians(3))
    assert tilt == pytest.approx(math.radians(-19), abs=math.radians(3))
