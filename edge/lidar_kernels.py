"""The numba kernels of :mod:`edge.lidar`: range estimation over a box's points and the one-pass
projection of a scan into every camera (load, sector cull, project with the float32 error bound
or in float64, box membership, segments of squared ranges). Pure functions of arrays, compiled
``nogil`` with numba's on-disk cache; :class:`edge.lidar.RangeFinder` prepares their inputs and
reads their outputs (the algorithm is described there).
"""

from __future__ import annotations

import math

import numba
import numpy as np

_CHUNK = 4096
_BLOCK = 16  # stage 3 runs over blocks of this many points in which stage 2 flagged any
_SUB = 256  # stage 4 tests boxes against sub-runs of this many points (a multiple of 8)
# ---------------------------------------------------------------------------------------------
# Constants of the kernels
# ---------------------------------------------------------------------------------------------
_F32 = np.float32
_EPS32 = 2.0**-24  # unit roundoff of float32 (round to nearest)

# Layout of a camera's float32 row in ``fast`` (RangeFinder._fast).
_F_R, _F_T = 0, 9  # rotation (row-major) and translation of T_camera_lidar
# the widened frustum (centre and half-width of x/z, then of y/z) and its z limit
_F_XLO, _F_XHI, _F_YLO, _F_YHI, _F_ZC = 12, 13, 14, 15, 16
_F_FX, _F_FY, _F_CX, _F_CY, _F_K1, _F_K2, _F_P1, _F_P2, _F_K3 = 17, 18, 19, 20, 21, 22, 23, 24, 25
_F_A, _F_B, _F_AR, _F_BR, _F_CZ = 26, 27, 28, 29, 30  # the error bound (see _fast_bounds)
_F_ZLO, _F_ZHI, _F_R2LO, _F_R2HI, _F_UHI, _F_VHI = 31, 32, 33, 34, 35, 36  # z_min, r2max rounded; image centre
_NF = 37


@numba.njit(nogil=True, cache=True, error_model="numpy", fastmath={"reassoc"})
def _sums(r, b, lo, hi, use_bins, m):
    """(count, sum of r, sum of (r - m)^2) over r, optionally only where lo <= b < hi. Sums may be
    reassociated (vectorized): the order changes the result by ~1e-16 relative."""
    n = 0
    s = 0.0
    v = 0.0
    if use_bins:
        for k in range(r.shape[0]):
            sel = (b[k] >= lo) & (b[k] < hi)
            x = r[k]
            d = x - m
            n += np.int64(sel)
            s += x if sel else 0.0
            v += d * d if sel else 0.0
    else:
        for k in range(r.shape[0]):
            x = r[k]
            d = x - m
            s += x
            v += d * d
        n = r.shape[0]
    return n, s, v


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _min_max(r):
    """Smallest and largest of r (finite values)."""
    n = r.shape[0]
    lo0 = lo1 = lo2 = lo3 = hi0 = hi1 = hi2 = hi3 = r[0]
    n4 = n - n % 4
    for k in range(0, n4, 4):  # four chains: the loop is latency-bound otherwise
        a, b, c, d = r[k], r[k + 1], r[k + 2], r[k + 3]
        lo0 = a if a < lo0 else lo0
        lo1 = b if b < lo1 else lo1
        lo2 = c if c < lo2 else lo2
        lo3 = d if d < lo3 else lo3
        hi0 = a if a > hi0 else hi0
        hi1 = b if b > hi1 else hi1
        hi2 = c if c > hi2 else hi2
        hi3 = d if d > hi3 else hi3
    for k in range(n4, n):
        x = r[k]
        lo0 = x if x < lo0 else lo0
        hi0 = x if x > hi0 else hi0
    return min(min(lo0, lo1), min(lo2, lo3)), max(max(hi0, hi1), max(hi2, hi3))


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _mean_std(r, lo, hi, b, use_bins):
    """Mean and std of r (optionally only where lo <= b < hi): two passes, as numpy."""
    n, s, _ = _sums(r, b, lo, hi, use_bins, 0.0)
    if n == 0:
        return np.nan, 0, np.nan
    m = s / n
    _, _, v = _sums(r, b, lo, hi, use_bins, m)
    return m, n, math.sqrt(v / n)


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _estimate(r, est, pct, bin_m, window, frac, min_pts, bins, hist):
    """One box: (range, n_used, spread). bins (>= n int32) and hist (int64) are work buffers; a
    larger hist is allocated when the box's span needs one."""
    n = r.shape[0]
    if n == 0:
        return np.nan, 0, np.nan
    if est == 0:  # mean
        return _mean_std(r, 0, 0, bins, False)
    if est == 1 or est == 2:  # median / percentile: all points used
        m, cnt, sd = _mean_std(r, 0, 0, bins, False)
        q = np.median(r) if est == 1 else np.percentile(r, pct)
        return q, n, sd
    # Window estimators on a histogram of bin_m bins starting at the nearest point:
    # bin = floor((r - rmin) / bin_m), as int32 (x >= 0, so truncation is floor).
    rmin, rmax = _min_max(r)
    top = (rmax - rmin) / bin_m  # the largest bin's value (the division is monotonic)
    if not (top < 1e9):
        return _estimate_wide(r, est, bin_m, window, frac, min_pts)
    nb = np.int64(top) + 1
    b = bins[:n]
    for k in range(n):
        b[k] = np.int32((r[k] - rmin) / bin_m)
    # Four interleaved histograms: consecutive points often share a bin, and one counter would
    # make every increment wait for the previous one.
    stride = nb + window
    if hist.shape[0] < 4 * stride:
        hist = np.zeros(4 * stride, np.int64)
    else:
        hist[: 4 * stride] = 0
    n4 = n - n % 4
    for k in range(0, n4, 4):
        hist[b[k]] += 1
        hist[stride + b[k + 1]] += 1
        hist[2 * stride + b[k + 2]] += 1
        hist[3 * stride + b[k + 3]] += 1
    for k in range(n4, n):
        hist[b[k]] += 1
    for q in range(stride):
        hist[q] += hist[stride + q] + hist[2 * stride + q] + hist[3 * stride + q]
    start = _pick_window(hist, nb, n, est, window, frac, min_pts)
    return _mean_std(r, start, start + window, b, True)


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _pick_window(hist, nb, n, est, window, frac, min_pts):
    """The window's first bin from the histogram (hist[nb:nb + window] are zeros)."""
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
    return start


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _estimate_wide(r, est, bin_m, window, frac, min_pts):
    """The window estimators for a box whose points span more than 1e9 bins (int64 bins)."""
    n = r.shape[0]
    rmin = r.min()
    b = np.empty(n, np.int64)
    nb = 0
    for k in range(n):
        b[k] = np.int64(math.floor((r[k] - rmin) / bin_m))
        nb = max(nb, b[k] + 1)
    hist = np.zeros(nb + window, np.int64)
    for k in range(n):
        hist[b[k]] += 1
    start = _pick_window(hist, nb, n, est, window, frac, min_pts)
    return _mean_std(r, start, start + window, b, True)


@numba.njit(nogil=True, cache=True, error_model="numpy", inline="always")
def _point64(x, y, z, ex, kind, intr, width, height, r2max, zmin):
    """The exact float64 projection of one point (float32 coordinates): (seen, u, v, squared range).

    The definition of "seen" and of the pixel (u, v) every fast path must reproduce."""
    X = ex[0] * x + ex[1] * y + ex[2] * z + ex[9]
    Y = ex[3] * x + ex[4] * y + ex[5] * z + ex[10]
    Z = ex[6] * x + ex[7] * y + ex[8] * z + ex[11]
    fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
    d0, d1, d2, d3, d4 = intr[4], intr[5], intr[6], intr[7], intr[8]
    iz = 1.0 / Z
    xn = X * iz
    yn = Y * iz
    r2 = xn * xn + yn * yn
    if kind == 0:  # pinhole, radial-tangential k1 k2 p1 p2 k3 (as calib and cv2.projectPoints)
        radial = 1.0 + r2 * (d0 + r2 * (d1 + r2 * d4))
        xd = xn * radial + 2.0 * d2 * xn * yn + d3 * (r2 + 2.0 * xn * xn)
        yd = yn * radial + d2 * (r2 + 2.0 * yn * yn) + 2.0 * d3 * xn * yn
    else:  # equidistant fisheye k1..k4 (as calib and cv2.fisheye.projectPoints)
        r = math.sqrt(r2)
        th = math.atan(r)
        t2_ = th * th
        thd = th * (1.0 + t2_ * (d0 + t2_ * (d1 + t2_ * (d2 + t2_ * d3))))
        scale = thd / r if r > 1e-12 else 1.0
        xd = xn * scale
        yd = yn * scale
    u = fx * xd + cx
    v = fy * yd + cy
    seen = (Z > zmin) & (r2 < r2max) & (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)
    return seen, u, v, X * X + Y * Y + Z * Z


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _load_chunk(flat, i0, n, min_r2, xs, ys, zs):
    """Stage 1: points i0..i0+n of the flat (N*3) scan to structure-of-arrays float32.

    Non-finite points and points nearer than min_r2 get x = NaN (so no later test passes) and are
    counted."""
    nonfinite = np.int32(0)
    near = np.int32(0)
    inf = _F32(np.inf)
    nan = _F32(np.nan)
    src = flat[3 * i0 : 3 * (i0 + n)]
    for k in range(n):
        x = src[3 * k]
        y = src[3 * k + 1]
        z = src[3 * k + 2]
        r2 = x * x + y * y + z * z  # NaN or inf for a non-finite point (or one beyond 1e19 m)
        fin = r2 < inf
        nonfinite = np.int32(nonfinite + np.int32(not fin))
        near = np.int32(near + np.int32(r2 < min_r2))
        xs[k] = x if fin & (r2 >= min_r2) else nan
        ys[k] = y
        zs[k] = z
    return nonfinite, near


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _prep_chunk(xs, ys, zs, n, t_max, rho2_min, ss, az):
    """ss = |x| + |y| + |z| + t_max (the scale of the float32 rounding errors) and az, the azimuth
    around the LiDAR's z axis as a "diamond angle" (monotonic in the angle, in [0, 4), no
    trigonometry); -100 for points nearer the axis than rho_min (every camera tests them), NaN
    for invalid points."""
    zero = _F32(0.0)
    two = _F32(2.0)
    four = _F32(4.0)
    all_cams = _F32(-100.0)
    for k in range(n):
        x = xs[k]
        y = ys[k]
        ax = abs(x)
        ay = abs(y)
        ss[k] = ax + ay + abs(zs[k]) + t_max
        t = y / (ax + ay)
        p = (t if y >= zero else four + t) if x >= zero else two - t
        az[k] = all_cams if x * x + y * y < rho2_min else p


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _sector_flags(az, n, sect, fl):
    """Stage 2: bit c of fl[k] if camera c may see point k: its azimuth lies in lo .. lo + width
    (mod 4; _sector), or it is near the axis (az = -100: d < 0 always passes)."""
    zero = _F32(0.0)
    four = _F32(4.0)
    for k in range(n):
        fl[k] = np.uint8(0)
    for c in range(sect.shape[0]):
        lo = sect[c, 0]
        width = sect[c, 1]
        bit = np.uint8(1 << c)
        for k in range(n):
            d = az[k] - lo
            d = d + four if d < zero else d
            fl[k] = fl[k] | (np.uint8(d <= width) * bit)


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _block_flags(fl, nblk, blk):
    """The OR of each 16-point block's flags (fl's length is a multiple of 16)."""
    w = fl.view(np.uint64)
    for b in range(nblk):
        a = w[2 * b] | w[2 * b + 1]
        a |= a >> np.uint64(32)
        a |= a >> np.uint64(16)
        a |= a >> np.uint64(8)
        blk[b] = np.uint8(a & np.uint64(0xFF))


@numba.njit(nogil=True, cache=True, error_model="numpy", fastmath={"contract"})
def _project_fast(xs, ys, zs, ss, s, e, p, ul, uh, vl, vh, st):
    """Stage 3 for points s..e, float32 with a proven error bound (pinhole cameras; _fast_bounds).

    Per point: the cull's frustum test on the normalized plane (outside: not seen), the
    projection (u, v) and its bound E (px) on |u - u64| and |v - v64| (and the same bounds for z
    and r^2), stored as the interval [ul, uh] x [vl, vh] of the continuous-frame pixel
    (u + 0.5, v + 0.5). st = 1: surely seen; 2: the bound cannot decide (within E of an image
    edge, of the near plane or of the fold radius): the float64 path decides; 0: surely not seen.
    Contracting a * b + c into one rounding only tightens the bound. Returns the number of surely
    seen points."""
    r00, r01, r02, r10, r11, r12 = p[0], p[1], p[2], p[3], p[4], p[5]
    r20, r21, r22, t0, t1, t2 = p[6], p[7], p[8], p[9], p[10], p[11]
    fcx, fhx, fcy, fhy, zc = p[_F_XLO], p[_F_XHI], p[_F_YLO], p[_F_YHI], p[_F_ZC]
    fx, fy, cx, cy = p[_F_FX], p[_F_FY], p[_F_CX], p[_F_CY]
    k1, k2, p1, p2, k3 = p[_F_K1], p[_F_K2], p[_F_P1], p[_F_P2], p[_F_K3]
    A, B, Ar, Br, cz = p[_F_A], p[_F_B], p[_F_AR], p[_F_BR], p[_F_CZ]
    zlo, zhi, r2lo, r2hi, iu, iv = p[_F_ZLO], p[_F_ZHI], p[_F_R2LO], p[_F_R2HI], p[_F_UHI], p[_F_VHI]
    hu = iu + _F32(0.5)
    hv = iv + _F32(0.5)
    one = _F32(1.0)
    two = _F32(2.0)
    half = _F32(0.5)
    n_sure = np.int32(0)
    for k in range(np.uint64(s), np.uint64(e)):  # unsigned: no negative-index handling
        x = xs[k]
        y = ys[k]
        z = zs[k]
        X = r00 * x + r01 * y + r02 * z + t0
        Y = r10 * x + r11 * y + r12 * z + t1
        Z = r20 * x + r21 * y + r22 * z + t2
        iz = one / Z
        xn = X * iz
        yn = Y * iz
        inF = (Z > zc) & (abs(xn - fcx) <= fhx) & (abs(yn - fcy) <= fhy)
        r2 = xn * xn + yn * yn
        rad = one + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = xn * rad + two * p1 * xn * yn + p2 * (r2 + two * xn * xn)
        yd = yn * rad + p1 * (r2 + two * yn * yn) + two * p2 * xn * yn
        u = fx * xd + cx
        v = fy * yd + cy
        s_ = ss[k]
        w = s_ * iz
        E = A * w + B
        eZ = cz * s_
        eR = Ar * w + Br
        # Distance outside the image (< 0 inside): u in [-0.5, W - 0.5), v likewise.
        dimg = max(abs(u - iu) - hu, abs(v - iv) - hv)
        sure = inF & (Z - eZ > zhi) & (r2 + eR < r2lo) & (dimg < -E)
        out = (~inF) | (Z + eZ <= zlo) | (r2 - eR >= r2hi) | (dimg > E)
        uc = u + half
        vc = v + half
        ul[k] = uc - E
        uh[k] = uc + E
        vl[k] = vc - E
        vh[k] = vc + E
        st[k] = np.uint8(sure) | (np.uint8(not (sure | out)) << np.uint8(1))
        n_sure = np.int32(n_sure + np.int32(sure))
    return n_sure


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _project_exact(xs, ys, zs, s, e, ex, kind, intr, width, height, r2max, zmin, e32, ul, uh, vl, vh, st):
    """Stage 3 for points s..e, exact float64 (fisheye cameras, and pinholes the float32 bound
    does not suit). st = 1 for seen points, else 0; [ul, uh] x [vl, vh]: the float64 pixel
    rounded to float32, +- e32 (which covers that rounding). Returns the points seen."""
    n_seen = 0
    for k in range(np.uint64(s), np.uint64(e)):  # unsigned: no negative-index handling
        seen, u, v, _ = _point64(np.float64(xs[k]), np.float64(ys[k]), np.float64(zs[k]), ex, kind, intr,
                                 width, height, r2max, zmin)
        uc = _F32(u + 0.5)
        vc = _F32(v + 0.5)
        ul[k] = uc - e32
        uh[k] = uc + e32
        vl[k] = vc - e32
        vh[k] = vc + e32
        st[k] = np.uint8(seen)
        n_seen += np.int64(seen)
    return n_seen


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _sub_rects(ul, uh, vl, vh, st, s, e, rects):
    """rects[i] = integer bounds (x0, x1, y0, y1) around the pixel intervals of the surely seen
    points (st = 1) of the i-th _SUB points from s (empty: x0 > x1). Truncation rounds towards
    zero and the intervals lie above -1, so -1 / +1 keeps the bounds outside."""
    big = np.int32(1 << 30)
    nbig = np.int32(-(1 << 30))
    one = np.int32(1)
    for i in range((e - s + _SUB - 1) // _SUB):
        x0 = big
        y0 = big
        x1 = nbig
        y1 = nbig
        for k in range(np.uint64(s + i * _SUB), np.uint64(min(s + i * _SUB + _SUB, e))):
            sure = st[k] == 1
            x0 = min(x0, np.int32(np.int32(ul[k]) - one) if sure else big)
            x1 = max(x1, np.int32(np.int32(uh[k]) + one) if sure else nbig)
            y0 = min(y0, np.int32(np.int32(vl[k]) - one) if sure else big)
            y1 = max(y1, np.int32(np.int32(vh[k]) + one) if sure else nbig)
        rects[i, 0] = x0
        rects[i, 1] = x1
        rects[i, 2] = y0
        rects[i, 3] = y1


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _box_flags(ul, uh, vl, vh, st, s, e, bf, bi, flags):
    """Box bi against points s..e, vectorized: flags[k - s] bit 0 = in the box (the point's whole
    pixel interval is), bit 1 = undecided (the interval straddles an edge: the float64 pixel
    decides). bf: each box's edges rounded to float32 up and down (_box_f32). Returns the OR of
    the flags."""
    x1u, x1d, x2u, x2d = bf[bi, 0], bf[bi, 1], bf[bi, 2], bf[bi, 3]
    y1u, y1d, y2u, y2d = bf[bi, 4], bf[bi, 5], bf[bi, 6], bf[bi, 7]
    acc = np.uint8(0)
    for k in range(np.uint64(s), np.uint64(e)):  # unsigned: no negative-index handling
        a = ul[k]
        b = uh[k]
        c = vl[k]
        d = vh[k]
        sure = st[k] == 1
        inside = (a >= x1u) & (b < x2d) & (c >= y1u) & (d < y2d)
        out = (b < x1d) | (a >= x2u) | (d < y1d) | (c >= y2u)
        f_ = np.uint8(sure & inside) | (np.uint8(sure & ~(inside | out)) << np.uint8(1))
        flags[k - np.uint64(s)] = f_
        acc = np.uint8(acc | f_)
    return acc


@numba.njit(nogil=True, cache=True, error_model="numpy", inline="always")
def _range2(x, y, z, ex):
    """Squared range in the camera frame, float64 (as _point64)."""
    X = ex[0] * x + ex[1] * y + ex[2] * z + ex[9]
    Y = ex[3] * x + ex[4] * y + ex[5] * z + ex[10]
    Z = ex[6] * x + ex[7] * y + ex[8] * z + ex[11]
    return X * X + Y * Y + Z * Z


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _pixel64(x, y, z, ex, kind, intr, width, height, r2max, zmin):
    """The exact float64 pixel (continuous frame), not inlined: callers compiled with contraction
    still get _point64's uncontracted arithmetic."""
    _, u, v, _ = _point64(x, y, z, ex, kind, intr, width, height, r2max, zmin)
    return u + 0.5, v + 0.5


_BYTE_INDEX = np.uint64(0x0001020304050607)  # (2**(8j) * this) >> 56 == j


@numba.njit(nogil=True, cache=True, error_model="numpy", fastmath={"contract"})
def _emit(flags, s, e, box, xs, ys, zs, ex, kind, intr, width, height, r2max, zmin, mem_rng, n_mem):
    """Append the squared ranges of points s..e flagged in box (its float64 edges); undecided ones
    (bit 1) take the float64 pixel. Words of 8 flags: all zero are skipped, the set bytes of the
    others visited directly (lowest set bit, its byte by one multiplication). Ranges may use
    fused multiply-adds (~1e-16 relative); the pixel test does not. Returns the new n_mem
    (counting beyond the buffer, which then holds only what fits)."""
    u64 = np.uint64
    cap = u64(mem_rng.shape[0])
    nm = u64(n_mem)
    m = u64(e - s)
    s_ = u64(s)
    words = flags.view(np.uint64)
    x1, y1, x2, y2 = box[0], box[1], box[2], box[3]
    e00, e01, e02, e03, e04, e05 = ex[0], ex[1], ex[2], ex[3], ex[4], ex[5]
    e06, e07, e08, e09, e10, e11 = ex[6], ex[7], ex[8], ex[9], ex[10], ex[11]
    for wi in range(u64(0), (m + u64(7)) >> u64(3)):
        bits = words[wi]
        if bits == 0:
            continue
        k0 = s_ + (wi << u64(3))
        if bits & u64(0x0202020202020202):  # an undecided point: byte by byte
            for j in range(wi << u64(3), min((wi << u64(3)) + u64(8), m)):
                f_ = flags[j]
                if f_ == 0:
                    continue
                k = s_ + j
                x = np.float64(xs[k])
                y = np.float64(ys[k])
                z = np.float64(zs[k])
                if f_ & np.uint8(2):
                    U, V = _pixel64(x, y, z, ex, kind, intr, width, height, r2max, zmin)
                    if not ((U >= x1) & (U < x2) & (V >= y1) & (V < y2)):
                        continue
                if nm < cap:
                    mem_rng[nm] = _range2(x, y, z, ex)
                nm += u64(1)
            continue
        while bits:
            low = bits & (~bits + u64(1))
            bits ^= low
            k = k0 + ((low * _BYTE_INDEX) >> u64(56))
            x = np.float64(xs[k])
            y = np.float64(ys[k])
            z = np.float64(zs[k])
            X = e00 * x + e01 * y + e02 * z + e09
            Y = e03 * x + e04 * y + e05 * z + e10
            Z = e06 * x + e07 * y + e08 * z + e11
            if nm < cap:
                mem_rng[nm] = X * X + Y * Y + Z * Z  # as _range2, with the transform in registers
            nm += u64(1)
    return np.int64(nm)


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _undecided(st, s, e, xs, ys, zs, ex, kind, intr, width, height, r2max, zmin, boxes, b0, b1, mem_rng, n_mem,
               seg, n_seg):
    """Points s..e the bound could not decide (st = 2; s is a multiple of 8): the float64
    projection decides whether each is seen, then every box of the camera exactly; each
    membership is a segment of its own. Returns (n_mem, n_seg, points seen)."""
    cap = mem_rng.shape[0]
    seen_n = 0
    words = st.view(np.uint64)
    for wi in range(s >> 3, (e + 7) >> 3):
        if words[wi] & np.uint64(0x0202020202020202) == 0:
            continue
        for k in range(max(wi << 3, s), min((wi << 3) + 8, e)):
            if st[k] != 2:
                continue
            seen, U, V, r2 = _point64(np.float64(xs[k]), np.float64(ys[k]), np.float64(zs[k]), ex, kind, intr,
                                      width, height, r2max, zmin)
            if not seen:
                continue
            seen_n += 1
            U += 0.5
            V += 0.5
            for b in range(b0, b1):
                if (U >= boxes[b, 0]) & (U < boxes[b, 2]) & (V >= boxes[b, 1]) & (V < boxes[b, 3]):
                    if n_mem < cap:
                        mem_rng[n_mem] = r2
                    if n_seg < seg.shape[0]:
                        seg[n_seg, 0] = b
                        seg[n_seg, 1] = n_mem
                        seg[n_seg, 2] = 1
                    n_mem += 1
                    n_seg += 1
    return n_mem, n_seg, seen_n


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _box_f32(boxes):
    """Each box's edges as float32 rounded up and down (x1u x1d x2u x2d y1u y1d y2u y2d); an empty,
    NaN or inverted box gets edges no interval passes (never in, never undecided)."""
    out = np.empty((boxes.shape[0], 8), np.float32)
    inf = _F32(np.inf)
    for b in range(boxes.shape[0]):
        for j in range(2):  # x then y
            lo = boxes[b, j]
            hi = boxes[b, j + 2]
            if not (lo < hi):
                out[b, 4 * j : 4 * j + 4] = inf
                continue
            for i, e_ in ((0, lo), (2, hi)):
                f = _F32(e_)
                fu = f if np.float64(f) >= e_ else np.nextafter(f, inf)
                fd = f if np.float64(f) <= e_ else np.nextafter(f, -inf)
                out[b, 4 * j + i] = fu
                out[b, 4 * j + i + 1] = fd
    return out


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _range_kernel(flat, npts, min_r2, t_max, rho2_min, sect, fast, use_fast, exact, kinds, intr, sizes, r2max, zmin,
                  e32, boxes, box_start, est, pct, bin_m, window, frac, min_pts,
                  xs, ys, zs, ss, az, fl, blk, ul, uh, vl, vh, st,
                  mem_rng, sorted_r, seg, out, n_seen):
    ncam = sizes.shape[0]
    nbox = boxes.shape[0]
    box_f32 = _box_f32(boxes)
    rects = np.empty((_CHUNK // _SUB + 1, 4), np.int32)
    flags = np.zeros(_CHUNK, np.uint8)
    n_mem = 0
    n_seg = 0
    nonfinite = 0
    near = 0
    for c in range(ncam):
        n_seen[c] = 0
    for i0 in range(0, npts, _CHUNK):
        n = min(_CHUNK, npts - i0)
        nf, nr = _load_chunk(flat, i0, n, min_r2, xs, ys, zs)
        nonfinite += nf
        near += nr
        n16 = (n + _BLOCK - 1) // _BLOCK * _BLOCK
        for k in range(n, n16):  # pad the last block: never seen
            xs[k] = np.nan
            ys[k] = 0.0
            zs[k] = 0.0
        _prep_chunk(xs, ys, zs, n16, t_max, rho2_min, ss, az)
        _sector_flags(az, n16, sect, fl)
        nblk = n16 // _BLOCK
        _block_flags(fl, nblk, blk)
        for c in range(ncam):
            bit = np.uint8(1 << c)
            W = np.float64(sizes[c, 0])
            H = np.float64(sizes[c, 1])
            blk_i = 0
            while blk_i < nblk:
                # Skip blocks no point of which may be seen by this camera; take a run of blocks.
                if blk[blk_i] & bit == 0:
                    blk_i += 1
                    continue
                b_end = blk_i + 1
                while b_end < nblk and blk[b_end] & bit:
                    b_end += 1
                s = blk_i * _BLOCK
                e = b_end * _BLOCK
                blk_i = b_end
                if use_fast[c]:
                    n_seen[c] += _project_fast(xs, ys, zs, ss, s, e, fast[c], ul, uh, vl, vh, st)
                else:
                    n_seen[c] += _project_exact(xs, ys, zs, s, e, exact[c], kinds[c], intr[c], W, H, r2max[c], zmin,
                                                e32[c], ul, uh, vl, vh, st)
                # Stage 4: each box against the points of the sub-runs (_SUB points) whose rectangle
                # of surely seen points it overlaps, vectorized; then the undecided points against
                # every box of the camera.
                nsub = (e - s + _SUB - 1) // _SUB
                _sub_rects(ul, uh, vl, vh, st, s, e, rects)
                rx0, rx1, ry0, ry1 = rects[0, 0], rects[0, 1], rects[0, 2], rects[0, 3]
                for i in range(1, nsub):  # the run's rectangle
                    rx0 = min(rx0, rects[i, 0])
                    rx1 = max(rx1, rects[i, 1])
                    ry0 = min(ry0, rects[i, 2])
                    ry1 = max(ry1, rects[i, 3])
                for b in range(box_start[c], box_start[c + 1]):
                    bx1, by1, bx2, by2 = boxes[b, 0], boxes[b, 1], boxes[b, 2], boxes[b, 3]
                    if not ((bx2 > rx0) & (bx1 < rx1) & (by2 > ry0) & (by1 < ry1)):
                        continue
                    i = 0
                    while i < nsub:
                        if not ((bx2 > rects[i, 0]) & (bx1 < rects[i, 1]) & (by2 > rects[i, 2]) & (by1 < rects[i, 3])):
                            i += 1
                            continue
                        i1 = i + 1
                        while i1 < nsub and ((bx2 > rects[i1, 0]) & (bx1 < rects[i1, 1]) & (by2 > rects[i1, 2])
                                             & (by1 < rects[i1, 3])):
                            i1 += 1
                        s2 = s + i * _SUB
                        e2 = min(s + i1 * _SUB, e)
                        i = i1
                        if _box_flags(ul, uh, vl, vh, st, s2, e2, box_f32, b, flags) == 0:
                            continue
                        n0 = n_mem
                        n_mem = _emit(flags, s2, e2, boxes[b], xs, ys, zs, exact[c], kinds[c], intr[c], W, H,
                                      r2max[c], zmin, mem_rng, n_mem)
                        if n_mem > n0:
                            if n_seg < seg.shape[0]:
                                seg[n_seg, 0] = b
                                seg[n_seg, 1] = n0
                                seg[n_seg, 2] = n_mem - n0
                            n_seg += 1
                if use_fast[c]:
                    n_mem, n_seg, extra = _undecided(st, s, e, xs, ys, zs, exact[c], kinds[c], intr[c], W, H, r2max[c],
                                                     zmin, boxes, box_start[c], box_start[c + 1], mem_rng, n_mem,
                                                     seg, n_seg)
                    n_seen[c] += extra
    if n_mem > mem_rng.shape[0] or n_seg > seg.shape[0]:
        return nonfinite, near, n_mem, n_seg  # the caller grows the buffers and runs again
    # Stage 5: the segments (box, start, length) of memberships to one run of ranges per box
    # (square roots taken on the way), then the estimator per box.
    offs = np.zeros(nbox + 1, np.int64)
    for i in range(n_seg):
        offs[seg[i, 0] + 1] += seg[i, 2]
    for b in range(nbox):
        offs[b + 1] += offs[b]
    fill = offs[:nbox].copy()
    for i in range(n_seg):
        b = seg[i, 0]
        src = mem_rng[seg[i, 1] : seg[i, 1] + seg[i, 2]]
        dst = sorted_r[fill[b] : fill[b] + seg[i, 2]]
        for t in range(seg[i, 2]):
            dst[t] = math.sqrt(src[t])  # memberships carry squared ranges
        fill[b] += seg[i, 2]
    most = 0
    for b in range(nbox):
        most = max(most, offs[b + 1] - offs[b])
    bins = np.empty(most, np.int32)
    hist = np.zeros(1024, np.int64)
    for b in range(nbox):
        r = sorted_r[offs[b] : offs[b + 1]]
        val, used, spread = _estimate(r, est, pct, bin_m, window, frac, min_pts, bins, hist)
        out[b].range = val
        out[b].n_used = used
        out[b].n_in_box = offs[b + 1] - offs[b]
        out[b].spread = spread
    return nonfinite, near, n_mem, n_seg


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _project_list(xs, ys, zs, n, ex, kind, intr, width, height, r2max, zmin, u_out, v_out, rng_out):
    """project(): the exact float64 projection of n points; rng_out is NaN where not seen."""
    for k in range(n):
        seen, u, v, rr2 = _point64(np.float64(xs[k]), np.float64(ys[k]), np.float64(zs[k]), ex, kind, intr,
                                   width, height, r2max, zmin)
        u_out[k] = u
        v_out[k] = v
        rng_out[k] = math.sqrt(rr2) if seen else np.nan


# ---------------------------------------------------------------------------------------------
# The finder
# ---------------------------------------------------------------------------------------------
