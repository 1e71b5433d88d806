"""Kinematic models (standard DH) of the robots used with depthservo.

Every factory returns a :class:`depthservo.hal.kinematics.DHChain` and accepts keyword overrides:

* ``q_min``, ``q_max`` (rad), ``qd_max`` (rad/s): sequences of length dof, or a scalar for
  ``qd_max``; ``None`` keeps the defaults documented below.
* ``base_T_0``: pose of the DH frame 0 in the robot base frame (default identity).
* ``n_T_flange``: fixed transform from the last DH frame to the flange / tool / camera frame.

Joint speed limits are not part of the published DH references; the values here are documented,
conservative defaults meant to be overridden by a rig configuration.

Models (see each factory for the parameter tables):

========================  ====  ==========================================================
name                      dof   source of the geometry
========================  ====  ==========================================================
``viper650``              6     Adept Viper s650 (parameters as in ViSP ``vpViper650``)
``viper850``              6     Adept Viper s850 (parameters as in ViSP ``vpViper850``)
``wam4``                  4     Barrett WAM 4-DoF (libbarrett ``wam4.conf``)
``wam4_pantilt``          6     WAM 4-DoF with a Schunk PW70 pan-tilt on the tool plate
``pa10``                  7     Mitsubishi PA-10 7-DoF (ARTE ``robots/MITSUBISHI/PA-10_7DOF``)
``pan_tilt``              2     stand-alone Schunk PW70 pan-tilt unit with a camera
========================  ====  ==========================================================
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from depthservo.hal.kinematics import DHChain, DHJoint, FloatArray, translation_z

DEG = math.pi / 180.0

# --------------------------------------------------------------------------------------------
# Shared helpers
# --------------------------------------------------------------------------------------------

#: One DH row: (a [m], d [m], alpha [rad], theta_offset [rad]).
DHRow = tuple[float, float, float, float]


def _limits_vector(
    values: ArrayLike | None, default: Sequence[float], model: str, what: str
) -> FloatArray:
    """Override (or default) limit vector of the chain's length, validated."""
    n = len(default)
    if values is None:
        return np.asarray(default, dtype=np.float64)
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ValueError(f"{model}: {what} must have shape ({n},), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{model}: {what} must be finite")
    return arr


#: Joint acceleration limits (rad/s^2) that the safety layer enforces on every backend of a model.
#: - pan_tilt (Schunk PW70): 8 rad/s^2, the PowerCube modules' ACT_FMAXACC used by this project's
#:   driver and simulated modules (REFERENCE.md, schunk_libm5api).
#: - viper650/850, wam4, pa10: no acceleration figure in the data we hold (REFERENCE.md); conservative
#:   values that reach the default joint speed in 0.3-0.5 s: Viper 5 rad/s^2 (2 rad/s in 0.4 s), WAM
#:   4 rad/s^2 on the arm joints (1 rad/s in 0.25 s), PA-10 3 rad/s^2 (1 rad/s in 0.33 s).
#: Override per rig with the backend's limits where a data sheet says otherwise.
ACCELERATION_LIMITS: dict[str, tuple[float, ...]] = {
    "viper650": (5.0,) * 6,
    "viper850": (5.0,) * 6,
    "wam4": (4.0,) * 4,
    "wam4_pantilt": (4.0,) * 4 + (8.0, 8.0),
    "pa10": (3.0,) * 7,
    "pan_tilt": (8.0, 8.0),
}


def _build_chain(
    name: str,
    rows: Sequence[DHRow],
    q_min: Sequence[float],
    q_max: Sequence[float],
    qd_max: Sequence[float],
    base_T_0: ArrayLike | None,
    n_T_flange: ArrayLike | None,
) -> DHChain:
    """DHChain from DH rows and limit vectors (already of length len(rows)); the acceleration
    limits of the model come from :data:`ACCELERATION_LIMITS`."""
    acc: Sequence[float | None] = ACCELERATION_LIMITS.get(name, (None,) * len(rows))
    joints = [
        DHJoint(
            a,
            d,
            alpha,
            offset,
            q_min=float(lo),
            q_max=float(hi),
            qd_max=float(vmax),
            qdd_max=amax,
        )
        for (a, d, alpha, offset), lo, hi, vmax, amax in zip(rows, q_min, q_max, qd_max, acc, strict=True)
    ]
    return DHChain(name, joints, base_T_0=base_T_0, n_T_flange=n_T_flange)


def _model(
    name: str,
    rows: Sequence[DHRow],
    default_q_min: Sequence[float],
    default_q_max: Sequence[float],
    default_qd_max: Sequence[float],
    q_min: ArrayLike | None,
    q_max: ArrayLike | None,
    qd_max: ArrayLike | None,
    base_T_0: ArrayLike | None,
    n_T_flange: ArrayLike | None,
) -> DHChain:
    """Apply the keyword overrides, then build the chain."""
    lo = _limits_vector(q_min, default_q_min, name, "q_min")
    hi = _limits_vector(q_max, default_q_max, name, "q_max")
    vmax = _limits_vector(qd_max, default_qd_max, name, "qd_max")
    return _build_chain(name, rows, lo, hi, vmax, base_T_0, n_T_flange)


# --------------------------------------------------------------------------------------------
# Adept Viper s650 / s850
# --------------------------------------------------------------------------------------------

#: Viper joint limits (rad), both models (ViSP vpViper).
VIPER_Q_MIN: tuple[float, ...] = tuple(v * DEG for v in (-170, -190, -29, -190, -120, -360))
VIPER_Q_MAX: tuple[float, ...] = tuple(v * DEG for v in (170, 45, 256, 190, 120, 360))
#: Default Viper joint speed limit (rad/s) on every joint: not from the reference, configurable.
VIPER_DEFAULT_QD_MAX = 2.0
#: Rest pose (rad): upper arm vertical, forearm horizontal, tool pointing down
#: (q3 = pi = 180 deg lies inside [-29, 256] deg, q5 = pi/2 inside [-120, 120] deg).
VIPER_REST_Q: tuple[float, ...] = (0.0, -math.pi / 2.0, math.pi, 0.0, math.pi / 2.0, 0.0)


@dataclass(frozen=True)
class ViperGeometry:
    """Viper link lengths (m): a1, a2, a3 (DH a), d1, d4 (DH d), d6 (flange offset)."""

    a1: float
    a2: float
    a3: float
    d1: float
    d4: float
    d6: float


VIPER650_GEOMETRY = ViperGeometry(a1=0.075, a2=0.270, a3=0.090, d1=0.335, d4=0.295, d6=0.080)
VIPER850_GEOMETRY = ViperGeometry(a1=0.075, a2=0.365, a3=0.090, d1=0.335, d4=0.405, d6=0.080)


def viper_dh_rows(g: ViperGeometry) -> list[DHRow]:
    """Standard DH rows (a, d, alpha, theta_offset) of the Viper arm.

    ====  =====  =====  =======  =============
    j     a      d      alpha    theta offset
    ====  =====  =====  =======  =============
    1     a1     d1     -pi/2    0
    2     a2     0      0        0
    3     a3     0      -pi/2    -pi
    4     0      d4     pi/2     0
    5     0      0      -pi/2    0
    6     0      0      0        -pi
    ====  =====  =====  =======  =============

    The flange is at d6 along z6 (n_T_flange = Tz(d6)).
    """
    half = math.pi / 2.0
    return [
        (g.a1, g.d1, -half, 0.0),
        (g.a2, 0.0, 0.0, 0.0),
        (g.a3, 0.0, -half, -math.pi),
        (0.0, g.d4, half, 0.0),
        (0.0, 0.0, -half, 0.0),
        (0.0, 0.0, 0.0, -math.pi),
    ]


def _viper(
    name: str,
    geometry: ViperGeometry,
    q_min: ArrayLike | None,
    q_max: ArrayLike | None,
    qd_max: ArrayLike | None,
    base_T_0: ArrayLike | None,
    n_T_flange: ArrayLike | None,
) -> DHChain:
    return _model(
        name,
        viper_dh_rows(geometry),
        VIPER_Q_MIN,
        VIPER_Q_MAX,
        (VIPER_DEFAULT_QD_MAX,) * 6,
        q_min,
        q_max,
        qd_max,
        base_T_0,
        translation_z(geometry.d6) if n_T_flange is None else n_T_flange,
    )


def viper650(
    *,
    q_min: ArrayLike | None = None,
    q_max: ArrayLike | None = None,
    qd_max: ArrayLike | None = None,
    base_T_0: ArrayLike | None = None,
    n_T_flange: ArrayLike | None = None,
) -> DHChain:
    """Adept Viper s650 (6 DoF), DH rows of :func:`viper_dh_rows`.

    a1 = 0.075, a2 = 0.270, a3 = 0.090, d1 = 0.335, d4 = 0.295, d6 = 0.080 m.
    Limits: q_min = (-170, -190, -29, -190, -120, -360) deg,
    q_max = (170, 45, 256, 190, 120, 360) deg; qd_max default 2.0 rad/s on every joint
    (configurable, not from the reference). n_T_flange defaults to Tz(d6).
    At :data:`VIPER_REST_Q` the flange is at (a1 + d4, 0, d1 + a2 + a3 - d6) = (0.370, 0, 0.615) m
    with base_R_flange = diag(-1, 1, -1) (tool z pointing down).
    """
    return _viper("viper650", VIPER650_GEOMETRY, q_min, q_max, qd_max, base_T_0, n_T_flange)


def viper850(
    *,
    q_min: ArrayLike | None = None,
    q_max: ArrayLike | None = None,
    qd_max: ArrayLike | None = None,
    base_T_0: ArrayLike | None = None,
    n_T_flange: ArrayLike | None = None,
) -> DHChain:
    """Adept Viper s850 (6 DoF): as :func:`viper650` with a2 = 0.365 m and d4 = 0.405 m.

    At :data:`VIPER_REST_Q` the flange is at (0.480, 0, 0.710) m, tool z pointing down.
    """
    return _viper("viper850", VIPER850_GEOMETRY, q_min, q_max, qd_max, base_T_0, n_T_flange)


# --------------------------------------------------------------------------------------------
# Barrett WAM 4-DoF
# --------------------------------------------------------------------------------------------

#: WAM 4-DoF DH rows (a, d, alpha, theta_offset), libbarrett wam4.conf (alpha in units of pi).
WAM4_DH_ROWS: tuple[DHRow, ...] = (
    (0.0, 0.0, -0.5 * math.pi, 0.0),
    (0.0, 0.0, 0.5 * math.pi, 0.0),
    (0.045, 0.55, -0.5 * math.pi, 0.0),
    (-0.045, 0.0, 0.5 * math.pi, 0.0),
)
#: Distance (m) from DH frame 4 to the WAM tool plate along z4.
WAM4_TOOL_PLATE_D = 0.36
WAM4_Q_MIN: tuple[float, ...] = (-2.6, -2.0, -2.8, -0.9)
WAM4_Q_MAX: tuple[float, ...] = (2.6, 2.0, 2.8, 3.1)
#: Default WAM joint speed limit (rad/s) on every joint: not from the reference, configurable.
WAM4_DEFAULT_QD_MAX = 1.0
#: Home (parked) pose from wam4.conf: arm folded against its stops. q2 = -2.0 is exactly at the
#: lower limit and q4 = 3.13 is 0.03 rad past the quoted upper limit 3.1, so
#: ``wam4().within_limits(WAM4_HOME_Q)`` is False (use ``tol=0.05``): it is the pose the arm
#: rests in when parked, not a pose to servo to.
WAM4_HOME_Q: tuple[float, ...] = (0.0, -2.0, 0.0, 3.13)


def wam4(
    *,
    q_min: ArrayLike | None = None,
    q_max: ArrayLike | None = None,
    qd_max: ArrayLike | None = None,
    base_T_0: ArrayLike | None = None,
    n_T_flange: ArrayLike | None = None,
) -> DHChain:
    """Barrett WAM 4-DoF arm, flange = tool plate.

    ====  =======  =======  ========
    j     a (m)    d (m)    alpha
    ====  =======  =======  ========
    1     0        0        -pi/2
    2     0        0        +pi/2
    3     0.045    0.55     -pi/2
    4     -0.045   0        +pi/2
    ====  =======  =======  ========

    n_T_flange defaults to Tz(0.36) (tool plate). Limits: q_min = (-2.6, -2.0, -2.8, -0.9),
    q_max = (2.6, 2.0, 2.8, 3.1) rad; qd_max default 1.0 rad/s (configurable).
    At q = 0 the arm points straight up: flange at (0, 0, 0.91) m (a3 and a4 cancel).
    See :data:`WAM4_HOME_Q` for the parked pose.
    """
    return _model(
        "wam4",
        WAM4_DH_ROWS,
        WAM4_Q_MIN,
        WAM4_Q_MAX,
        (WAM4_DEFAULT_QD_MAX,) * 4,
        q_min,
        q_max,
        qd_max,
        base_T_0,
        translation_z(WAM4_TOOL_PLATE_D) if n_T_flange is None else n_T_flange,
    )


# --------------------------------------------------------------------------------------------
# Schunk PW70 pan-tilt
# --------------------------------------------------------------------------------------------

#: Schunk PW70 pan range +-7 pi / 3 rad (+-420 deg) and speed 2 pi rad/s.
PW70_PAN_LIMIT = 7.0 * math.pi / 3.0
PW70_PAN_SPEED = 2.0 * math.pi
#: Schunk PW70 tilt range +-4 pi / 6 rad (+-120 deg) and speed 4.1 rad/s.
PW70_TILT_LIMIT = 4.0 * math.pi / 6.0
PW70_TILT_SPEED = 4.1

#: Rotation of the camera frame in the tilt DH frame (frame 2 of the unit), columns =
#: camera axes: x_c = z_tilt (the tilt axis), y_c = -y_tilt, z_c = x_tilt (optical axis).
TILT_R_CAMERA: FloatArray = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])
TILT_R_CAMERA.setflags(write=False)


@dataclass(frozen=True)
class PanTiltMount:
    """Geometry of a pan-tilt unit with a camera (all in m).

    mount_height:
        distance along the pan axis from the carrying frame (the WAM tool plate, or the base
        frame of the stand-alone unit) to the unit's mounting face. Default 0.
    pan_to_tilt:
        distance along the pan axis from the mounting face to the tilt axis (the pan and tilt
        axes intersect). Default 0.05 m.
    camera_offset:
        position of the camera optical centre relative to the pan/tilt axes intersection,
        expressed in the camera frame (x right, y down, z along the optical axis).
        Default (0, -0.03, 0.02): 3 cm above the tilt axis and 2 cm in front of it.
    """

    mount_height: float = 0.0
    pan_to_tilt: float = 0.05
    camera_offset: tuple[float, float, float] = (0.0, -0.03, 0.02)

    def __post_init__(self) -> None:
        values = (self.mount_height, self.pan_to_tilt, *self.camera_offset)
        if len(self.camera_offset) != 3 or not all(math.isfinite(float(v)) for v in values):
            raise ValueError(f"PanTiltMount: all lengths must be finite numbers, got {self!r}")

    def tilt_T_camera(self) -> FloatArray:
        """Fixed transform from the tilt DH frame to the camera frame (4x4).

        tilt_T_camera = [[R, R c], [0, 1]], R = :data:`TILT_R_CAMERA`, c = camera_offset.
        """
        out = np.eye(4)
        out[:3, :3] = TILT_R_CAMERA
        out[:3, 3] = TILT_R_CAMERA @ np.asarray(self.camera_offset, dtype=np.float64)
        return out


def pan_tilt_dh_rows(pan_axis_d: float) -> list[DHRow]:
    """DH rows (a, d, alpha, theta_offset) of a pan joint followed by a tilt joint.

    Pan:  (0, pan_axis_d, +pi/2, 0) -- rotation about z of the carrying frame, then up the pan
          axis to the tilt axis, then alpha = +pi/2 so that the tilt axis z1 = -y of the
          carrying frame (at pan = 0).
    Tilt: (0, 0, 0, 0).
    """
    return [(0.0, pan_axis_d, math.pi / 2.0, 0.0), (0.0, 0.0, 0.0, 0.0)]


PW70_Q_MIN: tuple[float, float] = (-PW70_PAN_LIMIT, -PW70_TILT_LIMIT)
PW70_Q_MAX: tuple[float, float] = (PW70_PAN_LIMIT, PW70_TILT_LIMIT)
PW70_QD_MAX: tuple[float, float] = (PW70_PAN_SPEED, PW70_TILT_SPEED)


def pan_tilt_unit(
    *,
    mount: PanTiltMount | None = None,
    q_min: ArrayLike | None = None,
    q_max: ArrayLike | None = None,
    qd_max: ArrayLike | None = None,
    base_T_0: ArrayLike | None = None,
    n_T_flange: ArrayLike | None = None,
) -> DHChain:
    """Stand-alone Schunk PW70 pan-tilt unit (2 DoF: pan, tilt) carrying a camera.

    The flange frame is the camera frame (x right, y down, z optical axis). Convention, with
    the base frame x forward, y left, z up:

    * q = (0, 0): the camera looks along base +x; camera x = base -y (right), camera y =
      base -z (down), camera z = base +x. The camera centre is at
      (0.02, 0, 0.05 + 0.03) m with the default :class:`PanTiltMount`.
    * pan q1 rotates about base +z: positive pan turns the view to the LEFT (towards +y).
    * tilt q2 rotates about z1 = the camera x axis (base -y at pan = 0): positive tilt turns
      the view UP (a positive rotation about camera x moves the optical axis towards -y_c).

    DH: pan (0, mount_height + pan_to_tilt, +pi/2, 0), tilt (0, 0, 0, 0),
    n_T_flange = :meth:`PanTiltMount.tilt_T_camera`.
    Limits (PW70): pan +-7 pi / 3 rad at 2 pi rad/s, tilt +-4 pi / 6 rad at 4.1 rad/s.
    """
    m = PanTiltMount() if mount is None else mount
    return _model(
        "pan_tilt",
        pan_tilt_dh_rows(m.mount_height + m.pan_to_tilt),
        PW70_Q_MIN,
        PW70_Q_MAX,
        PW70_QD_MAX,
        q_min,
        q_max,
        qd_max,
        base_T_0,
        m.tilt_T_camera() if n_T_flange is None else n_T_flange,
    )


def wam4_pantilt(
    pan_tilt_mount: PanTiltMount | None = None,
    *,
    q_min: ArrayLike | None = None,
    q_max: ArrayLike | None = None,
    qd_max: ArrayLike | None = None,
    base_T_0: ArrayLike | None = None,
    n_T_flange: ArrayLike | None = None,
) -> DHChain:
    """WAM 4-DoF with a PW70 pan-tilt on its tool plate, as one 6-DoF chain (flange = camera).

    Joints 1-4 are :func:`wam4`; the tool plate translation Tz(0.36) is folded into the pan
    joint's d (the pan axis is the tool z axis = z4, so a translation along it commutes with the
    pan rotation):

    ====  =======  ==============================================  ======
    j     a (m)    d (m)                                           alpha
    ====  =======  ==============================================  ======
    5     0        0.36 + mount_height + pan_to_tilt (0.41)        +pi/2
    6     0        0                                               0
    ====  =======  ==============================================  ======

    n_T_flange = :meth:`PanTiltMount.tilt_T_camera`. The pan-tilt convention is that of
    :func:`pan_tilt_unit` with the tool plate frame as the unit's base (at q5 = q6 = 0 the camera
    looks along the tool plate x axis; positive pan about the tool z, positive tilt = up about
    camera x). Limits: WAM as :func:`wam4` (default 1.0 rad/s), pan +-7 pi / 3 rad at 2 pi rad/s,
    tilt +-4 pi / 6 rad at 4.1 rad/s.
    """
    m = PanTiltMount() if pan_tilt_mount is None else pan_tilt_mount
    rows = [*WAM4_DH_ROWS, *pan_tilt_dh_rows(WAM4_TOOL_PLATE_D + m.mount_height + m.pan_to_tilt)]
    return _model(
        "wam4_pantilt",
        rows,
        (*WAM4_Q_MIN, *PW70_Q_MIN),
        (*WAM4_Q_MAX, *PW70_Q_MAX),
        ((WAM4_DEFAULT_QD_MAX,) * 4) + PW70_QD_MAX,
        q_min,
        q_max,
        qd_max,
        base_T_0,
        m.tilt_T_camera() if n_T_flange is None else n_T_flange,
    )


# --------------------------------------------------------------------------------------------
# Mitsubishi PA-10 7-DoF
# --------------------------------------------------------------------------------------------

#: PA-10 7-DoF DH rows (a, d, alpha, theta_offset), after ARTE robots/MITSUBISHI/PA-10_7DOF.
PA10_DH_ROWS: tuple[DHRow, ...] = (
    (0.0, 0.315, math.pi / 2.0, 0.0),
    (0.0, 0.0, math.pi / 2.0, math.pi / 2.0),
    (0.0, 0.45, -math.pi / 2.0, 0.0),
    (0.0, 0.0, math.pi / 2.0, 0.0),
    (0.0, 0.5, -math.pi / 2.0, 0.0),
    (0.0, 0.0, math.pi / 2.0, 0.0),
    (0.0, 0.08, 0.0, 0.0),
)
#: PA-10 symmetric joint ranges (deg). Sources disagree; defaults, override per rig.
PA10_LIMITS_DEG: tuple[float, ...] = (177.0, 91.0, 174.0, 137.0, 255.0, 165.0, 255.0)
PA10_Q_MAX: tuple[float, ...] = tuple(v * DEG for v in PA10_LIMITS_DEG)
PA10_Q_MIN: tuple[float, ...] = tuple(-v for v in PA10_Q_MAX)
#: Default PA-10 joint speed limit (rad/s) on every joint: not from the reference, configurable.
PA10_DEFAULT_QD_MAX = 1.0


def pa10(
    *,
    q_min: ArrayLike | None = None,
    q_max: ArrayLike | None = None,
    qd_max: ArrayLike | None = None,
    base_T_0: ArrayLike | None = None,
    n_T_flange: ArrayLike | None = None,
) -> DHChain:
    """Mitsubishi PA-10 7-DoF (redundant) arm.

    d = (0.315, 0, 0.45, 0, 0.5, 0, 0.08) m, a = 0,
    alpha = (pi/2, pi/2, -pi/2, pi/2, -pi/2, pi/2, 0), theta offset +pi/2 on joint 2.
    Limits +-(177, 91, 174, 137, 255, 165, 255) deg (published values disagree; override as
    needed); qd_max default 1.0 rad/s (configurable). Resolved-rate control with
    :func:`depthservo.hal.kinematics.damped_pinv` gives the minimum-norm joint velocity.
    """
    return _model(
        "pa10",
        PA10_DH_ROWS,
        PA10_Q_MIN,
        PA10_Q_MAX,
        (PA10_DEFAULT_QD_MAX,) * 7,
        q_min,
        q_max,
        qd_max,
        base_T_0,
        n_T_flange,
    )


#: Model name -> factory with default parameters.
MODELS: dict[str, Callable[[], DHChain]] = {
    "viper650": viper650,
    "viper850": viper850,
    "wam4": wam4,
    "wam4_pantilt": wam4_pantilt,
    "pa10": pa10,
    "pan_tilt": pan_tilt_unit,
}
