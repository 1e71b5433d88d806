"""``depthservo pa10-bridge``: serve a PA-10 (or any arm) over the UDP bridge protocol.

Backends (exactly one):

* ``--rig FILE [--device NAME]``: an arm built from a rig file, e.g. the pybullet PA-10 of
  configs/pa10_bridge_sim.yaml (backend ``sim.pa10``); a simulated arm is paced in real time;
* ``--kinematic``: a dependency-free kinematic PA-10 (joints integrate the commanded velocity);
* ``--vendor package.module:Class [--vendor-arg key=value ...]``: an adapter around the vendor
  library on the controller PC, implementing :class:`depthservo.hal.drivers.pa10_backend.PA10Backend`.

Authentication (docs/security.md): ``--key-file FILE`` (the pre-shared key its clients name in
their ``key_file``; ``--new-key FILE`` makes one) or an explicit ``--insecure``. Every option is
checked before anything starts: a bad value is a one-line error.

The protocol is docs/pa10_udp_protocol.md. Stop with Ctrl-C (or ``--duration``).
"""

from __future__ import annotations

import argparse
import logging
import math
import threading
from typing import Any

from depthservo.hal.config import load_rig
from depthservo.hal.drivers.pa10_backend import ArmBackend, PA10Backend
from depthservo.hal.errors import ConfigError
from depthservo.hal.interfaces import Arm
from depthservo.hal.registry import import_target

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("pa10-bridge", help="serve a PA-10 over the UDP bridge protocol (seed 003)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--rig", metavar="FILE", help="rig file whose arm to serve (e.g. configs/pa10_bridge_sim.yaml)"
    )
    src.add_argument("--kinematic", action="store_true", help="serve a kinematic PA-10 (no simulator)")
    src.add_argument("--vendor", metavar="MODULE:CLASS", help="vendor-library adapter (a PA10Backend)")
    src.add_argument("--new-key", metavar="FILE", help="write a new random pre-shared key to FILE and exit")
    auth = p.add_mutually_exclusive_group()
    auth.add_argument("--key-file", metavar="FILE", help="the pre-shared key (hex) the clients share")
    auth.add_argument(
        "--insecure", action="store_true", help="no key: anyone who reaches the port may move the arm"
    )
    p.add_argument("--device", help="device of the rig to serve (default: its only arm)")
    p.add_argument(
        "--vendor-arg",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="keyword argument of the vendor adapter (repeatable)",
    )
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=50010, help="UDP port (default 50010; 0 = any free port)")
    p.add_argument(
        "--command-timeout-ms", type=float, default=100.0, help="stop when commands stop this long (ms, 100)"
    )
    p.add_argument(
        "--heartbeat-timeout-ms",
        type=float,
        default=75.0,
        help="stop the arm when the client is quiet this long (default 75)",
    )
    p.add_argument("--state-rate-max", type=int, default=500, help="highest state stream rate (Hz)")
    p.add_argument("--duration", type=float, default=None, help="serve this many seconds, then exit")
    p.set_defaults(func=run)


def _rig_backend(path: str, device: str | None) -> tuple[PA10Backend, Any]:
    from depthservo.hal.rig import build_rig

    config = load_rig(path)
    arms = [name for name, dev in config.devices.items() if dev.kind == "arm"]
    name = device or (arms[0] if len(arms) == 1 else None)
    if name is None:
        raise ConfigError(
            path, "devices", f"name the arm to serve with --device (arms: {', '.join(arms) or 'none'})"
        )
    if name not in config.devices or config.devices[name].kind != "arm":
        raise ConfigError(path, f"devices.{name}", f"is not an arm of this rig (arms: {', '.join(arms)})")
    rig = build_rig(config, source=path, only=[name])
    arm = rig[name]
    assert isinstance(arm, Arm)
    realtime_world = bool((config.simulation or {}).get("realtime", False))
    return ArmBackend(arm, realtime=not realtime_world), rig


def _vendor_backend(target: str, args: list[str]) -> PA10Backend:
    kwargs: dict[str, str] = {}
    for item in args:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError("--vendor-arg", item, "expected KEY=VALUE")
        kwargs[key] = value
    cls = import_target(target)
    backend = cls(**kwargs)
    if not isinstance(backend, PA10Backend):
        raise ConfigError("--vendor", target, "does not implement hal.drivers.pa10_backend.PA10Backend")
    return backend


def _bounded(value: float, flag: str, lo: float, hi: float, unit: str) -> float:
    if not (math.isfinite(value) and lo <= value <= hi):
        raise ConfigError("", flag, f"must be {unit} in [{lo:g}, {hi:g}], got {value!r}")
    return value


def check_options(args: argparse.Namespace) -> dict[str, Any]:
    """The server's keyword arguments from the command line, every value checked (one-line errors)."""
    from depthservo.hal.drivers.pa10_auth import read_key
    from depthservo.sim_backends.peers.pa10_server import check_host

    check_host(args.host)
    _bounded(args.port, "--port", 0, 65535, "a UDP port")
    hb = _bounded(args.heartbeat_timeout_ms, "--heartbeat-timeout-ms", 5.0, 10_000.0, "milliseconds")
    cmd = _bounded(args.command_timeout_ms, "--command-timeout-ms", 1.0, 60_000.0, "milliseconds")
    _bounded(args.state_rate_max, "--state-rate-max", 1, 1000, "a rate in Hz")
    if args.duration is not None:
        _bounded(args.duration, "--duration", 1e-3, 1e7, "seconds")
    if args.key_file is None and not args.insecure:
        raise ConfigError(
            "", "pa10-bridge",
            "give --key-file FILE (the clients' key_file; make one with --new-key FILE) or --insecure",
        )
    return {
        "key": read_key(args.key_file, "--key-file") if args.key_file else None,
        "insecure": bool(args.insecure),
        "heartbeat_timeout_s": hb / 1e3,
        "command_timeout_s": cmd / 1e3,
        "max_state_rate_hz": args.state_rate_max,
    }


def make_backend(args: argparse.Namespace) -> tuple[PA10Backend, Any]:
    """The backend named on the command line, and what to close afterwards (a rig or None)."""
    if args.rig:
        return _rig_backend(args.rig, args.device)
    if args.kinematic:
        from depthservo.hal.robot_models import pa10
        from depthservo.sim_backends.peers.kinematic_arm import KinematicArm

        return ArmBackend(KinematicArm("pa10", pa10(), q0=[0.0, 0.5, 0.0, 1.2, 0.0, 0.8, 0.0])), None
    return _vendor_backend(args.vendor, args.vendor_arg), None


def run(args: argparse.Namespace) -> int:
    from depthservo.sim_backends.peers.pa10_server import PA10BridgeServer

    if args.new_key:
        from depthservo.hal.drivers.pa10_auth import write_new_key

        path = write_new_key(args.new_key)
        print(f"pa10-bridge: new key in {path} (mode 600); give it to the bridge (--key-file) and to its "
              "clients (params.key_file)")
        return 0
    options = check_options(args)
    backend, owner = make_backend(args)
    try:
        server = PA10BridgeServer(backend, args.host, args.port, **options)
    except ConfigError:
        (owner or backend).close()
        raise
    started = False
    try:
        server.start()
        started = True
        host, port = server.address
        print(
            f"pa10-bridge: serving {backend.name} ({backend.dof} joints) on udp://{host}:{port}", flush=True
        )
        if args.duration is not None:
            threading.Event().wait(args.duration)
        else:
            server.serve_forever()
    finally:
        server.stop()
        if started:
            print(f"pa10-bridge: stopped; {dict(server.counters)}", flush=True)
            top = [(f"{h}:{n}", s.datagrams, s.rate_limited, s.bad) for (h, n), s in server.top_sources(3)]
            print(f"pa10-bridge: busiest sources (address, datagrams, rate limited, bad): {top}", flush=True)
        if owner is not None:
            owner.close()
        else:
            backend.close()
    return 0
