"""The live view (tools/viewer.py) and the progress display: the observer's logging calls against a
fake recorder (no rerun needed), and an .rrd written by ``demo --viewer-save`` read back by
rerun-sdk when it is installed."""

from __future__ import annotations

import copy
import io
import subprocess
import sys
import types
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from rich.console import Console

from depthservo.hal.cameras.replay import ReplayCamera, ReplayParams
from depthservo.hal.clock import SimClock
from depthservo.hal.config import parse_rig
from depthservo.hal.rig import BuildContext
from depthservo.tools.commands.progress import ProgressBar, ProgressPrinter, progress_display
from depthservo.tools.experiments.base import RunContext
from depthservo.tools.experiments.dense_servo.params import DenseServoParams
from depthservo.tools.experiments.dense_servo.run import DenseServoExperiment
from depthservo.tools.viewer import INSTALL_HINT, ServoViewer, goal_T_camera
from tests.cli import ROOT, run_cli

DEMO_RIG = ROOT / "tools" / "experiments" / "dense_servo" / "demo_rig.yaml"
EXPECTED = {
    "camera/depth", "camera/reference", "camera/error", "camera/weights", "world/goal", "world/camera",
    "world/trajectory", "plots/residual", "plots/inlier_fraction", "plots/valid_fraction",
    "plots/twist/vx", "plots/twist/wz", "plots/error/translation_mm", "plots/error/rotation_deg",
}


class FakeRecorder:
    """Keeps what a rerun RecordingStream would receive."""

    def __init__(self) -> None:
        self.logged: list[tuple[dict[str, Any], str, tuple[str, tuple[Any, ...], dict[str, Any]]]] = []
        self.time: dict[str, Any] = {}

    def set_time(self, timeline: str, **kwargs: Any) -> None:
        self.time[timeline] = next(iter(kwargs.values()))

    def log(self, path: str, entity: Any) -> None:
        self.logged.append((dict(self.time), path, entity))

    def at(self, path: str) -> list[tuple[dict[str, Any], tuple[str, tuple[Any, ...], dict[str, Any]]]]:
        return [(t, e) for t, p, e in self.logged if p == path]


def fake_archetypes() -> types.SimpleNamespace:
    names = ("DepthImage", "Image", "Scalars", "Transform3D", "LineStrips3D", "Points3D", "Pinhole")

    def make(name: str) -> Any:
        return lambda *a, **k: (name, a, k)

    return types.SimpleNamespace(**{name: make(name) for name in names})


def dense_experiment(iterations: int = 8) -> tuple[DenseServoExperiment, Any]:
    rig: dict[str, Any] = copy.deepcopy(yaml.safe_load(DEMO_RIG.read_text()))
    rig["devices"]["camera"]["params"].update(width=80, height=60)
    rig["controller"]["params"].setdefault("policy", {})["max_iterations"] = iterations
    config = parse_rig(rig, "<viewer test>")
    return DenseServoExperiment(DenseServoParams.model_validate(config.experiment.params)), config


def test_the_viewer_logs_every_stream_of_a_servo_run():
    exp, config = dense_experiment()
    rec = FakeRecorder()
    viewer = ServoViewer(rec, fake_archetypes(), reference=lambda: exp.reference)
    records: list[Any] = []

    def keep(record: Any, out: Any, frame: Any) -> None:
        records.append((record, frame))

    exp.execute(RunContext(config, "<viewer test>", None, [keep, viewer]))
    assert {p for _, p, _ in rec.logged} >= EXPECTED
    n = len(records)
    assert n == 8 and viewer.steps == n
    depth = rec.at("camera/depth")
    assert [t["step"] for t, _ in depth] == list(range(n))
    for (t, (kind, args, kwargs)), (record, frame) in zip(depth, records, strict=True):
        assert kind == "DepthImage" and kwargs == {"meter": 1.0}
        np.testing.assert_array_equal(args[0], frame.depth)
        assert t["time"] == pytest.approx(record.time_s)
    residuals = [e[1][0] for _, e in rec.at("plots/residual")]
    assert residuals == pytest.approx([r.residual for r, _ in records])
    vz = [e[1][0] for _, e in rec.at("plots/twist/vz")]
    assert vz == pytest.approx([r.twist[2] for r, _ in records])
    weights = rec.at("camera/weights")[0][1][1][0]
    assert weights.dtype == np.float32 and weights.shape == (60, 80)
    assert np.nanmax(weights) <= 1.0 and np.nanmin(weights) >= 0.0
    # the trajectory ends where the last record's ground truth says the camera is (goal frame)
    last_path = rec.at("world/trajectory")[-1][1][1][0][0]
    assert len(last_path) == n
    np.testing.assert_allclose(last_path[-1], records[-1][0].translation_error_xyz_m)
    pose = goal_T_camera(records[-1][0])
    _, _, kw = rec.at("world/camera")[-1][1]
    np.testing.assert_allclose(kw["mat3x3"], pose[:3, :3])
    mm = [e[1][0] for _, e in rec.at("plots/error/translation_mm")]
    assert mm == pytest.approx([r.translation_error_m * 1000 for r, _ in records])
    # Z*: once (it does not change during the run), the experiment's reference depth
    refs = rec.at("camera/reference")
    assert len(refs) == 1
    np.testing.assert_array_equal(refs[0][1][1][0], exp.reference.depth)


def test_navigation_and_every_n():
    rec = FakeRecorder()
    viewer = ServoViewer(rec, fake_archetypes(), every=3)
    m = np.eye(4)
    m[:3, 3] = [1.0, 2.0, 0.0]
    viewer.log_navigation(0.5, m, np.zeros((4, 3)))
    assert {p for _, p, _ in rec.logged} == {"navigation/base", "navigation/trajectory", "navigation/points"}
    clock = SimClock()
    root = ROOT.parent / "shared" / "data" / "tum_fr1_xyz"
    if not (root / "depth.txt").is_file():
        pytest.skip("no TUM excerpt")
    cam = ReplayCamera.build("c", ReplayParams(path=str(root)), BuildContext(None, clock))  # type: ignore[arg-type]
    with cam:
        frame = cam.read()
    from depthservo.controllers.base import LawOutput, StepStatus
    from depthservo.controllers.loop import StepRecord

    for i in range(7):
        record = StepRecord(i, i * 0.1, "ok", 0.01, 1.0, 0.9, 0.1, [0.0] * 6, [])
        viewer(record, LawOutput(StepStatus.OK), frame)
    assert [t["step"] for t, _ in rec.at("camera/depth")] == [0, 3, 6]
    assert rec.at("world/camera") == []  # no ground truth in the records: no pose


def test_progress_bar_on_a_terminal_and_lines_elsewhere(capsys):
    from depthservo.controllers.base import LawOutput, StepStatus
    from depthservo.controllers.loop import StepRecord

    buf = io.StringIO()
    console = Console(file=buf, force_terminal=True, width=160)
    bar = progress_display(40, console)
    assert isinstance(bar, ProgressBar)
    bar(StepRecord(9, 0.3, "ok", 0.0123, 0.97, 0.8, 0.1, [0.0] * 6, []), LawOutput(StepStatus.OK), None)
    bar.close()
    text = buf.getvalue()
    assert "10/40" in text and "residual" in text and "0.0123" in text and "valid 0.80" in text
    assert isinstance(progress_display(None, Console(file=io.StringIO())), ProgressPrinter)


def test_without_rerun_the_flag_says_how_to_install(tmp_path: Path):
    code = (
        "import sys; sys.modules['rerun'] = None\n"
        "from depthservo.tools.cli import main\n"
        f"sys.exit(main(['demo', '--resolution', '80x60', '--max-iterations', '2', '--quiet', "
        f"'--viewer', 'rerun', '--out', {str(tmp_path / 'o')!r}]))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 1, proc.stderr
    assert INSTALL_HINT in proc.stderr and "depthservo[viewer]" in proc.stderr


def test_demo_viewer_save_writes_an_rrd_that_rerun_reads_back(tmp_path: Path):
    chunk = pytest.importorskip("rerun.chunk", reason="rerun-sdk (extra 'viewer') not installed")
    RrdReader = chunk.RrdReader

    rrd = tmp_path / "run.rrd"
    bag = tmp_path / "run_bag"
    proc = run_cli("demo", "--resolution", "80x60", "--max-iterations", "6", "--quiet",
                   "--viewer-save", str(rrd), "--record", str(bag), "--out", str(tmp_path / "out"))
    assert proc.returncode in (0, 1), proc.stderr  # 1: not converged in 6 iterations
    assert "Traceback" not in proc.stderr
    paths = {c.entity_path.lstrip("/") for c in RrdReader(rrd).stream().to_chunks()}
    assert paths >= EXPECTED, EXPECTED - paths
    cam = ReplayCamera.build("c", ReplayParams(path=str(bag)), BuildContext(None, SimClock()))  # type: ignore[arg-type]
    assert cam.frame_count == 6 and cam.intrinsics.shape == (60, 80)
