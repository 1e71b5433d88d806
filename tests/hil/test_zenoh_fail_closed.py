"""Remote proxies fail closed: an activate never clears a served device's ERROR, and an arm whose
kinematic model does not rebuild is refused (no default model), with nothing left open."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from depthservo.hal.config import load_rig
from depthservo.hal.errors import LifecycleError, ProtocolError
from depthservo.hal.interfaces import LifecycleState
from depthservo.hal.rig import build_rig
from depthservo.hal.transport import server as server_module
from depthservo.hal.transport import session as session_module
from depthservo.hal.transport.proxy import RemoteArm, chain_from_dict
from depthservo.hal.transport.server import RigServer, chain_to_dict
from depthservo.hal.transport.session import open_session
from tests.hil import zenoh_fakes as zf

pytestmark = [pytest.mark.hil, pytest.mark.timeout(120)]
NS = "hil_fail_closed"


@pytest.fixture
def served(tmp_path: Path) -> Iterator[dict[str, Any]]:
    """The fake rig served by a RigServer in this process (its loop in a thread)."""
    zf.register_fakes()
    port = zf.free_port()
    config = load_rig(zf.served_config(tmp_path / "served.yaml", NS, port))
    rig = build_rig(config)
    session = open_session(config.transport, listen=[zf.endpoint(port)])
    server = RigServer(rig, session, namespace=NS)
    stop = threading.Event()
    thread = threading.Thread(target=server.serve, args=(stop,), daemon=True)
    try:
        yield {"rig": rig, "server": server, "port": port, "dir": tmp_path, "thread": thread, "stop": stop}
    finally:
        stop.set()
        if thread.is_alive():
            thread.join(5.0)
        server.close()
        session.close()
        rig.close()


def _open_sessions() -> int:
    return sum(1 for s in session_module._OPEN_SESSIONS if not s.is_closed())


def test_a_remote_activate_does_not_clear_an_error(served: dict[str, Any]) -> None:
    server, arm = served["server"], served["rig"]["arm"]
    server.start()
    arm.fail("encoder lost (test)")  # before the loop runs: no other thread touches the arm yet
    served["thread"].start()
    remote = build_rig(load_rig(zf.remote_config(served["dir"] / "remote.yaml", NS, served["port"])))
    try:
        proxy = remote["arm"]
        assert isinstance(proxy, RemoteArm)
        with pytest.raises(LifecycleError, match=r"ERROR \(encoder lost \(test\)\)"):
            proxy.activate()
        assert proxy.state == LifecycleState.ERROR
        assert proxy.remote_health()["state"] == "error" and arm.state == LifecycleState.ERROR
        # only an explicit recover clears it, here and there; then activate works
        proxy.recover()
        assert zf.wait_for(lambda: arm.state == LifecycleState.INACTIVE, 5.0)
        proxy.activate()
        assert proxy.state == LifecycleState.ACTIVE
        assert zf.wait_for(lambda: arm.state == LifecycleState.ACTIVE, 5.0)
    finally:
        remote.close()


def test_an_unusable_arm_model_is_refused_not_replaced(
    served: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken(model: Any) -> dict[str, Any]:
        return {**chain_to_dict(model), "joints": [{"a": 0.1}]}  # a known name, an unusable chain

    monkeypatch.setattr(server_module, "chain_to_dict", broken)
    served["thread"].start()
    before = _open_sessions()
    path = zf.remote_config(served["dir"] / "remote.yaml", NS, served["port"])
    with pytest.raises(ProtocolError, match="unusable kinematic model"):
        build_rig(load_rig(path))
    assert _open_sessions() == before  # the proxy's link and the rig's session were closed again


def test_chain_from_dict_never_falls_back_to_a_default_model() -> None:
    from depthservo.hal.robot_models import MODELS

    good = chain_to_dict(MODELS["viper650"]())
    assert chain_from_dict(good).dof == 6
    for bad in ({**good, "joints": [{"a": 1.0}]}, {**good, "base_T_0": "eye"}, {"name": "viper650"}, None):
        with pytest.raises(ProtocolError, match="unusable kinematic model"):
            chain_from_dict(bad)  # type: ignore[arg-type]
