"""Matplotlib helpers shared by the command-line reports (headless Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure


def new_figure(rows: int, cols: int, width: float = 11.0, height: float = 7.0) -> tuple[Figure, np.ndarray]:
    fig, axes = plt.subplots(rows, cols, figsize=(width, height), squeeze=False)
    return fig, axes


def save(fig: Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def show_depth(ax: Axes, depth: np.ndarray, title: str, vmin: float | None = None,
               vmax: float | None = None, cmap: str = "viridis") -> None:
    """Depth image with invalid pixels (0 / NaN) shown in white."""
    shown = np.where(np.isfinite(depth) & (depth > 0), depth, np.nan)
    cm = matplotlib.colormaps[cmap].copy()
    cm = cm.with_extremes(bad="white")
    im = ax.imshow(shown, cmap=cm, vmin=vmin, vmax=vmax)
    ax.set_title(title, fontsize=9)
    ax.axis("off")
    ax.figure.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
