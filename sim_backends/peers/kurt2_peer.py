"""A simulated KURT2 base speaking the kurt_driver CAN protocol
(:mod:`depthservo.hal.drivers.kurt2_protocol`).

Pure logic for :class:`~depthservo.sim_backends.peers.can_runner.CanPeerRunner` (the
:class:`~depthservo.sim_backends.peers.can_runner.CanPeer` protocol):

* a SPEED_CM control frame sets the wheel speed targets (cm/s); a RAW frame with the brakes on or
  PWM 1023 stops; malformed control frames are counted (``bad_frames``) and ignored;
* the wheels follow their targets with a first-order lag (``lag_s``) and the body moves as a
  differential drive (no slip: the truth is the odometry here); ``command_timeout_s`` without a
  control frame stops the wheels (our model of a firmware timeout; the reference gives no value);
* every 10 ms an encoder frame (int16 tick deltas of both wheels) and a gyro frame (the body's
  heading), every second an info frame.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from depthservo.hal.drivers import kurt2_protocol as kp
from depthservo.hal.drivers.can_common import CanFrame
from depthservo.hal.errors import ProtocolError


class Kurt2Peer:
    """The simulated base (module doc). Time ``t`` is the peer's time in seconds."""

    def __init__(
        self,
        lag_s: float = 0.05,
        command_timeout_s: float = 0.25,
        ticks_per_turn: int = kp.TICKS_PER_TURN,
        perimeter: float = kp.WHEEL_PERIMETER_M,
        axis_length: float = kp.AXIS_LENGTH_M,
    ) -> None:
        self.lag_s, self.command_timeout_s = lag_s, command_timeout_s
        self.ticks_per_turn, self.perimeter, self.axis_length = ticks_per_turn, perimeter, axis_length
        self.counters: Counter[str] = Counter()
        self.target = np.zeros(2)  # wheel speeds (m/s)
        self.speed = np.zeros(2)
        self.wheel_travel = np.zeros(2)  # metres rolled by each wheel
        self._ticks_sent = np.zeros(2, dtype=np.int64)
        self.pose = [0.0, 0.0, 0.0]
        self._t = 0.0
        self._next_sample = kp.ENCODER_PERIOD_S
        self._next_info = 0.0
        self._last_command = -math.inf
        self.loops = 0

    def accepts(self, arbitration_id: int) -> bool:
        return arbitration_id == kp.ID_CONTROL

    def handle(self, frame: CanFrame, t: float) -> list[CanFrame]:
        try:
            cmd = kp.decode_control(frame)
        except ProtocolError:
            self.counters["bad_frames"] += 1
            return []
        self._last_command = t
        if isinstance(cmd, kp.SpeedCommand):
            self.target = np.array([cmd.left_cm_s, cmd.right_cm_s], dtype=np.float64) / 100.0
            self.counters["speed_commands"] += 1
        elif cmd.stop:
            self.target = np.zeros(2)
            self.counters["stops"] += 1
        else:  # RAW PWM drive is not modelled: treated as stop
            self.target = np.zeros(2)
            self.counters["raw_commands"] += 1
        return []

    def advance_to(self, t: float) -> list[CanFrame]:
        out: list[CanFrame] = []
        while self._next_sample <= t:
            self._integrate(self._next_sample)
            out += self._sample()
            self._next_sample += kp.ENCODER_PERIOD_S
        self._integrate(t)
        if t >= self._next_info:
            out.append(kp.encode_info(0x4B32, 0x0102, self.loops))
            self._next_info = t + 1.0
        return out

    def _integrate(self, t: float) -> None:
        h = t - self._t
        if h <= 0:
            return
        if t - self._last_command > self.command_timeout_s:
            if np.any(self.target != 0):
                self.counters["command_timeouts"] += 1
            self.target = np.zeros(2)
        old = self.speed.copy()
        if self.lag_s > 0:
            decay = math.exp(-h / self.lag_s)
            dist = self.target * h + (old - self.target) * self.lag_s * (1 - decay)
            self.speed = self.target + (old - self.target) * decay
        else:
            dist = self.target * h
            self.speed = self.target.copy()
        self.wheel_travel += dist
        ds, dyaw = float(dist.sum() / 2), float((dist[1] - dist[0]) / self.axis_length)
        x, y, yaw = self.pose
        self.pose = [
            x + ds * math.cos(yaw + dyaw / 2),
            y + ds * math.sin(yaw + dyaw / 2),
            math.atan2(math.sin(yaw + dyaw), math.cos(yaw + dyaw)),
        ]
        self._t = t

    def _sample(self) -> list[CanFrame]:
        ticks = np.floor(self.wheel_travel / self.perimeter * self.ticks_per_turn).astype(np.int64)
        delta = ticks - self._ticks_sent
        self._ticks_sent = ticks
        self.loops += 1
        return [kp.encode_encoders(int(delta[0]), int(delta[1])), kp.encode_gyro(self.pose[2], 0.01)]
