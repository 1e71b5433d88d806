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

import itertools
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
        """The raster around ``centre``: the first joint sweeps -span..+span (alternating), the
        others step through their levels centre first (0, then -+ offsets growing), clipped."""
        first, *rest = self.joints
        grids = [
            sorted(np.linspace(-s, s, self.levels), key=lambda x: (round(abs(x), 12), x))
            if self.levels > 1 else [0.0]
            for s in self.span_rad[1:]
        ]
        out: list[FloatArray] = []
        for i, combo in enumerate(itertools.product(*grids) if rest else [()]):
            for sign in ((-1.0, 1.0) if i % 2 == 0 else (1.0, -1.0)):
                q = np.array(centre, dtype=np.float64)
                if self.home is not None:
                    q[: len(self.home)] = self.home
                q[first] = centre[first] + sign * self.span_rad[0]
                for j, offset in zip(rest, combo, strict=True):
                    q[j] = centre[j] + offset
                out.append(q)
        if self.bounds_rad is not None:
            idx = list(self.joints)
            lo = np.array([b[0] for b in self.bounds_rad])
            hi = np.array([b[1] for b in self.bounds_rad])
            for q in out:
                q[idx] = np.clip(q[idx], lo, hi)
        return out


class WorkspaceSearchParams(SearchParams):
    """:class:`SearchParams` with a bounded raster."""

    pattern: BoundedScanPattern = Field(default_factory=BoundedScanPattern)
