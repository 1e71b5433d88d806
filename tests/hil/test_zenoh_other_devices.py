"""Pan-tilt, wheeled base and IMU proxies against the simulated devices served by ``depthservo serve``
(the real command line, in another process)."""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from depthservo.hal.config import load_rig
from depthservo.hal.rig import build_rig
from depthservo.hal.transport.proxy import RemoteImu, RemotePanTilt, RemoteWheeledBase
from tests.hil import zenoh_fakes as zf
from tests.hil.timing import own_time_rate

pytestmark = [pytest.mark.hil, pytest.mark.timeout(60)]
NS = "hil_mobile"


def _rigs(tmp: Path, port: int) -> tuple[Path, Path]:
    served = {
        "name": "mobile_sim",
        "clock": {"type": "sim"},
        "simulation": {"seed": 0},
        "devices": {
            "pan_tilt": {"kind": "pan_tilt", "backend": "sim.pantilt", "watchdog_timeout_s": 0.1},
            "base": {
                "kind": "wheeled_base",
                "backend": "sim.kurt2",
                "params": {"slip_mean": 0.0, "slip_sigma": 0.0},
            },
            "imu": {
                "kind": "imu",
                "backend": "sim.imu",
                "params": {"noise": False},
                "mount": {"parent": "base"},
            },
        },
        "transport": {"type": "zenoh", "namespace": NS, "listen": [zf.endpoint(port)]},
    }
    remote = {
        "name": "mobile_remote",
        "clock": {"type": "wall"},
        "devices": {
            "pan_tilt": {"kind": "pan_tilt", "backend": "zenoh.pan_tilt"},
            "base": {"kind": "wheeled_base", "backend": "zenoh.wheeled_base"},
            "imu": {"kind": "imu", "backend": "zenoh.imu"},
        },
        "transport": {"type": "zenoh", "namespace": NS, "connect": [zf.endpoint(port)]},
    }
    (tmp / "served.yaml").write_text(yaml.safe_dump(served))
    (tmp / "remote.yaml").write_text(yaml.safe_dump(remote))
    return tmp / "served.yaml", tmp / "remote.yaml"


def _repeat(n: int, fn: Callable[[], Any]) -> list[Any]:
    """Call ``fn`` ``n`` times, 20 ms apart; what it returned."""
    out = []
    for _ in range(n):
        out.append(fn())
        time.sleep(0.02)
    return out


def test_pan_tilt_base_and_imu_proxies(tmp_path: Path) -> None:
    port = zf.free_port()
    served, remote = _rigs(tmp_path, port)
    with zf.children() as procs:
        procs.append(zf.spawn_cli("serve", str(served), log_path=tmp_path / "server.log"))
        rig = build_rig(load_rig(remote))
        try:
            rig.activate()
            pt, base, imu = rig["pan_tilt"], rig["base"], rig["imu"]
            assert isinstance(pt, RemotePanTilt) and isinstance(base, RemoteWheeledBase)
            assert isinstance(imu, RemoteImu)
            # the PW70's limits came over with the description
            assert pt.limits.q_max[0] == pytest.approx(7 * np.pi / 3) and pt.limits.qd_max[
                1
            ] == pytest.approx(4.1)
            # velocity mode (the rate in the device's own clock: the joint states' stamps), then the
            # watchdog stops it when commands stop
            def pan_tilt_sample() -> Any:
                pt.set_velocity(0.5, -0.3)
                return pt.joint_state()

            states = [js for js in _repeat(25, pan_tilt_sample)[5:] if np.all(js.velocity != 0.0)]
            rate = own_time_rate([js.timestamp for js in states], [js.position for js in states], 0.02)
            assert rate == pytest.approx([0.5, -0.3], rel=0.1)
            assert zf.wait_for(lambda: np.all(np.abs(pt.joint_state().velocity) < 1e-3), 1.0)
            # position mode
            pt.move_to(0.3, 0.2, speed=1.0)
            assert zf.wait_for(lambda: np.allclose(pt.joint_state().position, [0.3, 0.2], atol=2e-3), 3.0)
            # the base drives an arc; odometry and the IMU on it agree on the turn rate
            imu.read()  # drain

            def drive() -> Any:
                base.set_velocity(0.3, 0.5)
                return base.odometry(), imu.read()

            driven = _repeat(40, drive)
            odo = driven[-1][0]
            samples = [s for _, batch in driven for s in batch]
            assert odo.x > 0.1 and odo.yaw > 0.15
            assert odo.v == pytest.approx(0.3, abs=0.05) and odo.omega == pytest.approx(0.5, abs=0.08)
            assert all(b.timestamp > a.timestamp for a, b in itertools.pairwise(samples))
            # 100 Hz in the device's clock
            assert np.median(np.diff([s.timestamp for s in samples])) == pytest.approx(0.01, rel=0.05)
            gz = np.array([s.angular_velocity[2] for s in samples[-10:]])
            assert np.mean(gz) == pytest.approx(odo.omega, abs=0.08)
            assert zf.wait_for(
                lambda: abs(base.odometry().v) < 0.01, 2.0
            )  # watchdog, then the wheels' dynamics
        finally:
            rig.close()
