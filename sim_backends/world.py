"""The simulated world: one pybullet client, a clock, a scene, and the devices living in it.

One :class:`SimWorld` per rig, shared by its simulated devices through
``ctx.resource("sim.world", ...)`` (see :func:`world_for`). pybullet is used for geometry and
rendering only: there is no rigid-body dynamics, no ``stepSimulation``. Every device integrates its
own kinematic state (arms: first-order joint dynamics; bases: differential drive) in
:meth:`SimWorld.step_to`, and writes it into pybullet lazily, just before a camera renders.

Time
    With a :class:`depthservo.hal.clock.SimClock` (lockstep, tests and benchmarks) the world registers
    ``clock.set_stepper(world.step_to)``: ``clock.sleep_until(t)`` integrates the world up to
    ``t`` in fixed sub-steps of ``physics_dt`` on the grid k * physics_dt (the last one partial when
    ``t`` is off the grid). At each sub-step every device integrates over [t_i-1, t_i], the clock
    is set to t_i and every motion device is ``poll()``-ed, which is how watchdogs fire in
    lockstep time; scripted scene motions are applied once, at ``t`` (they are only seen by
    rendering, which never runs inside ``step_to``). With a :class:`depthservo.hal.clock.WallClock`, or with
    ``realtime: true``, a background thread steps the world at wall-clock pace instead.

Determinism
    All randomness comes from numpy Generators seeded from the world seed plus a per-user offset
    (:meth:`SimWorld.rng`); the same rig file and seed give the same scene and the same noise.

Rendering
    :meth:`SimWorld.render` renders from a pose ``world_T_camera`` (camera convention x right,
    y down, z along the optical axis, as in OpenCV/ViSP) with one of two renderers
    (``simulation.renderer``): ``raster`` (default), the compiled z-buffer of
    :mod:`depthservo.sim_backends.raster` that draws TinyRenderer's geometry read from the same
    pybullet client at every frame, or ``tiny``, pybullet's TinyRenderer with a projection matrix
    built from the pinhole intrinsics and the OpenGL depth buffer converted to metric z-depth
    exactly (see :func:`depth_buffer_to_z`). Both agree within 1 mm of depth on every scene
    (tests/sim/test_raster.py).
"""

from __future__ import annotations

import contextlib
import logging
import math
import shutil
import tempfile
import threading
import time
import zlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol, runtime_checkable

import numpy as np
import pybullet as p
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from depthservo.hal.clock import Clock, SimClock
from depthservo.hal.config import pydantic_to_config_error
from depthservo.hal.errors import DepthServoError
from depthservo.hal.interfaces import MotionDevice
from depthservo.hal.types import CameraIntrinsics, FloatArray
from depthservo.sim_backends.raster import RasterRenderer, UnsupportedGeometry

if TYPE_CHECKING:
    from depthservo.hal.rig import DeviceContext
    from depthservo.sim_backends.scenes.core import Scene

log = logging.getLogger(__name__)


#: Key of the shared world in :meth:`depthservo.hal.rig.BuildContext.resource`.
WORLD_RESOURCE = "sim.world"

#: OpenGL eye frame (x right, y up, looking along -z) from the camera frame (x right, y down, z forward).
GL_T_CV: FloatArray = np.diag([1.0, -1.0, -1.0, 1.0])

#: Wake-up period of the real-time stepping thread (s): it integrates what elapsed since the
#: last wake-up in physics_dt sub-steps; rendering waits for its lock, so a frame is at most this
#: stale, and fewer wake-ups leave the interpreter to the control loop.
REALTIME_WAKE_S = 0.005

#: The camera renderers (see :meth:`SimWorld.render`).
Renderer = Literal["raster", "tiny"]


class SimulationConfig(BaseModel):
    """The ``simulation:`` section of a rig file."""

    model_config = ConfigDict(extra="forbid")

    scene: str = Field(
        "empty",
        description="scene name (empty, plane, tabletop, grasp, sphere_pole, marks, corridor) or the "
        "seed paper number 000-004",
    )
    seed: int = Field(0, ge=0, description="seed of every random choice (scene layout, sensor noise)")
    physics_dt: float = Field(0.002, gt=0.0, le=0.01, description="integration sub-step (s)")
    gui: bool = Field(False, description="open the pybullet GUI (one per process; interactive runs only)")
    realtime: bool = Field(
        False, description="step in a background thread at wall-clock pace (always so with a wall clock)"
    )
    options: dict[str, Any] = Field(
        default_factory=dict, description="scene options (see sim_backends.scenes)"
    )
    renderer: Renderer = Field(
        "raster",
        description="camera renderer: raster (compiled z-buffer of the same geometry, several times "
        "faster) or tiny (pybullet's TinyRenderer)",
    )

    @field_validator("scene", mode="before")
    @classmethod
    def _known_scene(cls, v: object) -> str:
        if not isinstance(v, (str, int)) or isinstance(v, bool):
            raise ValueError(f"scene must be a name or a paper number, got {type(v).__name__}")
        return scene_entry(v)[0]


def scene_entry(scene: str | int) -> tuple[str, type[BaseModel]]:
    """(scene name, its options model) of a scene name or seed paper number: the one place that
    asks the scene registry (:mod:`depthservo.sim_backends.scenes`)."""
    from depthservo.sim_backends import scenes

    name = scenes.resolve_scene_name(scene)
    return name, scenes.SCENES[name][1]


def simulation_config(rig: Any, source: str = "<rig>") -> SimulationConfig:
    """The rig's ``simulation:`` section (a dict or None), validated with the scene's options."""
    try:
        config = SimulationConfig.model_validate(rig.simulation or {})
    except ValidationError as exc:
        raise pydantic_to_config_error(exc, source, "simulation") from None
    try:
        scene_entry(config.scene)[1].model_validate(config.options)
    except ValidationError as exc:
        raise pydantic_to_config_error(exc, source, "simulation.options") from None
    return config


@runtime_checkable
class SimEntity(Protocol):
    """Something the world integrates: simulated devices implement these two hooks."""

    def sim_step(self, t0: float, t1: float) -> None:
        """Integrate the entity's state from t0 to t1 (s)."""

    def sim_sync(self) -> None:
        """Write the kinematic state into pybullet (called before rendering)."""


# ------------------------------------------------------------------------------------------------
# Rendering helpers
# ------------------------------------------------------------------------------------------------


def projection_matrix(intrinsics: CameraIntrinsics, near: float, far: float) -> FloatArray:
    """OpenGL projection matrix (4x4, row-major) of a pinhole camera for pybullet's TinyRenderer.

    With eye coordinates (x_e, y_e, z_e) = (X, -Y, -Z) of a camera-frame point (X, Y, Z)::

        P = [[2 fx / w, 0,        1 - 2 cx / w,           0                ],
             [0,        2 fy / h, 2 (cy + 1) / h - 1,     0                ],
             [0,        0,        -(f + n) / (f - n),     -2 f n / (f - n)],
             [0,        0,        -1,                     0                ]]

    so that the rendered pixel (u, v) (column, row from the top) holds the surface seen along the
    pinhole ray u = fx X/Z + cx, v = fy Y/Z + cy. The principal-point terms were measured on
    TinyRenderer (it samples pixel (u, v) at screen point (u, h - 1 - v)): with them a rendered
    tilted plane matches the analytic depth to ~1e-5 m (tests/sim/test_cameras.py).
    """
    w, h = intrinsics.width, intrinsics.height
    n, f = float(near), float(far)
    out = np.zeros((4, 4))
    out[0, 0] = 2.0 * intrinsics.fx / w
    out[0, 2] = 1.0 - 2.0 * intrinsics.cx / w
    out[1, 1] = 2.0 * intrinsics.fy / h
    out[1, 2] = 2.0 * (intrinsics.cy + 1.0) / h - 1.0
    out[2, 2] = -(f + n) / (f - n)
    out[2, 3] = -2.0 * f * n / (f - n)
    out[3, 2] = -1.0
    return out


def view_matrix(world_T_camera: FloatArray) -> FloatArray:
    """OpenGL view matrix (row-major) gl_T_world = GL_T_CV camera_T_world."""
    r = world_T_camera[:3, :3]
    t = world_T_camera[:3, 3]
    c_T_w = np.eye(4)
    c_T_w[:3, :3] = r.T
    c_T_w[:3, 3] = -r.T @ t
    return GL_T_CV @ c_T_w


def depth_buffer_to_z(buffer: NDArray[np.float32], near: float, far: float) -> NDArray[np.float32]:
    """Metric z-depth from an OpenGL depth buffer d in [0, 1]; 0 where nothing was hit (d >= 1).

    With z_ndc = 2 d - 1 and the projection of :func:`projection_matrix`, the depth along the
    optical axis is z = f n / (f - (f - n) d) (z-depth, not the distance along the ray).
    """
    n, f = np.float32(near), np.float32(far)
    d = np.asarray(buffer, dtype=np.float32)
    z = (f * n) / (f - (f - n) * d)
    z[d >= np.float32(1.0 - 1e-7)] = 0.0
    return z


@dataclass(frozen=True)
class RenderSpec:
    """What a camera renders: its intrinsics and clipping planes (m)."""

    intrinsics: CameraIntrinsics
    near: float = 0.1
    far: float = 10.0

    def __post_init__(self) -> None:
        if not (0.0 < self.near < self.far) or not math.isfinite(self.far):
            raise ValueError(f"RenderSpec: need 0 < near < far, got near={self.near}, far={self.far}")

    @property
    def projection_gl(self) -> list[float]:
        """Column-major projection matrix as pybullet wants it."""
        return projection_matrix(self.intrinsics, self.near, self.far).T.reshape(-1).tolist()


@dataclass
class RenderResult:
    """One rendering: metric z-depth (0 = nothing), colour, and optionally body ids per pixel."""

    z: NDArray[np.float32]
    rgb: NDArray[np.uint8]
    segmentation: NDArray[np.int32] | None = None
    world_T_camera: FloatArray = field(default_factory=lambda: np.eye(4))


# ------------------------------------------------------------------------------------------------
# The world
# ------------------------------------------------------------------------------------------------


class SimWorld:
    """A pybullet client, its scene, its simulated clock and the devices integrated in it."""

    def __init__(self, config: SimulationConfig | dict[str, Any] | None = None, clock: Clock | None = None):
        if config is None:
            config = SimulationConfig()
        elif isinstance(config, dict):
            try:
                config = SimulationConfig.model_validate(config)
            except ValidationError as exc:
                raise pydantic_to_config_error(exc, "<simulation>", "simulation") from None
        self.config: SimulationConfig = config
        self.clock: Clock = clock if clock is not None else SimClock()
        self.dt = float(config.physics_dt)
        self.seed = int(config.seed)
        self._lock = threading.RLock()
        self._entities: list[SimEntity] = []
        self._stepping = False
        self._closed = False
        self._hidden_cache: dict[int, list[tuple[int, tuple[float, float, float, float]]]] = {}
        self._workdir: Path | None = None
        self._raster: RasterRenderer | None = None
        self._raster_failed = False
        mode = p.GUI if config.gui else p.DIRECT
        self.client: int = p.connect(mode)
        if self.client < 0:
            raise DepthServoError("pybullet: cannot connect (is another GUI already open in this process?)")
        if config.gui:
            p.configureDebugVisualizer(p.COV_ENABLE_GUI, 0, physicsClientId=self.client)
        # Time origin and sub-step grid: t_k = origin + k * dt.
        self._origin = float(self.clock.now())
        self._k = 0
        self.time = self._origin
        from depthservo.sim_backends.scenes import build_scene

        try:
            self.scene: Scene = build_scene(config.scene, self.client, self.rng("scene"), config.options)
        except Exception:
            p.disconnect(physicsClientId=self.client)
            raise
        self.scene.update(self.time)
        if config.renderer == "raster":
            self._raster = RasterRenderer(self.client, self.scene)
            try:
                self._raster.warm_up()
            except UnsupportedGeometry as exc:
                log.warning("%s: rendering with TinyRenderer", exc)
                self._raster_failed = True
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        if isinstance(self.clock, SimClock) and not config.realtime:
            self.clock.set_stepper(self.step_to)
        else:
            self._start_realtime()
        log.info(
            "sim world: scene %s, seed %d, dt %.4f s, %s",
            config.scene,
            self.seed,
            self.dt,
            "lockstep" if self._thread is None else "real time",
        )

    # -- construction helpers ------------------------------------------------------------------
    @classmethod
    def from_rig(cls, rig: Any, clock: Clock, source: str = "<rig>") -> SimWorld:
        """Build the world of a rig from its ``simulation:`` section (a dict or None)."""
        return cls(simulation_config(rig, source), clock)

    # -- randomness ----------------------------------------------------------------------------
    def rng(self, user: str | int = 0) -> np.random.Generator:
        """A Generator seeded from (world seed, user): a device name or an integer offset."""
        offset = user if isinstance(user, int) else zlib.crc32(user.encode("utf-8"))
        return np.random.default_rng([self.seed, int(offset)])

    @property
    def workdir(self) -> Path:
        """A private temporary directory (generated URDFs), removed by :meth:`close`."""
        if self._workdir is None:
            self._workdir = Path(tempfile.mkdtemp(prefix="depthservo_sim_"))
        return self._workdir

    # -- entities ------------------------------------------------------------------------------
    def attach(self, entity: SimEntity) -> None:
        """Integrate ``entity`` from now on (simulated devices attach themselves when built)."""
        with self._lock:
            if entity not in self._entities:
                self._entities.append(entity)

    def detach(self, entity: SimEntity) -> None:
        with self._lock:
            if entity in self._entities:
                self._entities.remove(entity)

    @property
    def entities(self) -> tuple[SimEntity, ...]:
        return tuple(self._entities)

    # -- time ----------------------------------------------------------------------------------
    def step_to(self, t: float) -> None:
        """Integrate the world up to time ``t`` in sub-steps of ``physics_dt`` (see module doc)."""
        with self._lock:
            if self._closed or self._stepping:
                return
            self._stepping = True
            try:
                eps = 1e-9 * max(1.0, abs(t))
                while self.time < t - eps:
                    t_grid = self._origin + (self._k + 1) * self.dt
                    if t_grid <= t + eps:
                        t1 = t_grid
                        self._k += 1
                    else:
                        t1 = float(t)
                    self._substep(self.time, t1)
                # scripted scene motions only matter to what is rendered (and rendering waits
                # for this lock): apply them once, at the time reached
                self.scene.update(self.time)
            finally:
                self._stepping = False

    def _substep(self, t0: float, t1: float) -> None:
        for ent in self._entities:
            ent.sim_step(t0, t1)
        self.time = t1
        if isinstance(self.clock, SimClock) and t1 > self.clock.now():
            self.clock.set(t1)
        for ent in self._entities:
            if isinstance(ent, MotionDevice):
                ent.poll()

    def catch_up(self) -> None:
        """In lockstep, integrate up to the clock if someone moved it without stepping the world."""
        if self._thread is None and not self._stepping and isinstance(self.clock, SimClock):
            now = self.clock.now()
            if self.time < now - 1e-12:
                self.step_to(now)

    def advance(self, dt: float) -> float:
        """Advance simulated time by ``dt`` through the clock (lockstep only); returns the new time."""
        if not isinstance(self.clock, SimClock) or self._thread is not None:
            raise DepthServoError("SimWorld.advance: only in lockstep with a SimClock")
        self.clock.sleep_until(self.clock.now() + dt)
        return self.clock.now()

    def _start_realtime(self) -> None:
        def run() -> None:
            wall0 = time.monotonic()
            sim0 = self.clock.now()
            while not self._stop.is_set():
                try:
                    if isinstance(self.clock, SimClock):
                        target = sim0 + (time.monotonic() - wall0)
                        if target > self.clock.now():
                            self.step_to(target)
                            self.clock.set(max(self.clock.now(), target))
                    else:
                        self.step_to(self.clock.now())
                except Exception:  # keep the loop alive; the error is logged
                    log.exception("sim world: real-time step failed")
                # the sub-steps stay physics_dt; waking less often leaves the GIL to the loop
                self._stop.wait(max(self.dt, REALTIME_WAKE_S))

        self._thread = threading.Thread(target=run, name="sim-world-realtime", daemon=True)
        self._thread.start()

    @property
    def lockstep(self) -> bool:
        return self._thread is None

    # -- rendering -----------------------------------------------------------------------------
    def sync(self) -> None:
        """Write every entity's kinematic state into pybullet."""
        with self._lock:
            for ent in self._entities:
                ent.sim_sync()

    def render(
        self,
        spec: RenderSpec,
        world_T_camera: FloatArray,
        hidden_bodies: Iterable[int] = (),
        segmentation: bool = False,
        color: bool = True,
        renderer: Renderer | None = None,
    ) -> RenderResult:
        """Render metric z-depth (and colour, body ids) from ``world_T_camera``, bodies in
        ``hidden_bodies`` unseen, with ``renderer`` (default: the world's ``simulation.renderer``).

        ``color: false`` lets the raster renderer skip shading (the colour is then white); body
        ids are returned when ``segmentation`` is asked for. A scene the raster renderer cannot
        draw is rendered by TinyRenderer (logged once).
        """
        which = renderer or self.config.renderer
        with self._lock:
            if self._closed:
                raise DepthServoError("SimWorld.render: the world is closed")
            self.sync()
            hidden = [b for b in hidden_bodies if b >= 0]
            hidden += self.scene.culled_bodies(world_T_camera)
            if which == "raster" and not self._raster_failed:
                try:
                    return self._render_raster(spec, world_T_camera, hidden, segmentation, color)
                except UnsupportedGeometry as exc:
                    log.warning("%s: rendering with TinyRenderer from now on", exc)
                    self._raster_failed = True
            return self._render_tiny(spec, world_T_camera, hidden, segmentation)

    def _render_raster(
        self, spec: RenderSpec, world_T_camera: FloatArray, hidden: list[int], segmentation: bool, color: bool
    ) -> RenderResult:
        if self._raster is None:
            self._raster = RasterRenderer(self.client, self.scene)
        w_T_c = np.array(world_T_camera, dtype=np.float64)
        z, seg, rgb = self._raster.render(spec.intrinsics, spec.near, spec.far, w_T_c, hidden, color)
        return RenderResult(z=z, rgb=rgb, segmentation=seg if segmentation else None, world_T_camera=w_T_c)

    def _render_tiny(
        self, spec: RenderSpec, world_T_camera: FloatArray, hidden: list[int], segmentation: bool
    ) -> RenderResult:
        """TinyRenderer: hidden bodies are made fully transparent for the duration of the
        rendering (TinyRenderer skips them entirely, which is faster and avoids drawing links that
        cross the near plane)."""
        w, h = spec.intrinsics.width, spec.intrinsics.height
        for body in hidden:
            self._set_hidden(body, True)
        try:
            view = view_matrix(np.asarray(world_T_camera, dtype=np.float64))
            flags = 0 if segmentation else p.ER_NO_SEGMENTATION_MASK
            img = p.getCameraImage(
                w,
                h,
                viewMatrix=view.T.reshape(-1).tolist(),
                projectionMatrix=spec.projection_gl,
                renderer=p.ER_TINY_RENDERER,
                flags=flags,
                shadow=0,
                physicsClientId=self.client,
            )
        finally:
            for body in hidden:
                self._set_hidden(body, False)
        rgba = np.asarray(img[2], dtype=np.uint8).reshape(h, w, 4)
        depth = np.asarray(img[3], dtype=np.float32).reshape(h, w)
        seg = np.asarray(img[4], dtype=np.int32).reshape(h, w) if segmentation else None
        z = depth_buffer_to_z(depth, spec.near, spec.far)
        return RenderResult(
            z=z,
            rgb=np.ascontiguousarray(rgba[:, :, :3]),
            segmentation=seg,
            world_T_camera=np.array(world_T_camera, dtype=np.float64),
        )

    def _set_hidden(self, body: int, hidden: bool) -> None:
        cache = self._hidden_cache.get(body)
        if cache is None:
            data = p.getVisualShapeData(body, physicsClientId=self.client)
            per_link: dict[int, tuple[float, float, float, float]] = {}
            for entry in data:
                per_link.setdefault(int(entry[1]), tuple(entry[7]))  # type: ignore[arg-type]
            cache = list(per_link.items())
            self._hidden_cache[body] = cache
        for link, rgba in cache:
            color = (rgba[0], rgba[1], rgba[2], 0.0) if hidden else rgba
            p.changeVisualShape(body, link, rgbaColor=list(color), physicsClientId=self.client)

    def forget_body(self, body: int) -> None:
        """Drop cached visual data of a removed body."""
        self._hidden_cache.pop(body, None)

    # -- lifecycle -----------------------------------------------------------------------------
    def close(self) -> None:
        """Stop the real-time thread, disconnect pybullet, remove temporary files. Safe twice."""
        if self._closed:
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        with self._lock:
            self._closed = True
            if isinstance(self.clock, SimClock):
                self.clock.set_stepper(None)
            self._entities.clear()
            try:
                self.scene.close()
            finally:
                with contextlib.suppress(p.error):  # already disconnected
                    p.disconnect(physicsClientId=self.client)
                if self._workdir is not None:
                    shutil.rmtree(self._workdir, ignore_errors=True)

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> SimWorld:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def world_for(ctx: DeviceContext) -> SimWorld:
    """The rig's shared world (built on first request from ``ctx.rig.simulation`` and ``ctx.clock``)."""
    return ctx.resource(
        WORLD_RESOURCE, lambda: SimWorld.from_rig(ctx.rig, ctx.clock, ctx.source), SimWorld.close
    )
