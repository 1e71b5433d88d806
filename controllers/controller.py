"""A controller type: how a rig's devices become a servo loop (what the controller registry holds).

A rig's ``controller: {type, devices, params}`` names a :class:`ControllerSpec` in the controller
registry (entry-point group ``depthservo.controllers``). The spec declares the roles it needs
(role -> device kind), its ``Params`` model (validated once, from ``controller.params``), and
builds a :class:`ServoTask` from the devices: the pure law, where its measurements come from,
where its commands go, the stop policy and the period. The same task runs in-process
(:class:`~depthservo.controllers.loop.ServoLoop`), inside an experiment, or as a Zenoh service
(:mod:`depthservo.controllers.service`), unchanged.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Protocol

from pydantic import BaseModel, ValidationError

from depthservo.controllers.base import Law
from depthservo.controllers.loop import Actuator, Sensor, ServoLoop
from depthservo.controllers.task import StopPolicy
from depthservo.hal.clock import Clock
from depthservo.hal.config import RigConfig, pydantic_to_config_error
from depthservo.hal.errors import ConfigError
from depthservo.hal.interfaces import Arm, DepthCamera, Device, Imu, PanTilt, WheeledBase
from depthservo.hal.registry import controllers

#: Device kind names of the rig file -> the interface a role's device must implement.
KIND_INTERFACES: dict[str, type[Device]] = {
    "depth_camera": DepthCamera,
    "arm": Arm,
    "pan_tilt": PanTilt,
    "wheeled_base": WheeledBase,
    "imu": Imu,
}


@dataclass
class ServoTask:
    """Everything a loop needs, built by a spec from a rig's devices."""

    law: Law[Any, Any]
    sensor: Sensor[Any]
    actuator: Actuator
    policy: StopPolicy
    period_s: float | None = None

    def loop(self, clock: Clock, **kwargs: Any) -> ServoLoop[Any]:
        """A :class:`ServoLoop` over this task (kwargs: pose_error, observers)."""
        return ServoLoop(
            self.law, self.sensor, self.actuator, clock, self.policy, self.period_s, **kwargs
        )


@dataclass(frozen=True)
class RetargetRequest:
    """A decoded ``retarget`` payload: a JSON value, or a depth frame (e.g. a desired depth map)."""

    json: Any = None
    frame: Any = None


class ControllerSpec(Protocol):
    """A controller type (see the module doc).

    A spec may also declare ``registered_depth_roles`` (a tuple of camera roles): its law reads
    depth at colour-pixel coordinates, so those cameras must have depth registered to colour
    (checked by :func:`role_devices`).
    """

    roles: ClassVar[dict[str, str]]
    Params: ClassVar[type[BaseModel]]

    def build(self, params: Any, devices: Mapping[str, Device]) -> ServoTask: ...

    def decode_reference(self, request: RetargetRequest, task: ServoTask) -> Any:
        """The law's reference from a ``retarget`` query of the controller service."""
        ...

    def reference_from_file(self, path: Path, task: ServoTask) -> Any:
        """The law's reference from a file (a depth PNG, a JSON description)."""
        ...

    def default_reference(self, task: ServoTask) -> Any:
        """The reference when none is given (None: the controller waits for one)."""
        ...


def controller_spec(config: RigConfig, source: str = "<rig>") -> ControllerSpec:
    """The spec of the rig's controller type (a typed error when there is none)."""
    if config.controller is None:
        raise ConfigError(source, "controller", "this rig has no controller")
    spec_type = controllers.get(config.controller.type)
    spec: ControllerSpec = spec_type() if isinstance(spec_type, type) else spec_type
    return spec


def controller_params(spec: ControllerSpec, config: RigConfig, source: str = "<rig>") -> Any:
    """``controller.params`` validated by the spec's Params (errors name the key)."""
    raw = config.controller.params if config.controller is not None else {}
    try:
        return spec.Params.model_validate(raw)
    except ValidationError as exc:
        raise pydantic_to_config_error(exc, source, "controller.params") from None


def role_devices(
    spec: ControllerSpec, config: RigConfig, devices: Mapping[str, Device], source: str = "<rig>"
) -> dict[str, Device]:
    """role -> device for the spec's roles, checked against the kinds they need."""
    names = config.controller.devices if config.controller is not None else {}
    out: dict[str, Device] = {}
    for role, kind in spec.roles.items():
        name = names.get(role, role)
        if name not in devices:
            raise ConfigError(
                source, f"controller.devices.{role}",
                f"no device {name!r} in the rig (devices: {', '.join(sorted(devices))})",
            )
        device = devices[name]
        wanted = KIND_INTERFACES[kind]
        if not isinstance(device, wanted):
            raise ConfigError(
                source, f"controller.devices.{role}",
                f"{name!r} is a {type(device).__name__}; the {role} role needs a {kind}",
            )
        out[role] = device
    for role in getattr(spec, "registered_depth_roles", ()):
        check_registered_depth(out[role], config.controller.type if config.controller else "?", role, source)
    return out


def check_registered_depth(device: Device, controller: str, role: str, source: str = "<rig>") -> None:
    """Refuse a camera whose depth is not registered to its colour image for a law that reads depth
    at colour pixels (:attr:`DepthCamera.registered_depth`)."""
    if isinstance(device, DepthCamera) and not device.registered_depth:
        raise ConfigError(
            source, f"devices.{device.name}.params",
            f"controller {controller} reads depth at colour pixels but camera {device.name!r} gives depth "
            "not registered to colour (role " + role + "); register it: kinect.freenect depth_format: "
            "registered (or a registration calibration), sim.kinect registered: true",
        )


def build_task(config: RigConfig, devices: Mapping[str, Device], source: str = "<rig>") -> ServoTask:
    """The rig's controller as a :class:`ServoTask` over ``devices``."""
    spec = controller_spec(config, source)
    params = controller_params(spec, config, source)
    return spec.build(params, role_devices(spec, config, devices, source))
