"""The scene core: materials, shapes and parts, scene objects and placements, the :class:`Scene`.

A :class:`Scene` holds named static visual bodies (no collision, no dynamics) in one pybullet
client, recommended camera views (``scene.views``, world_T_camera, x right, y down, z forward),
robot placements (``scene.placements``) and scripted motions. Shared part builders used by several
scenes (:func:`add_floor`, :func:`table_parts`, :func:`jitter`) live here too; the option models
of the scenes derive from :class:`SceneOptions`.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pybullet as p
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict

from depthservo.hal.kinematics import make_transform
from depthservo.hal.types import FloatArray
from depthservo.sim_backends.scenes.geometry import PoseLike, as_pose, pose, quat_xyzw


@dataclass(frozen=True)
class Material:
    """Surface appearance: colour (RGBA 0-1), specular coefficient, near-infrared reflectivity.

    ``reflectivity`` (0-1, the IR albedo) scales the time-of-flight amplitude; surfaces below the
    Kinect's ``min_reflectivity`` return no structured-light measurement.
    """

    name: str
    rgba: tuple[float, float, float, float]
    reflectivity: float = 0.5
    specular: float = 0.1


MATERIALS: dict[str, Material] = {
    m.name: m
    for m in (
        Material("floor", (0.55, 0.55, 0.52, 1.0), 0.45, 0.05),
        Material("wood", (0.62, 0.45, 0.28, 1.0), 0.55, 0.15),
        Material("white_fabric", (0.93, 0.92, 0.88, 1.0), 0.85, 0.0),
        Material("red_plastic", (0.80, 0.12, 0.10, 1.0), 0.60, 0.5),
        Material("green_plastic", (0.15, 0.60, 0.20, 1.0), 0.50, 0.5),
        Material("blue_plastic", (0.12, 0.25, 0.75, 1.0), 0.40, 0.5),
        Material("yellow_cardboard", (0.90, 0.78, 0.25, 1.0), 0.70, 0.05),
        Material("orange_rubber", (0.95, 0.45, 0.10, 1.0), 0.55, 0.2),
        Material("metal", (0.70, 0.72, 0.75, 1.0), 0.35, 0.9),
        Material("dark_paper", (0.12, 0.12, 0.14, 1.0), 0.15, 0.05),
        Material("white_paper", (0.96, 0.96, 0.96, 1.0), 0.90, 0.05),
        Material("black_ink", (0.05, 0.05, 0.05, 1.0), 0.12, 0.02),
        Material("wall", (0.85, 0.84, 0.80, 1.0), 0.75, 0.05),
        Material("door", (0.45, 0.30, 0.20, 1.0), 0.45, 0.2),
        Material("pedestal", (0.30, 0.30, 0.32, 1.0), 0.40, 0.3),
        Material("red_ball", (0.85, 0.10, 0.10, 1.0), 0.80, 0.3),
        Material("textured", (1.0, 1.0, 1.0, 1.0), 0.60, 0.1),
    )
}


@dataclass(frozen=True)
class Box:
    half_extents: tuple[float, float, float]


@dataclass(frozen=True)
class Sphere:
    radius: float


@dataclass(frozen=True)
class Cylinder:
    """A cylinder along its local z axis."""

    radius: float
    length: float


@dataclass(frozen=True)
class Quad:
    """A one-sided rectangle in the local xy plane, visible from +z (floors: cheaper than boxes)."""

    half_x: float
    half_y: float


Shape = Box | Sphere | Cylinder | Quad


@dataclass(frozen=True)
class Part:
    """One shape of an object, placed in the object frame, with its own material and texture."""

    shape: Shape
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    material: Material | None = None
    texture: NDArray[np.uint8] | None = field(default=None, compare=False)


@dataclass
class SceneObject:
    """A named body of the scene."""

    name: str
    body: int
    parts: tuple[Part, ...]
    material: Material
    world_T_object: FloatArray

    @property
    def position(self) -> FloatArray:
        return self.world_T_object[:3, 3].copy()


@dataclass(frozen=True)
class Placement:
    """Where a robot of a scene stands: its base pose, a joint hint and the view it should reach."""

    world_T_base: FloatArray
    q_hint: tuple[float, ...] | None = None
    view: str | None = None


Motion = Callable[[float], ArrayLike]


class Scene:
    """Named static bodies in one pybullet client, with views, placements and scripted motions."""

    def __init__(self, name: str, client: int, rng: np.random.Generator, options: BaseModel | None = None):
        self.name = name
        self.client = client
        self.rng = rng
        self.options = options
        self.objects: dict[str, SceneObject] = {}
        self.views: dict[str, FloatArray] = {}
        self.placements: dict[str, Placement] = {}
        self.info: dict[str, Any] = {}
        self._motions: dict[str, Motion] = {}
        self._body_reflectivity: dict[int, float] = {}
        self._workdir: Path | None = None
        self._texture_ids: list[int] = []
        self._reflectivity_lut: NDArray[np.float32] | None = None
        self._culling: list[tuple[str, Callable[[FloatArray], bool]]] = []

    # -- occlusion culling ---------------------------------------------------------------------
    def add_culling_rule(self, name: str, occluded: Callable[[FloatArray], bool]) -> None:
        """Skip object ``name`` when rendering from poses where ``occluded(world_T_camera)`` is True.

        Only for rules that are exact (the object is provably invisible from such poses): the
        rendering is then identical and faster.
        """
        self._get(name)
        self._culling.append((name, occluded))

    def culled_bodies(self, world_T_camera: FloatArray) -> list[int]:
        """Bodies that cannot be seen from ``world_T_camera`` (see :meth:`add_culling_rule`)."""
        out = []
        for name, occluded in self._culling:
            obj = self.objects.get(name)
            if obj is not None and occluded(world_T_camera):
                out.append(obj.body)
        return out

    # -- objects -------------------------------------------------------------------------------
    def add_object(
        self,
        name: str,
        parts: Shape | Part | Sequence[Part],
        world_T_object: PoseLike = None,
        material: Material | str = "wood",
    ) -> SceneObject:
        """Create a body made of ``parts`` (shapes in the object frame) at ``world_T_object``."""
        if name in self.objects:
            raise ValueError(f"scene {self.name!r}: an object named {name!r} exists already")
        mat = MATERIALS[material] if isinstance(material, str) else material
        if isinstance(parts, (Box, Sphere, Cylinder, Quad)):
            part_list: tuple[Part, ...] = (Part(parts),)
        elif isinstance(parts, Part):
            part_list = (parts,)
        else:
            part_list = tuple(parts)
        if not part_list:
            raise ValueError(f"scene {self.name!r}: object {name!r} has no parts")
        w_T_o = as_pose(world_T_object)
        body = self._create_body(part_list, mat, w_T_o)
        obj = SceneObject(name, body, part_list, mat, w_T_o.copy())
        self.objects[name] = obj
        self._body_reflectivity[body] = mat.reflectivity
        self._reflectivity_lut = None
        return obj

    def move_object(self, name: str, world_T_object: PoseLike) -> None:
        """Move an object (a 4x4 pose or a new position keeping the orientation)."""
        obj = self._get(name)
        arr = np.asarray(world_T_object, dtype=np.float64)
        if arr.shape == (3,):
            w_T_o = obj.world_T_object.copy()
            w_T_o[:3, 3] = arr
        else:
            w_T_o = as_pose(arr)
        obj.world_T_object = w_T_o
        p.resetBasePositionAndOrientation(
            obj.body, w_T_o[:3, 3].tolist(), quat_xyzw(w_T_o[:3, :3]), physicsClientId=self.client
        )

    def remove_object(self, name: str) -> None:
        """Remove an object from the scene ("someone removes the bear")."""
        obj = self._get(name)
        p.removeBody(obj.body, physicsClientId=self.client)
        del self.objects[name]
        self._motions.pop(name, None)
        self._culling = [(n, rule) for n, rule in self._culling if n != name]
        self._body_reflectivity.pop(obj.body, None)
        self._reflectivity_lut = None

    def set_motion(self, name: str, motion: Motion | None) -> None:
        """Script an object's motion: ``motion(t)`` gives world_T_object (4x4) or a position at time t."""
        self._get(name)
        if motion is None:
            self._motions.pop(name, None)
        else:
            self._motions[name] = motion

    def update(self, t: float) -> None:
        """Apply the scripted motions at time ``t`` (the world calls this at every sub-step)."""
        for name, motion in list(self._motions.items()):
            if name in self.objects:
                self.move_object(name, motion(t))

    def _get(self, name: str) -> SceneObject:
        try:
            return self.objects[name]
        except KeyError:
            known = ", ".join(sorted(self.objects)) or "none"
            raise KeyError(f"scene {self.name!r} has no object {name!r} (objects: {known})") from None

    def register_body(self, body: int, reflectivity: float) -> None:
        """Declare the IR reflectivity of a body not created by the scene (robot links)."""
        self._body_reflectivity[body] = float(reflectivity)
        self._reflectivity_lut = None

    def has_dark_bodies(self, threshold: float) -> bool:
        """True when some body's IR reflectivity is below ``threshold``."""
        return any(r < threshold for r in self._body_reflectivity.values())

    def reflectivity_image(
        self, segmentation: NDArray[np.int32], default: float = 0.5
    ) -> NDArray[np.float32]:
        """Per-pixel IR reflectivity from a segmentation image of body ids (-1 = nothing: 0)."""
        if self._reflectivity_lut is None:
            top = max(self._body_reflectivity, default=0) + 2
            lut = np.full(top + 1, default, dtype=np.float32)
            lut[0] = 0.0  # index 0 is "nothing" (body id -1)
            for body, refl in self._body_reflectivity.items():
                lut[body + 1] = refl
            self._reflectivity_lut = lut
        lut = self._reflectivity_lut
        idx = np.clip(segmentation.astype(np.int64) + 1, 0, lut.shape[0] - 1)
        idx[segmentation >= lut.shape[0] - 1] = lut.shape[0] - 1
        return lut[idx]

    # -- pybullet bodies ---------------------------------------------------------------------
    def _workdir_path(self) -> Path:
        if self._workdir is None:
            self._workdir = Path(tempfile.mkdtemp(prefix="depthservo_scene_"))
        return self._workdir

    def _texture(self, image: NDArray[np.uint8]) -> int:
        path = self._workdir_path() / f"texture_{len(self._texture_ids)}.png"
        cv2.imwrite(str(path), image[:, :, ::-1] if image.ndim == 3 else image)
        tex = int(p.loadTexture(str(path), physicsClientId=self.client))  # pybullet is untyped
        self._texture_ids.append(tex)
        return tex

    def _visual(self, part: Part, mat: Material) -> int:
        m = part.material or mat
        kw: dict[str, Any] = {
            "rgbaColor": list(m.rgba),
            "specularColor": [m.specular] * 3,
            "visualFramePosition": list(part.xyz),
            "visualFrameOrientation": quat_xyzw(make_transform((0, 0, 0), np.radians(part.rpy))[:3, :3]),
            "physicsClientId": self.client,
        }
        s = part.shape
        if isinstance(s, Box):
            return int(p.createVisualShape(p.GEOM_BOX, halfExtents=list(s.half_extents), **kw))
        if isinstance(s, Sphere):
            return int(p.createVisualShape(p.GEOM_SPHERE, radius=s.radius, **kw))
        if isinstance(s, Cylinder):
            return int(p.createVisualShape(p.GEOM_CYLINDER, radius=s.radius, length=s.length, **kw))
        hx, hy = s.half_x, s.half_y
        verts = [[-hx, -hy, 0.0], [hx, -hy, 0.0], [hx, hy, 0.0], [-hx, hy, 0.0]]
        uvs = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]
        normals = [[0.0, 0.0, 1.0]] * 4
        return int(
            p.createVisualShape(
                p.GEOM_MESH, vertices=verts, indices=[0, 1, 2, 0, 2, 3], uvs=uvs, normals=normals, **kw
            )
        )

    def _create_body(self, parts: tuple[Part, ...], mat: Material, w_T_o: FloatArray) -> int:
        vis = [self._visual(part, mat) for part in parts]
        k = len(vis) - 1
        body: int = p.createMultiBody(
            baseMass=0.0,
            baseCollisionShapeIndex=-1,
            baseVisualShapeIndex=vis[0],
            basePosition=w_T_o[:3, 3].tolist(),
            baseOrientation=quat_xyzw(w_T_o[:3, :3]),
            linkMasses=[0.0] * k,
            linkCollisionShapeIndices=[-1] * k,
            linkVisualShapeIndices=vis[1:],
            linkPositions=[[0.0, 0.0, 0.0]] * k,
            linkOrientations=[[0.0, 0.0, 0.0, 1.0]] * k,
            linkInertialFramePositions=[[0.0, 0.0, 0.0]] * k,
            linkInertialFrameOrientations=[[0.0, 0.0, 0.0, 1.0]] * k,
            linkParentIndices=[0] * k,
            linkJointTypes=[p.JOINT_FIXED] * k,
            linkJointAxis=[[0.0, 0.0, 1.0]] * k,
            physicsClientId=self.client,
        )
        for i, part in enumerate(parts):
            if part.texture is not None:
                tex = self._texture(part.texture)
                p.changeVisualShape(body, i - 1, textureUniqueId=tex, physicsClientId=self.client)
        return body

    def close(self) -> None:
        """Remove the temporary texture files (the bodies go with the pybullet client)."""
        if self._workdir is not None:
            shutil.rmtree(self._workdir, ignore_errors=True)
            self._workdir = None


class SceneOptions(BaseModel):
    """Base of the option models of the scenes: unknown keys are errors."""

    model_config = ConfigDict(extra="forbid")


def add_floor(scene: Scene, half: float = 10.0, center: tuple[float, float] = (0.0, 0.0)) -> SceneObject:
    """A square one-sided floor quad at z = 0 (half side ``half``), named ``floor``."""
    return scene.add_object("floor", Quad(half, half), pose((center[0], center[1], 0.0)), "floor")


def jitter(rng: np.random.Generator, j: float) -> FloatArray:
    """A random (dx, dy) displacement, uniform in [-j, j]."""
    return rng.uniform(-j, j, size=2)


def table_parts(size_x: float, size_y: float, height: float, top: float = 0.03) -> tuple[Part, ...]:
    """A table: top (thickness ``top``) and four legs; origin on the floor under the table centre."""
    leg = 0.04
    legs = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            x = sx * (size_x / 2 - leg)
            y = sy * (size_y / 2 - leg)
            legs.append(Part(Box((leg / 2, leg / 2, (height - top) / 2)), (x, y, (height - top) / 2)))
    return (Part(Box((size_x / 2, size_y / 2, top / 2)), (0.0, 0.0, height - top / 2)), *legs)
