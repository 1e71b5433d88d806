"""Device and controller in different processes: killing either is handled, restarting recovers.

Processes: the device server (fake Viper + fake camera, simulated time owned by the server), a
controller service (a depth servo on joint 1, tests/hil/zenoh_fakes.py ``control``) and this test.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from depthservo.controllers.service import ControllerClient
from depthservo.hal.config import TransportConfig, load_rig
from depthservo.hal.errors import DeviceLost
from depthservo.hal.interfaces import LifecycleState
from depthservo.hal.rig import build_rig
from depthservo.hal.transport import wire
from depthservo.hal.transport.proxy import RemoteDepthCamera
from depthservo.hal.transport.session import DeviceKeys, open_session
from tests.hil import zenoh_fakes as zf

pytestmark = [pytest.mark.hil, pytest.mark.timeout(90)]


class Statuses:
    """Every status a controller service publishes."""

    def __init__(self, client: ControllerClient) -> None:
        self.items: list[dict[str, Any]] = []
        self.sub = client.subscribe_status(self.items.append)

    def last(self) -> dict[str, Any]:
        return self.items[-1] if self.items else {}


def _start(tmp: Path, ns: str, procs: list[Any], *, target: float) -> dict[str, Any]:
    dev_port, ctl_port = zf.free_port(), zf.free_port()
    served = zf.served_config(tmp / "served.yaml", ns, dev_port)
    remote = zf.remote_config(tmp / "controller.yaml", ns, dev_port, listen_port=ctl_port)
    procs.append(zf.spawn("serve", str(served), log_path=tmp / "server.log"))
    procs.append(
        zf.spawn(
            "control", str(remote), "--autostart", "--target", str(target), log_path=tmp / "controller.log"
        )
    )
    session = open_session(TransportConfig(connect=[zf.endpoint(dev_port), zf.endpoint(ctl_port)]))
    client = ControllerClient(session, ns, "servo")
    return {
        "dev_port": dev_port,
        "ctl_port": ctl_port,
        "served": served,
        "session": session,
        "client": client,
        "statuses": Statuses(client),
    }


def test_killing_the_controller_lets_the_arm_watchdog_stop_it(tmp_path: Path) -> None:
    ns = "hil_kill_ctl"
    with zf.children() as procs:
        env = _start(tmp_path, ns, procs, target=0.2)  # far away: the arm keeps moving at 0.3 rad/s
        session: zenoh.Session = env["session"]
        try:
            states: list[tuple[float, np.ndarray]] = []

            def on_state(sample: zenoh.Sample) -> None:
                js = wire.decode_joint_state(wire.decode(sample.payload.to_bytes()))
                states.append((time.monotonic(), js.velocity.copy()))

            sub = session.declare_subscriber(DeviceKeys(ns, "arm").state("joint_state"), on_state)
            assert zf.wait_for(lambda: bool(states) and abs(states[-1][1][0]) > 0.25, 20.0), (
                f"the controller never moved the arm: {env['statuses'].last()}"
            )
            assert env["statuses"].last().get("state") == "running"
            t_kill = time.monotonic()
            procs[1].kill()
            moving_at_kill = [v for t, v in states if t < t_kill][-1]
            assert abs(moving_at_kill[0]) > 0.25
            # the arm stops by itself (its watchdog: nobody else commands it) and stays stopped; how
            # soon is a latency of the machine, printed here (the exact bound is the watchdog's own
            # lockstep test, tests/conformance.py)
            assert zf.wait_for(lambda: np.all(states[-1][1] == 0), 10.0), "the arm never stopped"
            n = len(states)
            assert zf.wait_for(lambda: len(states) > n + 5, 10.0)
            after = [(t, v) for t, v in states if t >= t_kill]
            zero_from = next(i for i in range(len(after)) if all(np.all(v == 0) for _, v in after[i:]))
            print(f"\nstopped {(after[zero_from][0] - t_kill) * 1e3:.1f} ms after the kill")
            sub.undeclare()
            health = list(session.get(DeviceKeys(ns, "arm").query("health"), timeout=2.0))
            counters = wire.decode_json(wire.decode(health[0].ok.payload.to_bytes()))["counters"]
            assert counters.get("watchdog_stops", 0) >= 1
        finally:
            session.close()


def test_device_loss_is_reported_at_once_and_proxy_and_controller_recover(tmp_path: Path) -> None:
    ns = "hil_kill_dev"
    with zf.children() as procs:
        env = _start(tmp_path, ns, procs, target=0.8)
        session: zenoh.Session = env["session"]
        statuses: Statuses = env["statuses"]
        client: ControllerClient = env["client"]
        monitor = build_rig(load_rig(zf.remote_config(tmp_path / "monitor.yaml", ns, env["dev_port"])))
        try:
            monitor.activate()
            cam = monitor["camera"]
            assert isinstance(cam, RemoteDepthCamera)

            def depth() -> float:
                return float(np.mean(cam.read(timeout=1.0).depth))

            def converged_to(z: float) -> bool:
                st = statuses.last()
                return st.get("state") == "running" and abs(depth() - z) < 0.005

            assert zf.wait_for(lambda: converged_to(0.8), 20.0, 0.05), statuses.last()
            # re-target through the service: the running controller follows the new reference
            assert client.retarget(0.9)["ok"]
            assert zf.wait_for(lambda: converged_to(0.9), 10.0, 0.05), statuses.last()

            # kill the device process: the proxy learns it (printed: how soon, a latency of the
            # machine and of Zenoh's liveliness), reads raise DeviceLost
            t_kill = time.monotonic()
            procs[0].kill()
            assert zf.wait_for(lambda: cam.health().state == LifecycleState.ERROR, 1.0, 0.002)
            assert cam.link.lost_at is not None and cam.link.lost_at >= t_kill
            print(f"\nloss reported {(cam.link.lost_at - t_kill) * 1e3:.1f} ms after the kill")
            with pytest.raises(DeviceLost):
                cam.read(timeout=1.0)
            assert zf.wait_for(lambda: statuses.last().get("state") == "holding", 3.0)
            assert statuses.last()["status"] == "device_lost"

            # restart it: the proxy and the running controller recover by themselves
            procs[0] = zf.spawn("serve", str(env["served"]), log_path=tmp_path / "server2.log")
            assert zf.wait_for(lambda: not cam.link.lost, 20.0, 0.05)
            assert cam.health().state == LifecycleState.ACTIVE
            assert depth() > 0.95  # a fresh device, back at its initial pose
            steps = statuses.last()["steps"]
            assert zf.wait_for(lambda: converged_to(0.9), 20.0, 0.05), statuses.last()
            assert statuses.last()["steps"] > steps
            assert client.status()["counters"].get("device_lost", 0) >= 1

            # stop and start through the service
            assert client.stop()["state"] == "stopped"
            assert client.retarget(0.8)["ok"]
            time.sleep(0.3)
            assert abs(depth() - 0.9) < 0.005  # stopped: still where it was
            assert client.start()["state"] == "running"
            assert zf.wait_for(lambda: converged_to(0.8), 10.0, 0.05), statuses.last()
        finally:
            monitor.close()
            session.close()
