"""A robot route through a world: timed base poses along the passage's centreline.

``make_route(world, speed_mps)`` drives the centreline at a constant speed, rounding each joint
over ``corner_m`` metres on either side (the path blends the two straight lines, so it stays on
the centreline away from the joints, passes through each joint, and its heading turns smoothly;
time maps to the length driven along that path, so the speed is exact in the corners too). ``route.pose(t)`` is the
ground-truth ``T_world_base`` at time t (base frame REP-103: x forward, y left, z up, origin on
the floor under the robot unless ``base_height`` lifts it); ``route.odometry(times, rng)`` the
same poses as dead reckoning with drifting noise, what a wheel/visual odometry would report.
``route.artifacts`` are the world's artifacts with their ground-truth world positions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim import kernels as G


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


@dataclass
class Route:
    world: object
    speed_mps: float
    s_start: float
    s_end: float
    lateral_m: float
    base_height: float
    corner_m: float
    t0: float
    _s_grid: np.ndarray = None  # centreline arc length ...
    _ell: np.ndarray = None  # ... and the path length driven when the robot is there

    def __post_init__(self):
        # the rounded corners make the path a little shorter than the centreline: tabulate the
        # path length so the robot really drives at speed_mps
        n = max(int(math.ceil((self.s_end - self.s_start) / 0.02)), 2)
        self._s_grid = np.linspace(self.s_start, self.s_end, n + 1)
        p = self._position(self._s_grid)
        self._ell = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])

    @property
    def duration(self) -> float:
        return float(self._ell[-1]) / self.speed_mps

    @property
    def artifacts(self):
        return self.world.artifacts

    def times(self, rate_hz: float) -> np.ndarray:
        """Sample times from t0 to the end at ``rate_hz``."""
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        return self.t0 + np.arange(0.0, self.duration + 1e-9, 1.0 / rate_hz)

    def arclength(self, t) -> np.ndarray:
        """Centreline arc length where the robot is at time(s) t (clamped to the route)."""
        ell = (np.asarray(t, dtype=np.float64) - self.t0) * self.speed_mps
        return np.interp(ell, self._ell, self._s_grid)

    def position_heading(self, s):
        """(N,2) position and (N,) heading of the path at arc lengths s."""
        s = np.atleast_1d(np.asarray(s, dtype=np.float64))
        eps = 1e-3
        d = self._position(s + eps) - self._position(s - eps)
        return self._position(s), np.arctan2(d[:, 1], d[:, 0])

    def _position(self, s):
        seg = self.world.seg
        a, f, l = seg[:, G.SEG_A : G.SEG_A + 2], seg[:, G.SEG_F : G.SEG_F + 2], seg[:, G.SEG_L : G.SEG_L + 2]
        s0 = seg[:, G.SEG_S0]
        k = np.clip(np.searchsorted(s0, s, side="right") - 1, 0, len(seg) - 1)

        def line(kk):  # the point at arc length s on segment kk's (extended) line, shifted laterally
            return a[kk] + (s - s0[kk])[:, None] * f[kk] + self.lateral_m * l[kk]

        p = line(k)
        c = self.corner_m
        if c > 0 and len(seg) > 1:
            # blend with the next segment's line before a joint, with the previous one after it
            nxt = np.minimum(k + 1, len(seg) - 1)
            prv = np.maximum(k - 1, 0)
            s_end_k = s0[k] + seg[k, G.SEG_LEN]
            w_next = np.where(nxt != k, 0.5 * _smoothstep((s - (s_end_k - c)) / c), 0.0)
            w_prev = np.where(prv != k, 0.5 * (1.0 - _smoothstep((s - s0[k]) / c)), 0.0)
            p = (1 - w_next - w_prev)[:, None] * p + w_next[:, None] * line(nxt) + w_prev[:, None] * line(prv)
        return p

    def poses(self, times) -> np.ndarray:
        """(N,4,4) ground-truth T_world_base at the given times (clamped to the route)."""
        t = np.atleast_1d(np.asarray(times, dtype=np.float64))
        p, h = self.position_heading(self.arclength(t))
        T = np.zeros((len(t), 4, 4))
        c, s = np.cos(h), np.sin(h)
        T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
        T[:, 2, 2] = 1.0
        T[:, :2, 3] = p
        T[:, 2, 3] = self.base_height
        T[:, 3, 3] = 1.0
        return T

    def pose(self, t: float) -> np.ndarray:
        """Ground-truth T_world_base (4x4) at time t."""
        return self.poses([t])[0]

    def odometry(self, times, rng, sigma_xy_per_m: float = 0.01, sigma_yaw_per_m: float = 0.002) -> np.ndarray:
        """Dead-reckoned (N,4,4) poses: the true increments between successive times with
        Gaussian noise proportional to the distance travelled, integrated from the first true
        pose (so the error drifts like a real odometry's)."""
        T = self.poses(times)
        out = np.empty_like(T)
        out[0] = T[0]
        for i in range(1, len(T)):
            D = np.linalg.inv(T[i - 1]) @ T[i]
            dist = float(np.hypot(D[0, 3], D[1, 3]))
            dyaw = rng.normal(0.0, sigma_yaw_per_m * dist)
            c, s = math.cos(dyaw), math.sin(dyaw)
            N = np.eye(4)
            N[:2, :2] = [[c, -s], [s, c]]
            N[:2, 3] = rng.normal(0.0, sigma_xy_per_m * dist, 2)
            out[i] = out[i - 1] @ D @ N
        return out


def make_route(world, speed_mps: float = 1.0, *, start_m: float = 2.0, end_m: float | None = None,
               lateral_m: float = 0.0, base_height: float = 0.0, corner_m: float = 3.0, t0: float = 0.0) -> Route:
    """A constant-speed drive along the centreline from ``start_m`` to ``end_m`` (default: 2 m
    before the passage's end), ``lateral_m`` to the left of it, starting at time ``t0``."""
    if not (speed_mps > 0 and math.isfinite(speed_mps)):
        raise ValueError(f"speed_mps must be > 0, got {speed_mps}")
    end = world.length - 2.0 if end_m is None else float(end_m)
    if not (0.0 <= start_m < end <= world.length):
        raise ValueError(f"need 0 <= start_m < end_m <= {world.length:.1f} (the passage length), got {start_m}, {end}")
    if abs(lateral_m) >= world.half_width:
        raise ValueError(f"lateral_m {lateral_m} leaves the passage (half width {world.half_width:.2f} m)")
    return Route(world, float(speed_mps), float(start_m), end, float(lateral_m), float(base_height),
                 max(float(corner_m), 0.0), float(t0))


__all__ = ["Route", "make_route"]
