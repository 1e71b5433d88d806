"""``depthservo run CONFIG [options]``: run a rig's experiment, or serve its controller over Zenoh.

With ``transport: {type: zenoh}`` the rig's controller (any type) runs as a Zenoh service
(:func:`depthservo.controllers.service.serve_controller`) until Ctrl-C. Otherwise the rig's
``experiment`` runs (``servo`` when it has none: the controller on the devices as they are, to
``--reference``). Options derived from the experiment's and the law's Params are listed by
``depthservo run CONFIG --help``. Exit status 0 only when the run converged.
"""

from __future__ import annotations

import argparse
import json
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import FrameType

from depthservo.hal.config import RigConfig, load_rig
from depthservo.hal.registry import controllers, experiments
from depthservo.tools.commands.observers import add_observer_flags, step_observers
from depthservo.tools.commands.overrides import (
    Flag,
    add_common_flags,
    add_controller_flags,
    add_model_flags,
    apply_overrides,
)
from depthservo.tools.experiments.base import RunContext, check_output_folder, experiment_for


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "run",
        help="run the experiment (or serve the controller) of a rig file",
        description="Run a rig file's experiment, or serve its controller over Zenoh. Options after "
        "CONFIG depend on the experiment and controller; see `depthservo run CONFIG --help`.",
        add_help=False,
    )
    p.add_argument("config", nargs="?", metavar="CONFIG", help="rig YAML file")
    p.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    p.set_defaults(func=run, _parser=p)


def rig_parser(config: RigConfig, prog: str) -> tuple[argparse.ArgumentParser, list[Flag]]:
    """The options of one rig: common ones plus those derived from its experiment and law."""
    parser = argparse.ArgumentParser(prog=prog, description="Run the rig's experiment or controller.")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default out/<rig name>)")
    add_common_flags(parser)
    add_observer_flags(parser)
    taken = {"--seed", "--resolution", "--noise", "--max-iterations", "--set", "--quiet", "--out"}
    flags: list[Flag] = []
    name = config.experiment.type if config.experiment is not None else "servo"
    exp = experiments.get(name)
    group = parser.add_argument_group(f"experiment {name!r} (experiment.params)")
    flags += add_model_flags(group, exp.Params, ("experiment", "params"), taken=taken)
    if config.experiment is None:
        # no experiment section: the servo run's options still need a place in the rig
        flags = [Flag(f.dest, ("__servo__", *f.path[2:])) for f in flags]
    if config.controller is not None:
        flags += add_controller_flags(parser, config.controller.type, taken)
    return parser, flags


@contextmanager
def stop_on_signals() -> Iterator[threading.Event]:
    """An event set by SIGINT/SIGTERM while the block runs (the handlers are restored after)."""
    stop = threading.Event()

    def handler(signum: int, _frame: FrameType | None) -> None:
        stop.set()

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def servo_overrides(args: argparse.Namespace, flags: list[Flag]) -> tuple[list[Flag], dict[str, object]]:
    """Split off the options of the implicit ``servo`` experiment (a rig without experiment)."""
    servo = {f.path[1]: getattr(args, f.dest) for f in flags if f.path[0] == "__servo__"
             and getattr(args, f.dest) is not None}
    return [f for f in flags if f.path[0] != "__servo__"], servo


def execute(config: RigConfig, source: str, args: argparse.Namespace, out: Path) -> int:
    """Run (or serve) an already overridden rig; print the headline; return the exit status."""
    if config.transport.type == "zenoh":
        from depthservo.controllers.service import serve_controller

        ref = getattr(args, "ovr_reference", None)
        name = config.controller.type if config.controller is not None else None
        with stop_on_signals() as stop:
            serve_controller(
                config, source, reference_file=Path(ref) if ref is not None else None, stop=stop,
                on_ready=lambda _s: print(json.dumps({"controller": name, "ready": True}), flush=True),
            )
        return 0
    check_output_folder(out)
    experiment, _ = experiment_for(config, source)
    with step_observers(args, experiment, config) as observers, stop_on_signals() as stop:
        result = experiment.run(RunContext(config, source, out, observers, stop))
    print(result.headline())
    print(f"outputs in {out}/")
    return result.exit_code


def run(args: argparse.Namespace) -> int:
    if args.config in (None, "-h", "--help"):
        args._parser.print_help()
        print("\ncontroller types:", ", ".join(controllers.names()))
        print("experiments:", ", ".join(experiments.names()))
        return 0 if args.config else 2
    config = load_rig(args.config)
    parser, flags = rig_parser(config, f"depthservo run {args.config}")
    rig_args = parser.parse_args(args.rest)
    flags, servo = servo_overrides(rig_args, flags)
    config = apply_overrides(config, rig_args, flags, args.config)
    if servo and config.experiment is None:
        from depthservo.hal.config import ExperimentConfig

        config = config.model_copy(update={"experiment": ExperimentConfig(type="servo", params=servo)})
    out = rig_args.out if rig_args.out is not None else Path("out") / config.name
    return execute(config, args.config, rig_args, out)
