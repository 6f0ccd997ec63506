"""f2, the colour filter: drop detections whose box does not contain the class's colours.

The paper: the image segment inside the box is converted to HSV, a mask ``M_l`` tailored to the
class is applied, the pixels inside the mask are counted as a fraction ``p`` of the box, and the
colour score is ``g_col = min(beta_l * p, 1)``; a detection is kept when ``c * g_col >= t_l`` (the
same per-class threshold as f1).

Details of this implementation:

* **Mask** ``M_l``: a union of inclusive HSV ranges ``(lo, hi)`` on OpenCV's 8-bit scale (H in
  0..179, S and V in 0..255), defaults from :mod:`edge.artifacts`. A range whose hue ``lo`` is
  larger than its hue ``hi`` wraps around red: it means ``H >= lo or H <= hi``.
* **Box shrink**: the outer ``shrink`` fraction of the box's width and height is removed on every
  side before counting (default 0.1, the central 80 % x 80 % remains), because detector boxes
  include background at their corners and edges. The pixels counted are those whose centres lie
  inside the shrunk box, clipped to the image; a box that shrinks to nothing keeps the pixel
  under its centre.
* **Large boxes**: a crop with more than ``max_pixels`` pixels is subsampled with an integer
  stride in both directions (a fraction is a mean: a regular subsample estimates it well).
* **Gray images** (a mono camera) carry no colour: ``p`` is NaN and ``g_col`` is 1, counted in
  ``stats["gray"]`` (the filter cannot judge; recall first).
* **Bad boxes** (non-finite, or entirely outside the image): ``p = 0``, ``g_col = 0`` (rejected),
  counted in ``stats["bad_box"]``; never raised.

Vectorized with OpenCV: ``cv2.cvtColor`` on the crop, ``cv2.inRange`` per range, ``cv2.bitwise_or``
for unions, ``cv2.countNonZero``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from edge.artifacts import ARTIFACTS, BY_NAME, NAMES

__all__ = ["ClassColor", "ColorFilterConfig", "ColorFilter", "ColorResult", "shrunk_pixel_box"]

HSVTriple = tuple[int, int, int]


class ClassColor(BaseModel):
    """One class's mask and multiplier."""

    model_config = ConfigDict(extra="forbid")
    hsv_ranges: list[tuple[HSVTriple, HSVTriple]] = Field(
        description="inclusive (lo, hi) HSV triples, OpenCV 8-bit scale; hue lo > hi wraps around 0"
    )
    beta: float = Field(gt=0, description="beta_l: g_col = min(beta_l * p, 1); the paper has beta_l > 1")

    @field_validator("hsv_ranges")
    @classmethod
    def _check_ranges(cls, v):
        if not v:
            raise ValueError("at least one (lo, hi) HSV range is needed")
        for lo, hi in v:
            for name, a, b, top in (("H", lo[0], hi[0], 179), ("S", lo[1], hi[1], 255), ("V", lo[2], hi[2], 255)):
                if not (0 <= a <= top and 0 <= b <= top):
                    raise ValueError(f"{name} bounds {a}, {b} outside 0..{top}")
                if name != "H" and a > b:
                    raise ValueError(f"{name} lo {a} > hi {b} (only hue may wrap)")
        return v


def _default_classes() -> dict[str, ClassColor]:
    return {
        a.name: ClassColor(hsv_ranges=[(tuple(lo), tuple(hi)) for lo, hi in a.hsv_ranges], beta=a.beta)
        for a in ARTIFACTS
    }


class ColorFilterConfig(BaseModel):
    """f2 parameters. ``classes`` may name only some classes: the others keep their defaults."""

    model_config = ConfigDict(extra="forbid")
    enabled: bool = Field(True, description="false: g_col = 1 for every detection (f2 off)")
    shrink: float = Field(0.1, ge=0.0, lt=0.5, description="fraction of box width/height removed per side")
    max_pixels: int = Field(65536, ge=64, description="crops larger than this are subsampled by a stride")
    classes: dict[str, ClassColor] = Field(default_factory=_default_classes)

    @model_validator(mode="after")
    def _merge_defaults(self):
        unknown = [k for k in self.classes if k not in BY_NAME]
        if unknown:
            raise ValueError(f"unknown class {unknown[0]!r} in classes; known: {', '.join(NAMES)}")
        merged = _default_classes()
        merged.update(self.classes)
        object.__setattr__(self, "classes", merged)
        return self


@dataclass(frozen=True)
class ColorResult:
    keep: np.ndarray  # (K,) bool: c * g_col >= t_l
    g_col: np.ndarray  # (K,) float32
    p: np.ndarray  # (K,) float32 fraction of (shrunk) box pixels inside the mask; NaN for gray


def shrunk_pixel_box(box, shrink: float, width: int, height: int) -> tuple[int, int, int, int] | None:
    """Integer pixel bounds ``(x0, y0, x1, y1)`` (end exclusive) of the pixels whose centres lie in
    the box shrunk by ``shrink`` per side, clipped to the image; None if nothing remains in it."""
    x1, y1, x2, y2 = (float(v) for v in box)
    if not all(math.isfinite(v) for v in (x1, y1, x2, y2)) or x2 <= x1 or y2 <= y1:
        return None
    w, h = x2 - x1, y2 - y1
    a, b = x1 + shrink * w, x2 - shrink * w
    c, d = y1 + shrink * h, y2 - shrink * h
    # pixel j has its centre at j + 0.5: inside [a, b) when ceil(a - .5) <= j < ceil(b - .5)
    j0, j1 = math.ceil(a - 0.5), math.ceil(b - 0.5)
    i0, i1 = math.ceil(c - 0.5), math.ceil(d - 0.5)
    if j1 <= j0:
        j0 = math.floor((x1 + x2) / 2)
        j1 = j0 + 1
    if i1 <= i0:
        i0 = math.floor((y1 + y2) / 2)
        i1 = i0 + 1
    j0, j1 = max(j0, 0), min(j1, width)
    i0, i1 = max(i0, 0), min(i1, height)
    if j1 <= j0 or i1 <= i0:
        return None
    return j0, i0, j1, i1


class ColorFilter:
    """f2 with compiled masks. Stateless apart from the ``stats`` counters."""

    def __init__(self, config: ColorFilterConfig | None = None):
        self.config = config or ColorFilterConfig()
        self._ranges: list[list[tuple[np.ndarray, np.ndarray]]] = []
        self._beta = np.zeros(len(ARTIFACTS), np.float64)
        for a in ARTIFACTS:
            cc = self.config.classes[a.name]
            rs = []
            for lo, hi in cc.hsv_ranges:
                if lo[0] <= hi[0]:
                    rs.append((np.array(lo, np.uint8), np.array(hi, np.uint8)))
                else:  # hue wraps: [lo_h, 179] and [0, hi_h]
                    rs.append((np.array(lo, np.uint8), np.array((179, hi[1], hi[2]), np.uint8)))
                    rs.append((np.array((0, lo[1], lo[2]), np.uint8), np.array(hi, np.uint8)))
            self._ranges.append(rs)
            self._beta[a.index] = cc.beta
        self.stats = {"boxes": 0, "gray": 0, "bad_box": 0, "bad_label": 0, "kept": 0, "dropped": 0}

    # ----------------------------------------------------------------------------------------
    def fraction(self, image: np.ndarray, box, label: int) -> float:
        """``p``: the fraction of the shrunk box's pixels inside class ``label``'s mask."""
        self.stats["boxes"] += 1
        if not (0 <= int(label) < len(self._ranges)):
            self.stats["bad_label"] += 1
            return 0.0
        if image.ndim == 2 or image.shape[2] == 1:
            self.stats["gray"] += 1
            return float("nan")
        H, W = image.shape[:2]
        pb = shrunk_pixel_box(box, self.config.shrink, W, H)
        if pb is None:
            self.stats["bad_box"] += 1
            return 0.0
        j0, i0, j1, i1 = pb
        crop = image[i0:i1, j0:j1]
        n = crop.shape[0] * crop.shape[1]
        if n > self.config.max_pixels:
            s = math.ceil(math.sqrt(n / self.config.max_pixels))
            crop = np.ascontiguousarray(crop[::s, ::s])
            n = crop.shape[0] * crop.shape[1]
        hsv = cv2.cvtColor(crop, cv2.COLOR_BGR2HSV)
        ranges = self._ranges[int(label)]
        mask = cv2.inRange(hsv, ranges[0][0], ranges[0][1])
        for lo, hi in ranges[1:]:
            cv2.bitwise_or(mask, cv2.inRange(hsv, lo, hi), dst=mask)
        return cv2.countNonZero(mask) / n

    def score(self, image: np.ndarray, box, label: int) -> float:
        """``g_col = min(beta_l * p, 1)`` (1 when f2 is disabled or the image is gray)."""
        if not self.config.enabled:
            return 1.0
        p = self.fraction(image, box, label)
        if math.isnan(p):
            return 1.0
        if not (0 <= int(label) < len(self._beta)):
            return 0.0
        return min(float(self._beta[int(label)]) * p, 1.0)

    def apply(self, image: np.ndarray, boxes, scores, classes, thresholds) -> ColorResult:
        """Score every box of one frame and keep those with ``c * g_col >= t_l``.

        ``boxes`` (K,4) xyxy source px, ``scores`` (K,) detector confidences c, ``classes`` (K,)
        class indices, ``thresholds`` (nc,) the per-class t_l (the bundle's f1 thresholds).
        """
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        scores = np.asarray(scores, dtype=np.float64).reshape(-1)
        classes = np.asarray(classes).reshape(-1).astype(np.int64)
        t = np.asarray(thresholds, dtype=np.float64).reshape(-1)
        K = len(boxes)
        p = np.full(K, np.nan, np.float32)
        g = np.ones(K, np.float32)
        if self.config.enabled:
            for k in range(K):  # K boxes per frame (a handful); the per-pixel work is in OpenCV
                pk = self.fraction(image, boxes[k], int(classes[k]))
                p[k] = pk
                if not math.isnan(pk):
                    lab = int(classes[k])
                    g[k] = min(float(self._beta[lab]) * pk, 1.0) if 0 <= lab < len(self._beta) else 0.0
        valid = (classes >= 0) & (classes < len(t))
        tl = np.where(valid, t[np.clip(classes, 0, max(len(t) - 1, 0))] if len(t) else np.inf, np.inf)
        keep = (scores * g >= tl) & valid
        kept = int(keep.sum())
        self.stats["kept"] += kept
        self.stats["dropped"] += K - kept
        return ColorResult(keep=keep, g_col=g, p=p)
