"""The built-in controller types (registered in :mod:`depthservo.controllers.catalog`).

Each spec turns a rig's devices into a :class:`~depthservo.controllers.controller.ServoTask`:

* ``dense_depth``: dense depth-map servoing (Teulière & Marchand, "Direct 3D servoing using dense
  depth maps", IROS 2012), camera on an arm;
* ``two_phase``: salient features (search mode when there are none), then dense servoing
  (Hojaij, "Direct visual servoing for grasping using depth maps", MASc thesis, University of
  Waterloo 2013), camera on an arm;
* ``pbvs_tracking``: sphere tracking with a time-of-flight camera on a pan-tilt ("Using a 3D
  time-of-flight range camera for visual tracking", PBVS, equations 4-8);
* ``ibvs_points``: IBVS on four marks with the depth measured per feature ("Guidance of robot arms
  using depth data from RGB-D camera", D-IBVS, equation 1).

Default law settings are the ones that work on the seed experiments out of the box; the papers'
own settings are one switch away where they differ (:func:`paper_dense_params`).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from depthservo.controllers.arm_search import BoundedScanPattern, WorkspaceSearchParams
from depthservo.controllers.controller import RetargetRequest, ServoTask
from depthservo.controllers.dense_depth import DenseDepthLaw, DenseDepthParams
from depthservo.controllers.dense_depth_pyramid import CoarseToFine
from depthservo.controllers.ibvs import IbvsLaw, IbvsReference
from depthservo.controllers.loop import ArmTwistActuator, CameraJointsSensor, CameraSensor, JointRateActuator
from depthservo.controllers.pbvs import JacobianPbvsLaw, PanTiltPbvsLaw, PbvsParams, PbvsReference
from depthservo.controllers.point_features import MarkDetector, MarkTracker, TrackedIbvsLaw
from depthservo.controllers.search import ScanPattern, SearchLaw, SearchParams
from depthservo.controllers.task import Gain, InteractionMode, StopPolicy
from depthservo.controllers.two_phase import TwoPhaseLaw, TwoPhaseParams
from depthservo.hal.errors import ConfigError, ProtocolError
from depthservo.hal.interfaces import Arm, DepthCamera, Device, PanTilt
from depthservo.hal.robot_models import pan_tilt_unit
from depthservo.hal.types import DepthFrame


def _depth_png_reference(path: Path, task: ServoTask) -> DepthFrame:
    """A reference depth map from a 16-bit PNG (TUM scale, 5000 per metre) at the camera's intrinsics."""
    from depthservo.hal.cameras.tum_format import read_depth_png

    camera = getattr(task.sensor, "camera", None)
    if not isinstance(camera, DepthCamera):
        raise ConfigError(str(path), "reference", "this controller's sensor has no depth camera")
    return DepthFrame(read_depth_png(path), camera.intrinsics, 0.0, "reference")


def _json_reference(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ConfigError(str(path), "reference", f"cannot read a JSON reference: {exc}") from None


def _frame_reference(request: RetargetRequest, what: str) -> DepthFrame:
    if not isinstance(request.frame, DepthFrame):
        raise ProtocolError("controller", f"retarget of {what} needs a depth frame (the desired map)")
    return request.frame


# -- dense depth ---------------------------------------------------------------------------------


def tuned_dense_params() -> DenseDepthParams:
    """The project's dense-law defaults, kept because the basin sweep (``depthservo sweep
    configs/viper650_kinect_dense.yaml``: the paper's start range, 320x240, Kinect noise) and the
    real-data check (``depthservo bench dense-cloud``) show that they help:

    - coarse-to-fine over three levels (320x240 -> 160x120 -> 80x60, controllers.dense_depth_pyramid):
      from the paper's whole range the one-level law slid along the table into wrong minima (55 % of
      20 starts at 160x120); with the pyramid 100 % (50 of 50 at 320x240);
    - interaction matrix at the mean map (Z + Z*)/2: a wider basin than the current map (the
      current map fell into a wrong minimum from some 10 cm / 15 deg starts);
    - the paper's lambda = 2.5 far from the goal, raised to 10 near it (adaptive gain from 10 at
      x = 0 to 2.5, slope 750 per m of RMS error) so that the weakly observed in-plane motions
      finish within the paper's ~300 iterations;
    - a 5 mm floor on the full-resolution Tukey scale (c sigma = 2.3 cm): a floor keeps the pixels
      of a converged, nearly noise-free map and, on a mostly planar scene, the small errors that
      carry the in-plane motions; 5 mm rather than the 2 cm of the one-level law because the
      coarse levels (floor 5 cm) now bring the map near the goal, and at 2 cm the lower part of
      an object removed for good (errors < 9.4 cm) kept a weight and biased the end pose by
      0.4-0.9 deg (17 false convergences in 20 occlusion runs at 160x120; none at 5 mm).
    """
    return DenseDepthParams(
        interaction=InteractionMode.MEAN,
        tukey_min_scale=0.005,
        gain=Gain(far=2.5, near=10.0, slope=750.0),
        coarse_to_fine=CoarseToFine.model_validate({"levels": 3}),
    )


def paper_dense_params() -> DenseDepthParams:
    """The paper's law as written (eq. 14): interaction at the current map, lambda = 2.5, plain
    Tukey (MAD scale with only a 1e-4 m floor), no slope test (depth jumps kept)."""
    return DenseDepthParams(
        interaction=InteractionMode.CURRENT,
        gain=Gain.constant(2.5),
        tukey_min_scale=1e-4,
        max_depth_slope=None,
    )


def dense_policy() -> StopPolicy:
    """Stop rule of dense servoing: converged needs the residual at the sensor's noise floor, the
    map kept by the robust estimator and a settled command; otherwise stalled / diverged /
    max_iterations.

    ``residual_floor`` 4 mm: at the goal the weighted RMS depth error is the noise of both maps
    after the 3x3 smoothing. The Kinect model (Nguyen, Izadi & Lovell, 3DIMPVT 2012; libfreenect
    disparity quantisation) gives per pixel sigma_z = 1.2 mm + 1.9 mm (z - 0.4 m)^2 and a
    quantisation step 3.07 mm z^2 (variance step^2 / 12): 2.1 mm at the table top (1.0 m), 3.6 mm
    on the floor (1.4 m); sqrt(2) for Z - Z*, 0.375 after the binomial filter: about 1.3 mm RMS
    over the tabletop view. Measured at the goal: 1.51-1.53 mm with the tuned law, 1.12 mm with the
    paper's (sim, 320x240 and 160x120); 1.0-2.4 mm and 0.7-1.5 mm on four real TUM fr1/xyz frames
    re-rendered with the model's noise (their background reaches 3 m). 4 mm is 2.5 x the
    tabletop floor; a scene beyond ~2 m (or another sensor) needs a higher floor
    (``controller.params.policy.residual_floor``).

    ``min_inlier_fraction`` 0.95: at the goal Tukey keeps 100 % of the usable pixels in the
    simulation (both laws; 99.1 % with the bear removed for good), >= 99.8 % (tuned) and
    96.5-99.5 % (paper's law, MAD scale) on the real frames, while a misalignment d of a depth
    edge of image length L leaves a band of L d pixels with decimetre errors: 5 % of the
    tabletop view for d = 2 cm. The paper's law settled 40 mm / 0.73 deg from the goal with a
    residual of 1.15 mm (its MAD scale hides the misalignment from the residual) but kept only
    87 % of the map: stalled, not converged (issue 12; the 0.8 before let it pass). In the
    paper-range sweep of the paper's law, 3 of 50 runs settled 34-58 mm away keeping 80-85 %.

    ``divergence_ratio`` 10 (not 4): far from the goal the robust residual is that of the pixels
    inside Tukey's window, and it rises while the map comes into the window on the way to the
    goal; one of 50 paper-range runs was cut as "diverged" at 4.7 x its best while converging.
    A camera flying off gives 40-100 x (and the valid fraction catches a scene leaving the view).

    ``angular_velocity_rad_s`` 3e-4 (mean over 15 steps; the default 1e-3): the rotation about
    the optical axis is the most weakly observed motion and converges last; at 1e-3 the quickest
    runs stopped with 0.10-0.14 deg left (p95 0.106 deg over 50 paper-range starts), at 3e-4
    p95 0.065 deg for 10 more iterations (median 140).
    """
    return StopPolicy(
        residual_floor=0.004,
        min_inlier_fraction=0.95,
        min_valid_fraction=0.05,
        divergence_ratio=10.0,
        angular_velocity_rad_s=3e-4,
        max_iterations=600,
    )


#: Named starting points of the dense law's settings (``controller.params.preset``, ``--law``).
DENSE_PRESETS: dict[str, Callable[[], DenseDepthParams]] = {
    "tuned": tuned_dense_params,
    "paper": paper_dense_params,
}


def refine_defaults(
    model: type[BaseModel], data: Any, presets: Mapping[str, Callable[[], BaseModel]] | None = None
) -> Any:
    """``controller.params`` where a partial mapping refines its field's default instead of
    replacing it: ``policy: {max_iterations: 300}`` keeps the rest of the controller's stop policy
    (its residual floor and inlier test), and ``law`` starts from the ``preset``'s settings when
    ``presets`` are given. Nested mappings merge the same way; any other value replaces."""
    if not isinstance(data, Mapping):
        return data
    out = dict(data)
    for name, info in model.model_fields.items():
        given = out.get(name)
        if isinstance(given, BaseModel):
            given = given.model_dump(exclude_unset=True)
        if name == "law" and presets is not None:
            make = presets.get(str(out.get("preset", "tuned")))
            default: Any = make() if make is not None else None
        else:
            default = info.default_factory() if info.default_factory is not None else None  # type: ignore[call-arg]
        refinable = given is None or isinstance(given, Mapping)
        if isinstance(default, BaseModel) and refinable and (given is not None or name == "law"):
            out[name] = _merged(default.model_dump(), given or {})
    return out


def _merged(base: Mapping[str, Any], given: Mapping[str, Any]) -> dict[str, Any]:
    """``given`` over ``base``; a nested mapping merges when its keys are base keys (else, e.g. a
    gain given as {a, b, c}, it replaces)."""
    out = dict(base)
    for key, value in given.items():
        old = out.get(key)
        nested = isinstance(old, Mapping) and isinstance(value, Mapping) and set(value) <= set(old)
        out[key] = _merged(old, value) if nested else value  # type: ignore[arg-type]
    return out


class DenseDepthController:
    """``dense_depth``: v = -lambda (D L_Z)^+ D (Z - Z*) (Teulière & Marchand 2012, eq. 14)."""

    roles: ClassVar[dict[str, str]] = {"camera": "depth_camera", "arm": "arm"}

    class Params(BaseModel):
        model_config = ConfigDict(extra="forbid")
        preset: Literal["tuned", "paper"] = Field(
            "tuned",
            description="law settings to start from: the project's tuned defaults (tuned_dense_params) or "
            "the paper's law as written (paper_dense_params); the keys of `law` refine it",
        )
        law: DenseDepthParams = Field(default_factory=tuned_dense_params)
        policy: StopPolicy = Field(default_factory=dense_policy)
        period_s: float | None = Field(None, gt=0.0, description="control period (default: the camera's)")

        @model_validator(mode="before")
        @classmethod
        def _refine(cls, data: Any) -> Any:
            return refine_defaults(cls, data, DENSE_PRESETS)

    def build(self, params: Params, devices: Mapping[str, Device]) -> ServoTask:
        camera, arm = _as(devices["camera"], DepthCamera), _as(devices["arm"], Arm)
        return ServoTask(
            DenseDepthLaw(params.law), CameraSensor(camera), ArmTwistActuator(arm), params.policy,
            params.period_s,
        )

    def decode_reference(self, request: RetargetRequest, task: ServoTask) -> Any:
        return _frame_reference(request, "dense_depth")

    def reference_from_file(self, path: Path, task: ServoTask) -> Any:
        return _depth_png_reference(path, task)

    def default_reference(self, task: ServoTask) -> Any:
        return None


# -- two-phase -----------------------------------------------------------------------------------


def tuned_two_phase_params() -> TwoPhaseParams:
    """Phase two with the tuned dense settings (:func:`tuned_dense_params`)."""
    return TwoPhaseParams(dense=tuned_dense_params())


def wam_search() -> WorkspaceSearchParams:
    """Search mode of the WAM + wrist pan-tilt (joints 0-3 the WAM, 4 pan, 5 tilt; thesis sec.
    3.1.5): the pan sweeps +-1.0 rad around where the target was lost, for three tilt levels
    (0, -+0.75 rad: one vertical field of view of the Kinect apart) at each of three levels of the
    WAM's base joint (0, -+0.35 rad), at 1 rad/s, within the bounds (the whole raster takes about
    30 s); 40 s of it at most. Rigs state their own (controller.params.search)."""
    return WorkspaceSearchParams(
        start_after_s=0.3,
        budget_s=40.0,
        pattern=BoundedScanPattern(
            joints=(4, 0, 5),
            span_rad=(1.0, 0.35, 0.75),
            levels=3,
            rate_rad_s=1.0,
            bounds_rad=((-2.5, 2.5), (-1.5, 1.5), (-1.9, 1.9)),
        ),
    )


def two_phase_policy() -> StopPolicy:
    """The dense stop rule (:func:`dense_policy`: phase one reports no residual, so only phase two
    can converge), with room for a search (up to the search budget) and phase one."""
    return dense_policy().model_copy(update={"max_iterations": 2400, "time_budget_s": 90.0})


class TwoPhaseController:
    """``two_phase``: salient features far from the goal (searching when there are none), dense
    depth servoing near it. The measurement carries the arm's joints for the search raster."""

    roles: ClassVar[dict[str, str]] = {"camera": "depth_camera", "arm": "arm"}
    registered_depth_roles: ClassVar[tuple[str, ...]] = ("camera",)  # features: depth at colour pixels

    class Params(BaseModel):
        """Partial mappings refine the defaults (:func:`refine_defaults`): ``law.dense`` starts from
        the tuned dense settings (a rig that sets only ``law.switch_threshold`` keeps the tuned
        phase two), ``policy: {max_iterations: N}`` keeps the rest of :func:`two_phase_policy`."""

        model_config = ConfigDict(extra="forbid")
        law: TwoPhaseParams = Field(default_factory=tuned_two_phase_params)
        search: WorkspaceSearchParams = Field(default_factory=wam_search, description="search mode")
        policy: StopPolicy = Field(default_factory=two_phase_policy)
        period_s: float | None = Field(None, gt=0.0, description="control period (default: the camera's)")

        @model_validator(mode="before")
        @classmethod
        def _refine(cls, data: Any) -> Any:
            return refine_defaults(cls, data)

    def build(self, params: Params, devices: Mapping[str, Device]) -> ServoTask:
        camera, arm = _as(devices["camera"], DepthCamera), _as(devices["arm"], Arm)
        return ServoTask(
            SearchLaw(TwoPhaseLaw(params.law), params.search), CameraJointsSensor(camera, arm),
            ArmTwistActuator(arm), params.policy, params.period_s,
        )

    def decode_reference(self, request: RetargetRequest, task: ServoTask) -> Any:
        return _frame_reference(request, "two_phase")

    def reference_from_file(self, path: Path, task: ServoTask) -> Any:
        raise ConfigError(
            str(path), "reference",
            "the two-phase controller needs a depth map with its colour image: send it with retarget",
        )

    def default_reference(self, task: ServoTask) -> Any:
        return None


# -- PBVS sphere tracking ------------------------------------------------------------------------


def pbvs_search() -> SearchParams:
    """Sphere lost: sweep the pan axis +-1 rad around where it was lost, tilt back to level."""
    return SearchParams(
        enabled=False,
        start_after_s=0.5,
        budget_s=30.0,
        pattern=ScanPattern(joints=(0,), span_rad=(1.0,), levels=1, rate_rad_s=0.5, home=None),
    )


def pbvs_policy() -> StopPolicy:
    """The paper's hold band is the law's (CONVERGED within 0.02 rad on both axes); the run stops
    once the sphere stayed in it for 0.5 s at 30 Hz (15 steps)."""
    return StopPolicy(
        max_iterations=100_000,
        time_budget_s=2.0,
        settle_steps=1,
        hold_converged_steps=15,
        stall_steps=60,
        lost_steps=60,
        joint_velocity_rad_s=1e-6,
    )


class PbvsTrackingController:
    """``pbvs_tracking``: keep a sphere on the optical axis with a pan-tilt (equations 4-8)."""

    roles: ClassVar[dict[str, str]] = {"camera": "depth_camera", "pan_tilt": "pan_tilt"}

    class Params(BaseModel):
        model_config = ConfigDict(extra="forbid")
        law: PbvsParams = Field(default_factory=PbvsParams, description="gains, hold band, detector")
        form: Literal["pan_tilt", "jacobian"] = Field(
            "pan_tilt", description="equations (5)-(8) ('pan_tilt') or the general equation (4) ('jacobian')"
        )
        rate_hz: float | None = Field(None, gt=0.0, description="control rate; default: the camera's rate")
        policy: StopPolicy = Field(default_factory=pbvs_policy)
        search: SearchParams = Field(default_factory=pbvs_search)

    def build(self, params: Params, devices: Mapping[str, Device]) -> ServoTask:
        camera, unit = _as(devices["camera"], DepthCamera), _as(devices["pan_tilt"], PanTilt)
        law: PanTiltPbvsLaw | JacobianPbvsLaw
        if params.form == "pan_tilt":
            law = PanTiltPbvsLaw(params.law)
        else:
            law = JacobianPbvsLaw(pan_tilt_unit(), params.law)
        wrapped = SearchLaw(law, params.search)
        period = 1.0 / params.rate_hz if params.rate_hz is not None else None
        return ServoTask(
            wrapped, CameraJointsSensor(camera, unit), JointRateActuator(unit), params.policy, period
        )

    def decode_reference(self, request: RetargetRequest, task: ServoTask) -> Any:
        data = request.json if isinstance(request.json, dict) else {}
        try:
            return PbvsReference(float(data.get("x", 0.0)), float(data.get("y", 0.0)))
        except (TypeError, ValueError) as exc:
            raise ProtocolError("controller", f"pbvs retarget wants {{x, y}} numbers: {exc}") from None

    def reference_from_file(self, path: Path, task: ServoTask) -> Any:
        return self.decode_reference(RetargetRequest(json=_json_reference(path)), task)

    def default_reference(self, task: ServoTask) -> Any:
        return PbvsReference()  # the sphere on the optical axis (equation 3)


# -- IBVS on points ------------------------------------------------------------------------------


def ibvs_policy() -> StopPolicy:
    """Done when the largest feature error is below 0.5 px (the residual floor) with the command
    settled: about the detector's sub-pixel noise on the simulated Kinect's colour image."""
    return StopPolicy(
        residual_floor=0.5,
        settle_steps=3,
        linear_velocity_m_s=2e-3,
        angular_velocity_rad_s=5e-3,
        max_iterations=800,
        time_budget_s=60.0,
        lost_steps=20,
    )


class IbvsPointsController:
    """``ibvs_points``: v_c = -lambda L^+ (s - s*) on four tracked marks (D-IBVS, equation 1)."""

    roles: ClassVar[dict[str, str]] = {"camera": "depth_camera", "arm": "arm"}
    registered_depth_roles: ClassVar[tuple[str, ...]] = ("camera",)  # marks: depth at colour pixels

    class Params(BaseModel):
        model_config = ConfigDict(extra="forbid")
        law: IbvsLaw.Params = Field(default_factory=IbvsLaw.Params)
        detector: MarkDetector.Params = Field(default_factory=MarkDetector.Params)
        gate_px: float | None = Field(None, gt=0.0, description="largest mark motion between frames (px)")
        policy: StopPolicy = Field(default_factory=ibvs_policy)
        period_s: float = Field(
            0.05, gt=0.0, le=1.0,
            description="control period (s): below the arm's watchdog and the UDP bridge's 0.1 s command "
            "timeout (the paper's loop took ~110 ms an iteration, mostly image processing)",
        )

    def build(self, params: Params, devices: Mapping[str, Device]) -> ServoTask:
        camera, arm = _as(devices["camera"], DepthCamera), _as(devices["arm"], Arm)
        tracker = MarkTracker(detector=MarkDetector(params.detector), gate_px=params.gate_px)
        law = TrackedIbvsLaw(IbvsLaw(params.law), tracker)
        return ServoTask(law, CameraSensor(camera), ArmTwistActuator(arm), params.policy, params.period_s)

    def decode_reference(self, request: RetargetRequest, task: ServoTask) -> Any:
        data = request.json if isinstance(request.json, dict) else None
        camera = task.sensor.camera if isinstance(task.sensor, CameraSensor) else None
        if data is None or camera is None:
            raise ProtocolError("controller", "ibvs retarget wants {pixels: [[u, v], ...], depths: [...]}")
        try:
            ref = IbvsReference(
                np.asarray(data["pixels"], dtype=float), np.asarray(data["depths"], dtype=float),
                camera.intrinsics,
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ProtocolError("controller", f"bad ibvs reference: {exc}") from None
        if isinstance(task.law, TrackedIbvsLaw):
            task.law.tracker.reset(template=ref.pixels)
        return ref

    def reference_from_file(self, path: Path, task: ServoTask) -> Any:
        return self.decode_reference(RetargetRequest(json=_json_reference(path)), task)

    def default_reference(self, task: ServoTask) -> Any:
        return None


def _as(device: Device, kind: type[Any]) -> Any:
    if not isinstance(device, kind):
        raise ConfigError("<rig>", "controller.devices", f"{device.name} is not a {kind.__name__}")
    return device
