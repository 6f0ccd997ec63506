"""LiDAR range of detection boxes: one scan projected into every camera of the rig in one pass.

The paper's range source: transform the LiDAR points into the camera frame in which the object
was detected, project them to pixels, keep those inside the bounding box and take their mean
distance in the camera frame. Here one numba kernel (``nogil``, one thread) does it for all
cameras at once, in one pass over the scan, chunk by chunk (4096 points, kept in L1/L2):

1. cull, vectorized over the chunk's points, in float32: a copy to structure-of-arrays, then per
   camera the rotation and translation ``T_camera_lidar``, ``z > z_min`` and a frustum test (the
   half-spaces ``x >= x_lo z``... of the image's field of view on the normalized plane, widened by
   a margin, so no division) set one flag bit per camera. Non-finite points and points nearer
   than ``min_range_m`` to the LiDAR are dropped here and counted.
2. project, per camera, over runs of 16-point blocks with any flag (a scan's points come in
   azimuth order, so a camera's points form long runs), vectorized, in float64: the exact
   transform, the camera's distortion (pinhole radial-tangential or equidistant fisheye, from
   ``params_array()``), the fold cull (``r < max_radius``, see calib) and the in-image test; the
   range is ``|P_camera|``.
3. gather: a 32-pixel cell grid per camera lists the boxes over each cell, so a seen point is
   tested only against the few boxes of its cell; (box, range) pairs are appended.
4. estimate, per box, on its ranges (a counting sort makes them contiguous).

Results equal a float64 numpy reference built from ``cv2.projectPoints`` (tests/edge/test_lidar_range.py).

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

import numba
import numpy as np

__all__ = ["RANGE_DTYPE", "ESTIMATORS", "BadScan", "RangeFinder", "RangeReport", "estimate_range"]

RANGE_DTYPE = np.dtype([("range", "f8"), ("n_used", "i4"), ("n_in_box", "i4"), ("spread", "f8")])
ESTIMATORS = ("mean", "median", "percentile", "mode", "cluster")
_EST_ID = {name: i for i, name in enumerate(ESTIMATORS)}

_CHUNK = 4096
_CELL = 32  # px, the box grid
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
@numba.njit(nogil=True, cache=True, error_model="numpy")
def _mean_std(r, lo, hi, b, use_bins):
    """Mean and std of r (optionally only where lo <= b < hi)."""
    n = 0
    s = 0.0
    for k in range(r.shape[0]):
        if not use_bins or (b[k] >= lo and b[k] < hi):
            s += r[k]
            n += 1
    if n == 0:
        return np.nan, 0, np.nan
    m = s / n
    v = 0.0
    for k in range(r.shape[0]):
        if not use_bins or (b[k] >= lo and b[k] < hi):
            d = r[k] - m
            v += d * d
    return m, n, math.sqrt(v / n)


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _estimate(r, est, pct, bin_m, window, frac, min_pts):
    n = r.shape[0]
    dummy = np.empty(0, np.int64)
    if n == 0:
        return np.nan, 0, np.nan
    if est == 0:  # mean
        return _mean_std(r, 0, 0, dummy, False)
    if est == 1 or est == 2:  # median / percentile: all points used
        m, cnt, sd = _mean_std(r, 0, 0, dummy, False)
        q = np.median(r) if est == 1 else np.percentile(r, pct)
        return q, n, sd
    # Window estimators on a histogram of bin_m bins starting at the nearest point.
    rmin = r.min()
    b = np.empty(n, np.int64)
    nb = 0
    for k in range(n):
        b[k] = np.int64(math.floor((r[k] - rmin) / bin_m))
        nb = max(nb, b[k] + 1)
    hist = np.zeros(nb + window, np.int64)
    for k in range(n):
        hist[b[k]] += 1
    # win[s] = points in bins s .. s+window-1, for s in 0 .. nb-1.
    win = np.zeros(nb, np.int64)
    acc = 0
    for k in range(window):
        acc += hist[k]
    for s in range(nb):
        win[s] = acc
        acc += hist[s + window] - hist[s]
    start = -1
    if est == 4:  # cluster: the nearest window dense enough, climbed to its local peak
        need = max(min_pts, np.int64(math.ceil(frac * n)))
        for s in range(nb):
            if win[s] >= need:
                start = s
                break
        if start >= 0:
            while start + 1 < nb and win[start + 1] > win[start]:
                start += 1
    if start < 0:  # mode (or no dense cluster): the densest window, nearest on ties
        start = 0
        for s in range(nb):
            if win[s] > win[start]:
                start = s
    return _mean_std(r, start, start + window, b, True)


def estimate_range(ranges, estimator: str = "cluster", *, percentile: float = 20.0, bin_m: float = 0.2,
                   window_bins: int = 3, cluster_frac: float = 0.25, cluster_min: int = 3):
    """One box's range from its point ranges: ``(range, n_used, spread)`` (see the module doc)."""
    r = np.ascontiguousarray(ranges, dtype=np.float64).reshape(-1)
    r = r[np.isfinite(r)]
    return _estimate(r, _EST_ID[estimator], float(percentile), float(bin_m), int(window_bins),
                     float(cluster_frac), int(cluster_min))


# ---------------------------------------------------------------------------------------------
# The kernel
# ---------------------------------------------------------------------------------------------
@numba.njit(nogil=True, cache=True, error_model="numpy")
def _cull_chunk(pts, i0, n, cull, ncam, min_r2, mask, xb, yb, zb):
    """Stage 1 for points i0..i0+n: bit 0 of mask[k]: finite and far enough; bit c+1: camera c
    may see it. The chunk is first copied to structure-of-arrays so every loop vectorizes."""
    nonfinite = np.int32(0)
    near = np.int32(0)
    inf = np.float32(np.inf)
    for k in range(n):
        x = np.float32(pts[i0 + k, 0])
        y = np.float32(pts[i0 + k, 1])
        z = np.float32(pts[i0 + k, 2])
        xb[k] = x
        yb[k] = y
        zb[k] = z
        r2 = x * x + y * y + z * z  # NaN or inf for a non-finite point (or one beyond 1e19 m)
        nonfinite = np.int32(nonfinite + np.int32(not (r2 < inf)))
        near = np.int32(near + np.int32(r2 < min_r2))
        valid = (r2 >= min_r2) & (r2 < inf)
        mask[k] = np.int32(valid)
        xb[k] = x if valid else np.float32(np.nan)  # so the exact stage never sees it either
    for c in range(ncam):
        p = cull[c]
        r00, r01, r02, r10, r11, r12 = p[0], p[1], p[2], p[3], p[4], p[5]
        r20, r21, r22, t0, t1, t2 = p[6], p[7], p[8], p[9], p[10], p[11]
        xlo, xhi, ylo, yhi, zmin = p[12], p[13], p[14], p[15], p[16]
        bit = np.int32(2 << c)
        for k in range(n):
            x = xb[k]
            y = yb[k]
            z = zb[k]
            Z = r20 * x + r21 * y + r22 * z + t2
            X = r00 * x + r01 * y + r02 * z + t0
            Y = r10 * x + r11 * y + r12 * z + t1
            ok = (Z > zmin) & (X >= xlo * Z) & (X <= xhi * Z) & (Y >= ylo * Z) & (Y <= yhi * Z)
            mask[k] = mask[k] | (np.int32(ok) * bit)
    return nonfinite, near


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _project_list(xs, ys, zs, n, ex, kind, intr, width, height, r2max, zmin, u_out, v_out, rng_out, cell_out, ncx, unseen_cell):
    """Stage 2 for one camera: exact float64 projection of its n listed points.

    Writes u, v (calib pixels), the squared range (the square root is taken only for in-box points)
    and the box-grid cell; rng_out is NaN and cell_out ``unseen_cell`` where the point is not seen.
    Returns the number of points seen.
    """
    inv_cell = 1.0 / _CELL
    n_seen = np.int32(0)
    r00, r01, r02, r10, r11, r12 = ex[0], ex[1], ex[2], ex[3], ex[4], ex[5]
    r20, r21, r22, t0, t1, t2 = ex[6], ex[7], ex[8], ex[9], ex[10], ex[11]
    fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
    d0, d1, d2, d3, d4 = intr[4], intr[5], intr[6], intr[7], intr[8]
    ulo, uhi, vlo, vhi = -0.5, width - 0.5, -0.5, height - 0.5
    if kind == 0:  # pinhole, radial-tangential k1 k2 p1 p2 k3 (as calib and cv2.projectPoints)
        for k in range(n):
            x = np.float64(xs[k])
            y = np.float64(ys[k])
            z = np.float64(zs[k])
            X = r00 * x + r01 * y + r02 * z + t0
            Y = r10 * x + r11 * y + r12 * z + t1
            Z = r20 * x + r21 * y + r22 * z + t2
            iz = 1.0 / Z
            xn = X * iz
            yn = Y * iz
            r2 = xn * xn + yn * yn
            radial = 1.0 + r2 * (d0 + r2 * (d1 + r2 * d4))
            xd = xn * radial + 2.0 * d2 * xn * yn + d3 * (r2 + 2.0 * xn * xn)
            yd = yn * radial + d2 * (r2 + 2.0 * yn * yn) + 2.0 * d3 * xn * yn
            u = fx * xd + cx
            v = fy * yd + cy
            seen = (Z > zmin) & (r2 < r2max) & (u >= ulo) & (u < uhi) & (v >= vlo) & (v < vhi)
            u_out[k] = u
            v_out[k] = v
            rr2 = X * X + Y * Y + Z * Z
            rng_out[k] = rr2 if seen else np.nan
            q = np.int32((v + 0.5) * inv_cell) * np.int32(ncx) + np.int32((u + 0.5) * inv_cell)
            cell_out[k] = q if seen else np.int32(unseen_cell)
            n_seen = np.int32(n_seen + np.int32(seen))
    else:  # equidistant fisheye k1..k4 (as calib and cv2.fisheye.projectPoints)
        for k in range(n):
            x = np.float64(xs[k])
            y = np.float64(ys[k])
            z = np.float64(zs[k])
            X = r00 * x + r01 * y + r02 * z + t0
            Y = r10 * x + r11 * y + r12 * z + t1
            Z = r20 * x + r21 * y + r22 * z + t2
            iz = 1.0 / Z
            xn = X * iz
            yn = Y * iz
            r2 = xn * xn + yn * yn
            r = math.sqrt(r2)
            th = math.atan(r)
            t2_ = th * th
            thd = th * (1.0 + t2_ * (d0 + t2_ * (d1 + t2_ * (d2 + t2_ * d3))))
            scale = thd / r if r > 1e-12 else 1.0
            u = fx * (xn * scale) + cx
            v = fy * (yn * scale) + cy
            seen = (Z > zmin) & (r2 < r2max) & (u >= ulo) & (u < uhi) & (v >= vlo) & (v < vhi)
            u_out[k] = u
            v_out[k] = v
            rr2 = X * X + Y * Y + Z * Z
            rng_out[k] = rr2 if seen else np.nan
            q = np.int32((v + 0.5) * inv_cell) * np.int32(ncx) + np.int32((u + 0.5) * inv_cell)
            cell_out[k] = q if seen else np.int32(unseen_cell)
            n_seen = np.int32(n_seen + np.int32(seen))
    return n_seen


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _grid_cells(boxes, b, width, height, cell, ncx, ncy):
    """Cell range (cx0, cx1, cy0, cy1) covered by box b (continuous frame); cx1 < cx0 if none."""
    x1, y1, x2, y2 = boxes[b, 0], boxes[b, 1], boxes[b, 2], boxes[b, 3]
    if not (x1 < x2 and y1 < y2) or x2 <= 0.0 or y2 <= 0.0 or x1 >= width or y1 >= height:
        return 0, -1, 0, -1  # NaN, empty or outside: no points
    cx0 = int(max(x1, 0.0) // cell)
    cx1 = min(int(min(x2, width) // cell), ncx - 1)
    cy0 = int(max(y1, 0.0) // cell)
    cy1 = min(int(min(y2, height) // cell), ncy - 1)
    return cx0, cx1, cy0, cy1


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _build_grid(boxes, b0, b1, width, height, cell, ncx, ncy):
    """CSR lists of the boxes b0..b1 over each grid cell: (cell_start (ncell+1,), cell_boxes)."""
    ncell = ncx * ncy
    cnt = np.zeros(ncell, np.int64)
    for b in range(b0, b1):
        cx0, cx1, cy0, cy1 = _grid_cells(boxes, b, width, height, cell, ncx, ncy)
        for gy in range(cy0, cy1 + 1):
            for gx in range(cx0, cx1 + 1):
                cnt[gy * ncx + gx] += 1
    cell_start = np.empty(ncell + 1, np.int64)
    acc = 0
    for q in range(ncell):
        cell_start[q] = acc
        acc += cnt[q]
        cnt[q] = cell_start[q]
    cell_start[ncell] = acc
    cell_boxes = np.empty(max(acc, 1), np.int64)
    for b in range(b0, b1):
        cx0, cx1, cy0, cy1 = _grid_cells(boxes, b, width, height, cell, ncx, ncy)
        for gy in range(cy0, cy1 + 1):
            for gx in range(cx0, cx1 + 1):
                q = gy * ncx + gx
                cell_boxes[cnt[q]] = b
                cnt[q] += 1
    return cell_start, cell_boxes


_BLOCK = 16  # stage 2 runs over blocks of this many points in which stage 1 flagged any


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _range_kernel(pts, cull, exact, kinds, intr, sizes, r2max, zmin, min_r2,
                  boxes, box_start, est, pct, bin_m, window, frac, min_pts,
                  mem_box, mem_rng, out_rng, out_used, out_in, out_spread, n_seen):
    ncam = cull.shape[0]
    npts = pts.shape[0]
    nbox = boxes.shape[0]
    # The box grids of all cameras (CSR per camera) and their bounding arrays.
    max_cells = 1
    for c in range(ncam):
        max_cells = max(max_cells, ((sizes[c, 0] + _CELL - 1) // _CELL) * ((sizes[c, 1] + _CELL - 1) // _CELL))
    grid_start = np.zeros((ncam, max_cells + 2), np.int64)  # + an always-empty cell for unseen points
    grid_n = np.zeros(ncam, np.int64)
    grid_ncx = np.zeros(ncam, np.int64)
    grid_ncell = np.zeros(ncam, np.int64)
    total = 0
    starts = []
    lists = []
    for c in range(ncam):
        ncx = (sizes[c, 0] + _CELL - 1) // _CELL
        ncy = (sizes[c, 1] + _CELL - 1) // _CELL
        cs, cb = _build_grid(boxes, box_start[c], box_start[c + 1], np.float64(sizes[c, 0]),
                             np.float64(sizes[c, 1]), np.float64(_CELL), ncx, ncy)
        grid_start[c, : ncx * ncy + 1] = cs
        grid_start[c, ncx * ncy + 1] = cs[ncx * ncy]
        grid_n[c] = cs[ncx * ncy]
        grid_ncx[c] = ncx
        grid_ncell[c] = ncx * ncy
        starts.append(total)
        lists.append(cb)
        total += max(cb.shape[0], 1)
    grid_boxes = np.empty(max(total, 1), np.int64)
    for c in range(ncam):
        cb = lists[c]
        grid_boxes[starts[c] : starts[c] + cb.shape[0]] = cb
    bx1 = boxes[:, 0].copy()
    by1 = boxes[:, 1].copy()
    bx2 = boxes[:, 2].copy()
    by2 = boxes[:, 3].copy()
    # Chunk buffers (stay in L1/L2).
    mask = np.empty(_CHUNK, np.int32)
    blkmask = np.empty(_CHUNK // _BLOCK + 1, np.int32)
    xb = np.empty(_CHUNK, np.float32)
    yb = np.empty(_CHUNK, np.float32)
    zb = np.empty(_CHUNK, np.float32)
    ub = np.empty(_CHUNK, np.float64)
    vb = np.empty(_CHUNK, np.float64)
    rb = np.empty(_CHUNK, np.float64)
    qb = np.empty(_CHUNK, np.int32)
    box_cnt = np.zeros(nbox, np.int64)
    n_mem = 0
    cap = mem_box.shape[0]
    nonfinite = 0
    near = 0
    for c in range(ncam):
        n_seen[c] = 0
    for i0 in range(0, npts, _CHUNK):
        n = min(_CHUNK, npts - i0)
        nf, nr = _cull_chunk(pts, i0, n, cull, ncam, min_r2, mask, xb, yb, zb)
        nonfinite += nf
        near += nr
        nblk = (n + _BLOCK - 1) // _BLOCK
        for blk in range(nblk):  # the OR of each block's flags
            acc_ = np.int32(0)
            for j in range(blk * _BLOCK, min(blk * _BLOCK + _BLOCK, n)):
                acc_ |= mask[j]
            blkmask[blk] = acc_
        for c in range(ncam):
            bit = np.int32(2 << c)
            has_boxes = grid_n[c] > 0
            blk = 0
            while blk < nblk:
                # Skip blocks where stage 1 flagged nothing for this camera; take a run of blocks.
                if blkmask[blk] & bit == 0:
                    blk += 1
                    continue
                b_end = blk + 1
                while b_end < nblk and blkmask[b_end] & bit:
                    b_end += 1
                s = blk * _BLOCK
                e = min(b_end * _BLOCK, n)
                blk = b_end
                # Stage 2 on the run [s, e): exact projection (vectorized).
                m = e - s
                n_seen[c] += _project_list(xb[s:e], yb[s:e], zb[s:e], m, exact[c], kinds[c], intr[c],
                                           sizes[c, 0], sizes[c, 1], r2max[c], zmin, ub, vb, rb, qb, grid_ncx[c],
                                           grid_ncell[c])
                if not has_boxes:
                    continue
                # Stage 3: points in cells with boxes.
                gs = grid_start[c]
                off = starts[c]
                for j in range(m):
                    q = qb[j]  # unseen points sit in the empty sentinel cell
                    e0 = gs[q]
                    e1 = gs[q + 1]
                    if e0 == e1:
                        continue
                    u_ = ub[j] + 0.5  # calib pixel -> continuous box frame
                    v_ = vb[j] + 0.5
                    rk = math.sqrt(rb[j])
                    for t in range(e0, e1):
                        b = grid_boxes[off + t]
                        if (u_ >= bx1[b]) & (u_ < bx2[b]) & (v_ >= by1[b]) & (v_ < by2[b]):
                            if n_mem < cap:
                                mem_box[n_mem] = b
                                mem_rng[n_mem] = rk
                            n_mem += 1
    if n_mem > cap:
        return nonfinite, near, n_mem  # the caller grows the buffers and runs again
    # Stage 4: counting sort by box, then the estimator per box.
    for t in range(n_mem):
        box_cnt[mem_box[t]] += 1
    offs = np.empty(nbox + 1, np.int64)
    acc = 0
    for b in range(nbox):
        offs[b] = acc
        acc += box_cnt[b]
    offs[nbox] = acc
    fill = offs[:nbox].copy()
    sorted_r = np.empty(max(n_mem, 1), np.float64)
    for t in range(n_mem):
        b = mem_box[t]
        sorted_r[fill[b]] = mem_rng[t]
        fill[b] += 1
    for b in range(nbox):
        r = sorted_r[offs[b] : offs[b + 1]]
        val, used, spread = _estimate(r, est, pct, bin_m, window, frac, min_pts)
        out_rng[b] = val
        out_used[b] = used
        out_in[b] = offs[b + 1] - offs[b]
        out_spread[b] = spread
    return nonfinite, near, n_mem


# ---------------------------------------------------------------------------------------------
# The finder
# ---------------------------------------------------------------------------------------------
def _frustum(model, margin: float) -> tuple[float, float, float, float]:
    """Bounds of x/z and y/z over the image (from its border's rays), widened by ``margin``."""
    w, h = model.width, model.height
    t = np.linspace(0.0, 1.0, 129)
    u = np.concatenate([t * w, t * w, np.zeros_like(t), np.full_like(t, w)]) - 0.5
    v = np.concatenate([np.zeros_like(t), np.full_like(t, h), t * h, t * h]) - 0.5
    rays = model.unproject(np.stack([u, v], axis=1))
    rmax = float(model.max_radius)
    lim = rmax if math.isfinite(rmax) else math.inf
    with np.errstate(invalid="ignore", divide="ignore"):
        xn, yn = rays[:, 0] / rays[:, 2], rays[:, 1] / rays[:, 2]
    good = np.isfinite(xn) & np.isfinite(yn)
    if not good.all() or not good.any():
        return -lim, lim, -lim, lim  # part of the border has no ray: bound by the fold radius only
    xlo, xhi, ylo, yhi = xn.min(), xn.max(), yn.min(), yn.max()
    mx = margin * (xhi - xlo) + 1e-3
    my = margin * (yhi - ylo) + 1e-3
    return (max(xlo - mx, -lim), min(xhi + mx, lim), max(ylo - my, -lim), min(yhi + my, lim))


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
        self._cull = np.zeros((ncam, 17), np.float32)
        self._exact = np.zeros((ncam, 12), np.float64)
        self._kinds = np.zeros(ncam, np.int64)
        self._intr = np.zeros((ncam, 9), np.float64)
        self._sizes = np.zeros((ncam, 2), np.int64)
        self._r2max = np.zeros(ncam, np.float64)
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
            xlo, xhi, ylo, yhi = _frustum(model, _CULL_MARGIN)
            self._cull[c, :12] = self._exact[c]
            self._cull[c, 12:16] = (xlo, xhi, ylo, yhi)
            self._cull[c, 16] = self.z_min * 0.99 - 1e-4  # float32 test must not cull what float64 keeps
        self._lock = threading.Lock()
        self._ws = None  # membership buffers, grown on demand and reused

    # -- buffers --------------------------------------------------------------------------------
    def _buffers(self, nmem: int):
        if self._ws is None or nmem > self._ws[0].shape[0]:
            self._ws = (np.empty(nmem, np.int64), np.empty(nmem, np.float64))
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

    def _boxes(self, boxes_per_camera) -> tuple[np.ndarray, np.ndarray]:
        names = self.camera_names
        if isinstance(boxes_per_camera, dict):
            unknown = set(boxes_per_camera) - set(names)
            if unknown:
                raise BadScan(f"boxes for unknown camera(s) {sorted(unknown)}; cameras: {', '.join(names)}")
            seq = [boxes_per_camera.get(n) for n in names]
        else:
            seq = list(boxes_per_camera)
            if len(seq) != len(names):
                raise BadScan(f"got boxes for {len(seq)} cameras, the finder has {len(names)} ({', '.join(names)})")
        arrays = []
        for n, b in zip(names, seq):
            if b is None:
                b = np.zeros((0, 4))
            b = np.asarray(b, dtype=np.float64)
            if b.size == 0:
                b = b.reshape(0, 4)
            if b.ndim != 2 or b.shape[1] != 4:
                raise BadScan(f"camera {n!r}: boxes must be (K, 4) x1 y1 x2 y2, got shape {b.shape}")
            arrays.append(b)
        start = np.zeros(len(names) + 1, np.int64)
        start[1:] = np.cumsum([len(a) for a in arrays])
        return np.ascontiguousarray(np.concatenate(arrays, axis=0)), start

    # -- the call -------------------------------------------------------------------------------
    def measure(self, points, boxes_per_camera) -> RangeReport:
        """Range every box; see the class doc. Raises :class:`BadScan` on unusable input."""
        pts = self._points(points)
        boxes, start = self._boxes(boxes_per_camera)
        nbox = boxes.shape[0]
        out = np.empty(nbox, RANGE_DTYPE)
        rng = np.empty(nbox, np.float64)
        used = np.empty(nbox, np.int32)
        inb = np.empty(nbox, np.int32)
        spread = np.empty(nbox, np.float64)
        n_seen = np.zeros(len(self.camera_names), np.int64)
        min_r2 = np.float32(self.min_range_m * self.min_range_m)
        with self._lock:
            nmem = max(0 if self._ws is None else self._ws[0].shape[0], 2 * pts.shape[0], 1024)
            while True:
                mem_box, mem_rng = self._buffers(nmem)
                nonfinite, near, n_mem = _range_kernel(
                    pts, self._cull, self._exact, self._kinds, self._intr, self._sizes, self._r2max,
                    self.z_min, min_r2, boxes, start, *self._settings,
                    mem_box, mem_rng, rng, used, inb, spread, n_seen)
                if n_mem <= mem_box.shape[0]:
                    break
                nmem = int(n_mem)
        out["range"], out["n_used"], out["n_in_box"], out["spread"] = rng, used, inb, spread
        per_camera = [out[start[c]:start[c + 1]].copy() for c in range(len(self.camera_names))]
        return RangeReport(per_camera, int(pts.shape[0]), int(nonfinite), int(near), n_seen)

    def __call__(self, points, boxes_per_camera) -> list:
        return self.measure(points, boxes_per_camera).per_camera

    def project(self, points) -> list:
        """Per camera, ``(index (M,), uv (M, 2) calib pixels, range (M,))`` of the points it sees."""
        pts = self._points(points)
        res = []
        with self._lock:
            for c in range(len(self.camera_names)):
                sub = _RangeSubset(self, c)
                res.append(sub.run(pts))
        return res


class _RangeSubset:
    """project(): the same stages for one camera, keeping the point indices (numpy, not hot)."""

    def __init__(self, finder: RangeFinder, c: int):
        self.f, self.c = finder, c

    def run(self, pts):
        f, c = self.f, self.c
        n = pts.shape[0]
        xs = np.ascontiguousarray(pts[:, 0], dtype=np.float32)
        ys = np.ascontiguousarray(pts[:, 1], dtype=np.float32)
        zs = np.ascontiguousarray(pts[:, 2], dtype=np.float32)
        u = np.empty(n)
        v = np.empty(n)
        r = np.empty(n)
        q = np.empty(n, np.int32)
        _project_list(xs, ys, zs, n, f._exact[c], f._kinds[c], f._intr[c], f._sizes[c, 0], f._sizes[c, 1],
                      f._r2max[c], f.z_min, u, v, r, q, 1, -1)
        with np.errstate(invalid="ignore", over="ignore"):
            r2 = xs * xs + ys * ys + zs * zs  # float32, as the kernel's stage 1
            keep = np.isfinite(r) & (r2 >= np.float32(f.min_range_m * f.min_range_m))
        idx = np.nonzero(keep)[0]
        return idx, np.stack([u[idx], v[idx]], axis=1), np.sqrt(r[idx])
