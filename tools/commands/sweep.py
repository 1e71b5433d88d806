"""``depthservo sweep CONFIG --starts N [--seed S] [rig options] [--out DIR]``: a basin sweep.

Runs the rig's experiment from N seeded starts (seeds S .. S + N - 1) in parallel processes and
writes sweep.json (success rate, false convergences, final-error percentiles, one row per start)
and basin.png (success against the initial errors, the start range drawn) into ``--out``. The
rig options are those of ``depthservo run CONFIG`` (``--law paper``, ``--start-range easy``,
``--occlusion``, ``--resolution`` ...). Exit status 1 when a run reported convergence that ground
truth refutes (a false convergence), else 0. The machinery is
:mod:`depthservo.tools.experiments.sweep`.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from depthservo.hal.config import load_rig
from depthservo.tools.commands.overrides import apply_overrides
from depthservo.tools.experiments.base import check_output_folder, experiment_for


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
    _refuse_per_run_observers(parser, rig_args)
    config = apply_overrides(config, rig_args, flags, args.config)
    out = rig_args.out if rig_args.out is not None else Path("out") / f"{config.name}_sweep"
    check_output_folder(out)
    sweep.check_sweepable(config, args.config)
    seed = rig_args.seed
    with _progress(rig_args.starts, rig_args.quiet) as on_row:
        rows = sweep.run_sweep(config, args.config, rig_args.starts, seed, rig_args.workers, on_row)
    summary = sweep.sweep_summary(rows)
    sweep.write_sweep(out, summary)
    experiment, _ = experiment_for(config, args.config)
    start_box = getattr(experiment, "start_box", None)
    box = start_box() if callable(start_box) else None
    sweep.plot_basin(out, rows, box, f"{config.name}: {len(rows)} starts")
    _print(summary, sweep.reason_counts(rows), out)
    return 1 if summary["false_converged"] else 0


def _refuse_per_run_observers(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """``--viewer``/``--record`` watch one run; a sweep runs many in other processes: refuse them."""
    given = [flag for flag, dest in (("--viewer", "viewer"), ("--viewer-save", "viewer_save"),
                                     ("--record", "record")) if getattr(args, dest, None) is not None]
    if given:
        parser.error(
            f"{', '.join(given)} watch a single run; a sweep runs its starts in parallel processes. "
            "Re-run the start you want to see with `depthservo run CONFIG --seed N "
            f"{given[0]} ...` (the sweep's seed column names it)."
        )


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


def _print(summary: dict[str, object], reasons: dict[str, int], out: Path) -> None:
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
    print(f"outputs in {out}/ (sweep.json, basin.png)")
