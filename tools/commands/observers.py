"""Step observers chosen on the command line, shared by ``run``, ``demo`` and ``sweep``.

``--viewer rerun`` opens the Rerun viewer live, ``--viewer-save FILE.rrd`` writes the run for
``rerun FILE.rrd`` (:mod:`depthservo.tools.viewer`; rerun-sdk is the ``viewer`` extra);
``--record DIR`` writes the run's frames and commands as a bag (``--record-format``, MCAP by
default: open it in Foxglove) or a TUM folder (:mod:`depthservo.tools.recording`). The progress
display (:mod:`.progress`) is on unless ``--quiet``.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

from depthservo.controllers.loop import StepObserver
from depthservo.hal.config import RigConfig
from depthservo.tools.commands.progress import progress_display
from depthservo.tools.experiments.watch import Watch, watch_observers


def add_observer_flags(parser: argparse.ArgumentParser) -> None:
    """``--viewer``, ``--viewer-save``, ``--viewer-every``, ``--record``, ``--record-format``."""
    group = parser.add_argument_group("live view and recording")
    group.add_argument("--viewer", choices=("rerun",), default=None,
                       help="show the run live in Rerun (pip install 'depthservo[viewer]')")
    group.add_argument("--viewer-save", type=Path, default=None, metavar="FILE.rrd",
                       help="save the Rerun recording of the run (open it with `rerun FILE.rrd`)")
    group.add_argument("--viewer-every", type=int, default=1, metavar="N", help="log every N-th step")
    group.add_argument("--record", type=Path, default=None, metavar="DIR",
                       help="record the run's frames and commands (a ROS 2 bag, or a TUM folder)")
    group.add_argument("--record-format", choices=("mcap", "rosbag2", "tum"), default="mcap",
                       help="format of --record (mcap opens in Foxglove)")


def watch_from_args(args: argparse.Namespace) -> Watch:
    """The :class:`Watch` of the ``--viewer`` / ``--viewer-save`` / ``--record`` flags."""
    return Watch(
        viewer=getattr(args, "viewer", None) == "rerun",
        viewer_save=getattr(args, "viewer_save", None),
        viewer_every=getattr(args, "viewer_every", 1),
        record=getattr(args, "record", None),
        record_format=getattr(args, "record_format", "mcap"),
    )


def _max_iterations(config: RigConfig) -> int | None:
    params = config.controller.params if config.controller is not None else {}
    value = (params.get("policy") or {}).get("max_iterations") if isinstance(params, dict) else None
    return int(value) if isinstance(value, int) else None


@contextmanager
def step_observers(
    args: argparse.Namespace, experiment: Any, config: RigConfig
) -> Iterator[list[StepObserver]]:
    """The observers the flags ask for, closed (progress stopped, files flushed) after the block."""
    with ExitStack() as stack:
        observers: list[StepObserver] = []
        if not getattr(args, "quiet", False):
            progress = progress_display(_max_iterations(config))
            stack.callback(progress.close)
            observers.append(progress)
        watch = watch_from_args(args)
        watch.check_paths()
        observers.extend(stack.enter_context(watch_observers(watch, experiment, config)))
        yield observers
