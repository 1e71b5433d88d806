"""The search mode's bounded raster on an arm (thesis sec. 3.1.5): centre-out levels, stated bounds."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from depthservo.controllers.arm_search import BoundedScanPattern, WorkspaceSearchParams
from depthservo.controllers.base import CameraJointsView, LawOutput, StepStatus
from depthservo.controllers.search import SearchLaw
from depthservo.hal.types import CameraIntrinsics, DepthFrame


def test_levels_go_centre_out_and_waypoints_stay_in_bounds() -> None:
    p = BoundedScanPattern(
        joints=(4, 0, 5), span_rad=(0.9, 0.3, 0.4), levels=3,
        bounds_rad=((-1.6, 1.6), (-1.0, 1.0), (-1.2, 1.2)),
    )
    centre = np.array([0.9, -0.5, 0.0, 2.0, 1.2, -1.0])
    wps = p.waypoints(centre)
    assert len(wps) == 2 * 3 * 3
    # the first sweep is at the joints where the target was lost (tilt, base level 0)
    assert wps[0][5] == pytest.approx(-1.0) and wps[0][0] == pytest.approx(0.9)
    assert wps[0][4] == pytest.approx(0.3) and wps[1][4] == pytest.approx(1.6)  # 1.2 + 0.9 clipped
    tilts = [q[5] for q in wps[::2]]
    assert tilts[:3] == pytest.approx([-1.0, -1.2, -0.6])  # 0, then -0.4 (clipped to -1.2), +0.4
    for q in wps:
        assert -1.6 <= q[4] <= 1.6 and -1.0 <= q[0] <= 1.0 and -1.2 <= q[5] <= 1.2
        assert q[1] == centre[1] and q[2] == centre[2] and q[3] == centre[3]  # not scanned: held


def test_bounds_are_checked() -> None:
    with pytest.raises(ValidationError, match="one \\[low, high\\] per scanned joint"):
        BoundedScanPattern(joints=(4, 5), span_rad=(0.5, 0.5), bounds_rad=((-1.0, 1.0),))
    with pytest.raises(ValidationError, match="low < high"):
        BoundedScanPattern(joints=(4,), span_rad=(0.5,), bounds_rad=((1.0, -1.0),))
    params = WorkspaceSearchParams.model_validate({"pattern": {"joints": [4], "span_rad": [0.5],
                                                              "bounds_rad": [[-1, 1]]}})
    assert isinstance(params.pattern, BoundedScanPattern)


class Blind:
    """A law that never sees its target."""

    def reset(self) -> None: ...

    def step(self, measurement: object, reference: object) -> LawOutput:
        return LawOutput.hold(StepStatus.NO_FEATURES)


def test_search_law_scans_with_the_bounded_raster_and_gives_up() -> None:
    intr = CameraIntrinsics(10.0, 10.0, 3.5, 2.5, 8, 6)
    params = WorkspaceSearchParams(
        start_after_s=0.0, budget_s=1.0,
        pattern=BoundedScanPattern(joints=(4,), span_rad=(0.5,), rate_rad_s=0.5, bounds_rad=((-0.2, 0.2),)),
    )
    law = SearchLaw(Blind(), params)
    q = np.zeros(6)
    statuses = []
    for k in range(40):
        frame = DepthFrame(np.ones((6, 8), np.float32), intr, k / 30.0)
        out = law.step(CameraJointsView(frame, q.copy(), q.copy()), object())
        statuses.append(out.status)
        if out.joint_velocity is not None:
            q = q + out.joint_velocity / 30.0
        assert -0.2 - 1e-9 <= q[4] <= 0.2 + 1e-9 + 0.5 / 30.0
    assert StepStatus.SEARCHING in statuses and statuses[-1] == StepStatus.SEARCH_EXHAUSTED
