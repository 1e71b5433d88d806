"""Rig files: one YAML file per rig, validated with typed models.

A rig names a backend per device; swapping simulated for real hardware, or local for remote, is
a change of one word (``backend:``). Every error names the file, the key path and what is allowed::

    rig.yaml: devices.arm.backend: 'sim.viper65' is not a known backend (known: sim.viper650, ...)

Example::

    name: viper650_kinect_dense
    clock: {type: sim}
    simulation: {scene: tabletop, seed: 0}
    devices:
      arm: {kind: arm, backend: sim.viper650}
      camera:
        kind: depth_camera
        backend: sim.kinect
        params: {width: 320, height: 240, noise: true}
        mount: {parent: arm, transform: {translation: [0, 0, 0.05], rpy_deg: [0, 0, 0]}}
    controller: {type: dense_depth, devices: {camera: camera, arm: arm}, params: {gain: 2.5}}
    transport: {type: local}

Reading is bounded so that no file can hang or exhaust ``check`` or ``run``: a rig file is a
regular file (not a FIFO or a device) of at most :data:`MAX_RIG_BYTES`, UTF-8 text, YAML nested at
most :data:`MAX_YAML_DEPTH` deep whose aliases expand to at most :data:`MAX_YAML_NODES` nodes,
without duplicate keys. Every failure is one :class:`~depthservo.hal.errors.ConfigError` line.

:func:`parse_rig` returns the *resolved* rig: each device's ``params`` is the instance of its
backend's ``Params`` model (validated once, here; :func:`depthservo.hal.rig.build_rig` passes it to
the backend's ``build``), and the backends' rig checks (``check_rig``) have run.
"""

from __future__ import annotations

import codecs
import math
import os
import re
import reprlib
import stat
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

from depthservo.hal.errors import ConfigError, DepthServoError, UnknownBackendError
from depthservo.hal.kinematics import make_transform
from depthservo.hal.registry import backends, controllers, experiments

DeviceKind = Literal["depth_camera", "arm", "pan_tilt", "wheeled_base", "imu"]

#: Largest rig file read (bytes).
MAX_RIG_BYTES = 1 << 20
#: Deepest nesting of YAML collections, aliases expanded.
MAX_YAML_DEPTH = 64
#: Most YAML nodes a rig file may expand to (aliases expanded): a rig has a few hundred.
MAX_YAML_NODES = 100_000

_KEY_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")
_short = reprlib.Repr()
_short.maxstring = _short.maxother = 60
_short.maxlist = _short.maxtuple = _short.maxdict = _short.maxset = 4
_short.maxlevel = 2


def check_chunk(name: str, what: str = "name", source: str = "") -> str:
    """A key-expression chunk: letters, digits, ``_ . -`` (no ``/``, wildcards or ``@``)."""
    if not isinstance(name, str) or not _KEY_CHUNK.match(name):
        raise ConfigError(
            source, what, f"{_short.repr(name)} is not a valid name (letters, digits, '_', '.', '-')"
        )
    return name


def check_namespace(ns: str, source: str = "") -> str:
    """A namespace: key chunks separated by ``/``."""
    if not isinstance(ns, str):
        raise ConfigError(source, "transport.namespace", f"must be a string, got {_short.repr(ns)}")
    for chunk in ns.split("/"):
        check_chunk(chunk, "transport.namespace", source)
    return ns


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class TransformConfig(Strict):
    """A rigid transform parent_T_child from a translation (m) and roll-pitch-yaw (deg)."""

    translation: tuple[float, ...] = (0.0, 0.0, 0.0)
    rpy_deg: tuple[float, ...] = (0.0, 0.0, 0.0)

    @field_validator("translation", "rpy_deg")
    @classmethod
    def _three_finite(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if len(v) != 3:
            raise ValueError(f"must be three numbers [x, y, z], got {len(v)}")
        if not all(math.isfinite(x) for x in v):
            raise ValueError("must be three finite numbers")
        return v

    def matrix(self) -> np.ndarray:
        return make_transform(np.array(self.translation), np.radians(self.rpy_deg))


class MountConfig(Strict):
    """Where a device is fixed: on another device of the rig (``parent``) or in the world."""

    parent: str = "world"
    transform: TransformConfig = TransformConfig()


class DeviceConfig(Strict):
    """One device: its kind, backend, parameters, mount and watchdog.

    ``params`` is the mapping read from the file until the rig is resolved (:func:`parse_rig`),
    then the backend's typed ``Params`` instance.
    """

    kind: DeviceKind
    backend: str
    params: Any = Field(default_factory=dict)
    mount: MountConfig | None = None
    watchdog_timeout_s: float = Field(0.1, gt=0.0, le=5.0)

    @field_validator("params")
    @classmethod
    def _mapping(cls, v: object) -> object:
        if isinstance(v, (dict, BaseModel)):
            return v
        raise ValueError(f"must be a mapping of parameters, got {type(v).__name__}")

    @property
    def resolved(self) -> bool:
        """True once ``params`` is the backend's typed model."""
        return isinstance(self.params, BaseModel)


class ControllerConfig(Strict):
    type: str
    devices: dict[str, str] = Field(default_factory=dict)
    params: dict[str, Any] = Field(default_factory=dict)


class ExperimentConfig(Strict):
    """A simulated experiment around the controller (start poses, scripted scene events, metrics):
    ``type`` names one in the experiment registry, ``params`` are its settings."""

    type: str
    params: dict[str, Any] = Field(default_factory=dict)


class ClockConfig(Strict):
    type: Literal["sim", "wall"] = "sim"


class ZenohAuthConfig(Strict):
    user: str
    password: str | None = None
    dictionary_file: str | None = None


class ZenohTlsConfig(Strict):
    root_ca_certificate: str
    connect_certificate: str | None = None
    connect_private_key: str | None = None
    listen_certificate: str | None = None
    listen_private_key: str | None = None


class TransportConfig(Strict):
    type: Literal["local", "zenoh"] = "local"
    namespace: str = "depthservo"
    mode: Literal["peer", "client", "router"] = "peer"
    listen: list[str] = Field(default_factory=list)
    connect: list[str] = Field(default_factory=list)
    multicast_scouting: bool = False
    auth: ZenohAuthConfig | None = None
    tls: ZenohTlsConfig | None = None
    access_control: dict[str, Any] | None = None

    @field_validator("namespace")
    @classmethod
    def _namespace(cls, v: str) -> str:
        for chunk in v.split("/"):
            if not _KEY_CHUNK.match(chunk):
                raise ValueError(
                    f"{_short.repr(v)} is not a valid namespace: '/'-separated names of letters, "
                    "digits, '_', '.', '-'"
                )
        return v


class RigConfig(Strict):
    name: str
    description: str = ""
    clock: ClockConfig = ClockConfig()
    simulation: dict[str, Any] | None = None
    devices: dict[str, DeviceConfig] = Field(min_length=1)
    controller: ControllerConfig | None = None
    experiment: ExperimentConfig | None = None
    transport: TransportConfig = TransportConfig()

    @model_validator(mode="after")
    def _references(self) -> RigConfig:
        for name, dev in self.devices.items():
            if not _KEY_CHUNK.match(name):
                raise KeyedError(
                    f"devices.{name}", "a device name is letters, digits, '_', '.', '-' (it names Zenoh keys)"
                )
            if dev.mount is not None and dev.mount.parent != "world":
                if dev.mount.parent not in self.devices:
                    raise KeyedError(
                        f"devices.{name}.mount.parent",
                        f"{dev.mount.parent!r} is not a device of this rig "
                        f"(devices: {', '.join(self.devices)}, or 'world')",
                    )
                if dev.mount.parent == name:
                    raise KeyedError(f"devices.{name}.mount.parent", "a device cannot be mounted on itself")
        mount_order(self)
        if self.controller is not None:
            for role, dev_name in self.controller.devices.items():
                if dev_name not in self.devices:
                    raise KeyedError(
                        f"controller.devices.{role}",
                        f"{dev_name!r} is not a device of this rig (devices: {', '.join(self.devices)})",
                    )
        return self

    def children(self, parent: str) -> dict[str, DeviceConfig]:
        """The devices mounted directly on ``parent``."""
        return {
            n: d for n, d in self.devices.items() if d.mount is not None and d.mount.parent == parent
        }


def mount_order(rig: RigConfig) -> list[str]:
    """Device names, every mount parent before the devices mounted on it (a cycle is an error)."""
    order: list[str] = []
    for start in rig.devices:
        chain: list[str] = []
        name: str | None = start
        while name is not None and name not in order:
            if name in chain:
                cycle = " -> ".join([*chain[chain.index(name):], name])
                raise KeyedError(f"devices.{name}.mount.parent", f"mount parents form a cycle: {cycle}")
            chain.append(name)
            mount = rig.devices[name].mount
            parent = mount.parent if mount is not None else "world"
            name = parent if parent != "world" and parent in rig.devices else None
        order.extend(reversed(chain))
    return order


class KeyedError(ValueError):
    """A validator's error that names its own key path (relative to the model being validated)."""

    def __init__(self, key_path: str, message: str) -> None:
        super().__init__(message)
        self.key_path = key_path
        self.message = message


def _loc(loc: tuple[int | str, ...]) -> str:
    return ".".join(str(p) for p in loc)


def _describe(err: Mapping[str, Any]) -> tuple[str, str]:
    key = _loc(err["loc"])
    ctx_err = (err.get("ctx") or {}).get("error")
    if isinstance(ctx_err, KeyedError):
        return ctx_err.key_path, ctx_err.message
    kind, msg = err["type"], err["msg"]
    if kind == "extra_forbidden":
        return key, f"unknown field {_short.repr(err['loc'][-1])}"
    if kind == "missing":
        return key, "required key is missing"
    if kind == "literal_error":
        return key, f"{_short.repr(err.get('input'))} is not allowed ({msg.removeprefix('Input should be ')})"
    if kind == "value_error":
        return key, msg.removeprefix("Value error, ")
    return key, f"{msg} (got {_short.repr(err.get('input'))})"


def _one_line(text: str) -> str:
    return " ".join(text.split())


def pydantic_to_config_error(exc: ValidationError, source: str, prefix: str = "") -> ConfigError:
    """Turn a pydantic error into a one-line :class:`ConfigError` naming the key path(s)."""
    lines = []
    first_key = ""
    for err in exc.errors(include_url=False):
        key, message = _describe(err)
        key = f"{prefix}.{key}" if prefix and key else (prefix or key)
        first_key = first_key or key
        lines.append((key, _one_line(message)))
    if len(lines) == 1:
        return ConfigError(source, *lines[0])
    more = lines[1:4]
    detail = "; ".join(f"{k}: {m}" for k, m in more) + ("; ..." if len(lines) > 4 else "")
    return ConfigError(source, first_key, f"{lines[0][1]} (and {len(lines) - 1} more: {detail})")


# ------------------------------------------------------------------------------------------------
# Resolution: backends, kinds, typed parameters, rig checks
# ------------------------------------------------------------------------------------------------


def parse_rig(data: object, source: str = "<rig>") -> RigConfig:
    """Validate a mapping as a rig and resolve it (backends, kinds, typed parameters, rig checks)."""
    if not isinstance(data, dict):
        raise ConfigError(source, "", f"a rig file must be a mapping, got {type(data).__name__}")
    try:
        rig = RigConfig.model_validate(data)
    except ValidationError as exc:
        raise pydantic_to_config_error(exc, source) from None
    return resolve_rig(rig, source)


def backend_of(dev: DeviceConfig, name: str, source: str) -> Any:
    """The registered backend of device ``name``, checked against the device's kind."""
    key = f"devices.{name}.backend"
    try:
        backend = backends.get(dev.backend)
    except UnknownBackendError as exc:
        raise ConfigError(source, key, str(exc)) from None
    except DepthServoError as exc:
        raise ConfigError(source, key, f"backend {dev.backend!r} failed to load: {exc}") from None
    if backend.kind != dev.kind:
        raise ConfigError(
            source, f"devices.{name}.kind",
            f"{dev.kind!r} does not match backend {dev.backend!r}, which is a {backend.kind!r}",
        )
    return backend


def resolve_rig(rig: RigConfig, source: str = "<rig>") -> RigConfig:
    """``rig`` with every device's ``params`` validated into its backend's model (once: a device
    already resolved keeps its model), the backends' ``check_rig`` run and the controller checked."""
    devices: dict[str, DeviceConfig] = {}
    for name, dev in rig.devices.items():
        backend = backend_of(dev, name, source)
        if not dev.resolved:
            params = validate_params(backend, dev.params, source, f"devices.{name}.params")
            dev = dev.model_copy(update={"params": params})
        devices[name] = dev
    resolved = rig.model_copy(update={"devices": devices})
    for name, dev in devices.items():
        check = getattr(backends.get(dev.backend), "check_rig", None)
        if callable(check):
            check(resolved, name, source)
    _check_controller(resolved, source)
    _check_experiment(resolved, source)
    return resolved


def _registered(registry: Any, name: str, section: str, source: str) -> Any:
    """``registry.get(name)`` as a ConfigError naming ``<section>.type`` and the known names."""
    try:
        return registry.get(name)
    except UnknownBackendError as exc:
        raise ConfigError(
            source, f"{section}.type", str(exc).replace("known backend", f"known {section}")
        ) from None


def _check_controller(rig: RigConfig, source: str) -> None:
    if rig.controller is None:
        return
    ctrl = _registered(controllers, rig.controller.type, "controller", source)
    validate_params(ctrl, rig.controller.params, source, "controller.params")
    for role, want_kind in getattr(ctrl, "roles", {}).items():
        dev_name = rig.controller.devices.get(role)
        if dev_name is None:
            raise ConfigError(
                source, f"controller.devices.{role}",
                f"required key is missing: name the {want_kind} device this controller drives",
            )
        if rig.devices[dev_name].kind != want_kind:
            raise ConfigError(
                source, f"controller.devices.{role}",
                f"device {dev_name!r} is a {rig.devices[dev_name].kind}, expected a {want_kind}",
            )


def _check_experiment(rig: RigConfig, source: str) -> None:
    if rig.experiment is None:
        return
    if rig.controller is None:
        raise ConfigError(source, "experiment", "an experiment runs a controller: add a controller section")
    exp = _registered(experiments, rig.experiment.type, "experiment", source)
    validate_params(exp, rig.experiment.params, source, "experiment.params")
    wanted = getattr(exp, "controller_types", ())
    if wanted and rig.controller.type not in wanted:
        raise ConfigError(
            source, "experiment.type",
            f"{rig.experiment.type!r} runs a {' or '.join(wanted)} controller, not {rig.controller.type!r}",
        )


def validate_params(target: Any, params: dict[str, Any], source: str, prefix: str) -> BaseModel | None:
    """Validate ``params`` with ``target.Params`` (a pydantic model) when the target has one."""
    model = getattr(target, "Params", None)
    if model is None:
        if params:
            raise ConfigError(source, prefix, f"{target.__name__} takes no parameters")
        return None
    try:
        return model.model_validate(params)  # type: ignore[no-any-return]
    except ValidationError as exc:
        raise pydantic_to_config_error(exc, source, prefix) from None


# ------------------------------------------------------------------------------------------------
# Reading a rig file, with bounds
# ------------------------------------------------------------------------------------------------


class _Refused(yaml.MarkedYAMLError):
    """Valid YAML that a rig file may not hold (too deep, duplicate keys)."""


class _BoundedLoader(yaml.SafeLoader):
    """SafeLoader that refuses deep nesting while composing and duplicate keys while constructing."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent: Node | None, index: int) -> Node | None:  # type: ignore[override]
        self._depth += 1
        try:
            if self._depth > MAX_YAML_DEPTH:
                mark = self.peek_event().start_mark
                raise _Refused(problem=f"nested more than {MAX_YAML_DEPTH} levels deep", problem_mark=mark)
            return super().compose_node(parent, index)  # type: ignore[no-untyped-call]
        finally:
            self._depth -= 1

    def construct_mapping(self, node: MappingNode, deep: bool = False) -> dict[Any, Any]:
        first_line: dict[Any, int] = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue  # merged keys may be overridden
            key = self.construct_object(key_node, deep=True)  # type: ignore[no-untyped-call]
            try:
                if key in first_line:
                    raise _Refused(
                        problem=f"duplicate key {_short.repr(key)} (first at line {first_line[key] + 1})",
                        problem_mark=key_node.start_mark,
                    )
                first_line[key] = key_node.start_mark.line
            except TypeError:
                continue  # an unhashable key: SafeConstructor reports it
        return super().construct_mapping(node, deep=deep)  # type: ignore[no-any-return]


def _expansion(root: Node, source: str) -> None:
    """Refuse alias bombs and recursive aliases: bound the node count and depth, aliases expanded."""
    sizes: dict[int, tuple[int, int]] = {}
    active: set[int] = set()

    def walk(node: Node) -> tuple[int, int]:
        key = id(node)
        if key in sizes:
            return sizes[key]
        if key in active:
            raise ConfigError(source, "", f"YAML alias at line {node.start_mark.line + 1} refers to itself")
        active.add(key)
        count, depth = 1, 0
        if isinstance(node, SequenceNode):
            children: list[Node] = list(node.value)
        elif isinstance(node, MappingNode):
            children = [n for pair in node.value for n in pair]
        else:
            children = []
        for child in children:
            c, d = walk(child)
            count += c
            depth = max(depth, d)
            if count > MAX_YAML_NODES:
                raise ConfigError(
                    source, "",
                    f"YAML expands to more than {MAX_YAML_NODES} nodes (aliases expanded; an alias bomb?) "
                    f"at line {node.start_mark.line + 1}",
                )
        depth += 0 if isinstance(node, ScalarNode) else 1
        if depth > MAX_YAML_DEPTH:
            raise ConfigError(
                source, "", f"YAML nests more than {MAX_YAML_DEPTH} levels (aliases expanded) "
                f"at line {node.start_mark.line + 1}",
            )
        active.discard(key)
        sizes[key] = (count, depth)
        return count, depth

    walk(root)


def read_rig_text(path: str | Path) -> str:
    """The text of a rig file: a regular UTF-8 file of at most :data:`MAX_RIG_BYTES` bytes.

    The file type is checked before the file is opened (a FIFO would block the open, /dev/zero
    never ends) and again on the open descriptor.
    """
    source = str(path)
    try:
        st = os.stat(path)
        _check_file(st, source)
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0))
    except FileNotFoundError:
        raise ConfigError(source, "", "no such file") from None
    except OSError as exc:
        raise ConfigError(source, "", f"cannot read: {exc.strerror or exc}") from None
    try:
        _check_file(os.fstat(fd), source)
        with os.fdopen(fd, "rb", closefd=False) as f:
            data = f.read(MAX_RIG_BYTES + 1)
    except OSError as exc:
        raise ConfigError(source, "", f"cannot read: {exc.strerror or exc}") from None
    finally:
        os.close(fd)
    if len(data) > MAX_RIG_BYTES:
        raise ConfigError(source, "", f"larger than {MAX_RIG_BYTES} bytes; a rig file is small YAML")
    return decode_rig_bytes(data, source)


def _check_file(st: os.stat_result, source: str) -> None:
    mode = st.st_mode
    if stat.S_ISDIR(mode):
        raise ConfigError(source, "", "is a folder, not a rig file")
    if not stat.S_ISREG(mode):
        what = (
            "a FIFO" if stat.S_ISFIFO(mode) else "a character device" if stat.S_ISCHR(mode)
            else "a block device" if stat.S_ISBLK(mode) else "a socket" if stat.S_ISSOCK(mode)
            else "not a regular file"
        )
        raise ConfigError(source, "", f"is {what}; a rig file must be a regular file")
    if st.st_size > MAX_RIG_BYTES:
        raise ConfigError(
            source, "", f"is {st.st_size} bytes, larger than {MAX_RIG_BYTES}; a rig file is small YAML"
        )


_BOMS = (
    (codecs.BOM_UTF32_LE, "UTF-32"),
    (codecs.BOM_UTF32_BE, "UTF-32"),
    (codecs.BOM_UTF16_LE, "UTF-16"),
    (codecs.BOM_UTF16_BE, "UTF-16"),
)


def decode_rig_bytes(data: bytes, source: str) -> str:
    """UTF-8 (optionally with a BOM) to text; UTF-16/32 and binary files are refused."""
    for bom, name in _BOMS:
        if data.startswith(bom):
            raise ConfigError(source, "", f"is {name} text; save it as UTF-8")
    nul = data.find(b"\x00")
    if nul >= 0:
        line = data.count(b"\n", 0, nul) + 1
        raise ConfigError(
            source, "", f"holds a NUL byte at line {line} (UTF-16 or a binary file?); save it as UTF-8"
        )
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise ConfigError(
            source, "", f"is not UTF-8 (byte 0x{data[exc.start]:02x} at line {line}); save it as UTF-8"
        ) from None


def parse_yaml(text: str, source: str = "<rig>") -> Any:
    """YAML text to Python data, bounded (depth, alias expansion) and without duplicate keys."""
    loader: _BoundedLoader | None = None
    try:
        loader = _BoundedLoader(text)  # the reader refuses control characters here already
        node = loader.get_single_node()  # type: ignore[no-untyped-call]
        if node is None:
            return None
        _expansion(node, source)
        return loader.construct_document(node)  # type: ignore[no-untyped-call]
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        problem = exc.problem or exc.context or "invalid YAML"
        what = "" if isinstance(exc, _Refused) else "YAML syntax error at "
        raise ConfigError(source, "", _one_line(f"{what}{where}{problem}")) from None
    except yaml.reader.ReaderError as exc:
        raise ConfigError(
            source, "", f"unacceptable character #x{exc.character:04x} at position {exc.position}"
        ) from None
    except yaml.YAMLError as exc:
        raise ConfigError(source, "", _one_line(f"invalid YAML: {exc}")) from None
    finally:
        if loader is not None:
            loader.dispose()  # type: ignore[no-untyped-call]


def load_rig(path: str | Path) -> RigConfig:
    """Read, validate and resolve a rig file; every failure is a one-line :class:`ConfigError`."""
    source = str(path)
    return parse_rig(parse_yaml(read_rig_text(path), source), source)
