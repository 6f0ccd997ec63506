"""A spinning multi-beam LiDAR cast against the same world the cameras see.

Beams are evenly spread over the vertical field of view (ring 0 is the lowest), columns evenly
over 360 degrees (column 0 looks along the LiDAR's +x, azimuth grows towards +y). Every ray is
cast through the passage and the primitives (binned into ray tiles like the camera's pixels);
a return is kept when its range, after Gaussian range noise, lies within ``[min_range,
max_range]`` and the ray was not dropped (``dropout`` probability). The scan is instantaneous
(no motion distortion during the sweep).
"""

from __future__ import annotations

import functools

import numpy as np

from sim import kernels as G

TILE_BEAMS = 8
TILE_COLS = 32


def _vfov(vfov_deg) -> tuple[float, float]:
    v = np.atleast_1d(np.asarray(vfov_deg, dtype=np.float64)).ravel()
    if v.size == 1:
        lo, hi = -float(v[0]) / 2, float(v[0]) / 2
    elif v.size == 2:
        lo, hi = float(min(v)), float(max(v))
    else:
        raise ValueError(f"vfov_deg must be a total angle or (min, max) degrees, got {vfov_deg!r}")
    if not (-90.0 <= lo < hi <= 90.0):
        raise ValueError(f"vertical field of view must lie within -90..90 degrees, got {lo}..{hi}")
    return lo, hi


@functools.lru_cache(maxsize=8)
def lidar_rays(beams: int, columns: int, vfov_lo_deg: float, vfov_hi_deg: float) -> np.ndarray:
    """(beams, columns, 3) float32 unit rays in the LiDAR frame (read-only), the same angles as
    :meth:`calib.Lidar.beam_elevations_deg` and :meth:`calib.Lidar.column_azimuths_deg`."""
    if beams < 1 or columns < 1:
        raise ValueError(f"a LiDAR needs >= 1 beam and column, got {beams} x {columns}")
    el = np.radians(np.linspace(vfov_lo_deg, vfov_hi_deg, beams)) if beams > 1 else np.radians([0.5 * (vfov_lo_deg + vfov_hi_deg)])
    az = 2.0 * np.pi * np.arange(columns) / columns
    ce, se = np.cos(el)[:, None], np.sin(el)[:, None]
    rays = np.stack([ce * np.cos(az)[None], ce * np.sin(az)[None], np.broadcast_to(se, (beams, columns))], axis=-1)
    rays = rays.astype(np.float32)
    rays.flags.writeable = False
    return rays


@functools.lru_cache(maxsize=8)
def _lidar_tiles(beams, columns, lo, hi):
    rays = lidar_rays(beams, columns, lo, hi)
    fine = G.tile_cones(rays, TILE_BEAMS, TILE_COLS)
    nty = (beams + TILE_BEAMS - 1) // TILE_BEAMS
    ntx = (columns + TILE_COLS - 1) // TILE_COLS
    coarse = G.coarse_cones(fine, nty, ntx, 4)
    return rays, fine, coarse, nty, ntx




def simulate_scan(world, T_world_lidar, lidar, rng=None, *, noise_m: float = 0.01, dropout: float = 0.0,
                  min_range: float | None = None, max_range: float | None = None, with_index: bool = False,
                  noise_seed: int | None = None):
    """One sweep of ``lidar`` at ``T_world_lidar`` (4x4, LiDAR frame to world).

    ``lidar`` needs ``beams``, ``columns``, ``vfov_deg`` ((lowest, highest) elevation, or a total
    angle centred on the horizon) and ``range_m``: a :class:`calib.Lidar`. ``min_range`` defaults
    to the LiDAR's ``min_range_m`` (else 0.3 m), ``max_range`` to its ``range_m``.
    Returns (N,3) float32 points in the LiDAR frame; with ``with_index`` also (N,) int16 ring and
    column of each point. ``rng`` draws the noise seed (unless ``noise_seed`` fixes it).
    """
    from sim.render import _check_pose

    T = _check_pose(T_world_lidar, "T_world_lidar")
    beams, columns = int(lidar.beams), int(lidar.columns)
    lo, hi = _vfov(lidar.vfov_deg)
    max_r = float(max_range if max_range is not None else lidar.range_m)
    if min_range is None:
        min_range = float(getattr(lidar, "min_range_m", 0.3) or 0.0)
    if not (max_r > min_range >= 0.0):
        raise ValueError(f"need max_range > min_range >= 0, got {max_r} and {min_range}")
    if noise_m < 0 or not (0.0 <= dropout <= 1.0):
        raise ValueError("noise_m must be >= 0 and dropout within 0..1")
    rays, fine, coarse, nty, ntx = _lidar_tiles(beams, columns, lo, hi)
    Rwl = np.ascontiguousarray(T[:3, :3])
    o = T[:3, 3].copy()
    ptype, pobj, pf = world.packed()
    if len(ptype):
        plo = G.local_origins(pf, o[0], o[1], o[2])
        cc = (pf[:, G.PF_BS : G.PF_BS + 3] - o) @ Rwl
        spheres = np.concatenate([cc, pf[:, G.PF_BS + 3 : G.PF_BS + 4]], axis=1)
        dist = np.linalg.norm(cc, axis=1)
        keep = np.nonzero(dist - spheres[:, 3] < max_r)[0]
        order = keep[np.argsort(dist[keep], kind="stable")].astype(np.int64)
    else:
        plo = np.zeros((0, 8))
        spheres = np.zeros((0, 4))
        order = np.zeros(0, dtype=np.int64)
    start, items = G.bin_spheres(fine, coarse, nty, ntx, 4, spheres, order)
    if noise_seed is None:
        noise_seed = int((rng if rng is not None else np.random.default_rng()).integers(0, 2**63 - 1))
    k0 = int(G.find_segment(world.seg, o[0], o[1]))
    out_r = np.empty((beams, columns), dtype=np.float32)
    out_hit = np.empty((beams, columns), dtype=np.bool_)
    G.scan_kernel(rays, Rwl, o[0], o[1], o[2], k0, world.seg, world.sec, world.tex, world.prof, ptype, pf, plo, start,
          items, nty, ntx, TILE_BEAMS, TILE_COLS, float(noise_m), np.uint64(min(int(dropout * 2.0**64), 2**64 - 1)),
          float(min_range), max_r,
          np.uint64(noise_seed), out_r, out_hit)
    ring, col = np.nonzero(out_hit)
    pts = (rays[ring, col] * out_r[ring, col][:, None]).astype(np.float32)
    if with_index:
        return pts, ring.astype(np.int16), col.astype(np.int16)
    return pts


__all__ = ["simulate_scan", "lidar_rays"]
