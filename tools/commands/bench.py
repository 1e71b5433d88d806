"""``depthservo bench TARGET [--json]``: run a benchmark; with --json the last line is one JSON object."""

from __future__ import annotations

import argparse
import json

from depthservo.hal.errors import ConfigError
from depthservo.hal.registry import import_target
from depthservo.tools.bench import TARGETS


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("bench", help="run a benchmark and print its figures")
    p.add_argument("target", choices=sorted(TARGETS), help="what to measure")
    p.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    p.add_argument("--quick", action="store_true", help="fewer repetitions (for smoke tests)")
    p.add_argument("--minutes", type=float, default=None, help="duration of the soak benchmark (minutes)")
    p.add_argument("--starts", type=int, default=None, help="starts of `bench dense-cloud` (default 50)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    bench = import_target(TARGETS[args.target])
    if args.minutes is not None and args.target != "soak":
        raise ConfigError("", "--minutes", "applies to `bench soak` only")
    if args.starts is not None and args.target != "dense-cloud":
        raise ConfigError("", "--starts", "applies to `bench dense-cloud` only")
    if args.starts is not None and args.starts < 1:
        raise ConfigError("", "--starts", f"need at least one start, got {args.starts}")
    extra: dict[str, float | int] = {"minutes": args.minutes} if args.minutes is not None else {}
    if args.starts is not None:
        extra["starts"] = args.starts
    result: dict[str, object] = bench(quick=args.quick, **extra)
    for key, value in result.items():
        shown = f"{value:.4g}" if isinstance(value, float) else value
        print(f"{key:>32}: {shown}")
    if args.json:
        print(json.dumps(result))
    return 0
