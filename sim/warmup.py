"""The simulator's numba warm-up (``edge warmup``, through ``sim.source.WARMUPS``).

One group, ``sim``: a small world (its placement casts rays), one render of each kind the
synthetic source makes (a keyframe with motion blur and one without), one LiDAR sweep and the
replay's conversion of a read-only range image into points, on a camera scaled down to 160x100
(the kernels' types do not depend on the size). One group, not three: every part needs the world,
and building it compiles the ray caster, so splitting them would compile that twice in parallel.
"""

from __future__ import annotations

import numpy as np


def warm_sim(rig: str | None = None) -> None:
    from calib import load_rig
    from edge.config import resolve_path
    from edge.sources.synthetic import SyntheticConfig
    from edge.warmup import DEFAULT_RIG
    from sim.drive import route_objects
    from sim.lidar import lidar_rays, simulate_scan
    from sim.render import Renderer, RenderSettings
    from sim.source import _scan_points

    r = load_rig(resolve_path(rig or DEFAULT_RIG, "."))
    cfg = SyntheticConfig(seed=0, route={"length_m": 4.0, "duration_s": 6.0},
                          world={"n_artifacts": 2, "n_distractors": 1})
    world, route, _ = route_objects(cfg)
    cam = next(iter(r.cameras.values()))
    T_wb = route.pose(1.0)
    renderer = Renderer(cam.model.scaled(160, 100))
    for blur in ((0.0, 0.0), (3.0, 1.0)):
        renderer.render(world, T_wb @ cam.T_base_camera, RenderSettings(motion_blur_px=blur, noise_seed=1))
    L = r.lidar
    simulate_scan(world, T_wb @ L.T_base_lidar, L, with_index=True, noise_seed=1, min_range=L.min_range_m)
    rays = np.ascontiguousarray(lidar_rays(L.beams, L.columns, *L.vfov_deg))
    ranges = np.full((L.beams, L.columns), 5000, np.uint16)
    ranges.flags.writeable = False  # the replay reads a read-only memory map
    _scan_points(ranges, rays, np.empty((L.beams * L.columns, 3), np.float32))


WARMUPS = {"sim": warm_sim}
