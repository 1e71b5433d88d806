"""Outputs of a dense servoing run: result.json, steps.json and figures like 5, 6 and 8 of the paper."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Any

import cv2
import matplotlib
import numpy as np

from depthservo.controllers.loop import RunResult
from depthservo.tools.experiments.base import write_json
from depthservo.tools.plotting import new_figure, save, show_depth


def write_result(out: Path, summary: dict[str, Any], result: RunResult) -> Path:
    write_json(out / "steps.json", [asdict(r) for r in result.records], indent=None)
    return write_json(out / "result.json", summary)


def plot_convergence(out: Path, result: RunResult) -> Path:
    """Figure 6: task error, translation error x/y/z, rotation error, velocities per iteration."""
    recs = result.records
    it = np.arange(len(recs))
    fig, ax = new_figure(2, 3, 13, 7)
    ax[0, 0].semilogy(it, [max(r.residual, 1e-12) if np.isfinite(r.residual) else np.nan for r in recs])
    ax[0, 0].set_title("task error |D (Z - Z*)| / sqrt(N)  (m)")
    if recs and recs[0].translation_error_xyz_m:
        t = np.array([r.translation_error_xyz_m for r in recs]) * 1000
        for i, lab in enumerate("xyz"):
            ax[0, 1].plot(it, t[:, i], label=f"t{lab}")
        ax[0, 1].set_title("translation error (mm)")
        ax[0, 1].legend()
        u = np.array([r.rotation_error_thetau_deg for r in recs])
        for i, lab in enumerate("xyz"):
            ax[0, 2].plot(it, u[:, i], label=f"θu{lab}")
        ax[0, 2].set_title("rotation error θu (deg)")
        ax[0, 2].legend()
    v = np.array([r.twist if r.twist else [np.nan] * 6 for r in recs]) if recs else np.zeros((0, 6))
    for i, lab in enumerate(("vx", "vy", "vz")):
        ax[1, 0].plot(it, v[:, i] * 1000 if len(v) else [], label=lab)
    ax[1, 0].set_title("camera linear velocity (mm/s)")
    ax[1, 0].legend()
    for i, lab in enumerate(("wx", "wy", "wz")):
        ax[1, 1].plot(it, np.degrees(v[:, 3 + i]) if len(v) else [], label=lab)
    ax[1, 1].set_title("camera angular velocity (deg/s)")
    ax[1, 1].legend()
    ax[1, 2].plot(it, [r.valid_fraction for r in recs], label="valid pixels")
    ax[1, 2].plot(it, [r.inlier_fraction for r in recs], label="kept by Tukey (of valid)")
    ax[1, 2].plot(it, [r.info.get("downweighted_fraction", np.nan) for r in recs], label="down-weighted")
    ax[1, 2].set_title("fractions")
    ax[1, 2].legend()
    for a in ax.flat:
        a.set_xlabel("iteration")
        a.grid(alpha=0.3)
    return save(fig, out / "convergence.png")


def plot_depth_maps(
    out: Path,
    reference: np.ndarray,
    initial: np.ndarray,
    final: np.ndarray,
    weights_initial: np.ndarray | None,
    weights_final: np.ndarray | None,
) -> Path:
    """Figures 5 and 8: desired/initial/final depth maps, difference images, M-estimator weights."""
    valid = reference[np.isfinite(reference) & (reference > 0)]
    lo, hi = (float(np.percentile(valid, 1)), float(np.percentile(valid, 99))) if valid.size else (0, 1)

    def diff(a: np.ndarray) -> np.ndarray:
        ok = (a > 0) & (reference > 0)
        return np.where(ok, a - reference, np.nan)

    fig, ax = new_figure(3, 3, 13, 10)
    show_depth(ax[0, 0], reference, "desired Z* (m)", lo, hi)
    show_depth(ax[0, 1], initial, "initial Z (m)", lo, hi)
    show_depth(ax[0, 2], final, "final Z (m)", lo, hi)
    d0, d1 = diff(initial), diff(final)
    r = float(np.nanpercentile(np.abs(d0), 95)) if np.isfinite(d0).any() else 0.1
    ax[1, 0].axis("off")
    _show_difference(ax[1, 1], d0, "initial Z - Z* (m)", r)
    _show_difference(ax[1, 2], d1, "final Z - Z* (m)", r)
    ax[2, 0].axis("off")
    for a, w, title in ((ax[2, 1], weights_initial, "initial Tukey weights"),
                        (ax[2, 2], weights_final, "final Tukey weights")):
        if w is None:
            a.axis("off")
            continue
        im = a.imshow(w, cmap="gray", vmin=0, vmax=1)
        a.set_title(title, fontsize=9)
        a.axis("off")
        a.figure.colorbar(im, ax=a, fraction=0.046, pad=0.02)
    return save(fig, out / "depth_maps.png")


def _show_difference(ax: Any, diff: np.ndarray, title: str, span: float) -> None:
    """A difference image, grey = 0 as in the paper's figures, white where a map has no value."""
    cm = matplotlib.colormaps["gray"].copy().with_extremes(bad="white")
    im = ax.imshow(diff, cmap=cm, vmin=-span, vmax=span)
    ax.set_title(title, fontsize=9)
    ax.axis("off")
    ax.figure.colorbar(im, ax=ax, fraction=0.046, pad=0.02)


def weight_image_u8(weights: np.ndarray) -> np.ndarray:
    """Tukey weights as an 8-bit grey image: black = discarded (weight 0 or pixel not used)."""
    w = np.nan_to_num(np.asarray(weights, dtype=np.float64), nan=0.0)
    return np.rint(np.clip(w, 0.0, 1.0) * 255.0).astype(np.uint8)


def write_figure8(out: Path, reference: np.ndarray, frames: dict[int, dict[str, Any]]) -> Path:
    """Figure 8 of the paper: depth map, M-estimator weights and Z - Z* at selected iterations
    (1-based; the last one is the final frame), plus each weight image as weights_NNNN.png."""
    its = sorted(frames)
    valid = reference[np.isfinite(reference) & (reference > 0)]
    lo, hi = (float(np.percentile(valid, 1)), float(np.percentile(valid, 99))) if valid.size else (0, 1)
    fig, ax = new_figure(3, len(its), 3.4 * len(its), 8.4)
    for col, it in enumerate(its):
        depth, weights = frames[it]["depth"], frames[it].get("weights")
        label = "final" if col == len(its) - 1 else f"iteration {it}"
        show_depth(ax[0, col], depth, f"Z, {label}", lo, hi)
        if weights is not None:
            cv2.imwrite(str(out / f"weights_{it:04d}.png"), weight_image_u8(weights))
            im = ax[1, col].imshow(np.nan_to_num(weights, nan=0.0), cmap="gray", vmin=0, vmax=1)
            ax[1, col].figure.colorbar(im, ax=ax[1, col], fraction=0.046, pad=0.02)
        ax[1, col].set_title(f"Tukey weights, {label}", fontsize=9)
        ax[1, col].axis("off")
        ok = (depth > 0) & (reference > 0)
        _show_difference(ax[2, col], np.where(ok, depth - reference, np.nan), f"Z - Z*, {label}", 0.1)
    return save(fig, out / "figure8.png")
