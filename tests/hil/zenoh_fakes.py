"""Test-only fakes and helpers for the Zenoh hardware-in-the-loop tests (never imported by library code).

Run as a module in a child process (cwd = repository root)::

    python -m tests.hil.zenoh_fakes serve CONFIG [serve options]     # the device server, with fakes
    python -m tests.hil.zenoh_fakes control CONFIG --target 0.8     # a controller service

The fake rig: ``test.fake_arm`` (a Viper 650 model whose joints integrate the commanded velocity
exactly, in simulated time stepped by the server) and ``test.fake_camera`` (a fronto-parallel plane
whose depth is ``z0 + gain * (q1 - q1_initial)``, so that joint 1 servoes the depth).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field

from depthservo.hal.clock import SimClock
from depthservo.hal.interfaces import Arm, DepthCamera, MotionDevice
from depthservo.hal.registry import backends
from depthservo.hal.robot_models import MODELS, VIPER_REST_Q
from depthservo.hal.types import CameraIntrinsics, DepthFrame, JointState

REPO = Path(__file__).resolve().parents[2]
log = logging.getLogger("zenoh_fakes")


# -- fake devices -------------------------------------------------------------------------------------
class FakeWorld:
    """Steps the fake devices of one rig in 1 ms sub-steps when the SimClock is advanced."""

    DT = 0.001

    def __init__(self, clock: SimClock) -> None:
        self.clock = clock
        self.devices: list[FakeArm] = []
        self.time = clock.now()
        clock.set_stepper(self.step_to)

    def step_to(self, t: float) -> None:
        while self.time < t - 1e-12:
            t1 = min(self.time + self.DT, t)
            for dev in self.devices:
                dev.integrate(t1 - self.time)
            self.time = t1
            self.clock.set(t1)
            for dev in self.devices:
                dev.poll()


def _world(ctx: Any) -> FakeWorld | None:
    if not isinstance(ctx.clock, SimClock):
        return None
    return ctx.resource("fake.world", lambda: FakeWorld(ctx.clock))  # type: ignore[no-any-return]


class FakeArm(Arm):
    """Ideal joints: q integrates the commanded velocity; the velocity read back is the command."""

    class Params(BaseModel):
        model_config = ConfigDict(extra="forbid")
        initial_q: list[float] | None = Field(None, description="initial joints (rad)")

    def __init__(self, name: str, clock: Any, q0: Any = None, watchdog_timeout: float = 0.1) -> None:
        super().__init__(name, MODELS["viper650"](), clock, watchdog_timeout)
        self.q = np.array(q0 if q0 is not None else VIPER_REST_Q, dtype=float)
        self.qd = np.zeros(6)

    @classmethod
    def build(cls, name: str, params: Params, ctx: Any) -> FakeArm:
        arm = cls(name, ctx.clock, params.initial_q, ctx.watchdog_timeout_s)
        world = _world(ctx)
        if world is not None:
            world.devices.append(arm)
        return arm

    def integrate(self, dt: float) -> None:
        self.q = self.q + self.qd * dt

    def _read_joint_state(self) -> JointState:
        return JointState(self.q.copy(), self.qd.copy(), self.clock.now())

    def _write_joint_velocity(self, qd: np.ndarray) -> None:
        self.qd = np.array(qd, dtype=float)


class FakeCamera(DepthCamera):
    """A plane at depth z0 + gain * (q1 - q1_initial) of the arm named ``arm`` (or z0 without one)."""

    kind: ClassVar[str] = "depth_camera"

    class Params(BaseModel):
        model_config = ConfigDict(extra="forbid")
        width: int = Field(32, gt=0)
        height: int = Field(24, gt=0)
        z0: float = Field(1.0, gt=0)
        gain: float = Field(0.5, description="depth change per radian of joint 1 (m/rad)")
        arm: str | None = Field(None, description="the fake arm whose joint 1 moves the plane")
        rate_hz: float = Field(30.0, gt=0)

    def __init__(self, name: str, params: Params, clock: Any, arm: FakeArm | None) -> None:
        super().__init__(name, clock)
        w, h = params.width, params.height
        self.params = params
        self.arm = arm
        self.q1_0 = float(arm.q[0]) if arm is not None else 0.0
        self._intr = CameraIntrinsics(w * 0.9, w * 0.9, w / 2 - 0.5, h / 2 - 0.5, w, h)
        self._seq = 0
        self._last_k = -1
        self._last: DepthFrame | None = None

    @classmethod
    def build(cls, name: str, params: Params, ctx: Any) -> FakeCamera:
        arm = ctx.devices.get(params.arm) if params.arm else None
        return cls(name, params, ctx.clock, arm)

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intr

    @property
    def rate_hz(self) -> float:
        return self.params.rate_hz

    def _read_frame(self, timeout: float | None) -> DepthFrame:
        now = self.clock.now()
        k = int(now * self.params.rate_hz + 1e-6)
        if self._last is not None and k == self._last_k:
            return self._last
        z = self.params.z0
        if self.arm is not None:
            z += self.params.gain * (float(self.arm.q[0]) - self.q1_0)
        depth = np.full(self._intr.shape, max(z, 0.05), dtype=np.float32)
        self._seq += 1
        self._last_k = k
        self._last = DepthFrame(depth, self._intr, now, "camera", self._seq)
        return self._last


#: The fake backends as a catalogue: child processes of the real command line find them through
#: the DEPTHSERVO_BACKENDS environment variable (see hal/registry.py).
BACKENDS = {
    "test.fake_arm": "tests.hil.zenoh_fakes:FakeArm",
    "test.fake_camera": "tests.hil.zenoh_fakes:FakeCamera",
}


def register_fakes() -> None:
    for name, target in BACKENDS.items():
        if name not in backends:
            backends.register(name, target)


# -- configs, ports, processes --------------------------------------------------------------------------
def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def served_config(
    path: Path, namespace: str, port: int, *, transport: dict[str, Any] | None = None, watchdog_s: float = 0.1
) -> Path:
    cfg = {
        "name": "fake_rig",
        "clock": {"type": "sim"},
        "devices": {
            "arm": {"kind": "arm", "backend": "test.fake_arm", "watchdog_timeout_s": watchdog_s},
            "camera": {
                "kind": "depth_camera",
                "backend": "test.fake_camera",
                "params": {"arm": "arm"},
                "mount": {"parent": "arm"},
            },
        },
        "transport": {
            "type": "zenoh",
            "namespace": namespace,
            "listen": [endpoint(port)],
            **(transport or {}),
        },
    }
    path.write_text(yaml.safe_dump(cfg))
    return path


def remote_config(
    path: Path,
    namespace: str,
    port: int,
    *,
    transport: dict[str, Any] | None = None,
    listen_port: int | None = None,
) -> Path:
    tr: dict[str, Any] = {"type": "zenoh", "namespace": namespace, "connect": [endpoint(port)]}
    if listen_port is not None:
        tr["listen"] = [endpoint(listen_port)]
    tr.update(transport or {})
    cfg = {
        "name": "fake_rig_remote",
        "clock": {"type": "wall"},
        "devices": {
            "arm": {"kind": "arm", "backend": "zenoh.arm"},
            "camera": {"kind": "depth_camera", "backend": "zenoh.depth_camera", "mount": {"parent": "arm"}},
        },
        "transport": tr,
    }
    path.write_text(yaml.safe_dump(cfg))
    return path


def spawn(*args: str, log_path: Path) -> subprocess.Popen[bytes]:
    """A child ``python -m tests.hil.zenoh_fakes ...`` with its output in ``log_path``; ``serve``
    is the real command line (``depthservo -v serve``) with the fake backends registered."""
    if args and args[0] == "serve":
        return spawn_cli(*args, log_path=log_path, fakes=True)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    out = open(log_path, "wb")  # noqa: SIM115 - closed with the process by kill()
    proc = subprocess.Popen(
        [sys.executable, "-m", "tests.hil.zenoh_fakes", *args],
        cwd=REPO,
        stdout=out,
        stderr=subprocess.STDOUT,
        env=env,
    )
    proc._log_file = out  # type: ignore[attr-defined]
    return proc


def spawn_cli(*args: str, log_path: Path, fakes: bool = False) -> subprocess.Popen[bytes]:
    """A child ``depthservo -v ...`` (the real command line; with ``fakes`` the fake backends)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    if fakes:
        env["DEPTHSERVO_BACKENDS"] = "tests.hil.zenoh_fakes:BACKENDS"
    out = open(log_path, "wb")  # noqa: SIM115 - closed with the process by kill()
    proc = subprocess.Popen(
        [sys.executable, "-m", "depthservo.tools.cli", "-v", *args],
        cwd=REPO,
        stdout=out,
        stderr=subprocess.STDOUT,
        env=env,
    )
    proc._log_file = out  # type: ignore[attr-defined]
    return proc


def kill(proc: subprocess.Popen[bytes] | None, sig: int = signal.SIGKILL) -> None:
    if proc is None:
        return
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    f = getattr(proc, "_log_file", None)
    if f is not None:
        f.close()


@contextlib.contextmanager
def children() -> Iterator[list[subprocess.Popen[bytes]]]:
    procs: list[subprocess.Popen[bytes]] = []
    try:
        yield procs
    finally:
        for p in procs:
            kill(p)


#: Shortest deadline of :func:`wait_for` (s): processes on a loaded 2-core machine stall for long
#: stretches, and a wait returns as soon as its condition holds, so a generous one costs nothing.
MIN_WAIT_S = 10.0


def wait_for(predicate: Any, timeout: float, step: float = 0.01) -> bool:
    """Poll ``predicate`` until it holds (True) or the deadline passes (False). The deadline is
    ``timeout`` but at least :data:`MIN_WAIT_S`: tests wait on conditions, they never time them."""
    t_end = time.monotonic() + max(timeout, MIN_WAIT_S)
    while time.monotonic() < t_end:
        if predicate():
            return True
        time.sleep(step)
    return bool(predicate())


def commanding(arm: Any, qd: list[float], pred: Any) -> Any:
    """A :func:`wait_for` predicate that (re)sends the joint velocity ``qd`` before checking
    ``pred``: the device's watchdog stops it whenever commands pause, and a loaded machine pauses
    them."""

    def check() -> bool:
        arm.set_joint_velocity(qd)
        return bool(pred())

    return check


# -- the controller child ---------------------------------------------------------------------------------
def control_main(argv: list[str]) -> int:
    """A depth servo on the fake rig: joint 1 drives the plane's depth to ``--target``."""
    from depthservo.controllers.service import ControllerService, StepReport
    from depthservo.hal.config import load_rig
    from depthservo.hal.rig import build_rig
    from depthservo.hal.transport.session import verifier_for

    ap = argparse.ArgumentParser(prog="zenoh_fakes control")
    ap.add_argument("config")
    ap.add_argument("--name", default="servo")
    ap.add_argument("--target", type=float, default=0.8)
    ap.add_argument("--gain", type=float, default=2.0)
    ap.add_argument("--max-speed", type=float, default=0.3)
    ap.add_argument("--autostart", action="store_true")
    a = ap.parse_args(argv)
    config = load_rig(a.config)
    rig = build_rig(config, source=a.config)
    rig.activate()
    camera, arm = rig["camera"], rig["arm"]
    assert isinstance(camera, DepthCamera) and isinstance(arm, MotionDevice) and isinstance(arm, Arm)
    plane_gain = 0.5

    def step(reference: Any) -> StepReport:
        frame = camera.read(timeout=0.5)
        z = float(np.mean(frame.depth))
        target = float(reference["depth"]) if isinstance(reference, dict) else float(reference)
        e = z - target
        qd1 = float(np.clip(-a.gain * e / plane_gain, -a.max_speed, a.max_speed))
        arm.set_joint_velocity([qd1, 0, 0, 0, 0, 0])
        return StepReport("ok", abs(e), {"depth": z})

    # the proxies' shared session also carries the service
    session = next(v for k, v in rig.context.resources.items() if k.startswith("zenoh.session"))
    svc = ControllerService(
        session,
        config.transport.namespace,
        a.name,
        step,
        reference=a.target,
        on_stop=arm.stop,
        autostart=a.autostart,
        verifier=verifier_for(config.transport),
    )
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print(json.dumps({"controller": a.name, "ready": True}), flush=True)
    try:
        svc.spin(stop)
    finally:
        svc.close()
        rig.close()
    return 0


# -- seed 000 over Zenoh: the simulated Viper + Kinect served, the dense law in another process -------
def seed000_rigs(
    port: int,
    namespace: str,
    width: int,
    height: int,
    watchdog_s: float = 0.3,
    seed: int = 0,
    noise: bool = True,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """(served rig, controller rig) of the seed-000 demo split over Zenoh (as dicts)."""
    served = yaml.safe_load((REPO / "tools" / "experiments" / "dense_servo" / "demo_rig.yaml").read_text())
    served["simulation"]["seed"] = seed
    served["devices"]["arm"]["watchdog_timeout_s"] = watchdog_s
    served["devices"]["camera"]["params"].update(width=width, height=height, noise=noise)
    served["experiment"]["params"] = {"seed": seed}
    served["transport"] = {"type": "zenoh", "namespace": namespace, "listen": [endpoint(port)]}
    remote = json.loads(json.dumps(served))
    remote["name"] = served["name"] + "_remote"
    remote.pop("simulation")
    remote.pop("experiment")
    remote["clock"] = {"type": "wall"}
    remote["devices"]["arm"] = {"kind": "arm", "backend": "zenoh.arm"}
    remote["devices"]["camera"] = {
        "kind": "depth_camera",
        "backend": "zenoh.depth_camera",
        "mount": served["devices"]["camera"]["mount"],
    }
    remote["transport"] = {"type": "zenoh", "namespace": namespace, "connect": [endpoint(port)]}
    return served, remote


def seed000_serve_main(argv: list[str]) -> int:
    """Serve the simulated seed-000 rig after setting up the experiment (reference, start pose).

    The reference depth map taken at the desired pose goes to ``--reference-out`` (npz); the
    ground-truth error of the camera (c*_T_c) is answered on ``<ns>/truth/goal_T_camera``.
    """
    from depthservo.hal.config import load_rig
    from depthservo.hal.rig import build_rig
    from depthservo.hal.transport import wire
    from depthservo.hal.transport.server import RigServer
    from depthservo.hal.transport.session import open_session
    from depthservo.tools.experiments.dense_servo.params import DenseServoParams
    from depthservo.tools.experiments.dense_servo.setup import SimSetup

    ap = argparse.ArgumentParser(prog="zenoh_fakes seed000-serve")
    ap.add_argument("config")
    ap.add_argument("--reference-out", required=True)
    a = ap.parse_args(argv)
    config = load_rig(a.config)
    assert config.experiment is not None
    params = DenseServoParams.model_validate(config.experiment.params)
    rig = build_rig(config, source=a.config)
    rig.activate()
    arm, camera = rig["arm"], rig["camera"]
    assert isinstance(arm, Arm) and isinstance(camera, DepthCamera)
    experiment = SimSetup(rig, arm, camera, params)
    ref = experiment.take_reference()
    np.savez(a.reference_out, depth=ref.depth, timestamp=ref.timestamp, sequence=ref.sequence)
    experiment.go_to_start()
    arm.deactivate()  # a remote client activates it
    ns = config.transport.namespace
    session = open_session(config.transport)
    server = RigServer(rig, session, namespace=ns)
    truth = session.declare_queryable(f"{ns}/truth/goal_T_camera")

    def on_tick() -> None:
        while (q := truth.try_recv()) is not None:
            with q:
                q.reply(
                    f"{ns}/truth/goal_T_camera", bytes(wire.encode_json(experiment.goal_T_camera().tolist()))
                )

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print(json.dumps({"serving": ns, "reference": a.reference_out}), flush=True)
    try:
        server.serve(stop, on_tick=on_tick)
    finally:
        truth.undeclare()
        server.close()
        session.close()
        rig.close()
    return 0


def router_main(argv: list[str]) -> int:
    """A Zenoh router on 127.0.0.1 (what ``zenohd`` is in a deployment), until SIGTERM."""
    import zenoh

    ap = argparse.ArgumentParser(prog="zenoh_fakes router")
    ap.add_argument("--port", type=int, required=True)
    a = ap.parse_args(argv)
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("router"))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint(a.port)]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print(json.dumps({"router": endpoint(a.port)}), flush=True)
    stop.wait()
    session.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    register_fakes()
    if argv and argv[0] == "router":
        return router_main(argv[1:])
    if argv and argv[0] == "control":
        return control_main(argv[1:])
    if argv and argv[0] == "seed000-serve":
        return seed000_serve_main(argv[1:])
    print("usage: python -m tests.hil.zenoh_fakes control|seed000-serve ...", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
