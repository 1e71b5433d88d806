"""Waiting on conditions in tests that run real threads and sockets (never timing them).

Processes on a loaded 2-core machine stall for long stretches, and a wait returns as soon as its
condition holds, so a generous deadline costs nothing and keeps the tests about correctness.
"""

from __future__ import annotations

import time
from collections.abc import Callable

#: Shortest deadline of :func:`wait_for` (s).
MIN_WAIT_S = 10.0


def wait_for(predicate: Callable[[], object], timeout: float = MIN_WAIT_S, step: float = 0.005) -> bool:
    """Poll ``predicate`` until it holds (True) or the deadline passes (False). The deadline is
    ``timeout`` but at least :data:`MIN_WAIT_S`."""
    t_end = time.monotonic() + max(timeout, MIN_WAIT_S)
    while time.monotonic() < t_end:
        if predicate():
            return True
        time.sleep(step)
    return bool(predicate())
