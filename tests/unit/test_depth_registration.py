"""Depth-to-colour registration (hal/cameras/registration.py) on real Kinect frames (TUM fr1/xyz).

TUM's depth is registered to its colour image (the recording's Kinect did it), so the replay
camera reports ``registered_depth``. The re-projection check: the TUM depth seen from a virtual IR
camera 2.5 cm beside the colour camera (what a raw Kinect depth map is), registered back with
the same calibration, reproduces the TUM map; the raw view does not.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from depthservo.hal.cameras.registration import register_depth
from depthservo.hal.cameras.replay import ReplayCamera, ReplayParams
from depthservo.hal.clock import SimClock
from depthservo.hal.rig import BuildContext

REPO = Path(__file__).resolve().parents[2]
TUM_DIR = Path(os.environ.get("DEPTHSERVO_TUM_DIR", REPO.parent / "shared" / "data" / "tum_fr1_xyz"))
BASELINE_M = 0.025


def test_identity_calibration_keeps_a_registered_map() -> None:
    from depthservo.hal.types import CameraIntrinsics

    k = CameraIntrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)
    rng = np.random.default_rng(0)
    z = rng.uniform(0.8, 3.0, k.shape).astype(np.float32)
    z[rng.random(k.shape) < 0.1] = 0.0
    np.testing.assert_array_equal(register_depth(z, k, k, np.eye(4), fill_gaps=False), z)
    with pytest.raises(ValueError, match="does not match"):
        register_depth(z[:10], k, k, np.eye(4))


@pytest.mark.skipif(
    not (TUM_DIR / "depth.txt").is_file(), reason=f"TUM fr1/xyz excerpt not found at {TUM_DIR}"
)
def test_tum_depth_reprojects_through_a_baseline_and_back() -> None:
    clock = SimClock()
    cam = ReplayCamera.build("kinect", ReplayParams(path=str(TUM_DIR)), BuildContext(rig=None, clock=clock))
    assert cam.registered_depth  # TUM depth is registered to colour
    c_T_d = np.eye(4)
    c_T_d[0, 3] = BASELINE_M
    with cam:
        t0 = clock.now()
        for i in (0, 18, 36):
            clock.set(t0 + float(cam.offsets[i]))
            frame = cam.read()
            k = frame.intrinsics
            raw = register_depth(frame.depth, k, k, np.linalg.inv(c_T_d))  # as the IR camera sees it
            back = register_depth(raw, k, k, c_T_d)
            both = (back > 0) & (frame.depth > 0)
            assert both.sum() > 0.95 * np.count_nonzero(frame.depth)
            agree = np.mean(np.abs(back[both] - frame.depth[both]) < 0.01)
            both_raw = (raw > 0) & (frame.depth > 0)
            agree_raw = np.mean(np.abs(raw[both_raw] - frame.depth[both_raw]) < 0.01)
            assert agree > 0.99, f"frame {i}: {agree:.4f} of the pixels agree after the round trip"
            assert agree_raw < 0.9  # unregistered, a fifth of the map reads another surface's depth
