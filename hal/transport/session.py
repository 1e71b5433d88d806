"""Zenoh sessions from a rig's ``transport`` section, and the key layout of a served rig.

Defaults are the embedded, router-less setup: peers on 127.0.0.1 with explicit listen/connect
endpoints and multicast scouting off (so that nothing depends on multicast). The ``transport``
section of a rig maps onto the Zenoh configuration as follows:

==========================  ======================================================================
rig key                      Zenoh configuration
==========================  ======================================================================
mode                        ``mode`` (peer, client or router)
listen / connect            ``listen/endpoints``, ``connect/endpoints`` (peers with no listen
                            endpoint listen on ``tcp/127.0.0.1:0`` so that local peers can mesh)
multicast_scouting          ``scouting/multicast/enabled``
auth                        ``transport/auth/usrpwd/{user, password, dictionary_file}``
tls                         ``transport/link/tls/{root_ca_certificate, listen_*, connect_*}``,
                            ``enable_mtls`` when this node has both a listen and a connect identity
access_control              either Zenoh's own ``access_control`` document (has ``rules``), passed
                            through, or the short form below
==========================  ======================================================================

Short form of ``access_control`` (see docs/zenoh_transport.md, docs/security.md)::

    access_control:
      command_publishers: [controller]   # user names that may command devices and controllers
      device_publishers: [device]        # user names of the device servers (state, frames, health)
      zenoh_rules: true                  # also deny everyone else in Zenoh's access control
      max_command_age_s: 5.0             # signed messages older than this are refused

Key layout under the rig namespace ``ns`` (see :class:`DeviceKeys`, :class:`ControllerKeys`)::

    ns/<device>/depth | joint_state | odometry | imu     state and frames (published by the server)
    ns/<device>/info | intrinsics | limits | health     queryables
    ns/<device>/cmd/<command>                            commands (subscriber)
    ns/<device>/cmd/lifecycle                            lifecycle transitions (queryable)
    ns/<device>/alive                                    liveliness token
    ns/ctl/<name>/status | info | alive | cmd/<verb>     controller services
"""

from __future__ import annotations

import atexit
import json
import logging
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from depthservo.hal.config import TransportConfig, check_chunk, check_namespace, pydantic_to_config_error
from depthservo.hal.errors import ConfigError, DepthServoError
from depthservo.hal.transport.security import (
    NodeSecurity,
    PublishedCheck,
    Signer,
    Verifier,
    new_epoch,
    read_dictionary,
)

log = logging.getLogger(__name__)

#: Default endpoint of ``depthservo serve`` when the rig names none.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
CONTROLLER_SPACE = "ctl"
_RAW_ACL_KEYS = {"enabled", "default_permission", "rules", "subjects", "policies"}


class CommandAccess(BaseModel):
    """Short form of ``transport.access_control``: who may command, who may publish device data."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    command_publishers: list[str] = Field(
        min_length=1, description="Zenoh user names allowed to command devices and controllers"
    )
    device_publishers: list[str] = Field(
        min_length=1,
        description="Zenoh user names of the device servers: only they may publish state, frames, "
        "health and device info (e.g. [device])",
    )
    zenoh_rules: bool = Field(True, description="also deny everyone else in Zenoh's access control")
    max_command_age_s: float = Field(5.0, gt=0.0, description="refuse signed messages older than this")


@dataclass(frozen=True)
class DeviceKeys:
    """Key expressions of one served device."""

    namespace: str
    device: str

    def __post_init__(self) -> None:
        check_namespace(self.namespace)
        check_chunk(self.device, "device name")
        if self.device == CONTROLLER_SPACE:
            raise ConfigError("", "device name", f"{CONTROLLER_SPACE!r} is reserved for controller services")

    @property
    def base(self) -> str:
        return f"{self.namespace}/{self.device}"

    def state(self, topic: str) -> str:
        return f"{self.base}/{topic}"

    def query(self, what: str) -> str:
        return f"{self.base}/{what}"

    def cmd(self, command: str) -> str:
        return f"{self.base}/cmd/{command}"

    @property
    def cmd_all(self) -> str:
        return f"{self.base}/cmd/**"

    @property
    def lifecycle(self) -> str:
        return self.cmd("lifecycle")

    @property
    def alive(self) -> str:
        return f"{self.base}/alive"


@dataclass(frozen=True)
class ControllerKeys:
    """Key expressions of one controller service."""

    namespace: str
    name: str

    def __post_init__(self) -> None:
        check_namespace(self.namespace)
        check_chunk(self.name, "controller name")

    @property
    def base(self) -> str:
        return f"{self.namespace}/{CONTROLLER_SPACE}/{self.name}"

    @property
    def status(self) -> str:
        return f"{self.base}/status"

    @property
    def info(self) -> str:
        return f"{self.base}/info"

    @property
    def alive(self) -> str:
        return f"{self.base}/alive"

    def cmd(self, verb: str) -> str:
        return f"{self.base}/cmd/{verb}"


def command_access(transport: TransportConfig) -> CommandAccess | None:
    """The short form of ``access_control`` when the rig uses it, else None."""
    acl = transport.access_control
    if not acl or _RAW_ACL_KEYS & set(acl):
        return None
    try:
        return CommandAccess.model_validate(acl)
    except ValidationError as exc:
        raise pydantic_to_config_error(exc, "", "transport.access_control") from None


#: Keys under ``ns/<device>/`` that only a device server publishes, answers or declares.
DEVICE_TOPICS = ("depth", "joint_state", "odometry", "imu")
DEVICE_QUERIES = ("info", "intrinsics", "limits", "health", "cmd/lifecycle")


def zenoh_access_control(transport: TransportConfig) -> dict[str, Any] | None:
    """Zenoh's ``access_control`` document for this node, or None when access control is off.

    Short form: ``default_permission: allow``, and at ingress, for every dictionary user that is
    not allowed: no ``put``/``delete``/``query`` on command keys (not a command publisher); no
    ``put``/``delete`` of device state and frames, no ``reply``/``declare_queryable`` on device
    queries, no liveliness token on device keys (not a device publisher); no status, replies or
    liveliness tokens of controller services (not a command publisher, the controllers' identity).
    """
    acl = transport.access_control
    if not acl:
        return None
    if _RAW_ACL_KEYS & set(acl):
        return {"enabled": True, **acl}
    access = command_access(transport)
    if access is None or not access.zenoh_rules:
        return None
    if transport.auth is None or transport.auth.dictionary_file is None:
        log.warning(
            "access_control: no auth.dictionary_file on this node, so Zenoh cannot tell users apart "
            "here; commands and published data are still checked by their signatures"
        )
        return None
    users = set(read_dictionary(transport.auth.dictionary_file))
    not_commanders = sorted(users - set(access.command_publishers))
    not_devices = sorted(users - set(access.device_publishers))
    ns = transport.namespace
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    if not_commanders:
        rules += [
            {
                "id": "depthservo-deny-commands",
                "permission": "deny",
                "flows": ["ingress"],
                "messages": ["put", "delete", "query"],
                "key_exprs": [f"{ns}/**/cmd/**"],
            },
            {
                "id": "depthservo-deny-controller-data",
                "permission": "deny",
                "flows": ["ingress"],
                "messages": ["put", "delete", "reply", "declare_queryable", "liveliness_token"],
                "key_exprs": [f"{ns}/{CONTROLLER_SPACE}/**"],
            },
        ]
        subjects.append({"id": "depthservo-not-commanders", "usernames": not_commanders})
        policies.append(
            {
                "rules": ["depthservo-deny-commands", "depthservo-deny-controller-data"],
                "subjects": ["depthservo-not-commanders"],
            }
        )
    if not_devices:
        rules += [
            {
                "id": "depthservo-deny-device-data",
                "permission": "deny",
                "flows": ["ingress"],
                "messages": ["put", "delete"],
                "key_exprs": [f"{ns}/*/{t}" for t in DEVICE_TOPICS],
            },
            {
                "id": "depthservo-deny-device-answers",
                "permission": "deny",
                "flows": ["ingress"],
                "messages": ["reply", "declare_queryable", "liveliness_token"],
                "key_exprs": [f"{ns}/*/{q}" for q in DEVICE_QUERIES] + [f"{ns}/*/alive"],
            },
        ]
        subjects.append({"id": "depthservo-not-devices", "usernames": not_devices})
        policies.append(
            {
                "rules": ["depthservo-deny-device-data", "depthservo-deny-device-answers"],
                "subjects": ["depthservo-not-devices"],
            }
        )
    if not rules:
        return None
    return {
        "enabled": True,
        "default_permission": "allow",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def zenoh_config(
    transport: TransportConfig,
    *,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
) -> zenoh.Config:
    """A :class:`zenoh.Config` for this node (``listen``/``connect`` override the rig's)."""
    cfg = zenoh.Config()
    listen_eps = list(listen if listen is not None else transport.listen)
    connect_eps = list(connect if connect is not None else transport.connect)
    if not listen_eps and transport.mode == "peer":
        listen_eps = ["tcp/127.0.0.1:0"]
    entries: dict[str, Any] = {
        "mode": transport.mode,
        "listen/endpoints": listen_eps,
        "connect/endpoints": connect_eps,
        # reconnect quickly to a device that restarts (default back-off grows to several seconds)
        "connect/retry": {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 1.5},
        "scouting/multicast/enabled": transport.multicast_scouting,
    }
    if transport.mode == "client":
        # a client started before its router keeps trying instead of failing (start order free)
        entries["connect/exit_on_failure"] = False
    if transport.auth is not None:
        a = transport.auth
        usrpwd: dict[str, Any] = {"user": a.user}
        if a.password is not None:
            usrpwd["password"] = a.password
        if a.dictionary_file is not None:
            usrpwd["dictionary_file"] = str(Path(a.dictionary_file))
        entries["transport/auth/usrpwd"] = usrpwd
    if transport.tls is not None:
        t = transport.tls
        tls: dict[str, Any] = {"root_ca_certificate": t.root_ca_certificate}
        for name in (
            "connect_certificate",
            "connect_private_key",
            "listen_certificate",
            "listen_private_key",
        ):
            value = getattr(t, name)
            if value is not None:
                tls[name] = value
        if t.connect_certificate and t.connect_private_key and t.listen_certificate and t.listen_private_key:
            tls["enable_mtls"] = True
        for key, value in tls.items():
            entries[f"transport/link/tls/{key}"] = value
    acl = zenoh_access_control(transport)
    if acl is not None:
        entries["access_control"] = acl
    for key, value in entries.items():
        try:
            cfg.insert_json5(key, json.dumps(value))
        except Exception as exc:  # zenoh raises its own ZError
            raise ConfigError("", f"transport ({key})", f"Zenoh refused {value!r}: {exc}") from None
    return cfg


def open_session(
    transport: TransportConfig, *, listen: list[str] | None = None, connect: list[str] | None = None
) -> zenoh.Session:
    """Open a Zenoh session for this node; a failure is a :class:`DepthServoError` with the cause."""
    cfg = zenoh_config(transport, listen=listen, connect=connect)
    try:
        session = zenoh.open(cfg)
    except Exception as exc:
        eps = listen if listen is not None else transport.listen
        raise DepthServoError(
            f"cannot open a Zenoh session (listen {eps}): {exc}; is the port already in use?"
        ) from None
    close_at_exit(session)
    return session


_OPEN_SESSIONS: list[zenoh.Session] = []


def close_at_exit(session: zenoh.Session) -> None:
    """Close ``session`` when the interpreter exits if nobody did.

    Zenoh runs Python callbacks in non-daemon threads that only end when their session closes, and
    the interpreter joins non-daemon threads *before* ``atexit`` handlers: a session left open would
    hang the process at exit. So the sessions are closed from the hook that runs before that join
    (``threading._register_atexit``, as ``concurrent.futures`` does), or from ``atexit`` otherwise.
    """
    if not _OPEN_SESSIONS:
        register = getattr(threading, "_register_atexit", None)
        try:
            if register is None:
                raise RuntimeError("no threading exit hook")
            register(_close_open_sessions)
        except RuntimeError:  # no hook, or the interpreter is already shutting down
            atexit.register(_close_open_sessions)
    _OPEN_SESSIONS[:] = [s for s in _OPEN_SESSIONS if not s.is_closed()]
    _OPEN_SESSIONS.append(session)


def _close_open_sessions() -> None:
    for s in _OPEN_SESSIONS:
        if not s.is_closed():
            try:
                s.close()
            except Exception as exc:  # shutting down anyway
                log.debug("closing a Zenoh session at exit: %s", exc)
    _OPEN_SESSIONS.clear()


def answer_queries(
    queryables: Iterable[zenoh.Queryable[Any]], answer: Callable[[zenoh.Query, str], None]
) -> None:
    """Answer every query waiting on ``queryables`` without blocking: ``answer(query, key)`` with
    the queryable's key expression (the query is finalised after ``answer`` returns)."""
    for qbl in queryables:
        while True:
            query = qbl.try_recv()
            if query is None:
                break
            with query:
                answer(query, str(qbl.key_expr))


def signer_for(transport: TransportConfig, epoch: bytes | None = None) -> Signer | None:
    """Signs this node's messages when it has a user name and password."""
    a = transport.auth
    if a is None or a.password is None:
        return None
    return Signer(a.user, a.password, epoch)


def node_security(transport: TransportConfig) -> NodeSecurity:
    """What this node signs with and checks, from its rig's ``transport`` (one epoch per call: one
    per node run; share the result, e.g. as the rig's ``zenoh.security`` resource).

    With the short form of ``access_control`` the node checks commands to it (command publishers,
    for its epoch), samples and replies of device servers (device publishers) and of controllers
    (command publishers); checking needs the user dictionary (``auth.dictionary_file``), and a node
    that publishes must sign, so it needs ``auth.password``.
    """
    epoch = new_epoch()
    signer = signer_for(transport, epoch)
    access = command_access(transport)
    if access is None:
        return NodeSecurity(epoch, signer)
    a = transport.auth
    if a is None or a.dictionary_file is None:
        raise ConfigError(
            "",
            "transport.auth.dictionary_file",
            "access_control.command_publishers needs a user dictionary on the node that checks "
            "signatures (commands to it, the state its proxies receive)",
        )
    users = read_dictionary(a.dictionary_file)
    age = access.max_command_age_s
    return NodeSecurity(
        epoch,
        signer,
        Verifier(users, access.command_publishers, age, epoch),
        PublishedCheck(users, access.device_publishers, age),
        PublishedCheck(users, access.command_publishers, age),
    )


def verifier_for(transport: TransportConfig) -> Verifier | None:
    """Checks incoming commands when the rig restricts command publishers (short form)."""
    return node_security(transport).commands
