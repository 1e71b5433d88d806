"""Rate-limited warnings: what a server logs about refused input without letting a flood fill the log."""

from __future__ import annotations

import logging
import threading
import time


class RateLimitedLog:
    """Log warnings per reason, at most ``burst`` per ``period_s`` (then a count of the suppressed).

    Thread-safe: servers log from their I/O threads and from Zenoh's callback threads.
    """

    def __init__(self, logger: logging.Logger, period_s: float = 1.0, burst: int = 10) -> None:
        self.logger = logger
        self.period_s = period_s
        self.burst = burst
        self._window: dict[str, tuple[float, int]] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def warning(self, reason: str, msg: str, *args: object) -> None:
        now = time.monotonic()
        with self._lock:
            start, n = self._window.get(reason, (now, 0))
            if now - start >= self.period_s:
                start, n = now, 0
            if n >= self.burst:
                self._suppressed[reason] = self._suppressed.get(reason, 0) + 1
                self._window[reason] = (start, n)
                return
            self._window[reason] = (start, n + 1)
            extra = self._suppressed.pop(reason, 0)
            if len(self._window) > 4096:  # reasons naming senders: keep the table bounded
                self._window.clear()
                self._suppressed.clear()
        if extra:
            self.logger.warning(msg + " (and %d more like it, not logged)", *args, extra)
        else:
            self.logger.warning(msg, *args)
