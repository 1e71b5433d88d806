"""Position-based visual servoing of a sphere with a ToF camera (seed 002, section 4.2).

The tracking error is the sphere centre's offset from the optical axis (equation 3):

    E = P_b - P_0 = [X_b, Y_b, 0]^T,        P_0 = [0, 0, Z_0]^T

Pan-tilt form (:class:`PanTiltPbvsLaw`, equations 5-8), with phi = pan and theta = tilt:

    delta_phi   = atan(X_b / Z_b)          (5)
    delta_theta = atan(Y_b / Z_b)          (6)
    phi_dot     = -k_phi   delta_phi       (7)
    theta_dot   = -k_theta delta_theta     (8)

Sign check against :func:`depthservo.hal.robot_models.pan_tilt_unit` (camera x right, y down, z forward):
positive pan turns the view LEFT, i.e. it rotates the camera about its -y axis, so a point on
the right (X > 0) moves further right; to centre it the pan must turn right: phi_dot < 0 for
X > 0, which is equation (7) as written. Positive tilt turns the view UP (about camera +x), so a
point below the axis (Y > 0) moves further down; to centre it the tilt must turn down:
theta_dot < 0 for Y > 0, equation (8) as written. The paper's conventions therefore map onto the
unit's joints without a sign change.

General form (:class:`JacobianPbvsLaw`, equation 4) for any mount:

    q_dot = -K J^-1 (TCP_T_C) E                                          (4)

implemented with the Jacobian of the error itself: a point P fixed in the world, seen from a
camera moving with the twist (v_c, w_c) (camera frame), moves as dP/dt = -v_c + [P]x w_c; the
camera twist is cV_f J_f(q) q_dot (J_f the DH chain's flange Jacobian, cV_f the twist matrix of
the hand-eye transform flange_T_camera). With S selecting (X, Y),

    J_E = S [-I  [P]x] cV_f J_f(q)            (2 x n)
    q_dot = -K J_E^# E                         (J_E^# damped pseudo-inverse; = J_E^-1 for 2 joints)

On the pan-tilt unit at q = 0, J_E = Z diag(1, 1) (plus the small lever of the camera offset), so
equation (4) reduces to equations (7)-(8) to first order in X/Z, Y/Z.

Hold band: "servoing is stopped when the error goes below 20 mm, which corresponds to delta_phi
and delta_theta decreasing below the threshold angle of about 0.02 radians": when both angular
errors are within ``hold_band_rad`` the law commands zero rates with status CONVERGED.

Latency compensation (an addition, ``latency_compensation``; it needs a
:class:`~depthservo.controllers.base.CameraJointsView` measurement, i.e. the joints read before and
after the frame): the sphere measured in a frame taken at joints q_f is moved into the camera at the
current joints q, P' = c(q)_T_c(q_f) P, so the acquisition and detection time does not delay the loop.

Both laws are pure: ``step(measurement, reference) -> LawOutput`` with the measurement a
:class:`~depthservo.controllers.base.CameraJointsView` (frame and joints), a bare depth frame or a
:class:`SphereDetection` (``joint_velocity`` = rates of the mount's joints; for the pan-tilt
(pan_rate, tilt_rate)). No sphere -> ``NO_FEATURES`` and zero rates; a search motion is a wrapper
around the law (:class:`~depthservo.controllers.search.SearchLaw`). The residual the stop policy
reads is the angular offset hypot(delta_phi, delta_theta) in rad.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from pydantic import BaseModel, ConfigDict, Field

from depthservo.controllers.base import CameraJointsView, LawOutput, StepStatus
from depthservo.controllers.sphere_detection import SphereDetection, SphereDetector, SphereDetectorParams
from depthservo.hal.kinematics import DHChain, damped_pinv, skew, twist_matrix
from depthservo.hal.robot_models import pan_tilt_unit
from depthservo.hal.types import DepthFrame, FloatArray

#: The paper's hold band: 20 mm, "about 0.02 radians".
PAPER_HOLD_BAND_RAD = 0.02


class PbvsParams(BaseModel):
    """Gains and hold band of the PBVS laws."""

    model_config = ConfigDict(extra="forbid")

    k_pan: float = Field(7.0, gt=0.0, description="k_phi of equation (7), 1/s (the paper gives none)")
    k_tilt: float = Field(7.0, gt=0.0, description="k_theta of equation (8), 1/s")
    hold_band_rad: float = Field(
        PAPER_HOLD_BAND_RAD, ge=0.0, description="both |delta| below this -> zero rates (CONVERGED)"
    )
    detector: SphereDetectorParams = Field(
        default_factory=SphereDetectorParams, description="sphere detector settings"
    )
    latency_compensation: bool = Field(
        True, description="move the detection into the camera at the joints read after the frame"
    )


@dataclass(frozen=True)
class PbvsReference:
    """Where the sphere should be seen: normalised image coordinates (0, 0 = on the optical axis)."""

    x: float = 0.0
    y: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.x) and math.isfinite(self.y)):
            raise ValueError(f"PbvsReference must be finite, got ({self.x}, {self.y})")


Measurement = CameraJointsView | DepthFrame | SphereDetection | None


def angular_errors(position: ArrayLike, reference: PbvsReference | None = None) -> tuple[float, float]:
    """(delta_phi, delta_theta) = (atan(X/Z), atan(Y/Z)) minus the reference's, equations (5)-(6)."""
    x, y, z = (float(c) for c in np.asarray(position, dtype=np.float64))
    ref = reference or PbvsReference()
    return math.atan2(x, z) - math.atan(ref.x), math.atan2(y, z) - math.atan(ref.y)


def _detection_info(det: SphereDetection, d_phi: float, d_theta: float) -> dict[str, float | str]:
    x, y, z = det.position
    return {
        "u": det.u, "v": det.v, "radius_px": det.radius_px, "X": float(x), "Y": float(y), "Z": float(z),
        "delta_pan": d_phi, "delta_tilt": d_theta, "method": det.method, "coverage": det.coverage,
    }


def _output(status: StepStatus, qd: FloatArray, err: float, info: dict[str, float | str]) -> LawOutput:
    return LawOutput(
        status, joint_velocity=qd, error_norm=err, info=dict(info), residual=err, inlier_fraction=1.0,
        valid_fraction=1.0,
    )


class _SphereLaw:
    """Shared: detection of the sphere, the checks on the measurement, latency compensation."""

    dof: int
    chain: DHChain
    f_T_c: FloatArray

    def __init__(self, params: PbvsParams | None = None, detector: SphereDetector | None = None) -> None:
        self.params = params or PbvsParams()
        self.detector = detector or SphereDetector(self.params.detector)

    def camera_pose(self, q: ArrayLike) -> FloatArray:
        """base_T_camera at joint positions q (forward kinematics and hand-eye transform)."""
        return self.chain.forward(q) @ self.f_T_c

    def compensate(self, position: ArrayLike, q_frame: ArrayLike, q_now: ArrayLike) -> FloatArray:
        """The sphere seen at joints q_frame, expressed in the camera at q_now: c(q)_T_c(q_f) P.

        Latency compensation (not in the paper): a frame shows the sphere where it was when the
        frame was taken; moving the measurement into the current camera frame with the joint
        positions removes the acquisition and detection delay from the loop (exact for a static
        sphere; a moving one is seen as it was at the frame time).
        """
        c_T_b = np.linalg.inv(self.camera_pose(q_now))
        c_T_cf = c_T_b @ self.camera_pose(q_frame)
        return c_T_cf[:3, :3] @ np.asarray(position, dtype=np.float64) + c_T_cf[:3, 3]

    def _joints(self, q: ArrayLike | None) -> FloatArray | LawOutput | None:
        if q is None:
            return None
        arr = np.asarray(q, dtype=np.float64)
        if arr.shape != (self.dof,) or not np.all(np.isfinite(arr)):
            return LawOutput(StepStatus.NON_FINITE_INPUT, joint_velocity=np.zeros(self.dof),
                             info={"reason": f"joint positions must be {self.dof} finite numbers"})
        return arr

    def _position(
        self, det: SphereDetection, q_now: ArrayLike | None, q_frame: ArrayLike | None
    ) -> FloatArray | LawOutput:
        """The sphere centre for the law: compensated when both joint vectors are given."""
        qn, qf = self._joints(q_now), self._joints(q_frame)
        for q in (qn, qf):
            if isinstance(q, LawOutput):
                return q
        if qn is None or qf is None:
            return np.asarray(det.position, dtype=np.float64)
        p = self.compensate(det.position, qf, qn)
        if p[2] <= 0:
            return LawOutput(StepStatus.FEATURE_LOST, joint_velocity=np.zeros(self.dof),
                             info={"reason": "the sphere is behind the camera after compensation"})
        return p

    def _unpack(
        self, measurement: Measurement
    ) -> tuple[DepthFrame | SphereDetection | None, FloatArray | None, FloatArray | None]:
        """(what to detect in, joints now, joints at the frame if compensating) of a measurement."""
        if isinstance(measurement, CameraJointsView):
            q_frame = measurement.q_frame if self.params.latency_compensation else None
            return measurement.frame, measurement.q, q_frame
        return measurement, None, None

    def _measure(
        self, measurement: DepthFrame | SphereDetection | None, dof: int
    ) -> SphereDetection | LawOutput:
        zero = np.zeros(dof)
        if isinstance(measurement, DepthFrame):
            det = self.detector.detect(measurement)
        elif isinstance(measurement, SphereDetection) or measurement is None:
            det = measurement
        else:
            return LawOutput(StepStatus.MISMATCHED_INPUT, joint_velocity=zero,
                             info={"reason": f"expected a DepthFrame, got {type(measurement).__name__}"})
        if det is None:
            return LawOutput(StepStatus.NO_FEATURES, joint_velocity=zero)
        pos = np.asarray(det.position, dtype=np.float64)
        if pos.shape != (3,) or not np.all(np.isfinite(pos)) or pos[2] <= 0:
            return LawOutput(StepStatus.NON_FINITE_INPUT, joint_velocity=zero)
        return det


class PanTiltPbvsLaw(_SphereLaw):
    """Equations (5)-(8): pan and tilt rates straight from the sphere's angular offsets.

    ``chain`` (default :func:`depthservo.hal.robot_models.pan_tilt_unit`) is used only for the optional
    latency compensation (``joint_position`` and ``frame_joint_position`` given to ``step``).
    """

    dof = 2

    def __init__(
        self,
        params: PbvsParams | None = None,
        detector: SphereDetector | None = None,
        chain: DHChain | None = None,
    ) -> None:
        super().__init__(params, detector)
        self.chain = chain or pan_tilt_unit()
        self.f_T_c = np.eye(4)

    def step(self, measurement: Measurement, reference: PbvsReference | None = None) -> LawOutput:
        """Equations (5)-(8): the pan and tilt rates (the hold band gives zero rates, CONVERGED)."""
        seen, q_now, q_frame = self._unpack(measurement)
        det = self._measure(seen, self.dof)
        if isinstance(det, LawOutput):
            return det
        pos = self._position(det, q_now, q_frame)
        if isinstance(pos, LawOutput):
            return pos
        d_phi, d_theta = angular_errors(pos, reference)
        info = _detection_info(det, d_phi, d_theta)
        err = math.hypot(d_phi, d_theta)
        p = self.params
        if abs(d_phi) < p.hold_band_rad and abs(d_theta) < p.hold_band_rad:
            return _output(StepStatus.CONVERGED, np.zeros(2), err, info)
        qd = np.array([-p.k_pan * d_phi, -p.k_tilt * d_theta])
        return _output(StepStatus.OK, qd, err, info)

    def reset(self) -> None:
        """Nothing is kept between steps."""


class JacobianPbvsLaw(_SphereLaw):
    """Equation (4): q_dot = -K J_E^# E for any chain carrying the camera (see the module docstring).

    ``chain`` is the DH chain whose joints are commanded (its flange need not be the camera:
    ``flange_T_camera`` is the hand-eye transform TCP_T_C); ``gains`` K is one gain per joint or
    a scalar. ``step`` needs the measured joint positions (``joint_position``).
    """

    def __init__(
        self,
        chain: DHChain,
        params: PbvsParams | None = None,
        detector: SphereDetector | None = None,
        flange_T_camera: ArrayLike | None = None,
        gains: ArrayLike | None = None,
    ) -> None:
        super().__init__(params, detector)
        self.chain = chain
        self.dof = chain.dof
        f_T_c = np.eye(4) if flange_T_camera is None else np.asarray(flange_T_camera, dtype=np.float64)
        self.f_T_c = f_T_c
        self.c_V_f = twist_matrix(np.linalg.inv(f_T_c))
        if gains is None:
            k = np.full(self.dof, 0.5 * (self.params.k_pan + self.params.k_tilt))
            if self.dof == 2:
                k = np.array([self.params.k_pan, self.params.k_tilt])
        else:
            k = np.broadcast_to(np.asarray(gains, dtype=np.float64), (self.dof,)).copy()
        if not np.all(np.isfinite(k)) or np.any(k <= 0):
            raise ValueError(f"JacobianPbvsLaw: gains must be positive and finite, got {k}")
        self.gains = k

    def error_jacobian(self, q: ArrayLike, position: ArrayLike) -> FloatArray:
        """J_E = S [-I [P]x] cV_f J_f(q): d(X, Y)/dq of a world-fixed point P (camera frame)."""
        p = np.asarray(position, dtype=np.float64)
        l_p = np.hstack([-np.eye(3), skew(p)])
        return (l_p @ self.c_V_f @ self.chain.jacobian(q, "flange"))[:2]

    def step(self, measurement: Measurement, reference: PbvsReference | None = None) -> LawOutput:
        """Equation (4) with the error's own Jacobian; needs the joints (a CameraJointsView)."""
        seen, joint_position, frame_joint_position = self._unpack(measurement)
        det = self._measure(seen, self.dof)
        if isinstance(det, LawOutput):
            return det
        zero = np.zeros(self.dof)
        if joint_position is None:
            return LawOutput(StepStatus.MISMATCHED_INPUT, joint_velocity=zero,
                             info={"reason": "JacobianPbvsLaw.step needs a CameraJointsView (joints)"})
        q = self._joints(joint_position)
        if isinstance(q, LawOutput):
            return q
        pos = self._position(det, q, frame_joint_position)
        if isinstance(pos, LawOutput):
            return pos
        ref = reference or PbvsReference()
        d_phi, d_theta = angular_errors(pos, ref)
        info = _detection_info(det, d_phi, d_theta)
        err = math.hypot(d_phi, d_theta)
        if abs(d_phi) < self.params.hold_band_rad and abs(d_theta) < self.params.hold_band_rad:
            return _output(StepStatus.CONVERGED, zero, err, info)
        x, y, z = pos
        e = np.array([x - ref.x * z, y - ref.y * z])  # equation (3), camera frame
        j_e = self.error_jacobian(q, pos)
        qd = -self.gains * (damped_pinv(j_e) @ e)
        if not np.all(np.isfinite(qd)):
            return LawOutput(StepStatus.RANK_DEFICIENT, joint_velocity=zero, error_norm=err, info=info)
        return _output(StepStatus.OK, qd, err, info)

    def reset(self) -> None:
        """Nothing is kept between steps."""
