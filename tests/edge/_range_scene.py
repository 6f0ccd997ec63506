"""Synthetic ground truth for the LiDAR range estimators (shared by the range tests).

An artifact-sized box stands at a known distance in front of the rig's front camera, a wall
behind it and a floor under both; a 64 x 2048 LiDAR (the rig's) ray-casts the scene with range
noise. The detection box is the object's projected bounding box, enlarged and shifted like a
detector's, so wall and floor points fall inside it.
"""

from __future__ import annotations

import numpy as np


def _lidar_rays(lidar):
    el = np.deg2rad(lidar.beam_elevations_deg())
    az = np.deg2rad(lidar.column_azimuths_deg())
    A, E = np.meshgrid(az, el, indexing="ij")  # column-major order, like a spinning LiDAR
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1).reshape(-1, 3)
    return d


def _hit_box(o, d, lo, hi):
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - o) / d
        t2 = (hi - o) / d
    tmin = np.nanmax(np.minimum(t1, t2), axis=1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=1)
    hit = (tmax >= tmin) & (tmax > 0)
    return np.where(hit, np.maximum(tmin, 0), np.inf)


def scene(rig, rng, *, distance, gap, size, enlarge=1.3, shift=0.1, noise=0.02, floor_z=0.0, dust=0):
    """Returns (points (N,3) float32 in the LiDAR frame, box (4,), true range, object mask (N,)).

    The object's centre is ``distance`` m ahead of the front camera along base +x, resting on the
    floor (base z = floor_z), its largest extent across the view; the wall is ``gap`` m behind its
    back face. The true range is the mean camera-frame distance of the object's own in-box points.
    """
    cam = rig.cameras["front"]
    T_base_lidar = rig.lidar.T_base_lidar
    o_base = T_base_lidar[:3, 3]
    dirs_l = _lidar_rays(rig.lidar)
    dirs = dirs_l @ T_base_lidar[:3, :3].T
    a, b, c = sorted(size, reverse=True)
    cx = cam.position[0] + distance
    lo = np.array([cx - c / 2, -a / 2, floor_z])
    hi = np.array([cx + c / 2, a / 2, floor_z + b])
    t_obj = _hit_box(o_base[None], dirs, lo, hi)
    wall_x = hi[0] + gap
    with np.errstate(divide="ignore", invalid="ignore"):
        t_wall = np.where(dirs[:, 0] > 0, (wall_x - o_base[0]) / dirs[:, 0], np.inf)
        t_floor = np.where(dirs[:, 2] < 0, (floor_z - o_base[2]) / dirs[:, 2], np.inf)
    t = np.minimum(np.minimum(t_obj, t_wall), t_floor)
    is_obj = (t_obj <= t) & np.isfinite(t_obj)
    keep = np.isfinite(t) & (t < 120)
    if dust:
        # A few near returns (dust, a cable) in front of the object.
        idx = rng.choice(np.nonzero(keep & is_obj)[0], size=min(dust, int((keep & is_obj).sum())), replace=False) if (keep & is_obj).any() else []
        t = t.copy()
        t[idx] = t[idx] * rng.uniform(0.2, 0.6, len(idx))
        is_obj = is_obj.copy()
        is_obj[idx] = False
    t = t + rng.normal(0, noise, t.shape)
    t, is_obj = t[keep], is_obj[keep]
    P_l = dirs_l[keep] * t[:, None]  # the rays leave the LiDAR origin
    # Detection box: the object's projected bounding box, enlarged and shifted.
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    uv, _ = cam.project_base(corners)
    bx1, by1 = uv.min(axis=0) + 0.5
    bx2, by2 = uv.max(axis=0) + 0.5
    w, h = bx2 - bx1, by2 - by1
    cxb, cyb = (bx1 + bx2) / 2 + shift * w * rng.uniform(-1, 1), (by1 + by2) / 2 + shift * h * rng.uniform(-1, 1)
    box = np.array([cxb - enlarge * w / 2, cyb - enlarge * h / 2, cxb + enlarge * w / 2, cyb + enlarge * h / 2])
    # True range: the object's own points inside the box, camera-frame distance.
    T_cl = rig.transform("front", rig.lidar.name)
    Pc = P_l @ T_cl[:3, :3].T + T_cl[:3, 3]
    uvp, vis = cam.model.visible(Pc)
    ub, vb = uvp[:, 0] + 0.5, uvp[:, 1] + 0.5
    inb = vis & (ub >= box[0]) & (ub < box[2]) & (vb >= box[1]) & (vb < box[3])
    obj_in = inb & is_obj
    true_range = float(np.linalg.norm(Pc[obj_in], axis=1).mean()) if obj_in.any() else float("nan")
    return P_l.astype(np.float32), box, true_range, obj_in
