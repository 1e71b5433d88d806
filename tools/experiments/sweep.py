"""Basin sweeps: one experiment run from N seeded starts in parallel processes, and its figures.

Generic over experiments (:mod:`depthservo.tools.experiments.catalog`) that

* have a ``seed`` field in their ``Params`` (the start of run i is drawn with seed S + i; the
  simulation's seed follows, so each run also gets its own sensor noise), and
* return a result whose ``summary()`` holds :data:`ROW_FIELDS`: ``converged`` (what the stop rule
  decided from what the law could see), ``success`` (ground truth), ``reason``, ``iterations`` and
  the initial and final ground-truth errors. ``initial_rotation_max_component_deg`` is optional
  (the basin figure's second panel).

An experiment may also offer ``start_box() -> ((t_min, t_max) m, (r_min, r_max) deg, label)``: the
start range drawn on the basin figure (seed 000 draws the paper's range). An experiment that
compares variants of its rig (scenes, modes, a parameter study) offers a plan: ``sweep_plan(config,
source) -> {name: RigConfig}`` (each variant swept from the same seeds, :func:`run_plan`),
``sweep_report({name: rows}) -> sweep.json`` (it should hold :data:`SUMMARY_FIELDS` of its
headline rows, and may name their variants in ``totals_of``) and ``plot_sweep(out, report,
{name: rows}, box, title) -> [paths]`` (seed 001: layouts x two-phase / dense alone, and the
switch-threshold study).

Each start runs in a child process (``spawn``: a fresh pybullet client, nothing inherited), up to
the number of cores at a time, without writing per-run outputs; a run that raises a
DepthServoError (an unreachable start...) becomes a row with reason ``error`` (a failure).
:func:`sweep_summary` gives ``sweep.json``: exactly :data:`SUMMARY_FIELDS` plus ``rows`` (one per
start, ordered by seed: the run's summary plus ``false_converged`` = converged and not success).
:func:`plot_basin` draws ``basin.png``.

:func:`run_sweep` sweeps a rig's experiment (``depthservo sweep CONFIG --starts N --seed S``,
tools/commands/sweep.py); :func:`run_parallel` is the part that knows nothing of rigs: any
picklable ``job(seed) -> row`` with the row fields above (the real-data check of seed 000,
``depthservo bench dense-cloud``, uses it). To sweep another experiment (e.g. seed 001), give it
a seeded Params, a result with those fields and, optionally, ``start_box()``.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import math
import multiprocessing
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from depthservo.hal.config import RigConfig, parse_rig
from depthservo.hal.errors import ConfigError, DepthServoError
from depthservo.tools.experiments.base import RunContext, experiment_for, jsonable, write_json
from depthservo.tools.experiments.watch import Watch, watch_observers

log = logging.getLogger(__name__)

#: What a row must hold (from the experiment result's summary()).
ROW_FIELDS = (
    "converged",
    "success",
    "reason",
    "iterations",
    "initial_translation_error_m",
    "initial_rotation_error_deg",
    "final_translation_error_m",
    "final_rotation_error_deg",
)
#: The keys of sweep.json besides ``rows`` (issue 12).
SUMMARY_FIELDS = (
    "runs",
    "success_rate",
    "false_converged",
    "median_final_translation_mm",
    "p95_final_translation_mm",
    "median_final_rotation_deg",
    "p95_final_rotation_deg",
    "median_iterations",
)

Row = dict[str, Any]


def check_sweepable(config: RigConfig, source: str = "<rig>") -> None:
    """A typed error unless the rig's experiment can be swept (a ``seed`` in its Params)."""
    _, params = experiment_for(config, source)
    if "seed" not in type(params).model_fields:
        name = config.experiment.type if config.experiment is not None else "servo"
        raise ConfigError(
            source, "experiment.type",
            f"experiment {name!r} has no seed parameter: a sweep needs seeded starts",
        )


def seeded_config(config: RigConfig, seed: int, source: str = "<rig>") -> RigConfig:
    """The rig with the experiment's and the simulation's seed set to ``seed``."""
    data = config.model_dump(mode="json")
    if data.get("simulation") is not None:
        data["simulation"]["seed"] = seed
    experiment = data.get("experiment") or {"type": "servo", "params": {}}
    experiment["params"] = {**(experiment.get("params") or {}), "seed": seed}
    data["experiment"] = experiment
    return parse_rig(data, source)


def run_start(config_data: Mapping[str, Any], source: str, seed: int, watch: Watch | None = None) -> Row:
    """One start of an experiment sweep (in a child process): the run's summary as a row.
    ``watch``: the viewer / recording of the sweep, with this start's own files and recording."""
    config = seeded_config(parse_rig(dict(config_data), source), seed, source)
    experiment, _ = experiment_for(config, source)
    with watch_observers((watch or Watch()).for_start(seed), experiment, config) as observers:
        summary = dict(experiment.run(RunContext(config, source, None, observers)).summary())
    missing = [k for k in ROW_FIELDS if k not in summary]
    if missing:
        raise ConfigError(source, "experiment.type", f"its result has no {', '.join(missing)}: not sweepable")
    return summary


def default_workers(starts: int) -> int:
    """Processes of a sweep: one per core (os.sched_getaffinity), at most one per start."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, starts))


def _job(job: Callable[[int], Mapping[str, Any]], seed: int) -> Row:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    try:
        row = dict(job(seed))
    except DepthServoError as exc:  # a start that cannot run (unreachable, bad data): a failure
        log.warning("sweep start %d failed: %s", seed, exc)
        row = {"converged": False, "success": False, "reason": "error", "detail": str(exc), "iterations": 0}
    row["seed"] = seed
    row["false_converged"] = bool(row.get("converged")) and not bool(row.get("success"))
    return dict(jsonable(row))


def run_parallel(
    job: Callable[[int], Mapping[str, Any]],
    seeds: Iterable[int],
    workers: int | None = None,
    on_row: Callable[[Row], None] | None = None,
) -> list[Row]:
    """``job(seed)`` for every seed in up to ``workers`` child processes (``spawn``; ``job`` must
    be picklable: a module-level function or a partial of one); rows (the job's mapping plus
    ``seed`` and ``false_converged``; reason ``error`` when the job raised a DepthServoError)
    ordered by seed. ``on_row`` sees each row as it arrives."""
    seeds = list(seeds)
    rows: list[Row] = []
    n = workers or default_workers(len(seeds))
    with cf.ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(_job, job, s) for s in seeds]
        try:
            for future in cf.as_completed(futures):
                row = future.result()
                rows.append(row)
                if on_row is not None:
                    on_row(row)
        except BaseException:
            for f in futures:
                f.cancel()
            raise
    return sorted(rows, key=lambda r: int(r["seed"]))


def run_sweep(
    config: RigConfig,
    source: str,
    starts: int,
    seed: int | None = None,
    workers: int | None = None,
    on_row: Callable[[Row], None] | None = None,
    watch: Watch | None = None,
) -> list[Row]:
    """The rig's experiment from ``starts`` seeded starts (seeds seed, seed + 1, ...; default: the
    rig's experiment seed) in parallel (:func:`run_parallel`). Rows by seed. ``watch``: each
    start's viewer recording and bag (:meth:`Watch.for_start`)."""
    check_sweepable(config, source)
    if starts < 1:
        raise ConfigError(source, "--starts", f"need at least one start, got {starts}")
    if seed is None:
        _, params = experiment_for(config, source)
        seed = int(getattr(params, "seed", 0))
    job = partial(run_start, config.model_dump(mode="json"), source, watch=watch)
    return run_parallel(job, range(seed, seed + starts), workers, on_row)


def sweep_plan(experiment: Any, config: RigConfig, source: str = "<rig>") -> dict[str, RigConfig] | None:
    """The experiment's variants of the rig (its ``sweep_plan``), or None: the rig alone."""
    plan = getattr(experiment, "sweep_plan", None)
    return dict(plan(config, source)) if callable(plan) else None


def run_plan(
    plan: Mapping[str, RigConfig],
    source: str,
    starts: int,
    seed: int | None = None,
    workers: int | None = None,
    on_row: Callable[[Row], None] | None = None,
    watch: Watch | None = None,
) -> dict[str, list[Row]]:
    """Every variant of a plan from the same ``starts`` seeded starts (:func:`run_sweep`, variant
    after variant); rows by variant, each variant's by seed."""
    return {
        name: run_sweep(config, source, starts, seed, workers, on_row, _variant_watch(watch, name))
        for name, config in plan.items()
    }


def _variant_watch(watch: Watch | None, variant: str) -> Watch | None:
    """A plan variant's files in their own folder (``DIR/<variant>/seed_N``, ``<variant>_run.rrd``)."""
    if watch is None:
        return None
    safe = variant.replace("/", "_")
    save = watch.viewer_save.with_name(f"{safe}_{watch.viewer_save.name}") if watch.viewer_save else None
    return replace(watch, viewer_save=save, record=watch.record / safe if watch.record else None)


def _finite(rows: Sequence[Row], key: str, scale: float = 1.0) -> np.ndarray:
    values = [r.get(key) for r in rows]
    return np.array([float(v) * scale for v in values if v is not None and math.isfinite(float(v))])


def _stat(values: np.ndarray, q: float) -> float | None:
    return float(np.percentile(values, q)) if values.size else None


def sweep_summary(rows: Sequence[Row]) -> dict[str, Any]:
    """sweep.json: :data:`SUMMARY_FIELDS` over all rows (percentiles over the runs with a final
    error, failures included), then the rows."""
    runs = len(rows)
    t_mm = _finite(rows, "final_translation_error_m", 1000.0)
    r_deg = _finite(rows, "final_rotation_error_deg")
    its = _finite(rows, "iterations")
    return {
        "runs": runs,
        "success_rate": sum(bool(r.get("success")) for r in rows) / runs if runs else None,
        "false_converged": sum(bool(r.get("false_converged")) for r in rows),
        "median_final_translation_mm": _stat(t_mm, 50),
        "p95_final_translation_mm": _stat(t_mm, 95),
        "median_final_rotation_deg": _stat(r_deg, 50),
        "p95_final_rotation_deg": _stat(r_deg, 95),
        "median_iterations": _stat(its, 50),
        "rows": list(rows),
    }


def reason_counts(rows: Sequence[Row]) -> dict[str, int]:
    """How many runs ended for each reason (for the printout)."""
    counts: dict[str, int] = {}
    for r in rows:
        counts[str(r.get("reason"))] = counts.get(str(r.get("reason")), 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: -kv[1]))


def write_sweep(out: Path, summary: Mapping[str, Any]) -> Path:
    return write_json(out / "sweep.json", summary)


def plot_basin(
    out: Path,
    rows: Sequence[Row],
    box: tuple[tuple[float, float], tuple[float, float], str] | None = None,
    title: str = "",
) -> Path:
    """basin.png: success (colour) against the initial rotation and translation error, with the
    start range ``box`` ((t_min, t_max) m, (r_min, r_max) deg, label) drawn. Panel (a): the rotation
    angle; panel (b), when the rows have it: the largest theta-u component (the paper's axes)."""
    from matplotlib.patches import Rectangle

    from depthservo.tools.plotting import new_figure, save

    with_component = any(r.get("initial_rotation_max_component_deg") is not None for r in rows)
    keys = [("initial_rotation_error_deg", "initial rotation angle (deg)")]
    if with_component:
        keys.append(("initial_rotation_max_component_deg", "largest initial θu component (deg)"))
    fig, axes = new_figure(1, len(keys), 6.0 * len(keys), 5.6)
    kinds: tuple[tuple[str, Callable[[Row], bool], str, str], ...] = (
        ("success", lambda r: bool(r.get("success")), "tab:green", "o"),
        ("failure, reported", lambda r: not r.get("success") and not r.get("converged"), "tab:red", "x"),
        ("false converged", lambda r: bool(r.get("false_converged")), "black", "*"),
    )
    for ax, (key, label) in zip(axes[0], keys, strict=True):
        if box is not None:
            (t0, t1), (r0, r1), box_label = box
            ax.add_patch(Rectangle((r0, t0 * 1000), r1 - r0, (t1 - t0) * 1000, fill=False, ls="--",
                                   color="tab:blue", label=box_label))
        for name, pick, colour, marker in kinds:
            sel = [r for r in rows if pick(r) and r.get(key) is not None
                   and r.get("initial_translation_error_m") is not None]
            if sel:
                ax.scatter([r[key] for r in sel], [r["initial_translation_error_m"] * 1000 for r in sel],
                           c=colour, marker=marker, s=36, label=f"{name} ({len(sel)})")
        ax.set_xlabel(label)
        ax.set_ylabel("initial translation error |t| (mm)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2, frameon=False)
        ax.set_xlim(left=0)
        ax.set_ylim(bottom=0)
    if title:
        fig.suptitle(title, fontsize=10)
    return save(fig, out / "basin.png")
