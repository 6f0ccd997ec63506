"""Training augmentation: HSV gain, horizontal flip, random scale/translate, mosaic, native-scale crop.

Every function takes the image (H, W, 3) uint8 BGR with its labels as ``cls`` (n,) and ``boxes``
(n, 4) x1 y1 x2 y2 in pixels, and a ``numpy.random.Generator`` (so a sample's augmentation is a
pure function of its seed). Pixel work is OpenCV (LUTs, warpAffine); labels are vectorized numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from edge.letterbox import PAD_VALUE


@dataclass(frozen=True)
class AugmentConfig:
    """Augmentation strengths (upstream's hyp names; 0 turns one off)."""

    hsv_h: float = 0.015  # hue gain, fraction of the hue circle
    hsv_s: float = 0.7  # saturation gain
    hsv_v: float = 0.4  # value gain
    degrees: float = 0.0  # rotation, +/- degrees
    translate: float = 0.1  # translation, +/- fraction of the image size
    scale: float = 0.5  # scale gain: factor in [1 - scale, 1 + scale]
    fliplr: float = 0.5  # probability of a horizontal flip
    mosaic: float = 0.0  # probability of a 4-image mosaic (at native scale)
    crop_object: float = 0.5  # with --crop: probability that the window is placed on a random object
    crop_negative: float = 0.0  # with --crop: of the other windows, the fraction placed on a distractor (hard negatives)
    min_visible: float = 0.25  # a box cut by a crop or warp is kept if this fraction of it remains

    def __post_init__(self):
        for name in ("hsv_h", "hsv_s", "hsv_v", "translate", "fliplr", "mosaic", "crop_object", "crop_negative",
                     "min_visible"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"augmentation '{name}' must be in [0, 1], got {v}")
        if not 0.0 <= self.scale < 1.0:
            raise ValueError(f"augmentation 'scale' must be in [0, 1), got {self.scale}")
        if not 0.0 <= self.degrees <= 180.0:
            raise ValueError(f"augmentation 'degrees' must be in [0, 180], got {self.degrees}")


def box_candidates(before: np.ndarray, after: np.ndarray, area_scale: float = 1.0, wh_thr: float = 2.0,
                   ar_thr: float = 100.0, min_visible: float = 0.25) -> np.ndarray:
    """Which transformed boxes to keep: at least ``wh_thr`` px wide and high, aspect below
    ``ar_thr``, and at least ``min_visible`` of the expected area (``before`` area times
    ``area_scale``) still inside the image."""
    w0, h0 = before[:, 2] - before[:, 0], before[:, 3] - before[:, 1]
    w1, h1 = after[:, 2] - after[:, 0], after[:, 3] - after[:, 1]
    ar = np.maximum(w1 / (h1 + 1e-16), h1 / (w1 + 1e-16))
    return (w1 > wh_thr) & (h1 > wh_thr) & (w1 * h1 / (w0 * h0 * area_scale + 1e-16) > min_visible) & (ar < ar_thr)


def clip_boxes(boxes: np.ndarray, w: int, h: int) -> np.ndarray:
    b = boxes.copy()
    b[:, [0, 2]] = np.clip(b[:, [0, 2]], 0, w)  # (``out=`` into a fancy-indexed view would write a copy)
    b[:, [1, 3]] = np.clip(b[:, [1, 3]], 0, h)
    return b


def hsv_gain(img: np.ndarray, rng: np.random.Generator, h: float, s: float, v: float) -> None:
    """Random hue/saturation/value gains, in place (three LUTs on the HSV image)."""
    if h == 0 and s == 0 and v == 0:
        return
    r = rng.uniform(-1, 1, 3) * (h, s, v) + 1
    hue, sat, val = cv2.split(cv2.cvtColor(img, cv2.COLOR_BGR2HSV))
    x = np.arange(256, dtype=np.float64)
    lut_h = np.mod(x * r[0], 180).astype(np.uint8)
    lut_s = np.clip(x * r[1], 0, 255).astype(np.uint8)
    lut_v = np.clip(x * r[2], 0, 255).astype(np.uint8)
    hsv = cv2.merge((cv2.LUT(hue, lut_h), cv2.LUT(sat, lut_s), cv2.LUT(val, lut_v)))
    cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR, dst=img)


def hflip(img: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mirror left-right: x -> W - x."""
    w = img.shape[1]
    out = cv2.flip(img, 1)
    b = boxes.copy()
    b[:, 0], b[:, 2] = w - boxes[:, 2], w - boxes[:, 0]
    return out, b


def affine_matrix(w: int, h: int, rng: np.random.Generator, degrees: float, scale: float,
                  translate: float) -> tuple[np.ndarray, float]:
    """A 2x3 matrix: rotate and scale about the image centre, then translate; and its scale factor."""
    a = rng.uniform(-degrees, degrees) if degrees else 0.0
    s = rng.uniform(1 - scale, 1 + scale) if scale else 1.0
    m = cv2.getRotationMatrix2D((w / 2, h / 2), a, s)
    if translate:
        m[0, 2] += rng.uniform(-translate, translate) * w
        m[1, 2] += rng.uniform(-translate, translate) * h
    return m, s


def transform_boxes(boxes: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Boxes through a 2x3 affine map: the axis-aligned box around the four moved corners."""
    n = len(boxes)
    if n == 0:
        return boxes.copy()
    corners = np.empty((n, 4, 3), np.float64)
    corners[:, :, 0] = boxes[:, [0, 2, 2, 0]]
    corners[:, :, 1] = boxes[:, [1, 1, 3, 3]]
    corners[:, :, 2] = 1.0
    xy = corners @ m.T  # (n, 4, 2)
    return np.concatenate([xy.min(1), xy.max(1)], 1).astype(boxes.dtype)


def random_affine(img, cls, boxes, rng: np.random.Generator, cfg: AugmentConfig):
    """Random scale/translate (and rotation if ``cfg.degrees``) with grey borders; boxes follow."""
    if not (cfg.degrees or cfg.scale or cfg.translate):
        return img, cls, boxes
    h, w = img.shape[:2]
    m, s = affine_matrix(w, h, rng, cfg.degrees, cfg.scale, cfg.translate)
    out = cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderValue=(PAD_VALUE,) * 3)
    if len(boxes) == 0:
        return out, cls, boxes
    nb = clip_boxes(transform_boxes(boxes, m), w, h)
    keep = box_candidates(boxes, nb, s * s, min_visible=cfg.min_visible)
    return out, cls[keep], nb[keep]


def random_crop(img, cls, boxes, size: tuple[int, int], rng: np.random.Generator, object_p: float = 0.5,
                min_visible: float = 0.25, negative_p: float = 0.0):
    """A ``size`` (W, H) window at native scale; with probability ``object_p`` it contains the
    centre of a random labelled object (most windows would otherwise hold only background).

    Rows with ``cls < 0`` are hard negatives (distractors, not labels): of the windows not put on
    an object, the fraction ``negative_p`` contains the centre of a random one. They are moved
    and cut like the labels and returned with them; the caller drops them."""
    cw, ch = size
    h, w = img.shape[:2]
    if (cw, ch) == (w, h):
        return img, cls, boxes
    if cw > w or ch > h:
        raise ValueError(f"crop {cw}x{ch} larger than the image {w}x{h}")
    pos = np.flatnonzero(cls >= 0)
    neg = np.flatnonzero(cls < 0)
    target = None
    if len(pos) and rng.random() < object_p:
        target = boxes[pos[rng.integers(len(pos))]]
    elif negative_p > 0 and len(neg) and rng.random() < negative_p:
        target = boxes[neg[rng.integers(len(neg))]]
    if target is not None:
        cx, cy = (target[0] + target[2]) / 2, (target[1] + target[3]) / 2
        x_lo, x_hi = max(0, math.ceil(cx - cw)), min(w - cw, math.floor(cx))
        y_lo, y_hi = max(0, math.ceil(cy - ch)), min(h - ch, math.floor(cy))
        x0 = int(rng.integers(x_lo, x_hi + 1)) if x_hi >= x_lo else int(rng.integers(0, w - cw + 1))
        y0 = int(rng.integers(y_lo, y_hi + 1)) if y_hi >= y_lo else int(rng.integers(0, h - ch + 1))
    else:
        x0 = int(rng.integers(0, w - cw + 1))
        y0 = int(rng.integers(0, h - ch + 1))
    out = np.ascontiguousarray(img[y0 : y0 + ch, x0 : x0 + cw])
    if len(boxes) == 0:
        return out, cls, boxes
    nb = boxes - np.asarray([x0, y0, x0, y0], boxes.dtype)
    nb = clip_boxes(nb, cw, ch)
    keep = box_candidates(boxes, nb, 1.0, min_visible=min_visible)
    return out, cls[keep], nb[keep]


def mosaic4(parts, size: tuple[int, int], rng: np.random.Generator, min_visible: float = 0.25):
    """Four letterboxed images around a random centre, at native scale, cut to ``size`` (W, H).

    ``parts`` is four ``(image, cls, boxes)``; image ``k`` fills the quadrant k (top-left,
    top-right, bottom-left, bottom-right) of a 2W x 2H canvas around the centre, each touching
    the centre with its inner corner; the output is the W x H window in the canvas's middle.
    """
    w, h = size
    xc = int(rng.uniform(w * 0.5, w * 1.5))
    yc = int(rng.uniform(h * 0.5, h * 1.5))
    canvas = np.full((2 * h, 2 * w, 3), PAD_VALUE, np.uint8)
    all_cls, all_boxes = [], []
    for k, (im, c, b) in enumerate(parts):
        ih, iw = im.shape[:2]
        if k == 0:  # top-left: image's bottom-right corner at the centre
            x1, y1, x2, y2 = max(xc - iw, 0), max(yc - ih, 0), xc, yc
            sx, sy = iw - (x2 - x1), ih - (y2 - y1)
        elif k == 1:  # top-right
            x1, y1, x2, y2 = xc, max(yc - ih, 0), min(xc + iw, 2 * w), yc
            sx, sy = 0, ih - (y2 - y1)
        elif k == 2:  # bottom-left
            x1, y1, x2, y2 = max(xc - iw, 0), yc, xc, min(yc + ih, 2 * h)
            sx, sy = iw - (x2 - x1), 0
        else:  # bottom-right
            x1, y1, x2, y2 = xc, yc, min(xc + iw, 2 * w), min(yc + ih, 2 * h)
            sx, sy = 0, 0
        canvas[y1:y2, x1:x2] = im[sy : sy + (y2 - y1), sx : sx + (x2 - x1)]
        if len(b):
            all_cls.append(c)
            all_boxes.append(b + np.asarray([x1 - sx, y1 - sy, x1 - sx, y1 - sy], b.dtype))
    ox, oy = w // 2, h // 2
    out = np.ascontiguousarray(canvas[oy : oy + h, ox : ox + w])
    if not all_boxes:
        return out, np.zeros(0, np.int64), np.zeros((0, 4), np.float32)
    cls = np.concatenate(all_cls)
    boxes = np.concatenate(all_boxes) - np.asarray([ox, oy, ox, oy], np.float32)
    nb = clip_boxes(boxes, w, h)
    keep = box_candidates(boxes, nb, 1.0, min_visible=min_visible)
    return out, cls[keep], nb[keep].astype(np.float32)
