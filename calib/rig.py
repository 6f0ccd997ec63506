"""The sensor rig: named cameras and one LiDAR, with their poses in the robot base frame.

Frames follow REP-103: base x forward, y left, z up; camera optical frames z forward, x right,
y down. A transform ``T_target_source`` is a 4x4 float64 matrix mapping points in ``source`` to
``target``: ``p_target = T_target_source @ p_source``.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np

from calib.camera import CameraModel

__all__ = [
    "BASE",
    "Camera",
    "Lidar",
    "Rig",
    "check_rotation",
    "make_transform",
    "invert_transform",
    "quat_xyzw_to_matrix",
    "matrix_to_quat_xyzw",
    "rpy_deg_to_matrix",
    "matrix_to_rpy_deg",
    "transform_points",
    "R_BASE_OPTICAL_FORWARD",
]

#: The name of the robot base frame in :meth:`Rig.transform`.
BASE = "base"
NAME_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")

#: Rotation of an optical frame looking along base +x (z_opt = x_base, x_opt = -y_base, y_opt = -z_base).
R_BASE_OPTICAL_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
R_BASE_OPTICAL_FORWARD.flags.writeable = False

#: Tolerance on max |R^T R - I| (and on |q| - 1) accepted as a rotation; it is then re-orthonormalized.
ROTATION_TOL = 1e-4


# ---- rotations and transforms -------------------------------------------------------------------
def check_rotation(R, tol: float = ROTATION_TOL) -> np.ndarray:
    """Return the nearest exact rotation to ``R``; ValueError if ``R`` is not a rotation within ``tol``."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError(f"rotation must be a finite 3x3 matrix, got shape {R.shape}")
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > tol:
        raise ValueError(f"rotation is not orthonormal (max |R^T R - I| = {err:.3g} > {tol:g})")
    if np.linalg.det(R) < 0:
        raise ValueError("rotation has determinant -1 (a reflection, e.g. a left-handed frame)")
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt


def make_transform(R=None, t=None) -> np.ndarray:
    """4x4 homogeneous transform from a 3x3 rotation and a translation."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert_transform(T) -> np.ndarray:
    """Exact inverse of a rigid 4x4 transform (R^T, -R^T t)."""
    T = np.asarray(T, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def transform_points(T, P) -> np.ndarray:
    """Apply a 4x4 transform to (...,3) points (float64 result)."""
    T = np.asarray(T, dtype=np.float64)
    P = np.asarray(P, dtype=np.float64)
    return P @ T[:3, :3].T + T[:3, 3]


def quat_xyzw_to_matrix(q, tol: float = ROTATION_TOL) -> np.ndarray:
    """Unit quaternion ``[x, y, z, w]`` (ROS order) -> 3x3 rotation; ValueError if not unit within tol."""
    q = np.asarray(q, dtype=np.float64).reshape(-1)
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise ValueError(f"quaternion must be 4 finite numbers [x, y, z, w], got {q.tolist()}")
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > tol:
        raise ValueError(f"quaternion is not unit length (|q| = {n:.6g}); a rotation needs |q| = 1")
    x, y, z, w = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat_xyzw(R) -> np.ndarray:
    """3x3 rotation -> unit quaternion ``[x, y, z, w]`` with ``w >= 0``."""
    R = np.asarray(R, dtype=np.float64)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def rpy_deg_to_matrix(rpy) -> np.ndarray:
    """ROS fixed-axis roll (about x), pitch (about y), yaw (about z), in degrees:
    ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``."""
    r, p, y = (math.radians(float(v)) for v in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def matrix_to_rpy_deg(R) -> np.ndarray:
    """Inverse of :func:`rpy_deg_to_matrix` (pitch in [-90, 90]; roll = 0 at gimbal lock)."""
    R = np.asarray(R, dtype=np.float64)
    sp = -R[2, 0]
    if abs(sp) >= 1.0 - 1e-12:
        pitch = math.copysign(math.pi / 2, sp)
        roll = 0.0
        yaw = math.atan2(-R[0, 1], R[1, 1])
    else:
        pitch = math.asin(sp)
        roll = math.atan2(R[2, 1], R[2, 2])
        yaw = math.atan2(R[1, 0], R[0, 0])
    return np.degrees([roll, pitch, yaw])


def _frozen(T) -> np.ndarray:
    T = np.array(T, dtype=np.float64)
    T.flags.writeable = False
    return T


def _check_pose(T, what: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{what} must be a finite 4x4 matrix")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        raise ValueError(f"{what}: last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    return _frozen(make_transform(check_rotation(T[:3, :3]), T[:3, 3]))


# ---- the rig ------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Camera:
    """One camera of the rig: its lens model and its pose ``T_base_camera`` (optical frame -> base)."""

    name: str
    model: CameraModel
    T_base_camera: np.ndarray
    topic: str = ""  # optional ROS image topic (kept from imports, unused by calib)

    def __post_init__(self):
        object.__setattr__(self, "T_base_camera", _check_pose(self.T_base_camera, f"camera {self.name!r} T_base_camera"))
        object.__setattr__(self, "T_camera_base", _frozen(invert_transform(self.T_base_camera)))

    T_camera_base: np.ndarray = field(init=False, repr=False)

    def project(self, points_in_camera) -> np.ndarray:
        """(N,3) points in this camera's optical frame -> (N,2) pixels (== cv2.projectPoints).

        NaN where a point is behind the camera or not finite (see ``CameraModel.project``).
        """
        return self.model.project(points_in_camera)

    def project_base(self, P_base) -> tuple[np.ndarray, np.ndarray]:
        """(N,3) points in the base frame -> ``(uv (N,2), in_front (N,) bool)``.

        ``uv`` is NaN where ``in_front`` is False (behind the camera or non-finite).
        """
        P_cam = transform_points(self.T_camera_base, P_base)
        return self.model.project(P_cam), self.model.in_front(P_cam)

    @property
    def position(self) -> np.ndarray:
        """Optical centre in the base frame (3,)."""
        return self.T_base_camera[:3, 3].copy()

    @property
    def axis(self) -> np.ndarray:
        """Unit optical axis (camera +z) in the base frame (3,)."""
        return self.T_base_camera[:3, 2].copy()


@dataclass(frozen=True, eq=False)
class Lidar:
    """A spinning LiDAR: ``beams`` rings over ``vfov_deg = (lowest, highest)`` elevation, ``columns``
    firings per revolution, returns up to ``range_m``. The LiDAR frame is REP-103 (x forward, z up)."""

    name: str
    T_base_lidar: np.ndarray
    beams: int
    columns: int
    vfov_deg: tuple[float, float]
    range_m: float
    min_range_m: float = 0.0
    topic: str = ""

    T_lidar_base: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        if int(self.beams) != self.beams or self.beams <= 0:
            raise ValueError(f"LiDAR beams must be a positive integer, got {self.beams}")
        if int(self.columns) != self.columns or self.columns <= 0:
            raise ValueError(f"LiDAR columns must be a positive integer, got {self.columns}")
        lo, hi = (float(v) for v in self.vfov_deg)
        if not (-90.0 <= lo < hi <= 90.0):
            raise ValueError(f"LiDAR vfov_deg must be [lowest, highest] elevation with -90 <= lowest < highest <= 90, got {list(self.vfov_deg)}")
        if not (math.isfinite(self.range_m) and self.range_m > 0):
            raise ValueError(f"LiDAR range_m must be > 0, got {self.range_m}")
        if not (0.0 <= self.min_range_m < self.range_m):
            raise ValueError(f"LiDAR min_range_m must be in [0, range_m), got {self.min_range_m}")
        object.__setattr__(self, "beams", int(self.beams))
        object.__setattr__(self, "columns", int(self.columns))
        object.__setattr__(self, "vfov_deg", (lo, hi))
        object.__setattr__(self, "range_m", float(self.range_m))
        object.__setattr__(self, "min_range_m", float(self.min_range_m))
        object.__setattr__(self, "T_base_lidar", _check_pose(self.T_base_lidar, f"LiDAR {self.name!r} T_base_lidar"))
        object.__setattr__(self, "T_lidar_base", _frozen(invert_transform(self.T_base_lidar)))

    def beam_elevations_deg(self) -> np.ndarray:
        """(beams,) elevation of each ring, uniformly spaced from lowest to highest."""
        lo, hi = self.vfov_deg
        return np.linspace(lo, hi, self.beams) if self.beams > 1 else np.array([(lo + hi) / 2])

    def column_azimuths_deg(self) -> np.ndarray:
        """(columns,) azimuth of each firing in degrees, [0, 360), counter-clockwise from +x."""
        return np.arange(self.columns) * (360.0 / self.columns)


class Rig:
    """Named cameras plus (optionally) one LiDAR. ``rig.cameras`` keeps the file's order."""

    def __init__(self, cameras, lidar: Lidar | None = None, name: str = ""):
        cams = list(cameras.values()) if isinstance(cameras, dict) else list(cameras)
        seen: dict[str, str] = {}
        for c in cams + ([lidar] if lidar is not None else []):
            if not NAME_RE.match(c.name):
                raise ValueError(f"sensor name {c.name!r} must match {NAME_RE.pattern}")
            if c.name == BASE:
                raise ValueError(f"sensor name {BASE!r} is reserved for the base frame")
            if c.name in seen:
                raise ValueError(f"duplicate sensor name {c.name!r}")
            seen[c.name] = c.name
        self.name = name
        self.cameras: dict[str, Camera] = {c.name: c for c in cams}
        self.lidar = lidar

    @property
    def frames(self) -> list[str]:
        """All frame names: "base", the cameras, the LiDAR."""
        return [BASE] + list(self.cameras) + ([self.lidar.name] if self.lidar is not None else [])

    def T_base(self, frame: str) -> np.ndarray:
        """``T_base_frame`` (a copy)."""
        if frame == BASE:
            return np.eye(4)
        if frame in self.cameras:
            return self.cameras[frame].T_base_camera.copy()
        if self.lidar is not None and frame == self.lidar.name:
            return self.lidar.T_base_lidar.copy()
        raise KeyError(f"unknown frame {frame!r}; this rig has: {', '.join(self.frames)}")

    def transform(self, target: str, source: str) -> np.ndarray:
        """4x4 ``T_target_source``: maps points in ``source`` to ``target``."""
        return invert_transform(self.T_base(target)) @ self.T_base(source)

    def camera(self, name: str) -> Camera:
        """The named camera; KeyError listing the rig's cameras if absent."""
        try:
            return self.cameras[name]
        except KeyError:
            raise KeyError(f"no camera {name!r} in rig; cameras: {', '.join(self.cameras) or '(none)'}") from None

    def __repr__(self) -> str:
        lid = self.lidar.name if self.lidar is not None else None
        return f"Rig(name={self.name!r}, cameras={list(self.cameras)}, lidar={lid!r})"
