"""``depthservo bench dense-cloud``: dense depth servoing on real Kinect geometry (TUM fr1/xyz).

A virtual camera servoed inside the point cloud of a real frame, re-rendered and re-measured
every step (:mod:`depthservo.tools.experiments.dense_servo.cloud`), from starts drawn in the
paper's range (|t| 5-15 cm, largest theta-u component 5-22 deg, 60 % of Z* in view), 320x240,
Kinect-model noise on every rendering. The same seeded starts run with the tuned law and with
the paper's law, in parallel processes. Figures per law (``tuned_``, ``paper_``): the sweep's
``success_rate`` (ground truth < 3 mm and < 0.4 deg), ``false_converged``, median and p95 final
errors, median iterations; 50 starts (``--starts N``; ``--quick``: 4 starts at 160x120, tuned law
only).
"""

from __future__ import annotations

from functools import partial

from depthservo.hal.errors import ConfigError
from depthservo.tools.experiments.dense_servo.cloud import CloudCheckParams, run_cloud_start, tum_available
from depthservo.tools.experiments.sweep import SUMMARY_FIELDS, run_parallel, sweep_summary


def run(quick: bool = False, starts: int | None = None) -> dict[str, object]:
    if not tum_available():
        raise ConfigError("DEPTHSERVO_TUM_DIR", "path", "TUM fr1/xyz not found (../shared/data/tum_fr1_xyz)")
    starts = starts if starts is not None else 4 if quick else 50
    size = {"width": 160, "height": 120} if quick else {}
    width, height = size.get("width", 320), size.get("height", 240)
    result: dict[str, object] = {"starts": starts, "resolution": f"{width}x{height}"}
    for preset in ("tuned",) if quick else ("tuned", "paper"):
        params = CloudCheckParams(preset=preset, **size)
        rows = run_parallel(partial(run_cloud_start, params), range(starts))
        summary = sweep_summary(rows)
        for key in SUMMARY_FIELDS:
            if key != "runs":
                result[f"{preset}_{key}"] = summary[key]
    return result
