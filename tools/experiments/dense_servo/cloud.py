"""Real-data check of dense depth servoing: a virtual camera servoed inside a real Kinect frame.

The law is judged on real Kinect geometry, not only on the simulated tabletop: a frame of the
TUM RGB-D sequence fr1/xyz (an office desk seen by a Kinect v1, 640x480) is back-projected into a
point cloud in its own camera frame, which is the desired camera c*. A virtual camera renders
that cloud (z-buffered point splatting at half the source resolution, so that every target
pixel gets about four points, splatted bilinearly and averaged over the nearest surface) from
wherever it is, and the simulated Kinect model adds fresh
sensor noise to every rendering (axial noise, quantisation, shadows, lateral noise; Nguyen,
Izadi & Lovell 2012 / libfreenect, as in :mod:`depthservo.sim_backends.sensor_models`), with a
0.5 m near range since the real sensor measured this desk from 0.6 m. Z* is one such noisy
rendering from c*.

Each start is drawn from the paper's range exactly as in the simulated experiment
(:func:`~depthservo.tools.experiments.dense_servo.setup.paper_displacement` and its view check
against an exact rendering from the start), the camera then moves with the commanded twist
(integrated exactly over each period, after the Viper's default Cartesian limits 0.2 m/s,
0.7 rad/s), in lockstep simulated time, under the same servo loop and stop rule as on the arm.
Success is the same ground-truth test (< 3 mm and < 0.4 deg). Disocclusions show as holes, as
they would on a real camera: the cloud has nothing behind the desk's objects.

:func:`run_cloud_start` runs one seeded start (start i uses frame ``frames[i % len(frames)]``);
``depthservo bench dense-cloud`` runs a sweep of them for the tuned and the paper's law.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from depthservo.controllers.base import LawOutput
from depthservo.controllers.dense_depth import DenseDepthLaw
from depthservo.controllers.loop import ServoLoop
from depthservo.controllers.specs import DenseDepthController
from depthservo.hal.cameras.tum_format import TUM_DEFAULT_INTRINSICS, load_sequence, read_depth_png
from depthservo.hal.clock import SimClock
from depthservo.hal.errors import ConfigError
from depthservo.hal.kinematics import se3_exp, transform_inverse
from depthservo.hal.safety import CartesianLimits
from depthservo.hal.types import CameraIntrinsics, DepthFrame, FloatArray, Frame, Twist
from depthservo.sim_backends.sensor_models import KinectModel, KinectNoise
from depthservo.tools.experiments.dense_servo.metrics import summarise
from depthservo.tools.experiments.dense_servo.params import DenseServoParams
from depthservo.tools.experiments.dense_servo.setup import MAX_DRAWS, paper_displacement, view_fraction

#: The excerpt of TUM fr1/xyz beside the repository (../shared/data from its root), or the
#: folder named by DEPTHSERVO_TUM_DIR (as the real-data tests).
_BESIDE_REPO = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "tum_fr1_xyz"
DEFAULT_TUM_DIR = Path(os.environ.get("DEPTHSERVO_TUM_DIR", _BESIDE_REPO))


#: Points within this fraction of the nearest depth of a pixel are the surface it sees.
SURFACE_BAND = 0.03
#: Splat weight a pixel needs to have a value (about four points land on each pixel).
MIN_SPLAT_WEIGHT = 0.5


class CloudCheckParams(BaseModel):
    """Settings of the real-data check (see the module doc)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    path: str = Field(str(DEFAULT_TUM_DIR), description="TUM RGB-D folder")
    frames: tuple[int, ...] = Field((0, 12, 24, 36), description="frames used as desired views, in turn")
    width: int = Field(320, description="virtual camera width (the paper's 320x240)")
    height: int = Field(240, description="virtual camera height")
    noise: bool = Field(True, description="fresh Kinect-model noise on every rendering")
    min_range: float = Field(0.5, gt=0.0, description="nearest measured depth (m)")
    max_range: float = Field(4.0, gt=0.0, description="farthest measured depth (m)")
    preset: Literal["tuned", "paper"] = Field("tuned", description="law settings (as --law)")
    law: dict[str, Any] = Field(default_factory=dict, description="refinements of the preset's law settings")
    max_iterations: int = Field(600, gt=0, description="iteration budget")
    rate_hz: float = Field(30.0, gt=0.0, description="frame rate of the virtual camera (Hz)")
    start: DenseServoParams = Field(
        default_factory=lambda: DenseServoParams.model_validate({}),
        description="start range and success bounds (paper range)",
    )


@dataclass
class PointCloud:
    """Points (3, N) of one real frame in its camera frame c*, and the source intrinsics."""

    points: NDArray[np.float32]

    @classmethod
    def from_depth(cls, depth: NDArray[np.float32], intr: CameraIntrinsics, step: int = 1) -> PointCloud:
        """Back-projection of every ``step``-th pixel (rows and columns) of a depth map."""
        x, y = (g[::step, ::step] for g in intr.normalised_grid())
        depth = depth[::step, ::step]
        ok = np.isfinite(depth) & (depth > 0)
        z = depth[ok].astype(np.float64)
        pts = np.stack([x[ok] * z, y[ok] * z, z]).astype(np.float32)
        return cls(pts)

    def render(self, goal_T_camera: FloatArray, intr: CameraIntrinsics) -> NDArray[np.float32]:
        """Exact z-depth seen from c*_T_c (0 where no point lands).

        Each point is splatted bilinearly onto the four pixels around its projection, and a pixel
        averages the points of the nearest surface it receives (within SURFACE_BAND of its
        nearest point): the rendering then varies smoothly with sub-pixel motion, as a real
        camera's image does, instead of jumping when points cross pixel boundaries.
        """
        c_T_goal = transform_inverse(goal_T_camera).astype(np.float32)
        q = c_T_goal[:3, :3] @ self.points + c_T_goal[:3, 3:4]
        z = q[2]
        front = z > 1e-3
        q, z = q[:, front], z[front]
        uf = intr.fx * q[0] / z + intr.cx
        vf = intr.fy * q[1] / z + intr.cy
        w, h = intr.width, intr.height
        n = w * h
        u0, v0 = np.floor(uf).astype(np.int64), np.floor(vf).astype(np.int64)
        a, b = (uf - u0).astype(np.float32), (vf - v0).astype(np.float32)
        near = np.full(n, np.inf, dtype=np.float32)
        splats = []
        corners = ((0, 0, (1 - a) * (1 - b)), (1, 0, a * (1 - b)), (0, 1, (1 - a) * b), (1, 1, a * b))
        for du, dv, wt in corners:
            uu, vv = u0 + du, v0 + dv
            ok = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h) & (wt > 1e-3)
            idx = vv[ok] * w + uu[ok]
            np.minimum.at(near, idx, z[ok])
            splats.append((idx, z[ok], wt[ok]))
        total, weight = np.zeros(n), np.zeros(n)
        for idx, zz, wt in splats:
            surface = zz <= near[idx] * (1.0 + SURFACE_BAND)
            total += np.bincount(idx[surface], weights=(zz * wt)[surface], minlength=n)
            weight += np.bincount(idx[surface], weights=wt[surface], minlength=n)
        # a pixel needs the weight of about one full point to have a value (no smeared rims)
        depth = np.divide(total, weight, out=np.zeros(n), where=weight >= MIN_SPLAT_WEIGHT)
        return depth.astype(np.float32).reshape(intr.shape)


class VirtualCamera:
    """The sensor and actuator of the check: a camera flying in a point cloud with the commanded
    twist (camera frame), rendered and measured at every read."""

    def __init__(
        self, cloud: PointCloud, intr: CameraIntrinsics, clock: SimClock, noise: KinectNoise | None,
        rng: np.random.Generator, rate_hz: float, goal_T_camera: FloatArray,
    ) -> None:
        self.cloud, self.intrinsics, self.clock, self.noise, self.rng = cloud, intr, clock, noise, rng
        self.rate_hz = rate_hz
        self.goal_T_camera = np.asarray(goal_T_camera, dtype=np.float64).copy()
        self.limits = CartesianLimits()
        self._twist = np.zeros(6)
        self._t = clock.now()
        self._sequence = 0

    def _advance(self) -> None:
        now = self.clock.now()
        if now > self._t and np.any(self._twist):
            self.goal_T_camera = self.goal_T_camera @ se3_exp(self._twist, now - self._t)
        self._t = now

    def measure(self, goal_T_camera: FloatArray) -> NDArray[np.float32]:
        z = self.cloud.render(goal_T_camera, self.intrinsics)
        return self.noise.apply(z, self.rng) if self.noise is not None else z

    def read(self) -> DepthFrame:
        self._advance()
        self._sequence += 1
        depth = self.measure(self.goal_T_camera)
        return DepthFrame(depth, self.intrinsics, self.clock.now(), "virtual", self._sequence)

    def apply(self, out: LawOutput) -> FloatArray:
        self._advance()
        twist = out.twist if out.moving and out.twist is not None else Twist.zero(Frame.CAMERA)
        self._twist, _ = self.limits.scale_twist(np.asarray(twist.vector, dtype=np.float64))
        return self._twist.copy()

    def stop(self) -> None:
        self._advance()
        self._twist = np.zeros(6)


def _frame(params: CloudCheckParams, index: int) -> tuple[NDArray[np.float32], CameraIntrinsics]:
    seq = load_sequence(params.path)
    if not 0 <= index < len(seq.depth):
        raise ConfigError(
            params.path, "frames", f"frame {index} not in the sequence (0..{len(seq.depth) - 1})"
        )
    depth = read_depth_png(seq.depth_path(index))
    intr = seq.intrinsics or TUM_DEFAULT_INTRINSICS
    return depth, intr.scaled(depth.shape[1], depth.shape[0])


def run_cloud_start(params: CloudCheckParams, seed: int) -> dict[str, Any]:
    """One start of the check (seeded): the run's summary as a sweep row, plus its frame."""
    wall0 = time.perf_counter()
    frame_index = params.frames[seed % len(params.frames)]
    depth, src_intr = _frame(params, frame_index)
    target = src_intr.scaled(params.width, params.height)
    step = max(1, round(src_intr.width / (2 * params.width)))  # about 4 source points per pixel
    cloud = PointCloud.from_depth(depth, src_intr, step)
    model = KinectModel(min_range=params.min_range, max_range=params.max_range)
    rng = np.random.default_rng(seed)
    noise = KinectNoise(model, target) if params.noise else None
    clock = SimClock()
    cam = VirtualCamera(cloud, target, clock, noise, rng, params.rate_hz, np.eye(4))
    reference = DepthFrame(cam.measure(np.eye(4)), target, 0.0, "reference")
    exp = params.start.model_copy(update={"seed": seed, "start_range": "paper"})
    draw = np.random.default_rng(seed)
    for _ in range(MAX_DRAWS):
        goal_T_start = paper_displacement(draw, exp)
        seen = view_fraction(reference, goal_T_start, cloud.render(goal_T_start, target),
                             (params.min_range, params.max_range))
        if seen >= exp.min_view_fraction:
            break
    else:
        raise ConfigError(
            params.path, "start.min_view_fraction", "no start in the paper range keeps the view"
        )
    cam.goal_T_camera = goal_T_start
    spec = DenseDepthController.Params.model_validate(
        {"preset": params.preset, "law": params.law, "policy": {"max_iterations": params.max_iterations}}
    )
    loop = ServoLoop(DenseDepthLaw(spec.law), cam, cam, clock, spec.policy, 1.0 / params.rate_hz,
                     pose_error=lambda: cam.goal_T_camera)
    result = loop.run(reference)
    row = summarise(result, exp, time.perf_counter() - wall0, seen).summary()
    row.update(frame=frame_index, law=params.preset)
    return row


def tum_available(path: str | Path = DEFAULT_TUM_DIR) -> bool:
    return (Path(path) / "depth.txt").is_file()


