"""Shared pieces of the CAN drivers: a pure frame type, bus opening, and the driver I/O loop.

The protocol modules (``powercube_protocol``, ``wam_protocol``) work on :class:`CanFrame`, a plain
(11-bit id, up to 8 data bytes) value, so that they stay pure and testable without python-can.
Drivers convert to and from ``can.Message`` at the bus edge only.

Bus selection is configuration: ``interface`` and ``channel`` are passed to ``can.Bus`` unchanged,
so the same driver runs on python-can's in-process ``virtual`` bus (tests, simulated peers) and on
Linux SocketCAN (``socketcan`` with ``can0`` or ``vcan0``) when present.

Two timing modes (see docs/can_drivers.md):

* wall time (real hardware; a driver given a wall clock): :class:`IOLoop` is a background thread
  running the driver's cycle at its rate, and :class:`CanLink` blocks in ``receive`` for replies;
* lockstep (a driver given a :class:`depthservo.hal.clock.SimClock`): :class:`IOLoop` schedules the
  cycle on the simulated clock (it runs as simulated time passes, in the thread that advances the
  clock), :class:`CanLink` never blocks, and every ``send`` runs the *lockstep listeners* of the
  channel (:func:`add_lockstep_listener`: simulated peers on the same in-process virtual bus), so
  that the replies are on the bus when ``send`` returns. Reply timeouts, watchdogs and waits are
  then measured in simulated time, deterministically, with no wall-clock wait.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from depthservo.hal.clock import Clock, SimClock, Timer
from depthservo.hal.errors import ConfigError, DeviceError, DeviceLost, MissingDependencyError, ProtocolError

log = logging.getLogger(__name__)

#: Largest 11-bit CAN identifier.
MAX_STD_ID = 0x7FF
#: Classic CAN carries at most 8 data bytes.
MAX_DLC = 8


@dataclass(frozen=True)
class CanFrame:
    """One classic CAN data frame: 11-bit identifier and 0..8 data bytes."""

    arbitration_id: int
    data: bytes

    def __post_init__(self) -> None:
        if not 0 <= self.arbitration_id <= MAX_STD_ID:
            raise ProtocolError("can", f"identifier 0x{self.arbitration_id:X} is not an 11-bit id")
        if len(self.data) > MAX_DLC:
            raise ProtocolError("can", f"{len(self.data)} data bytes, a classic CAN frame holds 8")

    def __repr__(self) -> str:
        return f"CanFrame(0x{self.arbitration_id:03X}, {self.data.hex(' ')})"


def frame_from_message(msg: Any, device: str = "can") -> CanFrame:
    """A :class:`CanFrame` from a ``can.Message``; extended, remote, FD and error frames are refused."""
    if getattr(msg, "is_error_frame", False):
        raise ProtocolError(device, "error frame on the bus")
    if getattr(msg, "is_remote_frame", False):
        raise ProtocolError(device, f"remote frame 0x{msg.arbitration_id:X}")
    if getattr(msg, "is_extended_id", False):
        raise ProtocolError(device, f"extended id 0x{msg.arbitration_id:X}; these devices use 11-bit ids")
    if getattr(msg, "is_fd", False):
        raise ProtocolError(device, "CAN FD frame; these devices speak classic CAN")
    data = bytes(msg.data)[: int(msg.dlc)] if msg.dlc is not None else bytes(msg.data)
    return CanFrame(int(msg.arbitration_id), data)


def message_from_frame(frame: CanFrame) -> Any:
    """A ``can.Message`` (standard id, data frame) for ``frame``."""
    import can

    return can.Message(arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=False)


def send_frames(device: Any, bus: Any, frames: list[CanFrame]) -> None:
    """Send frames on ``bus``; failures are counted on ``device`` (``send_errors``), never raised."""
    for frame in frames:
        try:
            bus.send(message_from_frame(frame))
            device.count("frames_out")
        except Exception as exc:
            device.count("send_errors")
            log.debug("%s: send failed: %s", device.name, exc)


def receive_frame(device: Any, bus: Any, timeout: float) -> CanFrame | None:
    """The next frame from ``bus`` or None; errors and malformed frames are counted and dropped."""
    try:
        msg = bus.recv(timeout=timeout)
    except Exception as exc:
        device.count("recv_errors")
        log.debug("%s: recv failed: %s", device.name, exc)
        return None
    if msg is None:
        return None
    try:
        return frame_from_message(msg, device.name)
    except ProtocolError:
        device.count("bad_frames")
        return None


def open_bus(interface: str, channel: str, bitrate: int | None = None, device: str = "can") -> Any:
    """Open a python-can bus; a missing library or channel is a typed error naming the fix."""
    try:
        import can
    except ImportError:  # pragma: no cover - python-can is a declared dependency
        raise MissingDependencyError("python-can is not installed: pip install python-can") from None
    kwargs: dict[str, Any] = {"interface": interface, "channel": channel}
    if interface == "virtual":
        kwargs["receive_own_messages"] = False
    elif bitrate is not None and interface not in ("socketcan",):
        kwargs["bitrate"] = bitrate  # SocketCAN's bitrate is set with `ip link`, not by the socket
    try:
        return can.Bus(**kwargs)
    except (OSError, can.CanError, ValueError) as exc:
        hint = ""
        if interface == "socketcan":
            hint = (
                f"; is {channel} up? (sudo ip link add dev {channel} type vcan && sudo ip link set up "
                f"{channel} for a virtual one)"
            )
        raise DeviceLost(device, f"cannot open CAN bus {interface}:{channel}: {exc}{hint}") from None


def socketcan_available(channel: str) -> bool:
    """True when a SocketCAN interface named ``channel`` exists and is up on this machine."""
    try:
        with open(f"/sys/class/net/{channel}/operstate", encoding="ascii") as fh:
            state = fh.read().strip()
    except OSError:
        return False
    return state in ("up", "unknown")


def shutdown_bus(bus: Any) -> None:
    """Close a python-can bus, never raising."""
    try:
        bus.shutdown()
    except Exception as exc:  # pragma: no cover - defensive: closing must not raise
        log.debug("bus shutdown: %s", exc)


# -- lockstep: simulated peers answer synchronously ---------------------------------------------
_listeners: dict[tuple[str, str], list[Callable[[], None]]] = {}
_listeners_lock = threading.Lock()

#: Acceptance filters as python-can takes them: ``{"can_id", "can_mask", "extended"}`` dicts.
Filters = list[dict[str, Any]]


def add_lockstep_listener(interface: str, channel: str, listener: Callable[[], None]) -> Callable[[], None]:
    """Call ``listener()`` after every send of a lockstep :class:`CanLink` on ``interface:channel``.

    A simulated peer on the same in-process bus registers here (it then drains its own bus end and
    answers), so that a lockstep driver finds the replies on its bus as soon as ``send`` returns.
    Only python-can's ``virtual`` bus delivers synchronously, so only it can be used in lockstep.
    Returns the function that removes the listener.
    """
    if interface != "virtual":
        raise ValueError(
            f"lockstep needs python-can's in-process virtual bus, not {interface}:{channel} "
            "(real or kernel buses deliver asynchronously: run them in wall time)"
        )
    key = (interface, channel)
    with _listeners_lock:
        _listeners.setdefault(key, []).append(listener)

    def remove() -> None:
        with _listeners_lock:
            group = _listeners.get(key, [])
            if listener in group:
                group.remove(listener)
            if not group:
                _listeners.pop(key, None)

    return remove


def run_lockstep_listeners(interface: str, channel: str) -> None:
    """Run the lockstep listeners of ``interface:channel`` (what a lockstep send does)."""
    with _listeners_lock:
        group = list(_listeners.get((interface, channel), ()))
    for listener in group:
        listener()


def check_lockstep_bus(ctx: Any, device: str, interface: str, where: str = "params.interface") -> None:
    """A driver built on a rig's SimClock runs in lockstep, which needs the in-process virtual bus."""
    if isinstance(ctx.clock, SimClock) and interface != "virtual":
        raise ConfigError(
            ctx.source,
            f"devices.{device}.{where}",
            f"interface {interface!r} on a simulated clock: lockstep CAN needs 'virtual' (simulated "
            "peers in this process); real hardware runs with `clock: {type: wall}`",
        )


def matches_filters(arbitration_id: int, filters: Filters | None, extended: bool = False) -> bool:
    """True when a frame passes python-can style acceptance filters (None or empty: all pass)."""
    if not filters:
        return True
    return any(
        f.get("extended", extended) == extended and (f["can_id"] ^ arbitration_id) & f["can_mask"] == 0
        for f in filters
    )


class CanLink:
    """A driver's end of a CAN bus: open with filters, send and receive frames, close.

    Wall time (``lockstep=False``): filters are installed on the bus and ``receive(timeout)``
    blocks up to ``timeout``, exactly as :func:`send_frames` / :func:`receive_frame` do. Lockstep:
    ``send`` then runs the channel's lockstep listeners (the simulated peers answer before it
    returns), ``receive`` never blocks, and filters are applied here (python-can's ``recv(0)``
    would return None at the first filtered-out frame although matching ones follow). Failures
    are counted on ``device`` (``frames_out``, ``send_errors``, ``recv_errors``, ``bad_frames``).
    """

    def __init__(
        self,
        device: Any,
        interface: str,
        channel: str,
        bitrate: int | None = None,
        filters: Filters | None = None,
        lockstep: bool = False,
    ) -> None:
        if lockstep and interface != "virtual":
            raise ValueError(f"{device.name}: lockstep needs interface 'virtual', not {interface!r}")
        self.device = device
        self.interface = interface
        self.channel = channel
        self.lockstep = lockstep
        self.filters = filters
        self.bus: Any = open_bus(interface, channel, bitrate, device.name)
        if filters and not lockstep:
            try:
                self.bus.set_filters(filters)
            except Exception as exc:  # some interfaces do not filter; decoding still drops strangers
                log.debug("%s: bus filters not set: %s", device.name, exc)

    def send(self, frames: list[CanFrame]) -> None:
        send_frames(self.device, self.bus, frames)
        if self.lockstep and frames:
            run_lockstep_listeners(self.interface, self.channel)

    def receive(self, timeout: float) -> CanFrame | None:
        """The next frame, or None: after ``timeout`` (wall time); when the bus is empty (lockstep)."""
        if not self.lockstep:
            return receive_frame(self.device, self.bus, timeout)
        while True:  # lockstep: drain past filtered-out and malformed frames, never wait
            try:
                msg = self.bus.recv(timeout=0.0)
            except Exception as exc:
                self.device.count("recv_errors")
                log.debug("%s: recv failed: %s", self.device.name, exc)
                return None
            if msg is None:
                return None
            if not matches_filters(int(msg.arbitration_id), self.filters, bool(msg.is_extended_id)):
                continue
            try:
                return frame_from_message(msg, self.device.name)
            except ProtocolError:
                self.device.count("bad_frames")

    def close(self) -> None:
        shutdown_bus(self.bus)


class CycleStats:
    """Durations of the last I/O cycles (s), for health and benchmarks."""

    def __init__(self, size: int = 2000) -> None:
        self._durations: deque[float] = deque(maxlen=size)
        self._lock = threading.Lock()

    def add(self, duration: float) -> None:
        with self._lock:
            self._durations.append(duration)

    def values(self) -> np.ndarray:
        with self._lock:
            return np.array(self._durations, dtype=np.float64)

    def median_ms(self) -> float:
        v = self.values()
        return float(np.median(v) * 1e3) if v.size else float("nan")


class IOLoop:
    """Runs ``cycle()`` at a fixed rate until stopped: a thread in wall time, a schedule in lockstep.

    Wall time (any clock but a :class:`~depthservo.hal.clock.SimClock`): a background thread is the
    only user of the driver's link (bus or socket), so requests and their replies never interleave
    between threads. It waits on an event (not ``time.sleep``) so that ``wake()`` sends a fresh
    command at once and ``stop()`` ends the loop within one period.

    Lockstep (a SimClock): no thread. The cycle is scheduled on the clock every ``period_s`` from
    ``start()`` (the first one at once) and runs while whoever advances the clock crosses its due
    time; ``wake()`` schedules an extra cycle at the current instant (it runs before time moves on;
    the period grid stays). Blocking driver calls wait with :meth:`run_until`, which advances the
    simulated clock cycle by cycle: a request that gets no answer costs its timeout in simulated
    time, not in wall time.
    """

    #: Lockstep: most cycles run at one simulated instant (a cycle that keeps waking itself).
    MAX_CYCLES_PER_INSTANT = 8

    def __init__(
        self, name: str, period_s: float, cycle: Callable[[], None], clock: Clock | None = None
    ) -> None:
        if period_s <= 0:
            raise ValueError(f"IOLoop period must be > 0 s, got {period_s}")
        self.name = name
        self.period_s = period_s
        self._cycle = cycle
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self.stats = CycleStats()
        self.sim_clock: SimClock | None = clock if isinstance(clock, SimClock) else None
        self._timer: Timer | None = None
        self._wake_timer: Timer | None = None
        self._instant = -math.inf
        self._cycles_at_instant = 0

    @property
    def lockstep(self) -> bool:
        """True when the cycles run on a simulated clock's schedule (no thread)."""
        return self.sim_clock is not None

    @property
    def running(self) -> bool:
        if self.sim_clock is not None:
            return self._timer is not None and self._timer.active
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> None:
        if self.running:
            return
        if self.sim_clock is not None:
            clock = self.sim_clock
            self._timer = clock.call_every(self.period_s, self._run_scheduled, first=clock.now())
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
        self._thread.start()

    def wake(self) -> None:
        """Run the next cycle now instead of at the next period."""
        clock = self.sim_clock
        if clock is None:
            self._wake.set()
            return
        if not self.running or (self._wake_timer is not None and self._wake_timer.active):
            return
        if clock.now() == self._instant and self._cycles_at_instant >= self.MAX_CYCLES_PER_INSTANT:
            return  # the next periodic cycle serves it
        self._wake_timer = clock.call_at(clock.now(), self._run_scheduled)

    def stop(self, timeout: float = 1.0) -> None:
        if self.sim_clock is not None:
            for timer in (self._timer, self._wake_timer):
                if timer is not None:
                    timer.cancel()
            self._timer = self._wake_timer = None
            return
        self._stop.set()
        self._wake.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout)
        self._thread = None

    # -- lockstep ----------------------------------------------------------------------------
    def run_until(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Lockstep: advance the simulated clock, a period at a time, until ``predicate()`` holds
        (True) or ``timeout_s`` of simulated time passed (False). What is due now runs first."""
        clock = self._require_sim_clock()
        deadline = clock.now() + timeout_s
        clock.sleep_until(clock.now())
        while not predicate():
            now = clock.now()
            if now >= deadline:
                return False
            clock.sleep_until(min(deadline, now + self.period_s))
        return True

    def let_time_pass(self, seconds: float) -> None:
        """Lockstep: advance the simulated clock by ``seconds`` (cycles run); wall time: nothing."""
        if self.sim_clock is not None:
            clock = self._require_sim_clock()
            clock.sleep_until(clock.now() + seconds)

    def _require_sim_clock(self) -> SimClock:
        clock = self.sim_clock
        if clock is None:
            raise RuntimeError(f"{self.name}: run_until is for lockstep loops (on a SimClock)")
        if clock.in_callback:
            raise DeviceError(
                self.name,
                "cannot wait for the device inside a simulated-clock callback (lockstep); "
                "call this from the code that advances the clock",
            )
        return clock

    def _run_scheduled(self) -> None:
        assert self.sim_clock is not None
        now = self.sim_clock.now()
        if now != self._instant:
            self._instant, self._cycles_at_instant = now, 0
        self._cycles_at_instant += 1
        if self._wake_timer is not None:  # this cycle serves a pending wake
            self._wake_timer.cancel()
            self._wake_timer = None
        self._timed_cycle()

    def _timed_cycle(self) -> None:
        start = time.monotonic()
        try:
            self._cycle()
        except Exception:  # the loop must survive anything a cycle raises; the cycle reports it
            log.exception("%s: I/O cycle failed", self.name)
        self.stats.add(time.monotonic() - start)

    # -- wall time ---------------------------------------------------------------------------
    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            self._timed_cycle()
            now = time.monotonic()
            # keep the period grid, but never wait more than one period (woken cycles do not push
            # the schedule ahead) and do not try to catch up after a stall (loaded machine)
            next_t = min(next_t + self.period_s, now + self.period_s)
            if next_t < now - self.period_s:
                next_t = now
            self._wake.wait(max(0.0, next_t - now))
            self._wake.clear()
