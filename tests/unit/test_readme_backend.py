"""The README's "Adding a backend" example is a complete, working backend: its module is the file
it shows, one registry line registers it, and it passes the depth-camera conformance checks."""

from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path

import numpy as np
import yaml

from depthservo.hal.clock import SimClock
from depthservo.hal.config import parse_rig
from depthservo.hal.interfaces import DepthCamera
from depthservo.hal.registry import backends
from depthservo.hal.rig import build_rig, single_device_rig
from tests.conformance import check_depth_camera

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "docs" / "examples" / "wall_camera.py"


def _section() -> str:
    text = (REPO / "README.md").read_text()
    start = text.index("## Adding a backend")
    end = text.index("\n## ", start + 1)
    return text[start:end]


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", _section(), flags=re.S)


def test_the_readme_shows_the_example_module_verbatim() -> None:
    module = _blocks("python")[0]
    assert module == EXAMPLE.read_text()
    assert len([ln for ln in module.splitlines() if ln.strip()]) <= 35  # about 30 lines


def test_the_example_backend_is_one_module_plus_one_registry_line() -> None:
    spec = importlib.util.spec_from_file_location("readme_wall_camera", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    (registration,) = [b for b in _blocks("python")[1:] if "backends.register" in b]
    assert len(registration.strip().splitlines()) == 1
    exec(registration, {"backends": backends, "WallCamera": module.WallCamera})  # the README's line
    assert backends.get("mylab.wall") is module.WallCamera

    (rig_text,) = _blocks("yaml")
    with build_rig(parse_rig(yaml.safe_load(rig_text), "<README>"), clock=SimClock()) as rig:
        frame = rig["camera"].read()  # type: ignore[attr-defined]
        assert frame.depth.shape == (24, 32)
        np.testing.assert_allclose(frame.depth, 2.0)

    def factory() -> DepthCamera:
        camera = single_device_rig("mylab.wall", {"distance_m": 1.2}, "wall", SimClock())["wall"]
        assert isinstance(camera, DepthCamera)
        return camera

    check_depth_camera(factory)
