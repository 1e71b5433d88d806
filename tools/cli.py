"""The ``depthservo`` command line.

Each sub-command lives in its own module of :mod:`depthservo.tools.commands` and registers itself through a
``register(subparsers)`` function. Errors print as one readable line; ``--debug`` shows tracebacks.
"""

from __future__ import annotations

import os

# Control processes run one law step at a time: multi-threaded BLAS on 6-column products only adds
# thread hand-offs (3-10x slower steps on a loaded 2-core machine). Set before numpy loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from depthservo.hal.errors import DepthServoError

COMMAND_MODULES = (
    "check",
    "backends",
    "bench",
    "demo",
    "run",
    "sweep",
    "serve",
    "record",
    "pa10_bridge",
    "calibrate_noise",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="depthservo",
        description="Depth-sensor servoing: devices, simulated rigs, controllers and benchmarks.",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks and debug logs")
    parser.add_argument("-v", "--verbose", action="store_true", help="show info logs")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(f"depthservo.tools.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"depthservo.tools.commands.{name}":
                raise
            continue
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.DEBUG if args.debug else logging.INFO if args.verbose else logging.WARNING
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except DepthServoError as exc:
        if args.debug:
            raise
        print(f"depthservo {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"depthservo {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
