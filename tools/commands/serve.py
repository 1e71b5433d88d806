"""``depthservo serve CONFIG [--device NAME ...]``: serve a rig's devices over Zenoh.

Every served device publishes its state and frames under the rig namespace, takes commands on
``<ns>/<device>/cmd/...``, answers queries and declares a liveliness token (see
hal/transport/server.py and docs/zenoh_transport.md). With a simulated rig the server owns time
and runs the simulation in real time. Stops on Ctrl-C / SIGTERM (clients see the device go).
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import threading
from types import FrameType

from depthservo.hal.config import check_namespace, load_rig
from depthservo.hal.errors import ConfigError
from depthservo.hal.rig import build_rig
from depthservo.hal.transport.server import RigServer
from depthservo.hal.transport.session import DEFAULT_ENDPOINT, node_security, open_session

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("serve", help="serve a rig's devices over Zenoh (for remote controllers)")
    p.add_argument("config", metavar="CONFIG", help="rig YAML file")
    p.add_argument("--device", action="append", metavar="NAME", help="serve only this device (repeatable)")
    p.add_argument("--namespace", help="key namespace (default: transport.namespace of the rig)")
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"listen endpoint, repeatable (default: transport.listen, else {DEFAULT_ENDPOINT})",
    )
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="connect endpoint, e.g. a zenohd router (default: transport.connect)",
    )
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--tick-ms", type=float, default=5.0, help="server loop period (ms, default 5)")
    p.add_argument(
        "--state-ms", type=float, default=10.0, help="joint state / odometry period (ms, default 10)"
    )
    p.add_argument(
        "--activate",
        action="store_true",
        help="activate motion devices at once (default: on a client's 'activate')",
    )
    p.set_defaults(func=run)


def positive(value: float, flag: str, upper: float, unit: str) -> float:
    """A command-line number in (0, upper], else a one-line ConfigError naming the flag."""
    if not (isinstance(value, (int, float)) and math.isfinite(value) and 0.0 < value <= upper):
        raise ConfigError("", flag, f"must be a number of {unit} in (0, {upper:g}], got {value!r}")
    return float(value)


def run(args: argparse.Namespace) -> int:
    tick_s = positive(args.tick_ms, "--tick-ms", 1000.0, "milliseconds") / 1000.0
    state_s = positive(args.state_ms, "--state-ms", 60_000.0, "milliseconds") / 1000.0
    if args.duration is not None:
        positive(args.duration, "--duration", 1e7, "seconds")
    config = load_rig(args.config)
    transport = config.transport
    namespace = check_namespace(args.namespace or transport.namespace)
    listen = args.listen if args.listen is not None else (list(transport.listen) or [DEFAULT_ENDPOINT])
    connect = args.connect if args.connect is not None else list(transport.connect)
    security = node_security(transport)
    if security.commands is not None and security.signer is None:
        raise ConfigError(
            args.config, "transport.auth.password",
            "with access_control the device server signs what it publishes: give its own password",
        )
    unknown = [d for d in args.device or [] if d not in config.devices]
    if unknown:
        raise ConfigError(
            args.config,
            "--device",
            f"{', '.join(unknown)}: not a device of this rig (devices: {', '.join(config.devices)})",
        )
    rig = build_rig(config, source=args.config, only=args.device)
    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        log.info("serve: signal %d, stopping", signum)
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    session = None
    server = None
    try:
        session = open_session(transport, listen=listen, connect=connect)
        server = RigServer(
            rig,
            session,
            namespace=namespace,
            devices=args.device,
            security=security,
            tick_s=tick_s,
            state_period_s=state_s,
            activate_all=args.activate,
        )
        server.start()
        names = ", ".join(s.device.name for s in server.servers)
        print(
            f"depthservo serve: {names} of rig {config.name!r} under {namespace}/ on {', '.join(listen)}"
            + (" (commands authenticated, data signed)" if security.commands is not None else ""),
            flush=True,
        )
        server.serve(stop, duration=args.duration)
    finally:
        if server is not None:
            server.close()
        if session is not None:
            session.close()
        rig.close()
        for s, handler in old.items():
            signal.signal(s, handler)
        sys.stdout.flush()
    return 0
