"""``depthservo sweep CONFIG --starts N [--seed S] [rig options] [--out DIR]``: a basin sweep.

Runs the rig's experiment from N seeded starts (seeds S .. S + N - 1) in parallel processes and
writes sweep.json (success rate, false convergences, final-error percentiles, one row per start)
and basin.png (success against the initial errors, the start range drawn) into ``--out``. The
rig options are those of ``depthservo run CONFIG`` (``--law paper``, ``--start-range easy``,
``--occlusion``, ``--resolution`` ...). An experiment with a sweep plan runs each of its variants
from the same starts (seed 001: the grasp layouts x two-phase / dense alone, ``--sweep-layouts``,
``--sweep-switch-thresholds 0.01,0.03,0.1`` for the threshold study) and writes its own report
and figures. Exit status 1 when a run reported convergence that ground truth refutes (a false
convergence), else 0. ``--viewer rerun`` shows every start as its own recording in one Rerun
viewer; ``--viewer-save FILE.rrd`` and ``--record DIR`` write one file / bag per start
(``FILE_seed<N>.rrd``, ``DIR/seed_<N>``). The machinery is
:mod:`depthservo.tools.experiments.sweep`.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from depthservo.hal.config import load_rig
from depthservo.tools.commands.observers import watch_from_args
from depthservo.tools.commands.overrides import apply_overrides
from depthservo.tools.experiments.base import check_output_folder, experiment_for
from depthservo.tools.experiments.watch import Watch


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "sweep",
        help="run a rig's experiment from N seeded starts in parallel; sweep.json and basin.png",
        description=__doc__.strip().splitlines()[0] + " Options after CONFIG: see "
        "`depthservo sweep CONFIG --help`.",
        add_help=False,
    )
    p.add_argument("config", nargs="?", metavar="CONFIG", help="rig YAML file")
    p.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    p.set_defaults(func=run, _parser=p)


def run(args: argparse.Namespace) -> int:
    from depthservo.tools.commands.run import rig_parser
    from depthservo.tools.experiments import sweep

    if args.config in (None, "-h", "--help"):
        args._parser.print_help()
        return 0 if args.config else 2
    config = load_rig(args.config)
    parser, flags = rig_parser(config, f"depthservo sweep {args.config}")
    parser.add_argument("--starts", type=int, default=50, help="number of seeded starts (default 50)")
    parser.add_argument("--workers", type=int, default=None, help="parallel processes (default: the cores)")
    rig_args = parser.parse_args(args.rest)
    watch = _sweep_watch(rig_args)
    config = apply_overrides(config, rig_args, flags, args.config)
    out = rig_args.out if rig_args.out is not None else Path("out") / f"{config.name}_sweep"
    check_output_folder(out)
    sweep.check_sweepable(config, args.config)
    seed = rig_args.seed
    experiment, _ = experiment_for(config, args.config)
    start_box = getattr(experiment, "start_box", None)
    box = start_box() if callable(start_box) else None
    plan = sweep.sweep_plan(experiment, config, args.config)
    if plan is not None:
        return _run_plan(experiment, plan, args.config, rig_args, seed, out, box, config.name, watch)
    with _progress(rig_args.starts, rig_args.quiet) as on_row:
        rows = sweep.run_sweep(config, args.config, rig_args.starts, seed, rig_args.workers, on_row, watch)
    summary = sweep.sweep_summary(rows)
    sweep.write_sweep(out, summary)
    sweep.plot_basin(out, rows, box, f"{config.name}: {len(rows)} starts")
    _print(summary, sweep.reason_counts(rows), out)
    return 1 if summary["false_converged"] else 0


def _run_plan(
    experiment: Any, plan: dict[str, Any], source: str, rig_args: argparse.Namespace, seed: int | None,
    out: Path, box: Any, name: str, watch: Watch | None = None,
) -> int:
    """An experiment's sweep plan: its variants from the same starts, its report and figures."""
    from depthservo.tools.experiments import sweep

    with _progress(rig_args.starts * len(plan), rig_args.quiet) as on_row:
        by_variant = sweep.run_plan(plan, source, rig_args.starts, seed, rig_args.workers, on_row, watch)
    summary = experiment.sweep_report(by_variant)
    sweep.write_sweep(out, summary)
    title = f"{name}: {rig_args.starts} starts x {len(plan)} variants"
    figures = experiment.plot_sweep(out, summary, by_variant, box, title)
    all_rows = [r for rows in by_variant.values() for r in rows]
    totals_of = summary.get("totals_of") or list(by_variant)
    totals = [r for name in totals_of for r in by_variant[name]]
    print(f"totals over {', '.join(totals_of)}:")
    _print(summary, sweep.reason_counts(totals), out, [p.name for p in figures])
    for variant, figures_of in summary.get("variants", {}).items():
        print(
            f"  {variant}: success {_fmt(figures_of.get('success_rate'))}, false converged "
            f"{figures_of.get('false_converged')}, median final "
            f"{_fmt(figures_of.get('median_final_translation_mm'), ' mm')} / "
            f"{_fmt(figures_of.get('median_final_rotation_deg'), ' deg')}, median iterations "
            f"{_fmt(figures_of.get('median_iterations'))}; ends: "
            + ", ".join(f"{k} {v}" for k, v in sweep.reason_counts(by_variant[variant]).items())
        )
        extra = {k: v for k, v in figures_of.items() if k not in sweep.SUMMARY_FIELDS and k != "rows"}
        if extra:
            print("    " + ", ".join(f"{k} {_fmt(v)}" for k, v in extra.items()))
    false_converged = sum(bool(r.get("false_converged")) for r in all_rows)
    return 1 if false_converged else 0


def _sweep_watch(args: argparse.Namespace) -> Watch | None:
    """The viewer and recording flags for every start: each start its own Rerun recording (one live
    viewer shows them side by side), ``FILE_seed<N>.rrd`` and ``DIR/seed_<N>``."""
    watch = watch_from_args(args)
    watch.check_paths()
    if watch.viewer or watch.viewer_save is not None:
        from depthservo.tools.viewer import load_rerun

        load_rerun()  # the viewer extra missing: say so now, not once per start
    return watch if watch.any else None


@contextmanager
def _progress(total: int, quiet: bool) -> Iterator[Callable[[dict[str, Any]], None] | None]:
    """A rich progress bar over the starts (nothing with --quiet); yields the row callback."""
    if quiet:
        yield None
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    counts = {"done": 0, "success": 0}
    with Progress(
        TextColumn("sweep"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[status]}"),
        TimeElapsedColumn(),
    ) as bar:
        task = bar.add_task("sweep", total=total, status="")

        def on_row(row: dict[str, Any]) -> None:
            counts["done"] += 1
            counts["success"] += bool(row.get("success"))
            bar.update(task, advance=1, status=f"{counts['success']}/{counts['done']} success")

        yield on_row


def _fmt(value: object, unit: str = "") -> str:
    return "n/a" if value is None else f"{value:.3g}{unit}" if isinstance(value, float) else f"{value}{unit}"


def _print(
    summary: dict[str, object], reasons: dict[str, int], out: Path,
    figures: list[str] | None = None,
) -> None:
    print(
        f"{summary['runs']} runs: success rate {_fmt(summary['success_rate'])}, "
        f"false converged {summary['false_converged']}; ends: "
        + ", ".join(f"{k} {v}" for k, v in reasons.items())
    )
    print(
        f"  final translation median {_fmt(summary['median_final_translation_mm'], ' mm')}, "
        f"p95 {_fmt(summary['p95_final_translation_mm'], ' mm')}; rotation median "
        f"{_fmt(summary['median_final_rotation_deg'], ' deg')}, "
        f"p95 {_fmt(summary['p95_final_rotation_deg'], ' deg')}; "
        f"median iterations {_fmt(summary['median_iterations'])}"
    )
    print(f"outputs in {out}/ (sweep.json, {', '.join(figures or ['basin.png'])})")
