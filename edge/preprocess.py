"""Camera frame -> network input, with the training/export letterbox geometry and no per-frame allocation.

Two routes, chosen by the bundle's graph entry (``input_format``, ``channels``):

``uint8_nhwc`` (image-input graph; the graph casts, scales and transposes inside)
    the frame is resized straight into its batch slot of the (B, H, W, 3) uint8 input tensor; the
    padding is written once per slot and geometry, not per frame. If the graph wants RGB the
    scaled region is swapped in place (``cv2.cvtColor``); export can fold the channel order into the
    first convolution so the graph takes BGR and this step disappears.
``float32_nchw`` (the upstream-style graph)
    the frame is resized into a per-slot uint8 canvas, then one fused numba kernel does
    BGR->RGB, HWC->CHW and /255 (a 256-entry table, so the values equal ``x.float() / 255``
    exactly) into the slot of the (B, 3, H, W) float32 tensor.

The resize is ``edge.letterbox`` (the one geometry for training, calibration and the robot):
1280x800 D455 frames become 1229x768 centred in 1280x768 with 25/26 grey columns; nothing of the
field of view is cropped. See docs/detector.md for the measured costs of resize vs crop.
"""

from __future__ import annotations

import cv2
import numba
import numpy as np

from edge.letterbox import PAD_VALUE, Letterbox, letterbox, letterbox_geometry, new_canvas
from edge.types import FrameError

INPUT_FORMATS = ("float32_nchw", "uint8_nhwc")
INTERPOLATIONS = {"linear": cv2.INTER_LINEAR}

#: uint8 value -> float32 value / 255, computed in float32 exactly as ``x.float() / 255``
UNIT_LUT = np.arange(256, dtype=np.float32) / np.float32(255.0)


def check_image(image, where: str = "frame") -> np.ndarray:
    """Return ``image`` as a C-contiguous (H, W, 3) uint8 array or raise a one-line :class:`FrameError`."""
    if image is None:
        raise FrameError(f"{where}: image is None (the source delivered no data)")
    if not isinstance(image, np.ndarray):
        raise FrameError(f"{where}: image is a {type(image).__name__}, expected a numpy (H, W, 3) uint8 BGR array")
    if image.dtype != np.uint8:
        raise FrameError(f"{where}: image dtype is {image.dtype}, expected uint8 BGR (H, W, 3)")
    if image.ndim != 3 or image.shape[2] != 3:
        raise FrameError(f"{where}: image shape is {image.shape}, expected (H, W, 3) BGR")
    if image.shape[0] < 1 or image.shape[1] < 1:
        raise FrameError(f"{where}: image is empty, shape {image.shape}")
    if not image.flags.c_contiguous:
        image = np.ascontiguousarray(image)
    return image


@numba.njit(nogil=True, cache=True)
def _hwc_u8_to_chw_f32(src, dst, lut, swap):
    """dst[c, y, x] = lut[src[y, x, c']] with c' = 2 - c when ``swap`` (BGR<->RGB), else c."""
    h, w, _ = src.shape
    for c in range(3):
        sc = 2 - c if swap else c
        for y in range(h):
            for x in range(w):
                dst[c, y, x] = lut[src[y, x, sc]]


def hwc_to_chw_float(src: np.ndarray, dst: np.ndarray | None = None, swap_rb: bool = True, lut: np.ndarray = UNIT_LUT) -> np.ndarray:
    """Fused BGR->RGB (``swap_rb``), HWC->CHW and /255 of a (H, W, 3) uint8 image into (3, H, W) float32."""
    h, w = src.shape[:2]
    if dst is None:
        dst = np.empty((3, h, w), np.float32)
    if dst.shape != (3, h, w) or dst.dtype != np.float32 or not dst.flags.c_contiguous:
        raise ValueError(f"dst must be a C-contiguous float32 (3, {h}, {w}) array, got {dst.dtype} {dst.shape}")
    _hwc_u8_to_chw_f32(src, dst, lut, bool(swap_rb))
    return dst


class Preprocessor:
    """Letterboxes frames into the slots of one preallocated batch tensor (the graph's input).

    ``buffer`` is the tensor handed to the runner: (B, H, W, 3) uint8 or (B, 3, H, W) float32.
    Geometries are cached per source size; each slot remembers the geometry its padding was
    written for, so mixed cameras (different sizes) in one batch stay correct.
    Not thread-safe: one preprocessor per inference thread.
    """

    def __init__(
        self,
        width: int,
        height: int,
        batch: int = 1,
        input_format: str = "float32_nchw",
        channels: str = "rgb",
        pad_value: int = PAD_VALUE,
        interpolation: str = "linear",
    ):
        if input_format not in INPUT_FORMATS:
            raise ValueError(f"input_format must be one of {INPUT_FORMATS}, got {input_format!r}")
        if channels not in ("rgb", "bgr"):
            raise ValueError(f"channels must be 'rgb' or 'bgr', got {channels!r}")
        if interpolation not in INTERPOLATIONS:
            raise ValueError(f"interpolation must be one of {tuple(INTERPOLATIONS)}, got {interpolation!r}")
        if batch < 1 or width < 1 or height < 1:
            raise ValueError(f"batch, width and height must be positive, got {batch}, {width}, {height}")
        self.width, self.height, self.batch = int(width), int(height), int(batch)
        self.input_format = input_format
        self.channels = channels
        self.swap_rb = channels == "rgb"  # frames are BGR
        self.pad_value = int(pad_value)
        self.interpolation = INTERPOLATIONS[interpolation]
        self._geoms: dict[tuple[int, int], Letterbox] = {}
        self._slot_geom: list[Letterbox | None] = [None] * self.batch
        if input_format == "uint8_nhwc":
            self.buffer = np.full((self.batch, self.height, self.width, 3), self.pad_value, np.uint8)
            self._canvases = None
        else:
            self.buffer = np.empty((self.batch, 3, self.height, self.width), np.float32)
            self._canvases = [new_canvas(self.width, self.height, 3, self.pad_value) for _ in range(self.batch)]
            for b in range(self.batch):  # a slot never written still holds valid padding
                _hwc_u8_to_chw_f32(self._canvases[b], self.buffer[b], UNIT_LUT, self.swap_rb)

    def geometry(self, src_w: int, src_h: int) -> Letterbox:
        """The letterbox for a source size (cached; computed once per camera resolution)."""
        key = (int(src_w), int(src_h))
        g = self._geoms.get(key)
        if g is None:
            g = self._geoms[key] = letterbox_geometry(key[0], key[1], self.width, self.height)
        return g

    def put(self, slot: int, image: np.ndarray) -> Letterbox:
        """Write one (H, W, 3) uint8 BGR image (already checked) into batch slot ``slot``."""
        h, w = image.shape[:2]
        g = self.geometry(w, h)
        target = self.buffer[slot] if self._canvases is None else self._canvases[slot]
        if self._slot_geom[slot] != g:
            target[...] = self.pad_value  # new geometry: padding where the old image was
            self._slot_geom[slot] = g
        letterbox(image, self.width, self.height, g, out=target, pad_value=self.pad_value, interpolation=self.interpolation)
        if self._canvases is None:
            if self.swap_rb:
                region = target[g.top : g.top + g.new_h, g.left : g.left + g.new_w]
                cv2.cvtColor(region, cv2.COLOR_BGR2RGB, dst=region)
        else:
            _hwc_u8_to_chw_f32(target, self.buffer[slot], UNIT_LUT, self.swap_rb)
        return g

    def __call__(self, images) -> tuple[np.ndarray, list[Letterbox]]:
        """Letterbox up to ``batch`` images into slots 0..n-1; returns (the whole buffer, geometries)."""
        if len(images) > self.batch:
            raise ValueError(f"{len(images)} images for a batch of {self.batch}")
        geoms = [self.put(i, check_image(im, f"image {i}")) for i, im in enumerate(images)]
        return self.buffer, geoms
