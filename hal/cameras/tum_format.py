"""The TUM RGB-D dataset layout: read and write it (pure functions plus a small writer).

A sequence folder holds (Sturm et al., "A Benchmark for the Evaluation of RGB-D SLAM Systems",
IROS 2012, file formats of the benchmark's web page)::

    depth/<stamp>.png    16-bit single-channel PNG, metres = value / 5000, 0 = no measurement
    rgb/<stamp>.png      8-bit colour PNG
    depth.txt, rgb.txt   "timestamp filename" per line, '#' comments, sorted by time
    groundtruth.txt      "timestamp tx ty tz qx qy qz qw": world_T_camera (optical frame, z forward)
    intrinsics.yaml      (depthservo recordings only) fx, fy, cx, cy, width, height, depth_scale

The real TUM sequences have no intrinsics file: :data:`TUM_DEFAULT_INTRINSICS` are the values the
benchmark documents for its depth images (fx = fy = 525, cx = 319.5, cy = 239.5 at 640x480).

Every problem with a folder raises :class:`TumFormatError` (a :class:`depthservo.hal.errors.ConfigError`)
naming the file and, for list files, the line.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation, Slerp

from depthservo.hal.errors import ConfigError, ValidationError
from depthservo.hal.types import CameraIntrinsics, FloatArray

log = logging.getLogger(__name__)

DEPTH_SCALE = 5000.0
"""TUM depth PNG units per metre (a value of 5000 is 1 m)."""

TUM_DEFAULT_INTRINSICS = CameraIntrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)
"""Intrinsics the TUM benchmark documents for its (unregistered) Kinect depth images."""

DEPTH_LIST = "depth.txt"
RGB_LIST = "rgb.txt"
GROUNDTRUTH = "groundtruth.txt"
INTRINSICS_FILE = "intrinsics.yaml"
STAMP_FORMAT = "{:.6f}"



class TumFormatError(ConfigError):
    """A TUM folder is malformed: names the file and the line (``key_path`` is ``line N``)."""

    def __init__(self, path: str | Path, message: str, line: int | None = None) -> None:
        self.path = str(path)
        self.line = line
        super().__init__(self.path, f"line {line}" if line is not None else "", message)


# -- list files ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class ListEntry:
    """One line of depth.txt / rgb.txt: a time stamp, a file relative to the folder, its line."""

    stamp: float
    filename: str
    line: int


def _data_lines(path: Path) -> list[tuple[int, list[str]]]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise TumFormatError(path, "no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise TumFormatError(path, f"cannot read: {exc}") from None
    out = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if line and not line.startswith("#"):
            out.append((number, line.split()))
    return out


def _stamp(path: Path, line: int, token: str) -> float:
    try:
        value = float(token)
    except ValueError:
        raise TumFormatError(path, f"time stamp {token!r} is not a number", line) from None
    if not math.isfinite(value):
        raise TumFormatError(path, f"time stamp {token!r} is not finite", line)
    return value


def _check_sorted(path: Path, stamps: Sequence[float], lines: Sequence[int]) -> None:
    for k in range(1, len(stamps)):
        if stamps[k] <= stamps[k - 1]:
            raise TumFormatError(
                path,
                f"time stamps must increase: {stamps[k]:.6f} follows {stamps[k - 1]:.6f} "
                f"(line {lines[k - 1]})",
                lines[k],
            )


def read_list(path: str | Path) -> list[ListEntry]:
    """Parse a ``timestamp filename`` list (depth.txt, rgb.txt); stamps must strictly increase."""
    p = Path(path)
    entries = []
    for line, tokens in _data_lines(p):
        if len(tokens) != 2:
            raise TumFormatError(p, f"expected 'timestamp filename', got {len(tokens)} fields", line)
        entries.append(ListEntry(_stamp(p, line, tokens[0]), tokens[1], line))
    if not entries:
        raise TumFormatError(p, "lists no frames")
    _check_sorted(p, [e.stamp for e in entries], [e.line for e in entries])
    return entries


def write_list(path: str | Path, entries: Sequence[tuple[float, str]], title: str) -> None:
    """Write a ``timestamp filename`` list with the benchmark's three comment lines."""
    lines = [f"# {title}", "# file: depthservo recording", "# timestamp filename"]
    lines += [f"{STAMP_FORMAT.format(stamp)} {name}" for stamp, name in entries]
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


# -- ground truth -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Trajectory:
    """Time-stamped poses world_T_camera: stamps (N,), translations (N, 3), quaternions xyzw (N, 4)."""

    stamps: FloatArray
    translations: FloatArray
    quaternions: FloatArray
    source: str = "<trajectory>"
    _slerp: Slerp | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        n = self.stamps.shape[0]
        if self.translations.shape != (n, 3) or self.quaternions.shape != (n, 4):
            raise ValidationError(
                "Trajectory", "shape", "need (N,) stamps, (N, 3) translations, (N, 4) quaternions"
            )
        if n >= 2:
            object.__setattr__(self, "_slerp", Slerp(self.stamps, Rotation.from_quat(self.quaternions)))

    def __len__(self) -> int:
        return int(self.stamps.shape[0])

    def covers(self, stamp: float) -> bool:
        return len(self) > 0 and bool(self.stamps[0] <= stamp <= self.stamps[-1])

    def interpolate(
        self, stamps: Sequence[float] | FloatArray
    ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """world_T_camera (M, 4, 4) at ``stamps``: linear translation, slerp rotation.

        Returns the matrices and a mask of the stamps inside the trajectory's time span (poses
        outside it are identity and must not be used).
        """
        q = np.asarray(stamps, dtype=np.float64)
        inside = (q >= self.stamps[0]) & (q <= self.stamps[-1]) if len(self) else np.zeros(q.shape, bool)
        out = np.tile(np.eye(4), (q.shape[0], 1, 1))
        if not np.any(inside):
            return out, inside
        qi = q[inside]
        if self._slerp is None:  # a single pose (two or more get an interpolator)
            rot = Rotation.from_quat(np.repeat(self.quaternions, qi.shape[0], axis=0)).as_matrix()
            trans = np.repeat(self.translations, qi.shape[0], axis=0)
        else:
            rot = self._slerp(qi).as_matrix()
            trans = np.stack([np.interp(qi, self.stamps, self.translations[:, k]) for k in range(3)], axis=1)
        out[inside, :3, :3] = rot
        out[inside, :3, 3] = trans
        return out, inside


def read_groundtruth(path: str | Path) -> Trajectory:
    """Parse ``timestamp tx ty tz qx qy qz qw`` lines (quaternions are normalised)."""
    p = Path(path)
    stamps, trans, quats, lines = [], [], [], []
    for line, tokens in _data_lines(p):
        if len(tokens) != 8:
            raise TumFormatError(
                p, f"expected 'timestamp tx ty tz qx qy qz qw', got {len(tokens)} fields", line
            )
        stamp = _stamp(p, line, tokens[0])
        try:
            values = [float(t) for t in tokens[1:]]
        except ValueError:
            raise TumFormatError(p, f"pose {' '.join(tokens[1:])!r} is not numeric", line) from None
        if not all(math.isfinite(v) for v in values):
            raise TumFormatError(p, "pose contains NaN or infinity", line)
        quat = np.array(values[3:])
        norm = float(np.linalg.norm(quat))
        if norm < 1e-6:
            raise TumFormatError(p, "quaternion has zero length", line)
        stamps.append(stamp)
        trans.append(values[:3])
        quats.append(quat / norm)
        lines.append(line)
    if not stamps:
        raise TumFormatError(p, "holds no poses")
    _check_sorted(p, stamps, lines)
    return Trajectory(np.array(stamps), np.array(trans, dtype=np.float64), np.array(quats), str(p))


def format_pose_line(stamp: float, world_T_camera: NDArray[np.float64]) -> str:
    """One groundtruth.txt line for a 4x4 pose."""
    t = world_T_camera[:3, 3]
    q = Rotation.from_matrix(world_T_camera[:3, :3]).as_quat()
    values = " ".join(f"{v:.9f}" for v in (*t, *q))
    return f"{STAMP_FORMAT.format(stamp)} {values}"


def write_groundtruth(path: str | Path, poses: Sequence[tuple[float, NDArray[np.float64]]]) -> None:
    lines = ["# ground truth trajectory", "# file: depthservo recording", "# timestamp tx ty tz qx qy qz qw"]
    lines += [format_pose_line(stamp, pose) for stamp, pose in poses]
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


# -- images -------------------------------------------------------------------------------------
def quantise_depth(
    depth_m: NDArray[np.floating[Any]], scale: float = DEPTH_SCALE
) -> tuple[NDArray[np.uint16], int]:
    """Metres -> uint16 PNG values ``round(z * scale)``; 0 stays "no measurement".

    Pixels that are not finite or <= 0 become 0; pixels beyond 65535 / scale (13.1 m at 5000) also
    become 0 rather than a wrong clipped distance. Returns the image and how many were out of range.
    """
    d = np.asarray(depth_m, dtype=np.float64)
    scaled = np.where(np.isfinite(d) & (d > 0), d * scale, 0.0)
    too_far = scaled > 65535.0
    values = np.rint(np.where(too_far, 0.0, scaled)).astype(np.uint16)
    return values, int(np.count_nonzero(too_far))


def depth_from_png(raw: NDArray[np.uint16], scale: float = DEPTH_SCALE) -> NDArray[np.float32]:
    """uint16 PNG values -> float32 metres (``raw / scale``, 0 stays 0)."""
    return (raw.astype(np.float32) / np.float32(scale)).astype(np.float32)


def read_depth_png(path: str | Path, scale: float = DEPTH_SCALE, listed_at: str = "") -> NDArray[np.float32]:
    """Read a 16-bit single-channel depth PNG as float32 metres."""
    p = Path(path)
    where = f" (listed at {listed_at})" if listed_at else ""
    if not p.is_file():
        raise TumFormatError(p, f"depth image does not exist{where}")
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise TumFormatError(p, f"not a readable PNG image{where}")
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise TumFormatError(
            p, f"depth image must be 16-bit single-channel, got {raw.dtype} with shape {raw.shape}{where}"
        )
    return depth_from_png(raw, scale)


def write_depth_png(path: str | Path, depth_m: NDArray[np.floating[Any]], scale: float = DEPTH_SCALE) -> int:
    """Write metres as a 16-bit PNG; returns the number of pixels dropped as out of range."""
    values, too_far = quantise_depth(depth_m, scale)
    if not cv2.imwrite(str(path), values):
        raise TumFormatError(path, "cannot write PNG")
    return too_far


def read_color_png(path: str | Path, listed_at: str = "") -> NDArray[np.uint8]:
    """Read an 8-bit colour PNG as RGB (h, w, 3)."""
    p = Path(path)
    where = f" (listed at {listed_at})" if listed_at else ""
    if not p.is_file():
        raise TumFormatError(p, f"colour image does not exist{where}")
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise TumFormatError(p, f"not a readable PNG image{where}")
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] not in (3, 4):
        raise TumFormatError(
            p, f"colour image must be 8-bit BGR, got {img.dtype} with shape {img.shape}{where}"
        )
    return np.ascontiguousarray(cv2.cvtColor(img[:, :, :3], cv2.COLOR_BGR2RGB))


def write_color_png(path: str | Path, rgb: NDArray[np.uint8]) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)):
        raise TumFormatError(path, "cannot write PNG")


# -- intrinsics ---------------------------------------------------------------------------------
def read_intrinsics(path: str | Path) -> tuple[CameraIntrinsics, float | None]:
    """Read intrinsics.yaml: returns the intrinsics and the depth scale it states (or None)."""
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise TumFormatError(p, "no such file") from None
    except (OSError, yaml.YAMLError) as exc:
        raise TumFormatError(p, f"cannot parse: {exc}") from None
    if not isinstance(data, dict):
        raise TumFormatError(p, "must be a mapping with fx, fy, cx, cy, width, height")
    missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k not in data]
    if missing:
        raise TumFormatError(p, f"missing keys: {', '.join(missing)}")
    try:
        intr = CameraIntrinsics(
            float(data["fx"]), float(data["fy"]), float(data["cx"]), float(data["cy"]),
            int(data["width"]), int(data["height"]),
            tuple(float(d) for d in data.get("distortion") or ()),
        )
        scale = float(data["depth_scale"]) if data.get("depth_scale") is not None else None
    except (TypeError, ValueError) as exc:
        raise TumFormatError(p, f"bad value: {exc}") from None
    if scale is not None and not (math.isfinite(scale) and scale > 0):
        raise TumFormatError(p, f"depth_scale must be a positive number, got {scale}")
    return intr, scale


def write_intrinsics(
    path: str | Path, intrinsics: CameraIntrinsics, depth_scale: float = DEPTH_SCALE, **extra: object
) -> None:
    data: dict[str, object] = {
        "fx": float(intrinsics.fx), "fy": float(intrinsics.fy),
        "cx": float(intrinsics.cx), "cy": float(intrinsics.cy),
        "width": int(intrinsics.width), "height": int(intrinsics.height),
        "distortion": [float(d) for d in intrinsics.distortion],
        "depth_scale": float(depth_scale),
    }
    data.update(extra)
    header = "# depthservo recording: intrinsics of the depth images (pixels), depth PNG units per metre\n"
    Path(path).write_text(header + yaml.safe_dump(data, sort_keys=False), encoding="utf-8")


# -- association --------------------------------------------------------------------------------
def associate_nearest(
    stamps: Sequence[float] | FloatArray, candidates: Sequence[float] | FloatArray, max_difference: float
) -> NDArray[np.int64]:
    """For each stamp the index of the nearest candidate stamp, or -1 if none within ``max_difference``."""
    s = np.asarray(stamps, dtype=np.float64)
    c = np.asarray(candidates, dtype=np.float64)
    if c.size == 0:
        return np.full(s.shape, -1, dtype=np.int64)
    right = np.clip(np.searchsorted(c, s), 0, c.size - 1)
    left = np.clip(right - 1, 0, c.size - 1)
    pick = np.where(np.abs(c[left] - s) <= np.abs(c[right] - s), left, right)
    return np.where(np.abs(c[pick] - s) <= max_difference, pick, -1).astype(np.int64)


# -- a whole folder -----------------------------------------------------------------------------
@dataclass(frozen=True)
class TumSequence:
    """The index of one TUM folder (images are read on demand)."""

    root: Path
    depth: list[ListEntry]
    rgb: list[ListEntry]
    groundtruth: Trajectory | None
    intrinsics: CameraIntrinsics | None
    depth_scale: float | None

    @property
    def depth_stamps(self) -> FloatArray:
        return np.array([e.stamp for e in self.depth])

    def depth_path(self, i: int) -> Path:
        return self.root / self.depth[i].filename

    def rgb_path(self, i: int) -> Path:
        return self.root / self.rgb[i].filename

    def where_listed(self, i: int, kind: str = "depth") -> str:
        entry = (self.depth if kind == "depth" else self.rgb)[i]
        return f"{self.root / (DEPTH_LIST if kind == 'depth' else RGB_LIST)} line {entry.line}"


def load_sequence(root: str | Path, check_files: bool = True) -> TumSequence:
    """Index a TUM folder: depth.txt (required), rgb.txt, groundtruth.txt, intrinsics.yaml (optional).

    With ``check_files`` every listed image must exist (the error names the list file and line).
    """
    r = Path(root)
    if not r.is_dir():
        raise TumFormatError(r, "no such folder (expected a TUM RGB-D sequence folder)")
    depth_list = r / DEPTH_LIST
    if not depth_list.is_file():
        raise TumFormatError(depth_list, "no such file: not a TUM RGB-D folder (needs depth.txt and depth/)")
    depth = read_list(depth_list)
    rgb = read_list(r / RGB_LIST) if (r / RGB_LIST).is_file() else []
    if check_files:
        for list_name, entries in ((DEPTH_LIST, depth), (RGB_LIST, rgb)):
            for e in entries:
                if not (r / e.filename).is_file():
                    raise TumFormatError(r / list_name, f"lists {e.filename}, which does not exist", e.line)
    gt = read_groundtruth(r / GROUNDTRUTH) if (r / GROUNDTRUTH).is_file() else None
    intr, scale = read_intrinsics(r / INTRINSICS_FILE) if (r / INTRINSICS_FILE).is_file() else (None, None)
    return TumSequence(r, depth, rgb, gt, intr, scale)


class TumWriter:
    """Write a stream of frames into a folder in the TUM layout (lists are written on close)."""

    def __init__(self, root: str | Path, depth_scale: float = DEPTH_SCALE) -> None:
        self.root = Path(root)
        self.depth_scale = depth_scale
        self.depth_entries: list[tuple[float, str]] = []
        self.rgb_entries: list[tuple[float, str]] = []
        self.poses: list[tuple[float, NDArray[np.float64]]] = []
        self.out_of_range_pixels = 0
        self._last: str | None = None
        (self.root / "depth").mkdir(parents=True, exist_ok=True)

    def add(
        self,
        stamp: float,
        depth_m: NDArray[np.floating[Any]],
        color: NDArray[np.uint8] | None = None,
        world_T_camera: NDArray[np.float64] | None = None,
    ) -> bool:
        """Write one frame; returns False (and writes nothing) if its stamp does not increase."""
        text = STAMP_FORMAT.format(stamp)
        if self._last is not None and float(text) <= float(self._last):
            return False
        self._last = text
        name = f"depth/{text}.png"
        self.out_of_range_pixels += write_depth_png(self.root / name, depth_m, self.depth_scale)
        self.depth_entries.append((stamp, name))
        if color is not None:
            (self.root / "rgb").mkdir(exist_ok=True)
            rgb_name = f"rgb/{text}.png"
            write_color_png(self.root / rgb_name, color)
            self.rgb_entries.append((stamp, rgb_name))
        if world_T_camera is not None:
            self.poses.append((stamp, np.asarray(world_T_camera, dtype=np.float64)))
        return True

    def close(self, intrinsics: CameraIntrinsics, **extra: object) -> None:
        write_list(self.root / DEPTH_LIST, self.depth_entries, "depth maps")
        if self.rgb_entries:
            write_list(self.root / RGB_LIST, self.rgb_entries, "color images")
        if self.poses:
            write_groundtruth(self.root / GROUNDTRUTH, self.poses)
        write_intrinsics(self.root / INTRINSICS_FILE, intrinsics, self.depth_scale, **extra)
        if self.out_of_range_pixels:
            log.warning(
                "%s: %d depth pixels beyond %.2f m were written as 0 (no measurement)",
                self.root, self.out_of_range_pixels, 65535.0 / self.depth_scale,
            )
