"""Colour-registered depth over Zenoh: a served camera's ``registered_depth`` reaches its proxy, so
a law that reads depth at colour pixels is built over Zenoh on a registered camera and refused on
an unregistered one; the colour image arrives with the depth, pixel for pixel."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from depthservo.controllers.controller import controller_spec, role_devices
from depthservo.hal.config import load_rig
from depthservo.hal.errors import ConfigError
from depthservo.hal.rig import build_rig
from depthservo.hal.transport.proxy import RemoteDepthCamera
from tests.hil import zenoh_fakes as zf

pytestmark = [pytest.mark.hil, pytest.mark.timeout(60)]
NS = "hil_reg"


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    d = tmp_path_factory.mktemp("zenoh_registered")
    port = zf.free_port()
    cfg = zf.served_config(d / "served.yaml", NS, port)
    doc = yaml.safe_load(cfg.read_text())
    doc["devices"]["camera"]["params"].update(color=True)
    doc["devices"]["raw_camera"] = {
        "kind": "depth_camera",
        "backend": "test.fake_camera",
        "params": {"arm": "arm", "registered": False, "color": True},
        "mount": {"parent": "arm"},
    }
    cfg.write_text(yaml.safe_dump(doc))
    proc = zf.spawn("serve", str(cfg), log_path=d / "server.log")
    try:
        yield {"port": port, "dir": d, "proc": proc}
    finally:
        zf.kill(proc)


def _remote_rig_config(served: dict[str, Any], controller: str, camera: str) -> Path:
    path = zf.remote_config(served["dir"] / f"remote_{camera}.yaml", NS, served["port"])
    doc = yaml.safe_load(path.read_text())
    doc["devices"]["raw_camera"] = {"kind": "depth_camera", "backend": "zenoh.depth_camera"}
    doc["controller"] = {"type": controller, "devices": {"camera": camera, "arm": "arm"}}
    path.write_text(yaml.safe_dump(doc))
    return path


@pytest.mark.parametrize("controller", ["ibvs_points", "two_phase"])
def test_colour_pixel_laws_get_registered_depth_over_zenoh(served: dict[str, Any], controller: str) -> None:
    path = _remote_rig_config(served, controller, "camera")
    config = load_rig(path)
    rig = build_rig(config, source=str(path))
    try:
        cam, raw = rig["camera"], rig["raw_camera"]
        assert isinstance(cam, RemoteDepthCamera) and isinstance(raw, RemoteDepthCamera)
        # the capability is the served camera's, as announced in its info
        assert cam.registered_depth and cam.info["registered_depth"] is True
        assert not raw.registered_depth and raw.info["registered_depth"] is False
        spec = controller_spec(config, str(path))
        roles = role_devices(spec, config, rig.devices, str(path))  # built: the camera is registered
        assert roles["camera"] is cam
        with pytest.raises(ConfigError, match=r"raw_camera.*not registered to colour"):
            role_devices(spec, config.model_copy(update={"controller": config.controller.model_copy(
                update={"devices": {"camera": "raw_camera", "arm": "arm"}})}), rig.devices, str(path))
        # depth and colour of one frame arrive together: the colour pixel (u, v) has its depth
        rig.activate()
        frames = [cam.read(timeout=5.0) for _ in range(3)]
        assert [f.sequence for f in frames] == sorted({f.sequence for f in frames})
        for f in frames:
            assert f.color is not None and f.color.shape == (*f.depth.shape, 3)
            w = f.depth.shape[1]
            assert (f.color[:, : w // 2, 0] == 255).all() and (f.color[:, w // 2 :, 2] == 255).all()
            np.testing.assert_allclose(f.depth, 1.0)
            assert not f.depth.flags.writeable  # views of the received sample, no copy
        assert cam.health().counters.get("bad_frames", 0) == 0
    finally:
        rig.close()
