"""``depthservo demo``: the main job. Seed 000 in simulation, needing nothing but the install.

A Viper 650 with an eye-in-hand Kinect model (320x240, noise on) over the tabletop scene takes
Z* at the desired pose, moves 5-15 cm / 5-22 deg away (seeded) and servoes back with the dense
depth law; it prints the errors and writes result.json and the figures into ``--out``. The rig is
configs/viper650_kinect_dense.yaml (shipped inside the package as the demo rig).
"""

from __future__ import annotations

import argparse
from importlib import resources
from pathlib import Path

import yaml

from depthservo.hal.config import RigConfig, parse_rig
from depthservo.tools.commands.observers import add_observer_flags
from depthservo.tools.commands.overrides import (
    Flag,
    add_common_flags,
    add_controller_flags,
    add_model_flags,
    apply_overrides,
)
from depthservo.tools.experiments.dense_servo.params import DenseServoParams

DEMO_RIG_SOURCE = "<demo rig: depthservo/tools/experiments/dense_servo/demo_rig.yaml>"


def demo_rig() -> RigConfig:
    text = resources.files("depthservo.tools.experiments.dense_servo").joinpath("demo_rig.yaml").read_text()
    return parse_rig(yaml.safe_load(text), DEMO_RIG_SOURCE)


def _flags(parser: argparse.ArgumentParser) -> list[Flag]:
    add_common_flags(parser)
    add_observer_flags(parser)
    taken = {"--seed", "--resolution", "--noise", "--max-iterations", "--set", "--quiet", "--out"}
    flags = add_model_flags(parser, DenseServoParams, ("experiment", "params"), taken=taken)
    return flags + add_controller_flags(parser, "dense_depth", taken)  # the demo rig's controller


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "demo",
        help="simulated dense depth servoing demo (seed 000)",
        description=__doc__.strip().splitlines()[0],
    )
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo)")
    p.set_defaults(func=run, _flags=_flags(p))


def run(args: argparse.Namespace) -> int:
    from depthservo.tools.commands.run import execute

    config = apply_overrides(demo_rig(), args, args._flags, DEMO_RIG_SOURCE)
    return execute(config, DEMO_RIG_SOURCE, args, args.out)
