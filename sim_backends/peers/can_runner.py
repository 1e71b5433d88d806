"""Run a simulated CAN peer on a python-can bus: in real time (a thread) or in lockstep.

A peer is pure logic (:class:`CanPeer`): ``handle(frame, t)`` returns the reply frames and
``advance_to(t)`` moves its joints and returns unsolicited frames (state messages, a safety module's
idle command). Unit tests call those directly in lockstep time; :class:`CanPeerRunner` puts a peer
on a bus (``virtual`` for in-process tests, ``socketcan`` on ``vcan0``/``can0``):

* real time (no clock): a thread receives, answers and advances at least every ``tick_s`` of wall
  time; peer time is wall time since ``start()``;
* lockstep (``clock`` = a :class:`depthservo.hal.clock.SimClock`, virtual bus only): no thread.
  The runner is a lockstep listener of its channel
  (:func:`depthservo.hal.drivers.can_common.add_lockstep_listener`): when a lockstep driver sends,
  the peer drains its bus end and answers at once, at the clock's time; and it advances every
  ``tick_s`` of simulated time (a :meth:`SimClock.call_every` callback: state messages, its
  watchdogs, frames from other senders). Peer time is simulated time since ``start()``.

``mute()`` makes the peer stop answering (a dead node) while its joints keep moving under their
own logic (their watchdogs still run).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any, Protocol

from depthservo.hal.clock import SimClock, Timer
from depthservo.hal.drivers.can_common import (
    CanFrame,
    add_lockstep_listener,
    frame_from_message,
    message_from_frame,
    open_bus,
    shutdown_bus,
)
from depthservo.hal.errors import ProtocolError

log = logging.getLogger(__name__)


class CanPeer(Protocol):
    """Pure peer logic, driven by frames and time (seconds since the peer started)."""

    counters: Counter[str]

    def accepts(self, arbitration_id: int) -> bool:
        """True for identifiers addressed to this peer (others on a shared bus are ignored)."""

    def handle(self, frame: CanFrame, t: float) -> list[CanFrame]: ...

    def advance_to(self, t: float) -> list[CanFrame]: ...


class CanPeerRunner:
    """Connects a :class:`CanPeer` to a CAN bus: a thread, or lockstep on a SimClock."""

    def __init__(
        self,
        peer: CanPeer,
        interface: str = "virtual",
        channel: str = "depthservo",
        tick_s: float = 0.002,
        name: str = "can-peer",
        clock: SimClock | None = None,
    ) -> None:
        if clock is not None and not isinstance(clock, SimClock):
            raise TypeError(f"{name}: lockstep needs a SimClock, not {type(clock).__name__}")
        if clock is not None and interface != "virtual":
            raise ValueError(f"{name}: lockstep needs python-can's virtual bus, not {interface!r}")
        self.peer = peer
        self.interface = interface
        self.channel = channel
        self.tick_s = tick_s
        self.name = name
        self.clock = clock
        self._bus: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._muted = threading.Event()
        self._t0 = 0.0
        self._wall0 = 0.0
        self._timer: Timer | None = None
        self._remove_listener: Callable[[], None] | None = None
        self._pumping = False

    @property
    def lockstep(self) -> bool:
        return self.clock is not None

    def now(self) -> float:
        """Peer time (s since start): simulated in lockstep, wall time otherwise."""
        if self.clock is not None:
            return self.clock.now() - self._t0
        return time.monotonic() - self._t0

    def start(self) -> CanPeerRunner:
        if self._thread is not None or self._timer is not None:
            return self
        self._bus = open_bus(self.interface, self.channel, device=self.name)
        if self.clock is not None:
            self._t0 = self.clock.now()
            self._remove_listener = add_lockstep_listener(self.interface, self.channel, self.pump)
            self._timer = self.clock.call_every(self.tick_s, self._tick)
            return self
        self._t0 = time.monotonic()
        self._wall0 = time.time()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
        self._thread.start()
        return self

    def mute(self, muted: bool = True) -> None:
        """Stop (or resume) sending anything: the node looks dead to the host."""
        if muted:
            self._muted.set()
        else:
            self._muted.clear()

    @property
    def muted(self) -> bool:
        return self._muted.is_set()

    def stop(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if self._remove_listener is not None:
            self._remove_listener()
            self._remove_listener = None
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        if self._bus is not None:
            shutdown_bus(self._bus)
            self._bus = None

    def __enter__(self) -> CanPeerRunner:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- lockstep ----------------------------------------------------------------------------
    def pump(self) -> None:
        """Lockstep: answer every frame waiting on the bus, now (a lockstep listener)."""
        bus = self._bus
        if bus is None or self._pumping:
            return
        self._pumping = True
        try:
            while (msg := self._recv(bus, 0.0)) is not None:
                self._process(msg)
        finally:
            self._pumping = False

    def _tick(self) -> None:
        self.pump()
        try:
            self._send(self.peer.advance_to(self.now()))
        except Exception:
            log.exception("%s: peer step failed", self.name)

    # -- both --------------------------------------------------------------------------------
    def _send(self, frames: list[CanFrame]) -> None:
        if self._muted.is_set():
            self.peer.counters["muted_frames"] += len(frames)
            return
        for frame in frames:
            try:
                self._bus.send(message_from_frame(frame))
                self.peer.counters["frames_out"] += 1
            except Exception as exc:  # a full or closed bus must not kill the peer
                self.peer.counters["send_errors"] += 1
                log.debug("%s: send failed: %s", self.name, exc)

    def _frame_time(self, msg: Any, now: float) -> float:
        """Peer time at which a frame reached the bus (its timestamp), so that a peer whose
        simulation lags behind the wall clock still sees commands (watchdog refreshes) in order and
        on time; ``now`` when the timestamp is missing or implausible, and always in lockstep
        (bus timestamps are wall time; the frame arrived at the clock's instant)."""
        if self.clock is not None:
            return now
        stamp = getattr(msg, "timestamp", None)
        if not stamp:
            return now
        t = float(stamp) - self._wall0
        return t if 0.0 <= t <= now + 0.001 else now

    def _run(self) -> None:
        bus = self._bus
        while not self._stop.is_set():
            msg = self._recv(bus, self.tick_s)
            while msg is not None:  # the whole backlog first, each frame at its bus time
                self._process(msg)
                msg = self._recv(bus, 0.0)
            try:
                self._send(self.peer.advance_to(self.now()))
            except Exception:
                log.exception("%s: peer step failed", self.name)

    def _recv(self, bus: Any, timeout: float) -> Any:
        try:
            return bus.recv(timeout=timeout)
        except Exception as exc:
            log.debug("%s: recv failed: %s", self.name, exc)
            return None

    def _process(self, msg: Any) -> None:
        if not self.peer.accepts(int(msg.arbitration_id)):
            return
        try:
            frame = frame_from_message(msg, self.name)
        except ProtocolError:
            self.peer.counters["bad_frames"] += 1
            return
        self.peer.counters["frames_in"] += 1
        try:
            replies = self.peer.handle(frame, self._frame_time(msg, self.now()))
        except Exception:  # the peer logic counts bad frames itself; anything else is a bug
            log.exception("%s: peer failed on %r", self.name, frame)
            return
        self._send(replies)
