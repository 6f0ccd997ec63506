"""Cameras through OpenCV's ``VideoCapture``: a V4L2 device (index or /dev/videoN), a video file,
or a network stream (RTSP/HTTP URL).

Live sources (devices, URLs) are stamped with the wall clock when the frame is grabbed and are
not paced (the device is the clock); a read that fails is counted and, after ``reopen_after_s``
without a good frame, the capture is released and opened again (a camera unplugged and plugged
back, a dropped RTSP session), so the stream survives a flaky device. Files are stamped with the
frame's position in the file and replayed in real time (``realtime``), optionally looped.
"""

from __future__ import annotations

import logging
import math
import os
import time
from pathlib import Path
from typing import Literal

import cv2
from pydantic import BaseModel, ConfigDict, Field

from earlap.errors import UserError
from edge.sources.base import CameraFrame, Pacer, SourceLoader, SourceRunner, Stream, StreamInfo

log = logging.getLogger(__name__)

__all__ = ["OpenCVConfig", "OpenCVSource", "classify_uri"]

_APIS = {"any": cv2.CAP_ANY, "v4l2": cv2.CAP_V4L2, "ffmpeg": cv2.CAP_FFMPEG, "gstreamer": cv2.CAP_GSTREAMER}


class OpenCVConfig(BaseModel):
    """``sources: [{kind: opencv, camera: front, uri: /dev/video0}]``."""

    model_config = ConfigDict(extra="forbid")
    kind: Literal["opencv"] = "opencv"
    camera: str = Field(description="the rig camera this source is")
    uri: str | int = Field(description="device index, /dev/videoN, a video file, or an rtsp:// / http(s):// URL")
    api: Literal["any", "v4l2", "ffmpeg", "gstreamer"] = "any"
    width: int | None = Field(None, gt=0, description="ask the device for this width")
    height: int | None = Field(None, gt=0, description="ask the device for this height")
    fps: float | None = Field(None, gt=0, description="ask the device for this rate; files: override the file's rate")
    fourcc: str | None = Field(None, min_length=4, max_length=4, description="ask the device for this pixel format, e.g. MJPG")
    realtime: bool = Field(True, description="files: replay at the file's frame rate (false: as fast as read)")
    loop: bool = Field(False, description="files: start over at the end")
    reopen_after_s: float = Field(1.0, gt=0, description="live: reopen after this long without a good frame")
    check_size: bool = Field(True, description="refuse frames whose size differs from the rig camera's")


def classify_uri(uri) -> str:
    """``device``, ``url`` or ``file``."""
    if isinstance(uri, int) or (isinstance(uri, str) and uri.isdigit()):
        return "device"
    s = str(uri)
    if "://" in s:
        return "url"
    if s.startswith("/dev/video"):
        return "device"
    return "file"


def _open(cfg: OpenCVConfig) -> cv2.VideoCapture:
    uri = int(cfg.uri) if classify_uri(cfg.uri) == "device" and str(cfg.uri).isdigit() else str(cfg.uri)
    cap = cv2.VideoCapture(uri, _APIS[cfg.api])
    if cap.isOpened() and classify_uri(cfg.uri) == "device":
        if cfg.fourcc:
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*cfg.fourcc))
        if cfg.width:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, cfg.width)
        if cfg.height:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, cfg.height)
        if cfg.fps:
            cap.set(cv2.CAP_PROP_FPS, cfg.fps)
    return cap


class _CaptureStream(Stream):
    restartable = True

    def __init__(self, cfg: OpenCVConfig, cap: cv2.VideoCapture, first, kind: str, size, fps: float | None):
        super().__init__(StreamInfo(cfg.camera, "camera", fps, size[0], size[1], f"opencv {kind} {cfg.uri}"))
        self.cfg = cfg
        self.cap = cap
        self.kind = kind
        self.first = first  # the frame read at open (not lost)
        self.fps = fps
        self.pacer = Pacer(1.0 if (kind == "file" and cfg.realtime) else 0.0, stamp0=0.0)
        self.seq = 0
        self.loops = 0
        self.stats = {"frames": 0, "read_failures": 0, "reopens": 0}

    def _file_stamp(self) -> float:
        # the frame's index in the file over the file's rate (container timestamps are not
        # reliable across backends)
        return self.seq / (self.cfg.fps or self.fps or 25.0)

    def read(self):
        cfg = self.cfg
        last_good = time.monotonic()
        while not self.stopped:
            if self.first is not None:
                ok, img = True, self.first
                self.first = None
                stamp = self._file_stamp() if self.kind == "file" else time.time()
            else:
                if self.cap is None or not self.cap.isOpened():
                    ok, img = False, None
                else:
                    ok, img = self.cap.read()
                stamp = self._file_stamp() if self.kind == "file" else time.time()
            if not ok or img is None:
                if self.kind == "file":
                    if not cfg.loop:
                        return
                    self.loops += 1
                    self.cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                    ok2, img2 = self.cap.read()
                    if not ok2:
                        return
                    self.first = img2
                    continue
                self.stats["read_failures"] += 1
                if time.monotonic() - last_good > cfg.reopen_after_s:
                    self._reopen()
                    last_good = time.monotonic()
                else:
                    self._stop.wait(0.01)
                continue
            last_good = time.monotonic()
            if self.kind == "file":
                if not self.pacer.wait(stamp, self._stop):
                    return
            self.seq += 1
            self.stats["frames"] += 1
            fmt = "gray" if img.ndim == 2 else ("bgra" if img.shape[2] == 4 else "bgr")
            yield CameraFrame(cfg.camera, stamp, self.seq, img, fmt)

    def _reopen(self):
        self.stats["reopens"] += 1
        log.warning("opencv source %s: no frame for %.1f s, reopening %s", self.cfg.camera, self.cfg.reopen_after_s, self.cfg.uri)
        try:
            if self.cap is not None:
                self.cap.release()
        except cv2.error:
            pass
        self.cap = _open(self.cfg)

    def close(self):
        if self.cap is not None:
            self.cap.release()
            self.cap = None


class OpenCVSource(SourceLoader):
    """Opens the capture and reads one frame to check it (size against the rig camera)."""

    def __init__(self, cfg: OpenCVConfig, rig=None, where: str = "sources"):
        self.cfg = cfg
        self.rig = rig
        self.where = where

    def __call__(self) -> SourceRunner:
        cfg = self.cfg
        kind = classify_uri(cfg.uri)
        where = f"{self.where}: opencv {cfg.camera}"
        if kind == "file" and not Path(str(cfg.uri)).expanduser().is_file():
            raise UserError(f"{where}: video file {cfg.uri} does not exist; fix uri")
        if kind == "device" and isinstance(cfg.uri, str) and cfg.uri.startswith("/dev/") and not os.path.exists(cfg.uri):
            raise UserError(f"{where}: device {cfg.uri} does not exist; is the camera plugged in (ls /dev/video*)?")
        cap = _open(cfg)
        if not cap.isOpened():
            raise UserError(f"{where}: OpenCV cannot open {cfg.uri!r} (api {cfg.api}); check the device, file or URL")
        ok, first = cap.read()
        if not ok or first is None:
            cap.release()
            raise UserError(f"{where}: {cfg.uri!r} opened but gave no frame; check the device or stream")
        h, w = first.shape[:2]
        if self.rig is not None and cfg.check_size:
            model = self.rig.cameras[cfg.camera].model
            if (w, h) != (model.width, model.height):
                cap.release()
                raise UserError(
                    f"{where}: frames are {w}x{h} but rig camera {cfg.camera!r} is {model.width}x{model.height}; "
                    "set width/height, or calibrate the rig at this resolution (edge-calib)"
                )
        fps = cfg.fps or (cap.get(cv2.CAP_PROP_FPS) or None)
        fps = fps if fps and math.isfinite(fps) and fps > 0 else None
        return SourceRunner([_CaptureStream(cfg, cap, first, kind, (w, h), fps)], f"opencv:{cfg.camera}")
