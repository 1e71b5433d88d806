"""Backend and controller registries, filled from entry points and imported lazily.

A package declares a catalogue under the entry-point group ``depthservo.backends`` (or
``depthservo.controllers``): a plain ``dict`` mapping a backend name to ``"module:attribute"``.
Loading the catalogue imports nothing heavy; the module behind a name is imported only when a rig
asks for that name. Third-party packages add backends the same way, in their own pyproject::

    [project.entry-points."depthservo.backends"]
    mylab = "mylab.depthservo_catalog:BACKENDS"

A name belongs to one target: when two catalogues (or a catalogue and :meth:`Registry.register`)
name the same backend with different targets, the name is refused with a
:class:`~depthservo.hal.errors.DuplicateBackendError` naming both, so that a plug-in can never
silently replace a built-in backend.

A backend (:class:`Backend`) provides ``kind`` (a device kind), ``Params`` (a pydantic model of
its parameters; :class:`NoParams` when it takes none) and ``build(name, params, context)``, which
gets the typed parameters and a :class:`depthservo.hal.rig.DeviceContext` (clock, watchdog
timeout, mount, shared resources, devices built so far). The contract is checked when the backend
is registered or first imported (:func:`check_backend`). A backend may also define
``check_rig(rig, name, source)``, run when a rig is resolved, for checks that need the whole rig
(for example the ``simulation:`` section a simulated device will need).

Catalogues can also be named, without packaging, in an environment variable (a comma-separated
list of ``module:attribute``): ``DEPTHSERVO_BACKENDS``, ``DEPTHSERVO_CONTROLLERS``,
``DEPTHSERVO_EXPERIMENTS`` (e.g. test backends for a child process).
"""

from __future__ import annotations

import importlib
import inspect
import logging
import os
from collections.abc import Callable
from importlib.metadata import entry_points
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from pydantic import BaseModel, ConfigDict

from depthservo.hal.errors import (
    BackendContractError,
    DepthServoError,
    DuplicateBackendError,
    UnknownBackendError,
)
from depthservo.hal.interfaces import DEVICE_KINDS, Device

if TYPE_CHECKING:
    from depthservo.hal.rig import DeviceContext

log = logging.getLogger(__name__)

BACKEND_GROUP = "depthservo.backends"
CONTROLLER_GROUP = "depthservo.controllers"
EXPERIMENT_GROUP = "depthservo.experiments"


class NoParams(BaseModel):
    """The ``Params`` of a backend that takes no parameters (any key is an error)."""

    model_config = ConfigDict(extra="forbid", frozen=True)


@runtime_checkable
class Backend(Protocol):
    """What a device backend provides (usually the device class itself, ``build`` a classmethod)."""

    kind: str
    Params: type[BaseModel]

    def build(self, name: str, params: Any, context: DeviceContext) -> Device:
        """The device ``name`` from its validated ``params`` (an instance of ``Params``)."""
        ...


def import_target(target: str) -> Any:
    """Import ``"package.module:attribute"`` and return the attribute."""
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
        return getattr(module, attr) if attr else module
    except ImportError as exc:
        raise DepthServoError(f"cannot import {target!r}: {exc}") from exc
    except AttributeError:
        raise DepthServoError(f"module {module_name!r} has no attribute {attr!r}") from None


def target_name(target: str | object) -> str:
    """``"module:qualname"`` of a registered target (a string is returned as it is)."""
    if isinstance(target, str):
        return target
    return f"{getattr(target, '__module__', '?')}:{getattr(target, '__qualname__', type(target).__name__)}"


def check_backend(name: str, target: str, obj: object) -> None:
    """Raise :class:`BackendContractError` unless ``obj`` provides kind, Params and build."""
    problems = []
    kind = getattr(obj, "kind", None)
    if kind not in DEVICE_KINDS:
        problems.append(f"kind is {kind!r}, not one of {', '.join(DEVICE_KINDS)}")
    params = getattr(obj, "Params", None)
    if not (isinstance(params, type) and issubclass(params, BaseModel)):
        problems.append(f"Params is {params!r}, not a pydantic model class (NoParams when it takes none)")
    build = getattr(obj, "build", None)
    if not callable(build):
        problems.append("it has no build(name, params, context)")
    else:
        try:
            inspect.signature(build).bind("name", None, None)
        except TypeError:
            problems.append(f"build{inspect.signature(build)} does not take (name, params, context)")
        except ValueError:  # no signature to inspect (a builtin): trust it
            pass
    if isinstance(obj, type) and issubclass(obj, Device) and kind in DEVICE_KINDS:
        base = DEVICE_KINDS[kind]
        if not issubclass(obj, base):
            problems.append(f"{obj.__name__} says kind {kind!r} but is not a {base.__name__}")
    if problems:
        raise BackendContractError(
            f"backend {name!r} ({target}) breaks the backend contract: {'; '.join(problems)} "
            "(see the README, 'Adding a backend')"
        )


class Registry:
    """Names -> lazily imported objects, from an entry-point group plus explicit registrations.

    ``check(name, target, obj)`` runs once per name when its object is registered or imported.
    """

    def __init__(
        self, group: str, what: str = "backend", check: Callable[[str, str, object], None] | None = None
    ) -> None:
        self.group = group
        self.env_var = "DEPTHSERVO_" + group.rsplit(".", 1)[-1].upper()
        self.what = what
        self._check = check
        self._targets: dict[str, str | Any] | None = None
        self._origins: dict[str, str] = {}
        self._conflicts: dict[str, DuplicateBackendError] = {}
        self._loaded: dict[str, Any] = {}

    def _catalogue(self) -> dict[str, str | Any]:
        if self._targets is None:
            targets: dict[str, str | Any] = {}
            for ep in entry_points(group=self.group):
                try:
                    catalogue = ep.load()
                except Exception as exc:  # a broken plugin must not break the others
                    log.warning("entry point %s in %s failed to load: %s", ep.name, self.group, exc)
                    continue
                dist = getattr(getattr(ep, "dist", None), "name", "?")
                entries = catalogue if isinstance(catalogue, dict) else {ep.name: catalogue}
                for name, target in entries.items():
                    self._add(targets, name, target, f"entry point {ep.name!r} of {dist}")
            env = os.environ.get(self.env_var, "")
            for spec in filter(None, (t.strip() for t in env.split(","))):
                catalogue = import_target(spec)
                if not isinstance(catalogue, dict):
                    raise DepthServoError(f"{self.env_var}: {spec} is not a dict name -> 'module:attr'")
                for name, target in catalogue.items():
                    self._add(targets, name, target, f"{self.env_var} {spec}")
            self._targets = targets
        return self._targets

    def _add(self, targets: dict[str, str | Any], name: str, target: str | Any, origin: str) -> None:
        old = targets.get(name)
        if old is not None and target_name(old) != target_name(target):
            first = f"{target_name(old)} ({self._origins[name]})"
            second = f"{target_name(target)} ({origin})"
            error = DuplicateBackendError(self.what, name, first, second)
            self._conflicts[name] = error
            log.error("%s", error)
            return
        if old is None:
            targets[name] = target
            self._origins[name] = origin

    def register(self, name: str, target: str | Any) -> None:
        """Add a name: a ``"module:attr"`` string or the object itself (checked at once).

        Registering the same target again is a no-op; another target under a taken name raises
        :class:`DuplicateBackendError`.
        """
        catalogue = self._catalogue()
        old = catalogue.get(name)
        if old is not None and target_name(old) != target_name(target):
            first = f"{target_name(old)} ({self._origins[name]})"
            raise DuplicateBackendError(self.what, name, first, f"{target_name(target)} (register())")
        if not isinstance(target, str) and self._check is not None and name not in self._loaded:
            self._check(name, target_name(target), target)
        if old is None:
            catalogue[name] = target
            self._origins[name] = "register()"
        if not isinstance(target, str):
            self._loaded[name] = target

    def names(self) -> list[str]:
        return sorted(self._catalogue())

    def __contains__(self, name: object) -> bool:
        return name in self._catalogue()

    def get(self, name: str) -> Any:
        """The object registered under ``name``, importing its module on first use."""
        if name in self._loaded:
            return self._loaded[name]
        catalogue = self._catalogue()
        if name in self._conflicts:
            raise self._conflicts[name]
        if name not in catalogue:
            raise UnknownBackendError(name, self.names())
        target = catalogue[name]
        obj = import_target(target) if isinstance(target, str) else target
        if self._check is not None:
            self._check(name, target_name(target), obj)
        self._loaded[name] = obj
        return obj

    def target(self, name: str) -> str:
        return target_name(self._catalogue()[name])


backends = Registry(BACKEND_GROUP, "backend", check_backend)
controllers = Registry(CONTROLLER_GROUP, "controller")
experiments = Registry(EXPERIMENT_GROUP, "experiment")
