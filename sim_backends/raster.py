"""A z-buffer rasteriser of the pybullet scene: the fast renderer of the simulated depth cameras.

pybullet's TinyRenderer spends ~50 ms on a 320x240 frame of the tabletop scene on our machine.
A depth camera only needs the nearest surface along each pixel's ray, so this module draws the
very geometry TinyRenderer draws, read from the same pybullet client at every frame (the client
stays the single source of truth: bodies moved, added, removed, recoloured or made transparent are
seen at the next frame), with a compiled z-buffer (:mod:`depthservo.sim_backends.raster_kernels`).

Geometry (mirroring TinyRenderer's tessellation, so that the two renderers agree to the depth
precision of the test, 1 mm):

* boxes: their 12 triangles, with TinyRenderer's texture atlas (each face shows a quarter by
  quarter cell of the texture);
* spheres and cylinders: bullet's ``btShapeHull`` of the convex shape, i.e. the convex hull of
  the shape's support points in 42 directions (the vertices and edge midpoints of an icosahedron
  with a vertex on -z); a cylinder is first the hull of 32 points on each rim, and its support
  points are pushed out by bullet's 1 mm collision margin;
* meshes: the scene's one-sided quads (:class:`depthservo.sim_backends.scenes.core.Quad`); any
  other mesh raises :class:`UnsupportedGeometry` (the world then renders with TinyRenderer).

Poses come from pybullet at render time: a visual's frame is
world_T_visual = world_T_inertial(link) inertial_T_visual (pybullet reports visual frames
relative to the link's inertial frame). Colour follows TinyRenderer's shader
(:func:`depthservo.sim_backends.raster_kernels.shade`), light from (-50, 30, 100) normalised (its
default for a z-up world), white background.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import pybullet as p
from numpy.typing import NDArray
from scipy.spatial import ConvexHull

from depthservo.hal.errors import DepthServoError
from depthservo.hal.types import FloatArray
from depthservo.sim_backends import raster_kernels as kernels

if TYPE_CHECKING:
    from depthservo.sim_backends.scenes.core import Scene

log = logging.getLogger(__name__)

#: TinyRenderer's default light direction for a z-up world, normalised.
LIGHT_DIR: FloatArray = np.array([-50.0, 30.0, 100.0]) / math.sqrt(50.0**2 + 30.0**2 + 100.0**2)

#: bullet's collision margin of the convex hulls TinyRenderer tessellates cylinders from (m).
HULL_MARGIN = 0.001

#: Steps around a cylinder's rim in TinyRenderer's tessellation.
CYLINDER_STEPS = 32

#: TinyRenderer's box: per face, its four corners (signs of the half extents) and their texture
#: coordinates (each face maps one quarter-by-quarter cell of the texture).
BOX_FACES: tuple[tuple[tuple[float, float, float, float, float], ...], ...] = (
    ((-1, -1, 1, 0.75, 0.25), (1, -1, 1, 1.0, 0.25), (1, 1, 1, 1.0, 0.0), (-1, 1, 1, 0.75, 0.0)),
    ((-1, -1, -1, 0.5, 0.25), (1, -1, -1, 0.25, 0.25), (1, 1, -1, 0.25, 0.0), (-1, 1, -1, 0.5, 0.0)),
    ((-1, -1, -1, 0.5, 0.0), (-1, 1, -1, 0.75, 0.0), (-1, 1, 1, 0.75, 0.25), (-1, -1, 1, 0.5, 0.25)),
    ((1, -1, -1, 0.25, 0.5), (1, 1, -1, 0.25, 0.25), (1, 1, 1, 0.0, 0.25), (1, -1, 1, 0.0, 0.5)),
    ((-1, -1, -1, 0.25, 0.5), (-1, -1, 1, 0.25, 0.25), (1, -1, 1, 0.5, 0.25), (1, -1, -1, 0.5, 0.5)),
    ((-1, 1, -1, 0.0, 0.0), (-1, 1, 1, 0.0, 0.25), (1, 1, 1, 0.25, 0.25), (1, 1, -1, 0.25, 0.0)),
)


class UnsupportedGeometry(DepthServoError):
    """A visual shape the rasteriser cannot draw (render with ``renderer: tiny`` instead)."""


@dataclass(frozen=True)
class Mesh:
    """Triangles of one visual shape in its own frame, counter-clockwise seen from outside."""

    vertices: FloatArray  # (n, 3)
    normals: FloatArray  # (n, 3) per-vertex normals (smooth on hulls, flat on boxes and quads)
    uvs: FloatArray  # (n, 2)
    triangles: NDArray[np.int32]  # (m, 3)


# ------------------------------------------------------------------------------------------------
# Tessellation
# ------------------------------------------------------------------------------------------------


def hull_directions() -> FloatArray:
    """The 42 sample directions of bullet's ``btShapeHull``: the 12 vertices of an icosahedron with
    a vertex on -z (lower ring at azimuths 36 + 72 k deg, upper ring at 72 k deg) and the 30
    normalised midpoints of its edges."""
    zr = 1.0 / math.sqrt(5.0)
    rr = 2.0 / math.sqrt(5.0)
    verts = [np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, 1.0])]
    for k in range(5):
        a = math.radians(36.0 + 72.0 * k)
        verts.append(np.array([rr * math.cos(a), rr * math.sin(a), -zr]))
        a = math.radians(72.0 * k)
        verts.append(np.array([rr * math.cos(a), rr * math.sin(a), zr]))
    v = np.array(verts)
    edge = np.min([np.linalg.norm(v[i] - v[j]) for i in range(12) for j in range(i)])
    mids = [
        (v[i] + v[j]) / np.linalg.norm(v[i] + v[j])
        for i in range(12)
        for j in range(i)
        if np.linalg.norm(v[i] - v[j]) < edge * 1.01
    ]
    return np.vstack([v, np.array(mids)])


def _support(points: FloatArray, direction: FloatArray) -> FloatArray:
    """bullet's support vertex: the first point with the largest projection on ``direction``."""
    best: FloatArray = points[int(np.argmax(points @ direction))]
    return best


def _hull_mesh(points: FloatArray) -> Mesh:
    """Outward-oriented convex hull of ``points`` with TinyRenderer's hull attributes (normal =
    normalised position, spherical texture coordinates)."""
    hull = ConvexHull(points)
    verts = points[hull.vertices]
    remap = {int(old): new for new, old in enumerate(hull.vertices)}
    tris = np.array([[remap[int(i)] for i in s] for s in hull.simplices], dtype=np.int32)
    centre = verts.mean(axis=0)
    for k, (a, b, c) in enumerate(tris):
        n = np.cross(verts[b] - verts[a], verts[c] - verts[a])
        if np.dot(n, verts[a] - centre) < 0:
            tris[k] = (a, c, b)
    norm = np.linalg.norm(verts, axis=1, keepdims=True)
    normals = verts / np.where(norm > 0, norm, 1.0)
    uvs = np.stack(
        [np.arctan2(normals[:, 0], normals[:, 2]) / (2 * math.pi) + 0.5, normals[:, 1] * 0.5 + 0.5], axis=1
    )
    return Mesh(verts, normals, uvs, tris)


def sphere_mesh(radius: float) -> Mesh:
    """TinyRenderer's sphere: the hull of its 42 support points (radius ``radius``)."""
    return _hull_mesh(radius * hull_directions())


def cylinder_mesh(radius: float, length: float) -> Mesh:
    """TinyRenderer's cylinder along z: the hull of the support points, in the 42 directions, of
    the 64-point rims (pushed out by :data:`HULL_MARGIN`)."""
    rim = []
    for i in range(CYLINDER_STEPS):
        a = 2.0 * math.pi * i / CYLINDER_STEPS
        rim.append((radius * math.sin(a), radius * math.cos(a), length / 2.0))
        rim.append((radius * math.sin(a), radius * math.cos(a), -length / 2.0))
    pts = np.array(rim)
    dirs = hull_directions()
    support = np.array([_support(pts, d) + HULL_MARGIN * d / np.linalg.norm(d) for d in dirs])
    return _hull_mesh(np.unique(np.round(support, 12), axis=0))


def box_mesh(half_extents: Iterable[float]) -> Mesh:
    """A box of half extents (hx, hy, hz) with TinyRenderer's texture atlas."""
    h = np.asarray(list(half_extents), dtype=np.float64)
    verts: list[FloatArray] = []
    normals: list[FloatArray] = []
    uvs: list[tuple[float, float]] = []
    tris: list[list[int]] = []
    for face in BOX_FACES:
        corners = np.array([c[:3] for c in face], dtype=np.float64) * h
        n = np.cross(corners[1] - corners[0], corners[2] - corners[0])
        outward = np.dot(n, corners.mean(axis=0)) > 0
        base = len(verts)
        for c, (*_, u, v) in zip(corners, face, strict=True):
            verts.append(c)
            uvs.append((u, v))
        fn = corners.mean(axis=0) / np.where(h > 0, h, 1.0)
        normals.extend([fn / np.linalg.norm(fn)] * 4)
        order = ((0, 1, 2), (0, 2, 3)) if outward else ((0, 2, 1), (0, 3, 2))
        tris.extend([[base + i for i in t] for t in order])
    return Mesh(np.array(verts), np.array(normals), np.array(uvs), np.array(tris, dtype=np.int32))


def quad_mesh(half_x: float, half_y: float) -> Mesh:
    """The scene's one-sided quad in the xy plane, visible from +z (as built by the scene)."""
    verts = np.array(
        [[-half_x, -half_y, 0.0], [half_x, -half_y, 0.0], [half_x, half_y, 0.0], [-half_x, half_y, 0.0]]
    )
    uvs = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    normals = np.tile([0.0, 0.0, 1.0], (4, 1))
    return Mesh(verts, normals, uvs, np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32))


# ------------------------------------------------------------------------------------------------
# The scene as triangles
# ------------------------------------------------------------------------------------------------


@dataclass
class _Assembly:
    """All visual shapes of the client as one triangle soup (rebuilt when a shape changes)."""

    key: tuple[Any, ...]
    local: FloatArray  # (n, 3) vertices in their shape's frame
    normals: FloatArray
    uvs: FloatArray
    vertex_shape: NDArray[np.int32]
    tris: NDArray[np.int32]
    tri_shape: NDArray[np.int32]
    shape_body: NDArray[np.int32]
    shape_link: list[int]
    shape_T_visual: FloatArray  # (s, 4, 4) inertial_T_visual
    shape_rgba: FloatArray
    shape_tex: NDArray[np.int32]
    tex_data: NDArray[np.uint8]
    tex_offset: NDArray[np.int64]
    tex_w: NDArray[np.int64]
    tex_h: NDArray[np.int64]
    links: dict[int, list[int]]  # body -> its link indices carrying shapes (>= 0)


def _pose_matrix(pos: Iterable[float], quat_xyzw: Iterable[float]) -> FloatArray:
    out = np.eye(4)
    out[:3, :3] = np.asarray(p.getMatrixFromQuaternion(list(quat_xyzw)), dtype=np.float64).reshape(3, 3)
    out[:3, 3] = list(pos)
    return out


class RasterRenderer:
    """Renders z-depth, body ids and colour of one pybullet client (see the module doc)."""

    def __init__(self, client: int, scene: Scene | None = None) -> None:
        self.client = client
        self.scene = scene
        self._assembly: _Assembly | None = None
        self._meshes: dict[tuple[Any, ...], Mesh] = {}

    # -- geometry --------------------------------------------------------------------------------
    def _mesh(self, body: int, link: int, gtype: int, dims: tuple[float, ...]) -> Mesh:
        if gtype == p.GEOM_MESH:
            return self._scene_mesh(body, link, dims)
        key = (gtype, tuple(round(float(d), 12) for d in dims))
        mesh = self._meshes.get(key)
        if mesh is None:
            if gtype == p.GEOM_BOX:
                mesh = box_mesh([d / 2.0 for d in dims[:3]])
            elif gtype == p.GEOM_SPHERE:
                mesh = sphere_mesh(float(dims[0]))
            elif gtype == p.GEOM_CYLINDER:
                mesh = cylinder_mesh(float(dims[1]), float(dims[0]))
            else:
                raise UnsupportedGeometry(
                    f"raster renderer: visual geometry type {gtype} of body {body} link {link} is not "
                    "supported; set simulation.renderer: tiny"
                )
            self._meshes[key] = mesh
        return mesh

    def _scene_part(self, body: int, link: int) -> Any:
        if self.scene is not None:
            for obj in self.scene.objects.values():
                if obj.body == body and 0 <= link + 1 < len(obj.parts):
                    return obj.parts[link + 1]
        return None

    def _scene_mesh(self, body: int, link: int, dims: tuple[float, ...]) -> Mesh:
        from depthservo.sim_backends.scenes.core import Quad

        part = self._scene_part(body, link)
        if part is None or not isinstance(part.shape, Quad):
            raise UnsupportedGeometry(
                f"raster renderer: body {body} link {link} is a mesh that is not one of the scene's quads; "
                "set simulation.renderer: tiny"
            )
        sx, sy = float(dims[0]), float(dims[1])
        return quad_mesh(part.shape.half_x * sx, part.shape.half_y * sy)

    def _texture(self, body: int, link: int) -> NDArray[np.uint8] | None:
        """The texture the scene put on a part (pybullet does not report texture ids of shapes
        textured with ``changeVisualShape``: textures are the scene's)."""
        part = self._scene_part(body, link)
        if part is None or part.texture is None:
            return None
        tex = np.asarray(part.texture, dtype=np.uint8)
        return np.repeat(tex[:, :, None], 3, axis=2) if tex.ndim == 2 else np.ascontiguousarray(tex[:, :, :3])

    def _visual_data(self) -> tuple[tuple[Any, ...], ...]:
        c = self.client
        out = []
        for i in range(p.getNumBodies(physicsClientId=c)):
            body = p.getBodyUniqueId(i, physicsClientId=c)
            out.append((body, tuple(p.getVisualShapeData(body, physicsClientId=c))))
        return tuple(out)

    def _assemble(self, key: tuple[Any, ...]) -> _Assembly:
        local: list[FloatArray] = []
        normals: list[FloatArray] = []
        uvs: list[FloatArray] = []
        vshape: list[NDArray[np.int32]] = []
        tris: list[NDArray[np.int32]] = []
        tshape: list[NDArray[np.int32]] = []
        bodies: list[int] = []
        links_of: list[int] = []
        t_vis: list[FloatArray] = []
        rgbas: list[tuple[float, ...]] = []
        texs: list[int] = []
        textures: list[NDArray[np.uint8]] = []
        links: dict[int, list[int]] = {}
        nv = 0
        for body, shapes in key:
            for entry in shapes:
                _, link, gtype, dims, _, vpos, vorn, rgba = entry[:8]
                if rgba[3] == 0.0:  # TinyRenderer skips fully transparent shapes
                    continue
                mesh = self._mesh(body, int(link), int(gtype), tuple(dims))
                s = len(bodies)
                local.append(mesh.vertices)
                normals.append(mesh.normals)
                uvs.append(mesh.uvs)
                vshape.append(np.full(len(mesh.vertices), s, dtype=np.int32))
                tris.append(mesh.triangles + nv)
                tshape.append(np.full(len(mesh.triangles), s, dtype=np.int32))
                nv += len(mesh.vertices)
                bodies.append(body)
                links_of.append(int(link))
                t_vis.append(_pose_matrix(vpos, vorn))
                rgbas.append(rgba)
                tex = self._texture(body, int(link))
                if tex is not None:
                    texs.append(len(textures))
                    textures.append(tex)
                else:
                    texs.append(-1)
                if link >= 0:
                    links.setdefault(body, [])
                    if link not in links[body]:
                        links[body].append(int(link))
        sizes = [t.size for t in textures]
        return _Assembly(
            key=key,
            local=np.vstack(local) if local else np.zeros((0, 3)),
            normals=np.vstack(normals) if normals else np.zeros((0, 3)),
            uvs=np.vstack(uvs) if uvs else np.zeros((0, 2)),
            vertex_shape=np.concatenate(vshape) if vshape else np.zeros(0, np.int32),
            tris=np.vstack(tris).astype(np.int32) if tris else np.zeros((0, 3), np.int32),
            tri_shape=np.concatenate(tshape) if tshape else np.zeros(0, np.int32),
            shape_body=np.array(bodies, dtype=np.int32),
            shape_link=links_of,
            shape_T_visual=np.array(t_vis).reshape(-1, 4, 4),
            shape_rgba=np.array(rgbas, dtype=np.float64).reshape(-1, 4),
            shape_tex=np.array(texs, dtype=np.int32),
            tex_data=np.concatenate([t.reshape(-1) for t in textures]) if textures else np.zeros(1, np.uint8),
            tex_offset=np.cumsum([0, *sizes[:-1]]).astype(np.int64) if textures else np.zeros(1, np.int64),
            tex_w=np.array([t.shape[1] for t in textures] or [1], dtype=np.int64),
            tex_h=np.array([t.shape[0] for t in textures] or [1], dtype=np.int64),
            links=links,
        )

    def assembly(self) -> _Assembly:
        """The current triangle soup (re-read from pybullet: rebuilt when any visual shape changed)."""
        key = self._visual_data()
        if self._assembly is None or self._assembly.key != key:
            self._assembly = self._assemble(key)
        return self._assembly

    def _world_T_shapes(self, asm: _Assembly) -> FloatArray:
        c = self.client
        frames: dict[tuple[int, int], FloatArray] = {}
        for body in {int(b) for b in asm.shape_body}:
            pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=c)
            frames[(body, -1)] = _pose_matrix(pos, orn)
            idx = asm.links.get(body)
            if idx:
                states = p.getLinkStates(body, idx, computeForwardKinematics=1, physicsClientId=c)
                for link, st in zip(idx, states, strict=True):
                    frames[(body, link)] = _pose_matrix(st[0], st[1])
        out = np.empty((len(asm.shape_body), 4, 4))
        for s, (body, link) in enumerate(zip(asm.shape_body, asm.shape_link, strict=True)):
            out[s] = frames[(int(body), link)] @ asm.shape_T_visual[s]
        return out

    # -- rendering -------------------------------------------------------------------------------
    def warm_up(self) -> None:
        """Compile (first run on a machine, then cached on disk) or load the kernels now, with and
        without colour, on a tiny image: the first real frame then costs what the others do (a
        real-time rig must not hold the interpreter for seconds once its drivers run)."""
        from depthservo.hal.types import CameraIntrinsics

        tiny = CameraIntrinsics(4.0, 4.0, 3.5, 2.5, 8, 6)
        for color in (True, False):
            self.render(tiny, 0.1, 10.0, np.eye(4), (), color)

    def render(
        self,
        intrinsics: Any,
        near: float,
        far: float,
        world_T_camera: FloatArray,
        hidden_bodies: Iterable[int] = (),
        color: bool = True,
    ) -> tuple[NDArray[np.float32], NDArray[np.int32], NDArray[np.uint8]]:
        """(z-depth float32 0 = nothing, body id per pixel -1 = nothing, colour) from ``world_T_camera``
        (x right, y down, z forward); bodies in ``hidden_bodies`` are not drawn."""
        asm = self.assembly()
        w, h = int(intrinsics.width), int(intrinsics.height)
        w_T_c = np.asarray(world_T_camera, dtype=np.float64)
        c_T_w = np.eye(4)
        c_T_w[:3, :3] = w_T_c[:3, :3].T
        c_T_w[:3, 3] = -w_T_c[:3, :3].T @ w_T_c[:3, 3]
        w_T_s = self._world_T_shapes(asm)
        c_T_s = np.ascontiguousarray(c_T_w @ w_T_s)
        w_R_s = np.ascontiguousarray(w_T_s[:, :3, :3])
        verts, normals = kernels.transform_vertices(asm.local, asm.normals, asm.vertex_shape, c_T_s, w_R_s)
        hidden = np.array(sorted({int(b) for b in hidden_bodies}), dtype=np.int32)
        enabled = ~np.isin(asm.shape_body[asm.tri_shape], hidden)
        zinv = np.zeros((h, w))
        tri_id = np.full((h, w), -1, dtype=np.int32)
        fx, fy, cx, cy = (
            float(intrinsics.fx),
            float(intrinsics.fy),
            float(intrinsics.cx),
            float(intrinsics.cy),
        )
        kernels.rasterise(verts, asm.tris, enabled, fx, fy, cx, cy, float(near), float(far), zinv, tri_id)
        z = np.empty((h, w), dtype=np.float32)
        seg = np.empty((h, w), dtype=np.int32)
        rgb = np.full((h, w, 3), 255, dtype=np.uint8)
        bary = kernels.barycentric_setup(verts, asm.tris) if color else np.zeros((1, 6))
        kernels.shade(
            verts,
            asm.tris,
            asm.tri_shape,
            bary,
            normals,
            asm.uvs,
            asm.shape_body,
            asm.shape_rgba,
            asm.shape_tex,
            asm.tex_data,
            asm.tex_offset,
            asm.tex_w,
            asm.tex_h,
            LIGHT_DIR,
            fx,
            fy,
            cx,
            cy,
            zinv,
            tri_id,
            color,
            z,
            seg,
            rgb,
        )
        return z, seg, rgb
