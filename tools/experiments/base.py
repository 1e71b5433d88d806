"""What every experiment shares: its protocol, the run context, parameters and JSON output.

An experiment (a class registered in :mod:`~depthservo.tools.experiments.catalog`) declares the
controller types it runs (``controller_types``) and a ``Params`` model for the rig's
``experiment.params``; ``run(context)`` builds the rig, sets the experiment up, runs the
controller's :class:`~depthservo.controllers.controller.ServoTask` and returns a result dataclass
(``summary()`` is what result.json holds, ``exit_code`` what the command returns).
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Protocol

import numpy as np
from pydantic import BaseModel, ValidationError

from depthservo.controllers.loop import StepObserver
from depthservo.hal.config import RigConfig, pydantic_to_config_error
from depthservo.hal.errors import ConfigError
from depthservo.hal.registry import experiments


@dataclass
class RunContext:
    """Where and how an experiment runs: the rig, its source (for errors), the output folder, the
    step observers (progress display, live viewer) and a stop event (a signal handler sets it)."""

    config: RigConfig
    source: str = "<rig>"
    out: Path | None = None
    observers: list[StepObserver] = field(default_factory=list)
    stop: threading.Event = field(default_factory=threading.Event)


class ExperimentResult(Protocol):
    """What an experiment returns."""

    @property
    def exit_code(self) -> int: ...

    def summary(self) -> dict[str, Any]: ...

    def headline(self) -> str: ...


class Experiment(Protocol):
    controller_types: ClassVar[tuple[str, ...]]
    Params: ClassVar[type[BaseModel]]

    def run(self, context: RunContext) -> ExperimentResult: ...


def experiment_for(config: RigConfig, source: str = "<rig>") -> tuple[Experiment, BaseModel]:
    """The rig's experiment (``servo`` when the rig has no experiment section) and its params."""
    name = config.experiment.type if config.experiment is not None else "servo"
    raw = config.experiment.params if config.experiment is not None else {}
    exp_type = experiments.get(name)
    try:
        params = exp_type.Params.model_validate(raw)
    except ValidationError as exc:
        raise pydantic_to_config_error(exc, source, "experiment.params") from None
    return exp_type(params), params


def check_output_folder(out: Path, flag: str = "--out") -> None:
    """Create ``out`` and check it is writable before a long run (a typed error naming it and the
    option ``flag`` that chose it)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise ConfigError(str(out), flag, f"cannot write there: {exc.strerror or exc}") from None


def jsonable(value: Any) -> Any:
    """Plain JSON: NaN/inf become None, numpy scalars and arrays become numbers and lists."""
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (np.floating, float)):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.bool_,)):
        return bool(value)
    if hasattr(value, "value") and isinstance(getattr(value, "value", None), str):
        return value.value  # enums
    if isinstance(value, Path):
        return str(value)
    return value


def write_json(path: Path, data: Any, indent: int | None = 2) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(jsonable(data), indent=indent) + "\n", encoding="utf-8")
    return path
