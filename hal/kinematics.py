"""Rigid-body kinematics and Denavit-Hartenberg serial chains.

Conventions (used throughout depthservo):

* SI units, angles in radians.
* A transform ``a_T_b`` is a 4x4 float64 homogeneous matrix: the pose of frame b in frame a, so a
  point with coordinates p_b in b has coordinates p_a = a_R_b p_b + a_t_b in a.
* A twist is a 6-vector (vx, vy, vz, wx, wy, wz): linear velocity of a reference point, then
  angular velocity, both expressed in one frame.

Contents:

* SO(3)/SE(3) helpers: :func:`skew`, :func:`vee`, :func:`rot_x`, :func:`rot_y`, :func:`rot_z`,
  :func:`rpy_to_matrix`, :func:`make_transform`, :func:`transform_inverse`,
  :func:`twist_matrix`, :func:`so3_exp`, :func:`so3_log`, :func:`se3_exp`, :func:`se3_log`,
  :func:`pose_error`.
* :class:`DHJoint` and :class:`DHChain`: revolute serial chains in standard (distal) DH form,
  with forward kinematics and the geometric Jacobian.
* :func:`damped_pinv` and :func:`joint_velocity_for_twist`: singularity-robust resolved-rate
  inverse kinematics (damped least squares with a variable damping factor).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import KW_ONLY, dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from depthservo.hal.safety import JointLimits
from depthservo.hal.types import FloatArray

JacobianFrame = Literal["base", "flange"]

#: Below this rotation angle (rad) the exponential/log maps use Taylor series of their
#: coefficients instead of the closed forms (which lose precision as 0/0).
SMALL_ANGLE = 1e-4

#: Default maximal damping factor lambda_max of :func:`damped_pinv` (same units as J).
DEFAULT_DAMPING = 0.05
#: Default threshold eps on the smallest singular value of J below which damping starts.
DEFAULT_SINGULAR_THRESHOLD = 0.05

_ORTHONORMAL_TOL = 1e-6


# --------------------------------------------------------------------------------------------
# Input validation helpers
# --------------------------------------------------------------------------------------------


def _as_vector(value: ArrayLike, size: int, what: str) -> FloatArray:
    """Return ``value`` as a finite float64 vector of shape (size,) or raise ValueError."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (size,):
        raise ValueError(f"{what} must have shape ({size},), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be finite, got {arr.tolist()}")
    return arr


def _as_transform(value: ArrayLike, what: str) -> FloatArray:
    """Return ``value`` as a finite 4x4 homogeneous transform or raise ValueError.

    Checks the shape, finiteness, the last row (0, 0, 0, 1) and that the rotation block is
    orthonormal with determinant +1 (within 1e-6).
    """
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (4, 4):
        raise ValueError(f"{what} must be a 4x4 transform, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be finite")
    if not np.allclose(arr[3], (0.0, 0.0, 0.0, 1.0), atol=_ORTHONORMAL_TOL):
        raise ValueError(f"{what} must have last row (0, 0, 0, 1), got {arr[3].tolist()}")
    rot = arr[:3, :3]
    if not np.allclose(rot.T @ rot, np.eye(3), atol=_ORTHONORMAL_TOL) or np.linalg.det(rot) < 0:
        raise ValueError(f"{what} must have a rotation block (orthonormal, det +1)")
    return arr


# --------------------------------------------------------------------------------------------
# SO(3) / SE(3)
# --------------------------------------------------------------------------------------------


def skew(v: ArrayLike) -> FloatArray:
    """Skew-symmetric (cross-product) matrix of a 3-vector.

    [v]x = [[0, -vz, vy], [vz, 0, -vx], [-vy, vx, 0]], so that [v]x u = v x u.
    """
    x, y, z = _as_vector(v, 3, "skew: v")
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def vee(m: ArrayLike) -> FloatArray:
    """Inverse of :func:`skew`: the 3-vector of the skew-symmetric part of a 3x3 matrix.

    vee(M) = 1/2 (M32 - M23, M13 - M31, M21 - M12); vee([v]x) = v.
    """
    a = np.asarray(m, dtype=np.float64)
    if a.shape != (3, 3):
        raise ValueError(f"vee: m must have shape (3, 3), got shape {a.shape}")
    return 0.5 * np.array([a[2, 1] - a[1, 2], a[0, 2] - a[2, 0], a[1, 0] - a[0, 1]])


def rot_x(angle: float) -> FloatArray:
    """Rotation about x: Rx(a) = [[1, 0, 0], [0, c, -s], [0, s, c]]."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> FloatArray:
    """Rotation about y: Ry(a) = [[c, 0, s], [0, 1, 0], [-s, 0, c]]."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle: float) -> FloatArray:
    """Rotation about z: Rz(a) = [[c, -s, 0], [s, c, 0], [0, 0, 1]]."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rpy_to_matrix(roll: float, pitch: float, yaw: float) -> FloatArray:
    """Rotation matrix from roll-pitch-yaw angles: R = Rz(yaw) Ry(pitch) Rx(roll).

    (Fixed-axis x-y-z rotations: roll about x first, then pitch about the original y, then yaw
    about the original z.)
    """
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def make_transform(
    translation: ArrayLike = (0.0, 0.0, 0.0), rpy: ArrayLike = (0.0, 0.0, 0.0)
) -> FloatArray:
    """Homogeneous transform T = [[R, t], [0, 1]], R = :func:`rpy_to_matrix` (roll, pitch, yaw)."""
    t = _as_vector(translation, 3, "make_transform: translation")
    roll, pitch, yaw = _as_vector(rpy, 3, "make_transform: rpy")
    out = np.eye(4)
    out[:3, :3] = rpy_to_matrix(roll, pitch, yaw)
    out[:3, 3] = t
    return out


def translation_z(d: float) -> FloatArray:
    """Pure translation Tz(d) by ``d`` along z (4x4)."""
    out = np.eye(4)
    out[2, 3] = float(d)
    return out


def transform_inverse(a_T_b: ArrayLike) -> FloatArray:
    """Inverse of a rigid transform: b_T_a = [[R^T, -R^T t], [0, 1]] for a_T_b = [[R, t], [0, 1]].

    Uses the rigid structure (no general matrix inversion); the input is validated as a rigid
    transform.
    """
    t = _as_transform(a_T_b, "transform_inverse: a_T_b")
    rot_t = t[:3, :3].T
    out = np.eye(4)
    out[:3, :3] = rot_t
    out[:3, 3] = -rot_t @ t[:3, 3]
    return out


def twist_matrix(a_T_b: ArrayLike) -> FloatArray:
    """Velocity twist matrix aVb (6x6) of the transform a_T_b = [[R, t], [0, 1]].

    aVb = [[R, [t]x R], [0, R]] maps a twist (v_b, w_b) expressed in frame b, with the linear
    velocity being that of the point at b's origin, to the same rigid motion expressed in frame a
    with the linear velocity of the point at a's origin:

        w_a = R w_b,    v_a = R v_b + t x (R w_b)

    (the velocity of a's origin is v(o_b) + w x (o_a - o_b) with o_a - o_b = -t in frame a).
    Composition: V(a_T_b) V(b_T_c) = V(a_T_c), hence V(b_T_a) = V(a_T_b)^-1.
    """
    t = _as_transform(a_T_b, "twist_matrix: a_T_b")
    rot = t[:3, :3]
    out = np.zeros((6, 6))
    out[:3, :3] = rot
    out[:3, 3:] = skew(t[:3, 3]) @ rot
    out[3:, 3:] = rot
    return out


def _so3_coefficients(theta: float) -> tuple[float, float, float]:
    """Coefficients of the SO(3)/SE(3) exponential at angle theta.

    A = sin(th)/th, B = (1 - cos th)/th^2, C = (th - sin th)/th^3, with their Taylor series
    A = 1 - th^2/6 + th^4/120, B = 1/2 - th^2/24 + th^4/720, C = 1/6 - th^2/120 + th^4/5040
    below :data:`SMALL_ANGLE` (truncation error O(th^6) < 1e-24).
    """
    if theta < SMALL_ANGLE:
        t2 = theta * theta
        return (
            1.0 - t2 / 6.0 + t2 * t2 / 120.0,
            0.5 - t2 / 24.0 + t2 * t2 / 720.0,
            1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0,
        )
    s, c = math.sin(theta), math.cos(theta)
    return s / theta, (1.0 - c) / theta**2, (theta - s) / theta**3


def so3_exp(phi: ArrayLike) -> FloatArray:
    """Rotation matrix of a rotation vector phi (Rodrigues' formula).

    With th = |phi| and K = [phi]x: R = I + (sin th / th) K + ((1 - cos th) / th^2) K^2.
    """
    p = _as_vector(phi, 3, "so3_exp: phi")
    a, b, _ = _so3_coefficients(float(np.linalg.norm(p)))
    k = skew(p)
    return np.eye(3) + a * k + b * (k @ k)


def so3_log(rot: ArrayLike) -> FloatArray:
    """Rotation vector phi (|phi| in [0, pi]) with so3_exp(phi) = R.

    The angle is th = atan2(s, c) with s = |vee(R)| (vee of the skew part, = sin th) and
    c = (tr R - 1) / 2 (= cos th). Then:

    * generic case: phi = th / sin(th) vee(R), vee(R) = (R - R^T)^v / 2 = sin(th) u;
    * small angle: th / sin th = 1 + th^2/6 + 7 th^4/360;
    * near pi (c < 0, where sin th is a poor guide): the symmetric part gives the axis,
      (R + R^T)/2 - c I = (1 - c) u u^T; take the column of the largest diagonal element and fix
      the sign with vee(R) = sin(th) u.
    """
    r = np.asarray(rot, dtype=np.float64)
    if r.shape != (3, 3) or not np.all(np.isfinite(r)):
        raise ValueError(f"so3_log: rot must be a finite 3x3 matrix, got shape {r.shape}")
    w = vee(r)
    s = float(np.linalg.norm(w))
    c = float(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))
    theta = math.atan2(s, c)
    if theta < SMALL_ANGLE:
        t2 = theta * theta
        return (1.0 + t2 / 6.0 + 7.0 * t2 * t2 / 360.0) * w
    if c > -0.5:
        return (theta / s) * w
    sym = 0.5 * (r + r.T) - c * np.eye(3)
    i = int(np.argmax(np.diag(sym)))
    axis = sym[:, i] / math.sqrt(max(sym[i, i], 1e-300))
    axis /= np.linalg.norm(axis)
    if float(axis @ w) < 0.0:
        axis = -axis
    return theta * axis


def se3_exp(twist: ArrayLike, dt: float = 1.0) -> FloatArray:
    """Exponential map of a constant body twist applied for ``dt`` seconds.

    Solves dT/dt = T [xi]^ exactly, [xi]^ = [[[w]x, v], [0, 0]], xi = (v, w): the motion of a
    frame moving with the constant twist xi expressed in itself. With rho = v dt, phi = w dt,
    th = |phi| and K = [phi]x:

        exp([xi]^ dt) = [[R, V rho], [0, 1]]
        R = I + A K + B K^2,   V = I + B K + C K^2
        A = sin th / th,  B = (1 - cos th) / th^2,  C = (th - sin th) / th^3

    with Taylor series of A, B, C for small th (exact to double precision for pure
    translations). The result is c_T_c' : the pose after dt in the frame before.
    """
    xi = _as_vector(twist, 6, "se3_exp: twist")
    dt = float(dt)
    if not math.isfinite(dt):
        raise ValueError(f"se3_exp: dt must be finite, got {dt}")
    rho = xi[:3] * dt
    phi = xi[3:] * dt
    a, b, c = _so3_coefficients(float(np.linalg.norm(phi)))
    k = skew(phi)
    k2 = k @ k
    out = np.eye(4)
    out[:3, :3] = np.eye(3) + a * k + b * k2
    out[:3, 3] = (np.eye(3) + b * k + c * k2) @ rho
    return out


def se3_log(a_T_b: ArrayLike) -> FloatArray:
    """Logarithm of a rigid transform: the twist xi = (rho, phi) with se3_exp(xi, 1) = a_T_b.

    phi = :func:`so3_log` (R) (angle in [0, pi]), and rho = V^-1 t with

        V^-1 = I - K/2 + D K^2,   D = (1 - th sin th / (2 (1 - cos th))) / th^2

    (K = [phi]x, th = |phi|); D = 1/12 + th^2/720 + th^4/30240 for small th.
    """
    t = _as_transform(a_T_b, "se3_log: a_T_b")
    phi = so3_log(t[:3, :3])
    theta = float(np.linalg.norm(phi))
    if theta < SMALL_ANGLE:
        t2 = theta * theta
        d = 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0
    else:
        d = (1.0 - theta * math.sin(theta) / (2.0 * (1.0 - math.cos(theta)))) / theta**2
    k = skew(phi)
    v_inv = np.eye(3) - 0.5 * k + d * (k @ k)
    return np.concatenate([v_inv @ t[:3, 3], phi])


def pose_error(a_T_b: ArrayLike, a_T_c: ArrayLike) -> tuple[float, float]:
    """Distance between two poses expressed in the same frame a.

    Returns (|t_c - t_b| in m, angle of the relative rotation R_b^T R_c in rad, in [0, pi]).
    """
    tb = _as_transform(a_T_b, "pose_error: a_T_b")
    tc = _as_transform(a_T_c, "pose_error: a_T_c")
    dt = float(np.linalg.norm(tc[:3, 3] - tb[:3, 3]))
    dr = tb[:3, :3].T @ tc[:3, :3]
    angle = float(np.linalg.norm(so3_log(dr)))
    return dt, angle


# --------------------------------------------------------------------------------------------
# Denavit-Hartenberg chains
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DHJoint:
    """One revolute joint in standard (distal) Denavit-Hartenberg form.

    The transform from frame i-1 to frame i is

        T_i = Rz(theta) Tz(d) Tx(a) Rx(alpha),   theta = q + theta_offset

            = [[c_th, -s_th c_al,  s_th s_al, a c_th],
               [s_th,  c_th c_al, -c_th s_al, a s_th],
               [0,     s_al,       c_al,      d     ],
               [0,     0,          0,         1     ]]

    so the joint rotates about z_{i-1}. ``q_min``/``q_max`` (rad) bound the joint coordinate q
    (not theta); ``qd_max`` (rad/s, > 0) bounds its speed. The limits are keyword-only.
    """

    a: float
    d: float
    alpha: float
    theta_offset: float = 0.0
    _: KW_ONLY
    q_min: float
    q_max: float
    qd_max: float
    qdd_max: float | None = None

    def __post_init__(self) -> None:
        for name in ("a", "d", "alpha", "theta_offset", "q_min", "q_max", "qd_max"):
            raw = getattr(self, name)
            try:
                value = float(raw)
            except (TypeError, ValueError):
                value = math.nan
            if isinstance(raw, bool) or not math.isfinite(value):
                raise ValueError(f"DHJoint.{name} must be a finite number, got {raw!r}")
            object.__setattr__(self, name, value)  # normalise numpy scalars / ints to float
        if not self.q_min < self.q_max:
            raise ValueError(f"DHJoint: q_min ({self.q_min}) must be < q_max ({self.q_max})")
        if not self.qd_max > 0.0:
            raise ValueError(f"DHJoint.qd_max must be > 0, got {self.qd_max}")
        if self.qdd_max is not None:
            acc = float(self.qdd_max)
            if isinstance(self.qdd_max, bool) or not (math.isfinite(acc) and acc > 0.0):
                raise ValueError(f"DHJoint.qdd_max must be a positive finite number, got {self.qdd_max!r}")
            object.__setattr__(self, "qdd_max", acc)

    def transform(self, q: float) -> FloatArray:
        """T_{i-1,i}(q) = Rz(q + theta_offset) Tz(d) Tx(a) Rx(alpha) (4x4)."""
        th = q + self.theta_offset
        ct, st = math.cos(th), math.sin(th)
        ca, sa = math.cos(self.alpha), math.sin(self.alpha)
        return np.array(
            [
                [ct, -st * ca, st * sa, self.a * ct],
                [st, ct * ca, -ct * sa, self.a * st],
                [0.0, sa, ca, self.d],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )


class DHChain:
    """A revolute serial chain: base -> frame 0 -> joints 1..n -> frame n -> flange.

    base_T_flange(q) = base_T_0 T_1(q_1) ... T_n(q_n) n_T_flange

    ``base_T_0`` places the DH frame 0 in the robot base frame (default identity) and
    ``n_T_flange`` is a fixed tool transform after the last joint (default identity).
    """

    def __init__(
        self,
        name: str,
        joints: Sequence[DHJoint],
        base_T_0: ArrayLike | None = None,
        n_T_flange: ArrayLike | None = None,
    ) -> None:
        if not joints:
            raise ValueError(f"DHChain {name!r}: needs at least one joint")
        for i, joint in enumerate(joints):
            if not isinstance(joint, DHJoint):
                raise ValueError(f"DHChain {name!r}: joint {i + 1} is not a DHJoint: {joint!r}")
        self._name = str(name)
        self._joints = tuple(joints)
        self._base_T_0 = (
            np.eye(4) if base_T_0 is None else _as_transform(base_T_0, f"DHChain {name!r} base_T_0")
        ).copy()
        self._n_T_flange = (
            np.eye(4)
            if n_T_flange is None
            else _as_transform(n_T_flange, f"DHChain {name!r} n_T_flange")
        ).copy()
        self._base_T_0.setflags(write=False)
        self._n_T_flange.setflags(write=False)
        self._q_min = np.array([j.q_min for j in self._joints])
        self._q_max = np.array([j.q_max for j in self._joints])
        self._qd_max = np.array([j.qd_max for j in self._joints])
        accs = [j.qdd_max for j in self._joints]
        self._qdd_max = None if any(a is None for a in accs) else np.array(accs, dtype=np.float64)

    # -- description -------------------------------------------------------------------------

    @property
    def name(self) -> str:
        """Model name (used in error messages)."""
        return self._name

    @property
    def joints(self) -> tuple[DHJoint, ...]:
        """The DH joints, base to tip."""
        return self._joints

    @property
    def dof(self) -> int:
        """Number of joints n."""
        return len(self._joints)

    @property
    def base_T_0(self) -> FloatArray:
        """Pose of DH frame 0 in the base frame (copy)."""
        return self._base_T_0.copy()

    @property
    def n_T_flange(self) -> FloatArray:
        """Pose of the flange in the last DH frame n (copy)."""
        return self._n_T_flange.copy()

    @property
    def q_min(self) -> FloatArray:
        """Lower joint limits (rad), shape (dof,) (copy)."""
        return self._q_min.copy()

    @property
    def q_max(self) -> FloatArray:
        """Upper joint limits (rad), shape (dof,) (copy)."""
        return self._q_max.copy()

    @property
    def qd_max(self) -> FloatArray:
        """Joint speed limits (rad/s), shape (dof,) (copy)."""
        return self._qd_max.copy()

    @property
    def qdd_max(self) -> FloatArray | None:
        """Joint acceleration limits (rad/s^2), shape (dof,), or None when unknown (copy)."""
        return None if self._qdd_max is None else self._qdd_max.copy()

    def joint_limits(self, indices: Sequence[int] | slice | None = None) -> JointLimits:
        """The chain's position, speed and acceleration limits (of ``indices`` only, if given)."""
        sel: slice | list[int] = (
            slice(None) if indices is None else indices if isinstance(indices, slice) else list(indices)
        )
        qdd = self._qdd_max[sel] if self._qdd_max is not None else None
        return JointLimits(self._q_min[sel], self._q_max[sel], self._qd_max[sel], qdd)

    def __repr__(self) -> str:
        return f"DHChain(name={self._name!r}, dof={self.dof})"

    # -- validation --------------------------------------------------------------------------

    def _check_q(self, q: ArrayLike) -> FloatArray:
        """q as a finite float64 array of shape (dof,), or ValueError naming the chain."""
        try:
            arr = np.asarray(q, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(
                f"DHChain {self._name!r}: q must be a finite array of shape ({self.dof},): {exc}"
            ) from exc
        if arr.shape != (self.dof,):
            raise ValueError(
                f"DHChain {self._name!r}: q must have shape ({self.dof},), got shape {arr.shape}"
            )
        if not np.all(np.isfinite(arr)):
            raise ValueError(
                f"DHChain {self._name!r}: q must be finite (shape ({self.dof},)), "
                f"got {arr.tolist()}"
            )
        return arr

    # -- kinematics --------------------------------------------------------------------------

    def link_transforms(self, q: ArrayLike) -> list[FloatArray]:
        """[base_T_0, base_T_1, ..., base_T_n, base_T_flange] (n + 2 transforms).

        base_T_i = base_T_{i-1} T_i(q_i), base_T_flange = base_T_n n_T_flange.
        """
        qv = self._check_q(q)
        frames = [self._base_T_0.copy()]
        current = frames[0]
        for joint, qi in zip(self._joints, qv, strict=True):
            current = current @ joint.transform(float(qi))
            frames.append(current)
        frames.append(current @ self._n_T_flange)
        return frames

    def forward(self, q: ArrayLike) -> FloatArray:
        """Forward kinematics base_T_flange(q) (4x4)."""
        return self.link_transforms(q)[-1]

    def jacobian(self, q: ArrayLike, frame: JacobianFrame = "base") -> FloatArray:
        """Geometric Jacobian (6 x dof) of the flange.

        For revolute joint i (rotating about z_{i-1} through o_{i-1}, both from base_T_{i-1}) and
        flange origin p:

            J_i = [ z_{i-1} x (p - o_{i-1}) ;  z_{i-1} ]

        ``frame="base"``: (v, w) = J qd with v the velocity of the flange origin and w the angular
        velocity, both expressed in the base frame.
        ``frame="flange"``: the same two vectors expressed in the flange frame,
        J_f = blockdiag(R^T, R^T) J_base with R = base_R_flange (the body Jacobian; equal to
        V(flange_T_base) V(Trans(p)) J_base with the twist matrices of :func:`twist_matrix`).
        """
        if frame not in ("base", "flange"):
            raise ValueError(
                f"DHChain {self._name!r}: jacobian frame must be 'base' or 'flange', got {frame!r}"
            )
        frames = self.link_transforms(q)
        p = frames[-1][:3, 3]
        stacked = np.asarray(frames[: self.dof])  # (dof, 4, 4): base_T_0 ... base_T_{n-1}
        z = stacked[:, :3, 2]
        r = p - stacked[:, :3, 3]
        jac = np.empty((6, self.dof))
        # z x r written out: one vectorised cross product for all joints
        jac[0] = z[:, 1] * r[:, 2] - z[:, 2] * r[:, 1]
        jac[1] = z[:, 2] * r[:, 0] - z[:, 0] * r[:, 2]
        jac[2] = z[:, 0] * r[:, 1] - z[:, 1] * r[:, 0]
        jac[3:] = z.T
        if frame == "flange":
            rot_t = frames[-1][:3, :3].T
            jac[:3] = rot_t @ jac[:3]
            jac[3:] = rot_t @ jac[3:]
        return jac

    # -- limits ------------------------------------------------------------------------------

    def within_limits(self, q: ArrayLike, tol: float = 0.0) -> bool:
        """True when q_min - tol <= q <= q_max + tol for every joint."""
        qv = self._check_q(q)
        return bool(np.all(qv >= self._q_min - tol) and np.all(qv <= self._q_max + tol))

    def clamp(self, q: ArrayLike) -> FloatArray:
        """q clipped into [q_min, q_max] joint by joint."""
        return np.clip(self._check_q(q), self._q_min, self._q_max)


# --------------------------------------------------------------------------------------------
# Resolved-rate inverse kinematics
# --------------------------------------------------------------------------------------------


def damped_pinv(
    jac: ArrayLike,
    damping: float = DEFAULT_DAMPING,
    manipulability_threshold: float = DEFAULT_SINGULAR_THRESHOLD,
) -> FloatArray:
    """Damped least-squares (singularity-robust) inverse of a Jacobian J (m x n).

        J# = J^T (J J^T + lambda^2 I)^-1 = V diag(s_i / (s_i^2 + lambda^2)) U^T

    (J = U diag(s_i) V^T, thin SVD; the SVD form is used so that rank-deficient and non-square
    J need no special case). The damping grows as the smallest singular value s_min of J falls
    below the threshold eps = ``manipulability_threshold`` (Nakamura & Hanafusa 1986, with the
    variable factor of Chiaverini 1997), lambda_max = ``damping``:

        lambda^2 = (1 - (s_min / eps)^2) lambda_max^2   if s_min < eps
        lambda^2 = 0                                    otherwise

    so J# equals the Moore-Penrose pseudo-inverse J^+ when s_min >= eps and is continuous in J.
    Each singular value is mapped to the gain s / (s^2 + lambda^2); for lambda_max >= eps / sqrt(2)
    (the defaults use lambda_max = eps) every gain is at most 1 / eps, hence

        |J# x| <= |x| / eps        for every x

    (for lambda_max < eps / sqrt(2) the bound becomes eps / (2 lambda_max sqrt(eps^2 -
    lambda_max^2))). s_min is the smallest of the min(m, n) singular values; eps is in the
    units of J (m/rad for the linear rows, 1 for the angular rows of a geometric Jacobian).

    For a redundant J (n > m) the result is the minimum-norm (damped) solution.
    """
    j = np.asarray(jac, dtype=np.float64)
    if j.ndim != 2 or 0 in j.shape:
        raise ValueError(f"damped_pinv: J must be a non-empty 2-D matrix, got shape {j.shape}")
    if not np.all(np.isfinite(j)):
        raise ValueError("damped_pinv: J must be finite")
    if not (math.isfinite(damping) and damping >= 0.0):
        raise ValueError(f"damped_pinv: damping must be finite and >= 0, got {damping}")
    if not (math.isfinite(manipulability_threshold) and manipulability_threshold > 0.0):
        raise ValueError(
            "damped_pinv: manipulability_threshold must be finite and > 0, "
            f"got {manipulability_threshold}"
        )
    u, s, vt = np.linalg.svd(j, full_matrices=False)
    s_min = float(s[-1])
    eps = float(manipulability_threshold)
    lam2 = (1.0 - (s_min / eps) ** 2) * damping**2 if s_min < eps else 0.0
    if lam2 > 0.0:
        gains = s / (s * s + lam2)
    else:
        # Plain pseudo-inverse (s_min >= eps, or damping = 0): singular values below numpy's
        # pinv cut-off max(m, n) * machine-eps * s_max are treated as zero, as np.linalg.pinv does.
        cutoff = max(j.shape) * np.finfo(np.float64).eps * float(s[0])
        safe = np.where(s > cutoff, s, 1.0)
        gains = np.where(s > cutoff, 1.0 / safe, 0.0)
    return (vt.T * gains) @ u.T


def joint_velocity_for_twist(
    chain: DHChain,
    q: ArrayLike,
    twist: ArrayLike,
    frame: JacobianFrame = "base",
    damping: float = DEFAULT_DAMPING,
    manipulability_threshold: float = DEFAULT_SINGULAR_THRESHOLD,
    respect_speed_limits: bool = False,
) -> FloatArray:
    """Joint velocities realising a flange twist: qd = J#(q) xi (resolved-rate control).

    ``twist`` xi = (v, w) is the velocity of the flange origin and the angular velocity, both in
    the base frame (``frame="base"``) or both in the flange frame (``frame="flange"``), matching
    :meth:`DHChain.jacobian`. J# is :func:`damped_pinv`, so near singularities the twist is only
    approximately realised (least-squares, damped) and |qd| <= |xi| / eps with the default
    damping. With ``respect_speed_limits`` the whole vector is scaled by one factor
    k = min(1, min_i qd_max_i / |qd_i|), keeping the direction of motion.
    """
    xi = _as_vector(twist, 6, f"joint_velocity_for_twist ({chain.name!r}): twist")
    jac = chain.jacobian(q, frame)
    qd = damped_pinv(jac, damping=damping, manipulability_threshold=manipulability_threshold) @ xi
    if respect_speed_limits:
        limits = chain.qd_max
        ratio = np.max(np.abs(qd) / limits)
        if ratio > 1.0:
            qd = qd / ratio
    return qd


def inverse_kinematics(
    chain: DHChain,
    base_T_target: ArrayLike,
    q0: ArrayLike,
    tolerance: float = 1e-9,
    max_iterations: int = 500,
) -> FloatArray:
    """Joint positions whose flange pose is ``base_T_target``, by damped Newton steps from ``q0``.

    Each iteration solves J(q) dq = log-error with :func:`damped_pinv`, where the error twist is
    (t* - t, R log(R^T R*)) in the base frame, and clamps q to the joint limits. Raises
    ``ValueError`` when the target is not reached within ``max_iterations`` (unreachable, or a
    limit is in the way), naming the residual.
    """
    target = _as_transform(base_T_target, "inverse_kinematics: base_T_target")
    q = chain.clamp(_as_vector(q0, chain.dof, f"inverse_kinematics ({chain.name!r}): q0"))
    err = np.full(6, np.inf)
    for _ in range(max_iterations):
        current = chain.forward(q)
        err = np.concatenate(
            [target[:3, 3] - current[:3, 3], current[:3, :3] @ so3_log(current[:3, :3].T @ target[:3, :3])]
        )
        if float(err @ err) < tolerance**2:
            return q
        step = damped_pinv(chain.jacobian(q, "base")) @ err
        scale = min(1.0, 0.5 / max(float(np.max(np.abs(step))), 1e-12))
        q = chain.clamp(q + step * scale)
    raise ValueError(
        f"inverse_kinematics ({chain.name!r}): target not reached, residual "
        f"{np.linalg.norm(err[:3]):.3g} m / {np.linalg.norm(err[3:]):.3g} rad"
    )
