"""The simulated Kinect against the real one (TUM fr1/xyz), through the same statistics code.

Acceptance of issue 20: on the 37 real frames and on the simulated Kinect (its default parameters,
written as the TUM camera wrote its frames: :data:`TUM_OUTPUT`) looking at a desk scene with a
comparable depth range, 8 frames at 640 x 480,

* axial noise within +-20 % in every depth bin with at least 100 tiles (in both),
* lag-1 correlation of the noise within 0.15 of the real one, along rows and along columns,
* level step in 1/z within 1 %,
* missing-data figures within a factor of 1.5: depth edges keeping their pixels on the side away
  from the projector's shadow, isolated holes per frame, drop-outs on plain surfaces, depths
  between the two surfaces at edges, and the share of pixels nearer than 0.8 m.

``depthservo calibrate-noise`` is tested on the same recording (Kinect) and on a simulated
recording of a flat wall (time of flight), as a child process.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from depthservo.tools.bench.sensor_realism import (
    MIN_TILES,
    TUM_OUTPUT,
    real_frames,
    sim_desk_frames,
    tum_dir,
)
from depthservo.tools.sensor_stats import DepthStats, depth_stats
from tests.cli import run_cli

TUM = tum_dir()
needs_tum = pytest.mark.skipif(
    not (TUM / "depth.txt").is_file(),
    reason=f"TUM fr1/xyz excerpt not found at {TUM} (set DEPTHSERVO_TUM_DIR)",
)


@pytest.fixture(scope="module")
def real() -> DepthStats:
    return depth_stats(real_frames(TUM))


@pytest.fixture(scope="module")
def model() -> DepthStats:
    return depth_stats(sim_desk_frames(8, TUM_OUTPUT))


def within_factor(a: float, b: float, factor: float) -> bool:
    return 1.0 / factor <= a / b <= factor


@needs_tum
def test_simulated_kinect_matches_the_real_statistics(real: DepthStats, model: DepthStats):
    busy = [(rb, mb) for rb, mb in zip(real.bins, model.bins, strict=True) if rb.tiles >= MIN_TILES]
    assert len(busy) >= 6  # 0.5-4 m: the real excerpt has >= 100 tiles in every bin
    table = []
    for rb, mb in busy:
        assert mb.tiles >= MIN_TILES, f"the desk scene has only {mb.tiles} tiles at {rb.lo}-{rb.hi} m"
        ratio = mb.noise_m / rb.noise_m
        table.append(
            f"{rb.lo:.2f}-{rb.hi:.2f} m: {rb.noise_m * 1e3:.2f} / {mb.noise_m * 1e3:.2f} mm ({ratio:.2f})"
        )
    print("\naxial noise real / model: " + "; ".join(table))
    for rb, mb in busy:
        assert abs(mb.noise_m / rb.noise_m - 1.0) <= 0.20, table
    assert abs(model.lag1_row - real.lag1_row) <= 0.15
    assert abs(model.lag1_col - real.lag1_col) <= 0.15
    assert real.level_step is not None and model.level_step is not None
    assert model.level_step / real.level_step == pytest.approx(1.0, abs=0.01)
    pairs = {
        "edge_keep": (real.edge_keep, model.edge_keep),
        "holes_per_frame": (real.holes_per_frame, model.holes_per_frame),
        "surface_dropout": (real.surface_dropout, model.surface_dropout),
        "mixed_fraction": (real.mixed_fraction, model.mixed_fraction),
        "near_fraction": (real.near_fraction, model.near_fraction),
    }
    print("real / model: " + ", ".join(f"{k} {a:.4g} / {b:.4g}" for k, (a, b) in pairs.items()))
    for name, (a, b) in pairs.items():
        assert math.isfinite(a) and math.isfinite(b) and within_factor(b, a, 1.5), (name, a, b)


@needs_tum
def test_real_kinect_statistics_are_those_of_the_issue(real: DepthStats):
    """The figures issue 20 measured on these frames, re-measured by this code (its definitions)."""
    assert real.level_step == pytest.approx(2.879e-3, rel=2e-3)
    assert real.near_fraction == pytest.approx(0.28, abs=0.01)
    assert real.min_depth_m < 0.6
    assert real.lag1_row == pytest.approx(0.6, abs=0.1) and real.lag1_col == pytest.approx(0.45, abs=0.1)
    assert real.holes_per_frame == pytest.approx(19, abs=2)
    assert real.surface_dropout == pytest.approx(0.017, abs=0.002)
    noise = {round(b.depth_m, 1): b.noise_m for b in real.bins if 0.8 <= b.lo < 2.0}
    assert list(noise) == [0.9, 1.1, 1.3, 1.7]
    for (_, got), want in zip(noise.items(), (1.30e-3, 1.81e-3, 3.06e-3, 4.16e-3), strict=True):
        assert got == pytest.approx(want, rel=0.1)


@needs_tum
def test_calibrate_noise_fits_the_kinect_to_a_recording(tmp_path):
    out = tmp_path / "cal"
    proc = run_cli("calibrate-noise", str(TUM), "--camera", "kinect", "--out", str(out), "--max-frames", "10")
    assert proc.returncode == 0, proc.stderr
    assert "axial noise" in proc.stdout and "lag-1" in proc.stdout
    doc = yaml.safe_load((out / "params.yaml").read_text())
    assert doc["backend"] == "sim.kinect"
    params = doc["params"]
    assert params["disparity_step"] == pytest.approx(2.881e-3, rel=0.01)
    assert params["depth_unit_m"] == pytest.approx(0.001)  # OpenNI's millimetres, found in the data
    assert params["min_range"] == pytest.approx(0.5)
    knots = params["disparity_noise"]
    assert len(knots) >= 5 and all(0.5e-3 < s < 4e-3 for _, s in knots)
    assert (out / "noise_vs_depth.png").stat().st_size > 1000
    report = (out / "report.md").read_text()
    assert "| axial noise 0.80-1.00 m" in report
    # the fitted file is a valid sim.kinect parameter set
    from depthservo.sim_backends.cameras import KinectParams

    KinectParams(**params)


def test_calibrate_noise_fits_the_tof_camera_to_a_flat_wall(tmp_path, make_rig):
    """A simulated ToF camera backs away from a wall (1.0-3.5 m, 11 frames) with known noise and
    wiggling; the command recovers them (sigma_ref within 15 %, wiggling within 20 % / 0.3 rad)."""
    from depthservo.hal.cameras.tum_format import TumWriter
    from depthservo.sim_backends.scenes.core import Quad
    from depthservo.sim_backends.scenes.geometry import look_at, pose
    from tests.sim.helpers import rig_config

    truth = {"sigma_ref_m": 0.003, "wiggling_amplitude_m": 0.012, "wiggling_phase_rad": 0.7}
    cfg = rig_config(
        "empty",
        {
            "cam": {
                "kind": "depth_camera",
                "backend": "sim.tof",
                "params": truth,
                "mount": {"parent": "world"},
            }
        },
        options={"floor": False},
    )
    rig = make_rig(cfg)
    cam = rig["cam"]
    rig.resource("sim.world").scene.add_object("wall", Quad(8.0, 8.0), pose((0, 0, 0)), "white_paper")
    recording = tmp_path / "wall"
    writer = TumWriter(recording)
    for i, d in enumerate(np.linspace(1.0, 3.5, 11)):
        cam.place(
            look_at((0.05 * math.sin(i), 0.04 * math.cos(i), d), (0.1 * math.sin(i), 0.0, 0.0), (1, 0, 0))
        )
        writer.add(0.1 * (i + 1), cam.capture(i).depth)
    writer.close(cam.intrinsics)
    out = tmp_path / "cal"
    proc = run_cli("calibrate-noise", str(recording), "--camera", "tof", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    params = yaml.safe_load((out / "params.yaml").read_text())["params"]
    assert params["sigma_ref_m"] == pytest.approx(truth["sigma_ref_m"], rel=0.15)
    assert params["wiggling_amplitude_m"] == pytest.approx(truth["wiggling_amplitude_m"], rel=0.2)
    assert params["wiggling_phase_rad"] == pytest.approx(truth["wiggling_phase_rad"], abs=0.3)
    assert (out / "report.md").is_file() and (out / "noise_vs_depth.png").is_file()
