"""Measure the synthetic world's cost: ``python -m bench.simbench [--images N] [--imgsz W H]``.

Renders N scenes of the ``edge-models synth`` distribution in this process (one core) and prints
the CPU time per image of each stage (scene building, rendering, JPEG encoding) and of one
LiDAR sweep, with the machine's load average: on a shared machine, compare runs side by side.
CPU time (``time.process_time``) is reported, not wall time, so other processes on the machine
inflate it less.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import cv2
import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.simbench", description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=40, help="scenes to render (default 40)")
    ap.add_argument("--imgsz", type=int, nargs=2, default=None, metavar=("W", "H"), help="default: native")
    ap.add_argument("--rig", default=None, help="rig file (default: the D455 x5 example rig)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scans", type=int, default=10, help="LiDAR sweeps to time (default 10)")
    args = ap.parse_args(argv)

    import calib
    from calib import load_rig
    import models.simdata as D
    from sim import make_route, make_world, simulate_scan

    cv2.setNumThreads(1)
    rig = load_rig(args.rig or os.path.join(os.path.dirname(calib.__file__), "rigs", "d455x5.yaml"))
    cams = {}
    for n, c in rig.cameras.items():
        m = c.model
        cams[n] = m if args.imgsz is None or tuple(args.imgsz) == (m.width, m.height) else m.scaled(*args.imgsz)
    D._warm_up()
    worker = D._Worker(rig, cams, args.seed, "/nonexistent")
    for n in cams:
        worker.renderer(n)
    # one untimed image per camera: caches and first-call costs
    worker_rng = np.random.default_rng([args.seed, 9, 9])
    sc = D.sample_scene(worker_rng, rig, cams, worker.rays)
    worker.renderer(sc.camera).render(sc.world, sc.T_world_camera, sc.settings, worker_rng)
    t = {"passage (amortized)": [], "scene": [], "render": [], "jpeg": []}
    labels = 0
    stages = {}
    for i in range(args.images):
        rng = np.random.default_rng([args.seed, 0, i])
        c0 = time.process_time()
        if i % D.GROUP == 0:
            base = D.sample_passage(np.random.default_rng([args.seed, 0, 1 << 40, i // D.GROUP]))
        c1 = time.process_time()
        sc = D.sample_scene(rng, rig, cams, worker.rays, base)
        c2 = time.process_time()
        out = worker.renderer(sc.camera).render(sc.world, sc.T_world_camera, sc.settings, rng)
        c3 = time.process_time()
        cv2.imencode(".jpg", out.image, [cv2.IMWRITE_JPEG_QUALITY, sc.jpeg_quality])
        c4 = time.process_time()
        t["passage (amortized)"].append(c1 - c0)
        t["scene"].append(c2 - c1)
        t["render"].append(c3 - c2)
        t["jpeg"].append(c4 - c3)
        for k, v in out.stats["cpu_ms"].items():
            stages.setdefault(k, []).append(v)
        labels += len(out.labels)
    total = np.sum([np.asarray(v) for v in t.values()], axis=0)
    W, H = next(iter(cams.values())).width, next(iter(cams.values())).height
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}")
    print(f"{args.images} images {W}x{H}, {labels} labels; CPU ms per image (one core):")
    for k, v in t.items():
        v = np.asarray(v) * 1000
        print(f"  {k:20s} median {np.median(v):7.1f}   mean {v.mean() if k != 'passage (amortized)' else v.sum() / len(v):7.1f}")
    print(f"  {'total':20s} median {np.median(total) * 1000:7.1f}   mean {total.mean() * 1000:7.1f}")
    print("render stages, CPU ms:  " + "  ".join(f"{k} {np.median(v):.1f}/{np.mean(v):.1f}" for k, v in stages.items())
          + "  (median/mean)")
    if args.scans > 0 and rig.lidar is not None:
        w = make_world(args.seed, "tunnel", length_m=120)
        route = make_route(w, 1.0)
        ts = []
        for k in range(args.scans + 1):
            T = route.pose(5.0 + 5.0 * k) @ rig.lidar.T_base_lidar
            c0 = time.process_time()
            pts = simulate_scan(w, T, rig.lidar, np.random.default_rng(k))
            ts.append(time.process_time() - c0)
        ts = np.asarray(ts[1:]) * 1000
        print(f"LiDAR sweep {rig.lidar.beams}x{rig.lidar.columns} ({len(pts)} points): median {np.median(ts):.1f} ms, "
              f"max {ts.max():.1f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
