"""``depthservo bench soak --minutes N --json``: hours, not seconds, of the whole Zenoh stack.

Processes, all over Zenoh on 127.0.0.1 with the access rules and signatures on (users ``device``,
``controller``, ``viewer``; docs/security.md):

* the device: ``depthservo serve`` on the simulated seed-000 rig (Viper 650 + Kinect, tabletop
  scene, 160x120, noise on), in real time;
* the controller: ``depthservo run`` on a rig of Zenoh proxies whose controller is ``dense_depth``
  (the dense depth law, served as a controller service);
* a viewer: a Zenoh client that subscribes to the depth frames and counts them (``--viewer``);
* this process, the driver: it takes the reference depth map at the start pose, then, in cycles,
  perturbs the arm (a camera twist for 1 s, alternating in sign) and starts the controller, which
  servoes back and finishes (converged, stalled, ...); it samples every child's resident memory
  (``/proc/<pid>/status``) every 5 s and kills and restarts the controller (SIGKILL, mid-motion
  when it is servoing) at a third of the run and the device at two thirds.

Figures: ``frames`` (received by the viewer), ``lost`` (samples the device signed that the viewer
never received -- gaps in the signature counters -- plus the device's outbox overruns; frame slots
the simulation skipped because the server ran late are ``skipped_frame_slots``, not losses),
``watchdog_stops`` (the served arm's, summed over both device runs; the controller kill is
expected to cost one; ``events`` says when each happened), ``rss_growth_pct`` per process instance
(mean of the last minute against the first; instances shorter than three windows are not judged;
``rss_growth_after_device_restart_pct``: the same from the device restart on, for the processes
that outlived it), ``rss_mb_by_minute``, ``p99_latency_ms``
per minute (frame stamp to viewer receipt, through the stamp's monotonic offset that the device
announces in its ``info``), the servo cycles and how they ended, and the machine's load.
Goal over 10 minutes: 0 lost, watchdog stops only at the injected restarts, RSS growth < 5 %.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from depthservo.hal.errors import ConfigError, DepthServoError

ROOT = Path(__file__).resolve().parents[2]
NS = "soak"
USERS = {"device": "soak-device-pw", "controller": "soak-controller-pw", "viewer": "soak-viewer-pw"}
RSS_PERIOD_S = 5.0


# -- the viewer (a child process) ---------------------------------------------------------------------
def viewer_main(endpoint: str, out: Path) -> int:
    """Count frames and their latency until SIGTERM, then write the figures to ``out`` (the
    viewer's password comes in the environment, ``DEPTHSERVO_SOAK_VIEWER_PASSWORD``)."""
    password = os.environ.get("DEPTHSERVO_SOAK_VIEWER_PASSWORD", "")
    from depthservo.hal.config import TransportConfig
    from depthservo.hal.transport import wire
    from depthservo.hal.transport.session import DeviceKeys, open_session

    transport = TransportConfig(
        mode="client", connect=[endpoint], auth={"user": "viewer", "password": password}
    )
    session = open_session(transport)
    keys = DeviceKeys(NS, "camera")
    lock = threading.Lock()
    offsets: dict[bytes, float] = {}
    last_counter: dict[bytes, int] = {}
    last_slot: dict[bytes, int] = {}
    latency: dict[int, list[float]] = defaultdict(list)
    counts = {"frames": 0, "lost": 0, "duplicates": 0, "bad": 0, "without_offset": 0, "skipped_slots": 0}
    t0 = time.monotonic()

    def on_frame(sample: Any) -> None:
        now = time.monotonic()
        att = sample.attachment.to_bytes() if sample.attachment is not None else b""
        if not att or len(att) < 17 + att[0]:
            with lock:
                counts["bad"] += 1
            return
        n = att[0]  # the signature trailer (security.py): user, epoch (one device run), counter, ...
        epoch, counter = att[1 + n : 9 + n], struct.unpack_from("<Q", att, 9 + n)[0]
        try:
            frame = wire.decode_depth_frame(wire.decode(sample.payload.to_bytes()))
        except DepthServoError:
            with lock:
                counts["bad"] += 1
            return
        with lock:
            counts["frames"] += 1
            last = last_counter.get(epoch)
            if last is not None:
                if counter > last + 1:
                    counts["lost"] += counter - last - 1  # published (signed) but never received
                elif counter <= last:
                    counts["duplicates"] += 1
            last_counter[epoch] = max(counter, last or 0)
            slot = last_slot.get(epoch)
            if slot is not None and frame.sequence > slot + 1:
                counts["skipped_slots"] += frame.sequence - slot - 1  # never rendered: the server ran late
            last_slot[epoch] = max(frame.sequence, slot or 0)
            offset = offsets.get(epoch)
            if offset is None:
                counts["without_offset"] += 1
            else:
                latency[int((now - t0) // 60)].append(now - (frame.timestamp + offset))

    sub = session.declare_subscriber(keys.state("depth"), on_frame)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print(json.dumps({"viewer": "ready"}), flush=True)
    while not stop.wait(1.0):
        try:  # learn the device run's clock (again after a restart)
            for reply in session.get(keys.query("info"), timeout=2.0):
                if reply.ok is None:
                    continue
                info = wire.decode_json(wire.decode(reply.ok.payload.to_bytes()))
                clock = info.get("clock") or {}
                if "monotonic_offset_s" in clock:
                    with lock:
                        offsets[bytes.fromhex(info["epoch"])] = float(clock["monotonic_offset_s"])
        except Exception as exc:  # the device is restarting: try again in a second
            print(json.dumps({"viewer": "info failed", "error": str(exc)[:200]}), flush=True)
    sub.undeclare()
    with lock:
        result = {
            **counts,
            "device_runs": len(last_counter),
            "p99_latency_ms": [_pct(latency[m], 99) for m in range(max(latency, default=-1) + 1)],
            "median_latency_ms": [_pct(latency[m], 50) for m in range(max(latency, default=-1) + 1)],
        }
    out.write_text(json.dumps(result))
    session.close()
    return 0


def _pct(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(np.asarray(values) * 1e3, q)), 3) if values else None


# -- processes ----------------------------------------------------------------------------------------
class _Child:
    """One child process instance, its log and its resident memory samples (t, kB)."""

    def __init__(self, name: str, args: list[str], log: Path, env: dict[str, str] | None = None) -> None:
        self.name = name
        self.log = log
        self._out = open(log, "wb")  # noqa: SIM115 - closed in stop()
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "OPENBLAS_NUM_THREADS": "1", **(env or {})}
        self.proc = subprocess.Popen(args, cwd=ROOT, stdout=self._out, stderr=subprocess.STDOUT, env=env)
        self.started = time.monotonic()
        self.rss: list[tuple[float, float]] = []

    def sample_rss(self) -> None:
        try:
            for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    self.rss.append((time.monotonic() - self.started, float(line.split()[1])))
        except OSError:
            pass

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 20.0) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10.0)
        self._out.close()

    def by_minute_mb(self) -> list[float]:
        """Mean resident memory of each minute of the instance's life (MB)."""
        minutes: dict[int, list[float]] = defaultdict(list)
        for t, kb in self.rss:
            minutes[int(t // 60)].append(kb / 1024)
        return [round(float(np.mean(minutes[m])), 1) for m in sorted(minutes)]

    def growth_pct(self, window_s: float, since: float | None = None, windows: int = 3) -> float | None:
        """Mean RSS of the last window against the first (of those sampled after the monotonic time
        ``since``, when given); None when the samples span fewer than ``windows`` windows."""
        start = 0.0 if since is None else since - self.started
        samples = [(t, kb) for t, kb in self.rss if t >= start]
        if not samples or samples[-1][0] - samples[0][0] < windows * window_s:
            return None
        t0, end = samples[0][0], samples[-1][0]
        first = [kb for t, kb in samples if t <= t0 + window_s]
        last = [kb for t, kb in samples if t >= end - window_s]
        return round(100.0 * float(np.mean(last) - np.mean(first)) / float(np.mean(first)), 2)


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "depthservo.tools.cli", *args]


def _free_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Soak:
    """One soak run in a scratch folder (see the module doc)."""

    def __init__(self, folder: Path, minutes: float) -> None:
        self.folder = folder
        self.duration_s = minutes * 60.0
        self.window_s = min(60.0, self.duration_s / 6.0)
        self.port, self.ctl_port = _free_port(), _free_port()
        users = folder / "users.txt"
        users.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
        self.users = users
        self.children: list[_Child] = []
        self.instances: dict[str, int] = defaultdict(int)
        self.cycles: dict[str, int] = defaultdict(int)
        self.watchdog_stops = 0
        self.publish_overruns = 0
        self._stops_seen = 0  # the current device run's watchdog stops, as last seen
        self._device_back_t: float | None = None
        self.events: list[dict[str, Any]] = []
        self._statuses: list[dict[str, Any]] = []

    # -- rigs ----------------------------------------------------------------------------------
    def _transport(self, user: str, **extra: Any) -> dict[str, Any]:
        return {
            "type": "zenoh",
            "namespace": NS,
            "auth": {"user": user, "password": USERS[user], "dictionary_file": str(self.users)},
            "access_control": {"command_publishers": ["controller"], "device_publishers": ["device"]},
            **extra,
        }

    def _rigs(self) -> tuple[Path, Path, Any]:
        demo = yaml.safe_load((ROOT / "tools" / "experiments" / "dense_servo" / "demo_rig.yaml").read_text())
        served = {
            "name": "soak_device",
            "clock": {"type": "sim"},
            "simulation": demo["simulation"],
            "devices": {
                "arm": {**demo["devices"]["arm"], "watchdog_timeout_s": 0.3},
                "camera": {
                    **demo["devices"]["camera"],
                    "params": {"width": 160, "height": 120, "noise": True},
                },
            },
            "transport": self._transport("device", listen=[f"tcp/127.0.0.1:{self.port}"]),
        }
        proxies = {
            "arm": {"kind": "arm", "backend": "zenoh.arm", "params": {"connect_timeout_s": 60.0}},
            "camera": {
                "kind": "depth_camera",
                "backend": "zenoh.depth_camera",
                "mount": demo["devices"]["camera"]["mount"],
                "params": {"connect_timeout_s": 60.0},
            },
        }
        controller = {
            "name": "soak_controller",
            "clock": {"type": "wall"},
            "devices": proxies,
            "controller": {"type": "dense_depth", "devices": {"camera": "camera", "arm": "arm"}},
            "transport": self._transport(
                "controller",
                connect=[f"tcp/127.0.0.1:{self.port}"],
                listen=[f"tcp/127.0.0.1:{self.ctl_port}"],
            ),
        }
        driver = {
            "name": "soak_driver",
            "clock": {"type": "wall"},
            "devices": proxies,
            "transport": self._transport(
                "controller", connect=[f"tcp/127.0.0.1:{self.port}", f"tcp/127.0.0.1:{self.ctl_port}"]
            ),
        }
        served_path, ctl_path = self.folder / "device.yaml", self.folder / "controller.yaml"
        served_path.write_text(yaml.safe_dump(served))
        ctl_path.write_text(yaml.safe_dump(controller))
        return served_path, ctl_path, driver

    def _spawn(self, name: str, args: list[str], env: dict[str, str] | None = None) -> _Child:
        self.instances[name] += 1
        label = f"{name}#{self.instances[name]}"
        child = _Child(label, args, self.folder / f"{label}.log", env)
        self.children.append(child)
        return child

    # -- the run -------------------------------------------------------------------------------
    def run(self) -> dict[str, object]:
        from depthservo.controllers.service import ControllerClient
        from depthservo.hal.config import parse_rig
        from depthservo.hal.interfaces import Arm, DepthCamera
        from depthservo.hal.rig import build_rig

        load0 = os.getloadavg()
        served_path, ctl_path, driver_cfg = self._rigs()
        device = self._spawn("device", _cli("serve", str(served_path)))
        viewer_out = self.folder / "viewer.json"
        rig = build_rig(parse_rig(driver_cfg, "<soak driver>"), source="<soak driver>")
        controller = viewer = None
        try:
            arm, camera = rig["arm"], rig["camera"]
            rig.activate()
            assert isinstance(camera, DepthCamera) and isinstance(arm, Arm)
            reference = _copy(camera.read(timeout=30.0))
            session = next(v for k, v in rig.context.resources.items() if k.startswith("zenoh.session"))
            client = ControllerClient.for_transport(
                session, rig.config.transport, "dense_depth", rig.context.resources.get("zenoh.security")
            )
            client.timeout_s = 10.0
            client.subscribe_status(self._statuses.append)
            viewer = self._spawn(
                "viewer",
                [
                    sys.executable,
                    "-m",
                    "depthservo.tools.bench.soak",
                    "--viewer",
                    f"tcp/127.0.0.1:{self.port}",
                    str(viewer_out),
                ],
                {"DEPTHSERVO_SOAK_VIEWER_PASSWORD": USERS["viewer"]},
            )
            controller = self._start_controller(ctl_path, client, reference)
            t0 = time.monotonic()
            restarts = {"controller": t0 + self.duration_s / 3, "device": t0 + 2 * self.duration_s / 3}
            sign, next_rss = 1.0, 0.0
            while time.monotonic() - t0 < self.duration_s:
                now = time.monotonic()
                if now >= next_rss:
                    for c in self.children:
                        if c.alive():
                            c.sample_rss()
                    next_rss = now + RSS_PERIOD_S
                if now >= restarts.get("controller", math.inf):
                    del restarts["controller"]
                    controller = self._restart_controller(controller, ctl_path, client, reference, t0, arm)
                    continue
                if now >= restarts.get("device", math.inf):
                    del restarts["device"]
                    device = self._restart_device(device, served_path, session, t0)
                    continue
                self._cycle(arm, client, sign, restarts, t0)
                sign = -sign
            self.watchdog_stops += self._device_watchdog_stops(session)
        finally:
            for c in self.children:
                if c is not viewer:
                    c.stop()
            if viewer is not None:
                viewer.stop()
            rig.close()
        seen = json.loads(viewer_out.read_text()) if viewer_out.exists() else {}
        load1 = os.getloadavg()
        return {
            "minutes": self.duration_s / 60.0,
            "frames": seen.get("frames", 0),
            "lost": seen.get("lost", -1) + self.publish_overruns,
            "lost_in_transport": seen.get("lost", -1),
            "publish_overruns": self.publish_overruns,
            "skipped_frame_slots": seen.get("skipped_slots", -1),
            "duplicates": seen.get("duplicates", -1),
            "bad_frames": seen.get("bad", -1),
            "watchdog_stops": self.watchdog_stops,
            "watchdog_stops_injected": 1,
            "rss_growth_pct": {c.name: c.growth_pct(self.window_s) for c in self.children},
            # a process that outlives a device restart keeps the dead device's shared-memory segments
            # mapped (Zenoh 1.10, eclipse-zenoh/zenoh#2787): its growth from then on, without that step
            "rss_growth_after_device_restart_pct": {
                c.name: c.growth_pct(self.window_s, self._device_back_t + 10.0, windows=2)
                for c in self.children
                if self._device_back_t is not None and c.started < self._device_back_t
            },
            "rss_mb_by_minute": {c.name: c.by_minute_mb() for c in self.children},
            "p99_latency_ms": seen.get("p99_latency_ms", []),
            "median_latency_ms": seen.get("median_latency_ms", []),
            "servo_cycles": dict(self.cycles),
            "events": self.events,
            "load_avg_start": [round(x, 2) for x in load0],
            "load_avg_end": [round(x, 2) for x in load1],
            "cpus": os.cpu_count() or 0,
        }

    def _start_controller(self, ctl_path: Path, client: Any, reference: Any) -> _Child:
        child = self._spawn("controller", _cli("run", str(ctl_path)))
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline:
            try:
                client.retarget(reference)
                return child
            except DepthServoError:
                time.sleep(0.5)
        raise DepthServoError(f"soak: the controller did not come up; see {child.log}")

    def _restart_controller(
        self, old: _Child, ctl_path: Path, client: Any, ref: Any, t0: float, arm: Any
    ) -> _Child:
        """Kill the controller (a crash) half a second into a servo run, while the arm moves: the
        arm's watchdog must stop it (the one injected watchdog stop); then start a new one."""
        try:
            self._perturb(arm, 1.0)
            client.start()
        except DepthServoError as exc:
            self.events.append({"event": "perturb before the kill failed", "error": str(exc)[:200]})
        time.sleep(0.5)
        running = bool(self._statuses) and self._statuses[-1].get("state") == "running"
        old.stop(signal.SIGKILL)
        self.events.append(
            {"t_s": round(time.monotonic() - t0, 1), "event": "controller killed", "running": running}
        )
        new = self._start_controller(ctl_path, client, ref)
        self.events.append({"t_s": round(time.monotonic() - t0, 1), "event": "controller back"})
        return new

    def _restart_device(self, old: _Child, served_path: Path, session: Any, t0: float) -> _Child:
        self.watchdog_stops += self._device_watchdog_stops(session)
        old.stop(signal.SIGKILL)
        self.events.append({"t_s": round(time.monotonic() - t0, 1), "event": "device killed"})
        new = self._spawn("device", _cli("serve", str(served_path)))
        self._stops_seen = 0
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline and self._device_watchdog_stops(session, quiet=True) is None:
            time.sleep(0.5)
        self._device_back_t = time.monotonic()
        self.events.append({"t_s": round(time.monotonic() - t0, 1), "event": "device back"})
        return new

    def _device_watchdog_stops(self, session: Any, quiet: bool = False) -> Any:
        """The served arm's watchdog stops (and, as a side effect, the camera's publish overruns)."""
        stops = self._counter(session, "arm", "watchdog_stops", quiet)
        if stops is not None and not quiet:
            self.publish_overruns += self._counter(session, "camera", "publish_overruns", quiet) or 0
        return stops if stops is not None or quiet else 0

    def _counter(self, session: Any, device: str, counter: str, quiet: bool) -> int | None:
        from depthservo.hal.transport import wire

        try:
            for reply in session.get(f"{NS}/{device}/health", timeout=5.0):
                if reply.ok is not None:
                    health = wire.decode_json(wire.decode(reply.ok.payload.to_bytes()))
                    return int(health.get("counters", {}).get(counter, 0))
        except Exception as exc:  # the device is down
            if not quiet:
                self.events.append({"event": "health query failed", "error": str(exc)[:200]})
        return None

    def _note_watchdog_stops(self, client: Any, t0: float) -> None:
        """Record when the served arm's watchdog stopped it (checked once per cycle)."""
        stops = self._counter(client.session, "arm", "watchdog_stops", quiet=True)
        if stops is not None and stops > self._stops_seen:
            last = self._statuses[-1] if self._statuses else {}
            self.events.append(
                {
                    "t_s": round(time.monotonic() - t0, 1),
                    "event": "watchdog stop",
                    "device_count": stops,
                    "controller_state": last.get("state"),
                    "controller_reason": last.get("reason"),
                }
            )
        if stops is not None:
            self._stops_seen = stops

    @staticmethod
    def _perturb(arm: Any, sign: float) -> None:
        """One second of a camera twist (a few cm, a few degrees), then stop."""
        from depthservo.hal.types import Frame, Twist

        twist = Twist(sign * np.array([0.02, -0.015, 0.01, 0.02, -0.02, 0.03]), Frame.CAMERA)
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            arm.set_twist(twist)
            time.sleep(0.02)
        arm.stop()

    def _cycle(self, arm: Any, client: Any, sign: float, restarts: dict[str, float], t0: float) -> None:
        """Perturb the arm, start the controller, wait until it finishes (or a restart is due)."""

        try:
            self._perturb(arm, sign)
            client.start()
        except DepthServoError as exc:
            self.cycles["perturb_failed"] += 1
            self.events.append(
                {"t_s": round(time.monotonic() - t0, 1), "event": "cycle failed", "error": str(exc)[:200]}
            )
            time.sleep(1.0)
            return
        self._note_watchdog_stops(client, t0)
        n = len(self._statuses)
        deadline = time.monotonic() + 40.0
        while time.monotonic() < min(
            deadline, min(restarts.values(), default=math.inf), t0 + self.duration_s
        ):
            fresh = self._statuses[n:]
            done = next((s for s in reversed(fresh) if s.get("state") in ("finished", "failed")), None)
            if done is not None:
                self.cycles[str(done.get("reason") or done.get("state"))] += 1
                return
            time.sleep(0.1)
        self.cycles["unfinished"] += 1


def _copy(frame: Any) -> Any:
    from depthservo.hal.types import DepthFrame

    return DepthFrame(np.array(frame.depth), frame.intrinsics, frame.timestamp, "reference", frame.sequence)


def run(quick: bool = False, minutes: float | None = None) -> dict[str, object]:
    """The soak benchmark (``quick``: half a minute)."""
    minutes = (0.5 if quick else 10.0) if minutes is None else minutes
    if not (isinstance(minutes, (int, float)) and math.isfinite(minutes) and 0.2 <= minutes <= 24 * 60):
        raise ConfigError("", "--minutes", f"must be in [0.2, 1440], got {minutes!r}")
    keep = os.environ.get("DEPTHSERVO_SOAK_DIR")
    if keep:
        folder = Path(keep)
        folder.mkdir(parents=True, exist_ok=True)
        return Soak(folder, float(minutes)).run()
    with tempfile.TemporaryDirectory(prefix="depthservo-soak-") as tmp:
        return Soak(Path(tmp), float(minutes)).run()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m depthservo.tools.bench.soak")
    ap.add_argument("--viewer", nargs=2, metavar=("ENDPOINT", "OUT"))
    ap.add_argument("--minutes", type=float, default=1.0)
    a = ap.parse_args(argv)
    if a.viewer:
        return viewer_main(a.viewer[0], Path(a.viewer[1]))
    print(json.dumps(run(minutes=a.minutes)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
