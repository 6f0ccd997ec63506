"""The link budget S_b: how many bytes the forwarder may put on the wire, and when.

The paper bounds each robot's reports by a bandwidth budget S_b. Here it is a *sliding window*:
in every interval of ``window_s`` seconds the forwarder sends at most ``bytes_per_s x window_s``
bytes (every byte of every message it sends, resends after a lost acknowledgement included). The
window is the burst allowance: after a quiet spell the robot may send up to a window's worth at
once, and never more in any window, so a base that measures bytes per window of that length never
sees the budget exceeded. (A token bucket would allow ``burst + rate x T`` in an interval T, which
exceeds ``rate x T`` in every short interval after a quiet spell; the window makes the promise one
number.)

Which report waits is the outbox's order (priority, highest first): the forwarder asks the budget
before each send and, when the next report does not fit, sends nothing of lower priority either
until it does. A report larger than a whole window's allowance can never be sent within the
budget: :meth:`LinkBudget.fits_ever` says so, and the forwarder leaves it pending (logged once,
counted) rather than break the promise; lower-priority reports go on.

The clock is injected (``time.monotonic`` by default) so that tests run on a fake one.
"""

from __future__ import annotations

import collections
import time

__all__ = ["LinkBudget"]


class LinkBudget:
    """A sliding-window byte budget: ``bytes_per_s`` averaged over every ``window_s`` interval."""

    def __init__(self, bytes_per_s: float, window_s: float = 60.0, clock=time.monotonic):
        if not bytes_per_s > 0:
            raise ValueError(f"link budget {bytes_per_s} bytes/s: must be > 0")
        if not window_s > 0:
            raise ValueError(f"link budget window {window_s} s: must be > 0")
        self.bytes_per_s = float(bytes_per_s)
        self.window_s = float(window_s)
        self.capacity = self.bytes_per_s * self.window_s
        self._clock = clock
        self._sent: collections.deque[tuple[float, int]] = collections.deque()
        self._in_window = 0
        self.total_bytes = 0

    def _expire(self, now: float) -> None:
        while self._sent and self._sent[0][0] <= now - self.window_s:
            self._in_window -= self._sent.popleft()[1]

    def in_window(self, now: float | None = None) -> int:
        """Bytes sent in the last ``window_s`` seconds."""
        self._expire(self._clock() if now is None else now)
        return self._in_window

    def fits_ever(self, nbytes: int) -> bool:
        """Whether a message of ``nbytes`` can be sent within the budget at all."""
        return nbytes <= self.capacity

    def allows(self, nbytes: int, now: float | None = None) -> bool:
        """Whether ``nbytes`` may be sent now without any window exceeding the budget."""
        return self.in_window(now) + nbytes <= self.capacity

    def wait_s(self, nbytes: int, now: float | None = None) -> float:
        """Seconds until ``nbytes`` fit (0: now; inf: never)."""
        now = self._clock() if now is None else now
        if not self.fits_ever(nbytes):
            return float("inf")
        self._expire(now)
        need = self._in_window + nbytes - self.capacity
        if need <= 0:
            return 0.0
        freed = 0
        for t, n in self._sent:  # oldest first: the window frees them in this order
            freed += n
            if freed >= need:
                return max(0.0, t + self.window_s - now)
        return self.window_s  # not reached: the whole window frees up by then

    def record(self, nbytes: int, now: float | None = None) -> None:
        """Account for ``nbytes`` just sent."""
        now = self._clock() if now is None else now
        self._expire(now)
        self._sent.append((now, int(nbytes)))
        self._in_window += int(nbytes)
        self.total_bytes += int(nbytes)
