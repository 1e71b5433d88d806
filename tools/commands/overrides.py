"""Command-line overrides of a rig, derived from the Params models in one place.

``depthservo run``/``demo``/``sweep`` take, besides a few common options (``--seed``,
``--resolution``, ``--noise``, ``--max-iterations``), one flag per scalar field of the rig's
experiment Params (``--occlusion``, ``--dense-only``, ``--moving``, ``--start-range`` ...) and of
its controller's law Params with a ``law-`` prefix (``--law-depth mean``, ``--law-interaction
current``); a controller whose Params has a ``preset`` field (named law settings, e.g. the
paper's law next to the tuned default) gets ``--law NAME`` for it, applied before the
``--law-*`` refinements; ``--set KEY=VALUE`` reaches any key of the rig file (YAML value syntax).
The rig is validated again after the overrides, so a bad value is an error naming the key.
"""

from __future__ import annotations

import argparse
import enum
import types
import typing
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel

from depthservo.hal.config import RigConfig, parse_rig
from depthservo.hal.errors import ConfigError


@dataclass(frozen=True)
class Flag:
    """One generated option: its argparse dest and the key path it sets in the rig mapping."""

    dest: str
    path: tuple[str, ...]


def _unwrap_optional(annotation: Any) -> Any:
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return annotation


def _argparse_kwargs(annotation: Any) -> dict[str, Any] | None:
    """argparse settings for a field type, or None when it has no flag (models, dicts, lists)."""
    ann = _unwrap_optional(annotation)
    origin = typing.get_origin(ann)
    if ann is bool:
        return {"action": argparse.BooleanOptionalAction}
    if ann in (int, float, str):
        return {"type": ann}
    if ann is Path:
        return {"type": Path}
    if isinstance(ann, type) and issubclass(ann, enum.Enum):
        return {"choices": [m.value for m in ann]}
    if origin is typing.Literal:
        values = typing.get_args(ann)
        if all(isinstance(v, str) for v in values):
            return {"choices": list(values)}
    if origin is tuple:
        args = typing.get_args(ann)
        if args and all(a in (int, float) for a in args) and Ellipsis not in args:
            return {"type": args[0], "nargs": len(args)}
    return None


def _escape(help_text: str) -> str:
    """argparse formats help with %: a literal percent sign must be doubled."""
    return help_text.replace("%", "%%")


def scalar_fields(model: type[BaseModel]) -> Iterator[tuple[str, dict[str, Any], str]]:
    """(field name, argparse kwargs, help) of the model's fields that a flag can set."""
    for name, info in model.model_fields.items():
        kwargs = _argparse_kwargs(info.annotation)
        if kwargs is not None:
            yield name, kwargs, info.description or ""


def add_model_flags(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    model: type[BaseModel],
    path: tuple[str, ...],
    prefix: str = "",
    taken: set[str] | None = None,
) -> list[Flag]:
    """One flag per settable field of ``model``, writing at ``path + (field,)`` of the rig."""
    flags: list[Flag] = []
    taken = taken if taken is not None else set()
    for name, kwargs, help_text in scalar_fields(model):
        option = "--" + (prefix + name).replace("_", "-")
        if option in taken:
            continue
        taken.add(option)
        dest = "ovr_" + (prefix + name)
        if "type" in kwargs and "choices" not in kwargs:
            kwargs = {**kwargs, "metavar": name.upper()}
        parser.add_argument(option, dest=dest, default=None, help=_escape(help_text), **kwargs)
        flags.append(Flag(dest, (*path, name)))
    return flags


def add_controller_flags(
    parser: argparse.ArgumentParser, controller_type: str, taken: set[str]
) -> list[Flag]:
    """``--law PRESET`` (from the controller Params' ``preset`` field) and ``--law-<field>``."""
    from depthservo.hal.registry import controllers

    spec = controllers.get(controller_type)
    fields = spec.Params.model_fields
    group = parser.add_argument_group(f"law of {controller_type!r} (controller.params.law)")
    flags: list[Flag] = []
    preset = fields.get("preset")
    kwargs = _argparse_kwargs(preset.annotation) if preset is not None else None
    if preset is not None and kwargs is not None and "--law" not in taken:
        taken.add("--law")
        group.add_argument(
            "--law", dest="ovr_law_preset", default=None, help=_escape(preset.description or ""), **kwargs
        )
        flags.append(Flag("ovr_law_preset", ("controller", "params", "preset")))
    law_model = fields.get("law")
    if law_model is not None and isinstance(law_model.annotation, type):
        flags += add_model_flags(group, law_model.annotation, ("controller", "params", "law"), "law_", taken)
    return flags


def add_common_flags(parser: argparse.ArgumentParser) -> None:
    """Options every run command has (see the module doc)."""
    parser.add_argument("--seed", type=int, default=None, help="seed of the experiment and the simulation")
    parser.add_argument("--resolution", default=None, help="camera resolution WxH, e.g. 160x120")
    parser.add_argument("--noise", choices=("on", "off"), default=None, help="camera noise model")
    parser.add_argument("--max-iterations", type=int, default=None, help="iteration budget of the loop")
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE",
        help="any key of the rig file, e.g. --set controller.params.policy.residual_floor=0.003",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress display (logs only)")


def _put(data: dict[str, Any], path: tuple[str, ...], value: Any, source: str) -> None:
    cur = data
    for key in path[:-1]:
        nxt = cur.get(key)
        if nxt is None:
            nxt = cur[key] = {}
        if not isinstance(nxt, dict):
            raise ConfigError(source, ".".join(path), f"{key!r} is not a mapping in the rig")
        cur = nxt
    cur[path[-1]] = value


def _camera_params(data: dict[str, Any], source: str) -> dict[str, Any]:
    ctrl = data.get("controller") or {}
    name = (ctrl.get("devices") or {}).get("camera", "camera")
    dev = (data.get("devices") or {}).get(name)
    if not isinstance(dev, dict):
        raise ConfigError(source, "controller.devices.camera", "this rig has no camera to override")
    params = dev.setdefault("params", {})
    if not isinstance(params, dict):
        raise ConfigError(source, f"devices.{name}.params", "must be a mapping")
    return params


def apply_overrides(
    config: RigConfig, args: argparse.Namespace, flags: list[Flag], source: str
) -> RigConfig:
    """The rig with the command line's overrides, validated again."""
    data = config.model_dump(mode="json")
    for flag in flags:
        value = getattr(args, flag.dest, None)
        if value is not None:
            _put(data, flag.path, list(value) if isinstance(value, list) else value, source)
    seed = getattr(args, "seed", None)
    if seed is not None:
        data["simulation"] = {**(data.get("simulation") or {}), "seed": seed}
        if data.get("experiment") is not None:
            _put(data, ("experiment", "params", "seed"), seed, source)
    if getattr(args, "max_iterations", None) is not None:
        _put(data, ("controller", "params", "policy", "max_iterations"), args.max_iterations, source)
    if getattr(args, "noise", None) is not None:
        _camera_params(data, source)["noise"] = args.noise == "on"
    if getattr(args, "resolution", None):
        try:
            w, h = (int(v) for v in str(args.resolution).lower().split("x"))
        except ValueError:
            raise ConfigError(
                source, "--resolution", f"{args.resolution!r}: expected WxH, e.g. 320x240"
            ) from None
        cam = _camera_params(data, source)
        cam["width"], cam["height"] = w, h
    for item in getattr(args, "set", None) or []:
        key, sep, text = str(item).partition("=")
        if not sep or not key:
            raise ConfigError(source, "--set", f"{item!r}: expected KEY=VALUE")
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ConfigError(source, key, f"--set value {text!r} is not valid YAML: {exc}") from None
        _put(data, tuple(key.split(".")), value, source)
    return parse_rig(data, source)
