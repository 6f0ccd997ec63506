"""``edge-calib check RIG.yaml``: validate a rig file and summarize what its cameras and LiDAR see.

The summary (also :func:`summarize` for code): each camera's field of view and pointing, the
azimuth coverage at the horizon (per 1-degree bin: which cameras see it; covered %, overlaps,
blind sectors), pairwise overlaps (horizon degrees and share of the sphere), and how much of each
camera's image lies inside the LiDAR's vertical field of view.

Exit status: 0 valid, 1 invalid or has problems, 2 bad arguments.
"""

from __future__ import annotations

import json
import math
import sys

import numpy as np

from earlap.errors import UserError
from calib.io import load_rig
from calib.rig import Rig, transform_points

# Fibonacci-sphere samples for solid-angle overlaps; subsampling step (px) for image statistics.
SPHERE_SAMPLES = 20000
GRID_STEP = 8
LIDAR_RANGES_M = (2.0, 10.0, math.inf)
FAR_FROM_BASE_M = 5.0


def add_arguments(p) -> None:
    p.add_argument("rig", metavar="RIG.yaml", help="rig file to check")
    p.add_argument("--min-coverage", type=float, default=0.0, metavar="PCT",
                   help="fail (exit 1) if less than PCT %% of the horizon is seen by a camera (default 0)")
    p.add_argument("--strict", action="store_true", help="treat warnings as problems")
    p.add_argument("--json", action="store_true", help="print the summary as JSON instead of text")


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    phi = math.pi * (3.0 - math.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _sees(cam, dirs_base: np.ndarray) -> np.ndarray:
    """Which base-frame directions (at infinity) a camera sees."""
    d_cam = dirs_base @ cam.T_camera_base[:3, :3].T
    _, mask = cam.model.visible(d_cam)
    return mask


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Circular runs of True in a 360-bin mask as (start_bin, length)."""
    n = mask.size
    if mask.all():
        return [(0, n)]
    if not mask.any():
        return []
    start = int(np.argmin(mask))  # a False bin: rotate so no run wraps
    m = np.roll(mask, -start)
    out, i = [], 0
    while i < n:
        if m[i]:
            j = i
            while j < n and m[j]:
                j += 1
            out.append(((i + start) % n, j - i))
            i = j
        else:
            i += 1
    return out


def _az(bin_index: int) -> int:
    """Bin index (any integer, taken modulo 360) -> azimuth of the bin's lower edge in [-180, 180)."""
    return bin_index % 360 - 180


def _span(start: int, length: int) -> dict:
    """A sector of ``length`` bins from bin ``start``; ``to_deg`` wraps into (-180, 180]."""
    a = _az(start)
    b = _az(start + length) if length < 360 else a + 360
    if b == -180 and length:
        b = 180
    return {"from_deg": a, "to_deg": b, "width_deg": length}


def summarize(rig: Rig) -> dict:
    """Coverage, overlap and LiDAR summary of a rig (plain dict; see the module docstring)."""
    names = list(rig.cameras)
    # Horizon: 1-degree bins [a, a+1) for a in -180..179, sampled at their centre.
    az = np.radians(np.arange(-180, 180) + 0.5)
    horizon = np.stack([np.cos(az), np.sin(az), np.zeros_like(az)], axis=1)
    sees = {n: _sees(rig.cameras[n], horizon) for n in names}
    count = np.sum([sees[n] for n in names], axis=0) if names else np.zeros(360, int)
    covered, overlap = count >= 1, count >= 2
    # Sectors with the same set of cameras.
    sets = [tuple(n for n in names if sees[n][i]) for i in range(360)]
    sectors = []
    start = next((i for i in range(360) if sets[i] != sets[i - 1]), 0)
    i = 0
    while i < 360:
        b = (start + i) % 360
        j = i
        while j < 360 and sets[(start + j) % 360] == sets[b]:
            j += 1
        sectors.append({**_span(b, j - i), "cameras": list(sets[b])})
        i = j
    sectors.sort(key=lambda x: x["from_deg"])

    sphere = _fibonacci_sphere(SPHERE_SAMPLES)
    on_sphere = {n: _sees(rig.cameras[n], sphere) for n in names}
    pairs = []
    for a_i, a in enumerate(names):
        for b in names[a_i + 1:]:
            h = int(np.sum(sees[a] & sees[b]))
            s = float(np.mean(on_sphere[a] & on_sphere[b]))
            if h or s:
                smaller = min(on_sphere[a].mean(), on_sphere[b].mean())
                pairs.append({"a": a, "b": b, "horizon_deg": h, "sphere_pct": 100 * s,
                              "pct_of_smaller_view": 100 * s / smaller if smaller else 0.0})

    cameras, problems, warnings = [], [], []
    for n in names:
        cam = rig.cameras[n]
        m = cam.model
        hf, vf, df = m.fov_deg()
        axis = cam.axis
        info = {
            "name": n, "model": m.kind, "width": m.width, "height": m.height,
            "fx": m.fx, "fy": m.fy, "cx": m.cx, "cy": m.cy,
            "hfov_deg": hf, "vfov_deg": vf, "dfov_deg": df,
            "azimuth_deg": math.degrees(math.atan2(axis[1], axis[0])),
            "elevation_deg": math.degrees(math.asin(max(-1.0, min(1.0, axis[2])))),
            "position_m": cam.position.tolist(),
            "sphere_pct": 100 * float(on_sphere[n].mean()),
        }
        cameras.append(info)
        # Every border pixel must have a ray: otherwise the distortion folds inside the image.
        w, h = m.width, m.height
        border = np.concatenate([
            np.stack([np.arange(w), np.zeros(w)], 1), np.stack([np.arange(w), np.full(w, h - 1)], 1),
            np.stack([np.zeros(h), np.arange(h)], 1), np.stack([np.full(h, w - 1), np.arange(h)], 1),
        ]).astype(np.float64)
        bad = int(np.isnan(m.unproject(border)[:, 0]).sum())
        if bad:
            problems.append(f"camera {n}: {bad} border pixels have no ray (the distortion model folds or passes "
                            f"90 deg inside the image); recalibrate or check the distortion coefficients")
        if np.linalg.norm(cam.position) > FAR_FROM_BASE_M:
            warnings.append(f"camera {n}: {np.linalg.norm(cam.position):.1f} m from the base origin; translations are in metres")
    for a_i, a in enumerate(names):
        for b in names[a_i + 1:]:
            if np.allclose(rig.cameras[a].T_base_camera, rig.cameras[b].T_base_camera, atol=1e-9):
                warnings.append(f"cameras {a} and {b} have the same pose (placeholder extrinsics?)")

    lidar = None
    if rig.lidar is not None:
        li = rig.lidar
        lo, hi = li.vfov_deg
        per_cam = {}
        for n in names:
            cam = rig.cameras[n]
            m = cam.model
            v, u = np.mgrid[GRID_STEP // 2 : m.height : GRID_STEP, GRID_STEP // 2 : m.width : GRID_STEP]
            rays = m.unproject(np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64))
            rays = rays[np.isfinite(rays[:, 0])]
            T_lc = rig.transform(li.name, n)
            pct = {}
            for rng in LIDAR_RANGES_M:
                if math.isinf(rng):
                    p = rays @ T_lc[:3, :3].T
                else:
                    p = transform_points(T_lc, rays * rng)
                elev = np.degrees(np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1])))
                pct["far" if math.isinf(rng) else f"{rng:g}m"] = 100 * float(np.mean((elev >= lo) & (elev <= hi))) if len(p) else 0.0
            per_cam[n] = pct
        covered_cams = [n for n in names if per_cam[n]["far"] > 0]
        for n in names:
            if per_cam[n]["far"] == 0:
                warnings.append(f"camera {n}: no part of its image is inside the LiDAR's vertical FOV; its detections get no range")
        lidar = {"name": li.name, "beams": li.beams, "columns": li.columns, "vfov_deg": list(li.vfov_deg),
                 "range_m": li.range_m, "position_m": li.T_base_lidar[:3, 3].tolist(),
                 "image_pct_in_vfov": per_cam, "cameras_covered": covered_cams}
    else:
        warnings.append("no LiDAR in the rig: detections get no range")

    blind = [_span(s, n) for s, n in _runs(~covered)]
    return {
        "name": rig.name,
        "cameras": cameras,
        "horizon": {
            "covered_pct": 100 * float(covered.mean()),
            "covered_deg": int(covered.sum()),
            "overlap_deg": int(overlap.sum()),
            "blind_sectors": blind,
            "sectors": sectors,
        },
        "pairs": pairs,
        "lidar": lidar,
        "problems": problems,
        "warnings": warnings,
    }


def format_summary(s: dict, source: str) -> str:
    out = []
    li = s["lidar"]
    out.append(f"rig {s['name'] or '(unnamed)'} ({source}): {len(s['cameras'])} cameras, "
               f"LiDAR {li['name'] if li else '(none)'}")
    out.append("cameras (FOV between outer pixel edges; pointing = optical axis in the base frame):")
    out.append(f"  {'name':<14}{'model':<9}{'size':>10}{'fx':>9}{'fy':>9}{'HFOV':>7}{'VFOV':>7}{'DFOV':>7}"
               f"{'azim':>8}{'elev':>7}  position (m)")
    for c in s["cameras"]:
        pos = " ".join(f"{v:+.3f}" for v in c["position_m"])
        out.append(f"  {c['name']:<14}{c['model']:<9}{c['width']:>5}x{c['height']:<4}{c['fx']:>9.1f}{c['fy']:>9.1f}"
                   f"{c['hfov_deg']:>7.1f}{c['vfov_deg']:>7.1f}{c['dfov_deg']:>7.1f}"
                   f"{c['azimuth_deg']:>+8.1f}{c['elevation_deg']:>+7.1f}  {pos}")
    h = s["horizon"]
    out.append(f"horizon coverage (1-deg azimuth bins, 0 = base +x, counter-clockwise): "
               f"{h['covered_pct']:.1f} % ({h['covered_deg']}/360 deg), seen by 2+ cameras: {h['overlap_deg']} deg")
    for sec in h["sectors"]:
        cams = ", ".join(sec["cameras"]) if sec["cameras"] else "BLIND"
        out.append(f"  {sec['from_deg']:+5d}..{sec['to_deg']:+5d} deg ({sec['width_deg']:3d})  {cams}")
    if h["blind_sectors"]:
        out.append("  blind sectors: " + ", ".join(f"{b['from_deg']:+d}..{b['to_deg']:+d} deg "
                                                  f"({b['width_deg']} deg)" for b in h["blind_sectors"]))
    else:
        out.append("  blind sectors: none")
    out.append("pairwise overlaps (horizon degrees; share of the sphere; share of the smaller view):")
    if not s["pairs"]:
        out.append("  none")
    for p in s["pairs"]:
        out.append(f"  {p['a']} & {p['b']}: {p['horizon_deg']} deg, {p['sphere_pct']:.2f} % of sphere, "
                   f"{p['pct_of_smaller_view']:.1f} % of the smaller view")
    if li:
        out.append(f"LiDAR {li['name']}: {li['beams']} beams x {li['columns']} columns, vertical FOV "
                   f"[{li['vfov_deg'][0]:+g}, {li['vfov_deg'][1]:+g}] deg, range {li['range_m']:g} m")
        out.append("  share of each camera's image inside the LiDAR vertical FOV, for objects at 2 m / 10 m / far:")
        for n, pct in li["image_pct_in_vfov"].items():
            out.append(f"  {n:<14}{pct['2m']:6.1f} % {pct['10m']:6.1f} % {pct['far']:6.1f} %")
        out.append(f"  cameras covered: {', '.join(li['cameras_covered']) or 'none'}")
    for w in s["warnings"]:
        out.append(f"warning: {w}")
    for p in s["problems"]:
        out.append(f"problem: {p}")
    return "\n".join(out)


def run(args) -> int:
    try:
        rig = load_rig(args.rig)
    except UserError as exc:
        print(f"problem: {exc}", file=sys.stderr)
        return 1
    s = summarize(rig)
    if s["horizon"]["covered_pct"] < args.min_coverage:
        s["problems"].append(f"horizon coverage {s['horizon']['covered_pct']:.1f} % is below --min-coverage {args.min_coverage:g} %")
    if args.strict:
        s["problems"] += [f"(strict) {w}" for w in s["warnings"]]
    if args.json:
        print(json.dumps(s, indent=2))
    else:
        print(format_summary(s, args.rig))
        print("OK" if not s["problems"] else f"{len(s['problems'])} problem(s)")
    return 1 if s["problems"] else 0
