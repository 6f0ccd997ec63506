"""What a buffer knows of the stream that fills it, for a reader that may wait for an item.

:class:`~edge.intake.ScanBuffer` (LiDAR sweeps) and :class:`~edge.poses.PoseHistory` (odometry)
both answer "can the item of time t still come?" from the same state: whether a stream runs
(:meth:`FedByStream.started`, called by the intake before the stream's thread starts), when it
last delivered, whether it ended, and whether the buffer was closed (shutdown). A stream silent
for ``stall_s`` is in a dropout and is not waited for. The clock is injectable, so the answers
are tested on scripted time, not on how fast a thread ran.
"""

from __future__ import annotations

import threading
import time


class FedByStream:
    """Mixin: the feeding stream's state, guarded by the buffer's condition ``self._cond``."""

    def _init_stream_state(self, cond: threading.Condition, stall_s: float, clock=time.monotonic) -> None:
        self._cond = cond
        self.stall_s = float(stall_s)
        self._clock = clock
        self._live_since: float | None = None  # the stream started (or last delivered) at this time
        self._ended = False
        self._closed = False

    def started(self) -> None:
        """The stream runs (its thread started)."""
        with self._cond:
            self._live_since = self._clock()
            self._ended = False

    def ended(self) -> None:
        """The stream ended: nothing more will come."""
        with self._cond:
            self._ended = True
            self._cond.notify_all()

    def close(self) -> None:
        """Wake every waiter for good (shutdown)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        """Whether :meth:`close` was called (the run is stopping)."""
        return self._closed

    def _delivered(self) -> None:
        """Call with ``self._cond`` held when an item arrived: the stream is live, waiters wake."""
        self._live_since = self._clock()
        self._cond.notify_all()

    def _stream_live(self, now: float) -> bool:
        """Not closed, started, not ended, and delivered (or started) within ``stall_s`` of ``now``."""
        return (not self._closed and self._live_since is not None and not self._ended
                and now - self._live_since < self.stall_s)

    def _wait_step(self, left: float) -> None:
        """Wait on the condition at most ``left`` s, re-checking a stall now and then."""
        self._cond.wait(min(left, max(self.stall_s / 4, 0.01)))
