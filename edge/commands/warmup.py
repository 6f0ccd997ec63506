"""``edge warmup [--jobs N] [--group G ...]``: compile every numba kernel into numba's cache.

Run it once after installing (or after an upgrade), on the robot, before the first mission: the
first ``edge run`` then loads its kernels instead of compiling them for a minute or more. It
prints one line per group (seconds, and how many functions numba compiled: 0 when the cache was
already warm) and exits 0. ``--jobs`` compiles that many groups at once in separate processes
(default: every core, at most the number of groups); ``--json OUT`` writes the timings (with the
CPU, the job count and the cache folder) for a record. Where numba puts the cache: next to the
installed sources (``__pycache__``), or in ``NUMBA_CACHE_DIR`` when that is set (set it where
site-packages is read-only, and set it the same for ``edge run``).
"""

from __future__ import annotations

import os
import time


def add_arguments(p) -> None:
    p.add_argument("--jobs", type=int, default=None, metavar="N",
                   help="groups compiled at once, in separate processes (default: the number of cores)")
    p.add_argument("--group", action="append", default=None, metavar="G",
                   help="only this group (repeatable); the groups: lidar, sharpness, detector, and sim when "
                        "the simulator is installed")
    p.add_argument("--json", default=None, metavar="OUT", help="write the groups' timings, the CPU and the settings here")


def run(args) -> int:
    from earlap.errors import UserError
    from edge.warmup import all_groups, warm

    groups = args.group or list(all_groups())
    jobs = args.jobs if args.jobs is not None else max(1, min(os.cpu_count() or 1, len(groups)))
    if jobs < 1:
        raise UserError(f"--jobs {jobs}: give a whole number >= 1")
    where = os.environ.get("NUMBA_CACHE_DIR") or "next to the installed sources (__pycache__)"
    print(f"warmup: {len(groups)} group(s) ({', '.join(groups)}) in {jobs} process(es); numba cache: {where}", flush=True)
    t0 = time.perf_counter()

    def line(name, seconds, compiled):
        state = f"compiled {compiled} function(s)" if compiled else "loaded from the cache"
        print(f"  {name:<10} {seconds:7.1f} s  {state}", flush=True)

    report = warm(groups, jobs, progress=line)
    wall = time.perf_counter() - t0
    print(f"warmup: done in {wall:.1f} s", flush=True)
    if args.json:
        import platform
        import sys

        from earlap.atomic import atomic_write_json
        from edge.isa import cpu_model, describe, host_isa

        atomic_write_json(args.json, {
            "schema": "earlap-warmup", "command": "edge " + " ".join(sys.argv[1:]) if sys.argv[1:] else "edge warmup",
            "cpu": cpu_model(), "isa": describe(host_isa()), "cores": os.cpu_count(), "python": platform.python_version(),
            "jobs": jobs, "numba_cache": where, "wall_s": round(wall, 3), "groups": report}, make_parents=True)
    return 0
