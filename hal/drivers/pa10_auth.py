"""Authentication of the PA-10 UDP bridge protocol, version 2 (docs/pa10_udp_protocol.md).

Modelled on MAVLink 2 message signing (a secret key shared by the two ends, a truncated SHA-256
tag over each packet, a per-link monotonic counter that a receiver keeps per link to refuse
replays, a link id inside the signed bytes), adapted to a client-server session:

* the pre-shared key ``psk`` (32 random bytes, read from a key file named in the rig, never the rig
  file itself: :func:`read_key`, :func:`write_new_key`) never signs a session directly;
* HELLO carries a 16-byte client nonce and is tagged with the handshake key
  ``H = HMAC-SHA256(psk, "depthservo/pa10/v2 hello")``; VERSION carries a 16-byte server nonce;
  every later datagram of the session, in both directions, is tagged with the session key
  ``K = HMAC-SHA256(psk, "depthservo/pa10/v2 session" | client nonce | server nonce)``, so a
  datagram of one session is worthless in another (replay across sessions or server restarts);
* refusals of a HELLO (ERROR BUSY, ERROR BAD_VERSION) are tagged with
  ``R = HMAC-SHA256(H, client nonce)``: only the client that sent that HELLO accepts them;
* tag = HMAC-SHA256(key, datagram up to the tag)[:16] (RFC 4868's HMAC-SHA-256-128 truncation);
  the one-byte link id before the tag says which key signed it (:class:`Link`) and binds the
  direction, so a datagram reflected back to its sender does not verify as the other side's;
* each link's header sequence number is its monotonic counter: :class:`ReplayWindow` accepts a
  number once, when it is newer than the newest seen but by at most ``ahead``, or when it is one of
  the ``size`` before it not seen yet (the sliding window of RFC 4303, section 3.4.3), so that
  duplicates and replays are refused while reordered datagrams still arrive.

``insecure: true`` runs the same protocol with an empty key: no secret, so anyone who can send
datagrams to the bridge can open a session. The nonces still give return routability (a sender
with a forged source address never sees the server nonce, so it can neither complete a session
nor make the server stream to a victim), but an eavesdropper can take the session over.
"""

from __future__ import annotations

import hmac
import logging
import os
import stat
from enum import IntEnum
from pathlib import Path

from depthservo.hal.errors import ConfigError, ProtocolError

log = logging.getLogger(__name__)

TAG_SIZE = 16
NONCE_SIZE = 16
KEY_SIZE = 32
MIN_KEY_SIZE = 16
SEQ_MOD = 1 << 32
_HELLO_CONTEXT = b"depthservo/pa10/v2 hello"
_SESSION_CONTEXT = b"depthservo/pa10/v2 session"


class Link(IntEnum):
    """Which key tags a datagram (the link id in the signed trailer)."""

    HELLO = 0  # client -> server: HELLO, handshake key H
    CLIENT = 1  # client -> server: the session, key K
    SERVER = 2  # server -> client: the session (VERSION included), key K
    REFUSAL = 3  # server -> client: ERROR in reply to a HELLO, key R (bound to the client nonce)


class AuthenticationError(ProtocolError):
    """A datagram's tag does not verify (forged, corrupted, another session, or a wrong key)."""


def tag(key: bytes, signed: bytes | bytearray | memoryview) -> bytes:
    """The truncated HMAC-SHA256 tag of ``signed`` (everything before the tag)."""
    return hmac.digest(key, signed, "sha256")[:TAG_SIZE]


def handshake_key(psk: bytes) -> bytes:
    return hmac.digest(psk, _HELLO_CONTEXT, "sha256")


def session_key(psk: bytes, client_nonce: bytes, server_nonce: bytes) -> bytes:
    return hmac.digest(psk, _SESSION_CONTEXT + client_nonce + server_nonce, "sha256")


def refusal_key(psk: bytes, client_nonce: bytes) -> bytes:
    return hmac.digest(handshake_key(psk), client_nonce, "sha256")


def new_nonce() -> bytes:
    return os.urandom(NONCE_SIZE)


# -- key files ----------------------------------------------------------------------------------
def read_key(path: str | Path, what: str = "key_file") -> bytes:
    """The pre-shared key in ``path``: hexadecimal text (``#`` comments allowed), 16 to 64 bytes.

    A key file readable by other users is used with a warning (like ssh, ask for ``chmod 600``).
    """
    p = Path(path).expanduser()
    try:
        if p.stat().st_size > 4096:
            raise ConfigError(str(p), what, "is larger than 4 KiB; a key file holds one hex line")
        text = p.read_text(encoding="ascii")
        mode = p.stat().st_mode
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(
            str(p), what, f"cannot read the key ({exc}); create one: `depthservo pa10-bridge --new-key FILE`"
        ) from None
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith("#")]
    try:
        key = bytes.fromhex("".join(lines))
    except ValueError:
        raise ConfigError(str(p), what, "is not hexadecimal (one line of hex digits)") from None
    if not MIN_KEY_SIZE <= len(key) <= 64:
        raise ConfigError(str(p), what, f"holds {len(key)} bytes; a key is {MIN_KEY_SIZE} to 64 bytes")
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        log.warning("%s: the key file is readable by other users; chmod 600 it", p)
    return key


def write_new_key(path: str | Path) -> Path:
    """Write a fresh random key (32 bytes, hex) to ``path``, readable by its owner only."""
    p = Path(path).expanduser()
    try:
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise ConfigError(str(p), "--new-key", "exists already; remove it first to replace the key") from None
    except OSError as exc:
        raise ConfigError(str(p), "--new-key", f"cannot create it: {exc}") from None
    with os.fdopen(fd, "w", encoding="ascii") as f:
        f.write("# depthservo PA-10 bridge pre-shared key (docs/security.md); keep it secret\n")
        f.write(os.urandom(KEY_SIZE).hex() + "\n")
    return p


# -- replay protection --------------------------------------------------------------------------
class ReplayWindow:
    """Per-link counter check: RFC 4303's sliding window plus a bound on how far ahead a number may be.

    ``check(seq)`` says whether a verified datagram's sequence number is acceptable ("ok") or
    why not ("replayed", "too_old", "too_far"); ``accept(seq)`` records it. The first number seen
    is accepted whatever it is (each link starts at a random number).
    """

    def __init__(self, size: int = 64, ahead: int = 4096) -> None:
        if not 1 <= size <= 1024 or not 1 <= ahead < SEQ_MOD // 2:
            raise ValueError("replay window: size 1..1024, ahead 1..2^31-1")
        self.size = size
        self.ahead = ahead
        self.newest: int | None = None
        self._seen = 0  # bit i: newest - i seen

    def check(self, seq: int) -> str:
        if self.newest is None:
            return "ok"
        d = (seq - self.newest) % SEQ_MOD
        if d == 0:
            return "replayed"
        if d < SEQ_MOD // 2:  # newer
            return "ok" if d <= self.ahead else "too_far"
        back = SEQ_MOD - d
        if back >= self.size:
            return "too_old"
        return "replayed" if self._seen >> back & 1 else "ok"

    def accept(self, seq: int) -> None:
        if self.newest is None:
            self.newest, self._seen = seq, 1
            return
        d = (seq - self.newest) % SEQ_MOD
        mask = (1 << self.size) - 1
        if 0 < d < SEQ_MOD // 2:
            self._seen = ((self._seen << d) | 1) & mask if d < self.size else 1
            self.newest = seq
        else:
            self._seen |= 1 << (SEQ_MOD - d)
