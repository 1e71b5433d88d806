"""A live view of a servo run in Rerun: a step observer (the library never opens windows itself).

:class:`ServoViewer` logs, at every step of :class:`depthservo.controllers.loop.ServoLoop`, on the
timelines ``step`` (iteration) and ``time`` (rig clock, s)::

    camera/depth               DepthImage   the measured depth Z (m)
    camera/reference           DepthImage   Z*, when the run's reference is a depth frame
    camera/error               Image        e = Z - Z* on the pixels the law used (m; NaN elsewhere)
    camera/weights             Image        Tukey weights of the robust estimator (0..1)
    world/goal                 Transform3D + Pinhole   the desired camera (the origin)
    world/camera               Transform3D + Pinhole   the current camera c*_T_c (simulation: truth)
    world/trajectory           LineStrips3D the camera's path so far, in the goal frame
    plots/residual, plots/inlier_fraction, plots/valid_fraction        Scalars
    plots/twist/{vx,vy,vz,wx,wy,wz}, plots/joint_velocity/q<i>         Scalars
    plots/error/translation_mm, plots/error/rotation_deg               Scalars (when known)
    navigation/trajectory, navigation/points                           (:meth:`log_navigation`)

``rerun-sdk`` is an optional extra (``pip install 'depthservo[viewer]'``): :func:`open_viewer`
spawns the Rerun viewer and/or saves an ``.rrd`` file (``rerun FILE.rrd`` opens it later). The
observer only needs an object with ``log(path, entity)`` and ``set_time(timeline, ...)`` and a
namespace of archetype constructors, so it runs against a fake recorder without rerun.
"""

from __future__ import annotations

import importlib
import logging
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from scipy.spatial.transform import Rotation

from depthservo.controllers.base import CameraJointsView, LawOutput
from depthservo.controllers.loop import StepRecord
from depthservo.hal.errors import MissingDependencyError
from depthservo.hal.types import DepthFrame

log = logging.getLogger(__name__)

INSTALL_HINT = "the Rerun viewer needs rerun-sdk: pip install 'depthservo[viewer]' (or pip install rerun-sdk)"
TWIST_NAMES = ("vx", "vy", "vz", "wx", "wy", "wz")


class Recorder(Protocol):
    """What the viewer logs to (a ``rerun.RecordingStream``)."""

    def log(self, entity_path: str, entity: Any, *args: Any, **kwargs: Any) -> None: ...

    def set_time(self, timeline: str, **kwargs: Any) -> None: ...


def load_rerun() -> Any:
    """Import ``rerun`` or raise :class:`MissingDependencyError` saying how to install it."""
    try:
        return importlib.import_module("rerun")
    except ImportError as exc:
        raise MissingDependencyError(f"{INSTALL_HINT} (import failed: {exc})") from None


def _frame_of(measurement: Any) -> DepthFrame | None:
    frame = measurement.frame if isinstance(measurement, CameraJointsView) else measurement
    return frame if isinstance(frame, DepthFrame) else None


def goal_T_camera(record: StepRecord) -> np.ndarray | None:
    """c*_T_c from a record's ground-truth error fields, or None when the run has no ground truth."""
    if len(record.translation_error_xyz_m) != 3 or len(record.rotation_error_thetau_deg) != 3:
        return None
    m = np.eye(4)
    m[:3, :3] = Rotation.from_rotvec(np.radians(record.rotation_error_thetau_deg)).as_matrix()
    m[:3, 3] = record.translation_error_xyz_m
    return m


class ServoViewer:
    """Logs every ``every``-th step of a servo run (see the module doc for the entity paths).

    ``reference()`` returns the run's reference (a :class:`DepthFrame` gives Z*), e.g.
    ``lambda: experiment.reference``; it is logged again whenever it changes.
    """

    def __init__(
        self,
        recorder: Recorder,
        archetypes: Any,
        reference: Callable[[], Any] | None = None,
        every: int = 1,
    ) -> None:
        self.rec = recorder
        self.rr = archetypes
        self.reference = reference
        self.every = max(1, every)
        self.path: list[list[float]] = []
        self._logged_reference: Any = None
        self._goal_logged = False
        self.steps = 0

    def __call__(self, record: StepRecord, out: LawOutput, measurement: Any) -> None:
        if record.iteration % self.every:
            return
        rr, rec = self.rr, self.rec
        rec.set_time("step", sequence=record.iteration)
        rec.set_time("time", duration=float(record.time_s))
        frame = _frame_of(measurement)
        if frame is not None:
            rec.log("camera/depth", rr.DepthImage(frame.depth, meter=1.0))
            self._log_reference(frame)
        for key, path in (("error_image", "camera/error"), ("weights", "camera/weights")):
            image = out.info.get(key)
            if isinstance(image, np.ndarray) and image.ndim == 2:
                rec.log(path, rr.Image(np.asarray(image, dtype=np.float32)))
        for name in ("residual", "inlier_fraction", "valid_fraction"):
            value = float(getattr(record, name))
            if math.isfinite(value):
                rec.log(f"plots/{name}", rr.Scalars(value))
        for name, value in zip(TWIST_NAMES, record.twist, strict=False):
            rec.log(f"plots/twist/{name}", rr.Scalars(float(value)))
        for i, value in enumerate(record.joint_velocity):
            rec.log(f"plots/joint_velocity/q{i + 1}", rr.Scalars(float(value)))
        pose = goal_T_camera(record)
        if pose is not None:
            self._log_pose(pose, frame, record)
        self.steps += 1

    def _log_reference(self, frame: DepthFrame) -> None:
        ref = self.reference() if self.reference is not None else None
        ref_frame = _frame_of(ref)
        if ref_frame is not None and ref_frame is not self._logged_reference:
            self.rec.log("camera/reference", self.rr.DepthImage(ref_frame.depth, meter=1.0))
            self._logged_reference = ref_frame
        if not self._goal_logged:
            k = frame.intrinsics
            pinhole = self.rr.Pinhole(
                focal_length=[k.fx, k.fy], principal_point=[k.cx, k.cy], width=k.width, height=k.height,
                image_plane_distance=0.05,
            )
            self.rec.log("world/goal", self.rr.Transform3D(translation=[0.0, 0.0, 0.0], mat3x3=np.eye(3)))
            self.rec.log("world/goal/frustum", pinhole)
            self.rec.log("world/camera/frustum", pinhole)
            self._goal_logged = True

    def _log_pose(self, pose: np.ndarray, frame: DepthFrame | None, record: StepRecord) -> None:
        rr, rec = self.rr, self.rec
        rec.log("world/camera", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
        self.path.append([float(v) for v in pose[:3, 3]])
        rec.log("world/trajectory", rr.LineStrips3D([self.path]))
        rec.log("plots/error/translation_mm", rr.Scalars(record.translation_error_m * 1000.0))
        rec.log("plots/error/rotation_deg", rr.Scalars(record.rotation_error_deg))

    def log_navigation(self, t: float, world_T_base: np.ndarray, points: np.ndarray | None = None) -> None:
        """The navigator's estimate (seed 004): its path so far and, optionally, a point map."""
        self.rec.set_time("time", duration=float(t))
        self.path.append([float(v) for v in world_T_base[:3, 3]])
        self.rec.log("navigation/base", self.rr.Transform3D(translation=world_T_base[:3, 3],
                                                            mat3x3=world_T_base[:3, :3]))
        self.rec.log("navigation/trajectory", self.rr.LineStrips3D([self.path]))
        if points is not None and len(points):
            self.rec.log("navigation/points", self.rr.Points3D(np.asarray(points, dtype=np.float32)))


def open_viewer(
    app_id: str = "depthservo",
    spawn: bool = True,
    save: str | Path | None = None,
    reference: Callable[[], Any] | None = None,
    every: int = 1,
) -> tuple[ServoViewer, Callable[[], None]]:
    """A :class:`ServoViewer` on a new Rerun recording that spawns the viewer and/or saves ``save``
    (.rrd); returns it with the function that flushes and closes the recording."""
    rr = load_rerun()
    rec = rr.RecordingStream(app_id)
    sinks: list[Any] = []
    if spawn:
        rec.spawn(connect=False)
        sinks.append(rr.GrpcSink())
    if save is not None:
        Path(save).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(save)))
    if sinks:
        rec.set_sinks(*sinks)

    def close() -> None:
        rec.flush()
        rec.disconnect()

    return ServoViewer(rec, rr, reference, every), close
