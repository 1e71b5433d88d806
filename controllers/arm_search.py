"""The thesis' search mode on an arm: a raster over joints, kept within limits the rig file states.

Hojaij (MASc thesis, University of Waterloo 2013, sec. 3.1.5, fig. 3.3): with no salient match,
"the robot searches its working space taking images at each time instant and searching for
feature matches"; once a match is found it goes back to the targeted motion mode.
:class:`~depthservo.controllers.search.SearchLaw` does the scanning; this module adds what an arm
needs on top of the pan-tilt's pattern: absolute bounds per scanned joint (``bounds_rad``), so
that the raster around the joints where the target was lost never asks for a joint beyond the
part of the workspace the rig file allows (a waypoint beyond a joint stop would never be
reached, and the raster would stall there until its budget ran out).
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import Field, model_validator

from depthservo.controllers.search import ScanPattern, SearchParams
from depthservo.hal.types import FloatArray

__all__ = ["BoundedScanPattern", "WorkspaceSearchParams"]


class BoundedScanPattern(ScanPattern):
    """A :class:`ScanPattern` whose levels go centre-out and whose waypoints are clipped to
    absolute joint bounds."""

    bounds_rad: tuple[tuple[float, float], ...] | None = Field(
        None, description="[low, high] of each scanned joint (rad); None: the device's limits only"
    )

    @model_validator(mode="after")
    def _check_bounds(self) -> BoundedScanPattern:
        if self.bounds_rad is None:
            return self
        if len(self.bounds_rad) != len(self.joints):
            raise ValueError(f"bounds_rad needs one [low, high] per scanned joint ({len(self.joints)})")
        for lo, hi in self.bounds_rad:
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"bounds_rad [{lo}, {hi}]: need finite low < high")
        return self

    def waypoints(self, centre: FloatArray) -> list[FloatArray]:
        """:meth:`ScanPattern.waypoints` with the levels of the other joints visited centre first
        (0, then -+ offsets growing; the sweeps still alternate direction), clipped to the bounds."""
        base = super().waypoints(centre)
        n_rest = len(self.joints) - 1
        if self.levels > 1 and n_rest:
            # sweep k of the raster is combination k of the levels (row-major, one pair of waypoints
            # each, the odd ones reversed): order the sweeps by the levels' distance to the centre
            rank = sorted(range(self.levels), key=lambda j: (abs(2 * j - (self.levels - 1)), j))
            pos = {j: r for r, j in enumerate(rank)}
            sweeps = [base[2 * k : 2 * k + 2][:: 1 if k % 2 == 0 else -1] for k in range(len(base) // 2)]
            order = sorted(
                range(len(sweeps)),
                key=lambda k: tuple(pos[int(j)] for j in np.unravel_index(k, (self.levels,) * n_rest)),
            )
            base = [q for i, k in enumerate(order) for q in sweeps[k][:: 1 if i % 2 == 0 else -1]]
        if self.bounds_rad is not None:
            idx = list(self.joints)
            lo = np.array([b[0] for b in self.bounds_rad])
            hi = np.array([b[1] for b in self.bounds_rad])
            for q in base:
                q[idx] = np.clip(q[idx], lo, hi)
        return base


class WorkspaceSearchParams(SearchParams):
    """:class:`SearchParams` with a bounded raster."""

    pattern: BoundedScanPattern = Field(default_factory=BoundedScanPattern)
