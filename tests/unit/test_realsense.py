"""The ``realsense`` backend through librealsense itself: software devices fed with known frames.

A plane, a step and the TUM fr1/xyz frames go through librealsense's sensor queue, its filters
(decimation, spatial, temporal, hole filling) and its alignment; the depth scale, intrinsics and
serial number come from the (software) device, time stamps from its frames.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from depthservo.controllers.base import StepStatus
from depthservo.controllers.dense_depth import DenseDepthLaw, DenseDepthParams
from depthservo.hal.cameras import tum_format as tum
from depthservo.hal.cameras.realsense import (
    INSTALL_HINT,
    RealSenseCamera,
    RealSenseParams,
    decimated_intrinsics,
    load_pyrealsense2,
)
from depthservo.hal.clock import SimClock
from depthservo.hal.config import parse_rig
from depthservo.hal.errors import DeviceError, DeviceTimeout, MissingDependencyError
from depthservo.hal.registry import backends
from depthservo.hal.rig import build_rig
from depthservo.hal.types import CameraIntrinsics, DepthFrame
from tests.conformance import check_depth_camera
from tests.unit.realsense_software import LockstepFeeder, SoftwareRealSense, requires_realsense, rs

REPO = Path(__file__).resolve().parents[2]
TUM_DIR = Path(os.environ.get("DEPTHSERVO_TUM_DIR", REPO.parent / "shared" / "data" / "tum_fr1_xyz"))
W, H = 64, 48


def plane(z_raw: int, w: int = W, h: int = H) -> np.ndarray:
    return np.full((h, w), z_raw, np.uint16)


def bumps(z_raw: int, w: int = W, h: int = H) -> np.ndarray:
    """A surface with slopes in both directions around ``z_raw`` (a flat wall leaves the dense
    law's rotations unobservable)."""
    v, u = np.mgrid[0:h, 0:w]
    return (z_raw + 60 * np.sin(u / 6.0) + 60 * np.cos(v / 5.0) + 2 * u).astype(np.uint16)


def step_scene(near: int, far: int, w: int = W, h: int = H) -> np.ndarray:
    raw = np.full((h, w), far, np.uint16)
    raw[:, : w // 2] = near
    return raw


def camera(
    sw: SoftwareRealSense | list[SoftwareRealSense], clock: SimClock, **params: object
) -> RealSenseCamera:
    devices = sw if isinstance(sw, list) else [sw]
    p = RealSenseParams(width=W, height=H, fps=30, **params)
    return RealSenseCamera("rs", p, clock, bindings=rs, devices=lambda: [d.device for d in devices])


def read_new(cam: RealSenseCamera, feeder: LockstepFeeder, n: int = 1):
    """Advance the clock one frame period ``n`` times; the last frame read."""
    frame = None
    for _ in range(n):
        cam.clock.sleep_until(cam.clock.now() + 1.0 / cam.rate_hz)
        frame = cam.read(timeout=5.0)
    return frame


@pytest.fixture
def clock():
    return SimClock(100.0)


pytestmark = requires_realsense


def test_pyrealsense2_loads_and_the_backend_is_registered():
    assert load_pyrealsense2() is rs
    assert backends.target("realsense") == "depthservo.hal.cameras.realsense:RealSenseCamera"


def test_plane_in_metres_with_device_scale_intrinsics_and_device_stamps(clock):
    sw = SoftwareRealSense(depth_units=0.0001, focal=(61.25, 60.5), center=(30.75, 22.25),
                           coeffs=(0.1, -0.05, 0.001, 0.002, 0.0))
    raw = plane(9000)
    raw[0, 0] = 0
    raw[1, 1] = 65000  # 6.5 m: beyond max_depth_m below
    feeder = LockstepFeeder(sw, clock, [raw], stamp0_ms=123456.0)
    cam = camera(sw, clock, max_depth_m=5.0)
    feeder.attach(cam)
    try:
        with cam:
            assert cam.serial == "SW-0001"
            assert cam.depth_scale == pytest.approx(0.0001)  # read from the device, not assumed
            k = cam.intrinsics
            assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (61.25, 60.5, 30.75, 22.25, W, H)
            assert k.distortion == pytest.approx((0.1, -0.05, 0.001, 0.002, 0.0))
            assert cam.distortion_model == "brown_conrady"
            first = cam.read(timeout=5.0)
            assert first.depth.dtype == np.float32 and first.depth.shape == (H, W)
            assert first.depth[5, 5] == np.float32(9000) * np.float32(cam.depth_scale)
            assert first.depth[5, 5] == pytest.approx(0.9, abs=1e-6)
            assert first.depth[0, 0] == 0.0 and first.depth[1, 1] == 0.0
            assert first.intrinsics == k and first.frame_id == "camera"
            assert first.timestamp == clock.now() == 100.0  # the first frame anchors the stamps
            t_first = first.timestamp
            later = read_new(cam, feeder, 3)
            assert later.sequence == first.sequence + 3
            assert cam.last_timestamp_domain == "global_time"
            # device stamps, not arrival: exactly 3 frame periods of the device's clock later
            assert later.timestamp - t_first == pytest.approx(3 / 30.0, abs=1e-6)
            assert cam.last_device_stamp_ms == pytest.approx(123456.0 + 3000 / 30.0, abs=1e-3)
            h = cam.health()
            assert h.counters["frames"] == 4 and h.counters.get("dropped_frames", 0) == 0
    finally:
        feeder.close()


def test_device_stamps_are_re_anchored_when_they_jump(clock):
    sw = SoftwareRealSense()
    feeder = LockstepFeeder(sw, clock, [plane(1000)])
    cam = camera(sw, clock, max_clock_offset_s=0.2)
    feeder.attach(cam)
    try:
        with cam:
            cam.read(timeout=5.0)
            read_new(cam, feeder)
            feeder.stamp0_ms += 5000.0  # the device's clock jumps (a firmware reset)
            feeder.step_to(clock.now() + 1 / 30)
            late = cam.read(timeout=5.0)
            assert late.timestamp == pytest.approx(clock.now(), abs=0.05)
            assert cam.counters["timestamp_resyncs"] == 1
    finally:
        feeder.close()


def test_serial_selects_the_camera_and_modes_are_checked(clock):
    a = SoftwareRealSense("AAA-111")
    b = SoftwareRealSense("BBB-222", depth_units=0.00025)
    feeder = LockstepFeeder(b, clock, [plane(4000)])
    cam = camera([a, b], clock, serial="BBB-222")
    feeder.attach(cam)
    try:
        with cam:
            assert cam.serial == "BBB-222" and cam.depth_scale == pytest.approx(0.00025)
            assert cam.read(timeout=5.0).depth[0, 0] == pytest.approx(1.0)
    finally:
        feeder.close()
    with pytest.raises(DeviceError, match=r"no RealSense with serial 'CCC'; connected: AAA-111, BBB-222"):
        camera([a, b], clock, serial="CCC").connect()
    with pytest.raises(DeviceError, match=r"no .*640x480@30.*offers 32x24@15, 64x48@30"):
        RealSenseCamera("rs", RealSenseParams(), clock, rs, lambda: [a.device]).connect()
    with pytest.raises(DeviceError, match="no RealSense device found"):
        RealSenseCamera("rs", RealSenseParams(), clock, rs, lambda: []).connect()


def test_decimation_gives_the_intrinsics_librealsense_computes(clock):
    sw = SoftwareRealSense(width=W, height=H, focal=(50.0, 50.0), center=(31.5, 23.5))
    feeder = LockstepFeeder(sw, clock, [step_scene(800, 1600)])
    for magnitude in (2, 3):
        cam = camera(sw, clock, decimation=magnitude)
        feeder.attach(cam)
        with cam:
            predicted = cam.intrinsics
            frame = cam.read(timeout=5.0)
            assert frame.intrinsics == predicted  # the library's output profile
            assert predicted == decimated_intrinsics(
                CameraIntrinsics(50.0, 50.0, 31.5, 23.5, W, H), magnitude
            )
            assert frame.depth.shape == (predicted.height, predicted.width)
            real_w = W // magnitude
            assert frame.depth[2, 1] == pytest.approx(0.8)
            assert frame.depth[2, real_w - 2] == pytest.approx(1.6)
    feeder.close()


def test_hole_filling_spatial_and_temporal_filters(clock):
    rng = np.random.default_rng(3)
    clean = step_scene(800, 1600)
    noisy = [np.clip(clean + rng.normal(0, 8, clean.shape), 1, None).astype(np.uint16) for _ in range(8)]
    holed = [n.copy() for n in noisy]
    for n in holed:
        n[20:24, 40:44] = 0

    def run(frames, n=6, **params):
        feeder = LockstepFeeder(SoftwareRealSense(), clock, frames)
        cam = camera(feeder.camera, clock, **params)
        feeder.attach(cam)
        try:
            with cam:
                cam.read(timeout=5.0)
                return read_new(cam, feeder, n)
        finally:
            feeder.close()

    raw = run(holed)
    assert np.count_nonzero(raw.depth == 0) == 16
    filled = run(holed, hole_filling="farthest_from_around")
    assert np.count_nonzero(filled.depth == 0) == 0
    assert filled.depth[21, 41] == pytest.approx(1.6, abs=0.05)  # from the far side around the hole
    spatial = run(noisy, spatial={"magnitude": 2, "smooth_alpha": 0.5, "smooth_delta": 20})
    temporal = run(noisy, temporal={"smooth_alpha": 0.2, "smooth_delta": 50, "persistence": 0})
    far = (slice(5, 40), slice(40, 60))
    near = (slice(5, 40), slice(4, 28))
    sigma_raw = float(np.std(raw.depth[far]))
    for filtered in (spatial, temporal):
        assert float(np.std(filtered.depth[far])) < 0.7 * sigma_raw  # less noise ...
        assert float(np.median(filtered.depth[near])) == pytest.approx(0.8, abs=0.01)  # ... same step
        assert float(np.median(filtered.depth[far])) == pytest.approx(1.6, abs=0.02)


def test_colour_is_aligned_through_rs_align(clock):
    sw = SoftwareRealSense(color=True)
    colors = [np.full((H, W, 3), (10 * k, 20, 30), np.uint8) for k in range(1, 4)]
    feeder = LockstepFeeder(sw, clock, [plane(1500)], colors=colors, wait=False)  # the syncer decides
    cam = camera(sw, clock, color=True)
    feeder.attach(cam)
    try:
        with cam:
            frame = None
            for _ in range(40):  # the syncer pairs depth and colour once it has seen both
                clock.sleep_until(clock.now() + 1 / 30)
                try:
                    frame = cam.read(timeout=0.5)
                except DeviceTimeout:
                    continue
                if frame.color is not None:
                    break
            assert frame is not None and frame.color is not None
            assert frame.color.shape == (H, W, 3) and tuple(frame.color[0, 0][1:]) == (20, 30)
            assert frame.depth[H // 2, W // 2] == pytest.approx(1.5, abs=1e-3)
    finally:
        feeder.close()


def test_stale_duplicate_and_dropped_frames_are_counted(clock):
    sw = SoftwareRealSense()
    cam = camera(sw, clock, stale_after_s=0.25)
    with cam:
        with pytest.raises(DeviceTimeout, match="no frame has arrived yet"):
            cam.read(timeout=0.02)
        deadline = time.monotonic() + 20
        while cam._last_number != 7:  # frames between the sensor's open() and start() are dropped
            assert time.monotonic() < deadline, "the reader never took a frame"
            sw.push(plane(1007), 7, 1000.0 + 7 * 33.3)
            time.sleep(0.05)
        duplicates = cam.counters["duplicate_frames"]
        for number in (7, 10):  # a repeat, then two frames lost on the way
            sw.push(plane(1000 + number), number, 1000.0 + number * 33.3)
        while cam._last_number != 10:
            assert time.monotonic() < deadline, "the reader never took frame 10"
            time.sleep(0.005)
        frame = cam.read(timeout=5.0)
        assert frame.depth[0, 0] == pytest.approx(1.010)
        assert cam.counters["duplicate_frames"] == duplicates + 1 and cam.counters["dropped_frames"] == 2
        clock.advance(0.3)  # no new frame from the device: stale
        with pytest.raises(DeviceTimeout, match="stale"):
            cam.read(timeout=0.02)
        assert cam.counters["stale_frames"] == 1


def test_conformance():
    sw = SoftwareRealSense()
    clock = SimClock()
    feeder = LockstepFeeder(sw, clock, [plane(1200), step_scene(700, 1400)])

    def factory() -> RealSenseCamera:
        cam = camera(sw, clock)
        feeder.attach(cam)
        return cam

    try:
        check_depth_camera(factory, frames=4)
    finally:
        feeder.close()


def dense_step(current: np.ndarray, reference: np.ndarray, clock: SimClock):
    """One dense-law step on a current and a reference frame read through the backend, and the same
    step on the raw arrays converted by hand (the backend must not change what the law sees)."""
    frames = []
    for raw in (current, reference):
        feeder = LockstepFeeder(SoftwareRealSense(), clock, [raw])
        cam = camera(feeder.camera, clock)
        feeder.attach(cam)
        try:
            with cam:
                frames.append(cam.read(timeout=5.0))
        finally:
            feeder.close()
    direct = [DepthFrame((r * np.float32(0.001)).astype(np.float32), frames[0].intrinsics, 0.0)
              for r in (current, reference)]
    law = DenseDepthLaw(DenseDepthParams())
    return law.step(frames[0], frames[1]), law.step(direct[0], direct[1])


def test_dense_law_step_on_realsense_frames(clock):
    # the surface 5 cm farther than in the reference: move forward (+z) above all
    out, direct = dense_step(bumps(1000), bumps(950), clock)
    assert out.status == direct.status == StepStatus.OK
    v = out.twist.vector
    assert v[2] > 0 and v[2] == np.max(np.abs(v[:3])), v
    np.testing.assert_allclose(v, direct.twist.vector, rtol=1e-4, atol=1e-7)
    # a step edge seen 3 px left of where it should be: a sideways move, not a forward one
    shifted = step_scene(800, 1600) + bumps(0).astype(np.uint16)
    reference = np.roll(shifted, 3, axis=1)
    out, direct = dense_step(shifted, reference, clock)
    assert out.status == direct.status == StepStatus.OK
    v = out.twist.vector
    assert abs(v[0]) + abs(v[4]) > abs(v[2]), v
    np.testing.assert_allclose(v, direct.twist.vector, rtol=1e-4, atol=1e-7)


@pytest.mark.skipif(not (TUM_DIR / "depth.txt").is_file(), reason=f"TUM fr1/xyz excerpt not at {TUM_DIR}")
def test_tum_frames_through_realsense_match_the_replay_and_the_law():
    """Real Kinect frames (5000 units per metre) pushed through librealsense with depth units
    1/5000 m: the same metres as the replay backend, and the same dense-law twist."""
    seq = tum.load_sequence(TUM_DIR)
    picks = [0, 6, 12]
    raws = [cv2.imread(str(seq.depth_path(i)), cv2.IMREAD_UNCHANGED) for i in picks]
    clock = SimClock()
    sw = SoftwareRealSense(width=640, height=480, depth_units=1 / 5000, focal=(525.0, 525.0),
                           center=(319.5, 239.5), extra_modes=())
    feeder = LockstepFeeder(sw, clock, raws)
    cam = RealSenseCamera("rs", RealSenseParams(width=640, height=480), clock, rs, lambda: [sw.device])
    feeder.attach(cam)
    frames = []
    try:
        with cam:
            frames.append(cam.read(timeout=5.0))
            for _ in picks[1:]:
                frames.append(read_new(cam, feeder))
    finally:
        feeder.close()
    law = DenseDepthLaw(DenseDepthParams())
    for frame, raw in zip(frames, raws, strict=True):
        np.testing.assert_allclose(frame.depth, tum.depth_from_png(raw), rtol=1e-6, atol=0)
        np.testing.assert_array_equal(frame.depth == 0, raw == 0)
    for a, b in ((0, 1), (1, 2), (2, 0)):
        via_rs = law.step(frames[a], frames[b])
        via_png = law.step(
            DepthFrame(tum.depth_from_png(raws[a]), tum.TUM_DEFAULT_INTRINSICS, 0.0),
            DepthFrame(tum.depth_from_png(raws[b]), tum.TUM_DEFAULT_INTRINSICS, 0.0),
        )
        assert via_rs.status == via_png.status == StepStatus.OK
        va, vb = via_rs.twist.vector, via_png.twist.vector
        assert float(va @ vb / (np.linalg.norm(va) * np.linalg.norm(vb))) > 0.999


def test_a_realsense_rig_builds_through_the_registry(monkeypatch):
    rig = parse_rig({
        "name": "rs", "clock": {"type": "sim"},
        "devices": {"camera": {"kind": "depth_camera", "backend": "realsense",
                               "params": {"serial": "nope", "spatial": {"magnitude": 3}}}},
    })
    built = build_rig(rig)
    cam = built["camera"]
    assert isinstance(cam, RealSenseCamera) and cam.params.spatial.magnitude == 3
    with pytest.raises(DeviceError, match="no RealSense"):  # no USB camera on this machine
        cam.connect()
    built.close()


def test_without_the_bindings_the_error_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # "import pyrealsense2" fails
    with pytest.raises(MissingDependencyError) as err:
        RealSenseCamera("rs", RealSenseParams(), SimClock())
    assert INSTALL_HINT in str(err.value) and "depthservo[realsense]" in str(err.value)
