"""ROS 2 bags both ways: record simulated runs (rosbag2 and MCAP), replay them bit-exactly, read them
with the MCAP library's own ROS 2 decoder (what Foxglove uses), and servo offline on a bag of the
TUM frames with the same result as on the TUM folder."""

from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from depthservo.controllers.base import LawOutput
from depthservo.controllers.loop import StepRecord
from depthservo.hal.cameras import rosbag_format as bag
from depthservo.hal.cameras.replay import ReplayCamera, ReplayGroundTruthCamera, ReplayParams
from depthservo.hal.clock import SimClock
from depthservo.hal.config import load_rig, parse_rig
from depthservo.hal.errors import ConfigError
from depthservo.hal.rig import BuildContext
from depthservo.hal.types import CameraIntrinsics, DepthFrame
from depthservo.tools.experiments.base import RunContext
from depthservo.tools.experiments.dense_servo.params import DenseServoParams
from depthservo.tools.experiments.dense_servo.run import DenseServoExperiment
from depthservo.tools.recording import RecordingObserver, open_recording, record_rig

pytest.importorskip("rosbags")

REPO = Path(__file__).resolve().parents[2]
TUM_DIR = Path(os.environ.get("DEPTHSERVO_TUM_DIR", REPO.parent / "shared" / "data" / "tum_fr1_xyz"))
DEMO_RIG = REPO / "tools" / "experiments" / "dense_servo" / "demo_rig.yaml"
requires_tum = pytest.mark.skipif(
    not (TUM_DIR / "depth.txt").is_file(), reason=f"no TUM excerpt at {TUM_DIR}"
)


def replay(path: Path, clock: SimClock | None = None, **params: object) -> ReplayCamera:
    ctx = BuildContext(rig=None, clock=clock or SimClock(), source="")  # type: ignore[arg-type]
    cam = ReplayCamera.build("replay", ReplayParams(path=str(path), **params), ctx)
    cam.activate()
    return cam


class Keep:
    """Keeps every frame and command a run's observers saw."""

    def __init__(self) -> None:
        self.frames: list[DepthFrame] = []
        self.twists: list[np.ndarray] = []

    def __call__(self, record: StepRecord, out: LawOutput, frame: Any) -> None:
        self.frames.append(frame)
        self.twists.append(out.twist.vector.copy())


def simulated_run(out: Path, fmt: str, iterations: int = 12) -> Keep:
    """The dense demo (80x60, noise on) for a few steps, recorded by a RecordingObserver."""
    rig: dict[str, Any] = copy.deepcopy(yaml.safe_load(DEMO_RIG.read_text()))
    rig["devices"]["camera"]["params"].update(width=80, height=60)
    rig["controller"]["params"].setdefault("policy", {})["max_iterations"] = iterations
    config = parse_rig(rig, "<bag test>")
    recorder = RecordingObserver(open_recording(out, fmt))  # type: ignore[arg-type]
    keep = Keep()
    exp = DenseServoExperiment(DenseServoParams.model_validate(config.experiment.params))
    exp.execute(RunContext(config, "<bag test>", None, [keep, recorder]))
    recorder.close()
    assert len(keep.frames) == iterations
    return keep


@pytest.mark.parametrize("fmt", ["rosbag2", "mcap"])
def test_a_recorded_servo_run_replays_bit_exactly(tmp_path: Path, fmt: str):
    out = tmp_path / f"run_{fmt}"
    keep = simulated_run(out, fmt)
    storage = next(out.glob("*.mcap" if fmt == "mcap" else "*.db3"))
    assert (out / "metadata.yaml").is_file() and storage.stat().st_size > 0
    cam = replay(out)
    assert cam.frame_count == len(keep.frames)
    assert cam.intrinsics == keep.frames[0].intrinsics  # from the CameraInfo
    for i, orig in enumerate(keep.frames):
        got = cam.frame_at(i)
        np.testing.assert_array_equal(got.depth, orig.depth)  # 32FC1: bit-exact
        assert bag.stamp_ns(cam.recorded_stamp(i)) == bag.stamp_ns(orig.timestamp)  # to the nanosecond
    np.testing.assert_allclose(cam.offsets, [f.timestamp - keep.frames[0].timestamp for f in keep.frames],
                               atol=1e-9)
    twists = [(t, m) for topic, t, m in bag.iter_messages(out) if topic == bag.BagTopics().twist]
    assert len(twists) == len(keep.twists)
    for (t_ns, msg), v, f in zip(twists, keep.twists, keep.frames, strict=True):
        got = [msg.twist.linear.x, msg.twist.linear.y, msg.twist.linear.z,
               msg.twist.angular.x, msg.twist.angular.y, msg.twist.angular.z]
        np.testing.assert_array_equal(got, v)
        assert t_ns == bag.stamp_ns(f.timestamp) and msg.header.frame_id == "camera_depth_optical_frame"


def test_the_mcap_opens_with_the_mcap_librarys_ros2_decoder(tmp_path: Path):
    """What Foxglove does: MCAP schemas (ros2msg) embedded, messages decoded without rosbags."""
    mcap_reader = pytest.importorskip("mcap.reader")
    decoder = pytest.importorskip("mcap_ros2.decoder")
    out = tmp_path / "run"
    keep = simulated_run(out, "mcap", iterations=4)
    with open(next(out.glob("*.mcap")), "rb") as f:
        reader = mcap_reader.make_reader(f, decoder_factories=[decoder.DecoderFactory()])
        seen: dict[str, int] = {}
        images = []
        for schema, channel, _message, decoded in reader.iter_decoded_messages():
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
            if channel.topic == "/camera/depth/image_rect_raw":
                images.append(decoded)
            if channel.topic == "/camera/depth/camera_info":
                assert decoded.k[0] == pytest.approx(keep.frames[0].intrinsics.fx)
    assert seen["/camera/depth/image_rect_raw"] == seen["/camera/depth/camera_info"] == 4
    assert seen["/servo_node/delta_twist_cmds"] == 4
    assert images[0].encoding == "32FC1" and images[0].width == 80 and images[0].height == 60
    np.testing.assert_array_equal(
        np.frombuffer(bytes(images[2].data), "<f4").reshape(60, 80), keep.frames[2].depth
    )


@pytest.mark.parametrize("fmt", ["rosbag2", "mcap", "tum"])
def test_record_rig_writes_every_stream_of_the_corridor_rig(tmp_path: Path, fmt: str):
    """A wheeled base, an IMU and a camera (seed 004's rig), recorded while idle."""
    config = load_rig(REPO / "configs" / "sim_corridor_kurt2.yaml")
    data = config.model_dump(mode="json")
    data["devices"]["camera"]["params"].update(width=80, height=60)
    config = parse_rig(data, "<corridor>")
    out = tmp_path / "rec"
    summary = record_rig(config, "camera", out, frames=5, fmt=fmt)  # type: ignore[arg-type]
    assert summary.frames == 5
    cam = replay(out)
    assert cam.frame_count == 5 and cam.intrinsics.shape == (60, 80)
    if fmt == "tum":
        return
    assert set(summary.streams) == {"imu", "odometry"}
    topics: dict[str, list[Any]] = {}
    for topic, _, msg in bag.iter_messages(out):
        topics.setdefault(topic, []).append(msg)
    assert len(topics["/odom"]) == 5 and topics["/odom"][0].child_frame_id == "base_link"
    assert topics["/odom"][0].header.frame_id == "odom"
    imu = topics["/imu/data"]
    span = (cam.recorded_stamp(4) - cam.recorded_stamp(0)) * 100  # 100 Hz IMU over the recording
    assert span - 2 <= len(imu) <= span + 2
    assert imu[0].header.frame_id == "imu_link" and abs(imu[0].linear_acceleration.z) > 5.0  # gravity
    stamps = [bag.header_ns(m) for m in imu]
    assert stamps == sorted(stamps)


def test_16uc1_millimetres_and_errors(tmp_path: Path):
    intr = CameraIntrinsics(30.0, 31.0, 9.5, 7.5, 20, 16)
    depth = np.full((16, 20), 1.2344, np.float32)
    depth[0, 0] = 0.0
    depth[1, 1] = 70.0  # beyond 65.535 m: no measurement
    writer = bag.BagWriter(tmp_path / "mm", "sqlite3", "16UC1")
    for k in range(3):
        writer.add_frame(DepthFrame(depth, intr, 10.0 + k / 30.0))
    assert not writer.add_frame(DepthFrame(depth, intr, 10.0))  # stamps must increase
    writer.close()
    cam = replay(tmp_path / "mm")
    got = cam.read()
    assert got.depth[5, 5] == np.float32(1234) / np.float32(1000.0)  # REP 118: millimetres
    assert got.depth[0, 0] == 0.0 and got.depth[1, 1] == 0.0
    assert cam.intrinsics == intr and not isinstance(cam, ReplayGroundTruthCamera)
    assert replay(tmp_path / "mm", depth_scale=500.0).read().depth[5, 5] == pytest.approx(2.468)
    with pytest.raises(ConfigError, match="no sensor_msgs/msg/Image topic '/nope'"):
        replay(tmp_path / "mm", depth_topic="/nope")
    with pytest.raises(ConfigError, match="not a readable ROS 2 bag"):
        (tmp_path / "broken.mcap").write_bytes(b"not an mcap")
        replay(tmp_path / "broken.mcap")


def tum_to_bag(out: Path, fmt: str = "mcap") -> ReplayCamera:
    """The TUM excerpt (depth, colour, ground truth) as a bag, through the recorder's own path."""
    clock = SimClock()
    src = replay(TUM_DIR, clock)
    recording = open_recording(out, fmt)  # type: ignore[arg-type]
    for i in range(src.frame_count):
        recording.add_frame(src.frame_at(i), src.pose_at(i).matrix)
    recording.close(src.intrinsics)
    return src


@requires_tum
def test_the_tum_excerpt_as_a_bag_replays_identically(tmp_path: Path):
    src = tum_to_bag(tmp_path / "tum_bag")
    again = replay(tmp_path / "tum_bag")
    assert isinstance(again, ReplayGroundTruthCamera)
    assert again.frame_count == src.frame_count and again.intrinsics == src.intrinsics
    for i in (0, 17, 36):
        a, b = src.frame_at(i), again.frame_at(i)
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(a.color, b.color)
        np.testing.assert_allclose(again.pose_at(i).matrix, src.pose_at(i).matrix, atol=1e-9)
    np.testing.assert_allclose(again.offsets, src.offsets, atol=1e-9)


@requires_tum
def test_dense_law_on_the_tum_bag_gives_the_same_cosines(tmp_path: Path, monkeypatch):
    """The real-data dense-law test, fed from the bag instead of the TUM folder."""
    from tests.unit import test_real_data_dense as real

    tum_to_bag(tmp_path / "tum_bag")
    recorded: dict[str, dict[str, Any]] = {}

    def run(path: Path, key: str) -> None:
        monkeypatch.setattr(real, "TUM_DIR", path)
        props: dict[str, Any] = {}
        real.test_dense_law_translation_agrees_with_ground_truth(lambda k, v: props.__setitem__(k, v))
        recorded[key] = props

    run(TUM_DIR, "tum")
    run(tmp_path / "tum_bag", "bag")
    # the depth is bit-exact; the poses go through float64 quaternions again (1e-16 differences)
    assert recorded["bag"]["mean_cosine"] == pytest.approx(recorded["tum"]["mean_cosine"], rel=1e-12)
    assert recorded["bag"]["cosine_per_k"] == recorded["tum"]["cosine_per_k"]
    assert recorded["tum"]["mean_cosine"] > real.MIN_MEAN_COSINE


def test_the_packaged_example_rig_reads_a_bag(tmp_path: Path):
    writer = bag.BagWriter(tmp_path / "b", "mcap")
    intr = CameraIntrinsics(30.0, 30.0, 9.5, 7.5, 20, 16)
    writer.add_frame(DepthFrame(np.ones((16, 20), np.float32), intr, 1.0))
    writer.close()
    rig = tmp_path / "rig.yaml"
    rig.write_text(yaml.safe_dump({
        "name": "bag", "clock": {"type": "sim"},
        "devices": {"camera": {"kind": "depth_camera", "backend": "replay",
                               "params": {"path": "b", "depth_topic": "/camera/depth/image_rect_raw"}}},
    }))
    from depthservo.hal.rig import build_rig

    with build_rig(load_rig(rig), source=str(rig)) as built:
        assert built["camera"].read().depth[0, 0] == 1.0


def test_record_command_writes_a_bag_and_a_reference_comes_out_of_it(tmp_path: Path, monkeypatch):
    """The README's workflow: record a rig into an MCAP bag, then take a reference PNG from it."""
    from tests.cli import run_cli

    rig: dict[str, Any] = yaml.safe_load((REPO / "configs" / "viper650_kinect_dense.yaml").read_text())
    rig["devices"]["camera"]["params"].update(width=80, height=60)
    rig.pop("experiment")
    rig_file = tmp_path / "rig.yaml"
    rig_file.write_text(yaml.safe_dump(rig))
    out = tmp_path / "bag"
    proc = run_cli("record", str(rig_file), "--device", "camera", "--format", "mcap", "--frames", "4",
                   "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "recorded 4 frames of camera" in proc.stdout and "joint states" in proc.stdout
    joints = [m for topic, _, m in bag.iter_messages(out, ["/joint_states"])]
    assert len(joints) == 4 and len(joints[0].name) == 6 and joints[0].position.shape == (6,)
    again = run_cli("record", str(rig_file), "--device", "camera", "--format", "mcap", "--frames", "4",
                    "--out", str(out))
    assert again.returncode == 1 and "--force" in again.stderr
    monkeypatch.setenv("DEPTHSERVO_BAG", str(out))
    goal = tmp_path / "goal"
    proc = run_cli("record", str(REPO / "configs" / "replay_bag.yaml"), "--device", "camera",
                   "--format", "tum", "--frames", "1", "--out", str(goal))
    assert proc.returncode == 0, proc.stderr
    png = next((goal / "depth").glob("*.png"))
    first = replay(out).frame_at(0)
    from depthservo.hal.cameras.tum_format import read_depth_png

    np.testing.assert_allclose(read_depth_png(png), first.depth, atol=0.5 / 5000 + 1e-7)
