"""The figures of one seed-002 run (result.json): convergence time, rate, overshoot, tracking error."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from depthservo.controllers.base import StepStatus


@dataclass
class TrackStep:
    """One control step (times in s from the start of servoing, angles in rad, lengths in m)."""

    t: float
    status: str
    u: float = math.nan
    v: float = math.nan
    X: float = math.nan  # the paper's symbols
    Y: float = math.nan
    Z: float = math.nan
    delta_pan: float = math.nan
    delta_tilt: float = math.nan
    pan: float = math.nan
    tilt: float = math.nan
    pan_rate: float = 0.0
    tilt_rate: float = 0.0
    true_delta_pan: float = math.nan
    true_delta_tilt: float = math.nan
    step_ms: float = math.nan

    @property
    def error(self) -> float:
        """max(|delta_pan|, |delta_tilt|): the hold band is a box in (delta_phi, delta_theta)."""
        return max(abs(self.delta_pan), abs(self.delta_tilt))


@dataclass
class TrackingResult:
    """Outcome of a run: the figures of result.json and the steps."""

    rig: str
    form: str
    moving: bool
    converged: bool
    time_to_converge_s: float | None
    control_rate_hz: float
    final_error_rad: float
    max_tracking_error_rad: float | None
    mean_tracking_error_rad: float | None
    overshoot_rad: float  # largest excursion past zero of the true offsets (measured without truth)
    measured_crossing_rad: float  # the same of the measured offsets (noise inside the band counts)
    hold_band_rad: float
    initial_offsets_rad: tuple[float, float]
    steps_to_converge: int | None
    iterations: int
    detections: int
    sim_time_s: float
    wall_time_s: float
    median_step_ms: float
    reason: str
    detail: str = ""
    true_final_error_rad: float | None = None
    image_size: tuple[int, int] | None = None
    camera_rate_hz: float = math.nan
    steps: list[TrackStep] = field(default_factory=list)

    @property
    def rate_ratio(self) -> float:
        """Control rate over the camera's frame rate (1: a step for every frame)."""
        return self.control_rate_hz / self.camera_rate_hz

    @property
    def exit_code(self) -> int:
        return 0 if (self.converged or self.moving) and self.detections > 0 else 1

    def summary(self) -> dict[str, Any]:
        out = asdict(self)
        out.pop("steps")
        out["rate_ratio"] = self.rate_ratio
        return out

    def headline(self) -> str:
        conv = f"{self.time_to_converge_s:.3f} s" if self.time_to_converge_s is not None else "never"
        tracking = (f", max tracking error {math.degrees(self.max_tracking_error_rad):.2f} deg"
                    if self.max_tracking_error_rad is not None else "")
        return (f"pbvs: converged={self.converged} in {conv} ({self.steps_to_converge} steps, "
                f"{self.reason}), rate {self.control_rate_hz:.1f} Hz ({self.rate_ratio:.2f} x the camera's "
                f"{self.camera_rate_hz:.1f} Hz), final error "
                f"{math.degrees(self.final_error_rad):.2f} deg{tracking}")


def _crossing(offsets: list[tuple[float, float]], band: float) -> float:
    """Largest offset on the other side of zero than the first (axes that started outside the band)."""
    if not offsets:
        return 0.0
    out = 0.0
    for pair in offsets:
        for d0, d in zip(offsets[0], pair, strict=True):
            if abs(d0) > band and d * d0 < 0:  # crossed to the other side
                out = max(out, abs(d))
    return out


def summarise(
    steps: list[TrackStep], rig: str, form: str, band: float, moving: bool, reason: str, detail: str,
    sim_s: float, wall_s: float,
) -> TrackingResult:
    """The figures of result.json from the recorded steps."""
    seen = [s for s in steps if math.isfinite(s.delta_pan)]
    first = seen[0] if seen else None
    t_conv = next((s.t for s in steps if s.status == StepStatus.CONVERGED.value), None)
    steps_conv = next((i for i, s in enumerate(steps) if s.status == StepStatus.CONVERGED.value), None)
    ts = [s.t for s in steps]
    rate = (len(ts) - 1) / (ts[-1] - ts[0]) if len(ts) > 1 and ts[-1] > ts[0] else math.nan
    final = seen[-1].error if seen else math.nan
    truth = [s for s in steps if math.isfinite(s.true_delta_pan)]
    measured_crossing = _crossing([(s.delta_pan, s.delta_tilt) for s in seen], band)
    # the response's overshoot: of the true offsets when the world is simulated (a measured
    # crossing of a few mrad inside the hold band, where the law commands zero, is detection noise)
    true_offsets = [(s.true_delta_pan, s.true_delta_tilt) for s in truth]
    overshoot = _crossing(true_offsets, band) if truth else measured_crossing
    max_err = mean_err = None
    if moving and seen:
        start = t_conv if t_conv is not None else 1.0
        tracking = [s.error for s in seen if s.t >= start]
        if tracking:
            max_err, mean_err = max(tracking), float(np.mean(tracking))
    true_final = max(abs(truth[-1].true_delta_pan), abs(truth[-1].true_delta_tilt)) if truth else None
    step_ms = [s.step_ms for s in steps if math.isfinite(s.step_ms)]
    # static sphere: the stop policy's verdict (the sphere held in the band); moving sphere: the band
    # was reached and the last offset is within 1.5 x the band (the run lasts its duration)
    if moving:
        converged = t_conv is not None and math.isfinite(final) and final < band * 1.5
    else:
        converged = reason == "converged"
    return TrackingResult(
        rig=rig, form=form, moving=moving, converged=converged, time_to_converge_s=t_conv,
        control_rate_hz=rate, final_error_rad=final, max_tracking_error_rad=max_err,
        mean_tracking_error_rad=mean_err, overshoot_rad=overshoot, measured_crossing_rad=measured_crossing,
        hold_band_rad=band,
        initial_offsets_rad=(first.delta_pan, first.delta_tilt) if first else (math.nan, math.nan),
        steps_to_converge=steps_conv, iterations=len(steps), detections=len(seen), sim_time_s=sim_s,
        wall_time_s=wall_s, median_step_ms=float(np.median(step_ms)) if step_ms else math.nan,
        reason=reason, detail=detail, true_final_error_rad=true_final, steps=steps,
    )
