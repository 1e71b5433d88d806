"""``transport.shared_memory: true`` on a served rig and its proxy: frames reach the proxy through
Zenoh's shared memory (not the loopback socket) and decode as over the socket; with the switch off
(the default) they take the socket."""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
import pytest
import zenoh

from depthservo.hal.config import TransportConfig, load_rig
from depthservo.hal.rig import build_rig
from depthservo.hal.transport import wire
from depthservo.hal.transport.proxy import RemoteDepthCamera
from depthservo.hal.transport.session import zenoh_config
from tests.hil import zenoh_fakes as zf

pytestmark = [pytest.mark.hil, pytest.mark.timeout(90)]
NS = "hil_shm"


def _watch(port: int, shared_memory: bool) -> tuple[zenoh.Session, list[bool], threading.Event]:
    """A session of our own (as the proxy's) that records whether each frame came in shared memory."""
    tr = TransportConfig(type="zenoh", namespace=NS, shared_memory=shared_memory)
    session = zenoh.open(zenoh_config(tr, listen=[], connect=[zf.endpoint(port)]))
    via_shm: list[bool] = []
    got = threading.Event()

    def on_frame(sample: zenoh.Sample) -> None:
        wire.DepthFrameDecoder().decode(sample.payload.to_bytes())
        via_shm.append(sample.payload.as_shm() is not None)
        if len(via_shm) >= 5:
            got.set()

    session.declare_subscriber(f"{NS}/camera/depth", on_frame)
    return session, via_shm, got


@pytest.mark.parametrize("shared_memory", [True, False])
def test_frames_take_shared_memory_only_when_the_rig_asks(tmp_path: Any, shared_memory: bool) -> None:
    port = zf.free_port()
    served = zf.served_config(tmp_path / "served.yaml", NS, port, transport={"shared_memory": shared_memory})
    proc = zf.spawn("serve", str(served), log_path=tmp_path / "server.log")
    session = None
    try:
        shm = {"shared_memory": shared_memory}
        path = zf.remote_config(tmp_path / "remote.yaml", NS, port, transport=shm)
        rig = build_rig(load_rig(path), source=str(path))
        try:
            cam = rig["camera"]
            assert isinstance(cam, RemoteDepthCamera)
            session, via_shm, got = _watch(port, shared_memory)
            rig.activate()
            frames = [cam.read(timeout=5.0) for _ in range(3)]
            for f in frames:
                np.testing.assert_allclose(f.depth, 1.0)
            assert got.wait(30.0), "no frames on our own subscription"
            # shared memory is set up lazily: the first frame may still take the socket
            assert (via_shm[4] if shared_memory else not any(via_shm)), via_shm
            assert cam.health().counters.get("bad_frames", 0) == 0
        finally:
            rig.close()
    finally:
        if session is not None:
            session.close()
        zf.kill(proc)
    log = (tmp_path / "server.log").read_text()
    assert ("zenoh#2787" in log) == shared_memory, log[-2000:]  # the warning names the upstream issue
