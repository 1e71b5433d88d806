"""The seed-001 sweep: N seeded starts per scene layout, the two-phase controller and the dense law
alone on the same starts, per-phase iteration counts and search time (``depthservo sweep``).

A plan (:func:`sweep_variants`) is one rig per (layout, mode): the grasp scene's ``layout``
(thesis sec. 4.3.2 / 5.3: ``poster``, ``plain``, ``one_object``, ``two_objects``, ``cluttered``;
``rig``: the rig's own) and ``two_phase`` or ``dense_only`` (phase two alone, the dense
controller's budget), all from the same seeds, so start i is the same pose in every variant of a
layout. With ``sweep_switch_thresholds`` (the threshold study of the thesis's sec. 5.1) the
two-phase mode becomes one variant per ``law.switch_threshold`` (``two_phase@0.03``; the
back-switch threshold follows at 2.5 x unless the rig sets it). :func:`variant_summary` adds to
the generic sweep figures (:func:`depthservo.tools.experiments.sweep.sweep_summary`) what the two
phases did: the fraction of starts with the target out of view, the success rate among them,
and medians of the search, targeted and dense iterations and of the search time.
:func:`plot_scenes` draws ``scenes.png``: success rates per variant, grouped by layout.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from depthservo.hal.config import RigConfig, parse_rig
from depthservo.hal.errors import ConfigError
from depthservo.sim_backends.scenes.grasp import LAYOUTS

Row = dict[str, Any]


def layouts_of(text: str, rig_layout: str, source: str = "<rig>") -> tuple[str, ...]:
    """``all``, ``rig`` (the rig's own layout) or a comma-separated list of grasp layouts."""
    if text.strip() == "all":
        return LAYOUTS
    if text.strip() == "rig":
        return (rig_layout,)
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    unknown = [n for n in names if n not in LAYOUTS]
    if unknown or not names:
        raise ConfigError(
            source, "experiment.params.sweep_layouts",
            f"unknown layouts {unknown or text!r} (known: all, rig, {', '.join(LAYOUTS)})",
        )
    return names


def thresholds_of(text: str, source: str = "<rig>") -> tuple[float, ...]:
    """The comma-separated ``sweep_switch_thresholds`` (empty: none)."""
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        values = ()
    if text.strip() and (not values or any(v <= 0 for v in values)):
        raise ConfigError(
            source, "experiment.params.sweep_switch_thresholds",
            f"{text!r}: expected positive numbers separated by commas, e.g. 0.01,0.03,0.1",
        )
    return values


def sweep_variants(config: RigConfig, source: str = "<rig>") -> dict[str, RigConfig]:
    """``layout/mode`` -> the rig of that variant (see the module doc)."""
    if config.experiment is None:
        raise ConfigError(source, "experiment", "the two-phase sweep needs the rig's experiment section")
    params = dict(config.experiment.params)
    data = config.model_dump(mode="json")
    simulation = data.get("simulation") or {}
    if simulation.get("scene") not in ("grasp", "001"):
        raise ConfigError(source, "simulation.scene", "the two-phase sweep varies the grasp scene's layout")
    rig_layout = str((simulation.get("options") or {}).get("layout", "poster"))
    layouts = layouts_of(str(params.get("sweep_layouts", "all")), rig_layout, source)
    thresholds = thresholds_of(str(params.get("sweep_switch_thresholds", "")), source)
    modes: list[tuple[str, float | None]] = [(f"two_phase@{t:g}", t) for t in thresholds]
    modes = modes or [("two_phase", None)]
    if params.get("sweep_dense_beside", True):
        modes.append(("dense_only", None))
    out: dict[str, RigConfig] = {}
    for layout in layouts:
        for mode, threshold in modes:
            sim, exp = dict(data["simulation"]), dict(data["experiment"])
            sim["options"] = {**(sim.get("options") or {}), "layout": layout}
            exp["params"] = {**(exp.get("params") or {}), "dense_only": mode == "dense_only"}
            variant = {**data, "simulation": sim, "experiment": exp}
            if threshold is not None:
                controller = dict(data["controller"])
                cparams = dict(controller.get("params") or {})
                cparams["law"] = {**(cparams.get("law") or {}), "switch_threshold": threshold}
                variant["controller"] = {**controller, "params": cparams}
            out[f"{layout}/{mode}"] = parse_rig(variant, source)
    return out


def _median(rows: Sequence[Row], key: str, scale: float = 1.0) -> float | None:
    values = [float(r[key]) * scale for r in rows if r.get(key) is not None]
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
        "median_switch_translation_mm": _median(rows, "switch_translation_error_m", 1000.0),
        "median_switch_rotation_deg": _median(rows, "switch_rotation_error_deg"),
    }


def variant_summary(rows: Sequence[Row]) -> dict[str, Any]:
    """The generic sweep figures of a variant plus :func:`phase_figures`."""
    from depthservo.tools.experiments.sweep import sweep_summary

    summary = sweep_summary(rows)
    body = {k: v for k, v in summary.items() if k != "rows"}
    return {**body, **phase_figures(rows), "rows": summary["rows"]}


def two_phase_rows(variants: Mapping[str, Sequence[Row]]) -> list[Row]:
    """The rows of the two-phase variants (every layout and threshold)."""
    return [r for name, rows in variants.items() if "/two_phase" in name for r in rows]


def sweep_report(variants: Mapping[str, Sequence[Row]]) -> dict[str, Any]:
    """sweep.json of a plan: the totals of the two-phase variants (the acceptance figures: all
    layouts together; ``totals_of`` names them), then one summary per variant."""
    from depthservo.tools.experiments.sweep import sweep_summary

    two_phase = two_phase_rows(variants)
    totals = {k: v for k, v in sweep_summary(two_phase).items() if k != "rows"}
    return {**totals, **phase_figures(two_phase),
            "totals_of": [name for name in variants if "/two_phase" in name],
            "variants": {name: variant_summary(rows) for name, rows in variants.items()}}


def plot_scenes(out: Path, report: Mapping[str, Any]) -> Path:
    """scenes.png: success rate and false convergences per layout, one bar per mode (two-phase,
    at each switch threshold of a threshold study, beside the dense law alone)."""
    from depthservo.tools.plotting import new_figure, save

    variants = report["variants"]
    layouts = list(dict.fromkeys(name.split("/")[0] for name in variants))
    modes = list(dict.fromkeys(name.split("/", 1)[1] for name in variants))
    fig, ax = new_figure(1, 1, max(8.0, 1.2 * len(layouts) * len(modes)), 4.5)
    a = ax[0, 0]
    width = 0.8 / len(modes)
    greens = ("tab:green", "tab:olive", "tab:cyan", "tab:blue", "tab:purple", "tab:brown", "tab:pink")
    for k, mode in enumerate(modes):
        colour = "tab:gray" if mode == "dense_only" else greens[k % len(greens)]
        rates = [(variants.get(f"{lay}/{mode}") or {}).get("success_rate") for lay in layouts]
        x = np.arange(len(layouts)) + (k - (len(modes) - 1) / 2) * width
        bars = a.bar(x, [r or 0.0 for r in rates], width, color=colour, label=mode.replace("_", " "))
        for bar, lay in zip(bars, layouts, strict=True):
            v = variants.get(f"{lay}/{mode}")
            if v is not None and v.get("success_rate") is not None:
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


def plot_sweep(out: Path, report: Mapping[str, Any], variants: Mapping[str, Sequence[Row]],
               box: tuple[tuple[float, float], tuple[float, float], str] | None, title: str) -> list[Path]:
    """The figures of a plan: basin.png of the two-phase starts (all layouts and thresholds) and
    scenes.png."""
    from depthservo.tools.experiments.sweep import plot_basin

    rows = two_phase_rows(variants) or [r for rows in variants.values() for r in rows]
    return [plot_basin(out, rows, box, title), plot_scenes(out, report)]
