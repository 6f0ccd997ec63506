"""The value an accepted detection becomes: what f3 (reconciler) and f4 (comms filter) consume.

An :class:`Observation` is one detection that passed f1 (per-class threshold) and f2 (colour
filter), enriched with everything needed downstream: where the camera was (``T_world_base`` from
the pose history at the frame's stamp, ``T_base_camera`` from the rig), the bearing of the box
centre as a unit ray in the camera, base and world frames, the LiDAR range of the box (NaN =
no range: no points in the box), the size score, and the frame's image (a *reference*: f4 copies
the crop it keeps at once, because frame buffers are recycled by the window ring).

Conventions (docs/interfaces.md): REP-103 frames, transforms ``T_target_source``; boxes are xyxy in
continuous source pixels (the image spans [0, W] x [0, H]); ``ray_*`` are
unit vectors from the camera's optical centre; ``range_m`` is the Euclidean distance from the
optical centre to the object along that ray (if a range source gives z-depth instead, convert
with :func:`depth_to_range`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from edge.artifacts import artifact

__all__ = ["Observation", "make_observation", "box_center", "depth_to_range", "size_range_guess"]


@dataclass(frozen=True, eq=False)
class Observation:
    camera: str
    stamp: float  # sensor timestamp of the frame, s
    label: int  # class index (edge.artifacts)
    confidence: float  # c: the detector's score (obj * cls)
    g_col: float  # f2 colour score in [0, 1]
    g_size: float  # size score in [0, 1] (edge.size; a neutral value when there is no range)
    range_m: float  # LiDAR range along the ray from the optical centre; NaN = none
    range_spread_m: float  # spread of the in-box LiDAR points used (NaN = none)
    range_points: int  # in-box LiDAR points used for the range (0 = none)
    box: np.ndarray  # (4,) float32 xyxy in source pixels
    ray_camera: np.ndarray  # (3,) unit bearing of the box centre, camera optical frame
    ray_base: np.ndarray  # (3,) the same ray in the base frame
    ray_world: np.ndarray  # (3,) the same ray in the world frame
    T_world_base: np.ndarray  # (4,4) robot pose at ``stamp``
    T_base_camera: np.ndarray  # (4,4) camera extrinsics
    image: np.ndarray | None = None  # the frame (H,W,3) uint8 BGR, a reference (not a copy)
    seq: int = -1  # frame sequence number
    sharpness: float = float("nan")  # frame sharpness (variance of the Laplacian)
    brightness: float = float("nan")  # frame mean luma, 0..255
    size_range_m: float = float("nan")  # rough range from the box size and class size (NaN = none)
    extra: dict = field(default_factory=dict)  # ground-truth ids in simulation, debugging
    crop: Any = None  # edge.comms.PreparedCrop: the crop cut on the detector computer (no image then)

    @property
    def g_D(self) -> float:
        """The paper's detection scorability c * g_col * g_size (f6, used by f4 on the robot)."""
        return float(self.confidence * self.g_col * self.g_size)

    @property
    def has_range(self) -> bool:
        return math.isfinite(self.range_m) and self.range_m > 0

    @property
    def T_world_camera(self) -> np.ndarray:
        return self.T_world_base @ self.T_base_camera

    @property
    def origin_world(self) -> np.ndarray:
        """The camera's optical centre in the world frame (where the ray starts)."""
        return (self.T_world_base @ self.T_base_camera)[:3, 3]

    @property
    def label_name(self) -> str:
        return artifact(int(self.label)).name


def box_center(box) -> np.ndarray:
    b = np.asarray(box, dtype=np.float64).reshape(4)
    return np.array([(b[0] + b[2]) / 2.0, (b[1] + b[3]) / 2.0])


def depth_to_range(depth_z: float, ray_camera) -> float:
    """z-depth (camera optical frame) -> Euclidean range along the unit ray ``ray_camera``."""
    rz = float(np.asarray(ray_camera)[2])
    return float(depth_z) / rz if rz > 1e-9 else float("nan")


def size_range_guess(label: int, box, fx: float, fy: float) -> float:
    """A rough range from the box size: ``f * s / sqrt(w * h)`` where ``s`` is the geometric mean
    of the class's three extents. Only an initial guess for bearing-only objects (f3); NaN for an
    empty box."""
    b = np.asarray(box, dtype=np.float64).reshape(4)
    w, h = b[2] - b[0], b[3] - b[1]
    if not (w > 0 and h > 0):
        return float("nan")
    s = float(np.prod(artifact(int(label)).size_array) ** (1.0 / 3.0))
    return float(math.sqrt(fx * fy) * s / math.sqrt(w * h))


def make_observation(
    *,
    camera: str,
    stamp: float,
    label: int,
    confidence: float,
    box,
    camera_model,
    T_base_camera,
    T_world_base,
    g_col: float = 1.0,
    g_size: float = 1.0,
    range_m: float = float("nan"),
    range_spread_m: float = float("nan"),
    range_points: int = 0,
    image=None,
    seq: int = -1,
    sharpness: float = float("nan"),
    brightness: float = float("nan"),
    extra: dict | None = None,
) -> Observation:
    """Build an :class:`Observation`: the bearing from ``camera_model.unproject`` of the box
    centre (so lens distortion is handled by the calib model), rotated into base and world."""
    box = np.asarray(box, dtype=np.float32).reshape(4)
    # Boxes are continuous (the image spans [0, W] x [0, H], pixel j covers [j, j+1)); calib's
    # models put pixel centres at integers, hence the half-pixel shift.
    ray_c = np.asarray(camera_model.unproject(box_center(box)[None, :] - 0.5), dtype=np.float64).reshape(3)
    ray_c = ray_c / np.linalg.norm(ray_c)
    T_bc = np.asarray(T_base_camera, dtype=np.float64)
    T_wb = np.asarray(T_world_base, dtype=np.float64)
    ray_b = T_bc[:3, :3] @ ray_c
    ray_w = T_wb[:3, :3] @ ray_b
    K = np.asarray(camera_model.K, dtype=np.float64)
    return Observation(
        camera=camera,
        stamp=float(stamp),
        label=int(label),
        confidence=float(confidence),
        g_col=float(g_col),
        g_size=float(g_size),
        range_m=float(range_m),
        range_spread_m=float(range_spread_m),
        range_points=int(range_points),
        box=box,
        ray_camera=ray_c,
        ray_base=ray_b,
        ray_world=ray_w,
        T_world_base=T_wb,
        T_base_camera=T_bc,
        image=image,
        seq=int(seq),
        sharpness=float(sharpness),
        brightness=float(brightness),
        size_range_m=size_range_guess(label, box, K[0, 0], K[1, 1]),
        extra=dict(extra or {}),
    )
