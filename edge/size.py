"""The size score g_size(l, B): does the box, at its LiDAR range, have the size of a class-l object?

The box is back-projected through the camera model (distortion included, via
``camera_model.unproject``): the rays through the midpoints of its left and right edges subtend an
angle ``theta_w``, and at range ``d`` that is a metric width ``w = 2 d tan(theta_w / 2)``; the
height likewise from the top and bottom midpoints.

A 3-D object with sorted extents ``a >= b >= c`` (edge.artifacts) projects, from any direction,
to a silhouette whose extent along any image axis lies between ``c`` and the diagonal
``D = sqrt(a^2 + b^2 + c^2)``; along two orthogonal axes the larger of the two is at least ``b``.
So the measured ``big = max(w, h)`` should lie in ``[b, D]`` and ``small = min(w, h)`` in ``[c, D]``.

Range and box are noisy, so each measured extent is scored on a log scale with a tolerance band and
a soft falloff: ``e = max(0, log(lo / m) - tol, log(m / hi) - tol)`` (0 inside the widened band),
and ``g_size = exp(-(e_big^2 + e_small^2) / (2 sigma^2))``. Defaults ``tol = log(1.25)``
(25 % beyond the band costs nothing) and ``sigma = 0.3``: an object of exactly the class size
scores 1, twice the size about 0.8 to 0.9, three times about 0.1, and the score falls
monotonically beyond the band. A box edge on the image border may be truncated: that extent keeps
only its upper bound.

No usable range (NaN, inf, <= 0), a non-finite or inverted box (x2 < x1 or y2 < y1) or a box
whose rays the model cannot unproject give ``no_range`` (default 1.0, neutral in the product c * g_col * g_size: no evidence
either way; the reconciler knows the range is missing from the observation itself).
"""

from __future__ import annotations

import math

import numpy as np

from edge.artifacts import artifact

__all__ = ["size_score", "box_metric_size", "NO_RANGE_SCORE", "DEFAULT_TOL", "DEFAULT_SIGMA"]

NO_RANGE_SCORE = 1.0
DEFAULT_TOL = math.log(1.25)
DEFAULT_SIGMA = 0.3
_BORDER_PX = 1.0  # a box edge within this of the image border counts as truncated


def box_metric_size(box_xyxy, range_m: float, camera_model) -> tuple[float, float]:
    """(width, height) in metres of a box (continuous pixel frame: the image spans [0, W]) at ``range_m``.

    NaN where the range is unusable or the model cannot unproject the box's edge midpoints.
    """
    x1, y1, x2, y2 = (float(v) for v in np.asarray(box_xyxy, dtype=np.float64).reshape(4))
    d = float(range_m)
    if not (math.isfinite(d) and d > 0 and all(math.isfinite(v) for v in (x1, y1, x2, y2))):
        return math.nan, math.nan
    if x2 < x1 or y2 < y1:  # an inverted box is malformed, not small
        return math.nan, math.nan
    cx, cy = 0.5 * (x1 + x2), 0.5 * (y1 + y2)
    # Continuous box coordinates -> calib pixels (centres at integers): minus half a pixel.
    uv = np.array([[x1, cy], [x2, cy], [cx, y1], [cx, y2]], dtype=np.float64) - 0.5
    rays = np.asarray(camera_model.unproject(uv), dtype=np.float64)
    if not np.all(np.isfinite(rays)):
        return math.nan, math.nan
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)

    def extent(r0, r1):
        ang = math.acos(max(-1.0, min(1.0, float(r0 @ r1))))
        return 2.0 * d * math.tan(0.5 * ang)

    return extent(rays[0], rays[1]), extent(rays[2], rays[3])


def _excess(m: float, lo: float, hi: float, tol: float, truncated: bool) -> float:
    if m <= 0:
        return math.inf if not truncated else 0.0
    e = math.log(m / hi) - tol
    if not truncated:
        e = max(e, math.log(lo / m) - tol)
    return max(0.0, e)


def size_score(label, box_xyxy, range_m: float, camera_model, *, tol: float = DEFAULT_TOL,
               sigma: float = DEFAULT_SIGMA, no_range: float = NO_RANGE_SCORE) -> float:
    """g_size in [0, 1] for class ``label`` (name or index), see the module doc."""
    cls = artifact(label)
    w, h = box_metric_size(box_xyxy, range_m, camera_model)
    if not (math.isfinite(w) and math.isfinite(h)):
        return float(no_range)
    a, b, c = sorted(cls.size_m, reverse=True)
    diag = math.sqrt(a * a + b * b + c * c)
    x1, y1, x2, y2 = (float(v) for v in np.asarray(box_xyxy, dtype=np.float64).reshape(4))
    W, H = float(camera_model.width), float(camera_model.height)
    trunc_w = x1 <= _BORDER_PX or x2 >= W - _BORDER_PX
    trunc_h = y1 <= _BORDER_PX or y2 >= H - _BORDER_PX
    (big, t_big), (small, t_small) = sorted([(w, trunc_w), (h, trunc_h)], key=lambda p: -p[0])
    e_big = _excess(big, b, diag, tol, t_big)
    e_small = _excess(small, c, diag, tol, t_small)
    if math.isinf(e_big) or math.isinf(e_small):
        return 0.0
    return float(math.exp(-(e_big * e_big + e_small * e_small) / (2.0 * sigma * sigma)))
