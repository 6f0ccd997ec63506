"""Plain values that flow between the robot's stages: dataclasses of numpy arrays, never framework objects.

``Frame``: one camera image with its sensor timestamp and the scores the frame window computed on
arrival. ``Detections``: what the detector found in one frame (after f1: per-class thresholds and
NMS), boxes in the frame's own pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from earlap.errors import UserError


class FrameError(UserError, ValueError):
    """A frame the runtime cannot use (None, wrong type, dtype, shape, format, stamp), from any
    stage that checks one (the source's buffer check, the sharpness score, the detector); the
    message is one line, ``reason`` a short key the counters use (``none``, ``type``, ``dtype``,
    ``shape``, ``format``, ``layout``, ``size``, ``chroma``, ``yuv``, ``stamp``, ``other``).

    A ``UserError`` so a command prints it as one line; a ``ValueError`` for library callers.
    """

    def __init__(self, message: str, reason: str = "other"):
        super().__init__(message)
        self.reason = reason


@dataclass(eq=False)
class Frame:
    """One camera image.

    ``image`` is (H, W, 3) uint8 BGR (OpenCV's order, what cameras and ``sim.render`` give).
    ``stamp`` is the sensor timestamp in seconds, ``seq`` the camera's sequence number;
    ``sharpness`` (variance of the Laplacian) and ``brightness`` (mean luma) are filled by the frame
    window on arrival (NaN when not computed).
    """

    camera: str
    image: np.ndarray
    stamp: float = 0.0
    seq: int = 0
    sharpness: float = float("nan")
    brightness: float = float("nan")

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    @property
    def height(self) -> int:
        return int(self.image.shape[0])


def _empty_boxes() -> np.ndarray:
    return np.zeros((0, 4), np.float32)


@dataclass(eq=False)
class Detections:
    """The detections of one frame.

    ``boxes``: (K, 4) float32 x1 y1 x2 y2 in the source frame's pixels (clipped to the image);
    ``scores``: (K,) float32, obj * cls as upstream YOLOv5; ``classes``: (K,) int32 class ids (index
    into ``names``). Sorted by score, highest first. ``frame`` is the frame they came from (its image
    is the one the colour filter f2 crops).
    """

    camera: str
    stamp: float
    boxes: np.ndarray = field(default_factory=_empty_boxes)
    scores: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.float32))
    classes: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.int32))
    frame: Frame | None = None
    names: tuple[str, ...] = ()

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    @property
    def labels(self) -> list[str]:
        """Class names of the detections (empty strings when ``names`` is unknown)."""
        return [self.names[c] if 0 <= c < len(self.names) else "" for c in self.classes.tolist()]

    def select(self, mask: np.ndarray) -> "Detections":
        """The subset given by a boolean mask or index array (the frame is shared, not copied)."""
        return Detections(
            self.camera, self.stamp, self.boxes[mask], self.scores[mask], self.classes[mask], self.frame, self.names
        )
