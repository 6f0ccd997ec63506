"""Time-indexed robot pose history from odometry: bounded memory, interpolated lookups by timestamp.

Odometry arrives as ``(stamp, T_world_base)`` (a 4x4 rigid transform, REP-105: the robot's base
frame in the world/odometry frame) or as a position plus a unit quaternion ``(x, y, z, w)`` (the ROS
order). Cameras and the LiDAR look poses up by *their* sensor timestamps:

* between two stored poses: the translation is interpolated linearly and the rotation by
  spherical linear interpolation (slerp, shortest arc);
* up to ``max_extrapolation_s`` after the newest (or before the oldest) pose: that end pose is
  held (odometry runs at 50-200 Hz; a camera stamp may be newer by one odometry period);
* further out, or across a gap between consecutive poses longer than ``max_gap_s`` (an odometry
  dropout): ``None`` — the caller counts and skips the detection, it does not guess.

Memory is bounded: at most ``capacity`` poses are kept (the oldest are dropped). Poses may arrive
slightly out of order (two odometry sources, a bag): a pose older than the newest is inserted in
order if it is still inside the kept window, else it is rejected and counted. A pose with the
same stamp as a stored one replaces it. Non-finite values and non-rotation matrices are rejected
and counted (``rejected``), never raised: this is fed from a hot loop.

Thread safety: one lock; an odometry thread may ``add`` while the scheduler calls ``lookup``.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from edge.liveness import FedByStream
from calib.rig import make_transform, matrix_to_quat_xyzw, quat_xyzw_to_matrix

__all__ = [
    "PoseHistory",
    "PoseHistoryConfig",
    "matrix_from_quat",
    "slerp",
    "relative_motion",
]


# --------------------------------------------------------------------------------------------
# Rotation helpers (quaternions are (x, y, z, w), unit, as in ROS geometry_msgs/Quaternion)
# --------------------------------------------------------------------------------------------
def matrix_from_quat(q) -> np.ndarray:
    """Quaternion (x, y, z, w) -> 3x3 rotation (float64), normalized first: odometry's quaternions
    drift off unit length. One that cannot be normalized (zero, non-finite) gives NaN, which the
    sources count as a bad pose. The conversion is calib's (:func:`calib.rig.quat_xyzw_to_matrix`)."""
    q = np.asarray(q, dtype=np.float64).reshape(4)
    n = float(np.linalg.norm(q))
    if not (math.isfinite(n) and n > 0):
        return np.full((3, 3), np.nan)
    return quat_xyzw_to_matrix(q / n)


def slerp(q0, q1, u: float) -> np.ndarray:
    """Spherical linear interpolation between unit quaternions, shortest arc, ``u`` in [0, 1]."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    d = float(np.dot(q0, q1))
    if d < 0.0:  # q and -q are the same rotation: take the short way round
        q1, d = -q1, -d
    if d > 0.9995:  # nearly parallel: lerp + normalize is exact to rounding
        q = q0 + u * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = math.acos(min(d, 1.0))
    s = math.sin(theta)
    return (math.sin((1 - u) * theta) / s) * q0 + (math.sin(u * theta) / s) * q1


def relative_motion(T_a, T_b) -> tuple[float, float]:
    """(translation distance in m, rotation angle in rad) between two poses of the same frame.

    The angle is the geodesic angle of ``R_a^T R_b`` (any axis: yaw for a wheeled robot, but a
    legged robot's pitch/roll sway counts too).
    """
    T_a = np.asarray(T_a, dtype=np.float64)
    T_b = np.asarray(T_b, dtype=np.float64)
    dist = float(np.linalg.norm(T_b[:3, 3] - T_a[:3, 3]))
    R = T_a[:3, :3].T @ T_b[:3, :3]
    c = (np.trace(R) - 1.0) / 2.0
    return dist, float(math.acos(max(-1.0, min(1.0, c))))


def _is_rotation(R, tol=1e-3) -> bool:
    return bool(
        np.all(np.isfinite(R)) and np.allclose(R.T @ R, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1) < tol
    )


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PoseHistoryConfig:
    capacity: int = 4096  # poses kept; 4096 at 100 Hz is ~40 s of odometry
    max_gap_s: float = 0.5  # refuse to interpolate across a longer odometry gap
    max_extrapolation_s: float = 0.1  # hold the end pose this far beyond either end


class PoseHistory(FedByStream):
    """A bounded, sorted, thread-safe history of ``T_world_base`` by timestamp (see module doc)."""

    def __init__(self, capacity: int = 4096, max_gap_s: float = 0.5, max_extrapolation_s: float = 0.1, *,
                 stall_s: float = 1.0, clock=time.monotonic):
        if int(capacity) < 2:
            raise ValueError("PoseHistory capacity must be >= 2")
        if not (max_gap_s > 0 and max_extrapolation_s >= 0):
            raise ValueError("PoseHistory max_gap_s must be > 0 and max_extrapolation_s >= 0")
        self.capacity = int(capacity)
        self.max_gap_s = float(max_gap_s)
        self.max_extrapolation_s = float(max_extrapolation_s)
        # Double-length buffers: entries live in [start, end); when end hits the top, the live
        # window is moved down once (amortized O(1) per add) -- memory never grows.
        n = 2 * self.capacity
        self._t = np.zeros(n, np.float64)
        self._p = np.zeros((n, 3), np.float64)
        self._q = np.zeros((n, 4), np.float64)
        self._start = 0
        self._end = 0
        self._lock = threading.Condition()
        # the odometry stream, as the intake reports it (for wait_for; edge.liveness)
        self._init_stream_state(self._lock, stall_s, clock)
        self.rejected = {"non_finite": 0, "not_rotation": 0, "too_old": 0}
        self.misses = {"before": 0, "after": 0, "gap": 0, "empty": 0}

    @classmethod
    def from_config(cls, cfg: PoseHistoryConfig) -> "PoseHistory":
        return cls(cfg.capacity, cfg.max_gap_s, cfg.max_extrapolation_s)

    def __len__(self) -> int:
        return self._end - self._start

    @property
    def newest_stamp(self) -> float | None:
        with self._lock:
            return float(self._t[self._end - 1]) if self._end > self._start else None

    @property
    def oldest_stamp(self) -> float | None:
        with self._lock:
            return float(self._t[self._start]) if self._end > self._start else None

    # ---------------------------------------------------------------------------------- add
    def add(self, stamp: float, T_world_base=None, *, position=None, quaternion=None) -> bool:
        """Store one pose; returns False (and counts why) when it is rejected.

        Give either the 4x4 ``T_world_base`` or ``position`` (3,) and ``quaternion`` (x, y, z, w).
        """
        stamp = float(stamp)
        if T_world_base is not None:
            T = np.asarray(T_world_base, dtype=np.float64)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not math.isfinite(stamp):
                self.rejected["non_finite"] += 1
                return False
            if not _is_rotation(T[:3, :3]):
                self.rejected["not_rotation"] += 1
                return False
            p, q = T[:3, 3].copy(), matrix_to_quat_xyzw(T[:3, :3])
        else:
            p = np.asarray(position, dtype=np.float64).reshape(3)
            q = np.asarray(quaternion, dtype=np.float64).reshape(4)
            nq = float(np.linalg.norm(q)) if np.all(np.isfinite(q)) else float("nan")
            if not (np.all(np.isfinite(p)) and math.isfinite(stamp) and math.isfinite(nq)):
                self.rejected["non_finite"] += 1
                return False
            if abs(nq - 1.0) > 1e-2:  # a quaternion far from unit length is a bad message
                self.rejected["not_rotation"] += 1
                return False
            q = q / nq
        with self._lock:
            ok = self._insert(stamp, p, q)
            self._delivered()
            return ok

    # ---------------------------------------------- waiting for odometry (edge.liveness)
    def may_still_come(self, stamp: float) -> bool:
        """Whether a pose at or after ``stamp`` can still arrive (see :meth:`wait_for`)."""
        with self._lock:
            return self._may_come(float(stamp), self._clock())

    def _may_come(self, stamp: float, now: float) -> bool:
        newest = self._t[self._end - 1] if self._end > self._start else -math.inf
        return self._stream_live(now) and newest < stamp

    def wait_for(self, stamp: float, wait_s: float) -> bool:
        """Wait until a pose at or after ``stamp`` is in the history; False when none came.

        A frame can reach the pipeline before the odometry sample of its time does: the
        odometry thread runs at a lower priority, and on a loaded computer (or at start-up,
        before its first sample) it falls behind by tens of milliseconds. Like
        :class:`edge.intake.ScanBuffer`, this waits only while such a pose can still come: an
        odometry stream runs (:meth:`started`), has not ended, has delivered within ``stall_s``
        (an odometry dropout is not waited out), and the history was not closed. ``wait_s`` caps
        the wait. Without an odometry stream it returns at once."""
        stamp = float(stamp)
        deadline = time.monotonic() + max(0.0, float(wait_s))
        with self._lock:
            while True:
                if self._end > self._start and self._t[self._end - 1] >= stamp:
                    return True
                left = deadline - time.monotonic()
                if left <= 0 or not self._may_come(stamp, self._clock()):
                    return False
                self._wait_step(left)

    def _insert(self, stamp, p, q) -> bool:
        s, e = self._start, self._end
        if e > s and stamp <= self._t[e - 1]:
            # Out of order or duplicate: insert in sorted position if inside the kept window.
            if len(self) >= self.capacity and stamp < self._t[s]:
                self.rejected["too_old"] += 1
                return False
            i = s + int(np.searchsorted(self._t[s:e], stamp))
            if i < e and self._t[i] == stamp:
                self._p[i], self._q[i] = p, q
                return True
            if e == len(self._t):
                self._compact()
                s, e = self._start, self._end
                i = s + int(np.searchsorted(self._t[s:e], stamp))
            self._t[i + 1 : e + 1] = self._t[i:e].copy()
            self._p[i + 1 : e + 1] = self._p[i:e].copy()
            self._q[i + 1 : e + 1] = self._q[i:e].copy()
            self._t[i], self._p[i], self._q[i] = stamp, p, q
            self._end = e + 1
        else:
            if e == len(self._t):
                self._compact()
                e = self._end
            self._t[e], self._p[e], self._q[e] = stamp, p, q
            self._end = e + 1
        if len(self) > self.capacity:
            self._start = self._end - self.capacity
        return True

    def _compact(self):
        s, e = self._start, self._end
        n = e - s
        self._t[:n] = self._t[s:e].copy()
        self._p[:n] = self._p[s:e].copy()
        self._q[:n] = self._q[s:e].copy()
        self._start, self._end = 0, n

    # ------------------------------------------------------------------------------- lookup
    def lookup(self, stamp: float) -> np.ndarray | None:
        """``T_world_base`` (4x4 float64) at ``stamp``, or ``None`` (counted in ``misses``)."""
        r = self.lookup_pq(stamp)
        if r is None:
            return None
        p, q = r
        return make_transform(matrix_from_quat(q), p)

    def lookup_pq(self, stamp: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(position (3,), quaternion (x, y, z, w)) at ``stamp``, or ``None``."""
        stamp = float(stamp)
        with self._lock:
            s, e = self._start, self._end
            if e == s or not math.isfinite(stamp):
                self.misses["empty"] += 1
                return None
            t = self._t[s:e]
            if stamp <= t[0]:
                if t[0] - stamp <= self.max_extrapolation_s:
                    return self._p[s].copy(), self._q[s].copy()
                self.misses["before"] += 1
                return None
            if stamp >= t[-1]:
                if stamp - t[-1] <= self.max_extrapolation_s:
                    return self._p[e - 1].copy(), self._q[e - 1].copy()
                self.misses["after"] += 1
                return None
            i = s + int(np.searchsorted(t, stamp, side="right"))  # t[i-1] <= stamp < t[i]
            t0, t1 = self._t[i - 1], self._t[i]
            if t1 - t0 > self.max_gap_s:
                self.misses["gap"] += 1
                return None
            u = (stamp - t0) / (t1 - t0)
            p = (1 - u) * self._p[i - 1] + u * self._p[i]
            q = slerp(self._q[i - 1], self._q[i], u)
            return p, q

    def motion(self, t0: float, t1: float) -> tuple[float, float] | None:
        """(distance m, rotation rad) between the poses at ``t0`` and ``t1``; None if either is unknown."""
        a, b = self.lookup(t0), self.lookup(t1)
        if a is None or b is None:
            return None
        return relative_motion(a, b)
