"""Camera models: OpenCV's pinhole radial-tangential and equidistant fisheye, in vectorized float64 numpy.

Conventions (see docs/calib.md):

* Points are in the camera optical frame (REP-103): z forward, x right, y down.
* Pixel coordinates follow OpenCV: the centre of pixel (row i, column j) is at ``u = j, v = i``;
  the image covers ``-0.5 <= u < width - 0.5`` and ``-0.5 <= v < height - 0.5``.
* ``project`` returns NaN for points that are not in front of the camera (``z <= 0``) or not finite;
  :meth:`CameraModel.in_front` and :meth:`CameraModel.visible` are the matching masks.
* A distortion polynomial folds back beyond some radius: points far outside the field of view can
  project *into* the image. :attr:`CameraModel.max_radius` is the largest normalized radius
  ``sqrt(x^2 + y^2)/z`` (pinhole) or ``tan(theta)`` (fisheye) up to which the model is monotonic;
  :meth:`CameraModel.visible` culls beyond it and :meth:`CameraModel.unproject` never returns a ray
  beyond it (NaN instead).
"""

from __future__ import annotations

import functools
import math

import numpy as np

__all__ = ["CameraModel", "PinholeCamera", "FisheyeCamera", "KIND_IDS", "make_camera_model"]

#: ``kind`` -> ``kind_id`` used by :meth:`CameraModel.params_array` (numba kernels switch on it).
KIND_IDS = {"pinhole": 0, "fisheye": 1}

# Newton iteration for unproject: at most this many steps; converged when the correction is below
# _STEP_TOL (normalized units, i.e. ~1e-11 px for f ~ 1000); a ray is accepted only if re-projecting
# it lands within _RESIDUAL_TOL_PX of the input pixel.
_MAX_ITER = 60
_STEP_TOL = 1e-14
_RESIDUAL_TOL_PX = 1e-6
# The fold search samples the lens map up to this normalized radius (pinhole: ~89 deg); fisheye
# at _FOLD_SAMPLES angles, pinhole at _FOLD_COARSE off-axis angles in _FOLD_ANGLES directions,
# refined by bisection.
_FOLD_SEARCH_R = 60.0
_FOLD_SAMPLES = 20000
_FOLD_COARSE = 400
_FOLD_ANGLES = 180


def _as_points(P, dim: int, what: str) -> np.ndarray:
    P = np.asarray(P, dtype=np.float64)
    if P.ndim == 0 or P.shape[-1] != dim:
        raise ValueError(f"{what} must have shape (..., {dim}), got {P.shape}")
    return P


class CameraModel:
    """Intrinsics, distortion and resolution of one camera (immutable).

    Subclasses implement the distortion in normalized coordinates; everything else is shared.
    """

    kind: str = ""
    n_dist: int = 0

    def __init__(self, width: int, height: int, fx: float, fy: float, cx: float, cy: float, dist=None):
        w, h = int(width), int(height)
        if w != width or h != height or w <= 0 or h <= 0:
            raise ValueError(f"image size must be positive integers, got {width}x{height}")
        vals = np.array([fx, fy, cx, cy], dtype=np.float64)
        if not np.all(np.isfinite(vals)):
            raise ValueError(f"intrinsics must be finite, got fx={fx} fy={fy} cx={cx} cy={cy}")
        if fx <= 0 or fy <= 0:
            raise ValueError(f"focal lengths must be > 0, got fx={fx} fy={fy}")
        if not (-0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5):
            raise ValueError(f"principal point ({cx}, {cy}) is outside the {w}x{h} image")
        d = np.zeros(self.n_dist) if dist is None else np.asarray(dist, dtype=np.float64).reshape(-1)
        if d.shape != (self.n_dist,):
            raise ValueError(f"{self.kind} distortion needs {self.n_dist} coefficients, got {d.size}")
        if not np.all(np.isfinite(d)):
            raise ValueError(f"distortion coefficients must be finite, got {d.tolist()}")
        self._w, self._h = w, h
        self._fx, self._fy, self._cx, self._cy = (float(v) for v in vals)
        self._dist = d.copy()
        self._dist.flags.writeable = False
        K = np.array([[self._fx, 0.0, self._cx], [0.0, self._fy, self._cy], [0.0, 0.0, 1.0]])
        K.flags.writeable = False
        self._K = K

    # ---- plain attributes -------------------------------------------------------------------
    @property
    def width(self) -> int:
        return self._w

    @property
    def height(self) -> int:
        return self._h

    @property
    def fx(self) -> float:
        return self._fx

    @property
    def fy(self) -> float:
        return self._fy

    @property
    def cx(self) -> float:
        return self._cx

    @property
    def cy(self) -> float:
        return self._cy

    @property
    def K(self) -> np.ndarray:
        """(3,3) float64 camera matrix (read-only; zero skew)."""
        return self._K

    @property
    def dist(self) -> np.ndarray:
        """Distortion coefficients in OpenCV order (read-only)."""
        return self._dist

    @property
    def kind_id(self) -> int:
        return KIND_IDS[self.kind]

    def params_array(self) -> tuple[int, np.ndarray]:
        """``(kind_id, float64[9])``: ``fx fy cx cy`` then the distortion, zero-padded to 5.

        kind_id 0 (pinhole): ``fx fy cx cy k1 k2 p1 p2 k3``; 1 (fisheye): ``fx fy cx cy k1 k2 k3 k4 0``.
        """
        p = np.zeros(9, dtype=np.float64)
        p[:4] = (self._fx, self._fy, self._cx, self._cy)
        p[4 : 4 + self.n_dist] = self._dist
        return self.kind_id, p

    def scaled(self, width: int, height: int) -> "CameraModel":
        """The same lens for the image resized to ``width x height`` (distortion unchanged).

        With pixel centres at integers, ``u' = sx * (u + 0.5) - 0.5``, so ``fx' = sx fx`` and
        ``cx' = sx (cx + 0.5) - 0.5``.
        """
        sx, sy = width / self._w, height / self._h
        return type(self)(
            width, height, self._fx * sx, self._fy * sy,
            sx * (self._cx + 0.5) - 0.5, sy * (self._cy + 0.5) - 0.5, self._dist,
        )

    def __eq__(self, other) -> bool:
        if not isinstance(other, CameraModel):
            return NotImplemented
        return (
            self.kind == other.kind
            and (self._w, self._h) == (other._w, other._h)
            and (self._fx, self._fy, self._cx, self._cy) == (other._fx, other._fy, other._cx, other._cy)
            and bool(np.array_equal(self._dist, other._dist))
        )

    def __hash__(self) -> int:
        return hash((self.kind, self._w, self._h, self._fx, self._fy, self._cx, self._cy, self._dist.tobytes()))

    def __repr__(self) -> str:
        d = ", ".join(f"{v:.6g}" for v in self._dist)
        return (
            f"{type(self).__name__}({self._w}x{self._h}, fx={self._fx:.6g}, fy={self._fy:.6g}, "
            f"cx={self._cx:.6g}, cy={self._cy:.6g}, dist=[{d}])"
        )

    def __reduce__(self):
        return (type(self), (self._w, self._h, self._fx, self._fy, self._cx, self._cy, self._dist.copy()))

    # ---- distortion (normalized coordinates), implemented by subclasses ------------------------
    def _distort(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalized undistorted ``x = X/Z, y = Y/Z`` -> normalized distorted coordinates."""
        raise NotImplementedError

    def _undistort(self, xd: np.ndarray, yd: np.ndarray) -> np.ndarray:
        """Normalized distorted coordinates -> (N,3) unit rays (NaN where there is no valid ray)."""
        raise NotImplementedError

    def _fold_radius(self) -> float:
        raise NotImplementedError

    @functools.cached_property
    def max_radius(self) -> float:
        """Largest normalized radius ``r = sqrt(X^2+Y^2)/Z`` where the lens model is still monotonic.

        ``inf`` if it never folds (pinhole: searched up to r = 60, i.e. 89 deg off-axis).
        """
        return self._fold_radius()

    # ---- projection --------------------------------------------------------------------------
    def in_front(self, P_cam) -> np.ndarray:
        """Boolean mask (...,) of points with ``z > 0`` and finite coordinates."""
        P = _as_points(P_cam, 3, "P_cam")
        return np.isfinite(P).all(axis=-1) & (P[..., 2] > 0)

    def project(self, P_cam) -> np.ndarray:
        """(...,3) points in the camera optical frame -> (...,2) float64 pixels.

        Equal to ``cv2.projectPoints`` / ``cv2.fisheye.projectPoints`` for points in front of the
        camera; NaN for points with ``z <= 0`` or non-finite coordinates.
        """
        P = _as_points(P_cam, 3, "P_cam")
        Z = P[..., 2]
        good = np.isfinite(P).all(axis=-1) & (Z > 0)
        Zs = np.where(good, Z, 1.0)
        x = np.where(good, P[..., 0], 0.0) / Zs
        y = np.where(good, P[..., 1], 0.0) / Zs
        xd, yd = self._distort(x, y)
        uv = np.empty(P.shape[:-1] + (2,), dtype=np.float64)
        uv[..., 0] = self._fx * xd + self._cx
        uv[..., 1] = self._fy * yd + self._cy
        uv[~good] = np.nan
        return uv

    def in_image(self, uv, margin: float = 0.0) -> np.ndarray:
        """Mask of pixels inside the image area, shrunk by ``margin`` pixels (NaN -> False)."""
        uv = _as_points(uv, 2, "uv")
        u, v = uv[..., 0], uv[..., 1]
        with np.errstate(invalid="ignore"):
            return (
                (u >= -0.5 + margin) & (u < self._w - 0.5 - margin)
                & (v >= -0.5 + margin) & (v < self._h - 0.5 - margin)
            )

    def visible(self, P_cam, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """``(uv, mask)``: projections and the mask of points really seen.

        Seen = in front, within :attr:`max_radius` (so folded projections are culled) and inside
        the image.
        """
        P = _as_points(P_cam, 3, "P_cam")
        uv = self.project(P)
        mask = self.in_image(uv, margin)
        if math.isfinite(self.max_radius):
            with np.errstate(invalid="ignore", divide="ignore"):
                r2 = (P[..., 0] ** 2 + P[..., 1] ** 2) / P[..., 2] ** 2
                mask &= r2 < self.max_radius**2
        return uv, mask

    def unproject(self, uv) -> np.ndarray:
        """(...,2) pixels -> (...,3) float64 unit rays with ``z > 0``.

        Inverts the distortion by damped Newton iteration to convergence (re-projection error
        below 1e-6 px). Pixels with no valid ray (beyond the fold, or a fisheye angle >= 90 deg,
        or non-finite input) give NaN.
        """
        uv = _as_points(uv, 2, "uv")
        shape = uv.shape[:-1]
        flat = uv.reshape(-1, 2)
        xd = (flat[:, 0] - self._cx) / self._fx
        yd = (flat[:, 1] - self._cy) / self._fy
        rays = self._undistort(xd, yd)
        # Accept only rays that re-project onto the pixel they came from.
        with np.errstate(invalid="ignore", divide="ignore"):
            back = self.project(rays)
            err = np.hypot(back[:, 0] - flat[:, 0], back[:, 1] - flat[:, 1])
        rays[~(err <= _RESIDUAL_TOL_PX)] = np.nan
        return rays.reshape(shape + (3,))

    @functools.cached_property
    def _ray_grid(self) -> np.ndarray:
        v, u = np.mgrid[0 : self._h, 0 : self._w]
        uv = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)
        rays = self.unproject(uv).reshape(self._h, self._w, 3).astype(np.float32)
        rays.flags.writeable = False
        return rays

    def ray_grid(self) -> np.ndarray:
        """(H,W,3) float32 unit ray of every pixel centre (computed once per instance, read-only).

        NaN only where the distortion model has no valid inverse (see :attr:`max_radius`).
        """
        return self._ray_grid

    def fov_deg(self) -> tuple[float, float, float]:
        """(horizontal, vertical, diagonal) field of view in degrees, between the outer pixel edges
        through the principal point (diagonal: corner to opposite corner)."""
        w, h, cx, cy = self._w, self._h, self._cx, self._cy
        pts = np.array([[-0.5, cy], [w - 0.5, cy], [cx, -0.5], [cx, h - 0.5], [-0.5, -0.5], [w - 0.5, h - 0.5]])
        r = self.unproject(pts)

        def ang(a, b):
            return math.degrees(math.acos(float(np.clip(np.dot(a, b), -1.0, 1.0))))

        return ang(r[0], r[1]), ang(r[2], r[3]), ang(r[4], r[5])


class PinholeCamera(CameraModel):
    """Pinhole with OpenCV's radial-tangential distortion ``k1 k2 p1 p2 k3`` (D455 Brown-Conrady).

    ``xd = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)`` and
    ``yd = y (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y^2) + 2 p2 x y``; ``u = fx xd + cx``.
    """

    kind = "pinhole"
    n_dist = 5

    def _distort(self, x, y):
        k1, k2, p1, p2, k3 = self._dist
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return xd, yd

    def _jacobian(self, x, y):
        k1, k2, p1, p2, k3 = self._dist
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d(radial)/d(r2)
        a = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
        b = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
        d = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
        return a, b, d  # [[a, b], [b, d]]

    def _det(self, x, y):
        a, b, d = self._jacobian(x, y)
        return a * d - b * b

    def _fold_radius(self) -> float:
        # The map (x, y) -> (xd, yd) stays one-to-one while its Jacobian determinant is positive:
        # find, over all directions, the smallest radius where it is not. Coarse samples spaced by
        # off-axis angle, then bisection between the last good and the first bad sample.
        ang = np.linspace(0.0, math.atan(_FOLD_SEARCH_R), _FOLD_COARSE + 1)[1:]
        r = np.tan(ang)
        phi = np.linspace(0.0, 2 * math.pi, _FOLD_ANGLES, endpoint=False)
        c, s = np.cos(phi)[:, None], np.sin(phi)[:, None]
        bad = self._det(c * r, s * r) <= 0
        rows = np.nonzero(bad.any(axis=1))[0]
        if rows.size == 0:
            return math.inf
        first = np.argmax(bad[rows], axis=1)
        lo = np.where(first > 0, r[np.maximum(first - 1, 0)], 0.0)
        hi = r[first]
        c, s = c[rows, 0], s[rows, 0]
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            m_bad = self._det(c * mid, s * mid) <= 0
            hi = np.where(m_bad, mid, hi)
            lo = np.where(m_bad, lo, mid)
        return float(lo.min())

    @functools.cached_property
    def _max_distorted_radius(self) -> float:
        """Largest normalized distorted radius of the fold circle: pixels beyond it have no ray."""
        if not math.isfinite(self.max_radius):
            return math.inf
        phi = np.linspace(0.0, 2 * math.pi, 4 * _FOLD_ANGLES, endpoint=False)
        xd, yd = self._distort(self.max_radius * np.cos(phi), self.max_radius * np.sin(phi))
        return float(np.hypot(xd, yd).max()) * (1.0 + 1e-6)

    def _undistort(self, xd, yd):
        n = xd.shape[0]
        finite = np.isfinite(xd) & np.isfinite(yd)
        xd = np.where(finite, xd, 0.0)
        yd = np.where(finite, yd, 0.0)
        rmax2 = self.max_radius**2
        # Start from one fixed-point step (undo the radial part at the distorted radius).
        k1, k2, _, _, k3 = self._dist
        rd2 = xd * xd + yd * yd
        radial = 1.0 + rd2 * (k1 + rd2 * (k2 + rd2 * k3))
        radial = np.where(radial > 0.1, radial, 1.0)
        x, y = xd / radial, yd / radial
        # Newton stays inside the monotonic disc: start inside it.
        r0 = np.sqrt(x * x + y * y)
        shrink = np.where(r0 >= 0.99 * self.max_radius, 0.99 * self.max_radius / np.maximum(r0, 1e-300), 1.0)
        x, y = x * shrink, y * shrink
        gx, gy = self._distort(x, y)
        ex, ey = gx - xd, gy - yd
        solvable = finite & (rd2 <= self._max_distorted_radius**2)
        idx = np.nonzero(solvable)[0]
        xa, ya, exa, eya, xda, yda = x[idx], y[idx], ex[idx], ey[idx], xd[idx], yd[idx]
        for _ in range(_MAX_ITER):
            if idx.size == 0:
                break
            a, b, d = self._jacobian(xa, ya)
            det = a * d - b * b
            with np.errstate(divide="ignore", invalid="ignore"):
                sx = (d * exa - b * eya) / det
                sy = (a * eya - b * exa) / det
            ok = np.isfinite(sx) & np.isfinite(sy)
            sx, sy = np.where(ok, sx, 0.0), np.where(ok, sy, 0.0)
            res0 = exa * exa + eya * eya
            nx, ny = xa - sx, ya - sy
            gx, gy = self._distort(nx, ny)
            nex, ney = gx - xda, gy - yda
            # Damping: halve the step where it increases the residual or leaves the monotonic disc.
            t = np.ones_like(sx)
            for _h in range(30):
                worse = (~(nex * nex + ney * ney <= res0) | (nx * nx + ny * ny >= rmax2)) & ok
                if not worse.any():
                    break
                w = np.nonzero(worse)[0]
                t[w] *= 0.5
                nx[w], ny[w] = xa[w] - t[w] * sx[w], ya[w] - t[w] * sy[w]
                gx, gy = self._distort(nx[w], ny[w])
                nex[w], ney[w] = gx - xda[w], gy - yda[w]
            x[idx], y[idx] = nx, ny
            step = t * (np.abs(sx) + np.abs(sy))
            keep = ~((step < _STEP_TOL * (1.0 + np.abs(nx) + np.abs(ny))) | ~ok)
            idx = idx[keep]
            xa, ya, exa, eya, xda, yda = nx[keep], ny[keep], nex[keep], ney[keep], xda[keep], yda[keep]
        rays = np.empty((n, 3), dtype=np.float64)
        norm = np.sqrt(x * x + y * y + 1.0)
        rays[:, 0], rays[:, 1], rays[:, 2] = x / norm, y / norm, 1.0 / norm
        rays[~solvable | (x * x + y * y >= rmax2)] = np.nan
        return rays


class FisheyeCamera(CameraModel):
    """OpenCV equidistant fisheye (``cv2.fisheye``) with ``k1 k2 k3 k4``.

    ``theta = atan(r)``, ``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)``,
    ``xd = theta_d / r * x``. Only rays with ``theta < 90 deg`` (z > 0) are modelled.
    """

    kind = "fisheye"
    n_dist = 4

    def _theta_d(self, theta):
        k1, k2, k3, k4 = self._dist
        t2 = theta * theta
        return theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))

    def _dtheta_d(self, theta):
        k1, k2, k3, k4 = self._dist
        t2 = theta * theta
        return 1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)))

    def _distort(self, x, y):
        r = np.sqrt(x * x + y * y)
        theta = np.arctan(r)
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.where(r > 1e-12, self._theta_d(theta) / r, 1.0)
        return x * scale, y * scale

    def _fold_theta(self) -> float:
        theta = np.linspace(0.0, math.pi / 2, _FOLD_SAMPLES + 1)[1:]
        bad = np.nonzero(self._dtheta_d(theta) <= 0)[0]
        if bad.size == 0:
            return math.pi / 2
        i = int(bad[0])
        return float(theta[i - 1]) if i > 0 else 0.0

    def _fold_radius(self) -> float:
        t = self._fold_theta()
        return math.inf if t >= math.pi / 2 else math.tan(t)

    def _undistort(self, xd, yd):
        n = xd.shape[0]
        finite = np.isfinite(xd) & np.isfinite(yd)
        td = np.where(finite, np.sqrt(xd * xd + yd * yd), 0.0)
        tmax = self._fold_theta()
        # theta_d is increasing on [0, tmax): beyond theta_d(tmax) there is no ray.
        solvable = finite & (td < self._theta_d(tmax))
        theta = np.minimum(td, 0.999 * tmax)
        idx = np.nonzero(solvable & (td > 0))[0]
        th, tda = theta[idx], td[idx]
        g = self._theta_d(th) - tda
        for _ in range(_MAX_ITER):
            if idx.size == 0:
                break
            with np.errstate(divide="ignore", invalid="ignore"):
                s = g / self._dtheta_d(th)
            ok = np.isfinite(s)
            s = np.where(ok, s, 0.0)
            nt = th - s
            g1 = self._theta_d(nt) - tda
            t = np.ones_like(s)
            for _h in range(30):
                worse = (~(np.abs(g1) <= np.abs(g)) | (nt < 0) | (nt >= tmax)) & ok
                if not worse.any():
                    break
                w = np.nonzero(worse)[0]
                t[w] *= 0.5
                nt[w] = th[w] - t[w] * s[w]
                g1[w] = self._theta_d(nt[w]) - tda[w]
            theta[idx] = nt
            keep = ~((t * np.abs(s) < _STEP_TOL * (1.0 + nt)) | ~ok)
            idx, th, tda, g = idx[keep], nt[keep], tda[keep], g1[keep]
        rays = np.empty((n, 3), dtype=np.float64)
        sin_t = np.sin(theta)
        with np.errstate(divide="ignore", invalid="ignore"):
            ux = np.where(td > 0, xd / td, 0.0)
            uy = np.where(td > 0, yd / td, 0.0)
        rays[:, 0], rays[:, 1], rays[:, 2] = sin_t * ux, sin_t * uy, np.cos(theta)
        rays[~solvable | (theta >= tmax)] = np.nan
        return rays


_MODELS = {"pinhole": PinholeCamera, "fisheye": FisheyeCamera}


def make_camera_model(kind: str, width: int, height: int, intrinsics, dist) -> CameraModel:
    """Build a model from ``kind`` ("pinhole" | "fisheye"), size, ``[fx, fy, cx, cy]`` and distortion."""
    if kind not in _MODELS:
        raise ValueError(f"unknown camera model {kind!r} (known: {', '.join(_MODELS)})")
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    return _MODELS[kind](width, height, fx, fy, cx, cy, dist)
