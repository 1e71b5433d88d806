"""URDF generated from a hal DH chain: one source of truth for the kinematics.

Standard (distal) DH: T_i(q) = Rz(q_i + theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i), joint i rotating
about z_{i-1}. The URDF has one link per joint whose frame is DH frame i-1 rotated by the joint
(link ``l<i>``); joint i's origin is therefore the fixed part of the previous row::

    origin(joint 1)   = base_T_0 Rz(theta_1)
    origin(joint i)   = Tz(d_{i-1}) Tx(a_{i-1}) Rx(alpha_{i-1}) Rz(theta_i)      (i = 2..n)
    origin(flange)    = Tz(d_n) Tx(a_n) Rx(alpha_n) n_T_flange                  (fixed joint)

with every axis along z. With the URDF loaded at world_T_base, pybullet's frame of the ``flange``
link equals world_T_base base_T_flange(q) of :meth:`depthservo.hal.kinematics.DHChain.forward` (checked in
tests/sim/test_arms.py). Links are drawn as simple cylinders along the DH segments (d along z,
then a along x) with a joint housing at each axis.
"""

from __future__ import annotations

import math
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np

from depthservo.hal.kinematics import DHChain
from depthservo.hal.types import FloatArray

LINK_COLORS = ((0.95, 0.55, 0.15, 1.0), (0.75, 0.75, 0.78, 1.0))


def matrix_to_rpy(r: FloatArray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw (fixed axes x, y, z: R = Rz(yaw) Ry(pitch) Rx(roll)) of a rotation."""
    sy = -float(r[2, 0])
    sy = max(-1.0, min(1.0, sy))
    pitch = math.asin(sy)
    if abs(sy) < 1.0 - 1e-9:
        roll = math.atan2(float(r[2, 1]), float(r[2, 2]))
        yaw = math.atan2(float(r[1, 0]), float(r[0, 0]))
    else:  # gimbal lock: put everything in yaw
        roll = 0.0
        yaw = math.atan2(-float(r[0, 1]), float(r[1, 1]))
    return roll, pitch, yaw


def _origin(t: FloatArray) -> str:
    rpy = matrix_to_rpy(t[:3, :3])
    xyz = t[:3, 3]
    return (
        f'<origin xyz="{xyz[0]:.9g} {xyz[1]:.9g} {xyz[2]:.9g}" '
        f'rpy="{rpy[0]:.12g} {rpy[1]:.12g} {rpy[2]:.12g}"/>'
    )


def _rz(theta: float) -> FloatArray:
    c, s = math.cos(theta), math.sin(theta)
    out = np.eye(4)
    out[:2, :2] = [[c, -s], [s, c]]
    return out


def _fixed_part(a: float, d: float, alpha: float) -> FloatArray:
    """Tz(d) Tx(a) Rx(alpha)."""
    ca, sa = math.cos(alpha), math.sin(alpha)
    return np.array([[1.0, 0.0, 0.0, a], [0.0, ca, -sa, 0.0], [0.0, sa, ca, d], [0.0, 0.0, 0.0, 1.0]])


def _segment(p0: FloatArray, p1: FloatArray, radius: float, rgba: tuple[float, ...]) -> str:
    """A cylinder visual from p0 to p1 (link frame), or '' for a zero-length segment."""
    v = p1 - p0
    length = float(np.linalg.norm(v))
    if length < 1e-6:
        return ""
    z = v / length
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    t = np.eye(4)
    t[:3, 0], t[:3, 1], t[:3, 2], t[:3, 3] = x, y, z, (p0 + p1) / 2
    return _visual(t, f'<cylinder radius="{radius:.4g}" length="{length:.6g}"/>', rgba)


def _visual(t: FloatArray, geometry: str, rgba: tuple[float, ...]) -> str:
    color = " ".join(f"{c:.3g}" for c in rgba)
    return (
        f"<visual>{_origin(t)}<geometry>{geometry}</geometry>"
        f'<material name="rgba_{color.replace(" ", "_")}"><color rgba="{color}"/></material></visual>'
    )


_INERTIAL = (
    '<inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="0.1"/>'
    '<inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial>'
)


def chain_to_urdf(chain: DHChain, radius: float = 0.045, taper: float = 0.85, visuals: bool = True) -> str:
    """URDF text of ``chain``: links ``base``, ``l1``..``ln``, ``flange``; joints ``j1``..``jn``."""
    n = chain.dof
    joints = chain.joints
    radii = [max(radius * taper**i, 0.015) for i in range(n + 1)]
    out = [f'<?xml version="1.0"?>\n<robot name="{escape(chain.name)}">']
    # base link: a disc at the base plus a post up to DH frame 0
    base_vis = ""
    if visuals:
        b0 = chain.base_T_0
        base_vis += _visual(
            np.eye(4), f'<cylinder radius="{radius * 1.4:.4g}" length="0.02"/>', LINK_COLORS[1]
        )
        base_vis += _segment(np.zeros(3), b0[:3, 3], radius, LINK_COLORS[1])
    out.append(f'<link name="base">{_INERTIAL}{base_vis}</link>')
    parent = "base"
    origin = chain.base_T_0 @ _rz(joints[0].theta_offset)
    for i, joint in enumerate(joints):
        name = f"l{i + 1}"
        r = radii[i]
        vis = ""
        if visuals:
            color = LINK_COLORS[i % 2]
            housing = np.eye(4)
            vis += _visual(housing, f'<cylinder radius="{r * 1.15:.4g}" length="{2.2 * r:.4g}"/>', color)
            knee = np.array([0.0, 0.0, joint.d])
            tip = np.array([joint.a, 0.0, joint.d])
            vis += _segment(np.zeros(3), knee, r, color)
            vis += _segment(knee, tip, r, color)
            if i == n - 1:
                flange_in_link = _fixed_part(joint.a, joint.d, joint.alpha) @ chain.n_T_flange
                vis += _segment(tip, flange_in_link[:3, 3], r * 0.8, color)
        out.append(f'<link name="{name}">{_INERTIAL}{vis}</link>')
        out.append(
            f'<joint name="j{i + 1}" type="revolute"><parent link="{parent}"/><child link="{name}"/>'
            f'{_origin(origin)}<axis xyz="0 0 1"/>'
            f'<limit lower="{joint.q_min:.9g}" upper="{joint.q_max:.9g}" effort="100" '
            f'velocity="{joint.qd_max:.6g}"/></joint>'
        )
        parent = name
        if i + 1 < n:
            origin = _fixed_part(joint.a, joint.d, joint.alpha) @ _rz(joints[i + 1].theta_offset)
    last = joints[-1]
    flange_origin = _fixed_part(last.a, last.d, last.alpha) @ chain.n_T_flange
    out.append(f'<link name="flange">{_INERTIAL}</link>')
    out.append(
        f'<joint name="flange_joint" type="fixed"><parent link="{parent}"/><child link="flange"/>'
        f"{_origin(flange_origin)}</joint>"
    )
    out.append("</robot>\n")
    return "\n".join(out)


def write_urdf(chain: DHChain, directory: Path, visuals: bool = True, radius: float = 0.045) -> Path:
    """Write the URDF of ``chain`` into ``directory`` (a new file each call) and return its path."""
    directory = Path(directory)
    index = len(list(directory.glob(f"{chain.name}_*.urdf")))
    path = directory / f"{chain.name}_{index}.urdf"
    path.write_text(chain_to_urdf(chain, radius=radius, visuals=visuals), encoding="utf-8")
    return path
