"""Compile every numba kernel of the runtime into numba's cache, before it is needed.

numba compiles a kernel on its first call and, with ``cache=True`` (every kernel here), stores the
machine code next to its source (``__pycache__``) or in ``NUMBA_CACHE_DIR``; later processes load
it in milliseconds. The first start after an install therefore compiles: 38.6 s of the runtime's
groups on an idle 2-core Zen 5, the LiDAR range kernel 27.3 s of it
(bench/results/amd-epyc-2c-24g-03f5c8/warmup_jobs1.json) (the warm-up of ``edge run`` does it before any
thread starts, but the first mission start still waits for it). ``edge warmup`` does it ahead, at
install time, and in parallel: the kernels fall into independent groups, and ``--jobs N`` compiles
N groups at once in separate processes (numba compiles one function on one core).

Each group calls the runtime's own entry points on small inputs of the array types the daemon
hands them (C-contiguous and read-only buffers are distinct numba types), so what is compiled is
exactly what a run loads. The simulator's kernels (the synthetic source's renders and scans) are
groups too when the simulator is installed (``edge.sources.simulator_warmups``).

Python::

    from edge.warmup import warm, GROUPS
    report = warm(jobs=2)        # {group: {"seconds": s, "compiled": n}} for every group
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
import time
from collections.abc import Callable, Sequence

import numpy as np

from earlap.errors import UserError

__all__ = ["GROUPS", "all_groups", "warm", "sharpness", "lidar", "detector_io"]

#: the rig whose cameras and LiDAR shape the LiDAR group's inputs (any rig gives the same types)
DEFAULT_RIG = "pkg:calib/rigs/d455x5.yaml"


def sharpness(width: int = 320, height: int = 200, modes: Sequence = ("full", "fast")) -> None:
    """Frame scoring (:func:`edge.sharpness.frame_stats`): BGR, Y-plane and gray frames, writable
    and read-only (a memory-mapped replay's frames are read-only, another numba type)."""
    from edge.sharpness import frame_stats

    bgr = np.full((height, width, 3), 90, np.uint8)
    for img, layout in ((bgr, "bgr"), (bgr[:, :, 0].copy(), "y"), (bgr[:, :, 0].copy(), "gray")):
        ro = img.copy()
        ro.flags.writeable = False
        for mode in modes:
            frame_stats(img, layout, mode)
            frame_stats(ro, layout, mode)


def lidar(rig: str | None = None) -> None:
    """LiDAR range (:class:`edge.lidar.RangeFinder`: the range kernel and the point projection) and
    :func:`edge.lidar.estimate_range`."""
    from calib import load_rig
    from edge.config import resolve_path
    from edge.lidar import RangeFinder, estimate_range

    r = load_rig(resolve_path(rig or DEFAULT_RIG, os.getcwd()))
    cam = next(iter(r.cameras.values()))
    m = cam.model
    finder = RangeFinder(r, [cam.name])
    pts = np.random.default_rng(0).normal(0, 5, (4096, 3)).astype(np.float32)
    box = np.array([[m.width * 0.4, m.height * 0.4, m.width * 0.6, m.height * 0.6]])
    finder.measure(pts, {cam.name: box})
    finder.project(pts)
    estimate_range(np.linspace(1.0, 5.0, 64))


def detector_io(width: int = 320, height: int = 192) -> None:
    """The detector's pre- and post-processing: the fused BGR->RGB/HWC->CHW/255 conversion of a
    letterboxed frame (writable and read-only sources) and the decode of the graph's output."""
    from edge.postprocess import postprocess
    from edge.preprocess import Preprocessor

    frame = np.full((height + 8, width + 8, 3), 90, np.uint8)
    ro = frame.copy()
    ro.flags.writeable = False
    for fmt in ("float32_nchw", "uint8_nhwc"):
        pre = Preprocessor(width, height, 1, input_format=fmt)
        pre([frame])
        pre([ro])
    out = np.zeros((64, 12), np.float32)
    out[:, 2:4] = 10.0
    out[::7, 4] = 0.9
    out[::7, 5] = 1.0
    postprocess(out, np.full(7, 0.25, np.float32), None)


#: the runtime's own groups (name -> function); the simulator's are added by :func:`all_groups`
GROUPS: dict[str, Callable[[], None]] = {"lidar": lidar, "sharpness": sharpness, "detector": detector_io}


def all_groups() -> dict[str, Callable[[], None]]:
    """The simulator's groups when it is installed, then the runtime's: the longest first, so that
    ``jobs=2`` keeps both processes busy to the end."""
    from edge.sources import simulator_warmups

    return {**simulator_warmups(), **GROUPS}


def _run_group(name: str) -> tuple[str, float, int]:
    """Run one group in this process; (name, seconds, numba compiles it started)."""
    import numba.core.event as ev

    fn = all_groups()[name]
    counter = {"n": 0}

    class _Count(ev.Listener):
        def on_start(self, event):
            counter["n"] += 1

        def on_end(self, event):
            pass

    listener = _Count()
    ev.register("numba:compile", listener)
    t0 = time.perf_counter()
    try:
        fn()
    finally:
        ev.unregister("numba:compile", listener)
    return name, time.perf_counter() - t0, counter["n"]


def warm(groups: Sequence[str] | None = None, jobs: int = 1, progress: Callable[[str, float, int], None] | None = None) -> dict:
    """Run the warm-up ``groups`` (default: every group), ``jobs`` of them at once in separate
    processes (``jobs=1``: here, one after the other). Returns ``{group: {"seconds", "compiled"}}``
    (``compiled``: numba compilations started, nested functions included; 0 when everything came
    from the cache). ``progress(name, seconds, compiled)`` is called as each group ends."""
    known = all_groups()
    names = list(known) if not groups else list(dict.fromkeys(groups))
    unknown = [g for g in names if g not in known]
    if unknown:
        raise UserError(f"warmup: unknown group(s) {', '.join(unknown)}; the groups here are {', '.join(known)}")
    if not isinstance(jobs, int) or jobs < 1:
        raise UserError(f"warmup: jobs must be a whole number >= 1, got {jobs!r}")
    report = {}

    def done(name, seconds, compiled):
        report[name] = {"seconds": round(seconds, 3), "compiled": compiled}
        if progress is not None:
            progress(name, seconds, compiled)

    if jobs == 1 or len(names) == 1:
        for g in names:
            done(*_run_group(g))
    else:
        # spawn: a fresh interpreter per worker (no forked locks or threads of the caller)
        with cf.ProcessPoolExecutor(max_workers=min(jobs, len(names)), mp_context=mp.get_context("spawn")) as pool:
            for fut in cf.as_completed([pool.submit(_run_group, g) for g in names]):
                done(*fut.result())
    return {g: report[g] for g in names}
