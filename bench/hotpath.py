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
rotation within its group so that all methods see the same machine load; OpenCV runs on one
thread (as in the microbenchmarks). Rows give p50/p90, the speed-up of ours over the group's
baseline and, for per-frame work, the share of one core at 5 cameras x 25 Hz.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from bench.stats import summarize

__all__ = ["GROUPS", "run_hotpath", "hotpath_cases"]

#: group -> (unit, calls per second on the robot: 5 cameras x 25 Hz frames, 10 Hz scans, 25 inferences/s)
GROUPS = {
    "sharpness per frame (1280x768 BGR)": ("frame", 125.0),
    "LiDAR per scan (131k points, 5 cameras x 10 boxes)": ("scan", 10.0),
    "detector pre per frame (1280x800 -> 1280x768)": ("frame", 25.0),
    "detector post per frame (60,480 rows, 7 classes)": ("frame", 25.0),
}


def _numpy_post(out, thr):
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
        ("numpy mask/argmax + cv2 NMSBoxesBatched", False, lambda: _numpy_post(out, thr)),
        ("edge.postprocess (numba decode + NMS + map back)", True, lambda: postprocess(out, thr, g)),
    ]
    return cases


def run_hotpath(repeats: int = 20, warmup: int = 2, slow_repeats: int = 3, progress: bool = False) -> list[dict]:
    """Time every case; one row per method (see the module doc). ``slow_repeats`` applies to
    methods slower than 20 ms per call (cv2.projectPoints)."""
    import cv2
    from tqdm import tqdm

    old = cv2.getNumThreads()
    cv2.setNumThreads(1)
    rows = []
    try:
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
                })
    finally:
        cv2.setNumThreads(old)
    return rows
