"""Settings of the seed-001 experiment (the rig's ``experiment.params``)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from depthservo.tools.experiments.dense_servo.params import DenseServoParams


class SimulatedArm(BaseModel):
    """Simulated WAM pucks and PowerCube modules served in this process around a simulated WAM +
    pan-tilt (the rig's ``wam.pantilt_composite`` driver talks to them over CAN).

    The peers (depthservo.sim_backends.peers: wam_peer, powercube_peer) answer the driver's frames on
    ``interface``/``channel`` and move the joints of the rig device ``serve`` (a ``sim.wam_pantilt``
    carrying the camera), in lockstep on a ``clock: {type: sim}`` rig. On the real arm: drop this
    and the ``serve`` device.
    """

    model_config = ConfigDict(extra="forbid")

    serve: str = Field(description="rig device (a simulated WAM + pan-tilt) whose joints the peers move")
    interface: str = Field("virtual", description="python-can interface of the peers (as the driver's)")
    channel: str = Field("wam_two_phase", description="bus channel (as the driver's)")
    pan_tilt_ids: tuple[int, int] = Field((12, 13), description="PowerCube ids of the pan and tilt modules")
    heartbeat_timeout_s: float = Field(0.1, gt=0.0, description="the safety module's heartbeat timeout (s)")
    watchdog_timeout_s: float = Field(0.1, gt=0.0, description="the PowerCube modules' watchdog (s)")
    substep_s: float = Field(0.002, gt=0.0, le=0.01, description="the peers' integration step (s)")


class TwoPhaseParams(DenseServoParams):
    """Large initial displacements (thesis sec. 4.3.1), some with the target out of view.

    Every ``out_of_view_every``-th seed (seed % n == 0) starts with nothing textured in the image
    (no target object, poster or clutter: the thesis' search-mode case, fig. 3.3); the others
    start with the targets' centroid inside the image, ``in_view_margin`` of its size away from
    the borders.
    """

    translation_m: tuple[float, float] = Field((0.30, 0.60), description="range of |t| (m)")
    rotation_deg: tuple[float, float] = Field((20.0, 45.0), description="range of the rotation angle (deg)")
    out_of_view_every: int = Field(
        4, ge=0, description="every n-th seed starts with the target out of view (0: never)"
    )
    in_view_margin: float = Field(
        0.15, ge=0.0, lt=0.5, description="in-view starts: the targets' centroid this far inside the image"
    )
    max_approach_m: float = Field(
        0.05, ge=0.0,
        description="the initial camera is at most this much nearer the objects than the target camera "
        "(the target view is ~0.94 m away and the Kinect measures nothing nearer than 0.8 m)",
    )
    min_clearance_m: float = Field(
        0.25, ge=0.0, description="the initial camera is at least this high above the table top (m)"
    )
    dense_only: bool = Field(
        False, description="phase two alone from the same start, with the dense controller's iteration budget"
    )
    sweep_layouts: str = Field(
        "all",
        description="depthservo sweep: the grasp layouts to sweep (all, rig: the rig's own, or a "
        "comma-separated list of poster, plain, one_object, two_objects, cluttered)",
    )
    sweep_switch_thresholds: str = Field(
        "",
        description="depthservo sweep: the thesis's threshold study (sec. 5.1): a comma-separated list of "
        "law.switch_threshold values (px / f), one two-phase variant each (empty: the rig's threshold)",
    )
    sweep_dense_beside: bool = Field(
        True, description="depthservo sweep: the dense law alone on the same starts, beside the two phases"
    )
    simulated_arm: SimulatedArm | None = Field(
        None, description="serve simulated WAM pucks and pan-tilt modules around a simulated arm (CAN rigs)"
    )
