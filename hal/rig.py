"""Build a rig's devices from its resolved config through the backend registry.

Devices are built parents first. Each backend's ``build(name, params, context)`` gets the typed
parameters from the resolved rig and a :class:`DeviceContext`: the clock, the device's watchdog
timeout and mount, the devices built so far and the shared resources (one simulated world, one
Zenoh session) of :meth:`BuildContext.resource`. Right after a device is built it learns which
devices of the rig are mounted on it (:meth:`depthservo.hal.interfaces.Device.mount_child`): an
arm takes the hand-eye transform ``e_T_c`` of the camera on its flange that way.

Failures clean up: when a build fails, every device and shared resource built so far is closed
before the error propagates; :meth:`Rig.activate` deactivates what it activated when one device
fails to activate, and a failing ``with rig:`` closes the rig.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypedDict, TypeVar

from pydantic import BaseModel

from depthservo.hal.clock import Clock, SimClock, WallClock
from depthservo.hal.config import DeviceConfig, MountConfig, RigConfig, mount_order, parse_rig, resolve_rig
from depthservo.hal.errors import ConfigError, DepthServoError
from depthservo.hal.interfaces import Device, MotionDevice, activate_or_close
from depthservo.hal.registry import backends

log = logging.getLogger(__name__)
T = TypeVar("T")


@dataclass
class BuildContext:
    """One rig build: the rig, the clock, the devices built so far and the shared resources."""

    rig: RigConfig
    clock: Clock
    source: str = "<rig>"
    devices: dict[str, Device] = field(default_factory=dict)
    resources: dict[str, Any] = field(default_factory=dict)
    closers: list[Callable[[], None]] = field(default_factory=list)

    def resource(self, key: str, factory: Callable[[], T], close: Callable[[T], None] | None = None) -> T:
        """The shared resource ``key``, created by ``factory`` on first request."""
        if key not in self.resources:
            value = factory()
            self.resources[key] = value
            if close is not None:
                self.closers.append(lambda: close(value))
        return self.resources[key]  # type: ignore[no-any-return]

    def for_device(self, name: str) -> DeviceContext:
        return DeviceContext(name, self)

    def close(self) -> None:
        """Close every device (last built first), then every shared resource; errors are logged and
        the first unexpected one is raised once everything is closed."""
        failure: BaseException | None = None
        for dev in reversed(list(self.devices.values())):
            failure = _attempt(dev.close, f"closing {dev.name}", failure)
        while self.closers:
            failure = _attempt(self.closers.pop(), "closing a shared resource", failure)
        if failure is not None:
            raise failure


def _attempt(fn: Callable[[], object], what: str, failure: BaseException | None) -> BaseException | None:
    """Run a clean-up step; log its error and return the first one that is not a DepthServoError."""
    try:
        fn()
    except DepthServoError as exc:
        log.error("%s: %s", what, exc)
    except Exception as exc:
        log.exception("%s failed", what)
        return failure or exc
    return failure


class DeviceOptions(TypedDict, total=False):
    """Constructor keywords a device takes from the rig (:meth:`DeviceContext.options`)."""

    clock: Clock | None
    watchdog_timeout: float


@dataclass(frozen=True)
class DeviceContext:
    """What a backend's ``build(name, params, context)`` sees of the rig for one device."""

    name: str
    shared: BuildContext

    @property
    def rig(self) -> RigConfig:
        return self.shared.rig

    @property
    def clock(self) -> Clock:
        return self.shared.clock

    @property
    def source(self) -> str:
        """The rig file (for error messages)."""
        return self.shared.source

    @property
    def devices(self) -> Mapping[str, Device]:
        """The devices built so far (every mount parent of this one among them)."""
        return self.shared.devices

    @property
    def config(self) -> DeviceConfig:
        return self.shared.rig.devices[self.name]

    @property
    def watchdog_timeout_s(self) -> float:
        """The command watchdog timeout of this device (``watchdog_timeout_s`` of the rig)."""
        return self.config.watchdog_timeout_s

    @property
    def mount(self) -> MountConfig | None:
        return self.config.mount

    def parent(self) -> Device | None:
        """The built device this one is mounted on (None on the world or without a mount)."""
        mount = self.mount
        return None if mount is None or mount.parent == "world" else self.shared.devices.get(mount.parent)

    def children(self) -> dict[str, DeviceConfig]:
        """The devices of the rig mounted directly on this one (built or not)."""
        return self.rig.children(self.name)

    def resource(self, key: str, factory: Callable[[], T], close: Callable[[T], None] | None = None) -> T:
        return self.shared.resource(key, factory, close)

    def error(self, key: str, message: str) -> ConfigError:
        """A :class:`ConfigError` at ``devices.<name>.<key>`` of the rig file."""
        path = f"devices.{self.name}" + (f".{key}" if key else "")
        return ConfigError(self.source, path, message)

    def options(self, device_class: type, wall_time: bool = False) -> DeviceOptions:
        """Constructor keywords from the rig: ``clock`` (None = wall time for a driver that runs in
        wall time whatever the rig's clock) and, for a motion device, ``watchdog_timeout``."""
        opts = DeviceOptions(clock=None if wall_time else self.clock)
        if wall_time and isinstance(self.clock, SimClock):
            log.info("%s: %s runs in wall time, not on the rig's clock", self.name, device_class.__name__)
        if issubclass(device_class, MotionDevice):
            opts["watchdog_timeout"] = self.watchdog_timeout_s
        return opts


class BuiltFromParams:
    """Mixin of a device class that is its own backend and whose constructor takes
    ``(name, params, clock=..., watchdog_timeout=...)``: ``build`` passes the rig's values.

    ``wall_time = True`` for drivers of real hardware whose I/O runs in wall time.
    """

    wall_time: ClassVar[bool] = False

    @classmethod
    def build(cls, name: str, params: BaseModel, context: DeviceContext) -> Any:
        factory: Any = cls
        return factory(name, params, **context.options(cls, cls.wall_time))


class Rig:
    """The devices of one rig, built and owned together."""

    def __init__(self, config: RigConfig, context: BuildContext) -> None:
        self.config = config
        self.context = context
        self.devices = context.devices

    @property
    def clock(self) -> Clock:
        return self.context.clock

    def __getitem__(self, name: str) -> Device:
        return self.devices[name]

    def __iter__(self) -> Iterator[Device]:
        return iter(self.devices.values())

    def resource(self, key: str) -> Any:
        return self.context.resources.get(key)

    def activate(self) -> None:
        """Connect and activate every device. When one fails, those activated before it are
        deactivated again (the failing one keeps its ERROR state) and the error is raised."""
        done: list[Device] = []
        try:
            for dev in self.devices.values():
                dev.connect()
                dev.activate()
                done.append(dev)
        except BaseException:
            for dev in reversed(done):
                _attempt(dev.deactivate, f"rolling back {dev.name}", None)
            raise

    def close(self) -> None:
        self.context.close()

    def __enter__(self) -> Rig:
        activate_or_close(self)
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def build_rig(
    config: RigConfig, clock: Clock | None = None, source: str = "<rig>", only: list[str] | None = None
) -> Rig:
    """Build every device of ``config`` (or those in ``only`` and their mount parents).

    ``config`` is resolved if it is not yet (:func:`depthservo.hal.config.resolve_rig`). When a
    device fails to build (any exception), every device and resource built so far is closed.
    """
    if not all(dev.resolved for dev in config.devices.values()):
        config = resolve_rig(config, source)
    if clock is None:
        clock = SimClock() if config.clock.type == "sim" else WallClock()
    ctx = BuildContext(rig=config, clock=clock, source=source)
    wanted = _with_parents(config, only) if only is not None else None
    try:
        for name in mount_order(config):
            if wanted is not None and name not in wanted:
                continue
            dev_cfg = config.devices[name]
            backend = backends.get(dev_cfg.backend)
            device = backend.build(name, dev_cfg.params, ctx.for_device(name))
            ctx.devices[name] = device
            for child, child_cfg in config.children(name).items():
                transform = child_cfg.mount.transform.matrix() if child_cfg.mount is not None else None
                if transform is not None:
                    device.mount_child(child, child_cfg.kind, transform)
    except BaseException:
        _attempt(ctx.close, "cleaning up after a failed build", None)
        raise
    return Rig(config, ctx)


def _with_parents(config: RigConfig, only: list[str]) -> set[str]:
    wanted: set[str] = set()
    for name in only:
        cur: str | None = name
        while cur is not None and cur in config.devices and cur not in wanted:
            wanted.add(cur)
            mount = config.devices[cur].mount
            cur = mount.parent if mount is not None and mount.parent != "world" else None
    return wanted


def single_device_rig(
    backend: str,
    params: dict[str, Any] | None = None,
    name: str = "device",
    clock: Clock | None = None,
    source: str = "<device>",
    **device: Any,
) -> Rig:
    """A built rig of one device: ``backend`` with ``params`` (and ``mount``, ``watchdog_timeout_s``
    ...), named ``name``. For tools, tests and the conformance suite: ``rig[name]`` is the device."""
    kind = backends.get(backend).kind
    entry = {"kind": kind, "backend": backend, "params": params or {}, **device}
    return build_rig(parse_rig({"name": name, "devices": {name: entry}}, source), clock, source)
