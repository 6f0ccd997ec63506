"""Sensor intake: what the source threads do with every item a stream delivers.

A camera frame is checked, scored for sharpness on arrival (nogil kernel) and pushed into its
camera's :class:`~edge.window.FrameWindow`; a LiDAR scan goes into the :class:`ScanBuffer`;
an odometry pose into the :class:`~edge.poses.PoseHistory`. :meth:`Intake.pump` is one stream's
thread body: a bad item is counted (never raised), a driver that raises is restarted after a
back-off when the stream is restartable, and the per-stream counters (:attr:`Intake.stats`) and
the cameras' last arrival times (what the scheduler's stall detection reads) are kept here.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np

from edge.liveness import FedByStream
from edge.metrics import NO_CPU
from edge.sharpness import frame_stats
from edge.sources.base import CameraFrame, Pose, Scan, Stream, check_frame
from edge.types import FrameError

log = logging.getLogger("edge.intake")

__all__ = ["Intake", "ScanBuffer", "lower_priority"]


class ScanBuffer(FedByStream):
    """The last ``n`` LiDAR scans; ``nearest(stamp, max_age)`` is the one closest in time.

    ``nearest(..., wait_s=...)`` waits when no scan is near enough yet but one still may come: a
    sweep is published after it ends, so a frame can reach the pipeline before the scan of its own
    moment does (at start-up, behind a late driver, on a slow machine). Whether one may still come
    is decided by what the LiDAR stream did, not by a fixed delay: no more waiting once a scan
    newer than ``stamp + max_age`` has arrived (none can match any more), once the stream ended,
    or once it went silent for ``stall_s`` (a LiDAR dropout: since its last scan, or since it
    started when none came yet). ``wait_s`` is only the cap that keeps a wedged driver from holding
    the pipeline. Without a LiDAR stream (``started()`` never called) it waits for nothing.
    """

    def __init__(self, n: int = 8, stall_s: float = 1.0, clock=time.monotonic):
        self._scans: deque[Scan] = deque(maxlen=n)
        self._init_stream_state(threading.Condition(), stall_s, clock)

    def add(self, scan: Scan) -> None:
        with self._cond:
            self._scans.append(scan)
            self._delivered()

    def _nearest(self, stamp: float, max_age_s: float) -> Scan | None:
        best = None
        for s in self._scans:
            d = abs(s.stamp - stamp)
            if d <= max_age_s and (best is None or d < abs(best.stamp - stamp)):
                best = s
        return best

    def may_still_come(self, stamp: float, max_age_s: float) -> bool:
        """Whether a scan within ``max_age_s`` of ``stamp`` can still arrive (see the class doc)."""
        with self._cond:
            return self._may_come(stamp, max_age_s, self._clock())

    def _may_come(self, stamp: float, max_age_s: float, now: float) -> bool:
        newest = max((s.stamp for s in self._scans), default=-math.inf)
        return self._stream_live(now) and newest <= stamp + max_age_s

    def nearest(self, stamp: float, max_age_s: float, wait_s: float = 0.0) -> Scan | None:
        deadline = time.monotonic() + wait_s
        with self._cond:
            while True:
                best = self._nearest(stamp, max_age_s)
                left = deadline - time.monotonic()
                if best is not None or left <= 0 or not self._may_come(stamp, max_age_s, self._clock()):
                    return best
                self._wait_step(left)

    def __len__(self) -> int:
        return len(self._scans)


def lower_priority(increment: int) -> None:
    """Add ``increment`` to the calling thread's nice value (Linux: per thread; elsewhere a no-op)."""
    if increment <= 0:
        return
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), min(19, os.getpriority(os.PRIO_PROCESS, 0) + increment))
    except (OSError, AttributeError):
        pass


class Intake:
    """The windows, the pose history and the scan buffer, fed by :meth:`pump` (one thread per
    stream). ``count(kind, n, detail)`` is where bad items are counted (``edge.logutil.ErrorCounts``)."""

    def __init__(self, windows: dict, poses: FedByStream, scans: ScanBuffer, streams: list[Stream], *, sharpness: str,
                 count: Callable[..., None], nice: int = 0):
        self.windows = windows
        self.poses = poses
        self.scans = scans
        self.sharpness = sharpness
        self.count = count
        self.nice = int(nice)
        self.last_arrival: dict[str, float | None] = {c: None for c in windows}
        self.stats: dict[str, dict] = {
            s.info.name: {"kind": s.info.kind, "items": 0, "bad": 0, "bad_reasons": {}, "errors": 0,
                          "restarts": 0, "rejected_by_window": 0, "ended": False}
            for s in streams}

    def first_arrival(self) -> bool:
        """Whether any camera delivered a frame yet."""
        return any(v is not None for v in self.last_arrival.values())

    def cameras_ended(self, cameras) -> bool:
        return all(self.stats[c]["ended"] for c in cameras)

    def take(self, item, kind: str, name: str, cpu=NO_CPU) -> None:
        """One delivered item into its buffer (or counted as bad)."""
        now = time.monotonic()
        st = self.stats[name]
        st["items"] += 1
        if kind == "camera":
            t0 = time.thread_time()
            try:
                if not isinstance(item, CameraFrame):
                    raise FrameError(f"stream yielded a {type(item).__name__}", "type")
                check_frame(item)
                view, layout = item.luma_view()
                s = frame_stats(view, layout, self.sharpness)
            except FrameError as exc:
                st["bad"] += 1
                reason = exc.reason
                st["bad_reasons"][reason] = st["bad_reasons"].get(reason, 0) + 1
                self.count(f"bad_frame:{name}", detail=str(exc))
                cpu.add("intake", time.thread_time() - t0)
                return
            item.arrival = now
            if self.windows[name].push(item, s.sharpness, s.brightness, item.stamp, item.seq):
                self.last_arrival[name] = now
            else:
                st["rejected_by_window"] += 1
            cpu.add("intake", time.thread_time() - t0)
        elif kind == "lidar":
            if not isinstance(item, Scan) or not isinstance(item.points, np.ndarray) or item.points.ndim != 2 \
                    or item.points.shape[1] < 3 or not math.isfinite(float(item.stamp)):
                st["bad"] += 1
                self.count("bad_scan", detail=f"{type(item).__name__} {getattr(getattr(item, 'points', None), 'shape', None)}")
                return
            item.arrival = now
            self.scans.add(item)
        else:
            t0 = time.thread_time()
            ok = isinstance(item, Pose) and self.poses.add(item.stamp, item.T_world_base)
            cpu.add("poses", time.thread_time() - t0)
            if not ok:
                st["bad"] += 1
                self.count("bad_pose", detail=f"stamp {getattr(item, 'stamp', None)}")

    def start(self, streams: list[Stream], stop: threading.Event, cpu=NO_CPU) -> list[tuple[Stream, threading.Thread]]:
        """One :meth:`pump` thread per stream, started. The scan buffer learns that a LiDAR stream
        runs before its thread does: a frame that reaches the pipeline before the LiDAR thread got
        a core still waits for its scan (on a loaded machine that thread can start late); the
        pose history learns the same of an odometry stream."""
        if any(s.info.kind == "lidar" for s in streams):
            self.scans.started()
        if any(s.info.kind == "odometry" for s in streams):
            self.poses.started()  # the same for the odometry: a frame may wait for its pose
        threads = []
        for s in streams:
            t = threading.Thread(target=self.pump, args=(s, stop, cpu), name=f"source:{s.info.name}", daemon=True)
            t.start()
            threads.append((s, t))
        return threads

    def pump(self, stream: Stream, stop: threading.Event, cpu=NO_CPU) -> None:
        """A stream's thread: read until ``stop``, the stream's end, or an error it cannot restart from."""
        info = stream.info
        cpu.register(f"source:{info.name}")
        lower_priority(self.nice)
        backoff = 0.5
        st = self.stats[info.name]
        try:
            while not stop.is_set():
                try:
                    for item in stream.read():
                        if stop.is_set():
                            break
                        self.take(item, info.kind, info.name, cpu)
                    else:
                        if not stop.is_set():
                            log.warning("stream %s ended", info.name)
                            st["ended"] = True
                        return
                except Exception as exc:  # a driver error: count, back off, restart if we can
                    st["errors"] += 1
                    self.count(f"stream_error:{info.name}", detail=f"{type(exc).__name__}: {exc}")
                    if not stream.restartable:
                        st["ended"] = True
                        return
                    if stop.wait(backoff):
                        return
                    backoff = min(backoff * 2, 5.0)
                    st["restarts"] += 1
                    log.info("stream %s restarted", info.name)
        finally:
            if info.kind == "lidar":
                self.scans.ended()
            elif info.kind == "odometry":
                self.poses.ended()
            cpu.finish()
