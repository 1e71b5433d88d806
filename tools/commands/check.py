"""``depthservo check CONFIG``: validate rig files and print the resolved rigs.

``check`` refuses everything ``run`` and ``serve`` would refuse in a rig file, with the same
one-line error: the file itself (a regular UTF-8 file, bounded YAML without duplicate keys), the
schema, every device's backend, kind and parameters (the backend's ``Params``), mounts (no
cycles), the transport namespace, the ``simulation:`` section a simulated device needs, and the
controller.
"""

from __future__ import annotations

import argparse
import json
import reprlib

from depthservo.hal.config import load_rig
from depthservo.hal.registry import backends, controllers

_short = reprlib.Repr()
_short.maxstring = _short.maxother = 80
_short.maxlist = _short.maxtuple = _short.maxdict = 8


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("check", help="validate rig files and print the resolved rigs")
    p.add_argument("configs", nargs="+", metavar="CONFIG", help="rig YAML file(s)")
    p.add_argument("--json", action="store_true", help="print the resolved rig as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    for path in args.configs:
        rig = load_rig(path)
        if args.json:
            print(json.dumps(rig.model_dump(mode="json")))
            continue
        print(f"{path}: OK  rig {rig.name!r}  clock {rig.clock.type}  transport {rig.transport.type}")
        for name, dev in rig.devices.items():
            mount = f"  on {dev.mount.parent}" if dev.mount else ""
            print(f"  {name:<12} {dev.kind:<13} {dev.backend:<22} -> {backends.target(dev.backend)}{mount}")
            for key, value in dev.params.model_dump(exclude_unset=True).items():
                print(f"      {key} = {_short.repr(value)}")
        if rig.controller is not None:
            c = rig.controller
            roles = ", ".join(f"{r}={d}" for r, d in c.devices.items())
            print(f"  controller   {c.type} ({roles}) -> {controllers.target(c.type)}")
            for key, value in c.params.items():
                print(f"      {key} = {_short.repr(value)}")
    return 0
