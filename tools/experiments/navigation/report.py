"""Outputs of a seed-004 run: result.json, trace.json, figures 5 and 6 of the paper, the PLY map."""

from __future__ import annotations

import math
from dataclasses import asdict
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from depthservo.tools.experiments.base import write_json
from depthservo.tools.experiments.navigation.metrics import NavigationResult

LABELS = {
    "encoders": "encoders only",
    "encoders_imu": "encoders + IMU",
    "no_dvg": "filter without DVG",
    "full": "full filter (DVG)",
    "normals_dvg": "filter, normals DVG",
}


def write_outputs(
    result: NavigationResult, out_dir: Path, map_points: NDArray[np.float64] | None, plots: bool = True
) -> list[Path]:
    """result.json, trace.json, map.ply and (with ``plots``) heading.png, trajectories.png, map.png."""
    files = [
        write_json(out_dir / "result.json", result.summary()),
        write_json(out_dir / "trace.json", [asdict(r) for r in result.rows], indent=None),
    ]
    if map_points is not None and len(map_points):
        files.append(write_ply(out_dir / "map.ply", map_points))
    if plots and result.rows:
        files += plot_figures(result, out_dir, map_points)
    return files


def write_ply(path: Path, points: NDArray[np.float64]) -> Path:
    """Binary little-endian PLY of the points, coloured by height (blue low, red high)."""
    pts = np.asarray(points, dtype=np.float32)
    z = pts[:, 2]
    span = max(float(z.max() - z.min()), 1e-6)
    h = (z - z.min()) / span
    rgb = np.stack([255 * h, 80 + 0 * h, 255 * (1 - h)], axis=1).astype(np.uint8)
    vertex = np.empty(
        len(pts),
        dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")],
    )
    vertex["x"], vertex["y"], vertex["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    vertex["red"], vertex["green"], vertex["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment depthservo seed-004 map (full filter trajectory)\n"
        f"element vertex {len(pts)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(vertex.tobytes())
    return path


def plot_figures(
    result: NavigationResult, out_dir: Path, map_points: NDArray[np.float64] | None
) -> list[Path]:
    from depthservo.tools.plotting import new_figure, save

    rows = [r for r in result.rows if r.poses]
    files = []
    dist = np.array([r.distance for r in rows])
    fig, ax = new_figure(2, 1, 10.0, 7.5)
    a = ax[0, 0]
    truth = np.unwrap([r.truth[2] for r in rows])
    a.plot(dist, np.degrees(truth), color="k", lw=1.0, label="ground truth")
    imu = np.array([r.imu_heading for r in rows])
    a.plot(dist, np.degrees(imu), color="tab:blue", lw=1.0, label="IMU (gyro integrated)")
    dvg = np.array([r.vp_heading if r.vp_used == "used" else math.nan for r in rows])
    dvg = np.where(
        np.isfinite(dvg), np.degrees(truth + np.arctan2(np.sin(dvg - truth), np.cos(dvg - truth))), np.nan
    )
    a.plot(dist, dvg, ".", color="tab:red", ms=2.5, label="DVG (paper)")
    a.set_xlabel("distance travelled (m)")
    a.set_ylabel("heading (deg)")
    a.set_title("Fig. 5: robot heading from the DVG and the IMU (DVG gaps at the turns)")
    a.legend(fontsize=8)
    a.grid(alpha=0.3)
    a = ax[1, 0]

    def err(values: np.ndarray) -> np.ndarray:
        return np.degrees(np.arctan2(np.sin(values - truth), np.cos(values - truth)))

    a.plot(dist, err(imu), color="tab:blue", lw=1.0, label="IMU - truth")
    a.plot(
        dist,
        err(np.radians(np.where(np.isfinite(dvg), dvg, np.nan))),
        ".",
        color="tab:red",
        ms=2.5,
        label="DVG - truth",
    )
    if "full" in result.methods:
        a.plot(
            dist,
            err(np.array([r.poses["full"][2] for r in rows])),
            color="k",
            lw=1.0,
            label="full filter - truth",
        )
    a.set_xlabel("distance travelled (m)")
    a.set_ylabel("heading error (deg)")
    a.set_ylim(-5, 5)
    a.legend(fontsize=8)
    a.grid(alpha=0.3)
    files.append(save(fig, out_dir / "heading.png"))

    fig, ax = new_figure(1, 1, 8.0, 6.5)
    a = ax[0, 0]
    a.plot([r.truth[0] for r in rows], [r.truth[1] for r in rows], color="k", lw=2.0, label="ground truth")
    for m in result.methods:
        err = result.end_error_m.get(m, math.nan)
        a.plot(
            [r.poses[m][0] for r in rows],
            [r.poses[m][1] for r in rows],
            lw=1.0,
            label=f"{LABELS.get(m, m)} (end {err:.2f} m)",
        )
    a.plot([rows[0].truth[0]], [rows[0].truth[1]], "o", color="k")
    a.set_aspect("equal")
    a.set_xlabel("x (m)")
    a.set_ylabel("y (m)")
    a.set_title(f"Fig. 6d: trajectories, {result.distance_m:.1f} m")
    a.legend(fontsize=7)
    a.grid(alpha=0.3)
    files.append(save(fig, out_dir / "trajectories.png"))

    if map_points is not None and len(map_points):
        fig, ax = new_figure(1, 1, 8.0, 6.5)
        a = ax[0, 0]
        sel = map_points[:, 2] > 0.1  # walls and objects (not the floor), seen from above
        a.scatter(map_points[sel, 0], map_points[sel, 1], s=0.3, c=map_points[sel, 2], cmap="viridis")
        a.plot(
            [r.poses.get("full", r.truth)[0] for r in rows],
            [r.poses.get("full", r.truth)[1] for r in rows],
            color="tab:red",
            lw=0.8,
            label="estimated trajectory",
        )
        a.set_aspect("equal")
        a.set_title("Fig. 6a-c: depth points placed with the estimated trajectory (plan view)")
        a.legend(fontsize=8)
        files.append(save(fig, out_dir / "map.png"))
    return files
