"""The one small interface every source implements (Polygraphy's shape: a loader and a runner).

A *loader* holds a source's configuration and, when called, opens it: files, devices, bags,
the synthetic cache. Everything a user can get wrong (a missing file, a device that does not
open, a topic that is not in the bag, a camera the rig does not have) fails here, as one
:class:`earlap.errors.UserError` line, before anything starts. The *runner* it returns holds one
:class:`Stream` per sensor; ``stream.read()`` is a blocking iterator of timestamped values:

* :class:`CameraFrame`: one image (BGR, RGB, gray, NV12 planes, YUYV/UYVY) with its sensor stamp;
* :class:`Scan`: one LiDAR sweep, (N, 3) float32 points in the LiDAR frame (+ intensity, time);
* :class:`Pose`: one odometry pose ``T_world_base``.

The daemon runs each stream in its own thread (like a real driver's), so a camera that blocks
stalls only itself. Replayed streams (files, bags, the synthetic rig) pace themselves to real time
with a :class:`Pacer` shared by the runner's streams, so they stay in step. ``stream.stop()``
(from another thread) makes ``read()`` return soon; a stream whose ``read()`` raises is counted
by the daemon and restarted after a back-off when ``stream.restartable``.
"""

from __future__ import annotations

import abc
import math
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from edge.types import FrameError

__all__ = [
    "FORMATS",
    "STREAM_KINDS",
    "CameraFrame",
    "Scan",
    "Pose",
    "StreamInfo",
    "Stream",
    "SourceRunner",
    "SourceLoader",
    "Pacer",
    "GroundTruth",
    "check_frame",
]

STREAM_KINDS = ("camera", "lidar", "odometry")
#: image layouts a CameraFrame may carry
FORMATS = ("bgr", "rgb", "gray", "bgra", "rgba", "nv12", "yuyv", "uyvy")


@dataclass(eq=False)
class CameraFrame:
    """One camera image as a driver delivers it.

    ``image`` is the main buffer: (H, W, 3) for bgr/rgb, (H, W) for gray, (H, W, 4) for
    bgra/rgba, the (H, W) Y plane for nv12 (then ``chroma`` is the (H/2, W/2, 2) interleaved UV
    plane), (H, W, 2) for packed yuyv/uyvy. Buffers may be read-only views (the synthetic source
    hands out views of its cache); nobody writes into them.
    """

    camera: str
    stamp: float  # sensor time, s
    seq: int
    image: Any
    fmt: str = "bgr"
    chroma: Any = None
    arrival: float = math.nan  # time.monotonic() when the stream delivered it (set by the daemon)
    meta: dict = field(default_factory=dict)

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    def luma_view(self) -> tuple[np.ndarray, str]:
        """(array, layout) for :func:`edge.sharpness.frame_stats`: the Y plane where there is one."""
        if self.fmt == "nv12":
            return self.image, "y"
        if self.fmt in ("yuyv", "uyvy"):
            return self.image[:, :, 0 if self.fmt == "yuyv" else 1], "y"
        return self.image, {"bgr": "bgr", "rgb": "rgb", "gray": "gray", "bgra": "bgra", "rgba": "rgba"}[self.fmt]

    def to_bgr(self, out: np.ndarray | None = None) -> np.ndarray:
        """The image as (H, W, 3) uint8 BGR (the detector's and the colour filter's input)."""
        f = self.fmt
        img = self.image
        if f == "bgr":
            return img
        if f == "nv12":
            return cv2.cvtColorTwoPlane(img, self.chroma, cv2.COLOR_YUV2BGR_NV12, dst=out)
        code = {
            "rgb": cv2.COLOR_RGB2BGR,
            "gray": cv2.COLOR_GRAY2BGR,
            "bgra": cv2.COLOR_BGRA2BGR,
            "rgba": cv2.COLOR_RGBA2BGR,
            "yuyv": cv2.COLOR_YUV2BGR_YUYV,
            "uyvy": cv2.COLOR_YUV2BGR_UYVY,
        }[f]
        return cv2.cvtColor(img, code, dst=out)


def check_frame(f: CameraFrame) -> None:
    """Raise :class:`FrameError` if the buffer does not match the format (cheap: shapes only)."""
    img = f.image
    if img is None:
        raise FrameError("no image (None)", "none")
    if not isinstance(img, np.ndarray):
        raise FrameError(f"image is a {type(img).__name__}, expected a numpy array", "type")
    if img.dtype != np.uint8:
        raise FrameError(f"image dtype {img.dtype}, expected uint8", "dtype")
    if f.fmt not in FORMATS:
        raise FrameError(f"unknown format {f.fmt!r}", "format")
    want = {"bgr": 3, "rgb": 3, "bgra": 4, "rgba": 4, "yuyv": 2, "uyvy": 2}.get(f.fmt)
    if want is None:  # gray, nv12: 2-D
        if img.ndim != 2:
            raise FrameError(f"{f.fmt} image must be 2-D, got shape {img.shape}", "shape")
    elif img.ndim != 3 or img.shape[2] != want:
        raise FrameError(f"{f.fmt} image must be (H, W, {want}), got shape {img.shape}", "shape")
    h, w = img.shape[:2]
    if h < 8 or w < 8:
        raise FrameError(f"image {w}x{h} is too small", "size")
    if f.fmt == "nv12":
        c = f.chroma
        if not isinstance(c, np.ndarray) or c.dtype != np.uint8 or c.shape != (h // 2, w // 2, 2) or h % 2 or w % 2:
            raise FrameError(f"nv12 chroma must be ({h // 2}, {w // 2}, 2) uint8", "chroma")
    if not (isinstance(f.stamp, (int, float, np.floating)) and math.isfinite(float(f.stamp))):
        raise FrameError(f"stamp {f.stamp!r} is not a finite number", "stamp")


@dataclass(eq=False)
class Scan:
    """One LiDAR sweep: ``points`` (N, 3) float32 in the LiDAR frame; optional per-point
    ``intensity`` and ``time`` (s, relative to ``stamp``). Organized scans may carry no-return
    points as zeros (edge.lidar skips points nearer than the LiDAR's minimum range)."""

    stamp: float
    seq: int
    points: Any
    intensity: Any = None
    time: Any = None
    frame: str = "lidar"
    arrival: float = math.nan
    meta: dict = field(default_factory=dict)


@dataclass(eq=False)
class Pose:
    """One odometry pose: ``T_world_base`` (4x4) at sensor time ``stamp``."""

    stamp: float
    T_world_base: Any
    seq: int = 0
    frame: str = "odom"
    meta: dict = field(default_factory=dict)


@dataclass(frozen=True)
class StreamInfo:
    name: str  # camera name, LiDAR name, or "odometry"
    kind: str  # camera | lidar | odometry
    rate_hz: float | None = None  # nominal, when known
    width: int | None = None
    height: int | None = None
    detail: str = ""  # where it comes from (device, file, topic)
    pixel_format: str = "bgr"  # cameras: what their frames carry (bgr, nv12, gray, ...): the daemon's conversion cost


class Stream(abc.ABC):
    """One sensor's values, in time order, from ``read()`` (blocking)."""

    restartable: bool = False

    def __init__(self, info: StreamInfo):
        self.info = info
        self._stop = threading.Event()
        self.stats: dict = {}  # the driver's own counters (frames read, failures, ...), in the run summary

    @abc.abstractmethod
    def read(self) -> Iterator[CameraFrame | Scan | Pose]:
        """Yield values until the stream ends or :meth:`stop` is called."""

    def stop(self) -> None:
        self._stop.set()

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def close(self) -> None:
        """Release the device or file (after the reading thread has ended)."""


@dataclass
class GroundTruth:
    """What a simulated source knows: artifacts (id, class, world position) and which artifacts
    each camera saw (labelled in at least one rendered frame)."""

    artifacts: list[dict]
    seen: dict[str, list[int]] = field(default_factory=dict)  # camera -> artifact ids
    labels: Any = None  # callable (camera, keyframe) -> list of label dicts (boxes), optional

    @property
    def seen_any(self) -> set[int]:
        return {a for ids in self.seen.values() for a in ids}


class SourceRunner:
    """An opened source: its streams, and what it knows about the world (simulation)."""

    name: str = "source"

    def __init__(self, streams: list[Stream], name: str | None = None, ground_truth: GroundTruth | None = None,
                 pacer: "Pacer | None" = None):
        self.streams = list(streams)
        if name:
            self.name = name
        self.ground_truth = ground_truth
        self.pacer = pacer  # shared by the streams of a replay: started when the run starts

    def start(self) -> None:
        """The run starts now: a replay's clock is anchored here (not at the first frame read)."""
        if self.pacer is not None:
            self.pacer.start()

    def describe(self) -> dict:
        return {"source": self.name, "streams": [s.info.__dict__ for s in self.streams]}

    def close(self) -> None:
        for s in self.streams:
            try:
                s.close()
            except Exception:  # closing must not fail a shutdown
                pass


class SourceLoader(abc.ABC):
    """Holds a source's configuration; ``loader()`` opens it (raising UserError) and returns a runner."""

    @abc.abstractmethod
    def __call__(self) -> SourceRunner: ...


class Pacer:
    """Real-time replay: ``wait(stamp)`` sleeps until ``stamp`` is due.

    The first call anchors ``stamp0`` (or the runner's start stamp given at construction) to the
    current monotonic time; later stamps are due at ``anchor + (stamp - stamp0) / speed``. Shared
    by all streams of a runner so they stay in step. ``speed = 0`` disables pacing (as fast as the
    reader goes). ``wait`` returns False if ``stop`` was set meanwhile.
    """

    def __init__(self, speed: float = 1.0, stamp0: float | None = None):
        if not (speed >= 0 and math.isfinite(speed)):
            raise ValueError(f"replay speed must be >= 0, got {speed}")
        self.speed = float(speed)
        self.stamp0 = stamp0
        self.anchor: float | None = None
        self._lock = threading.Lock()

    def start(self, anchor: float | None = None) -> None:
        with self._lock:
            self.anchor = time.monotonic() if anchor is None else anchor

    def due(self, stamp: float) -> float:
        with self._lock:
            if self.anchor is None:
                self.anchor = time.monotonic()
            if self.stamp0 is None:
                self.stamp0 = float(stamp)
            return self.anchor + (float(stamp) - self.stamp0) / self.speed

    def wait(self, stamp: float, stop: threading.Event) -> bool:
        if self.speed == 0:
            return not stop.is_set()
        dt = self.due(stamp) - time.monotonic()
        if dt > 0:
            return not stop.wait(dt)
        return not stop.is_set()
