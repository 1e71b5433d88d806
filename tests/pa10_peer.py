"""A PA-10 bridge client for the server's pure core (``handle`` / ``tick`` at chosen times).

It holds the pre-shared key, does the version-2 handshake (HELLO with a nonce, the server's
VERSION, the session key) and tags what it sends, so that lockstep tests can speak the protocol
without sockets. It can also build what an attacker sends (another key, another link, chosen
sequence numbers) and read what the server answers to anyone (refusals, the session's datagrams).
"""

from __future__ import annotations

from typing import Any

from depthservo.hal.drivers import pa10_auth as pa
from depthservo.hal.drivers import pa10_protocol as pp

#: The pre-shared key of the tests (a key file holds it in hex).
KEY = bytes(range(32))
CLIENT = ("127.0.0.1", 40000)
Outgoing = list[tuple[bytes, Any]]


class LockstepPeer:
    """One client of a :class:`PA10BridgeServer` driven through ``handle``."""

    def __init__(self, server: Any, addr: tuple[str, int] = CLIENT, psk: bytes = KEY, seq: int = 100) -> None:
        self.server = server
        self.addr = addr
        self.psk = psk
        self.seq = seq
        self.nonce = pa.new_nonce()
        self.key: bytes | None = None
        self.received: list[pp.Packet] = []

    # -- sending -----------------------------------------------------------------------------
    def datagram(
        self,
        msg: pp.Message,
        seq: int | None = None,
        ack: bool = False,
        key: bytes | None = None,
        link: pa.Link | None = None,
    ) -> bytes:
        """A datagram tagged as this client would (or with ``key``/``link`` as an attacker chooses)."""
        if seq is None:
            self.seq += 1
            seq = self.seq
        if key is None:
            key = pa.handshake_key(self.psk) if isinstance(msg, pp.Hello) else self.key
        assert key is not None, "no session key yet: hello() first"
        flags = pp.Flags.ACK_REQUESTED if ack else pp.Flags.NONE
        if link is None:  # a client sends everything on its own links, whatever the message
            link = pa.Link.HELLO if isinstance(msg, pp.Hello) else pa.Link.CLIENT
        return pp.encode(msg, seq, 0, flags, key=key, link=link)

    def send(
        self, msg: pp.Message, now: float, seq: int | None = None, ack: bool = False, addr: Any = None
    ) -> list[pp.Message]:
        """Send ``msg`` (from ``addr``, default this client's); the messages answered to this client."""
        out = self.server.handle(self.datagram(msg, seq, ack), addr or self.addr, now)
        return self.read(out)

    def read(self, out: Outgoing) -> list[pp.Message]:
        """Decode what the server sent to this client (VERSION completes the handshake)."""
        msgs = []
        for data, dest in out:
            if dest != self.addr:
                continue
            pkt = self.decode(data)
            self.received.append(pkt)
            msgs.append(pkt.message)
        return msgs

    def decode(self, data: bytes) -> pp.Packet:
        d = pp.parse(data)
        if d.link == pa.Link.REFUSAL:
            pp.verify(d, pa.refusal_key(self.psk, self.nonce))
            return pp.message_of(d)
        if d.msg_type == pp.MsgType.VERSION:
            offer = pp.message_of(d).message
            assert isinstance(offer, pp.Version)
            key = pa.session_key(self.psk, self.nonce, offer.nonce)
            pp.verify(d, key)
            self.key = key
            return pp.message_of(d)
        assert self.key is not None, "a session datagram before VERSION"
        pp.verify(d, self.key)
        return pp.message_of(d)

    # -- sessions ------------------------------------------------------------------------------
    def hello(self, now: float = 0.0, lo: int = pp.VERSION, hi: int = pp.VERSION) -> list[pp.Message]:
        return self.send(pp.Hello(self.nonce, lo, hi, "lockstep"), now)

    def open(self, now: float = 0.0, enable: bool = True) -> LockstepPeer:
        """HELLO, a STATE_REQUEST(0) that confirms the session, and ENABLE."""
        replies = self.hello(now)
        assert any(isinstance(m, pp.Version) for m in replies), replies
        self.send(pp.StateRequest(0), now, ack=True)
        assert self.server.session is not None and self.server.session.addr == self.addr
        if enable:
            self.send(pp.Enable(True), now, ack=True)
            assert self.server.session.enabled
        return self
