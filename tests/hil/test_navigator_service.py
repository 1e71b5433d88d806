"""The seed-004 navigator as a Zenoh service across processes: a simulated KURT2, IMU and Kinect in
the corridor served by ``depthservo serve`` (one process, real time), the navigator by
``depthservo run`` on a rig with ``transport: zenoh`` (another process) subscribing to them, and
this test driving the base and reading the pose the navigator publishes with its status."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import pytest
import yaml

from depthservo.controllers.service import ControllerClient
from depthservo.hal.config import TransportConfig, load_rig
from depthservo.hal.rig import build_rig
from depthservo.hal.transport.session import open_session
from tests.hil import zenoh_fakes as zf

pytestmark = [pytest.mark.hil, pytest.mark.timeout(180)]
NS = "hil_nav"
MOUNT = {"translation": [0.10, 0.0, 0.45], "rpy_deg": [-90, 0, -90]}


def _rigs(tmp: Path, port: int, ctl_port: int) -> tuple[Path, Path, Path]:
    served = {
        "name": "kurt2_served",
        "clock": {"type": "sim"},
        "simulation": {"scene": "corridor", "seed": 4, "physics_dt": 0.01},
        "devices": {
            "base": {
                "kind": "wheeled_base",
                "backend": "sim.kurt2",
                "params": {"slip_mean": 0.0, "slip_sigma": 0.0, "visual": False},
                "watchdog_timeout_s": 0.5,
            },
            "imu": {
                "kind": "imu",
                "backend": "sim.imu",
                "params": {"rate_hz": 100},
                "mount": {"parent": "base", "transform": {"translation": [0.0, 0.0, 0.15]}},
            },
            "camera": {
                "kind": "depth_camera",
                "backend": "sim.kinect",
                "params": {"width": 160, "height": 120, "rate_hz": 5.0},
                "mount": {"parent": "base", "transform": MOUNT},
            },
        },
        "transport": {"type": "zenoh", "namespace": NS, "listen": [zf.endpoint(port)]},
    }
    remote = {
        "name": "kurt2_navigator",
        "clock": {"type": "wall"},
        "devices": {
            "base": {"kind": "wheeled_base", "backend": "zenoh.wheeled_base"},
            "imu": {"kind": "imu", "backend": "zenoh.imu"},
            "camera": {"kind": "depth_camera", "backend": "zenoh.depth_camera"},
        },
        "controller": {
            "type": "navigator",
            "devices": {"base": "base", "imu": "imu", "camera": "camera"},
            "params": {"law": {"standstill_s": 1.0}},
        },
        "transport": {
            "type": "zenoh",
            "namespace": NS,
            "connect": [zf.endpoint(port)],
            "listen": [zf.endpoint(ctl_port)],
        },
    }
    driver = {
        "name": "driver",
        "clock": {"type": "wall"},
        "devices": {"base": {"kind": "wheeled_base", "backend": "zenoh.wheeled_base"}},
        "transport": {
            "type": "zenoh",
            "namespace": NS,
            "connect": [zf.endpoint(port), zf.endpoint(ctl_port)],
        },
    }
    paths = tmp / "served.yaml", tmp / "navigator.yaml", tmp / "driver.yaml"
    for path, data in zip(paths, (served, remote, driver), strict=True):
        path.write_text(yaml.safe_dump(data))
    return paths


def test_navigator_service_tracks_a_served_base(tmp_path: Path) -> None:
    port, ctl_port = zf.free_port(), zf.free_port()
    served, navigator, driver = _rigs(tmp_path, port, ctl_port)
    with zf.children() as procs:
        procs.append(zf.spawn_cli("serve", str(served), "--activate", log_path=tmp_path / "server.log"))
        procs.append(zf.spawn_cli("run", str(navigator), log_path=tmp_path / "navigator.log"))
        session = open_session(TransportConfig(connect=[zf.endpoint(port), zf.endpoint(ctl_port)]))
        rig = None
        try:
            client = ControllerClient(session, NS, "navigator", timeout_s=5.0)
            statuses: list[dict[str, Any]] = []
            client.subscribe_status(statuses.append)
            assert zf.wait_for(lambda: _state(client) == "stopped", 60.0, 0.2), _log(tmp_path)
            assert client.retarget({"x": 0.0, "y": 0.0, "yaw": 0.0})["ok"]
            assert client.start()["state"] == "running"
            # the base stands still while the navigator measures the gyro bias (1 s)
            assert zf.wait_for(
                lambda: bool(statuses) and statuses[-1]["info"].get("calibrated") == 1.0, 30.0, 0.1
            ), statuses[-1:] or _log(tmp_path)
            rig = build_rig(load_rig(driver))
            rig.activate()
            base = rig["base"]
            odo0 = base.odometry()
            t_end = time.monotonic() + 4.0
            while time.monotonic() < t_end:  # about 1 m straight down the corridor, then a slight turn
                base.set_velocity(0.3, 0.1 if time.monotonic() > t_end - 1.5 else 0.0)
                time.sleep(0.05)
            base.stop()
            time.sleep(1.0)  # the navigator catches up with the last samples and frames
            odo = base.odometry()
            truth = (odo.x - odo0.x, odo.y - odo0.y, odo.yaw - odo0.yaw)  # no slip: odometry = truth
            info = statuses[-1]["info"]
            assert statuses[-1]["state"] == "running", statuses[-1]
            assert math.hypot(truth[0], truth[1]) > 0.5
            assert info["x"] == pytest.approx(truth[0], abs=0.15) and info["y"] == pytest.approx(
                truth[1], abs=0.15
            )
            assert math.degrees(abs(info["yaw"] - truth[2])) < 3.0
            assert info["frames"] > 10 and info["dvg_used"] > 0
            assert client.stop()["state"] == "stopped"
        finally:
            if rig is not None:
                rig.close()
            session.close()


def _state(client: ControllerClient) -> str | None:
    try:
        return str(client.status()["state"])
    except Exception:
        return None


def _log(tmp: Path) -> str:
    return "".join(
        (tmp / n).read_text()[-1500:] for n in ("server.log", "navigator.log") if (tmp / n).exists()
    )
