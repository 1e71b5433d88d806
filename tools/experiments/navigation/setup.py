"""Seed-004 set-up: the route around the corridor loop and the driver that follows it.

The route is the loop's centreline (``scene.info["loop_corners"]``, counter-clockwise) from the
robot's start placement back to it: straight legs joined by turns on the spot at the corners.
The driver plays the paper's operator: it steers on the *true* pose of the simulated base (a
line-following law on the lateral offset and the heading error, a stop at each corner, a turn on
the spot to the next leg), which no estimator ever sees.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from depthservo.estimation.heading import wrap
from depthservo.hal.errors import ConfigError
from depthservo.hal.types import FloatArray


def loop_route(corners: FloatArray, start: FloatArray) -> list[FloatArray]:
    """Waypoints from ``start`` (on the loop) around the loop of ``corners`` (CCW) back to it."""
    c = np.asarray(corners, dtype=np.float64)
    p = np.asarray(start, dtype=np.float64)[:2]
    for i in range(len(c)):
        a, b = c[i], c[(i + 1) % len(c)]
        u = b - a
        t = float((p - a) @ u / (u @ u))
        if -1e-6 <= t <= 1 + 1e-6 and abs(float(np.cross(u, p - a))) / float(np.linalg.norm(u)) < 0.05:
            order = [c[(i + 1 + j) % len(c)] for j in range(len(c))]
            return [p, *order, p]
    raise ConfigError("<scene>", "simulation.scene", "the robot's start is not on the scene's loop")


def route_length(route: list[FloatArray]) -> float:
    return float(sum(np.linalg.norm(b - a) for a, b in itertools.pairwise(route)))


@dataclass
class RouteDriver:
    """Follows the route on the true pose (module doc). ``command`` returns (v, omega, phase)."""

    route: list[FloatArray]
    speed: float = 0.41
    turn_rate: float = 0.4
    k_lateral: float = 1.5
    k_heading: float = 2.0
    k_turn: float = 2.5
    turn_tolerance_rad: float = math.radians(0.3)
    leg: int = 0
    phase: str = "drive"
    done: bool = False
    turns: int = field(default=0)

    def _leg(self) -> tuple[FloatArray, FloatArray]:
        return self.route[self.leg], self.route[self.leg + 1]

    def command(self, x: float, y: float, yaw: float) -> tuple[float, float, str]:
        if self.done:
            return 0.0, 0.0, "done"
        a, b = self._leg()
        u = (b - a) / np.linalg.norm(b - a)
        leg_yaw = math.atan2(u[1], u[0])
        p = np.array([x, y])
        if self.phase == "turn":
            err = wrap(leg_yaw - yaw)
            if abs(err) < self.turn_tolerance_rad:
                self.phase = "drive"
            else:
                return 0.0, float(np.clip(self.k_turn * err, -self.turn_rate, self.turn_rate)), "turn"
        remaining = float((b - p) @ u)
        if remaining <= 0.005:
            if self.leg + 2 >= len(self.route):
                self.done = True
                return 0.0, 0.0, "done"
            self.leg += 1
            self.phase = "turn"
            self.turns += 1
            return 0.0, 0.0, "turn"
        lateral = float(np.cross(u, p - a))
        heading = wrap(yaw - leg_yaw)
        v = min(self.speed, max(0.03, 0.8 * remaining))
        w = float(
            np.clip(-self.k_lateral * lateral - self.k_heading * heading, -self.turn_rate, self.turn_rate)
        )
        return v, w, "drive"
