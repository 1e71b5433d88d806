"""The figures of one seed-004 run (result.json): end error and heading RMS per method, DVG and ICP
statistics, timing."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from depthservo.estimation.heading import wrap


@dataclass
class FrameRow:
    """One depth frame of the run (navigation frame: the base's pose at the start; m, rad)."""

    t: float
    distance: float
    phase: str
    truth: tuple[float, float, float]
    poses: dict[str, tuple[float, float, float]]
    vp_status: str
    vp_reason: str = ""
    vp_yaw_rel: float = math.nan
    vp_heading: float = math.nan  # absolute DVG heading (the full filter's reference direction)
    vp_used: str = "none"
    normals_status: str = "none"
    imu_heading: float = math.nan
    icp: str = "none"
    vp_ms: float = math.nan
    normals_ms: float = math.nan
    icp_ms: float = math.nan


@dataclass
class NavigationResult:
    """Outcome of a run: the figures of result.json and the frames."""

    rig: str
    methods: list[str]
    distance_m: float
    frames: int
    end_error_m: dict[str, float]
    heading_rms_deg: dict[str, float]
    end_heading_error_deg: dict[str, float]
    max_position_error_m: dict[str, float]
    mean_position_error_m: dict[str, float]
    dvg_success_rate: float | None
    dvg_status: dict[str, int]
    normals_success_rate: float | None
    dvg_used: int
    dvg_gated: int
    icp_accepted: int
    icp_rejected: int
    reference_changes: int
    dvg_ms_per_frame: float | None
    normals_ms_per_frame: float | None
    icp_ms_per_frame: float | None
    sim_time_s: float
    wall_time_s: float
    realtime_factor: float
    completed: bool
    image_size: tuple[int, int]
    best: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    rows: list[FrameRow] = field(default_factory=list)

    @property
    def exit_code(self) -> int:
        return 0 if self.completed and self.frames > 0 else 1

    def summary(self) -> dict[str, Any]:
        out = asdict(self)
        out.pop("rows")
        return out

    def headline(self) -> str:
        full = self.end_error_m.get("full")
        parts = [f"{m} {e:.3f} m" for m, e in self.end_error_m.items()]
        dvg = (
            f", DVG found in {self.dvg_success_rate:.0%} of frames"
            if self.dvg_success_rate is not None
            else ""
        )
        head = f"navigation: {self.distance_m:.1f} m, {self.frames} frames{dvg}; end error: " + ", ".join(
            parts
        )
        if full is not None:
            head += f" (full filter {full:.3f} m)"
        return head


def heading_errors(rows: list[FrameRow], method: str) -> np.ndarray:
    return np.array([wrap(r.poses[method][2] - r.truth[2]) for r in rows if method in r.poses])


def position_errors(rows: list[FrameRow], method: str) -> np.ndarray:
    return np.array(
        [
            math.hypot(r.poses[method][0] - r.truth[0], r.poses[method][1] - r.truth[1])
            for r in rows
            if method in r.poses
        ]
    )


def summarise(
    rows: list[FrameRow],
    methods: list[str],
    rig: str,
    counters: dict[str, int],
    completed: bool,
    sim_s: float,
    wall_s: float,
    image_size: tuple[int, int],
) -> NavigationResult:
    """The figures of result.json from the frame rows (the last row is the end of the run)."""
    moving = [r for r in rows if r.poses]
    end = moving[-1] if moving else None
    end_err, rms, end_head, max_err, mean_err = {}, {}, {}, {}, {}
    for m in methods:
        if end is None or m not in end.poses:
            continue
        end_err[m] = math.hypot(end.poses[m][0] - end.truth[0], end.poses[m][1] - end.truth[1])
        h = heading_errors(moving, m)
        rms[m] = math.degrees(float(np.sqrt(np.mean(h**2)))) if h.size else math.nan
        end_head[m] = math.degrees(float(h[-1])) if h.size else math.nan
        e = position_errors(moving, m)
        max_err[m] = float(e.max()) if e.size else math.nan
        mean_err[m] = float(e.mean()) if e.size else math.nan
    statuses: dict[str, int] = {}
    for r in moving:
        statuses[r.vp_status] = statuses.get(r.vp_status, 0) + 1
    vp_frames = [r for r in moving if r.vp_status != "none"]
    found = sum(1 for r in vp_frames if r.vp_status == "found")
    normals = [r for r in moving if r.normals_status != "none"]

    def med(values: list[float]) -> float | None:
        v = [x for x in values if math.isfinite(x)]
        return float(np.median(v)) if v else None

    best = {}
    if end_err:
        best["end_error"] = min(end_err, key=lambda k: end_err[k])
    if rms:
        best["heading_rms"] = min(rms, key=lambda k: rms[k])
    return NavigationResult(
        rig=rig,
        methods=methods,
        distance_m=moving[-1].distance if moving else 0.0,
        frames=len(moving),
        end_error_m=end_err,
        heading_rms_deg=rms,
        end_heading_error_deg=end_head,
        max_position_error_m=max_err,
        mean_position_error_m=mean_err,
        dvg_success_rate=found / len(vp_frames) if vp_frames else None,
        dvg_status=statuses,
        normals_success_rate=(sum(1 for r in normals if r.normals_status == "found") / len(normals))
        if normals
        else None,
        dvg_used=counters.get("dvg_used", 0),
        dvg_gated=counters.get("dvg_gated", 0),
        icp_accepted=counters.get("icp_accepted", 0),
        icp_rejected=counters.get("icp_rejected", 0),
        reference_changes=counters.get("reference_changes", 0),
        dvg_ms_per_frame=med([r.vp_ms for r in rows]),
        normals_ms_per_frame=med([r.normals_ms for r in rows]),
        icp_ms_per_frame=med([r.icp_ms for r in rows]),
        sim_time_s=sim_s,
        wall_time_s=wall_s,
        realtime_factor=sim_s / wall_s if wall_s > 0 else math.nan,
        completed=completed,
        image_size=image_size,
        best=best,
        rows=rows,
    )
