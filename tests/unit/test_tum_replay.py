"""TUM RGB-D layout: the replay backend on real Kinect data, record -> replay round trips, errors."""

from __future__ import annotations

import os
from pathlib import Path
from typing import ClassVar

import cv2
import numpy as np
import pytest
import yaml
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial.transform import Rotation

from depthservo.hal.cameras import tum_format as tum
from depthservo.hal.cameras.replay import EndOfSequence, ReplayCamera, ReplayGroundTruthCamera
from depthservo.hal.clock import SimClock
from depthservo.hal.config import load_rig
from depthservo.hal.errors import ConfigError
from depthservo.hal.interfaces import DepthCamera, GroundTruth
from depthservo.hal.registry import backends
from depthservo.hal.rig import DeviceContext, build_rig, single_device_rig
from depthservo.hal.types import CameraIntrinsics, DepthFrame, Pose
from depthservo.tools.recording import record_rig

REPO = Path(__file__).resolve().parents[2]
TUM_DIR = Path(os.environ.get("DEPTHSERVO_TUM_DIR", REPO.parent / "shared" / "data" / "tum_fr1_xyz"))
requires_tum = pytest.mark.skipif(
    not (TUM_DIR / "depth.txt").is_file(),
    reason=f"TUM fr1/xyz excerpt not found at {TUM_DIR} (set DEPTHSERVO_TUM_DIR)",
)
RIG_FILE = REPO / "configs" / "replay_tum_fr1_xyz.yaml"


def replay(path: Path, clock: SimClock | None = None, **params: object) -> ReplayCamera:
    rig = single_device_rig("replay", {"path": str(path), **params}, "replay", clock or SimClock())
    cam = rig["replay"]
    assert isinstance(cam, ReplayCamera)
    cam.activate()
    return cam


def tum_list(path: Path) -> list[tuple[float, str]]:
    rows = []
    for line in path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            stamp, name = line.split()
            rows.append((float(stamp), name))
    return rows


# -- the real sequence -------------------------------------------------------------------------------
@requires_tum
def test_real_frames_are_served_in_metres_with_tum_intrinsics():
    cam = replay(TUM_DIR)
    assert isinstance(cam, ReplayGroundTruthCamera) and isinstance(cam, GroundTruth)
    intr = cam.intrinsics
    assert (intr.fx, intr.fy, intr.cx, intr.cy) == (525.0, 525.0, 319.5, 239.5)
    assert (intr.width, intr.height) == (640, 480)
    depth_rows = tum_list(TUM_DIR / "depth.txt")
    assert cam.frame_count == len(depth_rows) == 37
    rgb_rows = tum_list(TUM_DIR / "rgb.txt")
    clock = cam.clock
    for i in (0, 11, 36):
        clock.set(cam._t0 + depth_rows[i][0] - depth_rows[0][0])
        frame = cam.read()
        assert frame.sequence == i
        png = cv2.imread(str(TUM_DIR / depth_rows[i][1]), cv2.IMREAD_UNCHANGED)
        assert png.dtype == np.uint16
        for v, u in ((240, 320), (100, 100), (400, 560), (50, 600)):
            assert frame.depth[v, u] == pytest.approx(png[v, u] / 5000.0, abs=1e-6)
        np.testing.assert_array_equal(frame.depth == 0, png == 0)
        valid = frame.depth[png > 0]
        assert 0.3 < float(np.median(valid)) < 4.0  # a real indoor Kinect scene
        assert np.max(np.abs(frame.depth.astype(np.float64) - png / 5000.0)) < 1e-6
        # colour: the rgb.txt image nearest in time, as RGB
        k = int(np.argmin([abs(s - depth_rows[i][0]) for s, _ in rgb_rows]))
        bgr = cv2.imread(str(TUM_DIR / rgb_rows[k][1]), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(frame.color, bgr[:, :, ::-1])
    assert cam.counters["frames"] == 3


@requires_tum
def test_rig_file_resolves_its_path_relative_to_itself():
    expected = (RIG_FILE.parent / "../../shared/data/tum_fr1_xyz").resolve()
    if not (expected / "depth.txt").is_file():
        pytest.skip(f"the rig's relative data folder {expected} is absent (the data is elsewhere: {TUM_DIR})")
    rig = build_rig(load_rig(RIG_FILE), source=str(RIG_FILE))
    with rig:
        cam = rig["camera"]
        assert isinstance(cam, ReplayCamera)
        assert cam.root == expected
        frame = cam.read()
        assert frame.depth.shape == (480, 640) and frame.valid_fraction > 0.5


@requires_tum
def test_recorded_rate_follows_the_device_clock_then_ends():
    clock = SimClock(100.0)
    cam = replay(TUM_DIR, clock)
    stamps = [s for s, _ in tum_list(TUM_DIR / "depth.txt")]
    for i in range(1, len(stamps)):
        due = 100.0 + stamps[i] - stamps[0]
        clock.set(due - 1e-4)
        assert cam.read().sequence == i - 1
        clock.set(due)
        frame = cam.read()
        assert frame.sequence == i
        assert frame.timestamp == pytest.approx(due, abs=1e-9)
    clock.set(100.0 + stamps[-1] - stamps[0] + cam.period + 1e-3)
    with pytest.raises(EndOfSequence, match="37 frames"):
        cam.read()
    assert cam.counters["end_of_sequence"] == 1


@requires_tum
def test_fixed_rate_and_loop():
    clock = SimClock()
    cam = replay(TUM_DIR, clock, rate=10.0, loop=True)
    assert cam.rate_hz == pytest.approx(10.0)
    clock.set(0.55)
    assert cam.read().sequence == 5
    clock.set(3.7)  # 37 frames at 10 Hz: the second lap starts
    frame = cam.read()
    assert frame.sequence == 37 and cam.current_index == 0
    first = cam.frame_at(0)
    np.testing.assert_array_equal(frame.depth, first.depth)
    clock.set(3.7 + 3.7 * 2 + 0.25)
    assert cam.read().sequence == 3 * 37 + 2


@requires_tum
def test_ground_truth_is_interpolated_to_the_frame_stamps():
    clock = SimClock()
    cam = replay(TUM_DIR, clock)
    gt = np.array(
        [[float(x) for x in line.split()] for line in (TUM_DIR / "groundtruth.txt").read_text().splitlines()
         if line.strip() and not line.startswith("#")]
    )
    stamps = [s for s, _ in tum_list(TUM_DIR / "depth.txt")]
    for i in (0, 9, 30):
        clock.set(cam._t0 + stamps[i] - stamps[0])
        pose = cam.true_pose()
        assert isinstance(pose, Pose) and pose.parent == "world"
        b = int(np.searchsorted(gt[:, 0], stamps[i]))
        a = b - 1
        s = (stamps[i] - gt[a, 0]) / (gt[b, 0] - gt[a, 0])
        assert 0.0 <= s <= 1.0
        # the translation lies on the segment between the two motion-capture samples, at s
        np.testing.assert_allclose(pose.translation, (1 - s) * gt[a, 1:4] + s * gt[b, 1:4], atol=1e-9)
        # the rotation is the fraction s of the way from sample a to sample b (slerp)
        ra, rb = Rotation.from_quat(gt[a, 4:]), Rotation.from_quat(gt[b, 4:])
        r = Rotation.from_matrix(pose.rotation)
        total = (ra.inv() * rb).magnitude()
        assert (ra.inv() * r).magnitude() == pytest.approx(s * total, abs=1e-7)
        assert (r.inv() * rb).magnitude() == pytest.approx((1 - s) * total, abs=1e-7)


@requires_tum
def test_recording_the_real_replay_is_bit_exact(tmp_path: Path):
    """``depthservo record`` of the replay rig, replayed again, gives the same arrays and poses."""
    rig_file = tmp_path / "rig.yaml"
    rig_file.write_text(yaml.safe_dump({
        "name": "replay_again", "clock": {"type": "sim"},
        "devices": {
            "camera": {"kind": "depth_camera", "backend": "replay", "params": {"path": str(TUM_DIR)}}
        },
    }))
    out = tmp_path / "rec"
    n = 12  # of the 37, to keep the test fast (PNG encoding at 640x480)
    summary = record_rig(load_rig(rig_file), "camera", out, frames=n)
    assert summary.frames == n
    original = replay(TUM_DIR)
    again = replay(out)
    assert again.frame_count == n
    assert again.intrinsics == original.intrinsics
    np.testing.assert_allclose(again.offsets, original.offsets[:n], atol=2e-6)
    for i in range(n):
        a, b = original.frame_at(i), again.frame_at(i)
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(a.color, b.color)
        np.testing.assert_allclose(original.pose_at(i).matrix, again.pose_at(i).matrix, atol=1e-8)


# -- a synthetic camera: record -> replay ------------------------------------------------------------
class SyntheticCamera(DepthCamera, GroundTruth):
    """A moving tilted plane with colour and a known pose; keeps every frame it served."""

    class Params(BaseModel):
        model_config = ConfigDict(extra="forbid")
        width: int = Field(40, gt=0)
        height: int = Field(30, gt=0)
        rate_hz: float = Field(15.0, gt=0)

    served: ClassVar[list[tuple[DepthFrame, np.ndarray]]] = []

    def __init__(self, name: str, params: Params, clock: SimClock) -> None:
        super().__init__(name, clock)
        self.params = params
        self._intr = CameraIntrinsics(35.0, 36.0, 19.3, 14.8, params.width, params.height)
        self._rng = np.random.default_rng(7)

    @classmethod
    def build(cls, name: str, params: Params, ctx: DeviceContext) -> SyntheticCamera:
        return cls(name, params, ctx.clock)

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intr

    @property
    def rate_hz(self) -> float:
        return self.params.rate_hz

    def _pose(self, t: float) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = Rotation.from_rotvec([0.1 * t, -0.2 * t, 0.05]).as_matrix()
        m[:3, 3] = [0.3 * t, -0.1, 1.0 + 0.05 * t]
        return m

    def true_pose(self) -> Pose:
        return Pose(self._pose(self.clock.now()), "world", "camera")

    def _read_frame(self, timeout: float | None) -> DepthFrame:
        t = self.clock.now()
        h, w = self._intr.shape
        v, u = np.mgrid[0:h, 0:w]
        depth = (0.8 + 0.01 * u + 0.02 * v + 0.1 * t + self._rng.uniform(0, 1e-3, (h, w))).astype(np.float32)
        depth[:3, :5] = 0.0  # no measurement
        depth[-1, -1] = 20.0  # beyond the 13.1 m a 16-bit PNG at 5000 can hold
        color = self._rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        frame = DepthFrame(depth, self._intr, t, "camera", len(self.served), color=color)
        SyntheticCamera.served.append((frame, self._pose(t)))
        return frame


def test_recording_a_camera_replays_identically(tmp_path: Path):
    backends.register("test.synthetic_tum", SyntheticCamera)
    SyntheticCamera.served.clear()
    rig_file = tmp_path / "synthetic.yaml"
    rig_file.write_text(yaml.safe_dump({
        "name": "synthetic", "clock": {"type": "sim"},
        "devices": {"cam": {"kind": "depth_camera", "backend": "test.synthetic_tum", "params": {}}},
    }))
    out = tmp_path / "rec"
    assert record_rig(load_rig(rig_file), "cam", out, frames=12).frames == 12
    assert len(SyntheticCamera.served) == 12
    assert sorted(p.name for p in out.iterdir()) == [
        "depth", "depth.txt", "groundtruth.txt", "intrinsics.yaml", "rgb", "rgb.txt"
    ]
    png = cv2.imread(str(out / tum_list(out / "depth.txt")[3][1]), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16 and png.shape == (30, 40)

    clock = SimClock()
    cam = replay(out, clock)
    assert isinstance(cam, GroundTruth)
    assert cam.intrinsics == SyntheticCamera.served[0][0].intrinsics
    assert cam.rate_hz == pytest.approx(15.0, rel=1e-4)
    for i, (orig, pose) in enumerate(SyntheticCamera.served):
        clock.set(orig.timestamp)
        got = cam.read()
        assert got.sequence == i
        assert got.timestamp == pytest.approx(orig.timestamp, abs=1e-6)
        expected = tum.depth_from_png(tum.quantise_depth(orig.depth)[0])
        np.testing.assert_array_equal(got.depth, expected)  # bit-exact after the 1/5000 quantisation
        assert np.max(np.abs(got.depth[1:-1] - orig.depth[1:-1])) <= 0.5 / 5000 + 1e-7
        assert got.depth[0, 0] == 0.0 and got.depth[-1, -1] == 0.0  # no measurement / out of range
        np.testing.assert_array_equal(got.color, orig.color)
        np.testing.assert_allclose(cam.true_pose().matrix, pose, atol=1e-7)


# -- errors naming the file and the line ---------------------------------------------------------------
def write_folder(root: Path, n: int = 4, shape: tuple[int, int] = (12, 16)) -> list[tuple[float, str]]:
    (root / "depth").mkdir(parents=True)
    rows = []
    for i in range(n):
        stamp = 10.0 + i / 30.0
        name = f"depth/{stamp:.6f}.png"
        cv2.imwrite(str(root / name), np.full(shape, 5000 + 100 * i, np.uint16))
        rows.append((stamp, name))
    tum.write_list(root / "depth.txt", rows, "depth maps")
    return rows


def test_a_folder_without_intrinsics_gets_the_scaled_tum_defaults(tmp_path: Path):
    write_folder(tmp_path, shape=(240, 320))
    cam = replay(tmp_path)
    assert not isinstance(cam, GroundTruth) and not cam.has_ground_truth
    assert cam.intrinsics == tum.TUM_DEFAULT_INTRINSICS.scaled(320, 240)
    assert cam.intrinsics.fx == 262.5 and cam.intrinsics.cx == 159.5
    frame = cam.read()
    assert frame.color is None and float(frame.depth[0, 0]) == pytest.approx(1.0)
    over = replay(tmp_path, intrinsics={"fx": 300.0, "cy": 120.0}, depth_scale=1000.0)
    assert (over.intrinsics.fx, over.intrinsics.fy, over.intrinsics.cy) == (300.0, 262.5, 120.0)
    assert float(over.read().depth[0, 0]) == pytest.approx(5.0)


def test_missing_folder_and_missing_list(tmp_path: Path):
    with pytest.raises(ConfigError, match="not a folder"):
        replay(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match=r"depth\.txt: no such file"):
        replay(tmp_path / "empty")


def test_listed_file_missing_names_list_and_line(tmp_path: Path):
    rows = write_folder(tmp_path)
    (tmp_path / rows[2][1]).unlink()
    with pytest.raises(tum.TumFormatError) as err:
        replay(tmp_path)
    assert err.value.path == str(tmp_path / "depth.txt") and err.value.line == 6  # 3 comment lines
    assert rows[2][1] in str(err.value) and "line 6" in str(err.value)


def test_unsorted_stamps_name_the_line(tmp_path: Path):
    rows = write_folder(tmp_path)
    rows[1], rows[2] = rows[2], rows[1]
    tum.write_list(tmp_path / "depth.txt", rows, "depth maps")
    with pytest.raises(ConfigError, match=r"depth\.txt: line 6: time stamps must increase"):
        replay(tmp_path)


def test_malformed_list_line(tmp_path: Path):
    write_folder(tmp_path)
    with (tmp_path / "depth.txt").open("a") as f:
        f.write("10.5\n")
    with pytest.raises(ConfigError, match=r"line 8: expected 'timestamp filename'"):
        replay(tmp_path)


def test_bad_png_names_the_image_and_where_it_is_listed(tmp_path: Path):
    rows = write_folder(tmp_path)
    (tmp_path / rows[0][1]).write_bytes(b"not a png at all")
    with pytest.raises(tum.TumFormatError, match="not a readable PNG") as err:
        replay(tmp_path)
    assert err.value.path == str(tmp_path / rows[0][1]) and "depth.txt line 4" in str(err.value)
    # a bad image later in the sequence fails when it is served, and is counted
    rows = write_folder(tmp_path / "b")
    cv2.imwrite(str(tmp_path / "b" / rows[2][1]), np.zeros((12, 16), np.uint8))  # 8-bit, not 16-bit
    clock = SimClock()
    cam = replay(tmp_path / "b", clock)
    clock.set(2.0 / 30.0)
    with pytest.raises(tum.TumFormatError, match="16-bit single-channel"):
        cam.read()
    assert cam.counters["bad_frames"] == 1


def test_bad_groundtruth_and_intrinsics(tmp_path: Path):
    write_folder(tmp_path)
    (tmp_path / "groundtruth.txt").write_text("# gt\n10.0 0 0 0 0 0 0 1\n10.1 0 0 zero 0 0 0 1\n")
    with pytest.raises(ConfigError, match=r"groundtruth\.txt: line 3: pose .* is not numeric"):
        replay(tmp_path)
    (tmp_path / "groundtruth.txt").unlink()
    tum.write_intrinsics(tmp_path / "intrinsics.yaml", CameraIntrinsics(20, 20, 7.5, 5.5, 32, 24))
    with pytest.raises(ConfigError, match=r"intrinsics\.yaml: states 32x24 but .* is 16x12"):
        replay(tmp_path)


# -- pure helpers --------------------------------------------------------------------------------------
def test_quantisation_and_association():
    depth = np.array([[1.0, 0.0, np.nan, -1.0, 13.2, 13.1, 0.00011]], np.float32)
    raw, too_far = tum.quantise_depth(depth)
    assert raw.tolist() == [[5000, 0, 0, 0, 0, 65500, 1]] and too_far == 1
    assert tum.depth_from_png(raw)[0, 0] == np.float32(1.0)
    idx = tum.associate_nearest([1.0, 2.0, 3.0, 9.0], [0.99, 1.5, 2.012, 3.05], max_difference=0.02)
    assert idx.tolist() == [0, 2, -1, -1]
