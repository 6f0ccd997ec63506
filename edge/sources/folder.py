"""A camera replayed from a folder of images, with timestamps from a file, from the file names,
or from a fixed rate.

* ``timestamps: FILE``: one line per image, ``NAME STAMP`` or ``NAME,STAMP`` (any order of
  lines; the images are sorted by stamp) or a bare ``STAMP`` per line for the images in name
  order; ``#`` starts a comment. Stamps in seconds (a float) or integer nanoseconds (>= 16 digits).
* ``stamp_from: name``: the last number in each file name, e.g. ``1690000000.123456.png``
  (seconds) or ``1690000000123456789.png`` (nanoseconds, >= 16 digits) or ``..._1690000000123.png``
  (milliseconds, 13 digits).
* ``stamp_from: rate``: image ``i`` (in name order) at ``i / rate_hz``.

``auto`` takes the file if given, else the names if every name carries a time (at least 9
integer digits), else refuses (say ``stamp_from: rate``). Images are decoded in the stream's
thread (``cv2.imread``); one that does not decode is delivered as a bad frame (counted by the
daemon), never the end of the stream.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from earlap.errors import UserError
from edge.sources.base import CameraFrame, Pacer, SourceLoader, SourceRunner, Stream, StreamInfo

__all__ = ["FolderConfig", "FolderSource", "read_timestamps", "stamp_from_name"]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp")
_NUM = re.compile(r"(\d+(?:\.\d+)?)")


class FolderConfig(BaseModel):
    """``sources: [{kind: folder, camera: front, path: DIR, timestamps: FILE}]``."""

    model_config = ConfigDict(extra="forbid")
    kind: Literal["folder"] = "folder"
    camera: str = Field(description="the rig camera this folder is")
    path: str = Field(description="the folder of images")
    pattern: str = Field("*", description="glob for the image files (image extensions only)")
    timestamps: str | None = Field(None, description="a timestamps file (see edge.sources.folder)")
    stamp_from: Literal["auto", "file", "name", "rate"] = "auto"
    rate_hz: float = Field(25.0, gt=0, description="stamp_from: rate")
    realtime: bool = Field(True, description="replay at the stamps' pace (false: as fast as decoded)")
    speed: float = Field(1.0, gt=0, description="replay speed")
    loop: bool = Field(False, description="start over at the end (stamps keep increasing)")
    check_size: bool = Field(True, description="refuse images whose size differs from the rig camera's")


def _parse_stamp(text: str) -> float:
    t = text.strip()
    if re.fullmatch(r"\d{16,}", t):
        return int(t) * 1e-9
    v = float(t)
    if not math.isfinite(v):
        raise ValueError(f"{text!r} is not finite")
    return v


def stamp_from_name(name: str) -> float | None:
    """The time in a file name (seconds), or None when its last number is not a time."""
    stem = Path(name).name
    for ext in IMAGE_EXTENSIONS:
        if stem.lower().endswith(ext):
            stem = stem[: -len(ext)]
            break
    nums = _NUM.findall(stem)
    if not nums:
        return None
    n = nums[-1]
    whole = n.split(".")[0]
    if "." not in n and len(whole) >= 16:
        return int(n) * 1e-9
    if "." not in n and len(whole) == 13:
        return int(n) * 1e-3
    if len(whole) >= 9:
        return float(n)
    return None


def read_timestamps(path: Path, names: list[str]) -> dict[str, float]:
    """Parse a timestamps file (see the module doc) into name -> seconds; UserError with the line."""
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: cannot read the timestamps file ({exc}); fix timestamps") from None
    pairs, bare = {}, []
    for ln, raw in enumerate(lines, 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = [p for p in re.split(r"[,\s]+", line) if p]
        try:
            if len(parts) == 1:
                bare.append(_parse_stamp(parts[0]))
            elif len(parts) == 2:
                pairs[Path(parts[0]).name] = _parse_stamp(parts[1])
            else:
                raise ValueError("expected 'NAME STAMP' or 'STAMP'")
        except ValueError as exc:
            raise UserError(f"{path}:{ln}: bad timestamp line {raw.strip()!r} ({exc}); use 'NAME STAMP' or 'STAMP' in seconds") from None
    if pairs and bare:
        raise UserError(f"{path}: mixes 'NAME STAMP' lines and bare 'STAMP' lines; use one form")
    if bare:
        if len(bare) != len(names):
            raise UserError(f"{path}: {len(bare)} stamps for {len(names)} images; one stamp per image, in name order")
        return dict(zip(names, bare))
    missing = [n for n in names if n not in pairs]
    if missing:
        raise UserError(f"{path}: no stamp for {len(missing)} image(s), e.g. {missing[0]}; add them or narrow pattern")
    return {n: pairs[n] for n in names}


class _FolderStream(Stream):
    def __init__(self, cfg: FolderConfig, files: list[Path], stamps: list[float], size):
        rate = (len(stamps) - 1) / (stamps[-1] - stamps[0]) if len(stamps) > 1 and stamps[-1] > stamps[0] else None
        super().__init__(StreamInfo(cfg.camera, "camera", rate, size[0], size[1], f"folder {cfg.path} ({len(files)} images)"))
        self.cfg = cfg
        self.files = files
        self.stamps = stamps
        self.pacer = Pacer(cfg.speed if cfg.realtime else 0.0, stamp0=stamps[0])
        self.stats = {"frames": 0, "unreadable": 0, "loops": 0}

    def read(self):
        cfg = self.cfg
        span = self.stamps[-1] - self.stamps[0]
        step = span / max(len(self.stamps) - 1, 1) if span > 0 else 1.0 / cfg.rate_hz
        seq = 0
        loop = 0
        while not self.stopped:
            for f, t in zip(self.files, self.stamps):
                stamp = t + loop * (span + step)
                if not self.pacer.wait(stamp, self._stop):
                    return
                img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
                seq += 1
                if img is None or img.dtype != np.uint8:
                    self.stats["unreadable"] += 1
                    yield CameraFrame(cfg.camera, stamp, seq, None, "bgr", meta={"file": f.name, "unreadable": True})
                    continue
                fmt = "gray" if img.ndim == 2 else ("bgra" if img.shape[2] == 4 else "bgr")
                self.stats["frames"] += 1
                yield CameraFrame(cfg.camera, stamp, seq, img, fmt, meta={"file": f.name})
            if not cfg.loop:
                return
            loop += 1
            self.stats["loops"] += 1


class FolderSource(SourceLoader):
    def __init__(self, cfg: FolderConfig, rig=None, where: str = "sources", base_dir: Path | None = None):
        self.cfg = cfg
        self.rig = rig
        self.where = where
        self.base_dir = base_dir or Path.cwd()

    def _path(self, p: str) -> Path:
        q = Path(p).expanduser()
        return q if q.is_absolute() else self.base_dir / q

    def __call__(self) -> SourceRunner:
        cfg = self.cfg
        where = f"{self.where}: folder {cfg.camera}"
        root = self._path(cfg.path)
        if not root.is_dir():
            raise UserError(f"{where}: {root} is not a folder; fix path")
        files = sorted(p for p in root.glob(cfg.pattern) if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
        if not files:
            raise UserError(f"{where}: no images matching {cfg.pattern!r} in {root} (extensions {', '.join(IMAGE_EXTENSIONS)})")
        names = [p.name for p in files]
        mode = cfg.stamp_from
        if mode == "auto":
            if cfg.timestamps:
                mode = "file"
            elif all(stamp_from_name(n) is not None for n in names):
                mode = "name"
            else:
                raise UserError(f"{where}: the file names in {root} carry no times (e.g. {names[0]}) and no timestamps file is "
                                "given; set timestamps: FILE or stamp_from: rate (with rate_hz)")
        if mode == "file":
            if not cfg.timestamps:
                raise UserError(f"{where}: stamp_from is file but no timestamps file is given; set timestamps")
            table = read_timestamps(self._path(cfg.timestamps), names)
            stamps = [table[n] for n in names]
        elif mode == "name":
            stamps = []
            for n in names:
                t = stamp_from_name(n)
                if t is None:
                    raise UserError(f"{where}: file name {n!r} carries no time; rename it, or use a timestamps file")
                stamps.append(t)
        else:
            stamps = [i / cfg.rate_hz for i in range(len(files))]
        order = sorted(range(len(files)), key=lambda i: (stamps[i], names[i]))
        files = [files[i] for i in order]
        stamps = [stamps[i] for i in order]
        first = cv2.imread(str(files[0]), cv2.IMREAD_UNCHANGED)
        if first is None:
            raise UserError(f"{where}: cannot decode {files[0]}; is it an image?")
        h, w = first.shape[:2]
        if self.rig is not None and cfg.check_size:
            m = self.rig.cameras[cfg.camera].model
            if (w, h) != (m.width, m.height):
                raise UserError(f"{where}: images are {w}x{h} but rig camera {cfg.camera!r} is {m.width}x{m.height}; "
                                "resize them or calibrate the rig at this resolution")
        return SourceRunner([_FolderStream(cfg, files, stamps, (w, h))], f"folder:{cfg.camera}")
