"""Warnings that repeat under overload, rate-limited and counted.

A daemon that falls behind says so once, then at most once per ``interval_s`` with how many times
it happened since; every occurrence is counted (:attr:`Throttle.counts`, in the run summary), so
nothing is lost but the log stays readable. The clock is injected (tests drive it by hand).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable


class Throttle:
    """``warn(key, msg, *args)``: log the first ``key`` at once, later ones at most every ``interval_s``."""

    def __init__(self, logger: logging.Logger, interval_s: float = 30.0, clock: Callable[[], float] = time.monotonic):
        if interval_s < 0:
            raise ValueError(f"interval_s must be >= 0, got {interval_s}")
        self.log = logger
        self.interval_s = float(interval_s)
        self.clock = clock
        self.counts: dict[str, int] = {}  # every occurrence
        self.suppressed: dict[str, int] = {}  # not logged (yet)
        self._last: dict[str, float] = {}
        self._lock = threading.Lock()

    def warn(self, key: str, msg: str, *args, level: int = logging.WARNING) -> bool:
        """Count ``key``; log ``msg % args`` if it is the first or ``interval_s`` passed. Returns whether it logged."""
        now = self.clock()
        with self._lock:
            self.counts[key] = self.counts.get(key, 0) + 1
            last = self._last.get(key)
            if last is not None and now - last < self.interval_s:
                self.suppressed[key] = self.suppressed.get(key, 0) + 1
                return False
            held = self.suppressed.pop(key, 0)
            self._last[key] = now
        more = f" ({held} more since the last report, {self.counts[key]} in all; reported at most every " \
               f"{self.interval_s:g} s)" if held else (f" (reported at most every {self.interval_s:g} s)" if last is None else "")
        self.log.log(level, msg + more, *args)
        return True

    def summary(self) -> dict[str, int]:
        with self._lock:
            return dict(self.counts)
