"""The seed-001 sweep: N seeded starts per scene layout, the two-phase controller and the dense law
alone on the same starts, per-phase iteration counts and search time (``depthservo sweep``).

A plan (:func:`sweep_variants`) is one rig per (layout, mode): the grasp scene's ``layout``
(thesis sec. 4.3.2 / 5.3: ``poster``, ``plain``, ``one_object``, ``two_objects``, ``cluttered``)
and ``two_phase`` or ``dense_only`` (phase two alone, the dense controller's budget), all from the
same seeds, so start i is the same pose in every variant of a layout. :func:`variant_summary`
adds to the generic sweep figures (:func:`depthservo.tools.experiments.sweep.sweep_summary`) what
the two phases did: the fraction of starts with the target out of view, the success rate among
them, and medians of the search, targeted and dense iterations and of the search time.
:func:`plot_scenes` draws ``scenes.png``: success rates per layout, two-phase beside dense alone.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from depthservo.hal.config import RigConfig, parse_rig
from depthservo.hal.errors import ConfigError
from depthservo.sim_backends.scenes.grasp import LAYOUTS

MODES = ("two_phase", "dense_only")
Row = dict[str, Any]


def layouts_of(text: str, source: str = "<rig>") -> tuple[str, ...]:
    """``all`` or a comma-separated list of grasp layouts."""
    if text.strip() == "all":
        return LAYOUTS
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    unknown = [n for n in names if n not in LAYOUTS]
    if unknown or not names:
        raise ConfigError(
            source, "experiment.params.sweep_layouts",
            f"unknown layouts {unknown or text!r} (known: all, {', '.join(LAYOUTS)})",
        )
    return names


def sweep_variants(config: RigConfig, source: str = "<rig>") -> dict[str, RigConfig]:
    """``layout/mode`` -> the rig of that variant (see the module doc)."""
    if config.experiment is None:
        raise ConfigError(source, "experiment", "the two-phase sweep needs the rig's experiment section")
    params = dict(config.experiment.params)
    layouts = layouts_of(str(params.get("sweep_layouts", "all")), source)
    modes = MODES if params.get("sweep_dense_beside", True) else MODES[:1]
    data = config.model_dump(mode="json")
    if (data.get("simulation") or {}).get("scene") not in ("grasp", "001"):
        raise ConfigError(source, "simulation.scene", "the two-phase sweep varies the grasp scene's layout")
    out: dict[str, RigConfig] = {}
    for layout in layouts:
        for mode in modes:
            sim, exp = dict(data["simulation"]), dict(data["experiment"])
            sim["options"] = {**(sim.get("options") or {}), "layout": layout}
            exp["params"] = {**(exp.get("params") or {}), "dense_only": mode == "dense_only"}
            out[f"{layout}/{mode}"] = parse_rig({**data, "simulation": sim, "experiment": exp}, source)
    return out


def _median(rows: Sequence[Row], key: str) -> float | None:
    values = [float(r[key]) for r in rows if r.get(key) is not None]
    return float(np.median(values)) if values else None


def phase_figures(rows: Sequence[Row]) -> dict[str, Any]:
    """What the phases did over a variant's rows (the two-phase fields of the rows)."""
    out_of_view = [r for r in rows if r.get("target_in_view_at_start") is False]
    n = len(rows)
    return {
        "out_of_view_fraction": len(out_of_view) / n if n else None,
        "success_rate_out_of_view": (
            sum(bool(r.get("success")) for r in out_of_view) / len(out_of_view) if out_of_view else None
        ),
        "median_search_iterations_out_of_view": _median(out_of_view, "search_iterations"),
        "median_search_time_s_out_of_view": _median(out_of_view, "search_time_s"),
        "max_search_time_s": max((float(r.get("search_time_s") or 0.0) for r in rows), default=None),
        "median_targeted_iterations": _median(rows, "targeted_iterations"),
        "median_dense_iterations": _median(rows, "dense_iterations"),
        "median_phase_switch_iteration": _median(rows, "phase_switch_iteration"),
    }


def variant_summary(rows: Sequence[Row]) -> dict[str, Any]:
    """The generic sweep figures of a variant plus :func:`phase_figures`."""
    from depthservo.tools.experiments.sweep import sweep_summary

    summary = sweep_summary(rows)
    body = {k: v for k, v in summary.items() if k != "rows"}
    return {**body, **phase_figures(rows), "rows": summary["rows"]}


def sweep_report(variants: Mapping[str, Sequence[Row]]) -> dict[str, Any]:
    """sweep.json of a plan: the totals of the two-phase variants (the acceptance figures: all
    layouts together), then one summary per variant."""
    from depthservo.tools.experiments.sweep import sweep_summary

    two_phase = [r for name, rows in variants.items() if name.endswith("/two_phase") for r in rows]
    totals = {k: v for k, v in sweep_summary(two_phase).items() if k != "rows"}
    return {**totals, **phase_figures(two_phase),
            "variants": {name: variant_summary(rows) for name, rows in variants.items()}}


def plot_scenes(out: Path, report: Mapping[str, Any]) -> Path:
    """scenes.png: success rate and false convergences per layout, two-phase beside dense alone."""
    from depthservo.tools.plotting import new_figure, save

    variants = report["variants"]
    layouts = list(dict.fromkeys(name.split("/")[0] for name in variants))
    fig, ax = new_figure(1, 1, 8.0, 4.5)
    a = ax[0, 0]
    width = 0.38
    for k, (mode, colour) in enumerate((("two_phase", "tab:green"), ("dense_only", "tab:gray"))):
        rates = [variants.get(f"{lay}/{mode}", {}).get("success_rate") for lay in layouts]
        x = np.arange(len(layouts)) + (k - 0.5) * width
        bars = a.bar(x, [r or 0.0 for r in rates], width, color=colour, label=mode.replace("_", " "))
        for bar, lay in zip(bars, layouts, strict=True):
            v = variants.get(f"{lay}/{mode}")
            if v is not None:
                a.annotate(f"{v['success_rate']:.2f}\nfc {v['false_converged']}",
                           (bar.get_x() + bar.get_width() / 2, bar.get_height()), ha="center", va="bottom",
                           fontsize=7)
    a.axhline(0.95, color="tab:red", ls="--", lw=1, label="goal 0.95")
    a.set_xticks(np.arange(len(layouts)), layouts)
    a.set_ylim(0, 1.15)
    a.set_ylabel("success rate (< 3 mm / 0.4 deg)")
    a.set_title("seed 001: two-phase vs the dense law alone, same starts (fc: false converged)", fontsize=9)
    a.legend(fontsize=8, loc="lower right")
    return save(fig, out / "scenes.png")
