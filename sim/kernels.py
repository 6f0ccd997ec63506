"""Every numba kernel of the synthetic world, in one module (``nogil``, ``cache``).

They live together on purpose: numba reuses a cached kernel after checking only the source
file that defines it, and these kernels inline one another (the noise lookups into the passage
trace, the trace and the primitive tests into the render passes, the LiDAR sweep and the sparse
casts). With all of them in this file, any edit here invalidates every dependent cache entry.

The world has two kinds of geometry:

* **The passage**: a polyline centreline on the floor plane ``z = 0`` cut into straight segments;
  each segment extrudes one cross-section along its axis and meets its neighbours at mitred
  joints (the bisector planes). A ray starts in the segment that holds its origin, leaves the
  cross-section (a wall, the floor, the roof) or crosses a joint into the next segment, like
  portals; the two ends of the passage are rock faces. Cross-sections: a mine drift (a rectangle
  ``|y| <= a, 0 <= z <= hw`` with a flat roof or an elliptic arch of rise ``b`` on top) and a cave
  (a tube around a centre at height ``zc``, its radius varying with noise along and around the
  axis, cut by a floor at ``z = 0``). Walls are displaced by fractal noise (rough rock) with one
  parallax correction step; their shading normal follows the noise gradient.
* **Primitives** (boxes, ellipsoids, capped cylinders, capsules, half-ellipsoid domes, truncated
  cones) in their own local frames: artifacts, distractors, rocks, pillars, rails, pipes.
  Per frame, their bounding spheres are binned into tiles of the ray grid (a cone per tile,
  computed from the sensor's real rays, so any lens distortion is handled); a ray then tests
  only its tile's primitives, nearest first.

Distances along a ray are in metres; direction vectors are unit length. Also here: the noise
table lookups, a counter-based hash (splitmix64: the LiDAR's range noise and dropouts depend only
on (seed, ray)), the shading passes of the renderer and its sensor, the LiDAR sweep and the
brute-force sparse cast.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

# fast math without 'nnan'/'ninf': the kernels rely on NaN rays and infinite distances
FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}


@nb.njit(nogil=True, cache=True, fastmath=FASTMATH, inline="always")
def tex_lookup(tex, s, u, inv_cell):
    """Bilinear, wrapping lookup of all four channels at (s, u) metres (``inv_cell`` = 1 / cell
    size); gradients per metre. The table's sides must be powers of two."""
    m0 = tex.shape[0] - 1
    m1 = tex.shape[1] - 1
    fi = s * inv_cell
    fj = u * inv_cell
    i0f = math.floor(fi)
    j0f = math.floor(fj)
    a = fi - i0f
    b = fj - j0f
    i0 = int(i0f) & m0
    j0 = int(j0f) & m1
    i1 = (i0 + 1) & m0
    j1 = (j0 + 1) & m1
    w00 = (1.0 - a) * (1.0 - b)
    w01 = (1.0 - a) * b
    w10 = a * (1.0 - b)
    w11 = a * b
    d = w00 * tex[i0, j0, 0] + w01 * tex[i0, j1, 0] + w10 * tex[i1, j0, 0] + w11 * tex[i1, j1, 0]
    gs = w00 * tex[i0, j0, 1] + w01 * tex[i0, j1, 1] + w10 * tex[i1, j0, 1] + w11 * tex[i1, j1, 1]
    gu = w00 * tex[i0, j0, 2] + w01 * tex[i0, j1, 2] + w10 * tex[i1, j0, 2] + w11 * tex[i1, j1, 2]
    al = w00 * tex[i0, j0, 3] + w01 * tex[i0, j1, 3] + w10 * tex[i1, j0, 3] + w11 * tex[i1, j1, 3]
    return d, gs * inv_cell, gu * inv_cell, al


@nb.njit(nogil=True, cache=True, fastmath=FASTMATH, inline="always")
def profile_lookup(prof, s, inv_cell):
    """Linear, wrapping lookup of the 1D profile at s metres: (value, d/ds per metre)."""
    m = prof.shape[0] - 1
    fi = s * inv_cell
    i0f = math.floor(fi)
    a = fi - i0f
    i0 = int(i0f) & m
    i1 = (i0 + 1) & m
    v = (1.0 - a) * prof[i0, 0] + a * prof[i1, 0]
    g = (1.0 - a) * prof[i0, 1] + a * prof[i1, 1]
    return v, g * inv_cell


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30 = np.uint64(30)
_S27 = np.uint64(27)
_S31 = np.uint64(31)


@nb.njit(nogil=True, cache=True, fastmath=FASTMATH, inline="always")
def hash_u64(seed, i):
    """splitmix64 of counter ``i`` under ``seed`` (both uint64)."""
    z = seed + i * _GOLDEN
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


_MASK21 = np.uint64(0x1FFFFF)


@nb.njit(nogil=True, cache=True, fastmath=FASTMATH, inline="always")
def _ih3(x):
    # Irwin-Hall of three 7-bit uniforms packed in 21 bits, centred and scaled to unit variance
    # (bounded at +-3 sigma); each uniform on {0..127} has mean 63.5 and variance (128^2-1)/12
    return ((x & 127) + ((x >> 7) & 127) + (x >> 14) - 190.5) * 0.015625


@nb.njit(nogil=True, cache=True, fastmath=FASTMATH, inline="always")
def gauss3(seed, i):
    """Three approximately standard-normal values from one hash of counter ``i``."""
    h = hash_u64(seed, i)
    a = np.int64(h & _MASK21)
    b = np.int64((h >> np.uint64(21)) & _MASK21)
    c = np.int64((h >> np.uint64(42)) & _MASK21)
    return _ih3(a), _ih3(b), _ih3(c)


INF = np.inf
TMIN = 1e-4

# ---- segment table columns ---------------------------------------------------------------------
SEG_A = 0  # start point (x, y, z=0)
SEG_F = 3  # forward unit (horizontal)
SEG_L = 6  # left unit (horizontal)
SEG_LEN = 9
SEG_S0 = 10  # arc length at the start
SEG_M0 = 11  # start joint plane normal (points forward, into the segment)
SEG_M1 = 14  # end joint plane normal (points forward, out of the segment)
SEG_TAU0 = 17  # s-mapping slopes at the joints (see _s_coord)
SEG_TAU1 = 18
SEG_INVL = 19  # 1 / length
NSEG = 20

# ---- cross-section parameters ------------------------------------------------------------------
SEC_KIND = 0  # 0 mine drift, 1 cave
SEC_A = 1  # drift: half width; cave: base radius r0
SEC_HW = 2  # drift: wall height; cave: tube centre height zc
SEC_B = 3  # drift: arch rise (0 = flat roof)
SEC_WAMP = 4  # wall roughness amplitude (m)
SEC_FAMP = 5  # floor roughness amplitude (m)
SEC_BUMP = 6  # extra shading-normal gain of the roughness
SEC_ICELL = 7  # 1 / noise table cell (1/m)
SEC_SOFF = 8  # offsets into the noise table (m)
SEC_UOFF = 9
SEC_PAMP = 10  # cave: radius profile amplitude (fraction of r0)
SEC_PICELL = 11  # cave: 1 / profile cell (1/m)
SEC_POFF = 12  # cave: profile offset (m)
SEC_ALBC = 13  # albedo contrast of the wall texture
SEC_WALL = 14  # wall albedo, linear BGR (3)
SEC_FLOOR = 17  # floor albedo, linear BGR (3)
NSEC = 20

SURF_FLOOR, SURF_WALL, SURF_ROOF, SURF_CAP, SURF_NONE = 0, 1, 2, 3, -1

# ---- primitive table ---------------------------------------------------------------------------
P_BOX, P_ELLIPSOID, P_CYLINDER, P_CAPSULE, P_DOME, P_CONE = 0, 1, 2, 3, 4, 5
PRIM_TYPES = {"box": P_BOX, "ellipsoid": P_ELLIPSOID, "cylinder": P_CYLINDER, "capsule": P_CAPSULE,
              "dome": P_DOME, "cone": P_CONE}
PF_C = 0  # centre (3)
PF_R = 3  # rotation world<-local, row-major (9)
PF_P = 12  # shape parameters (4)
PF_COL = 16  # albedo, linear BGR (3)
PF_SHINE = 19  # specular strength under the headlights
PF_EXP = 20  # specular exponent
PF_EMIT = 21  # emission (the colour is radiance): lamps
PF_BS = 22  # bounding sphere centre (3) and radius
PF_TEX = 26  # rock texture strength (0: a plain colour)
NPF = 27


# =================================================================================================
# small helpers


@nb.njit(nogil=True, cache=True, fastmath=FASTMATH, inline="always")
def fast_atan2(y, x):
    """atan2 to ~1e-5 rad (a polynomial; math.atan2 is several times slower)."""
    ax = abs(x)
    ay = abs(y)
    mx = ax if ax > ay else ay
    mn = ay if ax > ay else ax
    a = mn / (mx + 1e-30)
    s = a * a
    r = ((-0.0464964749 * s + 0.15931422) * s - 0.327622764) * s * a + a
    if ay > ax:
        r = 1.5707963267948966 - r
    if x < 0.0:
        r = 3.141592653589793 - r
    if y < 0.0:
        r = -r
    return r


@nb.njit(nogil=True, cache=True, fastmath=FASTMATH, inline="always")
def _s_coord(seg, k, x, y):
    """Arc-length coordinate of local point (x, y) in segment k; the joint planes are iso-s."""
    w = x * seg[k, SEG_INVL]
    if w < 0.0:
        w = 0.0
    elif w > 1.0:
        w = 1.0
    tau = seg[k, SEG_TAU0] + (seg[k, SEG_TAU1] - seg[k, SEG_TAU0]) * w
    return seg[k, SEG_S0] + x - y * tau


@nb.njit(nogil=True, cache=True)
def find_segment(seg, px, py):
    """Index of the segment holding point (px, py), by the joint planes; nearest if outside."""
    K = seg.shape[0]
    best = 0
    bestd = INF
    for k in range(K):
        ax = seg[k, SEG_A]
        ay = seg[k, SEG_A + 1]
        d0 = (px - ax) * seg[k, SEG_M0] + (py - ay) * seg[k, SEG_M0 + 1]
        bx = ax + seg[k, SEG_LEN] * seg[k, SEG_F]
        by = ay + seg[k, SEG_LEN] * seg[k, SEG_F + 1]
        d1 = (px - bx) * seg[k, SEG_M1] + (py - by) * seg[k, SEG_M1 + 1]
        if (d0 >= 0.0 or k == 0) and (d1 <= 0.0 or k == K - 1):
            # inside this slab; several can match only at an exact joint or outside the ends
            lat = abs((px - ax) * seg[k, SEG_L] + (py - ay) * seg[k, SEG_L + 1])
            if lat < bestd:
                bestd = lat
                best = k
    return best


@nb.njit(nogil=True, cache=True, fastmath=FASTMATH, inline="always")
def _tube_exit(A, B, C0, r):
    disc = B * B - A * (C0 - r * r)
    if disc < 0.0:
        disc = 0.0
    return (-B + math.sqrt(disc)) / A


# =================================================================================================
# the passage


@nb.njit(nogil=True, cache=True, fastmath=FASTMATH, inline="always")
def trace_passage(seg, sec, tex, prof, k0, ox, oy, oz, dx, dy, dz):
    """Cast one ray through the passage from the segment ``k0`` that holds its origin.

    Returns ``(t, k, surf, nx, ny, nz, alb)``: distance, segment and surface hit, the shading
    normal (unit, pointing into the passage) and the wall texture's albedo noise value.
    """
    K = seg.shape[0]
    kind = int(sec[SEC_KIND])
    a = sec[SEC_A]
    hw = sec[SEC_HW]
    b = sec[SEC_B]
    k = k0
    t = INF
    surf = SURF_NONE
    sny = 0.0
    snz = 0.0
    nxt = 0
    capn_x = 0.0
    capn_y = 0.0
    for _ in range(K + 1):
        ax = seg[k, SEG_A]
        ay = seg[k, SEG_A + 1]
        lx = seg[k, SEG_L]
        ly = seg[k, SEG_L + 1]
        rx = ox - ax
        ry = oy - ay
        yl = rx * lx + ry * ly
        zl = oz
        dyl = dx * lx + dy * ly
        dzl = dz
        t = INF
        surf = SURF_NONE
        if dzl < -1e-12:  # the floor
            t = -zl / dzl
            surf = SURF_FLOOR
            sny = 0.0
            snz = 1.0
        if kind == 0:
            # mine drift: side walls up to hw, flat roof or elliptic arch above
            if dyl > 1e-12:
                tw = (a - yl) / dyl
                if tw < t and zl + tw * dzl <= hw:
                    t = tw
                    surf = SURF_WALL
                    sny = -1.0
                    snz = 0.0
            elif dyl < -1e-12:
                tw = (-a - yl) / dyl
                if tw < t and zl + tw * dzl <= hw:
                    t = tw
                    surf = SURF_WALL
                    sny = 1.0
                    snz = 0.0
            if b <= 0.0:
                if dzl > 1e-12:
                    tr = (hw - zl) / dzl
                    if tr < t:
                        t = tr
                        surf = SURF_ROOF
                        sny = 0.0
                        snz = -1.0
            elif dzl > -0.9:
                ia2 = 1.0 / (a * a)
                ib2 = 1.0 / (b * b)
                zr = zl - hw
                A = dyl * dyl * ia2 + dzl * dzl * ib2
                if A > 1e-12:
                    B = yl * dyl * ia2 + zr * dzl * ib2
                    C = yl * yl * ia2 + zr * zr * ib2 - 1.0
                    disc = B * B - A * C
                    if disc >= 0.0:
                        tr = (-B + math.sqrt(disc)) / A
                        if tr > 0.0 and tr < t and zl + tr * dzl >= hw:
                            t = tr
                            surf = SURF_ROOF
                            hy = (yl + tr * dyl) * ia2
                            hz = (zr + tr * dzl) * ib2
                            nn = 1.0 / math.sqrt(hy * hy + hz * hz)
                            sny = -hy * nn
                            snz = -hz * nn
        else:
            # cave: a tube around (0, zc); first guess from the radius profile at the origin
            A = dyl * dyl + dzl * dzl
            if A > 1e-12:
                zr = zl - hw
                B = yl * dyl + zr * dzl
                C0 = yl * yl + zr * zr
                xl = rx * seg[k, SEG_F] + ry * seg[k, SEG_F + 1]
                pv, pg = profile_lookup(prof, _s_coord(seg, k, xl, yl) + sec[SEC_POFF], sec[SEC_PICELL])
                tt = _tube_exit(A, B, C0, a * (1.0 + sec[SEC_PAMP] * pv))
                if tt < t:
                    t = tt
                    surf = SURF_WALL
        # joint planes
        tp = INF
        nxt = 0
        m1x = seg[k, SEG_M1]
        m1y = seg[k, SEG_M1 + 1]
        dm1 = dx * m1x + dy * m1y
        if dm1 > 1e-12:
            bx = ax + seg[k, SEG_LEN] * seg[k, SEG_F]
            by = ay + seg[k, SEG_LEN] * seg[k, SEG_F + 1]
            tp = ((bx - ox) * m1x + (by - oy) * m1y) / dm1
            nxt = 1
            capn_x = -m1x
            capn_y = -m1y
        m0x = seg[k, SEG_M0]
        m0y = seg[k, SEG_M0 + 1]
        dm0 = dx * m0x + dy * m0y
        if dm0 < -1e-12:
            tp0 = ((ax - ox) * m0x + (ay - oy) * m0y) / dm0
            if tp0 < tp:
                tp = tp0
                nxt = -1
                capn_x = m0x
                capn_y = m0y
        if t <= tp:
            break
        kn = k + nxt
        if kn < 0 or kn >= K:
            t = tp
            surf = SURF_CAP
            break
        k = kn
    if surf == SURF_NONE or not (t < INF):
        return INF, k, SURF_NONE, 0.0, 0.0, 1.0, 0.0

    # ---- roughness: one noise lookup at the nominal hit gives the displacement, the shading
    # normal and the albedo
    fx = seg[k, SEG_F]
    fy = seg[k, SEG_F + 1]
    lx = seg[k, SEG_L]
    ly = seg[k, SEG_L + 1]
    px = ox + t * dx - seg[k, SEG_A]
    py = oy + t * dy - seg[k, SEG_A + 1]
    pz = oz + t * dz
    xl = px * fx + py * fy
    yl = px * lx + py * ly
    icell = sec[SEC_ICELL]
    soff = sec[SEC_SOFF]
    uoff = sec[SEC_UOFF]
    bump = 1.0 + sec[SEC_BUMP]
    s = _s_coord(seg, k, xl, yl)
    if kind == 1 and surf == SURF_WALL:
        # cave wall: radius = profile + noise; one refinement of the exit with the radius there
        zr = pz - hw
        u = a * fast_atan2(yl, zr)
        dv, gs, gu, alb = tex_lookup(tex, s + soff, u + uoff, icell)
        pv, pg = profile_lookup(prof, s + sec[SEC_POFF], sec[SEC_PICELL])
        r1 = a * (1.0 + sec[SEC_PAMP] * pv) + sec[SEC_WAMP] * dv
        # refine in the section of segment k (the ray is already known to end in it)
        oyl = (ox - seg[k, SEG_A]) * lx + (oy - seg[k, SEG_A + 1]) * ly
        ozr = oz - hw
        dyl = dx * lx + dy * ly
        A = dyl * dyl + dz * dz
        t1 = _tube_exit(A, oyl * dyl + ozr * dz, oyl * oyl + ozr * ozr, r1)
        tfl = -oz / dz if dz < -1e-12 else INF
        if tfl < t1:  # the refined wall lies beyond the floor
            t = tfl
            surf = SURF_FLOOR
            yl = oyl + t * dyl
            xl = (ox - seg[k, SEG_A]) * fx + (oy - seg[k, SEG_A + 1]) * fy + t * (dx * fx + dy * fy)
            dv, gs, gu, alb = tex_lookup(tex, _s_coord(seg, k, xl, yl) + soff, yl + uoff, icell)
            g = sec[SEC_FAMP] * bump
            nxw = g * (gs * fx + gu * lx)
            nyw = g * (gs * fy + gu * ly)
            nzw = 1.0
            inv = 1.0 / math.sqrt(nxw * nxw + nyw * nyw + nzw * nzw)
            return t + sec[SEC_FAMP] * dv, k, surf, nxw * inv, nyw * inv, nzw * inv, alb
        t = t1
        rho = math.sqrt(yl * yl + zr * zr) + 1e-12
        drs = a * sec[SEC_PAMP] * pg + sec[SEC_WAMP] * gs * bump
        dru = sec[SEC_WAMP] * gu * bump
        ry_ = yl / rho
        rz_ = zr / rho
        # inward normal = -radial + dr/ds e_s + dr/du e_phi   (section axes: y along l, z up)
        # tangential part: dr/ds along the axis, dr/du around it; limited like the drift's bump
        tx_ = drs * fx + dru * rz_ * lx
        ty_ = drs * fy + dru * rz_ * ly
        tz_ = -dru * ry_
        nrx = -ry_ * lx
        nry = -ry_ * ly
        nrz = -rz_
        cos0 = -(dx * nrx + dy * nry + dz * nrz)
        pd = -(dx * tx_ + dy * ty_ + dz * tz_)
        gk = 1.0
        if pd < -0.6 * cos0:
            gk = -0.6 * cos0 / pd
        nxw = nrx + gk * tx_
        nyw = nry + gk * ty_
        nzw = nrz + gk * tz_
        inv = 1.0 / math.sqrt(nxw * nxw + nyw * nyw + nzw * nzw)
        return t, k, surf, nxw * inv, nyw * inv, nzw * inv, alb

    # drift walls, floors and caps: nominal normal, noise table coordinates on that surface
    if surf == SURF_CAP:
        nx0 = capn_x
        ny0 = capn_y
        nz0 = 0.0
        amp = sec[SEC_WAMP]
        u = 40.0 + yl + 0.7 * pz
        s = 3.0 * pz + xl
        eux = lx
        euy = ly
        euz = 0.0
    else:
        nx0 = sny * lx
        ny0 = sny * ly
        nz0 = snz
        if surf == SURF_FLOOR:
            amp = sec[SEC_FAMP]
            u = yl
            eux = lx
            euy = ly
            euz = 0.0
        elif surf == SURF_WALL:
            amp = sec[SEC_WAMP]
            if sny < 0.0:
                u = a + pz
                euz = 1.0
            else:
                u = -a - pz
                euz = -1.0
            eux = 0.0
            euy = 0.0
        else:
            amp = sec[SEC_WAMP]
            u = a + hw + (a - yl)
            eux = -lx
            euy = -ly
            euz = 0.0
    dv, gs, gu, alb = tex_lookup(tex, s + soff, u + uoff, icell)
    cos0 = -(dx * nx0 + dy * ny0 + dz * nz0)
    cosi = cos0 if cos0 > 0.3 else 0.3
    t = t + amp * dv / cosi  # the surface is pushed out by amp * dv (one parallax step)
    if t < TMIN:
        t = TMIN
    g = amp * bump
    tx_ = gs * fx + gu * eux
    ty_ = gs * fy + gu * euy
    tz_ = gu * euz
    # keep the bumped normal facing the camera: at grazing views it would flip into the rock
    pd = -(dx * tx_ + dy * ty_ + dz * tz_) * g
    if pd < -0.6 * cos0:
        g *= -0.6 * cos0 / pd
    nxw = nx0 + g * tx_
    nyw = ny0 + g * ty_
    nzw = nz0 + g * tz_
    inv = 1.0 / math.sqrt(nxw * nxw + nyw * nyw + nzw * nzw)
    return t, k, surf, nxw * inv, nyw * inv, nzw * inv, alb


# =================================================================================================
# primitives


@nb.njit(nogil=True, cache=True, fastmath=FASTMATH, inline="always")
def _sphere_t(ox, oy, oz, dx, dy, dz, r):
    """Nearest t >= TMIN on a sphere at the origin (INF if none or the origin is inside)."""
    B = ox * dx + oy * dy + oz * dz
    C = ox * ox + oy * oy + oz * oz - r * r
    if C <= 0.0:
        return INF
    disc = B * B - C
    if disc < 0.0:
        return INF
    t = -B - math.sqrt(disc)
    return t if t >= TMIN else INF


@nb.njit(nogil=True, cache=True, fastmath=FASTMATH, inline="always")
def intersect_prim(ptype, p0, p1, p2, p3, ox, oy, oz, dx, dy, dz):
    """Ray (local frame) against one primitive: ``(t, nx, ny, nz)`` with the local outward
    normal; ``t = INF`` when missed (rays starting inside a primitive see nothing of it)."""
    if ptype == 0:  # box, half extents p0 p1 p2
        tn = -INF
        tf = INF
        axis = -1
        sgn = 1.0
        for i in range(3):
            if i == 0:
                o = ox
                d = dx
                h = p0
            elif i == 1:
                o = oy
                d = dy
                h = p1
            else:
                o = oz
                d = dz
                h = p2
            if abs(d) < 1e-12:
                if abs(o) > h:
                    return INF, 0.0, 0.0, 0.0
            else:
                inv = 1.0 / d
                t1 = (-h - o) * inv
                t2 = (h - o) * inv
                if t1 > t2:
                    t1, t2 = t2, t1
                if t1 > tn:
                    tn = t1
                    axis = i
                    sgn = -1.0 if d > 0.0 else 1.0
                if t2 < tf:
                    tf = t2
        if tn > tf or tn < TMIN:
            return INF, 0.0, 0.0, 0.0
        if axis == 0:
            return tn, sgn, 0.0, 0.0
        if axis == 1:
            return tn, 0.0, sgn, 0.0
        return tn, 0.0, 0.0, sgn
    if ptype == 1 or ptype == 4:  # ellipsoid / dome (z >= 0 half), radii p0 p1 p2
        sx = 1.0 / p0
        sy = 1.0 / p1
        sz = 1.0 / p2
        qx = ox * sx
        qy = oy * sy
        qz = oz * sz
        ex = dx * sx
        ey = dy * sy
        ez = dz * sz
        A = ex * ex + ey * ey + ez * ez
        B = qx * ex + qy * ey + qz * ez
        C = qx * qx + qy * qy + qz * qz - 1.0
        disc = B * B - A * C
        if disc < 0.0:
            return INF, 0.0, 0.0, 0.0
        sq = math.sqrt(disc)
        t = (-B - sq) / A
        flip = 1.0
        if ptype == 4:
            if t < TMIN or oz + t * dz < 0.0:
                t = (-B + sq) / A  # the inside of the shell
                flip = -1.0
                if oz + t * dz < 0.0:
                    return INF, 0.0, 0.0, 0.0
        elif C <= 0.0:
            return INF, 0.0, 0.0, 0.0
        if t < TMIN:
            return INF, 0.0, 0.0, 0.0
        hx = (ox + t * dx) * sx * sx
        hy = (oy + t * dy) * sy * sy
        hz = (oz + t * dz) * sz * sz
        inv = flip / math.sqrt(hx * hx + hy * hy + hz * hz)
        return t, hx * inv, hy * inv, hz * inv
    if ptype == 2 or ptype == 3:  # cylinder (capped) / capsule; radius p0, half length p1 on z
        r = p0
        h = p1
        best = INF
        bnx = 0.0
        bny = 0.0
        bnz = 0.0
        A = dx * dx + dy * dy
        if A > 1e-12:
            B = ox * dx + oy * dy
            C = ox * ox + oy * oy - r * r
            disc = B * B - A * C
            if disc >= 0.0:
                t = (-B - math.sqrt(disc)) / A
                z = oz + t * dz
                if t >= TMIN and abs(z) <= h:
                    best = t
                    bnx = (ox + t * dx) / r
                    bny = (oy + t * dy) / r
                    bnz = 0.0
        if ptype == 2:
            if abs(dz) > 1e-12:
                for sgn in (-1.0, 1.0):
                    zc = sgn * h
                    t = (zc - oz) / dz
                    if t >= TMIN and t < best and sgn * oz > h:
                        x = ox + t * dx
                        y = oy + t * dy
                        if x * x + y * y <= r * r:
                            best = t
                            bnx = 0.0
                            bny = 0.0
                            bnz = sgn
        else:
            for sgn in (-1.0, 1.0):
                zc = sgn * h
                t = _sphere_t(ox, oy, oz - zc, dx, dy, dz, r)
                if t < best:
                    best = t
                    bnx = (ox + t * dx) / r
                    bny = (oy + t * dy) / r
                    bnz = (oz + t * dz - zc) / r
        return best, bnx, bny, bnz
    if ptype == 5:  # truncated cone: radius p0 at z=-h, p1 at z=+h, h = p2
        rb = p0
        rt = p1
        h = p2
        rm = 0.5 * (rb + rt)
        kk = (rt - rb) / (2.0 * h)
        best = INF
        bnx = 0.0
        bny = 0.0
        bnz = 0.0
        w = rm + kk * oz
        A = dx * dx + dy * dy - kk * kk * dz * dz
        B = ox * dx + oy * dy - kk * dz * w
        C = ox * ox + oy * oy - w * w
        if abs(A) > 1e-12:
            disc = B * B - A * C
            if disc >= 0.0:
                sq = math.sqrt(disc)
                for root in ((-B - sq) / A, (-B + sq) / A):
                    if root >= TMIN and root < best:
                        z = oz + root * dz
                        if abs(z) <= h and rm + kk * z >= 0.0:
                            best = root
                            x = ox + root * dx
                            y = oy + root * dy
                            bnx = x
                            bny = y
                            bnz = -kk * (rm + kk * z)
        if abs(dz) > 1e-12:
            for sgn in (-1.0, 1.0):
                zc = sgn * h
                rc = rt if sgn > 0.0 else rb
                t = (zc - oz) / dz
                if t >= TMIN and t < best and sgn * oz > h:
                    x = ox + t * dx
                    y = oy + t * dy
                    if x * x + y * y <= rc * rc:
                        best = t
                        bnx = 0.0
                        bny = 0.0
                        bnz = sgn
        if best < INF:
            inv = 1.0 / math.sqrt(bnx * bnx + bny * bny + bnz * bnz + 1e-30)
            return best, bnx * inv, bny * inv, bnz * inv
        return INF, 0.0, 0.0, 0.0
    return INF, 0.0, 0.0, 0.0


# =================================================================================================
# tiles: cones of rays, binning of bounding spheres


@nb.njit(nogil=True, cache=True)
def tile_cones(rays, th, tw):
    """Per tile of ``th x tw`` rays: (axis x, y, z, cos alpha, sin alpha) of the tightest cone
    around its valid (finite) rays; ``cos alpha = 2`` marks a tile without any valid ray."""
    H, W, _ = rays.shape
    nty = (H + th - 1) // th
    ntx = (W + tw - 1) // tw
    out = np.zeros((nty * ntx, 5), dtype=np.float64)
    for ty in range(nty):
        for tx in range(ntx):
            sx = 0.0
            sy = 0.0
            sz = 0.0
            n = 0
            for v in range(ty * th, min(H, ty * th + th)):
                for u in range(tx * tw, min(W, tx * tw + tw)):
                    x = rays[v, u, 0]
                    if x == x:
                        sx += x
                        sy += rays[v, u, 1]
                        sz += rays[v, u, 2]
                        n += 1
            i = ty * ntx + tx
            if n == 0:
                out[i, 3] = 2.0
                continue
            nn = math.sqrt(sx * sx + sy * sy + sz * sz)
            if nn < 1e-9:
                out[i, 0] = 0.0
                out[i, 1] = 0.0
                out[i, 2] = 1.0
                out[i, 3] = -1.0
                out[i, 4] = 0.0
                continue
            sx /= nn
            sy /= nn
            sz /= nn
            cmin = 1.0
            for v in range(ty * th, min(H, ty * th + th)):
                for u in range(tx * tw, min(W, tx * tw + tw)):
                    x = rays[v, u, 0]
                    if x == x:
                        c = sx * x + sy * rays[v, u, 1] + sz * rays[v, u, 2]
                        if c < cmin:
                            cmin = c
            cmin -= 1e-6  # float slack
            if cmin < -1.0:
                cmin = -1.0
            out[i, 0] = sx
            out[i, 1] = sy
            out[i, 2] = sz
            out[i, 3] = cmin
            out[i, 4] = math.sqrt(max(0.0, 1.0 - cmin * cmin))
    return out


@nb.njit(nogil=True, cache=True)
def coarse_cones(fine, nty, ntx, g):
    """Cones around groups of ``g x g`` fine tiles."""
    cty = (nty + g - 1) // g
    ctx = (ntx + g - 1) // g
    out = np.zeros((cty * ctx, 5), dtype=np.float64)
    for cy in range(cty):
        for cx in range(ctx):
            sx = 0.0
            sy = 0.0
            sz = 0.0
            n = 0
            for ty in range(cy * g, min(nty, cy * g + g)):
                for tx in range(cx * g, min(ntx, cx * g + g)):
                    i = ty * ntx + tx
                    if fine[i, 3] <= 1.0:
                        sx += fine[i, 0]
                        sy += fine[i, 1]
                        sz += fine[i, 2]
                        n += 1
            j = cy * ctx + cx
            if n == 0:
                out[j, 3] = 2.0
                continue
            nn = math.sqrt(sx * sx + sy * sy + sz * sz)
            if nn < 1e-9:
                sx, sy, sz = 0.0, 0.0, 1.0
            else:
                sx /= nn
                sy /= nn
                sz /= nn
            amax = 0.0
            for ty in range(cy * g, min(nty, cy * g + g)):
                for tx in range(cx * g, min(ntx, cx * g + g)):
                    i = ty * ntx + tx
                    if fine[i, 3] <= 1.0:
                        c = sx * fine[i, 0] + sy * fine[i, 1] + sz * fine[i, 2]
                        c = min(1.0, max(-1.0, c))
                        ang = math.acos(c) + math.acos(min(1.0, max(-1.0, fine[i, 3])))
                        if ang > amax:
                            amax = ang
            amax = min(amax + 1e-6, math.pi)
            out[j, 0] = sx
            out[j, 1] = sy
            out[j, 2] = sz
            out[j, 3] = math.cos(amax)
            out[j, 4] = math.sin(amax)
    return out


@nb.njit(nogil=True, cache=True, inline="always")
def _cone_hits_sphere(cone, i, cx, cy, cz, dist, cb, sb):
    ca = cone[i, 3]
    if ca > 1.0:
        return False
    sa = cone[i, 4]
    # theta <= alpha + beta  <=>  alpha + beta >= pi  or  cos(theta) >= cos(alpha + beta)
    cab = ca * cb - sa * sb
    if sa * cb + ca * sb < 0.0 and cab < 0.0:  # alpha + beta > pi
        return True
    return (cone[i, 0] * cx + cone[i, 1] * cy + cone[i, 2] * cz) >= cab * dist


@nb.njit(nogil=True, cache=True)
def bin_spheres(fine, coarse, nty, ntx, g, spheres, order):
    """CSR lists of the spheres (sensor frame: cx cy cz r) that each fine tile's cone may meet,
    in the given order (nearest first). Returns (start (ntiles+1,), items)."""
    ntiles = nty * ntx
    ctx = (ntx + g - 1) // g
    ncoarse = coarse.shape[0]
    counts = np.zeros(ntiles + 1, dtype=np.int64)
    for pass_ in range(2):
        if pass_ == 1:
            start = np.zeros(ntiles + 1, dtype=np.int64)
            for i in range(ntiles):
                start[i + 1] = start[i] + counts[i]
            items = np.empty(start[ntiles], dtype=np.int32)
            fill = start[:-1].copy()
        for oi in range(order.shape[0]):
            p = order[oi]
            cx = spheres[p, 0]
            cy = spheres[p, 1]
            cz = spheres[p, 2]
            r = spheres[p, 3]
            dist = math.sqrt(cx * cx + cy * cy + cz * cz)
            if dist <= r:
                cb = -1.0  # beta = pi: every tile
                sb = 0.0
            else:
                sb = r / dist
                cb = math.sqrt(1.0 - sb * sb)
            for j in range(ncoarse):
                if dist > r and not _cone_hits_sphere(coarse, j, cx, cy, cz, dist, cb, sb):
                    continue
                gy = j // ctx
                gx = j - gy * ctx
                for ty in range(gy * g, min(nty, gy * g + g)):
                    for tx in range(gx * g, min(ntx, gx * g + g)):
                        i = ty * ntx + tx
                        if fine[i, 3] > 1.0:
                            continue
                        if dist > r and not _cone_hits_sphere(fine, i, cx, cy, cz, dist, cb, sb):
                            continue
                        if pass_ == 0:
                            counts[i] += 1
                        else:
                            items[fill[i]] = p
                            fill[i] += 1
    return start, items


@nb.njit(nogil=True, cache=True, fastmath=FASTMATH, inline="always")
def sphere_rejects(plo, p, dx, dy, dz):
    """True when the ray surely misses primitive p's bounding sphere (cheap test first)."""
    c2r2 = plo[p, 7]
    if c2r2 <= 0.0:  # the origin is inside the sphere
        return False
    bb = dx * plo[p, 4] + dy * plo[p, 5] + dz * plo[p, 6]
    return bb <= 0.0 or bb * bb < c2r2


@nb.njit(nogil=True, cache=True, fastmath=FASTMATH)
def nearest_prim(ptype, pf, plo, tile_items, a, b, dx, dy, dz, tmax):
    """Nearest primitive hit among ``tile_items[a:b]`` before ``tmax``: (t, prim, wnx, wny, wnz)."""
    best = tmax
    bp = -1
    bnx = 0.0
    bny = 0.0
    bnz = 0.0
    for q in range(a, b):
        p = tile_items[q]
        if plo[p, 3] > best:  # its bounding sphere starts beyond the best hit so far
            continue
        if sphere_rejects(plo, p, dx, dy, dz):
            continue
        # ray into the primitive's frame: d_l = R^T d
        ldx = pf[p, 3] * dx + pf[p, 6] * dy + pf[p, 9] * dz
        ldy = pf[p, 4] * dx + pf[p, 7] * dy + pf[p, 10] * dz
        ldz = pf[p, 5] * dx + pf[p, 8] * dy + pf[p, 11] * dz
        t, nx, ny, nz = intersect_prim(ptype[p], pf[p, 12], pf[p, 13], pf[p, 14], pf[p, 15],
                                       plo[p, 0], plo[p, 1], plo[p, 2], ldx, ldy, ldz)
        if t < best:
            best = t
            bp = p
            bnx = pf[p, 3] * nx + pf[p, 4] * ny + pf[p, 5] * nz
            bny = pf[p, 6] * nx + pf[p, 7] * ny + pf[p, 8] * nz
            bnz = pf[p, 9] * nx + pf[p, 10] * ny + pf[p, 11] * nz
    return best, bp, bnx, bny, bnz


@nb.njit(nogil=True, cache=True)
def local_origins(pf, ox, oy, oz):
    """Per primitive, for rays from one origin: the origin in its local frame (0..2), the distance
    to its bounding sphere (3: a lower bound of any hit distance), the vector from the origin to
    the sphere's centre (4..6) and |that|^2 - r^2 (7), for :func:`sphere_rejects`."""
    M = pf.shape[0]
    out = np.empty((M, 8), dtype=np.float64)
    for p in range(M):
        rx = ox - pf[p, 0]
        ry = oy - pf[p, 1]
        rz = oz - pf[p, 2]
        out[p, 0] = pf[p, 3] * rx + pf[p, 6] * ry + pf[p, 9] * rz
        out[p, 1] = pf[p, 4] * rx + pf[p, 7] * ry + pf[p, 10] * rz
        out[p, 2] = pf[p, 5] * rx + pf[p, 8] * ry + pf[p, 11] * rz
        bx = pf[p, 22] - ox
        by = pf[p, 23] - oy
        bz = pf[p, 24] - oz
        r = pf[p, 25]
        d2 = bx * bx + by * by + bz * bz
        out[p, 3] = math.sqrt(d2) - r
        out[p, 4] = bx
        out[p, 5] = by
        out[p, 6] = bz
        out[p, 7] = d2 - r * r
    return out


# =================================================================================================
# rendering


@nb.njit(nogil=True, cache=True, fastmath=FASTMATH, inline="always")
def _exp(x):
    """exp(x) as (1 + x/16)^16: monotonic, within 3 % for |x| <= 1.5, 0 below x = -16."""
    if x < -16.0:
        return 0.0
    y = 1.0 + x * 0.0625
    y *= y
    y *= y
    y *= y
    return y * y


@nb.njit(nogil=True, cache=True, fastmath=FASTMATH, inline="always")
def _light(px, py, pz, nx, ny, nz, dx, dy, dz, ab, ag, ar, shine, expo, lights, ambient):
    """Radiance of a surface point (albedo ab ag ar, unit normal facing the camera) under the
    lights: rows of pos(3) axis(3) power_bgr(3) cos_outer 1/(cos_inner - cos_outer) spill;
    cos_outer < -1.5 marks an omnidirectional lamp."""
    eb = ambient
    eg = ambient
    er = ambient
    sb = 0.0
    sg = 0.0
    sr = 0.0
    for li in range(lights.shape[0]):
        lx = lights[li, 0] - px
        ly = lights[li, 1] - py
        lz = lights[li, 2] - pz
        r2 = lx * lx + ly * ly + lz * lz
        ir = 1.0 / math.sqrt(r2 + 1e-12)
        ndl = (nx * lx + ny * ly + nz * lz) * ir
        if ndl <= 0.0:
            continue
        spot = 1.0
        co = lights[li, 9]
        if co > -1.5:
            c = -(lx * lights[li, 3] + ly * lights[li, 4] + lz * lights[li, 5]) * ir
            x = (c - co) * lights[li, 10]
            if x < 0.0:
                x = 0.0
            elif x > 1.0:
                x = 1.0
            sp = lights[li, 11]
            spot = sp + (1.0 - sp) * x * x * (3.0 - 2.0 * x)
        ir2 = ir * ir
        if ir2 > 25.0:  # closer than 0.2 m
            ir2 = 25.0
        f = spot * ndl * ir2
        eb += lights[li, 6] * f
        eg += lights[li, 7] * f
        er += lights[li, 8] * f
        if shine > 0.0:
            hx = lx * ir - dx
            hy = ly * ir - dy
            hz = lz * ir - dz
            hn = 1.0 / math.sqrt(hx * hx + hy * hy + hz * hz + 1e-12)
            nh = (nx * hx + ny * hy + nz * hz) * hn
            if nh > 0.0:
                sfac = shine * math.pow(nh, expo) * spot * ir2
                sb += lights[li, 6] * sfac
                sg += lights[li, 7] * sfac
                sr += lights[li, 8] * sfac
    return ab * eb + 0.04 * sb, ag * eg + 0.04 * sg, ar * er + 0.04 * sr


@nb.njit(nogil=True, cache=True, fastmath=FASTMATH)
def passage_pass(rays, R, ox, oy, oz, k0, seg, sec, tex, prof, lights, ambient, haze, backscatter, rad, depth):
    """Radiance and distance of the passage (walls, floor, roof) along every ray of ``rays``.
    Returns the sum of the luma of the radiance and the number of valid rays."""
    H = rays.shape[0]
    W = rays.shape[1]
    ysum = 0.0
    nray = 0
    albc = sec[SEC_ALBC]
    for v in range(H):
        for u in range(W):
            cx = rays[v, u, 0]
            if not (cx == cx):
                rad[v, u, 0] = 0.0
                rad[v, u, 1] = 0.0
                rad[v, u, 2] = 0.0
                depth[v, u] = np.nan
                continue
            cy = rays[v, u, 1]
            cz = rays[v, u, 2]
            dx = R[0, 0] * cx + R[0, 1] * cy + R[0, 2] * cz
            dy = R[1, 0] * cx + R[1, 1] * cy + R[1, 2] * cz
            dz = R[2, 0] * cx + R[2, 1] * cy + R[2, 2] * cz
            t, k, surf, nx, ny, nz, alb = trace_passage(seg, sec, tex, prof, k0, ox, oy, oz, dx, dy, dz)
            if not (t < INF):
                rad[v, u, 0] = 0.0
                rad[v, u, 1] = 0.0
                rad[v, u, 2] = 0.0
                depth[v, u] = np.inf
                continue
            m = _exp(albc * alb)  # a log-normal albedo texture
            c0 = SEC_FLOOR if surf == SURF_FLOOR else SEC_WALL
            rb, rg, rr = _light(ox + t * dx, oy + t * dy, oz + t * dz, nx, ny, nz, dx, dy, dz,
                                sec[c0] * m, sec[c0 + 1] * m, sec[c0 + 2] * m, 0.0, 1.0, lights, ambient)
            if haze > 0.0:
                att = _exp(-haze * t)
                veil = backscatter * (1.0 - att)
                rb = rb * att + veil
                rg = rg * att + veil
                rr = rr * att + veil
            rad[v, u, 0] = rb
            rad[v, u, 1] = rg
            rad[v, u, 2] = rr
            depth[v, u] = t
            ysum += 0.114 * rb + 0.587 * rg + 0.299 * rr
            nray += 1
    return ysum, nray


@nb.njit(nogil=True, cache=True, fastmath=FASTMATH)
def prim_pass(rays, R, ox, oy, oz, ptype, pobj, pf, plo, start, items, nty, ntx, th, tw, tex,
               lights, ambient, haze, backscatter, obj_art, rad, depth, inst, vis_cnt, full_cnt, box, last):
    """Primitives over the passage already in ``rad``/``depth``, in the tiles that hold any.
    Counts, per artifact, its visible pixels, the pixels its surface covers when nothing occludes
    it, and the box of its visible pixels. Returns the change of the luma sum."""
    H = rays.shape[0]
    W = rays.shape[1]
    dy_sum = 0.0
    for ty in range(nty):
        for tx in range(ntx):
            ti = ty * ntx + tx
            a = start[ti]
            b = start[ti + 1]
            if a == b:
                continue
            for v in range(ty * th, min(H, ty * th + th)):
                for u in range(tx * tw, min(W, tx * tw + tw)):
                    cx = rays[v, u, 0]
                    if not (cx == cx):
                        continue
                    cy = rays[v, u, 1]
                    cz = rays[v, u, 2]
                    dx = R[0, 0] * cx + R[0, 1] * cy + R[0, 2] * cz
                    dy = R[1, 0] * cx + R[1, 1] * cy + R[1, 2] * cz
                    dz = R[2, 0] * cx + R[2, 1] * cy + R[2, 2] * cz
                    best = depth[v, u]
                    if not (best == best):
                        best = INF
                    bp = -1
                    nx = 0.0
                    ny = 0.0
                    nz = 0.0
                    pix = v * W + u
                    for q in range(a, b):
                        p = items[q]
                        ob = pobj[p]
                        art = ob >= 0 and obj_art[ob]
                        if plo[p, 3] > best and not art:
                            continue
                        if sphere_rejects(plo, p, dx, dy, dz):
                            continue
                        ldx = pf[p, 3] * dx + pf[p, 6] * dy + pf[p, 9] * dz
                        ldy = pf[p, 4] * dx + pf[p, 7] * dy + pf[p, 10] * dz
                        ldz = pf[p, 5] * dx + pf[p, 8] * dy + pf[p, 11] * dz
                        t, lnx, lny, lnz = intersect_prim(ptype[p], pf[p, 12], pf[p, 13], pf[p, 14], pf[p, 15],
                                                            plo[p, 0], plo[p, 1], plo[p, 2], ldx, ldy, ldz)
                        if t < INF and art and last[ob] != pix:
                            last[ob] = pix
                            full_cnt[ob] += 1
                        if t < best:
                            best = t
                            bp = p
                            nx = pf[p, 3] * lnx + pf[p, 4] * lny + pf[p, 5] * lnz
                            ny = pf[p, 6] * lnx + pf[p, 7] * lny + pf[p, 8] * lnz
                            nz = pf[p, 9] * lnx + pf[p, 10] * lny + pf[p, 11] * lnz
                    if bp < 0:
                        continue
                    ob = pobj[bp]
                    inst[v, u] = ob + 1
                    if ob >= 0 and obj_art[ob]:
                        vis_cnt[ob] += 1
                        if u < box[ob, 0]:
                            box[ob, 0] = u
                        if v < box[ob, 1]:
                            box[ob, 1] = v
                        if u > box[ob, 2]:
                            box[ob, 2] = u
                        if v > box[ob, 3]:
                            box[ob, 3] = v
                    if pf[bp, 21] > 0.0:  # emissive
                        rb = pf[bp, 16]
                        rg = pf[bp, 17]
                        rr = pf[bp, 18]
                    else:
                        if nx * dx + ny * dy + nz * dz > 0.0:
                            nx = -nx
                            ny = -ny
                            nz = -nz
                        px = ox + best * dx
                        py = oy + best * dy
                        pz = oz + best * dz
                        ab = pf[bp, 16]
                        ag = pf[bp, 17]
                        ar = pf[bp, 18]
                        tx_ = pf[bp, PF_TEX]
                        if tx_ > 0.0:  # rock: the wall texture in world coordinates, and its bump
                            dv, gs, gu, alb = tex_lookup(tex, px + 0.6 * py, pz + 0.8 * py, 20.0)
                            m = _exp(tx_ * alb)
                            ab *= m
                            ag *= m
                            ar *= m
                            kb = 0.03 * tx_
                            nx += kb * gs
                            nz += kb * gu
                            ny += kb * 0.5 * (gs - gu)
                            nn = 1.0 / math.sqrt(nx * nx + ny * ny + nz * nz)
                            nx *= nn
                            ny *= nn
                            nz *= nn
                        rb, rg, rr = _light(px, py, pz, nx, ny, nz, dx, dy, dz,
                                            ab, ag, ar, pf[bp, 19], pf[bp, 20], lights, ambient)
                    if haze > 0.0:
                        att = _exp(-haze * best)
                        veil = backscatter * (1.0 - att)
                        rb = rb * att + veil
                        rg = rg * att + veil
                        rr = rr * att + veil
                    dy_sum += 0.114 * (rb - rad[v, u, 0]) + 0.587 * (rg - rad[v, u, 1]) + 0.299 * (rr - rad[v, u, 2])
                    rad[v, u, 0] = rb
                    rad[v, u, 1] = rg
                    rad[v, u, 2] = rr
                    depth[v, u] = best
    return dy_sum


@nb.njit(nogil=True, cache=True)
def half_rays(rays):
    """Rays at the centres of 2x2 pixel blocks (normalized means; NaN if any ray is NaN)."""
    H2 = rays.shape[0] // 2
    W2 = rays.shape[1] // 2
    out = np.empty((H2, W2, 3), dtype=np.float32)
    for i in range(H2):
        for j in range(W2):
            sx = 0.0
            sy = 0.0
            sz = 0.0
            for di in range(2):
                for dj in range(2):
                    sx += rays[2 * i + di, 2 * j + dj, 0]
                    sy += rays[2 * i + di, 2 * j + dj, 1]
                    sz += rays[2 * i + di, 2 * j + dj, 2]
            n = math.sqrt(sx * sx + sy * sy + sz * sz)
            if not (n == n) or n == 0.0:
                out[i, j, 0] = np.nan
                out[i, j, 1] = np.nan
                out[i, j, 2] = np.nan
            else:
                out[i, j, 0] = sx / n
                out[i, j, 1] = sy / n
                out[i, j, 2] = sz / n
    return out


@nb.njit(nogil=True, cache=True, fastmath=FASTMATH)
def sensor(rad, cos4, exposure, wb, vign, gain, full_well, read_noise, noise, offset, lut, out):
    """Exposure, vignetting (``cos4``: cos^4 of each pixel's ray angle, NaN: no ray), shot + read
    noise (``noise``: int8 N(0,1) samples x 32, read from ``offset`` on, wrapping), white
    balance, clipping and the transfer curve into uint8."""
    H = rad.shape[0]
    W = rad.shape[1]
    k_e = full_well / gain  # electrons per unit signal
    k_s = gain / full_well / 32.0
    rn2 = read_noise * read_noise
    nl = lut.shape[0] - 1
    mask = noise.shape[0] - 1
    for v in range(H):
        for u in range(W):
            c4 = cos4[v, u]
            if not (c4 == c4):
                out[v, u, 0] = 0
                out[v, u, 1] = 0
                out[v, u, 2] = 0
                continue
            vf = exposure * (1.0 - vign * (1.0 - c4))
            x0 = rad[v, u, 0] * vf * wb[0]
            x1 = rad[v, u, 1] * vf * wb[1]
            x2 = rad[v, u, 2] * vf * wb[2]
            # shot noise from the pixel's luma (one square root per pixel), plus read noise
            y = 0.114 * x0 + 0.587 * x1 + 0.299 * x2
            e = y * k_e
            if e < 0.0:
                e = 0.0
            elif e > full_well:
                e = full_well
            sig = math.sqrt(e + rn2) * k_s
            j0 = (offset + 3 * (v * W + u)) & mask
            out[v, u, 0] = _encode(x0 + sig * noise[j0], lut, nl)
            out[v, u, 1] = _encode(x1 + sig * noise[(j0 + 1) & mask], lut, nl)
            out[v, u, 2] = _encode(x2 + sig * noise[(j0 + 2) & mask], lut, nl)


@nb.njit(nogil=True, cache=True, fastmath=FASTMATH, inline="always")
def _encode(x, lut, nl):
    idx = int(x * nl + 0.5)
    if idx < 0:
        idx = 0
    elif idx > nl:
        idx = nl
    return lut[idx]


# =================================================================================================
# the LiDAR sweep and sparse casts


@nb.njit(nogil=True, cache=True, fastmath=FASTMATH)
def scan_kernel(rays, R, ox, oy, oz, k0, seg, sec, tex, prof, ptype, pf, plo, start, items, nty, ntx, th, tw,
          noise_m, drop_thr, min_r, max_r, seed, out_r, out_hit):
    H = rays.shape[0]
    W = rays.shape[1]
    dropping = drop_thr > np.uint64(0)
    n = 0
    for ty in range(nty):
        for tx in range(ntx):
            ti = ty * ntx + tx
            a = start[ti]
            b = start[ti + 1]
            for v in range(ty * th, min(H, ty * th + th)):
                for u in range(tx * tw, min(W, tx * tw + tw)):
                    cx = rays[v, u, 0]
                    cy = rays[v, u, 1]
                    cz = rays[v, u, 2]
                    dx = R[0, 0] * cx + R[0, 1] * cy + R[0, 2] * cz
                    dy = R[1, 0] * cx + R[1, 1] * cy + R[1, 2] * cz
                    dz = R[2, 0] * cx + R[2, 1] * cy + R[2, 2] * cz
                    t, k, surf, nx, ny, nz, alb = trace_passage(seg, sec, tex, prof, k0, ox, oy, oz, dx, dy, dz)
                    if a < b:
                        tp, bp, bnx, bny, bnz = nearest_prim(ptype, pf, plo, items, a, b, dx, dy, dz, t)
                        if bp >= 0:
                            t = tp
                    i = v * W + u
                    g0, g1, g2 = gauss3(seed, np.uint64(i))
                    r = t + noise_m * g0
                    keep = r >= min_r and r <= max_r
                    if keep and dropping:
                        keep = hash_u64(seed ^ np.uint64(0xD1B54A32D192ED03), np.uint64(i)) >= drop_thr
                    out_r[v, u] = r
                    out_hit[v, u] = keep
                    if keep:
                        n += 1
    return n


@nb.njit(nogil=True, cache=True)
def cast_batch(seg, sec, tex, prof, ptype, pf, origins, dirs):
    n = origins.shape[0]
    M = ptype.shape[0]
    tout = np.empty(n, dtype=np.float64)
    pout = np.full(n, -1, dtype=np.int64)
    for i in range(n):
        ox, oy, oz = origins[i, 0], origins[i, 1], origins[i, 2]
        dx, dy, dz = dirs[i, 0], dirs[i, 1], dirs[i, 2]
        k0 = find_segment(seg, ox, oy)
        t, k, surf, nx, ny, nz, alb = trace_passage(seg, sec, tex, prof, k0, ox, oy, oz, dx, dy, dz)
        best = t
        bp = -1
        for p in range(M):
            rx = ox - pf[p, 0]
            ry = oy - pf[p, 1]
            rz = oz - pf[p, 2]
            lox = pf[p, 3] * rx + pf[p, 6] * ry + pf[p, 9] * rz
            loy = pf[p, 4] * rx + pf[p, 7] * ry + pf[p, 10] * rz
            loz = pf[p, 5] * rx + pf[p, 8] * ry + pf[p, 11] * rz
            ldx = pf[p, 3] * dx + pf[p, 6] * dy + pf[p, 9] * dz
            ldy = pf[p, 4] * dx + pf[p, 7] * dy + pf[p, 10] * dz
            ldz = pf[p, 5] * dx + pf[p, 8] * dy + pf[p, 11] * dz
            tp, a, b, c = intersect_prim(ptype[p], pf[p, 12], pf[p, 13], pf[p, 14], pf[p, 15],
                                           lox, loy, loz, ldx, ldy, ldz)
            if tp < best:
                best = tp
                bp = p
        tout[i] = best
        pout[i] = bp
    return tout, pout
