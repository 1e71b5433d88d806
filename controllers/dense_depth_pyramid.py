"""Coarse-to-fine dense depth servoing over an image pyramid (a wider basin than one level).

The dense law linearises the depth map at a fixed pixel (eq. 6-10): its step is right while the
map moves by less than the scale of its depth structure, a few pixels. From the paper's starts
(5-15 cm, up to 22 deg, "Direct 3D servoing using dense depth maps", Teulière & Marchand, IROS
2012, fig. 6) the objects move by tens of pixels at 320x240, and the one-level law slides along
the table into wrong minima. As in coarse-to-fine direct image alignment (Lucas-Kanade over a
Gaussian pyramid), the maps are also seen at half and a quarter of the resolution, where the
same motion is two and four times fewer pixels and the blurred depth jumps (table edge against
floor) are ramps the linearisation can follow.

Pyramid: level l + 1 is the 2x2 block mean of level l over valid pixels only (sum(Z M) / sum(M);
a block with no valid pixel has no value), then a Gaussian blur of ``blur_px`` over valid pixels
(normalised convolution). The intrinsics follow (:meth:`CameraIntrinsics.scaled`: fx / 2,
(cx + 0.5) / 2 - 0.5, pixel centres kept). The reference pyramid is built once per reference.

Which level commands (stateless, every step): from the coarsest level down, each level's law
computes its step v_l = -lambda (D L)^+ D e at that level (eq. 14); its Gauss-Newton
displacement d_l = -v_l / lambda moves the image by

    m_l = max over the image corners and centre of |(fx L_x d_l, fy L_y d_l)|  (px of level l)

with L_x, L_y the point interaction rows (Chaumette & Hutchinson 2006, eq. 11) at the median
depth of the map. If m_l > ``switch_px`` the coarse level still sees a motion of more than a
pixel and it commands; otherwise the next finer level is tried, and the full resolution
commands once every coarser level agrees the image is within a pixel of the goal. So the
finest level only runs the last few millimetres, and a wrong minimum of the finest level, which
the coarser levels do not share, cannot settle (they take over again): convergence at the full
resolution is also confirmed at every coarser one.

Coarse levels keep depth jumps (no slope test: the blurred table edge is the strongest cue for
the in-plane motions) and use a wider Tukey scale floor (``tukey_min_scale``), their other
settings are the full-resolution law's. The full resolution is computed at every step: the
output's residual, inlier and valid fractions, ``info`` and images are always its own (what the
stop rule judges: the residual of a blurred coarse map is not the task error), the twist (and
``gain``) is the commanding level's; ``info`` adds ``level`` (0 = full resolution),
``level_motion_px`` and ``level_residual``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from depthservo.controllers.base import LawOutput, StepStatus
from depthservo.hal.types import CameraIntrinsics, DepthFrame

F32 = np.float32


class CoarseToFine(BaseModel):
    """Settings of the pyramid (see the module doc); ``levels`` 1 = full resolution only."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    levels: int = Field(1, ge=1, le=5, description="pyramid levels, the full resolution included")
    switch_px: float = Field(
        1.0, gt=0.0, description="a coarse level commands while its step moves the image by more than "
        "this many of its pixels",
    )
    blur_px: float = Field(1.0, ge=0.0, description="Gaussian blur sigma of the coarse levels (their px)")
    tukey_min_scale: float = Field(0.05, ge=0.0, description="Tukey scale floor of the coarse levels (m)")
    keep_depth_jumps: bool = Field(True, description="no slope test at the coarse levels")
    min_width: int = Field(40, ge=8, description="no level narrower than this (px)")


def downsample(depth: NDArray[np.floating], blur_px: float = 0.0) -> NDArray[np.float32]:
    """The next pyramid level: 2x2 block mean over valid pixels (> 0, finite), then a Gaussian
    blur over valid pixels; 0 where a block has no valid pixel."""
    z = np.ascontiguousarray(depth, dtype=F32)
    m = (np.isfinite(z) & (z > 0)).astype(F32)
    zm = np.where(m > 0, z, F32(0.0))
    w, h = z.shape[1] // 2, z.shape[0] // 2
    num = cv2.resize(zm[: 2 * h, : 2 * w], (w, h), interpolation=cv2.INTER_AREA)
    den = cv2.resize(m[: 2 * h, : 2 * w], (w, h), interpolation=cv2.INTER_AREA)
    valid = den > 0
    if blur_px > 0.0:
        k = 2 * math.ceil(2.5 * blur_px) + 1
        num = cv2.GaussianBlur(num, (k, k), blur_px, borderType=cv2.BORDER_CONSTANT)
        den = cv2.GaussianBlur(den, (k, k), blur_px, borderType=cv2.BORDER_CONSTANT)
    out = np.zeros((h, w), dtype=F32)
    np.divide(num, den, out=out, where=valid & (den > 1e-12))
    return out


def image_motion_px(displacement: NDArray[np.floating], intr: CameraIntrinsics, depth: float) -> float:
    """Largest image motion (px) of a camera displacement (v, w) for points at ``depth``: over the
    four corners and the principal point, with the point interaction rows
    L_x = [-1/Z, 0, x/Z, xy, -(1 + x^2), y], L_y = [0, -1/Z, y/Z, 1 + y^2, -xy, -x]."""
    d = np.asarray(displacement, dtype=np.float64)
    u = np.array([0.0, intr.width - 1.0, 0.0, intr.width - 1.0, intr.cx])
    v = np.array([0.0, 0.0, intr.height - 1.0, intr.height - 1.0, intr.cy])
    x, y = (u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy
    inv = 1.0 / depth
    dx = -inv * d[0] + x * inv * d[2] + x * y * d[3] - (1 + x * x) * d[4] + y * d[5]
    dy = -inv * d[1] + y * inv * d[2] + (1 + y * y) * d[3] - x * y * d[4] - x * d[5]
    return float(np.max(np.hypot(intr.fx * dx, intr.fy * dy)))


class LevelLaw(Protocol):
    def step(self, frame: DepthFrame, reference: DepthFrame | None) -> LawOutput: ...

    def reset(self) -> None: ...


@dataclass
class _ReferencePyramid:
    frame: DepthFrame
    levels: list[DepthFrame]


class CoarseToFineLaw:
    """The dense law over a pyramid (module doc). ``make_law(params)`` builds one level's law
    (a :class:`~depthservo.controllers.dense_depth.DenseDepthLaw` with one level); ``params`` are
    the full-resolution settings (a DenseDepthParams with ``coarse_to_fine``)."""

    def __init__(self, params: Any, make_law: Callable[[Any], LevelLaw]) -> None:
        c2f: CoarseToFine = params.coarse_to_fine
        self.c2f = c2f
        fine = params.model_copy(update={"coarse_to_fine": CoarseToFine.model_validate({})})
        coarse = fine.model_copy(update={
            "tukey_min_scale": c2f.tukey_min_scale,
            "max_depth_slope": None if c2f.keep_depth_jumps else fine.max_depth_slope,
        })
        #: coarsest first; the last is the full resolution
        self.laws: list[LevelLaw] = [make_law(coarse) for _ in range(c2f.levels - 1)] + [make_law(fine)]
        self._ref: _ReferencePyramid | None = None

    def reset(self) -> None:
        for law in self.laws:
            law.reset()
        self._ref = None

    def pyramid(self, frame: DepthFrame) -> list[DepthFrame]:
        """The frame at every level, coarsest first (fewer levels if the image is too small)."""
        out = [frame]
        for _ in range(self.c2f.levels - 1):
            top = out[0]
            intr = top.intrinsics
            if intr.width // 2 < self.c2f.min_width or intr.height // 2 < 3:
                break
            small = intr.scaled(intr.width // 2, intr.height // 2)
            depth = downsample(top.depth, self.c2f.blur_px)
            out.insert(0, DepthFrame(depth, small, top.timestamp, top.frame_id, top.sequence))
        return out

    def step(self, frame: DepthFrame, reference: DepthFrame | None) -> LawOutput:
        fine = self.laws[-1]
        if not isinstance(frame, DepthFrame) or not isinstance(reference, DepthFrame):
            return fine.step(frame, reference)  # the full-resolution law names the bad input
        if frame.depth.shape != frame.intrinsics.shape or frame.intrinsics != reference.intrinsics:
            return fine.step(frame, reference)
        if self._ref is None or self._ref.frame is not reference:
            self._ref = _ReferencePyramid(reference, self.pyramid(reference))
        current, refs = self.pyramid(frame), self._ref.levels
        n = min(len(current), len(refs))
        laws = self.laws[len(self.laws) - n:]
        full = fine.step(frame, reference)  # what the stop rule judges, whoever commands
        for i in range(n - 1):
            out = laws[i].step(current[i], refs[i])
            if out.status != StepStatus.OK or out.twist is None:
                continue  # this level cannot see: try a finer one
            gain = float(out.info.get("gain", 1.0))
            z = current[i].depth
            depth = float(np.median(z[z > 0]))
            motion = image_motion_px(-out.twist.vector / gain, current[i].intrinsics, depth)
            if motion > self.c2f.switch_px:
                return _commanded_by(full, out, n - 1 - i, motion)
        full.info["level"] = 0
        return full


def _commanded_by(full: LawOutput, coarse: LawOutput, level: int, motion: float) -> LawOutput:
    """The full-resolution output (its residual, inliers, images: what the stop rule and the
    displays judge) with the command of a coarse level."""
    info = {**full.info, "level": level, "level_motion_px": motion, "level_residual": coarse.residual,
            "gain": coarse.info.get("gain", full.info.get("gain"))}
    return LawOutput(
        status=coarse.status, twist=coarse.twist, error_norm=full.error_norm, info=info,
        residual=full.residual, inlier_fraction=full.inlier_fraction, valid_fraction=full.valid_fraction,
    )


