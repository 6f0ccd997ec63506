"""The hot path against the obvious baselines, outside pytest-benchmark, for the suite's tables.

The workloads and our functions are the ones the microbenchmarks time
(``bench/test_micro_hotpath.py`` and ``bench/test_micro_detector.py``: their frames, scans and
detector outputs are imported from there, so both report the same thing):

* **sharpness per frame** (1280x768 BGR): ``edge.sharpness.frame_stats`` full and fast modes
  against the usual ``cv2.Laplacian(gray, CV_64F).var()`` recipe and ``CV_16S`` + ``meanStdDev``;
* **LiDAR per scan** (131,072 points, 5 cameras, 10 boxes each): ``edge.lidar.RangeFinder``
  (projection + box ranges, cluster and mean estimators, projection only) against vectorized
  numpy and ``cv2.projectPoints``;
* **detector pre/post per frame** (1280x800 BGR in, 1280x768 network input):
  ``edge.preprocess.Preprocessor`` (uint8 BGR for image-input graphs, the fused float kernel for
  float graphs) against the naive numpy route and ``cv2.dnn.blobFromImage``;
  ``edge.postprocess.postprocess`` against the usual numpy mask/argmax route (same OpenCV NMS).

Each function is called ``warmup`` times, then timed ``repeats`` times (``time.perf_counter``), in
rotation within its group so that all methods see the same machine load; OpenCV and numpy's BLAS
run on one thread (as in the microbenchmarks: the table is per call, one thread; with its default
threads the numpy baseline's (N, 3) @ (3, 3) products spun up OpenBLAS threads, which on a loaded
2-core machine made that baseline 6x slower and its ratio meaningless). Rows give p50/p90, the
speed-up of ours over the group's baseline (the two ratios the hot path is held to: sharpness
against the usual ``cv2.Laplacian(gray, CV_64F).var()`` recipe, LiDAR range against vectorized
numpy) and, for per-frame work, the share of one core at 5 cameras x 25 Hz.
"""

from __future__ import annotations

import contextlib
import ctypes
import glob
import os
import sys
import time
from pathlib import Path

import numpy as np

from bench.stats import summarize

__all__ = ["GROUPS", "run_hotpath", "hotpath_cases", "one_blas_thread"]

# (get, set) thread-count functions of the OpenBLAS builds numpy wheels bundle.
_OPENBLAS_API = (("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
                 ("openblas_get_num_threads64_", "openblas_set_num_threads64_"),
                 ("openblas_get_num_threads", "openblas_set_num_threads"))


def _openblas():
    """(get, set) of numpy's bundled OpenBLAS, or None (another BLAS, or none found)."""
    libdir = os.path.join(os.path.dirname(np.__file__), "..", "numpy.libs")
    for path in sorted(glob.glob(os.path.join(libdir, "*openblas*"))):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for get_name, set_name in _OPENBLAS_API:
            if hasattr(lib, get_name) and hasattr(lib, set_name):
                return getattr(lib, get_name), getattr(lib, set_name)
    return None


@contextlib.contextmanager
def one_blas_thread():
    """numpy's BLAS on one thread inside the block (threadpoolctl if installed, else numpy's
    bundled OpenBLAS directly); yields whether it could be limited."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        threadpool_limits = None
    if threadpool_limits is not None:
        with threadpool_limits(limits=1, user_api="blas"):
            yield True
        return
    api = _openblas()
    if api is None:
        yield False
        return
    get, set_ = api
    old = int(get())
    set_(1)
    try:
        yield True
    finally:
        set_(old)

#: group -> (unit, calls per second on the robot: 5 cameras x 25 Hz frames, 10 Hz scans, 25 inferences/s)
GROUPS = {
    "sharpness per frame (1280x768 BGR)": ("frame", 125.0),
    "LiDAR per scan (131k points, 5 cameras x 10 boxes)": ("scan", 10.0),
    "detector pre per frame (1280x800 -> 1280x768)": ("frame", 25.0),
    "detector post per frame (60,480 rows, 7 classes)": ("frame", 25.0),
}


def numpy_post(out, thr):
    """The usual numpy route: confidence mask, class scores, argmax, per-class mask, OpenCV NMS."""
    import cv2

    x = out[out[:, 4] > thr.min()]
    sc = x[:, 5:] * x[:, 4:5]
    j = sc.argmax(1)
    s = sc[np.arange(len(j)), j]
    keep = s > thr[j]
    x, s, j = x[keep], s[keep], j[keep]
    boxes = np.stack([x[:, 0] - x[:, 2] / 2, x[:, 1] - x[:, 3] / 2, x[:, 2], x[:, 3]], axis=1)
    return cv2.dnn.NMSBoxesBatched(boxes, s, j.astype(np.int32), 0.0, 0.45)


def hotpath_cases(rig_path: str | Path | None = None) -> dict[str, list[tuple[str, bool, object]]]:
    """``{group: [(method, is_ours, callable), ...]}``; the first non-ours entry is the baseline."""
    import cv2

    from bench import test_micro_detector as md
    from bench import test_micro_hotpath as mh
    from calib import load_rig
    from edge.letterbox import letterbox, letterbox_geometry, new_canvas
    from edge.lidar import RangeFinder
    from edge.postprocess import postprocess
    from edge.preprocess import Preprocessor
    from edge.sharpness import frame_stats

    cases: dict[str, list] = {}
    frame = mh.camera_frame()
    gray_of = lambda f: cv2.cvtColor(f, cv2.COLOR_BGR2GRAY)  # noqa: E731

    def lap16():
        lap = cv2.Laplacian(gray_of(frame), cv2.CV_16S)
        _, sd = cv2.meanStdDev(lap)
        return float(sd[0, 0]) ** 2

    cases["sharpness per frame (1280x768 BGR)"] = [
        ("cv2.Laplacian(gray, CV_64F).var() (the usual recipe)", False, lambda: cv2.Laplacian(gray_of(frame), cv2.CV_64F).var()),
        ("cv2.Laplacian CV_16S + meanStdDev", False, lap16),
        ("edge.sharpness full (exact, numba)", True, lambda: frame_stats(frame)),
        ("edge.sharpness fast (daemon default)", True, lambda: frame_stats(frame, "bgr", "fast")),
    ]

    rig = load_rig(rig_path or mh.RIG)
    scan = mh.tunnel_scan(rig.lidar)
    rng = np.random.default_rng(1)
    boxes = {}
    for name, cam in rig.cameras.items():
        w, h = cam.model.width, cam.model.height
        x1, y1 = rng.uniform(0, 0.85 * w, 10), rng.uniform(0, 0.8 * h, 10)
        boxes[name] = np.stack([x1, y1, x1 + rng.uniform(40, 300, 10), y1 + rng.uniform(40, 220, 10)], axis=1)
    finder = RangeFinder(rig)
    finder_mean = RangeFinder(rig, estimator="mean")
    P = scan.reshape(-1, 1, 3).astype(np.float64)
    proj = []
    for name, cam in rig.cameras.items():
        T = rig.transform(name, rig.lidar.name)
        rvec, _ = cv2.Rodrigues(T[:3, :3])
        proj.append((rvec, T[:3, 3].copy(), cam.model.K, cam.model.dist))

    def project_points():
        return [cv2.projectPoints(P, rv, tv, K, d)[0] for rv, tv, K, d in proj]

    cases["LiDAR per scan (131k points, 5 cameras x 10 boxes)"] = [
        ("numpy vectorized projection + boxes + mean", False, lambda: mh._numpy_reference(rig, scan, boxes)),
        ("cv2.projectPoints (projection only)", False, project_points),
        ("edge.lidar RangeFinder, cluster (daemon default)", True, lambda: finder(scan, boxes)),
        ("edge.lidar RangeFinder, mean", True, lambda: finder_mean(scan, boxes)),
        ("edge.lidar RangeFinder, projection only", True, lambda: finder(scan, {})),
    ]

    W, H = md.W, md.H
    src = md.camera_frame()
    canvas = new_canvas(W, H)
    g = letterbox_geometry(md.SRC_W, md.SRC_H, W, H)

    def naive():
        img, _ = letterbox(src, W, H)
        return np.ascontiguousarray(img[:, :, ::-1].transpose(2, 0, 1)[None], dtype=np.float32) / np.float32(255)

    def blob():
        letterbox(src, W, H, g, out=canvas)
        return cv2.dnn.blobFromImage(canvas, 1 / 255.0, swapRB=True)

    pre_f = Preprocessor(W, H, 1, "float32_nchw", "rgb")
    pre_u = Preprocessor(W, H, 1, "uint8_nhwc", "bgr")
    cases["detector pre per frame (1280x800 -> 1280x768)"] = [
        ("numpy: letterbox + flip/transpose/float/scale", False, naive),
        ("letterbox + cv2.dnn.blobFromImage", False, blob),
        ("edge.preprocess float32 NCHW (fused numba kernel)", True, lambda: pre_f.put(0, src)),
        ("edge.preprocess uint8 BGR NHWC (image-input graphs)", True, lambda: pre_u.put(0, src)),
    ]

    out = md.realistic_output()
    thr = np.full(md.NC, 0.25, np.float32)
    cases["detector post per frame (60,480 rows, 7 classes)"] = [
        ("numpy mask/argmax + cv2 NMSBoxesBatched", False, lambda: numpy_post(out, thr)),
        ("edge.postprocess (numba decode + NMS + map back)", True, lambda: postprocess(out, thr, g)),
    ]
    return cases


def run_hotpath(repeats: int = 20, warmup: int = 2, slow_repeats: int = 5, progress: bool = False) -> list[dict]:
    """Time every case; one row per method (see the module doc). ``slow_repeats`` applies to
    methods slower than 20 ms per call (the numpy LiDAR baseline, cv2.projectPoints)."""
    import cv2
    from tqdm import tqdm

    old = cv2.getNumThreads()
    cv2.setNumThreads(1)
    rows = []
    blas = contextlib.ExitStack()
    try:
        blas_one = blas.enter_context(one_blas_thread())
        cases = hotpath_cases()
        for group, methods in tqdm(cases.items(), desc="hot path", disable=not progress, leave=False):
            est = {}
            for name, _, fn in methods:
                for _ in range(max(1, warmup)):
                    t0 = time.perf_counter()
                    fn()
                    est[name] = time.perf_counter() - t0
            samples: dict[str, list[float]] = {name: [] for name, _, _ in methods}
            for i in range(max(1, repeats)):
                for name, _, fn in methods:
                    if est[name] > 0.02 and i >= slow_repeats:
                        continue
                    t0 = time.perf_counter()
                    fn()
                    samples[name].append(1e3 * (time.perf_counter() - t0))
            unit, per_s = GROUPS[group]
            base = next(name for name, ours, _ in methods if not ours)
            base_p50 = summarize(samples[base])["p50"]
            for name, ours, _ in methods:
                s = summarize(samples[name])
                rows.append({
                    "group": group, "method": name, "ours": ours, "baseline": name == base, "unit": unit,
                    "p50_ms": s["p50"], "p90_ms": s["p90"], "min_ms": s["min"], "runs": s["n"], "spread": s["spread"],
                    "speedup_vs_baseline": base_p50 / s["p50"] if s["p50"] > 0 else None,
                    "core_pct_on_robot": s["p50"] * per_s / 10.0,  # ms per call x calls/s / 1000 ms x 100 %
                    "calls_per_s_on_robot": per_s,
                    "blas_threads": 1 if blas_one else None,
                })
    finally:
        blas.close()
        cv2.setNumThreads(old)
    return rows


# ---------------------------------------------------------------------------------------------
# Before / after: the hot-path kernels of a git revision against the working tree's
# ---------------------------------------------------------------------------------------------
_KERNEL_FILES = ("edge/lidar.py", "edge/sharpness.py")


def _module_at(rev: str, path: str, where: Path):
    """Import ``path`` as it was at git revision ``rev`` (a copy in ``where``)."""
    import importlib.util
    import subprocess

    root = Path(__file__).resolve().parents[1]
    text = subprocess.run(["git", "show", f"{rev}:{path}"], cwd=root, check=True, capture_output=True, text=True).stdout
    name = f"{Path(path).stem}_at_{rev.replace('/', '_').replace('~', '_').replace('^', '_')}"
    file = where / f"{name}.py"
    file.write_text(text)
    spec = importlib.util.spec_from_file_location(name, file)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def compare_revision(rev: str, rounds: int = 60, slow_rounds: int = 8) -> dict:
    """Time the LiDAR range and sharpness kernels of revision ``rev`` and of the working tree side
    by side: interleaved rounds in one process, CPU time of the calling thread
    (``time.thread_time``: the other jobs of a shared machine cost it little) and wall time; the
    baselines (numpy, the usual OpenCV recipe) in the same rotation, on one thread. The outputs
    of both revisions are checked to agree first. Returns ``{"rows": [...], "rev": rev}``."""
    import math
    import tempfile

    import cv2

    from bench import test_micro_hotpath as mh
    from calib import load_rig
    from edge import lidar as new_lidar
    from edge import sharpness as new_sharp

    old_cv2 = cv2.getNumThreads()
    cv2.setNumThreads(1)
    tmp = tempfile.TemporaryDirectory()
    try:
        old_lidar = _module_at(rev, _KERNEL_FILES[0], Path(tmp.name))
        old_sharp = _module_at(rev, _KERNEL_FILES[1], Path(tmp.name))
        rig = load_rig(mh.RIG)
        scan = mh.tunnel_scan(rig.lidar)
        rng = np.random.default_rng(1)
        boxes = {}
        for name, cam in rig.cameras.items():  # the workload of hotpath_cases / the microbenchmarks
            w, h = cam.model.width, cam.model.height
            x1, y1 = rng.uniform(0, 0.85 * w, 10), rng.uniform(0, 0.8 * h, 10)
            boxes[name] = np.stack([x1, y1, x1 + rng.uniform(40, 300, 10), y1 + rng.uniform(40, 220, 10)], axis=1)
        frame = mh.camera_frame()
        groups = {}
        lid = {}
        for tag, mod in (("before", old_lidar), ("after", new_lidar)):
            for est in ("cluster", "mean"):
                lid[tag, est] = mod.RangeFinder(rig, estimator=est)
        a, b = lid["before", "cluster"].measure(scan, boxes), lid["after", "cluster"].measure(scan, boxes)
        assert (a.n_seen == b.n_seen).all(), "the revisions disagree (points seen)"
        for x, y in zip(a.per_camera, b.per_camera):
            assert np.array_equal(x["n_in_box"], y["n_in_box"]) and np.array_equal(x["n_used"], y["n_used"])
            assert np.allclose(x["range"], y["range"], rtol=1e-12, equal_nan=True)
        groups["LiDAR per scan (131k points, 5 cameras x 10 boxes)"] = [
            ("numpy vectorized projection + boxes + mean", lambda: mh._numpy_reference(rig, scan, boxes)),
            *[(f"RangeFinder, {est}, {tag}", (lambda f=lid[tag, est]: f(scan, boxes)))
              for est in ("cluster", "mean") for tag in ("before", "after")],
            *[(f"RangeFinder, projection only, {tag}", (lambda f=lid[tag, "cluster"]: f(scan, {})))
              for tag in ("before", "after")],
        ]
        for mode in ("fast", "full"):
            assert old_sharp.frame_stats(frame, "bgr", mode) == new_sharp.frame_stats(frame, "bgr", mode)
        gray_of = lambda f: cv2.cvtColor(f, cv2.COLOR_BGR2GRAY)  # noqa: E731
        groups["sharpness per frame (1280x768 BGR)"] = [
            ("cv2.Laplacian(gray, CV_64F).var() (the usual recipe)", lambda: cv2.Laplacian(gray_of(frame), cv2.CV_64F).var()),
            *[(f"frame_stats {mode}, {tag}", (lambda m=mod, md=mode: m.frame_stats(frame, "bgr", md)))
              for mode in ("fast", "full") for tag, mod in (("before", old_sharp), ("after", new_sharp))],
        ]
        rows = []
        with one_blas_thread() as blas_one:
            for group, methods in groups.items():
                for _, fn in methods:  # compile / warm up
                    fn()
                    fn()
                cpu = {name: [] for name, _ in methods}
                wall = {name: [] for name, _ in methods}
                for i in range(rounds):
                    for name, fn in methods:
                        if name.startswith("numpy") and i >= slow_rounds:
                            continue
                        t0, c0 = time.perf_counter(), time.thread_time()
                        fn()
                        cpu[name].append(1e3 * (time.thread_time() - c0))
                        wall[name].append(1e3 * (time.perf_counter() - t0))
                base = methods[0][0]
                base_cpu = summarize(cpu[base])["p50"]
                for name, _ in methods:
                    c, w = summarize(cpu[name]), summarize(wall[name])
                    before = name.replace(", after", ", before")
                    rows.append({
                        "group": group, "method": name, "cpu_p50_ms": c["p50"], "cpu_min_ms": c["min"],
                        "wall_p50_ms": w["p50"], "runs": c["n"],
                        "vs_baseline_cpu": base_cpu / c["p50"],
                        "after_vs_before_cpu": (summarize(cpu[before])["p50"] / c["p50"]
                                                if name.endswith(", after") else math.nan),
                        "blas_threads": 1 if blas_one else None,
                    })
    finally:
        tmp.cleanup()
        cv2.setNumThreads(old_cv2)
    return {"rev": rev, "rounds": rounds, "rows": rows}


def comparison_table(result: dict) -> str:
    """The before/after rows as a markdown table."""
    lines = ["| work | method | CPU p50 ms | CPU min ms | wall p50 ms | runs | vs baseline (CPU) | after vs before |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in result["rows"]:
        gain = "" if r["after_vs_before_cpu"] != r["after_vs_before_cpu"] else f"{r['after_vs_before_cpu']:.2f}x"
        lines.append(f"| {r['group']} | {r['method']} | {r['cpu_p50_ms']:.3f} | {r['cpu_min_ms']:.3f} | "
                     f"{r['wall_p50_ms']:.3f} | {r['runs']} | {r['vs_baseline_cpu']:.1f}x | {gain} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    """``python -m bench.hotpath --before REV [--rounds N] [--out DIR]``: the before/after table."""
    import argparse
    import json

    from bench.machine import describe, machine_info

    ap = argparse.ArgumentParser(prog="python -m bench.hotpath", description=compare_revision.__doc__.split("\n\n")[0])
    ap.add_argument("--before", required=True, help="git revision whose edge/lidar.py and edge/sharpness.py to time")
    ap.add_argument("--rounds", type=int, default=60, help="interleaved rounds (numpy baseline: 8)")
    ap.add_argument("--out", type=Path, help="also write before-after.json and before-after.md here")
    a = ap.parse_args(argv)
    info = machine_info()
    result = compare_revision(a.before, rounds=a.rounds)
    result["machine"] = {"id": info["machine_id"], "describe": describe(info)}
    table = comparison_table(result)
    head = f"Before = {a.before}, after = working tree; {info['machine_id']}: {describe(info)}\n"
    print(head)
    print(table)
    if a.out:
        from earlap.atomic import atomic_path

        a.out.mkdir(parents=True, exist_ok=True)
        with atomic_path(a.out / "before-after.json") as p:
            Path(p).write_text(json.dumps(result, indent=1))
        with atomic_path(a.out / "before-after.md") as p:
            Path(p).write_text(head + "\n" + table + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
