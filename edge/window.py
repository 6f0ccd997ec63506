"""Per-camera frame windows: the frames since the camera's last inference, sharpest first.

Each camera thread scores its frames on arrival (:mod:`edge.sharpness`, nogil) and pushes them
into its own :class:`FrameWindow`; every time the scheduler gives the camera a detector slot it
calls :meth:`FrameWindow.take_best`, which returns the sharpest frame and empties the window (the
slot consumed it). The window is a fixed set of ``capacity`` slots that are reused, so it never
holds more than ``capacity`` images whatever the camera does.

Rules (all counted in :meth:`FrameWindow.stats`, none raise):

* age: a frame older than ``max_age_s`` relative to the newest sensor timestamp seen is dropped
  (on push, and when a newer frame arrives). ``best(now=...)`` / ``take_best(now=...)`` also drop
  frames older than ``now - max_age_s`` (``now`` on the sensor clock), for a camera that stopped.
* full: when all slots hold a frame, the frame with the oldest timestamp is replaced
  (``evicted``). Size ``capacity`` at least camera rate / detector rate per camera (25 Hz / 5 Hz:
  5; the default 8 leaves room for a late slot).
* out of order: timestamps need not increase. A late frame within ``max_age_s`` of the newest is
  kept like any other; one older than that is rejected (``late``). If ``reset_after``
  consecutive frames are all late, the camera's clock is taken to have jumped backwards (a driver
  restart): the window is cleared and restarts from the new clock (``clock_resets``). A frame far
  in the future simply ages everything else out.
* bad input: a non-finite timestamp or sharpness is rejected (``bad``); :meth:`offer` also scores
  the image itself and counts a :class:`edge.types.FrameError` by its reason (``bad``).

The best frame is the sharpest; ties go to the newest (largest timestamp, then largest sequence
number). Thread safe: one lock guards the slots; scoring in :meth:`offer` runs outside it.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from edge.sharpness import frame_stats
from edge.types import FrameError

__all__ = ["WindowEntry", "FrameWindow"]


@dataclass(frozen=True, slots=True)
class WindowEntry:
    """One window entry. ``image`` is a reference (never copied): the camera must not reuse it."""

    image: Any
    sharpness: float
    brightness: float
    stamp: float  # sensor timestamp, seconds
    seq: int  # camera sequence number


class FrameWindow:
    """A bounded window of one camera's frames; see the module doc for the rules."""

    def __init__(self, capacity: int = 8, max_age_s: float = 0.5, reset_after: int = 3):
        if isinstance(capacity, bool) or not isinstance(capacity, (int, np.integer)) or capacity < 1:
            raise ValueError(f"FrameWindow capacity must be an integer >= 1, got {capacity!r}")
        if not (isinstance(max_age_s, (int, float, np.floating)) and math.isfinite(max_age_s) and max_age_s > 0):
            raise ValueError(f"FrameWindow max_age_s must be a positive number of seconds, got {max_age_s!r}")
        if isinstance(reset_after, bool) or not isinstance(reset_after, (int, np.integer)) or reset_after < 1:
            raise ValueError(f"FrameWindow reset_after must be an integer >= 1, got {reset_after!r}")
        self.capacity = int(capacity)
        self.max_age_s = float(max_age_s)
        self.reset_after = int(reset_after)
        self._slots: list[WindowEntry | None] = [None] * self.capacity
        self._count = 0
        self._newest = -math.inf  # newest sensor timestamp seen (the age reference)
        self._late_run = 0
        self._lock = threading.Lock()
        self._stats = {
            "pushed": 0,  # accepted into the window
            "taken": 0,  # returned by take_best
            "consumed": 0,  # frames cleared by take_best (the taken one included)
            "aged": 0,  # dropped: older than max_age_s
            "evicted": 0,  # replaced while the window was full
            "late": 0,  # rejected: older than max_age_s on arrival
            "bad": 0,  # rejected: bad image, timestamp or sharpness
            "clock_resets": 0,
        }
        self._bad_reasons: dict[str, int] = {}

    # -- camera side ---------------------------------------------------------------------------
    def offer(self, image, stamp: float, seq: int, layout: str = "auto", mode="full") -> bool:
        """Score ``image`` (outside the lock) and push it; a bad frame is counted, never raised."""
        try:
            stats = frame_stats(image, layout, mode)
        except FrameError as exc:
            return self._reject(exc.reason)
        return self.push(image, stats.sharpness, stats.brightness, stamp, seq)

    def push(self, image, sharpness: float, brightness: float, stamp: float, seq: int) -> bool:
        """Add a scored frame; returns False (and counts why) if it was rejected."""
        try:
            stamp = float(stamp)
            sharpness = float(sharpness)
            brightness = float(brightness)
            seq = int(seq)
        except (TypeError, ValueError):
            return self._reject("unreadable")
        if not (math.isfinite(stamp) and math.isfinite(sharpness) and math.isfinite(brightness)):
            return self._reject("non-finite")
        with self._lock:
            if stamp < self._newest - self.max_age_s:
                self._late_run += 1
                if self._late_run < self.reset_after:
                    self._stats["late"] += 1
                    return False
                # A run of late frames: the camera clock jumped back. Start over on the new clock.
                self._stats["clock_resets"] += 1
                self._stats["aged"] += self._count
                self._clear()
                self._newest = -math.inf
            self._late_run = 0
            if stamp > self._newest:
                self._newest = stamp
                self._drop_older_than(stamp - self.max_age_s)
            slot = self._free_or_oldest_slot()
            victim = self._slots[slot]
            if victim is not None:
                self._stats["evicted"] += 1
                if (stamp, seq) < (victim.stamp, victim.seq):
                    return False  # full, and the new frame is the oldest of all: it is the one dropped
                self._count -= 1
            self._slots[slot] = WindowEntry(image, sharpness, brightness, stamp, seq)
            self._count += 1
            self._stats["pushed"] += 1
            return True

    # -- scheduler side ------------------------------------------------------------------------
    def best(self, now: float | None = None) -> WindowEntry | None:
        """The sharpest frame (ties: newest), or None if the window is empty. Keeps the window."""
        with self._lock:
            if now is not None:
                self._drop_older_than(float(now) - self.max_age_s)
            return self._best()

    def take_best(self, now: float | None = None) -> WindowEntry | None:
        """The sharpest frame, and clear the window (the detector slot consumed it)."""
        with self._lock:
            if now is not None:
                self._drop_older_than(float(now) - self.max_age_s)
            frame = self._best()
            if frame is not None:
                self._stats["taken"] += 1
                self._stats["consumed"] += self._count
                self._clear()
            return frame

    def frames(self) -> list[WindowEntry]:
        """The frames held, oldest first (a snapshot)."""
        with self._lock:
            return sorted((f for f in self._slots if f is not None), key=lambda f: (f.stamp, f.seq))

    def stats(self) -> dict[str, int]:
        """Counters since construction (a snapshot), plus ``held`` (frames in the window now) and
        ``bad_<reason>`` per rejection reason (a :attr:`FrameError.reason`, ``non-finite``, ``unreadable``)."""
        with self._lock:
            out = dict(self._stats, held=self._count)
            out.update({f"bad_{k}": v for k, v in self._bad_reasons.items()})
            return out

    def __len__(self) -> int:
        return self._count

    # -- internals (lock held) -----------------------------------------------------------------
    def _reject(self, reason: str) -> bool:
        with self._lock:
            self._stats["bad"] += 1
            self._bad_reasons[reason] = self._bad_reasons.get(reason, 0) + 1
        return False

    def _best(self) -> WindowEntry | None:
        best = None
        for f in self._slots:
            if f is not None and (
                best is None or (f.sharpness, f.stamp, f.seq) > (best.sharpness, best.stamp, best.seq)
            ):
                best = f
        return best

    def _drop_older_than(self, limit: float) -> None:
        for i, f in enumerate(self._slots):
            if f is not None and f.stamp < limit:
                self._slots[i] = None
                self._count -= 1
                self._stats["aged"] += 1

    def _free_or_oldest_slot(self) -> int:
        oldest = -1
        for i, f in enumerate(self._slots):
            if f is None:
                return i
            if oldest < 0 or (f.stamp, f.seq) < (self._slots[oldest].stamp, self._slots[oldest].seq):
                oldest = i
        return oldest

    def _clear(self) -> None:
        for i in range(self.capacity):
            self._slots[i] = None
        self._count = 0
