"""LiDAR range of detection boxes: one scan projected into every camera of the rig in one pass.

The paper's range source: transform the LiDAR points into the camera frame in which the object
was detected, project them to pixels, keep those inside the bounding box and take their mean
distance in the camera frame. Here one numba kernel (``nogil``, one thread) does it for all
cameras at once, in one pass over the scan, chunk by chunk (4096 points, kept in L1/L2), every
loop over points vectorized:

1. load: the chunk to structure-of-arrays float32; non-finite points and points nearer than
   ``min_range_m`` to the LiDAR are dropped here and counted.
2. sector cull: each point's azimuth around the LiDAR's z axis (a "diamond angle", no
   trigonometry) against each camera's azimuth sector (its frustum's, widened by the parallax
   between camera and LiDAR at 1.5 m and more; nearer points go to every camera) sets one flag
   bit per camera; a scan's points come in azimuth order, so a camera's points form long runs of
   16-point blocks.
3. project, per camera, over those runs: pinhole cameras in float32 with a proven error bound E
   (``_fast_bounds``; ~0.01 px on the D455 rig): a point is surely seen, surely not, or (within E
   of an image edge, of the near plane or of the fold radius ``max_radius``, calib) undecided,
   and then projected again in float64. Fisheye cameras (and pinholes the bound does not suit)
   are projected in float64 throughout (``_point64``: the camera's distortion from
   ``params_array()``). Each point keeps its pixel as an interval [u - E, u + E].
4. boxes: per box, the 256-point sub-runs whose rectangle of seen pixels it overlaps are tested
   against it, vectorized (in / out / undecided: the interval straddles an edge, then the float64
   pixel decides); members append their float64 squared range ``|P_camera|^2`` as one segment.
5. estimate, per box, on its ranges (the segments gathered, square roots taken).

Results equal a float64 numpy reference built from ``cv2.projectPoints`` (tests/edge/test_lidar_range.py).
The numba kernels themselves are :mod:`edge.lidar_kernels`; this module prepares their inputs
(frustums, sectors, the float32 error bound) and is the :class:`RangeFinder` API.

Boxes are ``x1 y1 x2 y2`` in the detector's continuous pixel frame (the image spans [0, W] x
[0, H], pixel j covers [j, j+1), as edge.observation); calib's models put pixel centres at
integers, so a point projected at calib pixel ``(u, v)`` is in the box when
``x1 <= u + 0.5 < x2`` and ``y1 <= v + 0.5 < y2``.

Estimators (``estimator=``): ``mean`` (the paper), ``median``, ``percentile`` (``percentile=``
20, numpy's linear interpolation), ``mode`` (the densest window of ``window_bins`` = 3 bins of
``bin_m`` = 0.2 m, bins counted from the box's nearest point) and ``cluster`` (the default: the
*nearest* window holding at least ``max(cluster_min, cluster_frac * n)`` = max(3, 25 %) of the n
in-box points, climbed to its local density peak; the mode if none qualifies). The window
estimators return the mean of the points in the window. ``spread`` is the standard deviation of
the points the estimator used (all of them for mean, median and percentile). A box with no
points has range NaN (explicit no-range), 0 points used. Multiple boxes may share points.
docs/hotpath.md has the measurements behind the default.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np

from edge.lidar_kernels import (  # noqa: F401
    _BLOCK, _CHUNK, _estimate, _project_list, _range_kernel, _EPS32, _F_A, _F_AR, _F_B, _F_BR, _F_CY, _F_CZ, _F_FX, _F_K1, _F_K3, _F_R2HI, _F_R2LO, _F_UHI, _F_VHI, _F_XLO, _F_YHI, _F_ZC, _F_ZHI, _F_ZLO, _NF)

__all__ = ["RANGE_DTYPE", "ESTIMATORS", "BadScan", "RangeFinder", "RangeReport", "estimate_range"]

RANGE_DTYPE = np.dtype([("range", "f8"), ("n_used", "i4"), ("n_in_box", "i4"), ("spread", "f8")])
ESTIMATORS = ("mean", "median", "percentile", "mode", "cluster")
_EST_ID = {name: i for i, name in enumerate(ESTIMATORS)}

_CULL_MARGIN = 0.02  # the float32 frustum is widened by this fraction of its span (plus 1e-3)


class BadScan(ValueError):
    """A scan or box array the finder cannot use (wrong shape or dtype); the caller counts it."""


@dataclass(frozen=True)
class RangeReport:
    """One scan's results and counters."""

    per_camera: list  # per camera (finder.camera_names order): RANGE_DTYPE array, one row per box
    n_points: int  # points in the scan
    n_nonfinite: int  # NaN/inf points skipped
    n_near: int  # points nearer than min_range_m to the LiDAR (no-return zeros included) skipped
    n_seen: np.ndarray  # (n_cameras,) points that landed in each camera's image


# ---------------------------------------------------------------------------------------------
# Estimators (numba; each takes the box's ranges in any order and returns (range, n_used, spread))
# ---------------------------------------------------------------------------------------------
def estimate_range(ranges, estimator: str = "cluster", *, percentile: float = 20.0, bin_m: float = 0.2,
                   window_bins: int = 3, cluster_frac: float = 0.25, cluster_min: int = 3):
    """One box's range from its point ranges: ``(range, n_used, spread)`` (see the module doc)."""
    r = np.ascontiguousarray(ranges, dtype=np.float64).reshape(-1)
    r = r[np.isfinite(r)]
    return _estimate(r, _EST_ID[estimator], float(percentile), float(bin_m), int(window_bins),
                     float(cluster_frac), int(cluster_min), np.empty(r.shape[0], np.int32), np.zeros(64, np.int64))




def _frustum(model, margin: float) -> tuple[float, float, float, float]:
    """Bounds of x/z and y/z over the image (from its border's rays), widened by ``margin``."""
    w, h = model.width, model.height
    t = np.linspace(0.0, 1.0, 129)
    u = np.concatenate([t * w, t * w, np.zeros_like(t), np.full_like(t, w)]) - 0.5
    v = np.concatenate([np.zeros_like(t), np.full_like(t, h), t * h, t * h]) - 0.5
    rays = model.unproject(np.stack([u, v], axis=1))
    rmax = float(model.max_radius)
    # Seen points have |x/z|, |y/z| < max_radius; the bound is widened too (clamped to exactly
    # max_radius, float32 rounding dropped points just inside it).
    lim = rmax * (1 + 1e-3) + 1e-6 if math.isfinite(rmax) else math.inf
    with np.errstate(invalid="ignore", divide="ignore"):
        xn, yn = rays[:, 0] / rays[:, 2], rays[:, 1] / rays[:, 2]
    good = np.isfinite(xn) & np.isfinite(yn)
    if not good.all() or not good.any():
        return -lim, lim, -lim, lim  # part of the border has no ray: bound by the fold radius only
    xlo, xhi, ylo, yhi = xn.min(), xn.max(), yn.min(), yn.max()
    mx = margin * (xhi - xlo) + 1e-3
    my = margin * (yhi - ylo) + 1e-3
    return (max(xlo - mx, -lim), min(xhi + mx, lim), max(ylo - my, -lim), min(yhi + my, lim))


def _diamond(angle: float) -> float:
    """The diamond angle (kernel's azimuth, in [0, 4)) of the direction at ``angle`` radians."""
    x, y = math.cos(angle), math.sin(angle)
    t = y / (abs(x) + abs(y))
    return (t if y >= 0 else 4.0 + t) if x >= 0 else 2.0 - t


_ALL_AZIMUTHS = (0.0, 8.0)


def _sector(R_cl: np.ndarray, t_cl: np.ndarray, frustum, rho_min: float) -> tuple[float, float]:
    """The LiDAR azimuths (diamond angle: lo, width) under which a camera may see a point at a
    horizontal distance >= rho_min from the LiDAR's z axis; ``_ALL_AZIMUTHS`` if no useful bound.

    The widened frustum is the cone from the camera centre C over its four corner rays; its
    horizontal projection is the arc between the extreme corner azimuths (if they lie within a
    half-plane). Seen from the LiDAR axis instead of C, a point P's azimuth differs by the angle
    at P of the triangle (axis, C, P) in the horizontal plane, at most asin(|C_h| / rho) (law of
    sines; |C_h| < rho). The arc is widened by that for rho = rho_min, plus 0.01 rad."""
    if not all(math.isfinite(b) for b in frustum):
        return _ALL_AZIMUTHS
    xlo, xhi, ylo, yhi = frustum
    az = []
    for x, y in ((xlo, ylo), (xhi, ylo), (xlo, yhi), (xhi, yhi)):
        d = R_cl.T @ np.array([x, y, 1.0])
        if math.hypot(d[0], d[1]) < 1e-6 * float(np.linalg.norm(d)):
            return _ALL_AZIMUTHS  # a corner ray along the z axis
        az.append(math.atan2(d[1], d[0]) % (2 * math.pi))
    az.sort()
    gaps = [az[i + 1] - az[i] for i in range(3)] + [az[0] + 2 * math.pi - az[3]]
    g = int(np.argmax(gaps))
    if gaps[g] <= math.pi + 0.05:
        return _ALL_AZIMUTHS  # the cone's projection spans (about) a half-plane or more
    start = az[(g + 1) % 4]
    width = 2 * math.pi - gaps[g]
    c_h = float(np.hypot(*(-R_cl.T @ t_cl)[:2]))
    if c_h >= 0.9 * rho_min:
        return _ALL_AZIMUTHS
    alpha = math.asin(c_h / rho_min) + 0.01
    width += 2 * alpha
    if width >= 2 * math.pi - 0.01:
        return _ALL_AZIMUTHS
    lo = _diamond((start - alpha) % (2 * math.pi))
    hi = _diamond((start - alpha + width) % (2 * math.pi))
    return lo, (hi - lo) % 4.0


def _f32_down(v: float) -> np.float32:
    f = np.float32(v)
    return f if float(f) <= v else np.nextafter(f, np.float32(-np.inf))


def _f32_up(v: float) -> np.float32:
    f = np.float32(v)
    return f if float(f) >= v else np.nextafter(f, np.float32(np.inf))


_DELTA_N = 1e-3  # normalized-plane margin of the bound's domain around the frustum
_E_WORTH = 1.0  # px: a camera whose bound can exceed this takes the float64 path (too many undecided)


def _fast_bounds(model, frustum, t_max: float, z_cull: float, z_min: float, r2max: float):
    """The float32 path's error-bound constants for a pinhole camera (None if it does not suit).

    eps = 2**-24; per point s = |x| + |y| + |z| + t_max and w = s / Z (float32, Z > z_cull):

    * X, Y, Z: four products and three sums of float32-rounded R, t: |X32 - X| <= 5.01 eps s
      (|R_ij| <= 1), likewise Y, Z.
    * xn = X * (1 / Z): |xn32 - xn| <= 5.02 eps w (1 + Xb) + 2.01 eps Xb, where |xn| <= Xb, the
      frustum's bound plus _DELTA_N (the frustum test holds for the float32 point; the exact one
      lies within _DELTA_N / 2 of it because w <= w_bound <= w_domain, below), likewise yn, Yb.
    * w itself is bounded for every point passing the frustum test: |p| <= |p_cam| + |C| with
      |C| <= sqrt(3) t_max and |p_cam| <= Z sqrt(1 + Xb^2 + Yb^2), so
      w <= sqrt(3) sqrt(1 + Xb^2 + Yb^2) + 4 t_max / z_cull (x 1.01 for the rounding).
    * the lens map (xn, yn) -> (u, v): its partial derivatives are bounded on the rectangle
      |xn| <= Xb, |yn| <= Yb by the same polynomials in absolute values (Lxx, Lxy, Lyx, Lyy below),
      so the propagated error is fx (Lxx dxn + Lxy dyn) (v: fy (Lyx dxn + Lyy dyn)); the float32
      evaluation itself (at most 14 roundings on any path, coefficient rounding included) adds
      gamma_16 times the expression evaluated in absolute values (|fx| xt + |cx|).
    * r2 = xn^2 + yn^2: (2 Xb + d) dxn + (2 Yb + d) dyn + 2.01 eps Rb.

    Everything is doubled (which also covers the float64 reference's own rounding, ~1e-16
    relative, and the rounding of the margin arithmetic in the kernel, each at most half an ulp
    of a value E already scales with): E = A w + B (px), e_r2 = Ar w + Br, e_z = cz s."""
    if model.kind != "pinhole" or not all(math.isfinite(b) for b in frustum) or not z_cull > 0:
        return None
    eps = _EPS32
    d = _DELTA_N
    xlo, xhi, ylo, yhi = frustum
    Xb = max(abs(xlo), abs(xhi)) + d
    Yb = max(abs(ylo), abs(yhi)) + d
    Rb = Xb * Xb + Yb * Yb
    k1, k2, p1, p2, k3 = (abs(float(v)) for v in model.dist)
    fx, fy, cx, cy = abs(model.fx), abs(model.fy), abs(model.cx), abs(model.cy)
    RA = 1 + k1 * Rb + k2 * Rb**2 + k3 * Rb**3
    RD = k1 + 2 * k2 * Rb + 3 * k3 * Rb**2
    Lxx = RA + 2 * Xb * Xb * RD + 2 * p1 * Yb + 6 * p2 * Xb
    Lxy = 2 * Xb * Yb * RD + 2 * p1 * Xb + 2 * p2 * Yb
    Lyx = Lxy
    Lyy = RA + 2 * Yb * Yb * RD + 6 * p1 * Yb + 2 * p2 * Xb
    xt = Xb * RA + 2 * p1 * Xb * Yb + p2 * (Rb + 2 * Xb * Xb)
    yt = Yb * RA + p1 * (Rb + 2 * Yb * Yb) + 2 * p2 * Xb * Yb
    c1, c2, g, safety = 5.02, 2.01, 16.5, 2.0
    A = safety * eps * c1 * max(fx * (Lxx * (1 + Xb) + Lxy * (1 + Yb)), fy * (Lyx * (1 + Xb) + Lyy * (1 + Yb)))
    B = safety * eps * max(fx * c2 * (Lxx * Xb + Lxy * Yb) + g * (fx * xt + cx),
                           fy * c2 * (Lyx * Xb + Lyy * Yb) + g * (fy * yt + cy)) + 1e-6
    w_domain = (d / 2 / eps - c2 * max(Xb, Yb)) / (c1 * (1 + max(Xb, Yb)))
    w_bound = 1.01 * (math.sqrt(3.0) * math.sqrt(1 + Xb * Xb + Yb * Yb) + 4 * t_max / z_cull)
    if not (w_bound <= w_domain and A * w_bound + B <= _E_WORTH):
        return None
    Ar = safety * eps * c1 * ((2 * Xb + d) * (1 + Xb) + (2 * Yb + d) * (1 + Yb))
    Br = safety * eps * (c2 * ((2 * Xb + d) * Xb + (2 * Yb + d) * Yb) + 2.01 * Rb)
    if r2max > 2.0 * Rb:
        r2lo = r2hi = np.float32(np.inf)  # the fold radius lies beyond the frustum
    else:
        r2lo, r2hi = _f32_down(r2max), _f32_up(r2max)
    return {
        _F_A: _f32_up(A), _F_B: _f32_up(B), _F_AR: _f32_up(Ar), _F_BR: _f32_up(Br),
        _F_CZ: _f32_up(safety * c1 * eps),
        _F_ZLO: _f32_down(z_min), _F_ZHI: _f32_up(z_min), _F_R2LO: r2lo, _F_R2HI: r2hi,
        _F_UHI: np.float32((model.width - 1) / 2), _F_VHI: np.float32((model.height - 1) / 2),
    }


_RHO_MIN = 1.5  # m: points nearer the LiDAR's z axis are tested against every camera


class RangeFinder:
    """Ranges of detection boxes from LiDAR scans, for all cameras of a rig (built once).

    ``RangeFinder(rig)`` precomputes every camera's ``T_camera_lidar``, intrinsics and frustum;
    ``finder(points, boxes_per_camera)`` returns one :data:`RANGE_DTYPE` array per camera
    (``finder.camera_names`` order), one row per box. ``boxes_per_camera`` is a sequence in that
    order or a mapping from camera name to boxes (missing cameras have none); boxes are (K, 4)
    ``x1 y1 x2 y2`` (see the module doc for the pixel convention). Calls are serialized by a lock
    (the buffers are reused); the kernel itself releases the GIL.
    """

    def __init__(self, rig, cameras=None, *, estimator: str = "cluster", z_min: float = 0.05,
                 min_range_m: float | None = None, percentile: float = 20.0, bin_m: float = 0.2,
                 window_bins: int = 3, cluster_frac: float = 0.25, cluster_min: int = 3):
        if estimator not in ESTIMATORS:
            raise ValueError(f"unknown range estimator {estimator!r}; expected one of {', '.join(ESTIMATORS)}")
        if rig.lidar is None:
            raise ValueError("the rig has no LiDAR: a RangeFinder needs one")
        names = list(rig.cameras) if cameras is None else list(cameras)
        if not names:
            raise ValueError("a RangeFinder needs at least one camera")
        if len(names) > 7:
            raise ValueError(f"a RangeFinder handles at most 7 cameras, got {len(names)}: build one per group")
        for n in names:
            rig.camera(n)  # KeyError naming the rig's cameras
        if not (bin_m > 0 and window_bins >= 1 and 0 <= cluster_frac <= 1 and cluster_min >= 1 and 0 <= percentile <= 100):
            raise ValueError("range settings: need bin_m > 0, window_bins >= 1, 0 <= cluster_frac <= 1, "
                             "cluster_min >= 1, 0 <= percentile <= 100")
        self.rig = rig
        self.camera_names = names
        self.estimator = estimator
        self.z_min = float(z_min)
        lid_min = float(getattr(rig.lidar, "min_range_m", 0.0))
        self.min_range_m = lid_min if min_range_m is None else float(min_range_m)
        self._settings = (_EST_ID[estimator], float(percentile), float(bin_m), int(window_bins),
                          float(cluster_frac), int(cluster_min))
        ncam = len(names)
        self._exact = np.zeros((ncam, 12), np.float64)
        self._kinds = np.zeros(ncam, np.int64)
        self._intr = np.zeros((ncam, 9), np.float64)
        self._sizes = np.zeros((ncam, 2), np.int64)
        self._r2max = np.zeros(ncam, np.float64)
        frusta = []
        for c, name in enumerate(names):
            model = rig.cameras[name].model
            T = np.asarray(rig.transform(name, rig.lidar.name), dtype=np.float64)
            self._exact[c, :9] = T[:3, :3].ravel()
            self._exact[c, 9:] = T[:3, 3]
            if model.kind not in ("pinhole", "fisheye"):
                raise ValueError(f"camera {name!r}: unknown model kind {model.kind!r}")
            _kind_id, params = model.params_array()
            self._kinds[c] = 0 if model.kind == "pinhole" else 1
            self._intr[c] = params
            self._sizes[c] = (model.width, model.height)
            rmax = float(model.max_radius)
            self._r2max[c] = rmax * rmax if math.isfinite(rmax) else np.inf
            frusta.append(_frustum(model, _CULL_MARGIN))
        # The float32 rows: transform, the widened frustum, intrinsics and the error bound.
        t_max = float(np.abs(self._exact[:, 9:]).max())
        self._t_max = _f32_up(t_max * (1 + 1e-6))
        c_h = max(float(np.hypot(*(-self._exact[c, :9].reshape(3, 3).T @ self._exact[c, 9:])[:2])) for c in range(ncam))
        self._rho_min = max(_RHO_MIN, 2.0 * c_h)
        self._fast = np.zeros((ncam, _NF), np.float32)
        self._use_fast = np.zeros(ncam, np.bool_)
        self._sect = np.zeros((ncam, 2), np.float32)
        for c, name in enumerate(names):
            model = rig.cameras[name].model
            row = self._fast[c]
            row[:12] = self._exact[c]
            xlo, xhi, ylo, yhi = frusta[c]
            row[_F_XLO:_F_YHI + 1] = ((xlo + xhi) / 2, (xhi - xlo) / 2, (ylo + yhi) / 2, (yhi - ylo) / 2)
            z_cull = self.z_min * 0.99 - 1e-4
            row[_F_ZC] = _f32_down(z_cull)  # float32 test must not cull what float64 keeps
            row[_F_FX:_F_CY + 1] = (model.fx, model.fy, model.cx, model.cy)
            if model.kind == "pinhole":
                row[_F_K1:_F_K3 + 1] = model.dist  # k1 k2 p1 p2 k3
            bounds = _fast_bounds(model, frusta[c], float(self._t_max), float(row[_F_ZC]), self.z_min,
                                  float(self._r2max[c]))
            if bounds is not None:
                for i, val in bounds.items():
                    row[i] = val
                self._use_fast[c] = True
            R_cl = self._exact[c, :9].reshape(3, 3)
            self._sect[c] = _sector(R_cl, self._exact[c, 9:], frusta[c], self._rho_min)
        # The exact path's pixels go to float32 within this (covers the rounding of |u| <= max(W, H)).
        self._e32 = np.array([np.float32(4 * _EPS32 * (max(w, h) + 1)) for w, h in self._sizes], np.float32)
        self._name_set = frozenset(names)
        self._min_r2 = np.float32(self.min_range_m * self.min_range_m)
        self._rho2 = np.float32(self._rho_min * self._rho_min)
        self._lock = threading.Lock()
        f32 = [np.empty(_CHUNK, np.float32) for _ in range(5)]  # xs ys zs ss az
        self._chunk_ws = (*f32, np.zeros(_CHUNK, np.uint8), np.zeros(_CHUNK // _BLOCK, np.uint8),
                          *[np.empty(_CHUNK, np.float32) for _ in range(4)], np.zeros(_CHUNK, np.uint8))
        self._ws = None  # membership buffers, grown on demand and reused
        self._seg = None  # membership segments (box, start, length), likewise

    # -- buffers --------------------------------------------------------------------------------
    def _buffers(self, nmem: int):
        if self._ws is None or nmem > self._ws[0].shape[0]:
            self._ws = (np.empty(nmem, np.float64), np.empty(nmem, np.float64))
        return self._ws

    # -- input checks ---------------------------------------------------------------------------
    @staticmethod
    def _points(points) -> np.ndarray:
        if points is None or not isinstance(points, np.ndarray):
            raise BadScan(f"scan must be an (N, 3) float32 numpy array, got {type(points).__name__}")
        if points.ndim != 2 or points.shape[1] < 3:
            raise BadScan(f"scan shape {points.shape}: expected (N, 3) (extra columns are ignored)")
        if points.dtype not in (np.float32, np.float64):
            raise BadScan(f"scan dtype {points.dtype}: expected float32 (float64 is rounded to float32)")
        return np.ascontiguousarray(points[:, :3], dtype=np.float32)  # float64 is rounded to float32

    def _boxes(self, boxes_per_camera) -> tuple[np.ndarray, list]:
        names = self.camera_names
        if isinstance(boxes_per_camera, dict):
            if not self._name_set.issuperset(boxes_per_camera):
                unknown = set(boxes_per_camera) - self._name_set
                raise BadScan(f"boxes for unknown camera(s) {sorted(unknown)}; cameras: {', '.join(names)}")
            seq = [boxes_per_camera.get(n) for n in names]
        else:
            seq = list(boxes_per_camera)
            if len(seq) != len(names):
                raise BadScan(f"got boxes for {len(seq)} cameras, the finder has {len(names)} ({', '.join(names)})")
        arrays = []
        start = [0]
        for n, b in zip(names, seq):
            if b is None:
                start.append(start[-1])
                continue
            if not (type(b) is np.ndarray and b.dtype == np.float64 and b.ndim == 2 and b.shape[1] == 4):
                b = np.asarray(b, dtype=np.float64)
                if b.size == 0:
                    b = b.reshape(0, 4)
                if b.ndim != 2 or b.shape[1] != 4:
                    raise BadScan(f"camera {n!r}: boxes must be (K, 4) x1 y1 x2 y2, got shape {b.shape}")
            if b.shape[0]:
                arrays.append(b)
            start.append(start[-1] + b.shape[0])
        if len(arrays) == 1:
            boxes = np.ascontiguousarray(arrays[0])
        else:
            boxes = np.concatenate(arrays, axis=0) if arrays else np.zeros((0, 4))
        return boxes, start

    # -- the call -------------------------------------------------------------------------------
    def measure(self, points, boxes_per_camera) -> RangeReport:
        """Range every box; see the class doc. Raises :class:`BadScan` on unusable input."""
        pts = self._points(points)
        boxes, start = self._boxes(boxes_per_camera)
        out = np.empty(boxes.shape[0], RANGE_DTYPE)
        n_seen = np.zeros(len(self.camera_names), np.int64)
        with self._lock:
            nmem = max(0 if self._ws is None else self._ws[0].shape[0], pts.shape[0], 1024)
            nseg = max(0 if self._seg is None else self._seg.shape[0], 4096)
            while True:
                mem_rng, sorted_r = self._buffers(nmem)
                if self._seg is None or self._seg.shape[0] < nseg:
                    self._seg = np.empty((nseg, 3), np.int64)
                nonfinite, near, n_mem, n_seg = _range_kernel(
                    pts.reshape(-1), pts.shape[0], self._min_r2, self._t_max, self._rho2, self._sect, self._fast,
                    self._use_fast, self._exact, self._kinds, self._intr, self._sizes, self._r2max, self.z_min,
                    self._e32, boxes, np.array(start, np.int64), *self._settings, *self._chunk_ws,
                    mem_rng, sorted_r, self._seg, out, n_seen)
                if n_mem <= mem_rng.shape[0] and n_seg <= self._seg.shape[0]:
                    break
                nmem = max(nmem, int(n_mem))
                nseg = max(nseg, int(n_seg))
        per_camera = [out[start[c]:start[c + 1]] for c in range(len(self.camera_names))]
        return RangeReport(per_camera, int(pts.shape[0]), int(nonfinite), int(near), n_seen)

    def __call__(self, points, boxes_per_camera) -> list:
        return self.measure(points, boxes_per_camera).per_camera

    def project(self, points) -> list:
        """Per camera, ``(index (M,), uv (M, 2) calib pixels, range (M,))`` of the points it sees."""
        pts = self._points(points)
        res = []
        with self._lock:
            for c in range(len(self.camera_names)):
                res.append(self._project_one(pts, c))
        return res

    def _project_one(self, pts, c):
        """project() for camera c: the exact float64 projection of every point (numpy, not hot)."""
        n = pts.shape[0]
        xs = np.ascontiguousarray(pts[:, 0], dtype=np.float32)
        ys = np.ascontiguousarray(pts[:, 1], dtype=np.float32)
        zs = np.ascontiguousarray(pts[:, 2], dtype=np.float32)
        u = np.empty(n)
        v = np.empty(n)
        r = np.empty(n)
        _project_list(xs, ys, zs, n, self._exact[c], self._kinds[c], self._intr[c], float(self._sizes[c, 0]),
                      float(self._sizes[c, 1]), self._r2max[c], self.z_min, u, v, r)
        with np.errstate(invalid="ignore", over="ignore"):
            r2 = xs * xs + ys * ys + zs * zs  # float32, as the kernel's stage 1
            keep = np.isfinite(r) & (r2 >= np.float32(self.min_range_m * self.min_range_m))
        idx = np.nonzero(keep)[0]
        return idx, np.stack([u[idx], v[idx]], axis=1), r[idx]
