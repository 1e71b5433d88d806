"""Seed-003 figures: the trajectory of a run, its path measures, and the paper's findings."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from depthservo.controllers.base import LawOutput, StepStatus
from depthservo.controllers.ibvs import IbvsReference
from depthservo.controllers.ibvs_scenario import IbvsScenario
from depthservo.controllers.loop import RunResult, StepRecord
from depthservo.controllers.point_features import TrackedIbvsLaw
from depthservo.hal.interfaces import Arm
from depthservo.hal.kinematics import twist_matrix
from depthservo.hal.types import FloatArray


@dataclass
class Trajectory:
    """What one servo run recorded, step by step."""

    time_s: list[float] = field(default_factory=list)
    status: list[str] = field(default_factory=list)
    pixels: list[list[list[float]]] = field(default_factory=list)
    depths: list[list[float]] = field(default_factory=list)
    error_px: list[list[float]] = field(default_factory=list)
    camera_twist: list[list[float]] = field(default_factory=list)
    end_effector_twist: list[list[float]] = field(default_factory=list)
    end_effector_position: list[list[float]] = field(default_factory=list)
    camera_position: list[list[float]] = field(default_factory=list)
    joint_velocity: list[list[float]] = field(default_factory=list)
    image_ms: list[float] = field(default_factory=list)
    law_ms: list[float] = field(default_factory=list)


@dataclass
class TrajectoryRecorder:
    """A loop observer filling a :class:`Trajectory` (features, twists, end-effector positions)."""

    law: TrackedIbvsLaw
    arm: Arm
    reference: IbvsReference
    world_T_base: FloatArray
    trajectory: Trajectory = field(default_factory=Trajectory)

    def __call__(self, record: StepRecord, out: LawOutput, measurement: Any) -> None:
        traj, ref = self.trajectory, self.reference
        feats = self.law.last
        ok = feats is not None and feats.status == StepStatus.OK
        pix = feats.pixels if ok and feats is not None else np.full_like(ref.pixels, np.nan)
        depths = feats.depths if ok and feats is not None else np.full(len(pix), np.nan)
        v = np.asarray(record.twist if record.twist else [0.0] * 6)
        traj.time_s.append(record.time_s)
        traj.status.append(record.status)
        traj.pixels.append(pix.tolist())
        traj.depths.append(np.asarray(depths).tolist())
        traj.error_px.append(np.linalg.norm(pix - ref.pixels, axis=1).tolist())
        traj.camera_twist.append(v.tolist())
        traj.end_effector_twist.append((twist_matrix(self.arm.e_T_c) @ v).tolist())
        w_T_b = self.world_T_base
        traj.end_effector_position.append((w_T_b @ self.arm.end_effector_pose().matrix)[:3, 3].tolist())
        traj.camera_position.append((w_T_b @ self.arm.camera_pose().matrix)[:3, 3].tolist())
        traj.joint_velocity.append(list(record.joint_velocity))
        traj.image_ms.append(float(record.info.get("image_ms", math.nan)))
        traj.law_ms.append(float(record.info.get("law_ms", math.nan)))


def path_deviation_px(pixels: FloatArray, goal: FloatArray) -> float:
    """Largest distance (px) of any feature's image path from its straight segment start -> goal.

    ``pixels`` (T, N, 2), NaN rows (frames where a mark was lost) skipped; ``goal`` (N, 2).
    """
    worst = 0.0
    for i in range(goal.shape[0]):
        path = pixels[:, i]
        path = path[np.all(np.isfinite(path), axis=1)]
        if path.shape[0] == 0:
            continue
        a, b = path[0], goal[i]
        d = b - a
        length2 = float(d @ d)
        if length2 <= 1e-12:
            dist = np.linalg.norm(path - a, axis=1)
        else:
            t = np.clip((path - a) @ d / length2, 0.0, 1.0)
            dist = np.linalg.norm(path - (a + t[:, None] * d), axis=1)
        worst = max(worst, float(dist.max()))
    return worst


def path_length_m(points: FloatArray) -> float:
    """Length of a polyline (T, 3)."""
    if points.shape[0] < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def max_deviation_from_chord_m(points: FloatArray) -> float:
    """Largest distance of a 3-D path from the straight segment between its ends (m)."""
    if points.shape[0] < 2:
        return 0.0
    return path_deviation_px(points[:, None, :], points[-1][None, :])


@dataclass
class IbvsResult:
    """One run: result.json's figures (``summary()``), its trajectory, goal and scenario."""

    figures: dict[str, Any]
    trajectory: Trajectory
    reference: IbvsReference
    scenario: IbvsScenario
    result: RunResult

    @property
    def converged(self) -> bool:
        return bool(self.figures["converged"])

    @property
    def exit_code(self) -> int:
        return 0 if self.converged else 1

    def summary(self) -> dict[str, Any]:
        return self.figures

    def headline(self) -> str:
        s = self.figures
        verdict = "converged" if s["converged"] else f"NOT converged ({s['reason']}: {s['detail']})"
        return (
            f"{s['depth']:>8}: {verdict} in {s['iterations']} iterations, final error "
            f"{s['final_feature_error_px']:.3f} px, image path deviation "
            f"{s['max_image_path_deviation_px']:.2f} px, end-effector path "
            f"{s['cartesian_path_length_m']:.3f} m"
        )


def summarise(
    result: RunResult, traj: Trajectory, reference: IbvsReference, sc: IbvsScenario, depth: str, gain: float,
    period_s: float, success_px: float,
) -> dict[str, Any]:
    pixels = np.array(traj.pixels, dtype=np.float64).reshape(-1, reference.pixels.shape[0], 2)
    valid = np.all(np.isfinite(pixels), axis=(1, 2))
    final_err = (
        float(np.linalg.norm(pixels[valid][-1] - reference.pixels, axis=1).max()) if valid.any() else math.inf
    )
    start_err = (
        float(np.linalg.norm(pixels[valid][0] - reference.pixels, axis=1).max()) if valid.any() else math.inf
    )
    ee = np.array(traj.end_effector_position).reshape(-1, 3)
    cam = np.array(traj.camera_position).reshape(-1, 3)
    last = result.last
    lost = [s for s in traj.status if s in (StepStatus.FEATURE_LOST.value, StepStatus.NO_FEATURES.value)]
    image_ms = [x for x in traj.image_ms if math.isfinite(x)]
    law_ms = [x for x in traj.law_ms if math.isfinite(x)]
    return {
        "converged": result.converged,
        "success": bool(final_err < success_px),
        "iterations": result.iterations,
        "final_feature_error_px": final_err,
        "max_image_path_deviation_px": path_deviation_px(pixels, reference.pixels),
        "cartesian_path_length_m": path_length_m(ee),
        "reason": result.reason.value,
        "detail": result.detail,
        "depth": depth,
        "gain": gain,
        "period_s": period_s,
        "resolution": [sc.intrinsics.width, sc.intrinsics.height],
        "start_feature_error_px": start_err,
        "end_effector_straight_distance_m": float(np.linalg.norm(ee[-1] - ee[0])) if len(ee) else 0.0,
        "end_effector_max_deviation_from_line_m": max_deviation_from_chord_m(ee),
        "camera_path_length_m": path_length_m(cam),
        "final_translation_error_m": last.translation_error_m if last is not None else math.nan,
        "final_rotation_error_deg": last.rotation_error_deg if last is not None else math.nan,
        "frames_with_lost_marks": len(lost),
        "last_status": traj.status[-1] if traj.status else "",
        "sim_time_s": result.sim_time_s,
        "median_period_s": float(np.median(np.diff(traj.time_s))) if len(traj.time_s) > 1 else math.nan,
        "wall_time_s": result.wall_time_s,
        "image_processing_median_ms": float(np.median(image_ms)) if image_ms else math.nan,
        "law_median_ms": float(np.median(law_ms)) if law_ms else math.nan,
        "scenario_fit_error_px": sc.fit_error_px(),
        "goal_vs_paper_px": float(np.linalg.norm(reference.pixels - sc.paper_goal_px, axis=1).max()),
        "start_vs_paper_px": float(np.linalg.norm(pixels[valid][0] - sc.paper_start_px, axis=1).max())
        if valid.any() else math.inf,
        "desired_features_px": reference.pixels.tolist(),
        "desired_depths_m": reference.depths.tolist(),
    }


@dataclass(frozen=True)
class Finding:
    """One claim of the paper (sections 4-5) and what a comparison measured."""

    claim: str
    paper: str
    measured: str
    confirmed: bool

    @property
    def verdict(self) -> str:
        return "confirmed" if self.confirmed else "NOT confirmed"


def findings(outcomes: dict[str, IbvsResult]) -> list[Finding]:
    """The paper's claims checked against the three runs (desired, current, mean)."""
    s = {k: o.figures for k, o in outcomes.items()}
    if not {"desired", "current", "mean"} <= set(s):
        return []
    dev = {k: v["max_image_path_deviation_px"] for k, v in s.items()}
    cart = {k: v["end_effector_max_deviation_from_line_m"] * 1000 for k, v in s.items()}
    its = {k: v["iterations"] for k, v in s.items()}
    conv = all(v["converged"] for v in s.values())
    return [
        Finding("all three depth choices converge", "all converge", "all converge" if conv else
                ", ".join(f"{k}: {v['reason']}" for k, v in s.items()), conv),
        Finding("current depth gives straighter image paths than desired (4.2 vs 4.1)",
                "straight vs curved (Fig. 2, 3)",
                f"{dev['current']:.2f} px vs {dev['desired']:.2f} px", dev["current"] < dev["desired"]),
        Finding("the mean matrix gives image paths straighter than desired (4.3)",
                "straighter than 4.1, close to 4.2 (Fig. 4)", f"{dev['mean']:.2f} px",
                dev["mean"] < dev["desired"]),
        Finding("the end-effector path with current depth is less straight than with desired (4.2)",
                "less straight (Fig. 2 vs 3)",
                f"{cart['current']:.1f} mm vs {cart['desired']:.1f} mm", cart["current"] > cart["desired"]),
        Finding("the mean matrix improves the end-effector path over current (4.3)", "improved (Fig. 4)",
                f"{cart['mean']:.1f} mm vs {cart['current']:.1f} mm", cart["mean"] < cart["current"]),
        Finding("current depth takes longer than desired and mean (section 5)", "longer (Fig. 5)",
                f"iterations desired {its['desired']}, current {its['current']}, mean {its['mean']}",
                its["current"] > its["desired"] and its["current"] > its["mean"]),
    ]


def paper_findings(outcomes: dict[str, IbvsResult]) -> list[str]:
    """The findings as markdown table rows (claim | paper | measured | verdict)."""
    rows = findings(outcomes)
    if not rows:
        return []
    return ["| finding | paper | measured | verdict |", "|---|---|---|---|"] + [
        f"| {f.claim} | {f.paper} | {f.measured} | {f.verdict} |" for f in rows
    ]


def outcome_dict(outcome: IbvsResult) -> dict[str, Any]:
    return {"summary": outcome.figures, "trajectory": asdict(outcome.trajectory)}
