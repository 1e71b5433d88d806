"""``depthservo bench loop``: where one servo-loop iteration spends its time.

The seed experiments run as they are (:class:`depthservo.controllers.loop.ServoLoop`, lockstep
simulated time), instrumented from outside: the devices' and the clock's methods are wrapped on
the instances (no timing code in the loop), and an observer closes each iteration. Categories, in
wall-clock milliseconds per iteration:

* ``render``: :meth:`SimWorld.render` (the simulated camera's rendering);
* ``sensor_model``: the rest of reading the measurement (the camera's noise model, frame
  bookkeeping, joint reads of a camera on a pan-tilt);
* ``law``: ``law.step`` (``StepRecord.law_ms``, measured by the loop);
* ``kinematics``: a camera twist into joint rates (``Arm.set_twist`` without the joint command:
  Cartesian limit, forward kinematics, Jacobian, damped inverse; 0 for joint-space laws);
* ``safety``: the interface's checks of the joint command (``set_joint_velocity`` without the
  backend write: NaN check, limits, acceleration ramp, watchdog);
* ``command``: the backend write (``_write_joint_velocity``);
* ``simulation``: ``clock.sleep_until`` of the loop (lockstep: the world, its devices and any
  lockstep CAN peers integrating one period);
* ``bookkeeping``: the rest of the iteration (stop policy, records, observers, the loop itself).

For each loop (``dense`` at 320x240, the seed-000 demo; ``pbvs`` the seed-002 CAN rig in lockstep
at 176x144; ``ibvs`` the seed-003 rig at 320x240): ``<loop>_<category>_ms`` (median over the
iterations) and ``<loop>_<category>_share`` (that category's total over the iterations' total),
``<loop>_iteration_ms`` (median) and ``<loop>_iterations``. The first iteration (caches,
compilation) is left out.
"""

from __future__ import annotations

import functools
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import numpy as np

from depthservo.controllers.base import LawOutput
from depthservo.controllers.loop import StepRecord
from depthservo.hal.config import RigConfig, load_rig
from depthservo.tools.experiments.base import RunContext, experiment_for

CATEGORIES = ("render", "sensor_model", "law", "kinematics", "safety", "command", "simulation", "bookkeeping")

_CONFIGS = Path(__file__).resolve().parents[1].parent / "configs"


class LoopProfiler:
    """Wraps a rig's camera, commanded device and clock; an observer of the loop (see module doc)."""

    def __init__(self) -> None:
        self._sums: dict[str, float] = {}
        self._last: float | None = None
        self.rows: list[dict[str, float]] = []
        self.active = False

    def _timed(self, key: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self._sums[key] = self._sums.get(key, 0.0) + (time.perf_counter() - t0) * 1e3

        return wrapper

    def _wrap(self, obj: Any, name: str, key: str) -> None:
        setattr(obj, name, self._timed(key, getattr(obj, name)))

    def instrument(self, rig: Any, camera: str, actuated: str) -> None:
        """Wrap the rig's world rendering, ``camera``'s read, ``actuated``'s command path, the clock."""
        world = rig.resource("sim.world")
        if world is not None:
            self._wrap(world, "render", "render")
        self._wrap(rig[camera], "read", "read")
        dev = rig[actuated]
        for name, key in (
            ("set_twist", "twist"),
            ("set_joint_velocity", "joint"),
            ("_write_joint_velocity", "command"),
        ):
            if hasattr(dev, name):
                self._wrap(dev, name, key)
        self._wrap(rig.clock, "sleep_until", "simulation")

    def __call__(self, record: StepRecord, out: LawOutput, measurement: Any) -> None:
        now = time.perf_counter()
        s, self._sums = self._sums, {}
        if self._last is not None:
            total = (now - self._last) * 1e3
            render = s.get("render", 0.0)
            joint, command = s.get("joint", 0.0), s.get("command", 0.0)
            law = float(record.law_ms) if np.isfinite(record.law_ms) else 0.0
            row = {
                "render": render,
                "sensor_model": max(s.get("read", 0.0) - render, 0.0),
                "law": law,
                "kinematics": max(s.get("twist", 0.0) - joint, 0.0) if "twist" in s else 0.0,
                "safety": max(joint - command, 0.0),
                "command": command,
                "simulation": s.get("simulation", 0.0),
            }
            row["bookkeeping"] = max(total - sum(row.values()), 0.0)
            row["iteration"] = total
            self.rows.append(row)
        self._last = now

    def figures(self, prefix: str) -> dict[str, float]:
        """Median ms and share of every category (see the module doc)."""
        rows = self.rows[1:] if len(self.rows) > 2 else self.rows
        out: dict[str, float] = {f"{prefix}_iterations": float(len(rows))}
        if not rows:
            return out
        total = sum(r["iteration"] for r in rows)
        out[f"{prefix}_iteration_ms"] = round(float(np.median([r["iteration"] for r in rows])), 3)
        for cat in CATEGORIES:
            vals = [r[cat] for r in rows]
            out[f"{prefix}_{cat}_ms"] = round(float(np.median(vals)), 3)
            out[f"{prefix}_{cat}_share"] = round(sum(vals) / total, 4) if total > 0 else 0.0
        return out


def _config(name: str, updates: dict[str, Any] | None = None) -> RigConfig:
    """A rig of configs/ (or a path relative to it) with dotted-path ``updates`` applied."""
    data = load_rig(_CONFIGS / name).model_dump()
    for path, value in (updates or {}).items():
        node = data
        *parents, last = path.split(".")
        for key in parents:
            if node.get(key) is None:
                node[key] = {}
            node = node[key]
        node[last] = value
    return RigConfig.model_validate(data)


def dense_loop(iterations: int) -> dict[str, float]:
    """The seed-000 demo (Viper 650, Kinect 320x240, tabletop), ``iterations`` steps at most."""
    from depthservo.tools.experiments.dense_servo.run import DenseServoExperiment

    config = _limited(_config("../tools/experiments/dense_servo/demo_rig.yaml"), iterations)
    _, params = experiment_for(config, "<bench>")
    prof = LoopProfiler()

    class Profiled(DenseServoExperiment):
        def make_setup(self, rig: Any, arm: Any, camera: Any) -> Any:
            prof.instrument(rig, "camera", "arm")
            return super().make_setup(rig, arm, camera)

    exp = Profiled(params)  # type: ignore[arg-type]
    exp.execute(RunContext(config, "<bench>", observers=[prof]))
    return prof.figures("dense")


def pbvs_loop(iterations: int, wall: bool = False, renderer: str = "raster") -> tuple[dict[str, float], Any]:
    """Seed 002 through the PowerCube CAN driver and its simulated modules (lockstep, or the wall
    clock with ``wall``), the sphere moving across the view for ``iterations`` camera frames,
    rendered by ``renderer``; returns the figures and the experiment's result."""
    updates: dict[str, Any] = {"simulation.renderer": renderer}
    if wall:
        updates["clock"] = {"type": "wall"}
    config = _config("pantilt_tof_tracking.yaml", updates)
    prof = LoopProfiler()
    config = _limited(config, iterations, stop=False)
    exp, params = experiment_for(config, "<bench>")
    exp.prepare = lambda rig: prof.instrument(rig, "camera", "pan_tilt")  # type: ignore[attr-defined]
    # the moving sphere: the loop tracks for the whole duration (a static one ends on convergence)
    duration = max(iterations / 30.0, 1.0)
    exp.params = params.model_copy(  # type: ignore[attr-defined]
        update={"moving": True, "moving_duration_s": duration, "duration_s": duration}
    )
    context = RunContext(config, "<bench>", observers=[prof])
    result = cast(Any, exp).run(context, plots=False)
    return prof.figures("pbvs_wall" if wall else "pbvs"), result


def ibvs_loop(iterations: int) -> dict[str, float]:
    """Seed 003 (PA-10, Kinect at 320x240, four marks), direct simulation."""
    config = _config(
        "pa10_kinect_ibvs_sim.yaml", {"devices.camera.params.width": 320, "devices.camera.params.height": 240}
    )
    prof = LoopProfiler()
    config = _limited(config, iterations)
    exp, _ = experiment_for(config, "<bench>")
    exp.prepare = lambda rig, _sc: prof.instrument(rig, "camera", "arm")  # type: ignore[attr-defined]
    exp.run(RunContext(config, "<bench>", observers=[prof]))
    return prof.figures("ibvs")


def _limited(config: RigConfig, iterations: int, stop: bool = True) -> RigConfig:
    """The rig with its controller's stop policy capped at ``iterations`` (and run to the cap)."""
    data = config.model_dump()
    params = data["controller"].setdefault("params", {}) or {}
    policy = params.setdefault("policy", {}) or {}
    policy["max_iterations"] = iterations
    # a benchmark runs its iterations: no divergence or stall verdict cuts it short
    policy["divergence_steps"] = iterations + 1
    policy["stall_steps"] = iterations + 1
    if stop:
        policy["min_iterations"] = iterations - 1
    params["policy"] = policy
    data["controller"]["params"] = params
    return RigConfig.model_validate(data)


def run(quick: bool = False) -> dict[str, object]:
    """The split of the three loops; ``quick`` runs fewer iterations."""
    n = 8 if quick else 40
    out: dict[str, object] = {"load_average_1min": round(os.getloadavg()[0], 2)}
    out.update(dense_loop(n))
    figures, _ = pbvs_loop(n)
    out.update(figures)
    out.update(ibvs_loop(n))
    return out
