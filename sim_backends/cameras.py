"""Simulated depth cameras: a Kinect v1 and a SwissRanger-like time-of-flight camera.

A camera renders the pybullet world (with the world's renderer: the raster z-buffer by default,
or pybullet's TinyRenderer, ``simulation.renderer``) from

    world_T_c = world_T_mount(parent) parent_T_c

where the parent is the device named by the rig's ``mount.parent`` (an arm: its flange, so
world_T_c = world_T_base base_T_flange(q) e_T_c; a pan-tilt: its camera frame; a wheeled base:
its body frame) and parent_T_c the mount transform (camera convention: x right, y down, z along
the optical axis). A camera mounted on ``world`` stays at its transform; a camera without a
mount stands at the scene's ``desired`` view (or at the origin). The carrying robot's own bodies
are not drawn into its camera (``see_mount: true`` draws them).

Rendering is exact geometry (projection built from the intrinsics, metric z-depth, see
:mod:`depthservo.sim_backends.world`); the sensor models of :mod:`depthservo.sim_backends.sensor_models`
turn it into
measurements (``noise: false`` keeps the exact geometry).

Frames: frame k exists at t0 + k / rate (t0 = activation time). ``read()`` returns the newest
frame; it is rendered when first asked for (the world as it is at that moment: in lockstep a loop
that reads once per frame period sees each frame exactly at its time) and then returned again until
the next frame is due. ``sequence`` is k, ``timestamp`` the render time.
"""

from __future__ import annotations

import logging
import math
from abc import abstractmethod
from dataclasses import fields as dataclass_fields
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

from depthservo.hal.cameras.registration import register_depth
from depthservo.hal.errors import LifecycleError
from depthservo.hal.interfaces import DepthCamera, GroundTruth
from depthservo.hal.rig import DeviceContext
from depthservo.hal.types import CameraIntrinsics, DepthFrame, FloatArray, Pose
from depthservo.sim_backends.common import SimDevice, SimMount, as_pose, mount_parent
from depthservo.sim_backends.sensor_models import (
    TUM_DISPARITY_NOISE,
    TUM_LEVEL_OFFSET,
    TUM_LEVEL_STEP,
    KinectModel,
    KinectNoise,
    ToFModel,
    ToFNoise,
)
from depthservo.sim_backends.world import RenderResult, RenderSpec, SimWorld, world_for

log = logging.getLogger(__name__)

KINECT_INTRINSICS_640 = CameraIntrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)
TOF_INTRINSICS = CameraIntrinsics(250.3, 250.3, 89.2, 70.0, 176, 144)


class SimCamera(SimDevice, DepthCamera, GroundTruth):
    """Shared machinery of the simulated cameras: pose, frame timing, rendering.

    A model's ``Params`` give ``intrinsics()``, ``model()`` (its sensor model), the rendering
    planes, ``noise``, ``see_mount`` and ``seed_offset``; ``Noise(model, intrinsics)`` turns a
    rendering into measurements.
    """

    Params: ClassVar[type[BaseModel]]
    Noise: ClassVar[Any]

    def __init__(
        self,
        name: str,
        world: SimWorld,
        params: Any = None,
        parent: SimMount | None = None,
        parent_T_camera: ArrayLike | None = None,
    ) -> None:
        super().__init__(name, world.clock)
        self.world = world
        self.params = pr = params if params is not None else self.Params.model_validate({})
        self.spec = RenderSpec(pr.intrinsics(), pr.near_plane, pr.far_plane)
        self.model = pr.model()
        self.noise_model = self.Noise(self.model, self.spec.intrinsics)
        self.noise: bool = pr.noise
        self._rate = self._frame_rate()
        self.parent = parent
        self.parent_T_camera = as_pose(parent_T_camera)
        self.see_mount: bool = pr.see_mount
        self.rng = world.rng(pr.seed_offset if pr.seed_offset is not None else f"camera:{name}")
        self._t0: float | None = None
        self._last_frame: DepthFrame | None = None
        self._last_k = -1
        self.last_render: RenderResult | None = None

    # -- hal ---------------------------------------------------------------------------------
    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self.spec.intrinsics

    @property
    def rate_hz(self) -> float:
        return self._rate

    @classmethod
    def build(cls, name: str, params: BaseModel, context: DeviceContext) -> SimCamera:
        world = world_for(context)
        parent, transform = _resolve_pose(context, name, world)
        return cls(name, world, params, parent=parent, parent_T_camera=transform)

    def _activate(self) -> None:
        self._t0 = self.clock.now()
        self._last_frame = None
        self._last_k = -1

    def _read_frame(self, timeout: float | None) -> DepthFrame:
        self.world.catch_up()
        now = self.clock.now()
        t0 = self._t0 if self._t0 is not None else now
        k = math.floor((now - t0) * self._rate + 1e-6)
        if self._last_frame is not None and k <= self._last_k:
            return self._last_frame
        frame = self.capture(sequence=max(k, 0))
        self._last_frame = frame
        self._last_k = k
        return frame

    def capture(self, sequence: int = 0) -> DepthFrame:
        """Render and measure now, whatever the frame timing (also usable when not active)."""
        render = self.render_truth()
        self.last_render = render
        depth, amplitude, color = self._measure(render)
        return DepthFrame(
            depth=depth,
            intrinsics=self.spec.intrinsics,
            timestamp=float(self.world.time),
            frame_id=self.name,
            sequence=sequence,
            amplitude=amplitude,
            color=color,
        )

    # -- geometry ------------------------------------------------------------------------------
    def world_T_camera(self) -> FloatArray:
        if self.parent is None:
            return self.parent_T_camera.copy()
        return self.parent.world_T_mount() @ self.parent_T_camera

    def true_pose(self) -> Pose:
        """world_T_camera (camera convention x right, y down, z forward)."""
        return Pose(self.world_T_camera(), "world", self.name)

    def place(self, world_T_camera: ArrayLike) -> None:
        """Sim-only: put a world-mounted camera at a pose (for tests and demos)."""
        if self.parent is not None:
            raise LifecycleError(self.name, "place(): the camera rides on a device; move that device instead")
        self.parent_T_camera = Pose(
            np.asarray(world_T_camera, dtype=np.float64), "world", self.name
        ).matrix.copy()

    def hidden_bodies(self) -> list[int]:
        if self.see_mount or self.parent is None:
            return []
        return list(self.parent.sim_bodies())

    def render_truth(self, segmentation: bool | None = None) -> RenderResult:
        """Exact rendering (z-depth, colour) from the current pose."""
        seg = self._needs_segmentation() if segmentation is None else segmentation
        pose, hidden = self.world_T_camera(), self.hidden_bodies()
        return self.world.render(self.spec, pose, hidden, segmentation=seg, color=self._needs_color())

    # -- per-model hooks -------------------------------------------------------------------------
    @abstractmethod
    def _frame_rate(self) -> float:
        """Frames per second of this model with its parameters."""

    def _needs_segmentation(self) -> bool:
        return False

    def _needs_color(self) -> bool:
        """Whether the model measures colour (the raster renderer skips shading otherwise)."""
        return True

    @abstractmethod
    def _measure(
        self, render: RenderResult
    ) -> tuple[NDArray[np.float32], NDArray[np.float32] | None, NDArray[np.uint8] | None]:
        """(depth, amplitude or None, colour or None) measured from an exact rendering."""


def _resolve_pose(ctx: DeviceContext, name: str, world: SimWorld) -> tuple[SimMount | None, FloatArray]:
    parent, transform = mount_parent(ctx, name)
    if transform is None:
        view = world.scene.views.get("desired")
        return None, (np.array(view) if view is not None else np.eye(4))
    return parent, transform


# ------------------------------------------------------------------------------------------------
# Kinect v1
# ------------------------------------------------------------------------------------------------


class KinectParams(BaseModel):
    """Parameters of the simulated Kinect v1, each with its source.

    "TUM" marks a value measured on the real Kinect frames of TUM fr1/xyz with
    :mod:`depthservo.tools.sensor_stats` and fitted with ``depthservo calibrate-noise`` (the
    defaults reproduce those frames' statistics: docs/sensor_realism.md); ``depthservo
    calibrate-noise RECORDING --out DIR`` writes the same fields for another camera.
    """

    model_config = ConfigDict(extra="forbid")

    width: int = Field(320, description="image width: 640, 320 (the seed's 320x240), 160 or 80")
    height: int = Field(240, description="image height: 480, 240, 120 or 60")
    noise: bool = Field(True, description="sensor model on; false = exact geometry inside the range")
    rate_hz: float = Field(30.0, gt=0.0, le=60.0, description="frame rate (Hz)")
    fx: float = Field(525.0, gt=0, description="focal length at 640x480 (px)")
    fy: float = Field(525.0, gt=0, description="focal length at 640x480 (px)")
    cx: float = Field(319.5, description="principal point at 640x480 (px)")
    cy: float = Field(239.5, description="principal point at 640x480 (px)")
    min_range: float = Field(
        0.5,
        gt=0,
        description="no measurement closer (m): 0.5 m (Khoshelham & Elberink 2012; TUM: nearest 0.57 m)",
    )
    max_range: float = Field(4.0, gt=0, description="no measurement farther (m) (TUM: 99.99 % below 3.6 m)")
    disparity_noise: tuple[tuple[float, float], ...] = Field(
        TUM_DISPARITY_NOISE,
        description="(depth m, sigma 1/m) knots of the inverse-depth noise before quantisation (TUM fit)",
    )
    noise_corr_px: tuple[float, float] = Field(
        (1.28, 0.86),
        description="Gaussian correlation length of the noise along rows, columns (px at 640) (TUM fit)",
    )
    axial_angle_coeff: float = Field(
        0.0001, ge=0, description="grazing term c/sqrt(z) th^2/(pi/2-th)^2 (m) (Nguyen, Izadi & Lovell 2012)"
    )
    lateral_px: float = Field(
        0.8, ge=0, description="edge-position jitter (px at 640) (Nguyen, Izadi & Lovell 2012)"
    )
    lateral_angle_coeff: float = Field(0.035, ge=0, description="its grazing term (px) (same paper)")
    quantise: bool = Field(True, description="inverse-depth quantisation to evenly spaced levels")
    disparity_step: float = Field(
        TUM_LEVEL_STEP,
        gt=0,
        description="level step in 1/z (1/m) (TUM: 2.881e-3; libfreenect's fit: 3.0711e-3)",
    )
    level_offset: float = Field(TUM_LEVEL_OFFSET, description="1/z of one level (1/m) (TUM)")
    depth_unit_m: float = Field(
        0.0, ge=0, description="output rounding (m): 0 for libfreenect's 11-bit stream; OpenNI: 0.001 (TUM)"
    )
    projector_offset_m: float = Field(
        0.075, description="IR projector x in the depth-camera frame (m); 0: no shadows (OpenKinect: 7.5 cm)"
    )
    registration_baseline_m: float = Field(
        0.0,
        description="depth registered by the device to a colour camera this far towards the projector (m): "
        "0 for the raw IR-camera view (libfreenect); OpenNI registration: 0.025 (TUM fit)",
    )
    hole_fill_px: float = Field(
        3.0, ge=0, description="geometric holes this narrow are filled (px at 640) (TUM fit)"
    )
    invalid_border_px: tuple[int, int, int, int] = Field(
        (0, 0, 0, 0),
        description="no measurement in these margins (left, right, top, bottom; px at 640): "
        "registered images lose the part of the colour view the depth camera misses (TUM: 8, 40, 34, 2)",
    )
    max_incidence_deg: float = Field(78.0, gt=0, lt=90, description="no measurement at more grazing angles")
    min_reflectivity: float = Field(0.05, ge=0, le=1, description="no measurement on darker surfaces")
    edge_jump_w: float = Field(0.02, gt=0, description="inverse-depth jump (1/m) that makes a depth edge")
    edge_dropout: float = Field(0.3, ge=0, le=1, description="probability an edge pixel is lost (TUM fit)")
    edge_dropout_px: float = Field(
        3.0,
        ge=0,
        description="correlation length of those losses along the edge (px at 640) (TUM: few isolated holes)",
    )
    mixed_pixels: float = Field(
        0.05, ge=0, le=1, description="probability an edge pixel reads a depth between the surfaces (TUM fit)"
    )
    hole_rate: float = Field(6.5, ge=0, description="isolated one-pixel holes per 640x480 frame (TUM fit)")
    surface_dropout: float = Field(
        0.0,
        ge=0,
        lt=1,
        description="fraction of every surface lost in blotches (TUM: none beyond the rims of holes)",
    )
    dropout_blob_px: float = Field(4.0, ge=0, description="correlation length of the blotches (px at 640)")
    dark_reflectivity: float = Field(
        0.12,
        ge=0,
        le=1,
        description="darker surfaces lose patches, all of it at min_reflectivity (a documented default: "
        "black screens lose most, the scenes' black ink none)",
    )
    near_plane: float = Field(0.1, gt=0, description="rendering near plane (m)")
    far_plane: float = Field(10.0, gt=0, description="rendering far plane (m)")
    see_mount: bool = Field(False, description="draw the carrying robot into the image")
    seed_offset: int | None = Field(None, description="noise seed offset (default: from the device name)")
    depth_baseline_m: float = Field(
        0.0, ge=-0.2, le=0.2,
        description="x of the depth (IR) camera in the colour camera frame (m; a Kinect v1: ~0.025); "
        "0: depth seen from the colour camera",
    )
    registered: bool = Field(
        True, description="with a baseline: re-project depth onto the colour pixels (as libfreenect's "
        "registered mode); false: raw depth from the IR camera's viewpoint (unregistered)",
    )

    @model_validator(mode="after")
    def _check(self) -> KinectParams:
        if (self.width, self.height) not in ((640, 480), (320, 240), (160, 120), (80, 60)):
            raise ValueError(f"resolution {self.width}x{self.height}: use 640x480, 320x240, 160x120 or 80x60")
        if not self.min_range < self.max_range:
            raise ValueError("min_range must be below max_range")
        if not (self.near_plane < self.min_range and self.far_plane > self.max_range):
            raise ValueError("need near_plane < min_range and far_plane > max_range")
        knots = self.disparity_noise
        if not knots or any(z <= 0 or s < 0 for z, s in knots) or list(knots) != sorted(knots):
            raise ValueError(
                "disparity_noise: (depth, sigma) knots with depth > 0 in increasing order, sigma >= 0"
            )
        return self

    def model(self) -> KinectModel:
        names = [f.name for f in dataclass_fields(KinectModel) if f.name in type(self).model_fields]
        return KinectModel(**{n: getattr(self, n) for n in names})

    def intrinsics(self) -> CameraIntrinsics:
        full = CameraIntrinsics(self.fx, self.fy, self.cx, self.cy, 640, 480)
        return full if self.width == 640 else full.scaled(self.width, self.height)


class SimKinect(SimCamera):
    """Simulated Kinect v1: depth (structured-light model) and a colour image, 30 Hz.

    Depth and colour are seen from one viewpoint by default (registered); ``depth_baseline_m``
    puts the IR camera beside the colour camera, as on the device, and ``registered`` chooses
    between libfreenect-like registered depth and raw (unregistered) depth.
    """

    Params: ClassVar[type[BaseModel]] = KinectParams
    Noise = KinectNoise

    def _frame_rate(self) -> float:
        return float(self.params.rate_hz)

    def _needs_segmentation(self) -> bool:
        dark = max(self.model.min_reflectivity, self.model.dark_reflectivity)
        return self.noise and dark > 0 and self.world.scene.has_dark_bodies(dark)

    @property
    def registered_depth(self) -> bool:
        return self.params.depth_baseline_m == 0.0 or self.params.registered

    def color_T_depth(self) -> FloatArray:
        """Pose of the depth (IR) camera in the colour camera frame (``depth_baseline_m`` along x)."""
        out = np.eye(4)
        out[0, 3] = self.params.depth_baseline_m
        return out

    def capture(self, sequence: int = 0) -> DepthFrame:
        """With a depth/colour baseline: colour from the colour camera, depth measured from the IR
        camera and (``registered``) re-projected onto the colour pixels."""
        if self.params.depth_baseline_m == 0.0:
            return super().capture(sequence)
        color = self.render_truth(segmentation=False)
        self.last_render = color
        c_T_d = self.color_T_depth()
        ir_pose = self.world_T_camera() @ c_T_d
        seg = self._needs_segmentation()
        ir = self.world.render(self.spec, ir_pose, self.hidden_bodies(), segmentation=seg)
        depth, _, _ = self._measure(ir)
        k = self.spec.intrinsics
        if self.params.registered:
            depth = register_depth(depth, k, k, c_T_d)
        return DepthFrame(
            depth=depth, intrinsics=k, timestamp=float(self.world.time), frame_id=self.name,
            sequence=sequence, color=color.rgb,
        )

    def _measure(self, render: RenderResult) -> tuple[NDArray[np.float32], None, NDArray[np.uint8]]:
        if not self.noise:
            return self.noise_model.exact(render.z), None, render.rgb
        refl = None
        if render.segmentation is not None:
            refl = self.world.scene.reflectivity_image(render.segmentation)
        return self.noise_model.apply(render.z, self.rng, refl), None, render.rgb


# ------------------------------------------------------------------------------------------------
# Time of flight
# ------------------------------------------------------------------------------------------------


class ToFParams(BaseModel):
    """Parameters of the simulated time-of-flight camera (SwissRanger SR-3000/4000-like)."""

    model_config = ConfigDict(extra="forbid")

    noise: bool = Field(True, description="sensor model on; false = exact (wrapped) distances")
    fx: float = Field(250.3, gt=0, description="focal length (px), published calibration")
    fy: float = Field(250.3, gt=0, description="focal length (px)")
    cx: float = Field(89.2, description="principal point (px), published calibration (grid centre 87.5)")
    cy: float = Field(70.0, description="principal point (px), published calibration (grid centre 71.5)")
    modulation_hz: float = Field(20e6, gt=0, description="modulation frequency: unambiguous range c/(2f)")
    integration_time_s: float = Field(
        0.008, gt=0, le=0.2, description="integration time (s): longer = less noise"
    )
    readout_s: float = Field(
        0.025, ge=0, description="readout time (s): frame period = readout + integration"
    )
    sigma_ref_m: float = Field(
        0.002, ge=0, description="distance noise at amplitude 1 and 8 ms integration (m)"
    )
    min_amplitude: float = Field(0.004, ge=0, description="no measurement below this normalised amplitude")
    amplitude_gain: float = Field(1000.0, gt=0, description="amplitude image units at a = 1, 8 ms")
    flying_pixels: bool = Field(True, description="mixed pixels at depth edges")
    flying_jump_m: float = Field(0.05, gt=0, description="depth jump (m) that makes an edge pixel mixed")
    wiggling_amplitude_m: float = Field(
        0.01,
        description="periodic distance error a sin(2 pi r / (c/8f) + phi) (m) (Lindner & Kolb 2006; default)",
    )
    wiggling_phase_rad: float = Field(0.0, description="its phase phi (rad)")
    multipath: bool = Field(False, description="one-bounce multipath near concave corners (Fuchs, ICPR 2010)")
    multipath_patch_px: int = Field(12, ge=2, description="patch size of the multipath model (px)")
    near_plane: float = Field(0.1, gt=0, description="rendering near plane (m)")
    far_plane: float = Field(30.0, gt=0, description="rendering far plane (m): beyond it nothing is seen")
    see_mount: bool = Field(False, description="draw the carrying robot into the image")
    seed_offset: int | None = Field(None, description="noise seed offset (default: from the device name)")

    def model(self) -> ToFModel:
        return ToFModel(
            modulation_hz=self.modulation_hz,
            integration_time_s=self.integration_time_s,
            readout_s=self.readout_s,
            sigma_ref_m=self.sigma_ref_m,
            min_amplitude=self.min_amplitude,
            amplitude_gain=self.amplitude_gain,
            flying_pixels=self.flying_pixels,
            flying_jump_m=self.flying_jump_m,
            wiggling_amplitude_m=self.wiggling_amplitude_m,
            wiggling_phase_rad=self.wiggling_phase_rad,
            multipath=self.multipath,
            multipath_patch_px=self.multipath_patch_px,
        )

    def intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics(self.fx, self.fy, self.cx, self.cy, 176, 144)


class SimToF(SimCamera):
    """Simulated time-of-flight camera: 176x144 distance and amplitude images from one chip."""

    Params: ClassVar[type[BaseModel]] = ToFParams
    Noise = ToFNoise

    def _frame_rate(self) -> float:
        return 1.0 / float(self.model.frame_period)

    def _needs_segmentation(self) -> bool:
        return True

    def _needs_color(self) -> bool:
        return False

    def _measure(self, render: RenderResult) -> tuple[NDArray[np.float32], NDArray[np.float32], None]:
        if render.segmentation is None:  # rendered by render_truth(segmentation=False)
            render = self.render_truth(segmentation=True)
        refl = self.world.scene.reflectivity_image(render.segmentation)  # type: ignore[arg-type]
        z, amp = self.noise_model.measure(render.z, refl, self.rng, noise=self.noise)
        return z, amp, None
