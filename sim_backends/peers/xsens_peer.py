"""A simulated Xsens MTi speaking Xbus, and a runner that serves it on a pseudo-terminal pair.

:class:`XsensPeer` is pure logic: ``handle(message, t)`` answers GoToConfig / SetOutputConfiguration
/ GoToMeasurement / Reset with their acknowledgements (MID + 1; an unknown MID or a malformed
configuration with an Error message 0x42), and ``advance_to(t)`` emits an MTData2 packet every
1 / rate while measuring: packet counter, sample time fine (10 kHz), quaternion, acceleration and
rate of turn from ``motion(t) -> (rate of turn, specific force, quaternion w x y z)`` (default: at
rest, level, gravity along +z) plus a constant gyro bias.

:class:`PtyXsensRunner` opens ``os.openpty()``: the driver opens the slave side by its path with
pyserial (a real serial device as far as it can tell), the runner's thread reads and writes the
master side in real time. ``mute()`` makes the unit silent (a dead sensor).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import select
import threading
import time
import tty
from collections import Counter
from collections.abc import Callable

from depthservo.hal.drivers import xsens_protocol as xp
from depthservo.hal.errors import ProtocolError

log = logging.getLogger(__name__)
GRAVITY = 9.80665
Motion = Callable[
    [float], tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float, float]]
]


def at_rest(
    t: float,
) -> tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float, float]]:
    return (0.0, 0.0, 0.0), (0.0, 0.0, GRAVITY), (1.0, 0.0, 0.0, 0.0)


class XsensPeer:
    """The simulated MTi (module doc)."""

    def __init__(
        self, motion: Motion | None = None, gyro_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ) -> None:
        self.motion = motion or at_rest
        self.gyro_bias = gyro_bias
        self.counters: Counter[str] = Counter()
        self.measuring = False
        self.rate_hz = 0
        self.outputs: list[tuple[int, int]] = []
        self._next = 0.0
        self._counter = 0

    def handle(self, msg: xp.Message, t: float) -> list[bytes]:
        self.counters["messages_in"] += 1
        if msg.mid == xp.MID_GOTO_CONFIG:
            self.measuring = False
        elif msg.mid == xp.MID_GOTO_MEASUREMENT:
            if not self.rate_hz:
                return [xp.encode(xp.MID_ERROR, bytes([0x04]))]  # no output configured
            self.measuring, self._next = True, t
        elif msg.mid == xp.MID_RESET:
            self.measuring, self.rate_hz, self.outputs = False, 0, []
        elif msg.mid == xp.MID_SET_OUTPUT_CONFIGURATION:
            try:
                self.outputs = xp.decode_output_configuration(msg.data)
            except ProtocolError:
                self.counters["bad_frames"] += 1
                return [xp.encode(xp.MID_ERROR, bytes([0x04]))]
            rates = [r for i, r in self.outputs if r not in (0, 0xFFFF) and i == xp.ID_RATE_OF_TURN]
            self.rate_hz = rates[0] if rates else 0
        else:
            self.counters["unknown_mids"] += 1
            return [xp.encode(xp.MID_ERROR, bytes([0x04]))]
        return [xp.encode(msg.mid + 1, msg.data if msg.mid == xp.MID_SET_OUTPUT_CONFIGURATION else b"")]

    def advance_to(self, t: float) -> list[bytes]:
        out: list[bytes] = []
        if not self.measuring or not self.rate_hz:
            return out
        period = 1.0 / self.rate_hz
        while self._next <= t:
            rot, acc, quat = self.motion(self._next)
            rot = (rot[0] + self.gyro_bias[0], rot[1] + self.gyro_bias[1], rot[2] + self.gyro_bias[2])
            sample = xp.MtSample(
                rot, acc, quat, self._counter & 0xFFFF, round(self._next * 1e4) & 0xFFFFFFFF
            )
            out.append(xp.sample_message(sample))
            self._counter += 1
            self._next += period
        return out


class PtyXsensRunner:
    """Serves an :class:`XsensPeer` on the master side of a pseudo-terminal (module doc)."""

    def __init__(self, peer: XsensPeer, tick_s: float = 0.002) -> None:
        self.peer = peer
        self.tick_s = tick_s
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.port = os.ttyname(self.slave)
        self._parser = xp.XbusParser()
        self._stop = threading.Event()
        self._muted = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = 0.0

    def start(self) -> PtyXsensRunner:
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="xsens-peer", daemon=True)
        self._thread.start()
        return self

    def now(self) -> float:
        return time.monotonic() - self._t0

    def mute(self, muted: bool = True) -> None:
        if muted:
            self._muted.set()
        else:
            self._muted.clear()

    def write_raw(self, data: bytes) -> None:
        """Inject bytes on the line (malformed-frame tests)."""
        os.write(self.master, data)

    def _send(self, messages: list[bytes]) -> None:
        if self._muted.is_set():
            self.peer.counters["muted_messages"] += len(messages)
            return
        for m in messages:
            try:
                os.write(self.master, m)
            except OSError as exc:
                self.peer.counters["send_errors"] += 1
                log.debug("xsens peer: write failed: %s", exc)

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.master], [], [], self.tick_s)
            if ready:
                try:
                    data = os.read(self.master, 4096)
                except OSError:
                    data = b""
                for msg in self._parser.feed(data):
                    if not self._muted.is_set():
                        self._send(self.peer.handle(msg, self.now()))
                self.peer.counters["bad_frames"] = self._parser.counters["bad_frames"]
            try:
                self._send(self.peer.advance_to(self.now()))
            except Exception:
                log.exception("xsens peer: step failed")

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> PtyXsensRunner:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def rotating(rate_z: float) -> Motion:
    """A unit turning at ``rate_z`` rad/s about z (level): its rates, gravity and quaternion."""

    def motion(
        t: float,
    ) -> tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float, float]]:
        half = rate_z * t / 2
        return (0.0, 0.0, rate_z), (0.0, 0.0, GRAVITY), (math.cos(half), 0.0, 0.0, math.sin(half))

    return motion
