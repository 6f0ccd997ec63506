"""Microbenchmarks of the hot path: frame sharpness, frame windows, LiDAR projection + box range.

Run with::

    .venv/bin/pytest bench/test_micro_hotpath.py --benchmark-enable -q

Each group compares ours with the usual alternatives in one run (the machine is shared and noisy:
read ratios within a group, not absolute numbers across runs). Frames are 1280x768 BGR; the scan
is a 64-beam x 2048-column spinning LiDAR (131,072 points, column-major like the sensor's packets)
inside a tunnel, projected into the five cameras of calib/rigs/d455x5.yaml with 10 boxes each.
Everything runs on one thread (OpenCV's pool and numpy's BLAS are set to 1 thread for the comparison).
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib import load_rig
from edge.lidar import RangeFinder
from edge.sharpness import frame_stats
from edge.window import FrameWindow

RIG = Path(__file__).resolve().parents[1] / "calib" / "rigs" / "d455x5.yaml"
W, H = 1280, 768


@pytest.fixture(scope="module", autouse=True)
def one_cv2_thread():
    from bench.hotpath import one_blas_thread

    old = cv2.getNumThreads()
    cv2.setNumThreads(1)
    with one_blas_thread():  # the numpy baseline's matrix products too
        yield
    cv2.setNumThreads(old)


def camera_frame(seed=0, w=W, h=H):
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (h // 8, w // 8, 3), dtype=np.uint8)
    img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    noise = rng.integers(-6, 7, img.shape, dtype=np.int16)
    return np.clip(img.astype(np.int16) + noise, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def frame():
    return camera_frame()


# --------------------------------------------------------------------------------- sharpness
@pytest.mark.benchmark(group="sharpness 1280x768 BGR", min_rounds=50)
def test_sharpness_ours_full(benchmark, frame):
    s = benchmark(frame_stats, frame)
    ref = cv2.Laplacian(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY), cv2.CV_64F).var()
    assert abs(s.sharpness - ref) <= 1e-9 * ref


@pytest.mark.benchmark(group="sharpness 1280x768 BGR", min_rounds=50)
def test_sharpness_ours_fast(benchmark, frame):
    benchmark(frame_stats, frame, "bgr", "fast")


@pytest.mark.benchmark(group="sharpness 1280x768 BGR", min_rounds=50)
def test_sharpness_ours_gray_input(benchmark, frame):
    gray = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    benchmark(frame_stats, gray)


@pytest.mark.benchmark(group="sharpness 1280x768 BGR", min_rounds=50)
def test_sharpness_cv2_laplacian_64f_var(benchmark, frame):
    benchmark(lambda: cv2.Laplacian(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY), cv2.CV_64F).var())


@pytest.mark.benchmark(group="sharpness 1280x768 BGR", min_rounds=50)
def test_sharpness_cv2_laplacian_16s_meanstddev(benchmark, frame):
    def run():
        lap = cv2.Laplacian(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY), cv2.CV_16S)
        _, sd = cv2.meanStdDev(lap)
        return float(sd[0, 0]) ** 2

    benchmark(run)


@pytest.mark.benchmark(group="sharpness 1280x768 BGR", min_rounds=50)
def test_sharpness_cv2_cvtcolor_only(benchmark, frame):
    benchmark(cv2.cvtColor, frame, cv2.COLOR_BGR2GRAY)


# ------------------------------------------------------------------------------------ windows
@pytest.mark.benchmark(group="frame window")
def test_window_push_full_ring(benchmark, frame):
    w = FrameWindow(capacity=8, max_age_s=0.5)
    state = {"k": 0}

    def push():
        k = state["k"] = state["k"] + 1
        w.push(frame, float(k % 13), 120.0, 0.04 * k, k)

    for _ in range(8):  # full before the first timed push (and with --benchmark-disable, one call)
        push()
    benchmark(push)
    assert len(w) == 8


@pytest.mark.benchmark(group="frame window")
def test_window_best(benchmark, frame):
    w = FrameWindow(capacity=8, max_age_s=0.5)
    for k in range(8):
        w.push(frame, float(k % 5), 120.0, 0.04 * k, k)
    assert benchmark(w.best).seq == 4


@pytest.mark.benchmark(group="frame window")
def test_window_push5_take_best(benchmark, frame):
    """One detector slot's worth at 25 Hz / 5 Hz: five pushes and a take."""
    w = FrameWindow(capacity=8, max_age_s=0.5)
    state = {"k": 0}

    def slot():
        for _ in range(5):
            k = state["k"] = state["k"] + 1
            w.push(frame, float(k % 7), 120.0, 0.04 * k, k)
        return w.take_best()

    assert benchmark(slot) is not None


@pytest.mark.benchmark(group="frame window")
def test_window_offer_scores_and_pushes(benchmark, frame):
    w = FrameWindow(capacity=8, max_age_s=0.5)
    state = {"k": 0}

    def offer():
        k = state["k"] = state["k"] + 1
        return w.offer(frame, 0.04 * k, k)

    assert benchmark(offer)


# ------------------------------------------------------------------------- LiDAR range
def tunnel_scan(lidar, seed=0, radius=2.6, floor=-0.78):
    """64 x 2048 rays (column-major) into a tunnel along x: a cylinder of `radius` with a flat floor."""
    rng = np.random.default_rng(seed)
    el = np.deg2rad(lidar.beam_elevations_deg())
    az = np.deg2rad(lidar.column_azimuths_deg())
    A, E = np.meshgrid(az, el, indexing="ij")
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1).reshape(-1, 3)
    # Cylinder y^2 + (z - 0.5)^2 = r^2 (axis along x), the floor z = floor, end walls at x = +-40.
    oy, oz = 0.0, -0.5
    a = d[:, 1] ** 2 + d[:, 2] ** 2
    b = 2 * (oy * d[:, 1] + oz * d[:, 2])
    c = oy**2 + oz**2 - radius**2
    with np.errstate(divide="ignore", invalid="ignore"):
        t_cyl = (-b + np.sqrt(b * b - 4 * a * c)) / (2 * a)
        t_floor = np.where(d[:, 2] < 0, floor / d[:, 2], np.inf)
        t_end = np.where(d[:, 0] != 0, 40.0 / np.abs(d[:, 0]), np.inf)
    t = np.minimum(np.minimum(np.nan_to_num(t_cyl, nan=np.inf), t_floor), t_end)
    t = t + rng.normal(0, 0.02, t.shape)
    return (d * t[:, None]).astype(np.float32)


@pytest.fixture(scope="module")
def lidar_case():
    rig = load_rig(RIG)
    scan = tunnel_scan(rig.lidar)
    assert scan.shape == (131072, 3)
    rng = np.random.default_rng(1)
    boxes = {}
    for name, cam in rig.cameras.items():
        w, h = cam.model.width, cam.model.height
        x1, y1 = rng.uniform(0, 0.85 * w, 10), rng.uniform(0, 0.8 * h, 10)
        boxes[name] = np.stack([x1, y1, x1 + rng.uniform(40, 300, 10), y1 + rng.uniform(40, 220, 10)], axis=1)
    return rig, scan, boxes


@pytest.mark.benchmark(group="LiDAR 131k points x 5 cameras x 10 boxes")
def test_lidar_ours_cluster(benchmark, lidar_case):
    rig, scan, boxes = lidar_case
    finder = RangeFinder(rig)
    finder(scan, boxes)
    out = benchmark(finder, scan, boxes)
    n_in = sum(int(r["n_in_box"].sum()) for r in out)
    benchmark.extra_info["points_in_boxes"] = n_in
    assert n_in > 1000


@pytest.mark.benchmark(group="LiDAR 131k points x 5 cameras x 10 boxes")
def test_lidar_ours_mean(benchmark, lidar_case):
    rig, scan, boxes = lidar_case
    finder = RangeFinder(rig, estimator="mean")
    finder(scan, boxes)
    benchmark(finder, scan, boxes)


@pytest.mark.benchmark(group="LiDAR 131k points x 5 cameras x 10 boxes")
def test_lidar_ours_projection_only(benchmark, lidar_case):
    rig, scan, _ = lidar_case
    finder = RangeFinder(rig)
    finder(scan, {})
    benchmark(finder, scan, {})


def _numpy_reference(rig, scan, boxes):
    """Vectorized numpy: transform, radial-tangential distortion, in-image mask, boxes, mean.

    Without the fold cull (``r2 < max_radius**2``) this gives other (wrong) ranges on the D455
    rig: points far off-axis fold back into the image through the distortion polynomial."""
    out = []
    P = scan.astype(np.float64)
    for name, cam in rig.cameras.items():
        m = cam.model
        T = rig.transform(name, rig.lidar.name)
        Pc = P @ T[:3, :3].T + T[:3, 3]
        front = Pc[:, 2] > 0.05
        Q = Pc[front]
        x, y = Q[:, 0] / Q[:, 2], Q[:, 1] / Q[:, 2]
        k1, k2, p1, p2, k3 = m.dist
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        u = m.fx * (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)) + m.cx + 0.5
        v = m.fy * (y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y) + m.cy + 0.5
        inside = (u >= 0) & (u < m.width) & (v >= 0) & (v < m.height) & (r2 < m.max_radius**2)  # fold cull
        u, v, rr = u[inside], v[inside], np.linalg.norm(Q[inside], axis=1)
        res = []
        for x1, y1, x2, y2 in boxes[name]:
            sel = (u >= x1) & (u < x2) & (v >= y1) & (v < y2)
            res.append(rr[sel].mean() if sel.any() else math.nan)
        out.append(res)
    return out


@pytest.mark.benchmark(group="LiDAR 131k points x 5 cameras x 10 boxes")
def test_lidar_numpy_vectorized(benchmark, lidar_case):
    rig, scan, boxes = lidar_case
    ours = RangeFinder(rig, estimator="mean")(scan, boxes)
    ref = benchmark(_numpy_reference, rig, scan, boxes)
    for a, b in zip(ours, ref):
        assert np.allclose(a["range"], b, rtol=1e-6, equal_nan=True)


@pytest.mark.benchmark(group="LiDAR 131k points x 5 cameras x 10 boxes")
def test_lidar_cv2_projectpoints(benchmark, lidar_case):
    rig, scan, boxes = lidar_case

    def run():
        out = []
        for name, cam in rig.cameras.items():
            T = rig.transform(name, rig.lidar.name)
            rvec, _ = cv2.Rodrigues(T[:3, :3])
            uv, _ = cv2.projectPoints(scan.reshape(-1, 1, 3).astype(np.float64), rvec, T[:3, 3], cam.model.K, cam.model.dist)
            out.append(uv)
        return out

    benchmark.pedantic(run, rounds=3, iterations=1)
