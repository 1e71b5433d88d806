"""Progress display of a running experiment (a step observer; the library never prints).

On a terminal: a rich progress bar over the iteration budget with the figures that matter
(status, residual, inliers, valid fraction and, in simulation, the true error). Elsewhere (a
pipe, a log file, CI): one plain line every ``every`` steps.
"""

from __future__ import annotations

import math
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from depthservo.controllers.base import LawOutput
from depthservo.controllers.loop import StepRecord


def _figures(record: StepRecord, out: LawOutput) -> str:
    truth = ""
    if math.isfinite(record.translation_error_m):
        truth = f"  |t| {record.translation_error_m * 1000:7.2f} mm  |r| {record.rotation_error_deg:6.3f} deg"
    phase = f" {out.info['phase']:7s}" if "phase" in out.info else ""
    return (
        f"{phase} {record.status:<14} residual {record.residual:9.3g}"
        f"  inliers {record.inlier_fraction:4.2f}  valid {record.valid_fraction:4.2f}{truth}"
    )


class ProgressPrinter:
    """Every ``every`` steps: iteration, status, residual, inliers and (in simulation) the true error."""

    def __init__(self, every: int = 10) -> None:
        self.every = every

    def __call__(self, record: StepRecord, out: LawOutput, measurement: Any) -> None:
        if record.iteration % self.every:
            return
        print(f"  it {record.iteration:4d}{_figures(record, out)}", flush=True)

    def close(self) -> None:
        pass


class ProgressBar:
    """A rich progress bar over ``total`` iterations (unknown total: a running count)."""

    def __init__(self, total: int | None = None, console: Console | None = None) -> None:
        self.progress = Progress(
            TextColumn("[bold]servo"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
            TextColumn("{task.fields[figures]}"), console=console, transient=False,
        )
        self.task = self.progress.add_task("servo", total=total, figures="")
        self.progress.start()

    def __call__(self, record: StepRecord, out: LawOutput, measurement: Any) -> None:
        self.progress.update(self.task, completed=record.iteration + 1, figures=_figures(record, out))

    def close(self) -> None:
        self.progress.stop()


def progress_display(
    total: int | None = None, console: Console | None = None
) -> ProgressBar | ProgressPrinter:
    """A bar on a terminal, plain lines otherwise."""
    console = console or Console()
    return ProgressBar(total, console) if console.is_terminal else ProgressPrinter()
