"""Session set-up of the whole suite: numba's compiled kernels exist before any test runs.

numba compiles the renderer, sensor-model and dense-law kernels on first use and caches them beside
the sources (``cache=True``). A clean checkout has no cache: the first device server a HIL test
starts would compile for a minute on a loaded 2-core machine, holding the GIL, and not answer its
peers' queries in time. Compiling once here, in the test process, leaves every child process a
warm cache (loading it takes tens of milliseconds).
"""

from __future__ import annotations

import pytest

from depthservo.controllers.dense_depth import DenseDepthLaw
from depthservo.controllers.specs import tuned_dense_params
from depthservo.hal.config import parse_rig
from depthservo.hal.interfaces import DepthCamera
from depthservo.hal.rig import build_rig


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels() -> None:
    """One Kinect frame, one ToF frame and a dense-law step of each preset, on a tiny tabletop."""
    devices = {
        "arm": {"kind": "arm", "backend": "sim.viper650"},
        "kinect": {"kind": "depth_camera", "backend": "sim.kinect", "params": {"width": 80, "height": 60},
                   "mount": {"parent": "arm"}},
        "tof": {"kind": "depth_camera", "backend": "sim.tof"},
    }
    config = {"name": "warm-up", "clock": {"type": "sim"}, "simulation": {"scene": "tabletop", "seed": 0},
              "devices": devices}
    rig = build_rig(parse_rig(config, "<warm-up>"))
    try:
        rig.activate()
        frames = []
        for name in ("kinect", "tof"):
            camera = rig[name]
            assert isinstance(camera, DepthCamera)
            frames.append(camera.read(timeout=30.0))
        for law in (DenseDepthLaw(), DenseDepthLaw(tuned_dense_params())):
            law.step(frames[0], frames[0])
    finally:
        rig.close()
