"""Seed-003 outputs: result.json, trajectory.json, the figures, and compare.md for the three choices."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from depthservo.tools.experiments.base import write_json
from depthservo.tools.experiments.ibvs_points.metrics import IbvsResult, paper_findings


def write_outputs(out: Path, outcome: IbvsResult) -> None:
    write_json(out / "result.json", outcome.figures)
    write_json(out / "trajectory.json", asdict(outcome.trajectory), indent=None)
    plot_image_trajectories([outcome], out / "image_trajectories.png")
    plot_paths([outcome], out / "end_effector_path.png")
    plot_error_velocity([outcome], out / "error_velocity.png")


_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red")


def plot_image_trajectories(outcomes: list[IbvsResult], path: Path) -> Path:
    """The features' image paths (as Figures 2-4 of the paper, image part), one panel per run."""
    from depthservo.tools.plotting import new_figure, save

    fig, axes = new_figure(1, len(outcomes), 5.0 * len(outcomes), 4.2)
    for ax, o in zip(axes[0], outcomes, strict=True):
        px = np.array(o.trajectory.pixels, dtype=float).reshape(-1, o.reference.pixels.shape[0], 2)
        k = o.scenario.intrinsics
        for i in range(px.shape[1]):
            c = _COLOURS[i % 4]
            good = np.all(np.isfinite(px[:, i]), axis=1)
            ax.plot(px[good, i, 0], px[good, i, 1], "-", color=c, lw=1.2, label=f"feature {i + 1}")
            if good.any():
                s0 = px[good, i][0]
                ax.plot(*s0, "o", color=c, ms=5)
                ax.plot(
                    [s0[0], o.reference.pixels[i, 0]],
                    [s0[1], o.reference.pixels[i, 1]],
                    ":",
                    color="grey",
                    lw=0.8,
                )
            ax.plot(*o.reference.pixels[i], "x", color=c, ms=8, mew=2)
        ax.set_xlim(0, k.width)
        ax.set_ylim(k.height, 0)
        ax.set_aspect("equal")
        s = o.figures
        ax.set_title(f"{s['depth']}: deviation {s['max_image_path_deviation_px']:.1f} px", fontsize=9)
        ax.set_xlabel("u (px)")
        ax.set_ylabel("v (px)")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, loc="lower right")
    return save(fig, path)


def plot_paths(outcomes: list[IbvsResult], path: Path) -> Path:
    """End-effector paths in 3-D (Figures 2-4 of the paper, Cartesian part), all runs overlaid."""
    from depthservo.tools.plotting import new_figure, save

    fig, axes = new_figure(1, 1, 6.5, 5.5)
    axes[0, 0].remove()
    ax = fig.add_subplot(1, 1, 1, projection="3d")
    for o, c in zip(outcomes, ("tab:red", "tab:blue", "tab:green"), strict=False):
        ee = np.array(o.trajectory.end_effector_position).reshape(-1, 3)
        if len(ee) == 0:
            continue
        ax.plot(
            ee[:, 0],
            ee[:, 1],
            ee[:, 2],
            "-",
            color=c,
            label=f"{o.figures['depth']} ({o.figures['cartesian_path_length_m']:.3f} m)",
        )
        ax.plot(*ee[0], "o", color=c)
        ax.plot(*ee[-1], "x", color=c)
        ax.plot(*np.stack((ee[0], ee[-1])).T, ":", color="grey", lw=0.8)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title("end-effector path (world)", fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    return save(fig, path)


def plot_error_velocity(outcomes: list[IbvsResult], path: Path) -> Path:
    """Feature error and velocities over time (Figure 5 of the paper), one row per run."""
    from depthservo.tools.plotting import new_figure, save

    fig, axes = new_figure(len(outcomes), 3, 14.0, 3.4 * len(outcomes))
    for row, o in zip(axes, outcomes, strict=True):
        t = np.array(o.trajectory.time_s)
        err = np.array(o.trajectory.error_px, dtype=float).reshape(len(t), -1)
        for i in range(err.shape[1]):
            row[0].semilogy(t, np.maximum(err[:, i], 1e-3), color=_COLOURS[i % 4], label=f"feature {i + 1}")
        row[0].axhline(1.0, color="grey", ls=":", lw=0.8)
        row[0].set_title(f"{o.figures['depth']}: feature error |s_i - s*_i| (px)", fontsize=9)
        row[0].legend(fontsize=7, loc="upper right")
        vc = np.array(o.trajectory.camera_twist).reshape(len(t), 6)
        for j, lab in enumerate(("vx", "vy", "vz")):
            row[1].plot(t, vc[:, j] * 1000, label=lab)
        for j, lab in enumerate(("wx", "wy", "wz")):
            row[1].plot(t, np.degrees(vc[:, 3 + j]), ls="--", label=f"{lab} (deg/s)")
        row[1].set_title("camera twist (mm/s, deg/s)", fontsize=9)
        row[1].legend(fontsize=6, ncol=2, loc="upper right")
        ve = np.array(o.trajectory.end_effector_twist).reshape(len(t), 6)
        for j, lab in enumerate(("vx", "vy", "vz")):
            row[2].plot(t, ve[:, j] * 1000, label=lab)
        row[2].set_title("end-effector linear velocity (mm/s), as Fig. 5b", fontsize=9)
        row[2].legend(fontsize=7, loc="upper right")
        for a in row:
            a.set_xlabel("time (s)")
            a.grid(alpha=0.3)
    return save(fig, path)


_TABLE_KEYS = (
    ("converged", "converged"),
    ("iterations", "iterations"),
    ("sim_time_s", "time (s)"),
    ("median_period_s", "loop period (s)"),
    ("final_feature_error_px", "final error (px)"),
    ("max_image_path_deviation_px", "image path deviation (px)"),
    ("cartesian_path_length_m", "end-effector path (m)"),
    ("end_effector_straight_distance_m", "straight distance (m)"),
    ("end_effector_max_deviation_from_line_m", "end-effector deviation from line (m)"),
    ("camera_path_length_m", "camera path (m)"),
    ("final_translation_error_m", "final camera position error (m)"),
    ("final_rotation_error_deg", "final camera rotation error (deg)"),
    ("image_processing_median_ms", "image processing (ms)"),
    ("law_median_ms", "law (ms)"),
)


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _period_note(runs: list[IbvsResult]) -> list[str]:
    """A warning when a run did not hold its control period (wall-time loops on a loaded machine):
    its iteration count then says more about the machine than about the law."""
    slow = [r for r in runs if r.figures.get("median_period_s", 0.0) > 1.2 * r.figures["period_s"]]
    if not slow:
        return []
    periods = ", ".join(f"{r.figures['depth']} {r.figures['median_period_s']:.3f} s" for r in runs)
    return [
        "",
        f"The loop did not hold its {runs[0].figures['period_s']} s period (median: {periods}): "
        "the iteration counts are not comparable between the runs.",
    ]


def write_comparison(out: Path, outcomes: dict[str, IbvsResult]) -> Path:
    """``compare.md``, ``compare.json`` and side-by-side plots of the three runs."""
    out.mkdir(parents=True, exist_ok=True)
    runs = list(outcomes.values())
    plot_image_trajectories(runs, out / "compare_image_trajectories.png")
    plot_paths(runs, out / "compare_end_effector_paths.png")
    plot_error_velocity(runs, out / "compare_error_velocity.png")
    names = list(outcomes)
    lines = [
        "# IBVS with depth per feature (seed 003): the three depth choices",
        "",
        "Paper: D-IBVS with depth per feature (Kinect) on a PA-10, sections 4-5. Start and goal "
        "features: equation (4); "
        f"gain lambda = {runs[0].figures['gain']}; control period {runs[0].figures['period_s']} s; "
        f"image {runs[0].figures['resolution'][0]}x{runs[0].figures['resolution'][1]}.",
        "",
        "| | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for key, label in _TABLE_KEYS:
        lines.append(f"| {label} | " + " | ".join(_fmt(outcomes[n].figures.get(key)) for n in names) + " |")
    lines += [
        "",
        "## The paper's findings in this simulation",
        "",
        *paper_findings(outcomes),
        *_period_note(runs),
        "",
        "## Image trajectories (start o, goal x, dotted: straight line)",
        "",
        "![image trajectories](compare_image_trajectories.png)",
        "",
        "## End-effector paths",
        "",
        "![end-effector paths](compare_end_effector_paths.png)",
        "",
        "## Feature error and velocities (Figure 5)",
        "",
        "![error and velocities](compare_error_velocity.png)",
        "",
        "Each run's own outputs (result.json, trajectory.json, plots) are in "
        + ", ".join(f"`{n}/`" for n in names)
        + ".",
        "",
    ]
    write_json(out / "compare.json", {n: o.figures for n, o in outcomes.items()})
    path = out / "compare.md"
    path.write_text("\n".join(lines))
    return path
