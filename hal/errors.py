"""Typed errors of depthservo.

Every error says what failed, where, and how to fix it. Library code raises these; the command
line turns them into one readable line (a traceback only with ``--debug``).
"""

from __future__ import annotations


class DepthServoError(Exception):
    """Base class of every error raised on purpose by depthservo."""


class ValidationError(DepthServoError, ValueError):
    """A value type was built from a bad value: names the field and says why."""

    def __init__(self, type_name: str, field: str, reason: str) -> None:
        self.type_name = type_name
        self.field = field
        self.reason = reason
        super().__init__(f"{type_name}.{field}: {reason}")


class ConfigError(DepthServoError):
    """A rig file is invalid: names the file, the key path, what was found and what is allowed."""

    def __init__(self, source: str, key_path: str, message: str) -> None:
        self.source = source
        self.key_path = key_path
        self.message = message
        where = f"{source}: " if source else ""
        super().__init__(f"{where}{key_path}: {message}" if key_path else f"{where}{message}")


class UnknownBackendError(DepthServoError, KeyError):
    """No backend is registered under the requested name."""

    def __init__(self, name: str, known: list[str]) -> None:
        self.name = name
        self.known = known
        super().__init__(f"{name!r} is not a known backend (known: {', '.join(known)})")

    def __str__(self) -> str:  # KeyError would quote the whole message
        return self.args[0]


class BackendContractError(DepthServoError, TypeError):
    """A registered backend does not provide ``kind``, ``Params`` and ``build(name, params, context)``."""


class DuplicateBackendError(DepthServoError):
    """Two targets were registered under one name (a catalogue must not shadow another)."""

    def __init__(self, what: str, name: str, first: str, second: str) -> None:
        self.name = name
        self.targets = (first, second)
        super().__init__(
            f"{what} {name!r} is registered twice: {first} and {second}; rename one of them "
            "(a catalogue cannot replace another's names)"
        )


class DeviceError(DepthServoError):
    """A device failed; carries the device name so that the message says where."""

    def __init__(self, device: str, message: str) -> None:
        self.device = device
        super().__init__(f"{device}: {message}")


class LifecycleError(DeviceError):
    """An operation was asked of a device in a lifecycle state that does not allow it."""


class CommandRejected(DeviceError, ValueError):
    """A command was refused (NaN, infinity, wrong shape, wrong frame); the device was held still."""


class EStopActive(DeviceError):
    """The latched emergency stop is set; only ``reset_estop()`` clears it."""


class DeviceTimeout(DeviceError, TimeoutError):
    """A device or its peer did not answer in time."""


class DeviceLost(DeviceError):
    """A remote device disappeared (its process died or its link closed)."""


class DeviceFault(DeviceError):
    """The device reported a fault of its own (power fault, tow error, beyond a limit, ...)."""


class ProtocolError(DeviceError):
    """A frame or datagram could not be decoded. Parsers count and drop these."""


class MissingDependencyError(DepthServoError, ImportError):
    """An optional library needed by a backend is not installed; says how to install it."""
