"""Kinect v1 backend with libfreenect's bindings mocked at the raw-array level."""

from __future__ import annotations

import queue
import sys
import time
import types

import numpy as np
import pytest

from depthservo.hal.cameras.kinect import (
    INSTALL_HINT,
    KinectCamera,
    KinectParams,
    disparity_lut,
    raw_to_metres,
)
from depthservo.hal.clock import SimClock
from depthservo.hal.config import parse_rig
from depthservo.hal.errors import DeviceTimeout, MissingDependencyError
from depthservo.hal.rig import build_rig


def fake_freenect() -> types.ModuleType:
    """A stand-in for the ``freenect`` module: frames are fed through ``depth_queue``."""
    mod = types.ModuleType("freenect")
    mod.DEPTH_11BIT, mod.DEPTH_REGISTERED, mod.DEPTH_MM, mod.VIDEO_RGB = 0, 4, 5, 0
    mod.depth_queue = queue.Queue()
    mod.calls = []
    mod.stopped = 0
    mod.rgb = np.arange(480 * 640 * 3, dtype=np.uint32).reshape(480, 640, 3).astype(np.uint8)
    mod.stamp = 0

    def sync_get_depth(index=0, format=0):
        mod.calls.append(("depth", index, format))
        try:
            raw = mod.depth_queue.get(timeout=0.01)
        except queue.Empty:
            return None  # as libfreenect does on error / no device
        mod.stamp += 1
        return raw, mod.stamp

    def sync_get_video(index=0, format=0):
        mod.calls.append(("video", index, format))
        return mod.rgb, mod.stamp

    def sync_stop():
        mod.stopped += 1

    mod.sync_get_depth, mod.sync_get_video, mod.sync_stop = sync_get_depth, sync_get_video, sync_stop
    return mod


def raw_frame(fill: int = 2047, **pixels: int) -> np.ndarray:
    raw = np.full((480, 640), fill, dtype=np.uint16)
    for key, value in pixels.items():
        v, u = (int(x) for x in key[1:].split("_"))
        raw[v, u] = value
    return raw


# -- raw disparity -> metres ---------------------------------------------------------------------------
def test_known_raw_values_give_known_metres():
    raw = np.array([0, 400, 600, 750, 900, 1000, 1023, 1024, 1500, 2047], dtype=np.uint16)
    z = raw_to_metres(raw)
    assert z.dtype == np.float32
    # z = 1 / (raw * -0.0030711016 + 3.3309495161), values worked out by hand from REFERENCE.md
    expected = [0.300215, 0.475622, 0.671913, 0.973119, 1.763799, 3.848405, 5.285061, 0, 0, 0]
    np.testing.assert_allclose(z, expected, atol=2e-6)


def test_quantisation_step_and_the_tangent_model():
    lut = disparity_lut()
    # one raw step is about 0.00307 z^2 m: 3 mm at 1 m, 12 mm at 2 m (REFERENCE.md)
    for z_target, step in ((1.0, 0.00307), (2.0, 0.0123)):
        k = int(np.argmin(np.abs(lut[:1024] - z_target)))
        assert lut[k + 1] - lut[k] == pytest.approx(step, rel=0.05)
    tan = disparity_lut("tangent")
    raw = np.arange(0, 1001)
    assert np.all(np.abs(tan[raw] / lut[raw] - 1.0) < 0.06)  # the two published fits agree within 6 %
    assert tan[2047] == 0.0 and tan[1024] == 0.0


# -- the camera ---------------------------------------------------------------------------------------
@pytest.fixture
def freenect(monkeypatch):
    mod = fake_freenect()
    monkeypatch.setitem(sys.modules, "freenect", mod)
    return mod


def kinect_rig(**params: object):
    return parse_rig({
        "name": "kinect", "clock": {"type": "sim"},
        "devices": {"kinect": {"kind": "depth_camera", "backend": "kinect.freenect", "params": params}},
    })


def test_camera_converts_frames_through_the_bindings(freenect):
    clock = SimClock()
    rig = build_rig(kinect_rig(stale_after_s=0.2, depth_format="11bit"), clock=clock)
    with rig:
        cam = rig["kinect"]
        assert isinstance(cam, KinectCamera)
        intr = cam.intrinsics
        assert (intr.fx, intr.fy, intr.cx, intr.cy) == (525, 525, 319.5, 239.5)  # documented defaults
        assert (intr.width, intr.height) == (640, 480)
        freenect.depth_queue.put(raw_frame(p240_320=750, p0_0=0, p479_639=1023, p10_10=1024))
        frame = cam.read(timeout=2.0)
        assert frame.depth.shape == (480, 640) and frame.depth.dtype == np.float32
        assert frame.depth[240, 320] == pytest.approx(0.973119, abs=2e-6)
        assert frame.depth[0, 0] == pytest.approx(0.300215, abs=2e-6)
        assert frame.depth[479, 639] == pytest.approx(5.285061, abs=2e-6)
        assert frame.depth[10, 10] == 0.0 and frame.depth[100, 100] == 0.0  # raw > 1023, raw 2047
        np.testing.assert_array_equal(frame.color, freenect.rgb)
        assert frame.timestamp == clock.now() and frame.sequence == 1
        assert ("depth", 0, 0) in freenect.calls and ("video", 0, 0) in freenect.calls
    assert freenect.stopped == 1  # deactivate stopped libfreenect's sync thread


def test_320x240_is_sampled_with_scaled_intrinsics(freenect):
    clock = SimClock()
    cam = KinectCamera("k", KinectParams(resolution="320x240", fx=520.0, depth_format="11bit"), clock)
    assert (cam.intrinsics.width, cam.intrinsics.height) == (320, 240)
    assert cam.intrinsics.fx == pytest.approx(260.0) and cam.intrinsics.fy == pytest.approx(262.5)
    assert cam.intrinsics.cx == pytest.approx(159.5) and cam.intrinsics.cy == pytest.approx(119.5)
    with cam:
        freenect.depth_queue.put(raw_frame(p100_200=600, p101_201=0))  # (101, 201) is not sampled
        frame = cam.read(timeout=2.0)
    assert frame.depth.shape == (240, 320)
    assert frame.depth[50, 100] == pytest.approx(0.671913, abs=2e-6)
    assert np.count_nonzero(frame.depth) == 1
    np.testing.assert_array_equal(frame.color, freenect.rgb[::2, ::2])


def test_depth_mm_format_and_range_limits(freenect):
    params = KinectParams(depth_format="mm", color=False, min_depth_m=0.5, max_depth_m=4.0)
    cam = KinectCamera("k", params, SimClock())
    with cam:
        freenect.depth_queue.put(raw_frame(fill=0, p1_1=1234, p2_2=400, p3_3=4500))
        frame = cam.read(timeout=2.0)
    assert ("depth", 0, 5) in freenect.calls and not any(c[0] == "video" for c in freenect.calls)
    assert frame.depth[1, 1] == pytest.approx(1.234) and frame.color is None
    assert frame.depth[2, 2] == 0.0 and frame.depth[3, 3] == 0.0  # outside [0.5, 4] m


def test_read_never_blocks_longer_than_its_timeout(freenect):
    cam = KinectCamera("k", KinectParams(read_timeout_s=0.05), SimClock())
    with cam:
        t = time.monotonic()
        with pytest.raises(DeviceTimeout, match="no frame has arrived yet"):
            cam.read()
        assert time.monotonic() - t < 0.5
        t = time.monotonic()
        with pytest.raises(DeviceTimeout):
            cam.read(timeout=0.02)
        assert time.monotonic() - t < 0.5
        assert cam.counters["grab_failures"] > 0  # the bindings returned None meanwhile


def test_stale_frames_time_out_until_a_fresh_one_arrives(freenect):
    clock = SimClock()
    cam = KinectCamera("k", KinectParams(stale_after_s=0.25, color=False, depth_format="11bit"), clock)
    with cam:
        freenect.depth_queue.put(raw_frame(p0_0=500))
        first = cam.read(timeout=2.0)
        clock.advance(0.2)
        assert cam.read(timeout=0.01).sequence == first.sequence  # still fresh: served again at once
        clock.advance(0.1)  # 0.3 s old
        with pytest.raises(DeviceTimeout, match="stale"):
            cam.read(timeout=0.03)
        assert cam.counters["stale_frames"] == 1
        freenect.depth_queue.put(raw_frame(p0_0=501))
        second = cam.read(timeout=2.0)
    assert second.sequence == first.sequence + 1 and second.timestamp == pytest.approx(0.3)
    assert second.depth[0, 0] > first.depth[0, 0]


def test_malformed_arrays_are_counted_and_dropped(freenect):
    clock = SimClock()
    cam = KinectCamera("k", KinectParams(color=False, depth_format="11bit"), clock)
    with cam:
        freenect.depth_queue.put(np.zeros((240, 320), np.uint16))
        freenect.depth_queue.put(np.zeros((480, 640), np.float32))
        freenect.depth_queue.put(raw_frame(p5_5=700))
        frame = cam.read(timeout=2.0)
    assert frame.sequence == 1 and frame.depth[5, 5] > 0
    assert cam.counters["bad_frames"] == 2


def test_without_the_bindings_the_error_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "freenect", None)  # "import freenect" fails
    with pytest.raises(MissingDependencyError) as err:
        build_rig(kinect_rig())
    msg = str(err.value)
    assert "libfreenect" in msg and "BUILD_PYTHON3" in msg and "pip install freenect" in msg
    assert INSTALL_HINT in msg


# -- depth registered to colour ------------------------------------------------------------------------
#: An example depth (IR) camera calibration at 640x480: not a device's (every Kinect has its own).
DEPTH_K = {"fx": 580.0, "fy": 580.0, "cx": 314.0, "cy": 236.0}
BASELINE_M = 0.025


def box_scene_mm(k, c_T_d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A wall at 2 m with a 41 x 37 cm panel at 1 m, seen by the depth camera (uint16 mm), and the
    exact depth (m) of the same scene at the colour pixels (colour intrinsics ``k``)."""
    from depthservo.hal.types import CameraIntrinsics

    def view(intr: CameraIntrinsics, c_T_cam: np.ndarray) -> np.ndarray:
        x, y = intr.normalised_grid()
        o = c_T_cam[:3, 3]  # camera centre in the colour frame (no rotation here)
        z = np.full(intr.shape, 2.0 - o[2])
        px, py = o[0] + x * (1.0 - o[2]), o[1] + y * (1.0 - o[2])  # where the ray meets z = 1 m
        on_panel = (np.abs(px - 0.013) < 0.205) & (np.abs(py + 0.011) < 0.185)
        z[on_panel] = 1.0 - o[2]
        return z

    kd = CameraIntrinsics(DEPTH_K["fx"], DEPTH_K["fy"], DEPTH_K["cx"], DEPTH_K["cy"], 640, 480)
    raw_mm = np.rint(view(kd, c_T_d) * 1000.0).astype(np.uint16)
    return raw_mm, view(k, np.eye(4))


def panel_centroid(depth: np.ndarray) -> np.ndarray:
    v, u = np.nonzero((depth > 0) & (depth < 1.5))
    return np.array([u.mean(), v.mean()])


def test_default_is_libfreenects_registered_depth(freenect):
    cam = KinectCamera("k", KinectParams(color=False), SimClock())
    assert cam.registered_depth
    with cam:
        freenect.depth_queue.put(raw_frame(fill=0, p7_9=1500))
        frame = cam.read(timeout=2.0)
    assert ("depth", 0, 4) in freenect.calls  # FREENECT_DEPTH_REGISTERED: mm at the colour pixels
    assert frame.depth[7, 9] == pytest.approx(1.5)
    assert not KinectCamera("k", KinectParams(depth_format="11bit"), SimClock()).registered_depth
    assert not KinectCamera("k", KinectParams(depth_format="mm"), SimClock()).registered_depth
    with pytest.raises(ValueError, match="registered already"):
        KinectParams(registration={**DEPTH_K, "color_T_depth": {"translation": [BASELINE_M, 0, 0]}})


@pytest.mark.parametrize("resolution", ["640x480", "320x240"])
def test_calibration_registers_depth_to_colour_within_a_pixel(freenect, resolution):
    """Raw mm depth from an IR camera 2.5 cm beside the colour camera, with other intrinsics: the
    panel at 1 m is ~15 px off in the raw map; registered with the calibration, < 1 px."""
    reg = {**DEPTH_K, "color_T_depth": {"translation": [BASELINE_M, 0.0, 0.0]}}
    raw_params = KinectParams(depth_format="mm", color=False, resolution=resolution)
    raw_cam = KinectCamera("raw", raw_params, SimClock())
    cam = KinectCamera(
        "k", KinectParams(depth_format="mm", color=False, resolution=resolution, registration=reg), SimClock()
    )
    assert cam.registered_depth
    c_T_d = np.eye(4)
    c_T_d[0, 3] = BASELINE_M
    raw_mm, truth = box_scene_mm(cam._native, c_T_d)
    step = 2 if resolution == "320x240" else 1
    truth = truth[::step, ::step]
    with raw_cam, cam:
        freenect.depth_queue.put(raw_mm)
        unregistered = raw_cam.read(timeout=2.0).depth
        freenect.depth_queue.put(raw_mm)
        registered = cam.read(timeout=2.0).depth
    off = np.linalg.norm(panel_centroid(unregistered) - panel_centroid(truth)) * step
    err = np.linalg.norm(panel_centroid(registered) - panel_centroid(truth)) * step  # in 640x480 px
    assert off > 10.0
    assert err < 1.0
    h, w = truth.shape
    centre = (slice(h // 8, -h // 8), slice(w // 8, -w // 8))  # inside the IR camera's narrower view
    assert (registered[centre] > 0).mean() > 0.95  # holes only where the panel hides the wall from it
    inside = (truth > 0) & (registered > 0)
    assert np.median(np.abs(registered[inside] - truth[inside])) < 2e-3
