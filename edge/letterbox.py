"""Letterbox geometry: the one mapping between camera pixels and network input pixels.

Training (models/), calibration for INT8 (export/) and the robot's detector (edge/) all use this
module, so a box means the same thing everywhere.

The frame is scaled by one factor so that it fits the network input, centred, and the rest is
padded with grey (114, as upstream YOLOv5 trains). A 1280x800 D455 frame into a 1280x768 input is
scaled by 0.96 to 1229x768 and padded 25/26 columns left/right: the whole field of view is kept
(cropping 32 rows would blind the camera to 4 % of its view; recall comes first) at the cost of
one resize.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

PAD_VALUE = 114


@dataclass(frozen=True)
class Letterbox:
    """How a ``src_w x src_h`` image maps into a ``dst_w x dst_h`` network input."""

    src_w: int
    src_h: int
    dst_w: int
    dst_h: int
    new_w: int  # size of the scaled image inside the input
    new_h: int
    left: int  # padding before the scaled image
    top: int

    @property
    def sx(self) -> float:
        return self.new_w / self.src_w

    @property
    def sy(self) -> float:
        return self.new_h / self.src_h

    @property
    def identity(self) -> bool:
        return self.new_w == self.src_w and self.new_h == self.src_h and self.left == 0 and self.top == 0

    def to_input(self, boxes_xyxy: np.ndarray) -> np.ndarray:
        """Source-pixel boxes (..., 4) x1 y1 x2 y2 to network-input pixels."""
        b = np.asarray(boxes_xyxy, dtype=np.float64).copy()
        b[..., [0, 2]] = b[..., [0, 2]] * self.sx + self.left
        b[..., [1, 3]] = b[..., [1, 3]] * self.sy + self.top
        return b

    def to_source(self, boxes_xyxy: np.ndarray, clip: bool = True) -> np.ndarray:
        """Network-input boxes (..., 4) back to source pixels (clipped to the image by default)."""
        b = np.asarray(boxes_xyxy, dtype=np.float32).copy()
        b[..., [0, 2]] = (b[..., [0, 2]] - self.left) / self.sx
        b[..., [1, 3]] = (b[..., [1, 3]] - self.top) / self.sy
        if clip:  # strided views (a fancy-indexed ``out=`` would clip a temporary copy and drop the result)
            np.clip(b[..., 0::2], 0, self.src_w, out=b[..., 0::2])
            np.clip(b[..., 1::2], 0, self.src_h, out=b[..., 1::2])
        return b


def letterbox_geometry(src_w: int, src_h: int, dst_w: int, dst_h: int, scaleup: bool = True) -> Letterbox:
    """The geometry for one source size; compute it once per camera, not per frame."""
    if min(src_w, src_h, dst_w, dst_h) <= 0:
        raise ValueError(f"letterbox sizes must be positive, got {src_w}x{src_h} -> {dst_w}x{dst_h}")
    r = min(dst_w / src_w, dst_h / src_h)
    if not scaleup:
        r = min(r, 1.0)
    new_w = min(dst_w, max(1, int(round(src_w * r))))
    new_h = min(dst_h, max(1, int(round(src_h * r))))
    return Letterbox(src_w, src_h, dst_w, dst_h, new_w, new_h, (dst_w - new_w) // 2, (dst_h - new_h) // 2)


def letterbox(
    image: np.ndarray,
    dst_w: int,
    dst_h: int,
    geometry: Letterbox | None = None,
    out: np.ndarray | None = None,
    pad_value: int = PAD_VALUE,
    interpolation: int = cv2.INTER_LINEAR,
) -> tuple[np.ndarray, Letterbox]:
    """Letterbox ``image`` (H, W[, C]) into a ``dst_h x dst_w`` array.

    ``out``, if given, is a preallocated (dst_h, dst_w[, C]) array whose padding is already
    ``pad_value`` (as :func:`new_canvas` makes it): only the image region is written, so the hot
    path does one resize and no allocation.
    """
    h, w = image.shape[:2]
    g = geometry or letterbox_geometry(w, h, dst_w, dst_h)
    if (g.src_w, g.src_h, g.dst_w, g.dst_h) != (w, h, dst_w, dst_h):
        raise ValueError(f"letterbox geometry is for {g.src_w}x{g.src_h}->{g.dst_w}x{g.dst_h}, image is {w}x{h}")
    if out is None:
        out = new_canvas(dst_w, dst_h, image.shape[2:] and image.shape[2] or 0, pad_value, image.dtype)
    region = out[g.top : g.top + g.new_h, g.left : g.left + g.new_w]
    if g.new_w == w and g.new_h == h:
        region[...] = image
    else:
        # Resize straight into the canvas (OpenCV writes into the strided view; no temporary).
        res = cv2.resize(image, (g.new_w, g.new_h), dst=region, interpolation=interpolation)
        if not np.shares_memory(res, region):  # OpenCV had to reallocate (unusual strides)
            region[...] = res.reshape(region.shape)
    return out, g


def new_canvas(dst_w: int, dst_h: int, channels: int = 3, pad_value: int = PAD_VALUE, dtype=np.uint8) -> np.ndarray:
    shape = (dst_h, dst_w, channels) if channels else (dst_h, dst_w)
    return np.full(shape, pad_value, dtype=dtype)
