"""Signatures over Zenoh: who sent a command, who published a state, for which run of which server.

Zenoh's access control (built in :mod:`depthservo.hal.transport.session`) drops, at the network
layer and silently, what sessions that are not allowed send. This module is the second layer, in
the application, end to end through routers, which can count and log what it refuses. Every
signed message carries a trailer that names its sender and proves it knows that user's Zenoh
password (version 2)::

    user length u8 | user (UTF-8) | signer epoch 8 | counter u64 | wall time f64 | receiver epoch 8 | mac 16

    mac   = HMAC-SHA256(k_user, signed bytes | trailer up to the mac | key expr)[:16]
    k_user = SHA256("depthservo/command/v1" 0x00 user 0x00 password)

* Commands, lifecycle and controller queries, and query replies carry it inside the message (wire
  flag ``FLAG_SIGNED``; the signed bytes are the message before it). Published samples (joint
  states, odometry, IMU batches, depth frames, controller status) carry it as the sample's Zenoh
  *attachment*, so that a frame's payload is signed where it lies, without a copy.
* The key expression is part of the mac: a message for one device or topic is worthless on another.
* Epochs: every node draws an 8-byte epoch when it starts (the signer epoch of what it signs) and
  announces it in its ``info`` reply (controllers: in their status). A command names the epoch of
  the server it is for (the receiver epoch); the server refuses commands for another epoch, so
  nothing captured before a restart is accepted after it. A proxy accepts states only of the epoch
  of the server it reached, so that a restarted or an impostor server's old samples are refused.
* Replays: the counter counts a signer's messages per key expression; a receiver keeps the last
  counter per (user, epoch, key expression) and refuses repeats. The wall time must be within
  ``max_age_s`` of the receiver's clock (clocks of different machines synchronised, e.g. with NTP).

The key is symmetric (HMAC): whoever can check a user's signatures could also forge them. So the
user dictionary (``auth.dictionary_file``) belongs only to the hosts that check (device servers,
controllers), never to a viewer; see docs/security.md.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import struct
import threading
import time
from collections import OrderedDict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from depthservo.hal.errors import ConfigError, DeviceError
from depthservo.hal.transport.wire import FLAG_SIGNED, Message

log = logging.getLogger(__name__)

MAC_SIZE = 16
EPOCH_SIZE = 8
NO_EPOCH = bytes(EPOCH_SIZE)
_TAIL = struct.Struct("<8sQd8s")
_CONTEXT = b"depthservo/command/v1"
_MAX_STREAMS = 1024
Buffer = bytes | bytearray | memoryview


class AccessDenied(DeviceError):
    """A command, query or sample came from a sender that the access rules do not allow."""


class WrongEpoch(AccessDenied):
    """A signed message of another run: captured before a restart, or of an old or second server."""


def _key(user: str, password: str) -> bytes:
    return hashlib.sha256(_CONTEXT + b"\0" + user.encode() + b"\0" + password.encode()).digest()


def new_epoch() -> bytes:
    """A fresh epoch: one run of one node."""
    return os.urandom(EPOCH_SIZE)


def epoch_of(info: object) -> bytes:
    """The epoch a server announces in its ``info`` (NO_EPOCH when it announces none)."""
    text = info.get("epoch") if isinstance(info, dict) else None
    try:
        epoch = bytes.fromhex(text) if isinstance(text, str) else NO_EPOCH
    except ValueError:
        return NO_EPOCH
    return epoch if len(epoch) == len(NO_EPOCH) else NO_EPOCH


def read_dictionary(path: str | Path) -> dict[str, str]:
    """Zenoh's usrpwd dictionary file: one ``user:password`` per line (``#`` comments allowed)."""
    users: dict[str, str] = {}
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(str(path), "transport.auth.dictionary_file", f"cannot read: {exc}") from None
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        user, sep, password = line.partition(":")
        if not sep or not user:
            raise ConfigError(str(path), f"line {n}", "expected 'user:password'")
        users[user] = password
    return users


@dataclass(frozen=True)
class Signature:
    """What a verified trailer says."""

    user: str
    epoch: bytes
    counter: int
    sent: float
    receiver_epoch: bytes


class Signer:
    """Signs what one node (one user) sends; ``epoch`` is this run's (announced in ``info``)."""

    def __init__(self, user: str, password: str, epoch: bytes | None = None) -> None:
        self.user = user
        self._user = user.encode("utf-8")
        if not 0 < len(self._user) < 256:
            raise ConfigError("", "transport.auth.user", "must be 1 to 255 bytes")
        self._key = _key(user, password)
        self.epoch = epoch if epoch is not None else new_epoch()
        self._counters: dict[str, int] = {}
        self._lock = threading.Lock()

    def trailer(self, signed: Sequence[Buffer], key_expr: str, receiver_epoch: bytes = NO_EPOCH) -> bytes:
        """The trailer over the buffers ``signed`` (hashed where they lie, not copied)."""
        with self._lock:
            self._counters[key_expr] = counter = self._counters.get(key_expr, 0) + 1
        stamp = _TAIL.pack(self.epoch, counter, time.time(), receiver_epoch)
        tail = bytes([len(self._user)]) + self._user + stamp
        h = hmac.new(self._key, digestmod=hashlib.sha256)
        for part in signed:
            h.update(part)
        h.update(tail)
        h.update(key_expr.encode())
        return tail + h.digest()[:MAC_SIZE]

    def sign(self, message: bytearray, key_expr: str, receiver_epoch: bytes = NO_EPOCH) -> bytearray:
        """Set the signed flag and append the trailer (in place; returns ``message``): commands,
        queries and replies, for the server run ``receiver_epoch`` (NO_EPOCH: not bound)."""
        message[4] |= FLAG_SIGNED
        message += self.trailer([message], key_expr, receiver_epoch)
        return message

    def attachment(self, payload: Buffer, key_expr: str) -> bytes:
        """The trailer of a published sample, sent as its Zenoh attachment."""
        return self.trailer([payload], key_expr)


class _Checker:
    """The checks shared by commands and published data (thread-safe: callbacks and loops use it)."""

    noun = "message"
    role = "send this"

    def __init__(self, users: Mapping[str, str], allowed: Iterable[str], max_age_s: float = 5.0) -> None:
        self._keys = {u: _key(u, p) for u, p in users.items()}
        self.allowed = frozenset(allowed)
        self.max_age_s = max_age_s
        self._last: OrderedDict[tuple[str, bytes, str], int] = OrderedDict()
        self._lock = threading.Lock()

    def _check(
        self,
        signed: Sequence[Buffer],
        tr: bytes,
        key_expr: str,
        source: str,
        receiver_epoch: bytes | None = None,
        signer_epoch: bytes | None = None,
    ) -> Signature:
        if len(tr) < 1 + _TAIL.size + MAC_SIZE:
            raise AccessDenied(source, f"truncated authentication trailer on a {self.noun}")
        n = tr[0]
        if len(tr) != 1 + n + _TAIL.size + MAC_SIZE:
            raise AccessDenied(source, f"malformed authentication trailer on a {self.noun}")
        try:
            user = tr[1 : 1 + n].decode("utf-8")
        except UnicodeDecodeError:
            raise AccessDenied(source, "sender name is not UTF-8") from None
        key = self._keys.get(user)
        if key is None:
            raise AccessDenied(source, f"unknown sender {user!r}")
        if user not in self.allowed:  # before the mac: refusing costs nothing
            allowed = ", ".join(sorted(self.allowed))
            raise AccessDenied(source, f"sender {user!r} may not {self.role} (allowed: {allowed})")
        h = hmac.new(key, digestmod=hashlib.sha256)
        for part in signed:
            h.update(part)
        h.update(tr[: 1 + n + _TAIL.size])
        h.update(key_expr.encode())
        if not hmac.compare_digest(h.digest()[:MAC_SIZE], tr[-MAC_SIZE:]):
            raise AccessDenied(source, f"bad signature for sender {user!r}")
        epoch, counter, sent, for_epoch = _TAIL.unpack_from(tr, 1 + n)
        if receiver_epoch is not None and for_epoch != receiver_epoch:
            raise WrongEpoch(
                source,
                f"{self.noun} from {user!r} was signed for another run of this server (epoch "
                f"{for_epoch.hex()}, this run {receiver_epoch.hex()}): captured before a restart, or "
                "its sender has not re-read the server's info",
            )
        if signer_epoch is not None and epoch != signer_epoch:
            raise WrongEpoch(
                source,
                f"{self.noun} from {user!r} of another server run (epoch {epoch.hex()}, expected "
                f"{signer_epoch.hex()}): an old or a second server",
            )
        age = time.time() - sent
        if abs(age) > self.max_age_s:
            raise AccessDenied(source, f"{self.noun} from {user!r} is {age:.1f} s old (stale or replayed)")
        stream = (user, epoch, key_expr)
        with self._lock:
            last = self._last.get(stream)
            if last is not None and counter <= last:
                why = f"replayed {self.noun} from {user!r} (counter {counter} <= {last})"
                raise AccessDenied(source, why)
            self._last[stream] = counter
            self._last.move_to_end(stream)
            while len(self._last) > _MAX_STREAMS:
                self._last.popitem(last=False)
        return Signature(user, epoch, counter, sent, for_epoch)


class Verifier(_Checker):
    """Checks incoming commands (and command queries) against a user dictionary and an allow list.

    ``epoch`` is this receiver's run: a command must have been signed for it (a fresh one is drawn
    when none is given; announce it in ``info`` / the status so that senders can sign for it).
    """

    noun = "command"
    role = "command"

    def __init__(
        self,
        users: Mapping[str, str],
        allowed: Iterable[str],
        max_age_s: float = 5.0,
        epoch: bytes | None = None,
    ) -> None:
        super().__init__(users, allowed, max_age_s)
        self.epoch = epoch if epoch is not None else new_epoch()

    def verify(self, msg: Message, key_expr: str, device: str = "device") -> str:
        """The sender's user name, or :class:`AccessDenied` saying why the command is refused."""
        if not msg.flags & FLAG_SIGNED:
            raise AccessDenied(device, "unsigned command (access control requires signed commands)")
        return self._check([msg.signed_part], msg.trailer, key_expr, device, receiver_epoch=self.epoch).user


class PublishedCheck(_Checker):
    """Checks what servers publish (samples with a trailer attachment) and answer (signed replies):
    only ``allowed`` users (the device servers, or the controllers), of the expected run."""

    noun = "sample"
    role = "publish here"

    def sample(
        self, payload: Buffer, attachment: bytes | None, key_expr: str, source: str, epoch: bytes | None
    ) -> Signature:
        """The signature of a published sample, or :class:`AccessDenied`."""
        if not attachment:
            raise AccessDenied(source, f"unsigned sample on {key_expr} (servers sign what they publish)")
        return self._check([payload], attachment, key_expr, source, signer_epoch=epoch)

    def reply(self, msg: Message, key_expr: str, source: str, epoch: bytes | None) -> Signature:
        """The signature of a query reply (``epoch`` None: any run, e.g. the first ``info``)."""
        if not msg.flags & FLAG_SIGNED:
            raise AccessDenied(source, f"unsigned reply on {key_expr}")
        return self._check([msg.signed_part], msg.trailer, key_expr, source, signer_epoch=epoch)


@dataclass
class NodeSecurity:
    """What one node signs with and checks (from its rig's ``transport``; see session.node_security).

    ``epoch``: this node's run, announced in its info / status; ``signer``: signs what it sends
    (None without ``auth.password``); ``commands``: checks commands to it; ``devices``: checks what
    device servers publish; ``controllers``: what controller services publish (None without access
    rules).
    """

    epoch: bytes
    signer: Signer | None = None
    commands: Verifier | None = None
    devices: PublishedCheck | None = None
    controllers: PublishedCheck | None = None

    @classmethod
    def open(cls, signer: Signer | None = None) -> NodeSecurity:
        """No access rules (everything accepted unsigned); ``signer`` may still sign."""
        return cls(signer.epoch if signer is not None else new_epoch(), signer)
