"""The rate scheduler: every active camera gets an inference at least every 1/rate seconds.

All cameras share one detector. The scheduler is a fixed *slot table*: the scheduling period
``T = 1 / (rate * (1 + headroom))`` is cut into one slot per configured camera (round robin of
batch 1) or is one slot for all of them (one batch of N per period). Slot ``j`` is released at
``t0 + j * T / N`` and belongs to camera ``j mod N``; in its slot the camera's sharpest frame since
its last inference is taken from its :class:`edge.window.FrameWindow` and inferred. Release times
are absolute, so a late slot never shifts the following ones (no drift), and a camera's gap is
``T`` plus the variation of the detector's latency.

The guarantee, and what it rests on: :mod:`edge.feasibility` (the start-up measurement and the
feasibility arithmetic: :func:`~edge.feasibility.analyze`).

* A camera that delivered no frame for ``stall_after_s`` leaves the cycle: its slot stays
  reserved but empty (free capacity), so no other camera's timing changes. Its first frame after
  recovering makes it active again, and it is inferred in its next slot (at most one period
  later).
* An active camera whose window is empty at its slot (a frame is late) is *pending*: it is
  served as soon as a frame arrives, if that still lets the next regular slot start on time.
* Spare capacity (free slots of stalled cameras, the idle end of each slot) goes to cameras that
  see something (:meth:`Scheduler.mark_interest`: a detection, a candidate, motion), but only
  when ``now + worst latency + overhead`` is before the next regular release: an extra inference
  never delays a slot, so every camera's next deadline still holds (the slot budget).
* If the detector falls behind by more than a period (a machine that was suspended, a latency
  spike far beyond the measurement), the table is re-anchored at the current time (counted in
  ``resets``) instead of catching up with a burst.

Monitoring (:class:`CameraMonitor`): per camera the achieved rate, the largest gap between
consecutive detections while the camera was active, deadline misses (gaps above
``1/rate + tolerance``), stalls and the time it took to rejoin. Gaps are measured on completion
times (when the detections are available to the pipeline).

The scheduler is deterministic given its clock and detector: tests drive it with a fake clock
and a fake detector of controlled latency (tests/edge/test_scheduler.py).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from edge.feasibility import PlanAnalysis, RateConfig
from edge.logutil import Throttle

log = logging.getLogger(__name__)

__all__ = ["CameraMonitor", "MonotonicClock", "Scheduler"]

# ----------------------------------------------------------------------------------------------
# clock


class MonotonicClock:
    """The real clock: ``time.monotonic`` and an interruptible sleep."""

    def __init__(self, stop: threading.Event | None = None):
        self.stop = stop if stop is not None else threading.Event()

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t: float) -> None:
        dt = t - time.monotonic()
        if dt > 0:
            self.stop.wait(dt)


# ----------------------------------------------------------------------------------------------
# monitoring


class CameraMonitor:
    """Rate and gaps of one camera's detections, counted only while the camera is active.

    A *segment* is a run of detections while the camera delivers frames; a stall closes it (the
    time the camera was dead is not a scheduling gap) and the next detection after it opens a new
    one. ``rate`` pools the segments: (detections - segments) / (sum of segment spans).
    """

    def __init__(self, name: str, period_s: float, tolerance_s: float, recent: int = 64):
        self.name = name
        self.limit_s = period_s + tolerance_s
        self.count = 0
        self.extra = 0
        self.misses = 0
        self.max_gap_s = 0.0
        self.stalls = 0
        self.empty_slots = 0  # the camera was active but had no frame at its slot
        self.free_slots = 0  # the camera was stalled at its slot
        self.rejoin_s: list[float] = []  # first frame after a stall -> first detection
        self._spans = 0.0
        self._segments = 0
        self._seg_first = math.nan
        self._last = math.nan
        self._recent: deque[float] = deque(maxlen=recent)  # completion times
        self._recovered_at = math.nan

    def completed(self, t: float, extra: bool = False) -> None:
        self.count += 1
        self.extra += int(extra)
        if math.isnan(self._last):
            self._segments += 1
            self._seg_first = t
            if not math.isnan(self._recovered_at):
                self.rejoin_s.append(t - self._recovered_at)
                self._recovered_at = math.nan
        else:
            gap = t - self._last
            self.max_gap_s = max(self.max_gap_s, gap)
            if gap > self.limit_s:
                self.misses += 1
            self._spans += gap
        self._last = t
        self._recent.append(t)

    def stalled(self) -> None:
        """The camera left the cycle: close the segment at its last detection."""
        self.stalls += 1
        self._last = math.nan

    def recovered(self, t_frame: float) -> None:
        self._recovered_at = t_frame

    @property
    def rate_hz(self) -> float:
        n = self.count - self._segments
        return n / self._spans if self._spans > 0 else math.nan

    def live_rate_hz(self, now: float, window_s: float = 5.0) -> float:
        ts = [t for t in self._recent if t >= now - window_s]
        if len(ts) < 2:
            return math.nan
        return (len(ts) - 1) / (ts[-1] - ts[0]) if ts[-1] > ts[0] else math.nan

    def to_dict(self) -> dict:
        def r(v, k=4):
            return None if v is None or (isinstance(v, float) and not math.isfinite(v)) else round(v, k)

        return {
            "inferences": self.count,
            "extra_inferences": self.extra,
            "achieved_hz": r(self.rate_hz),
            "max_gap_ms": r(1e3 * self.max_gap_s, 2) if self.count > 1 else None,
            "deadline_misses": self.misses,
            "stalls": self.stalls,
            "rejoin_ms": [round(1e3 * v, 1) for v in self.rejoin_s],
            "empty_slots": self.empty_slots,
            "free_slots": self.free_slots,
        }


# ----------------------------------------------------------------------------------------------
# the scheduler


@dataclass
class _Cam:
    name: str
    index: int
    active: bool = False
    pending: bool = False  # its slot found the window empty: serve it when a frame comes
    interest_until: float = -math.inf
    last_done: float = -math.inf
    ever: bool = False  # delivered a frame at least once


class Scheduler:
    """Runs the slot table on one detector (see the module doc).

    ``detect(cameras, frames) -> results`` runs the detector on a list of window frames (one per
    camera) and returns one result per frame; ``on_result(camera, frame, result, t_start, t_done,
    kind)`` receives each (``kind``: ``slot``, ``pending`` or ``extra``). ``last_arrival(camera) -> float | None`` is when the camera last
    delivered a frame on the scheduler's clock (the camera threads record it).
    """

    #: polling step while a pending or interesting camera waits for a frame (s)
    POLL_S = 0.005

    def __init__(self, cameras: Sequence[str], windows: Mapping[str, Any], detect: Callable, analysis: PlanAnalysis,
                 cfg: RateConfig, *, last_arrival: Callable[[str], float | None], clock=None,
                 on_result: Callable | None = None):
        if not cameras:
            raise ValueError("the scheduler needs at least one camera")
        missing = [c for c in cameras if c not in windows]
        if missing:
            raise ValueError(f"no frame window for camera(s) {missing}")
        self.cfg = cfg
        self.analysis = analysis
        self.clock = clock if clock is not None else MonotonicClock()
        self.windows = windows
        self.detect = detect
        self.on_result = on_result
        self.last_arrival = last_arrival
        self.cams = [_Cam(c, i) for i, c in enumerate(cameras)]
        self.by_name = {c.name: c for c in self.cams}
        self.plan = analysis.chosen
        self.slot_s = analysis.slot_s
        self.monitors = {c: CameraMonitor(c, cfg.period_s, cfg.tolerance_s) for c in cameras}
        opt = analysis.plan
        lat1 = analysis.options["round_robin"].latency if "round_robin" in analysis.options else None
        # worst-case cost of a single-frame run (extras, pending cameras); the batch plan's per-frame
        # share when batch 1 was not measured
        self._single_s = (lat1.worst if lat1 else opt.latency.worst) + cfg.overhead_ms / 1000.0
        self._run_s = opt.latency.worst + opt.overhead_s
        self._lat_recent: deque[float] = deque(maxlen=50)
        self.stats = {"slots": 0, "runs": 0, "extra": 0, "pending_served": 0, "resets": 0, "errors": 0, "idle_s": 0.0,
                      "busy_s": 0.0}
        self._t0: float | None = None
        self._next_slot = 0  # index of the next regular slot
        self.throttle = Throttle(log, 30.0, self.clock.now)  # repeated warnings under overload

    # -- control -------------------------------------------------------------------------------
    def mark_interest(self, camera: str, now: float | None = None) -> None:
        """The camera sees something: it may get spare capacity for ``extra.hold_s``."""
        cam = self.by_name.get(camera)
        if cam is not None:
            t = self.clock.now() if now is None else now
            cam.interest_until = max(cam.interest_until, t + self.cfg.extra.hold_s)

    def start(self, t0: float | None = None) -> None:
        self._t0 = self.clock.now() if t0 is None else t0
        self._next_slot = 0

    def release_time(self, slot: int) -> float:
        return self._t0 + slot * self.slot_s

    # -- state ---------------------------------------------------------------------------------
    def _refresh(self, now: float) -> None:
        limit = self.cfg.stall_after_s
        for cam in self.cams:
            t = self.last_arrival(cam.name)
            active = t is not None and now - t <= limit
            if active and not cam.active:
                if cam.ever:  # back after a stall: time its rejoin
                    self.monitors[cam.name].recovered(t)
                    log.info("camera %s delivers frames again: it rejoins the cycle", cam.name)
                cam.ever = True
            elif cam.active and not active:
                self.monitors[cam.name].stalled()
                cam.pending = False
                log.warning("camera %s stalled (no frame for %.2f s): it leaves the cycle", cam.name, limit)
            cam.active = active

    def _worst_single(self) -> float:
        recent = max(self._lat_recent) if self._lat_recent else 0.0
        return max(self._single_s, recent + self.cfg.overhead_ms / 1000.0)

    # -- one decision --------------------------------------------------------------------------
    def step(self) -> str:
        """Make one decision: run a regular slot, a pending or extra inference, or wait.
        Returns what it did (``slot``, ``free``, ``empty``, ``pending``, ``extra``, ``wait``)."""
        if self._t0 is None:
            self.start()
        now = self.clock.now()
        self._refresh(now)
        release = self.release_time(self._next_slot)
        if now >= release:
            # more than a period behind: re-anchor instead of bursting to catch up
            if now - release > self.analysis.sched_period_s:
                self.stats["resets"] += 1
                self.throttle.warn("behind_table", "scheduler: %.0f ms behind the table, re-anchored it at now", 1e3 * (now - release))
                self._t0 = now - self._next_slot * self.slot_s
            return self._regular(now)
        # idle until the next release: pending cameras first, then extras, else wait
        spare = release - now
        if spare >= self._worst_single():
            cam = self._pick_pending() or self._pick_extra(now)
            if cam is not None:
                kind = "pending" if cam.pending else "extra"
                frame = self.windows[cam.name].take_best()
                if frame is not None:
                    cam.pending = False
                    self.stats["pending_served" if kind == "pending" else "extra"] += 1
                    self._run([cam], [frame], kind)
                    return kind
        wake = release
        # a pending or interesting camera may get a frame any moment: poll at a fine step while
        # one waits and the spare time could still hold a run
        if spare >= self._worst_single() and any(
            c.active and (c.pending or (self.cfg.extra.enabled and c.interest_until >= now)) for c in self.cams
        ):
            wake = min(release, now + self.POLL_S)
        self.stats["idle_s"] += max(0.0, wake - now)
        self.clock.sleep_until(wake)
        return "wait"

    def _regular(self, now: float) -> str:
        slot = self._next_slot
        self._next_slot += 1
        self.stats["slots"] += 1
        if self.plan == "batch":
            cams, frames = [], []
            for cam in self.cams:
                if not cam.active:
                    self.monitors[cam.name].free_slots += 1
                    continue
                f = self.windows[cam.name].take_best()
                if f is None:
                    self.monitors[cam.name].empty_slots += 1
                    cam.pending = True
                    continue
                cam.pending = False
                cams.append(cam)
                frames.append(f)
            if not cams:
                return "free"
            self._run(cams, frames, "slot")
            return "slot"
        cam = self.cams[slot % len(self.cams)]
        if not cam.active:
            self.monitors[cam.name].free_slots += 1
            return "free"
        f = self.windows[cam.name].take_best()
        if f is None:
            self.monitors[cam.name].empty_slots += 1
            cam.pending = True
            return "empty"
        cam.pending = False
        self._run([cam], [f], "slot")
        return "slot"

    def _pick_pending(self) -> _Cam | None:
        for cam in self.cams:
            if cam.pending and cam.active and len(self.windows[cam.name]) > 0:
                return cam
        return None

    def _pick_extra(self, now: float) -> _Cam | None:
        ex = self.cfg.extra
        if not ex.enabled:
            return None
        best = None
        for cam in self.cams:
            if not cam.active or cam.interest_until < now or now - cam.last_done < ex.min_interval_s:
                continue
            if len(self.windows[cam.name]) == 0:
                continue
            # least recently served first: spare time is shared among interesting cameras
            if best is None or cam.last_done < best.last_done:
                best = cam
        return best

    def _run(self, cams: list[_Cam], frames: list, kind: str) -> None:
        extra = kind == "extra"
        t_start = self.clock.now()
        try:
            results = self.detect([c.name for c in cams], frames)
        except Exception:  # a bug in the detector path must not kill the loop: count, log, go on
            self.stats["errors"] += 1
            log.exception("scheduler: detector run failed (cameras %s)", [c.name for c in cams])
            results = [None] * len(frames)
        t_done = self.clock.now()
        self.stats["runs"] += 1
        self.stats["busy_s"] += t_done - t_start
        if len(frames) == 1:
            self._lat_recent.append(t_done - t_start)
        for cam, frame, res in zip(cams, frames, results if results is not None else [None] * len(frames)):
            cam.last_done = t_done
            self.monitors[cam.name].completed(t_done, extra)
            if self.on_result is not None:
                try:
                    self.on_result(cam.name, frame, res, t_start, t_done, kind)
                except Exception:
                    self.stats["errors"] += 1
                    log.exception("scheduler: result hand-off failed (camera %s)", cam.name)

    # -- the loop ------------------------------------------------------------------------------
    def run(self, stop: threading.Event, until: float | None = None) -> None:
        """Run steps until ``stop`` is set (or the clock reaches ``until``)."""
        if self._t0 is None:
            self.start()
        while not stop.is_set():
            if until is not None and self.clock.now() >= until:
                break
            self.step()

    # -- reporting -----------------------------------------------------------------------------
    def camera_states(self) -> dict[str, str]:
        return {c.name: ("active" if c.active else ("stalled" if c.ever else "waiting")) for c in self.cams}

    def summary(self) -> dict:
        per = {name: m.to_dict() for name, m in self.monitors.items()}
        states = self.camera_states()
        for name in per:
            per[name]["state"] = states[name]
        misses = sum(m.misses for m in self.monitors.values())
        return {
            "plan": self.plan,
            "slot_ms": round(1e3 * self.slot_s, 3),
            "guarantee": self.analysis.guarantee,
            "guarantee_held": bool(self.analysis.guarantee and misses == 0),
            "deadline_misses": misses,
            "warnings": self.throttle.summary(),
            "cameras": per,
            **{k: (round(v, 4) if isinstance(v, float) else v) for k, v in self.stats.items()},
        }
