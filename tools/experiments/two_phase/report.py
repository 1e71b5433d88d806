"""The phase timeline of a seed-001 run: phases, salient matches and errors per iteration."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.patches import Patch

from depthservo.controllers.loop import RunResult
from depthservo.tools.experiments.two_phase.metrics import phase_of
from depthservo.tools.plotting import new_figure, save

PHASE_COLOURS = {"search": "#f4c7c3", "targeted": "#fce8b2", "dense": "#b7e1cd"}


def _bands(ax: Axes, phases: list[str]) -> None:
    start = 0
    for i in range(1, len(phases) + 1):
        if i == len(phases) or phases[i] != phases[start]:
            ax.axvspan(start - 0.5, i - 0.5, color=PHASE_COLOURS[phases[start]], lw=0)
            start = i


def plot_phase_timeline(out: Path, result: RunResult, dense_only: bool = False) -> Path:
    """phase_timeline.png: phase bands (search / targeted / dense) under the salient matches and
    inliers, the ground-truth errors, and the switch criterion and dense residual per iteration."""
    recs = result.records
    it = np.arange(len(recs))
    phases = [phase_of(r, dense_only) for r in recs]
    fig, ax = new_figure(3, 1, 11, 9)
    top, mid, low = ax[0, 0], ax[1, 0], ax[2, 0]
    for a in (top, mid, low):
        _bands(a, phases)
        a.grid(alpha=0.3)
        a.set_xlim(-0.5, max(len(recs) - 0.5, 0.5))

    def info(key: str) -> np.ndarray:
        return np.array([r.info.get(key, np.nan) for r in recs], dtype=float)

    top.plot(it, info("salient_matches"), label="salient matches", color="tab:blue")
    top.plot(it, info("inliers"), label="consistent (RANSAC inliers)", color="tab:green")
    top.set_ylabel("matches")
    handles = [Patch(color=c, label=f"{p} mode") for p, c in PHASE_COLOURS.items()]
    top.legend(handles=[*top.get_legend_handles_labels()[0], *handles], fontsize=8, ncol=5, loc="upper left")
    top.set_title("phases and salient matches per iteration")
    t = np.array([r.translation_error_m for r in recs]) * 1000
    r_deg = np.array([r.rotation_error_deg for r in recs])
    mid.semilogy(it, t, color="tab:red", label="|t| (mm)")
    mid.semilogy(it, r_deg, color="tab:purple", label="rotation (deg)")
    mid.set_title("ground-truth error")
    mid.legend(fontsize=8)
    low.semilogy(it, info("displacement"), color="tab:orange", label="median match displacement (px / f)")
    low.semilogy(it, [r.residual if np.isfinite(r.residual) else np.nan for r in recs], color="tab:gray",
                 label="dense residual (m)")
    low.set_title("switch criterion and phase-two residual")
    low.set_xlabel("iteration")
    low.legend(fontsize=8)
    return save(fig, out / "phase_timeline.png")
