"""The backend contract: checked at registration, names never shadowed, params validated once and
typed, everything passed through build, mounts propagated, and every failure path cleaned up."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import pytest
from pydantic import BaseModel, ConfigDict, Field, field_validator

from depthservo.hal.clock import SimClock
from depthservo.hal.config import parse_rig
from depthservo.hal.errors import (
    BackendContractError,
    ConfigError,
    DeviceFault,
    DuplicateBackendError,
    LifecycleError,
)
from depthservo.hal.interfaces import Arm, DepthCamera, LifecycleState, PanTilt
from depthservo.hal.registry import NoParams, Registry, backends, check_backend
from depthservo.hal.rig import DeviceContext, build_rig, single_device_rig
from depthservo.hal.robot_models import MODELS, pan_tilt_unit
from depthservo.hal.safety import JointLimits
from depthservo.hal.types import CameraIntrinsics, DepthFrame, JointState
from tests.unit.core_fakes import IntegratingArm, StaticCamera

# ------------------------------------------------------------------------------------------------
# Test backends that record what they were given
# ------------------------------------------------------------------------------------------------

EVENTS: list[str] = []


class CountedParams(BaseModel):
    """Counts its validations (the rig must validate a device's params once)."""

    model_config = ConfigDict(extra="forbid")
    validations: ClassVar[int] = 0
    gain: float = Field(1.0, gt=0)

    @field_validator("gain")
    @classmethod
    def _count(cls, v: float) -> float:
        CountedParams.validations += 1
        return v


class RecordingPanTilt(PanTilt):
    """A pan-tilt that records its mounts, builds and lifecycle (and fails on request)."""

    Params = CountedParams
    built: ClassVar[list[tuple[str, Any, DeviceContext]]] = []

    def __init__(self, name: str, clock: Any, watchdog_timeout: float) -> None:
        chain = pan_tilt_unit()
        super().__init__(name, JointLimits(chain.q_min, chain.q_max, chain.qd_max), clock, watchdog_timeout)
        self.mounted: list[tuple[str, str, np.ndarray]] = []
        self.fail_activate = False

    @classmethod
    def build(cls, name: str, params: CountedParams, context: DeviceContext) -> RecordingPanTilt:
        cls.built.append((name, params, context))
        return cls(name, context.clock, context.watchdog_timeout_s)

    def mount_child(self, name: str, kind: str, parent_T_child: np.ndarray) -> None:
        self.mounted.append((name, kind, parent_T_child))

    def _activate(self) -> None:
        if self.fail_activate:
            raise DeviceFault(self.name, "refuses to activate (test)")
        EVENTS.append(f"activate {self.name}")

    def _deactivate(self) -> None:
        super()._deactivate()
        EVENTS.append(f"deactivate {self.name}")

    def _close(self) -> None:
        EVENTS.append(f"close {self.name}")

    def _read_joint_state(self) -> JointState:
        return JointState(np.zeros(2), np.zeros(2), self.clock.now())

    def _write_joint_velocity(self, qd: np.ndarray) -> None:
        pass

    def _write_position(self, target: np.ndarray, speed: np.ndarray) -> None:
        pass


class ExplodingCamera(DepthCamera):
    """Takes a shared resource, then fails to build with a programming error."""

    Params = NoParams

    @classmethod
    def build(cls, name: str, params: NoParams, context: DeviceContext) -> ExplodingCamera:
        context.resource("test.bus", lambda: EVENTS.append("open bus"), lambda _: EVENTS.append("close bus"))
        raise RuntimeError("a bug in the backend")

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics(10.0, 10.0, 1.5, 1.5, 4, 4)

    def _read_frame(self, timeout: float | None) -> DepthFrame:
        raise NotImplementedError


@pytest.fixture(autouse=True)
def _registered() -> None:
    backends.register("test.arm", IntegratingArm)
    backends.register("test.camera", StaticCamera)
    backends.register("test.recording_pantilt", RecordingPanTilt)
    backends.register("test.exploding_camera", ExplodingCamera)
    EVENTS.clear()
    RecordingPanTilt.built.clear()


def rig_data(**devices: dict[str, Any]) -> dict[str, Any]:
    return {"name": "contract", "devices": devices}


# ------------------------------------------------------------------------------------------------
# Registration
# ------------------------------------------------------------------------------------------------


def test_every_builtin_backend_keeps_the_contract() -> None:
    for name in backends.names():
        if not name.startswith("test."):
            backend = backends.get(name)  # imports and checks it
            assert isinstance(backend.kind, str) and issubclass(backend.Params, BaseModel), name


@pytest.mark.parametrize(
    ("attrs", "words"),
    [
        ({"kind": "robot", "Params": NoParams, "build": lambda n, p, c: None}, "kind is 'robot'"),
        ({"kind": "arm", "build": lambda n, p, c: None}, "Params is None"),
        ({"kind": "arm", "Params": dict, "build": lambda n, p, c: None}, "not a pydantic model"),
        ({"kind": "arm", "Params": NoParams}, "no build"),
        ({"kind": "arm", "Params": NoParams, "build": lambda n, p: None}, "does not take (name, params"),
    ],
)
def test_a_backend_breaking_the_contract_is_refused(attrs: dict[str, Any], words: str) -> None:
    broken = type("Broken", (), {k: staticmethod(v) if k == "build" else v for k, v in attrs.items()})
    with pytest.raises(BackendContractError) as info:
        backends.register("test.broken", broken)
    assert words in str(info.value) and "'test.broken'" in str(info.value)
    assert "test.broken" not in backends


def test_a_device_class_must_be_of_its_kind() -> None:
    class Liar(StaticCamera):
        kind: ClassVar[str] = "arm"

    with pytest.raises(BackendContractError, match="not a Arm"):
        check_backend("test.liar", "tests:Liar", Liar)


def test_a_taken_name_is_refused_naming_both_targets() -> None:
    backends.register("test.arm", IntegratingArm)  # the same target again: fine
    with pytest.raises(DuplicateBackendError) as info:
        backends.register("test.arm", StaticCamera)
    msg = str(info.value)
    assert "core_fakes:IntegratingArm" in msg and "core_fakes:StaticCamera" in msg
    assert backends.get("test.arm") is IntegratingArm
    with pytest.raises(DuplicateBackendError, match=r"sim_backends\.arms:SimViper650"):
        backends.register("sim.viper650", "mylab.arms:FastViper")


def test_a_plugin_catalogue_cannot_shadow_a_builtin(monkeypatch: pytest.MonkeyPatch) -> None:
    class EntryPoint:
        def __init__(self, name: str, catalogue: dict[str, str], dist: str) -> None:
            self.name, self._catalogue = name, catalogue
            self.dist = type("Dist", (), {"name": dist})()

        def load(self) -> dict[str, str]:
            return self._catalogue

    eps = [
        EntryPoint("sim", {"sim.viper650": "depthservo.sim_backends.arms:SimViper650"}, "depthservo"),
        EntryPoint("mylab", {"sim.viper650": "mylab.arms:Viper", "mylab.gripper": "mylab:G"}, "mylab-robots"),
    ]
    monkeypatch.setattr("depthservo.hal.registry.entry_points", lambda group: eps)
    registry = Registry("test.group")
    with pytest.raises(DuplicateBackendError) as info:
        registry.get("sim.viper650")
    msg = str(info.value)
    assert "depthservo.sim_backends.arms:SimViper650" in msg and "mylab.arms:Viper" in msg
    assert "mylab-robots" in msg and "rename" in msg
    assert registry.target("mylab.gripper") == "mylab:G"  # the rest of the plug-in still works


# ------------------------------------------------------------------------------------------------
# Params once, typed; everything through build
# ------------------------------------------------------------------------------------------------


def test_params_are_validated_once_and_the_typed_model_reaches_build() -> None:
    CountedParams.validations = 0
    config = parse_rig(
        rig_data(head={"kind": "pan_tilt", "backend": "test.recording_pantilt", "params": {"gain": 2.0},
                       "watchdog_timeout_s": 0.37})
    )
    params = config.devices["head"].params
    assert isinstance(params, CountedParams) and params.gain == 2.0
    with build_rig(config, clock=SimClock()) as rig:
        (name, got, context), = RecordingPanTilt.built
        assert name == "head" and got is params
        assert context.watchdog_timeout_s == 0.37
        head = rig["head"]
        assert isinstance(head, PanTilt) and head.watchdog.timeout == 0.37
    assert CountedParams.validations == 1


def test_a_bad_param_is_refused_when_the_rig_is_resolved() -> None:
    head = {"kind": "pan_tilt", "backend": "test.recording_pantilt", "params": {"gain": 0}}
    with pytest.raises(ConfigError) as info:
        parse_rig(rig_data(h=head))
    assert info.value.key_path == "devices.h.params.gain"


def test_real_drivers_get_the_watchdog_timeout_from_the_rig() -> None:
    params = {"interface": "virtual", "channel": "contract-test"}  # nothing is opened before connect()
    rig = single_device_rig("powercube.pantilt", params, "pt", watchdog_timeout_s=0.25)
    try:
        assert rig["pt"].watchdog.timeout == 0.25  # type: ignore[attr-defined]
    finally:
        rig.close()
    with pytest.raises(ConfigError, match="pan_id and tilt_id must differ"):
        parse_rig(rig_data(pt={"kind": "pan_tilt", "backend": "powercube.pantilt", "params": {"tilt_id": 1}}))


def test_a_parent_learns_what_is_mounted_on_it() -> None:
    config = parse_rig(rig_data(
        head={"kind": "pan_tilt", "backend": "test.recording_pantilt"},
        cam={"kind": "depth_camera", "backend": "test.camera",
             "mount": {"parent": "head", "transform": {"translation": [0.0, 0.0, 0.1]}}},
        arm={"kind": "arm", "backend": "test.arm"},
        wrist={"kind": "depth_camera", "backend": "test.camera",
               "mount": {"parent": "arm", "transform": {"translation": [0.0, 0.02, 0.05]}}},
    ))
    rig = build_rig(config, clock=SimClock(), only=["head", "arm"])  # the children are not built
    try:
        head, arm = rig["head"], rig["arm"]
        assert isinstance(head, RecordingPanTilt) and isinstance(arm, Arm)
        (name, kind, transform), = head.mounted
        assert (name, kind) == ("cam", "depth_camera") and transform[2, 3] == pytest.approx(0.1)
        np.testing.assert_allclose(arm.e_T_c[:3, 3], [0.0, 0.02, 0.05])
        assert set(rig.devices) == {"head", "arm"}
    finally:
        rig.close()


def test_mount_cycles_are_refused_when_the_rig_is_read() -> None:
    data = rig_data(
        a={"kind": "pan_tilt", "backend": "test.recording_pantilt", "mount": {"parent": "b"}},
        b={"kind": "pan_tilt", "backend": "test.recording_pantilt", "mount": {"parent": "a"}},
    )
    with pytest.raises(ConfigError, match="cycle: a -> b -> a") as info:
        parse_rig(data)
    assert info.value.key_path == "devices.a.mount.parent"


@pytest.mark.parametrize("namespace", ["lab/*", "lab//arm", "", "lab arm", "lab/@x"])
def test_a_bad_namespace_is_refused_when_the_rig_is_read(namespace: str) -> None:
    data = {**rig_data(arm={"kind": "arm", "backend": "test.arm"}), "transport": {"namespace": namespace}}
    with pytest.raises(ConfigError) as info:
        parse_rig(data)
    assert info.value.key_path == "transport.namespace"


def test_a_device_name_must_be_a_key_chunk() -> None:
    with pytest.raises(ConfigError, match="letters, digits") as info:
        parse_rig(rig_data(**{"arm/1": {"kind": "arm", "backend": "test.arm"}}))
    assert info.value.key_path == "devices.arm/1"


# ------------------------------------------------------------------------------------------------
# Failures clean up
# ------------------------------------------------------------------------------------------------


def test_a_failed_build_closes_every_device_and_resource_built_so_far() -> None:
    config = parse_rig(rig_data(
        head={"kind": "pan_tilt", "backend": "test.recording_pantilt"},
        cam={"kind": "depth_camera", "backend": "test.exploding_camera", "mount": {"parent": "head"}},
    ))
    with pytest.raises(RuntimeError, match="a bug in the backend"):
        build_rig(config, clock=SimClock())
    assert EVENTS == ["open bus", "close head", "close bus"]


def test_a_failed_activation_rolls_back_and_a_failed_with_closes() -> None:
    config = parse_rig(rig_data(
        first={"kind": "pan_tilt", "backend": "test.recording_pantilt"},
        second={"kind": "pan_tilt", "backend": "test.recording_pantilt"},
    ))
    rig = build_rig(config, clock=SimClock())
    second = rig["second"]
    assert isinstance(second, RecordingPanTilt)
    second.fail_activate = True
    with pytest.raises(DeviceFault):
        rig.activate()
    assert EVENTS == ["activate first", "deactivate first"]
    assert rig["first"].state == LifecycleState.INACTIVE
    EVENTS.clear()
    with pytest.raises(DeviceFault), rig:
        pytest.fail("the body must not run")
    assert all(dev.state == LifecycleState.CLOSED for dev in rig)
    assert "close first" in EVENTS and "close second" in EVENTS


def test_a_device_whose_enter_fails_is_closed() -> None:
    head = RecordingPanTilt("head", SimClock(), 0.1)
    head.fail_activate = True
    with pytest.raises(DeviceFault), head:
        pytest.fail("the body must not run")
    assert head.state == LifecycleState.CLOSED and EVENTS == ["deactivate head", "close head"]
    with pytest.raises(LifecycleError):
        head.connect()


def test_the_kinematic_arm_checks_its_model_and_initial_joints() -> None:
    backends.register("test.kinematic", "depthservo.sim_backends.peers.kinematic_arm:KinematicArm")
    with pytest.raises(ConfigError, match="not a kinematic model") as info:
        single_device_rig("test.kinematic", {"model": "pa11"})
    assert info.value.key_path == "devices.device.params.model"
    with pytest.raises(ConfigError, match="needs 7 joint values") as info:
        single_device_rig("test.kinematic", {"model": "pa10", "initial_q": [0.0, 0.1]})
    assert info.value.key_path == "devices.device.params.initial_q"
    rig = single_device_rig("test.kinematic", {"model": "pa10"}, watchdog_timeout_s=0.3)
    arm = rig["device"]
    assert isinstance(arm, Arm) and arm.watchdog.timeout == 0.3 and arm.model.dof == MODELS["pa10"]().dof
    rig.close()
