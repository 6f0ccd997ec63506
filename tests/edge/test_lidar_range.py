"""LiDAR range: the numba finder against a float64 numpy + cv2.projectPoints reference, estimators,
the synthetic ground truth (object before a wall), bad input."""

import math
import pathlib
import sys
import threading

import cv2
import numpy as np
import pytest

from calib import Camera, Lidar, Rig, load_rig
from calib.camera import FisheyeCamera, PinholeCamera
from edge.lidar import ESTIMATORS, RANGE_DTYPE, BadScan, RangeFinder, estimate_range

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from _range_scene import scene  # noqa: E402

RIG_PATH = pathlib.Path(__file__).resolve().parents[2] / "calib" / "rigs" / "d455x5.yaml"


# ---- random rigs and scans ---------------------------------------------------------------------
def random_pose(rng, yaw):
    from scipy.spatial.transform import Rotation

    # An optical frame looking along base azimuth `yaw`, tilted a little, plus a random offset.
    R_look = Rotation.from_euler("xyz", [-90, 0, np.rad2deg(yaw) - 90], degrees=True).as_matrix()
    R = Rotation.from_rotvec(rng.normal(0, 0.08, 3)).as_matrix() @ R_look
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = rng.normal(0, 0.2, 3)
    return T


def random_rig(rng, n_cams=5, fisheye=False):
    cams = []
    for c in range(n_cams):
        w, h = int(rng.integers(400, 1400)), int(rng.integers(300, 900))
        if fisheye and c % 2:
            f = rng.uniform(0.3, 0.45) * w
            dist = [rng.uniform(-0.05, 0.05), rng.uniform(-0.02, 0.02), rng.uniform(-0.01, 0.01), rng.uniform(-0.005, 0.005)]
            model = FisheyeCamera(w, h, f, f * rng.uniform(0.97, 1.03), w / 2 + rng.uniform(-9, 9), h / 2 + rng.uniform(-9, 9), dist)
        else:
            f = rng.uniform(0.5, 1.2) * w
            dist = [rng.uniform(-0.3, 0.15), rng.uniform(-0.1, 0.1), rng.uniform(-0.004, 0.004),
                    rng.uniform(-0.004, 0.004), rng.uniform(-0.04, 0.04)]
            model = PinholeCamera(w, h, f, f * rng.uniform(0.97, 1.03), w / 2 + rng.uniform(-9, 9), h / 2 + rng.uniform(-9, 9), dist)
        cams.append(Camera(f"cam{c}", model, random_pose(rng, 2 * math.pi * c / n_cams)))
    T_bl = np.eye(4)
    T_bl[:3, 3] = [0.02, -0.01, 0.3]
    lidar = Lidar("lidar", T_bl, beams=64, columns=2048, vfov_deg=(-22.5, 22.5), range_m=120.0, min_range_m=0.3)
    return Rig(cams, lidar)


def random_scan(rng, n=20000, bad=True):
    az = rng.uniform(0, 2 * np.pi, n)
    el = rng.uniform(-0.5, 0.5, n)
    r = rng.uniform(0.5, 25, n)
    P = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], axis=1).astype(np.float32)
    if bad:
        P[rng.choice(n, 50, replace=False)] = np.nan
        P[rng.choice(n, 20, replace=False), rng.integers(0, 3, 20)] = np.inf
        P[rng.choice(n, 30, replace=False)] = 0.0  # no-return zeros
    return P


def random_boxes(rng, model, k=10):
    w, h = model.width, model.height
    x1 = rng.uniform(-0.1 * w, 0.95 * w, k)
    y1 = rng.uniform(-0.1 * h, 0.95 * h, k)
    return np.stack([x1, y1, x1 + rng.uniform(5, 0.5 * w, k), y1 + rng.uniform(5, 0.5 * h, k)], axis=1)


# ---- the float64 reference -----------------------------------------------------------------------
def ref_project(rig, name, P, z_min=0.05, min_range=0.3):
    """Camera-frame points, cv2 pixels and the 'seen' mask of one camera, in float64 numpy."""
    cam = rig.cameras[name]
    m = cam.model
    T = rig.transform(name, rig.lidar.name)
    P64 = P.astype(np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        Pc = P64 @ T[:3, :3].T + T[:3, 3]
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    finite = np.isfinite(P64).all(axis=1)
    with np.errstate(invalid="ignore", over="ignore"):
        front = finite & (Pc[:, 2] > z_min)
    uv = np.full((len(P), 2), np.nan)
    obj = P64[front].reshape(-1, 1, 3)
    if len(obj):
        if m.kind == "pinhole":
            proj, _ = cv2.projectPoints(obj, rvec, T[:3, 3], m.K, m.dist)
        else:
            proj, _ = cv2.fisheye.projectPoints(obj, rvec, T[:3, 3], m.K, m.dist)
        uv[front] = proj.reshape(-1, 2)
    with np.errstate(invalid="ignore", over="ignore"):
        r2n = (Pc[:, 0] ** 2 + Pc[:, 1] ** 2) / Pc[:, 2] ** 2
        r2l = (P * P).sum(axis=1, dtype=np.float32)  # the LiDAR-frame near cull is float32, as documented
        seen = (front & (r2n < m.max_radius**2) & (uv[:, 0] >= -0.5) & (uv[:, 0] < m.width - 0.5)
                & (uv[:, 1] >= -0.5) & (uv[:, 1] < m.height - 0.5) & (r2l >= np.float32(min_range**2)))
    return Pc, uv, seen


def ref_estimate(r, est, pct=20.0, bin_m=0.2, window=3, frac=0.25, min_pts=3):
    n = len(r)
    if n == 0:
        return math.nan, 0, math.nan
    if est in ("mean", "median", "percentile"):
        val = {"mean": r.mean(), "median": np.median(r), "percentile": np.percentile(r, pct)}[est]
        return val, n, r.std()
    b = np.floor((r - r.min()) / bin_m).astype(np.int64)
    nb = b.max() + 1
    hist = np.bincount(b, minlength=nb + window)
    win = np.array([hist[s : s + window].sum() for s in range(nb)])
    start = -1
    if est == "cluster":
        need = max(min_pts, math.ceil(frac * n))
        dense = np.nonzero(win >= need)[0]
        if len(dense):
            start = dense[0]
            while start + 1 < nb and win[start + 1] > win[start]:
                start += 1
    if start < 0:
        start = int(np.argmax(win))
    sel = r[(b >= start) & (b < start + window)]
    return sel.mean(), len(sel), sel.std()


def reference(rig, names, P, boxes, est="cluster", min_range=0.3, **kw):
    out = []
    for name, bx in zip(names, boxes):
        Pc, uv, seen = ref_project(rig, name, P, min_range=min_range)
        rng_ = np.linalg.norm(Pc, axis=1)
        ub, vb = uv[:, 0] + 0.5, uv[:, 1] + 0.5
        rows = []
        for x1, y1, x2, y2 in bx:
            with np.errstate(invalid="ignore"):
                inb = seen & (ub >= x1) & (ub < x2) & (vb >= y1) & (vb < y2)
            val, used, spread = ref_estimate(rng_[inb], est, **kw)
            rows.append((val, used, int(inb.sum()), spread))
        out.append(np.array(rows, dtype=RANGE_DTYPE).reshape(-1))
    return out


def assert_same(got, want):
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert g.dtype == RANGE_DTYPE and g.shape == w.shape
        assert np.array_equal(g["n_in_box"], w["n_in_box"])
        assert np.array_equal(g["n_used"], w["n_used"])
        assert np.allclose(g["range"], w["range"], rtol=1e-9, atol=0, equal_nan=True)
        assert np.allclose(g["spread"], w["spread"], rtol=1e-6, atol=1e-9, equal_nan=True)


# ---- equality with the reference ----------------------------------------------------------------
@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("est", ESTIMATORS)
def test_equals_float64_reference(seed, est):
    rng = np.random.default_rng(seed)
    rig = random_rig(rng, n_cams=int(rng.integers(1, 8)), fisheye=seed % 2 == 1)
    P = random_scan(rng)
    names = list(rig.cameras)
    boxes = [random_boxes(rng, rig.cameras[n].model, k=int(rng.integers(0, 12))) for n in names]
    finder = RangeFinder(rig, estimator=est)
    report = finder.measure(P, boxes)
    assert_same(report.per_camera, reference(rig, names, P, boxes, est))
    for c, n in enumerate(names):
        assert report.n_seen[c] == ref_project(rig, n, P)[2].sum()
    assert report.n_nonfinite == int((~np.isfinite(P).all(axis=1)).sum())
    assert report.n_near == 30


def test_the_example_rig_and_a_full_scan():
    rig = load_rig(RIG_PATH)
    rng = np.random.default_rng(11)
    P = random_scan(rng, n=64 * 2048)
    finder = RangeFinder(rig)
    names = finder.camera_names
    assert names == list(rig.cameras)
    boxes = {n: random_boxes(rng, rig.cameras[n].model) for n in names}
    got = finder(P, boxes)
    assert_same(got, reference(rig, names, P, [boxes[n] for n in names]))
    assert sum(int(r["n_in_box"].sum()) for r in got) > 1000  # the test exercised real memberships


def test_project_matches_reference():
    rng = np.random.default_rng(12)
    rig = random_rig(rng, n_cams=3, fisheye=True)
    P = random_scan(rng, n=5000)
    finder = RangeFinder(rig)
    for (idx, uv, r), name in zip(finder.project(P), finder.camera_names):
        Pc, uv_ref, seen = ref_project(rig, name, P)
        assert np.array_equal(idx, np.nonzero(seen)[0])
        assert np.allclose(uv, uv_ref[seen], atol=1e-6)
        assert np.allclose(r, np.linalg.norm(Pc[seen], axis=1), rtol=1e-12)


def test_folded_projection_is_culled():
    # Strong barrel distortion folds: a point far off-axis lands inside the image per projectPoints.
    model = PinholeCamera(640, 480, 300.0, 300.0, 320.0, 240.0, [-0.45, 0.0, 0.0, 0.0, 0.0])
    rig = Rig([Camera("c", model, np.eye(4))], Lidar("l", np.eye(4), 16, 512, (-15.0, 15.0), 100.0))
    P = np.array([[1.6, 0.05, 1.0], [0.2, 0.1, 5.0]], np.float32)  # LiDAR frame == camera frame here
    uv, _ = cv2.projectPoints(P.astype(np.float64), np.zeros(3), np.zeros(3), model.K, model.dist)
    assert model.in_image(uv.reshape(-1, 2)).all()  # both "in" the image per the raw polynomial
    finder = RangeFinder(rig)
    idx, _, _ = finder.project(P)[0]
    assert idx.tolist() == [1]
    res = finder(P, [np.array([[0, 0, 640, 480.0]])])[0]
    assert res["n_in_box"][0] == 1 and res["range"][0] == pytest.approx(np.linalg.norm(P[1].astype(np.float64)))



# ---- the float32 fast path's decisions at its edges ----------------------------------------------
def _to_lidar(rig, name, Pc):
    """Camera-frame points to LiDAR-frame float32 points (the float32 rounding moves each pixel by
    ~1e-4 px: right inside the float32 bound, where it must hand over to float64)."""
    T = rig.transform(name, rig.lidar.name)
    return ((np.asarray(Pc, np.float64) - T[:3, 3]) @ T[:3, :3]).astype(np.float32)


def _points_at_pixels(rig, name, uv, rng, near=1.0, far=30.0):
    rays = rig.cameras[name].model.unproject(np.asarray(uv, np.float64))
    rays = rays[np.isfinite(rays).all(axis=1)]
    return _to_lidar(rig, name, rays * rng.uniform(near, far, (len(rays), 1)))


def _edge_distance(rig, name, P, boxes):
    """Per point, the distance (px) of its float64 reference pixel to the nearest box edge or image
    border (inf where not in front)."""
    m = rig.cameras[name].model
    _, uv, _ = ref_project(rig, name, P, min_range=0.0)
    ub, vb = uv[:, 0] + 0.5, uv[:, 1] + 0.5
    edges_u = np.concatenate([boxes[:, 0], boxes[:, 2], [0.0, m.width]])
    edges_v = np.concatenate([boxes[:, 1], boxes[:, 3], [0.0, m.height]])
    with np.errstate(invalid="ignore"):
        du = np.abs(ub[:, None] - edges_u[None]).min(axis=1)
        dv = np.abs(vb[:, None] - edges_v[None]).min(axis=1)
    return np.where(np.isfinite(uv).all(axis=1), np.minimum(du, dv), np.inf)


def test_points_on_box_edges_and_image_borders():
    # The D455 rig takes the float32 path; points whose exact pixel lies on (within ~1e-4 px of) a
    # box edge or the image border must get the float64 reference's decision, box by box.
    rig = load_rig(RIG_PATH)
    finder = RangeFinder(rig, min_range_m=0.0)
    assert finder._use_fast.all()  # the path under test
    rng = np.random.default_rng(21)
    names = finder.camera_names
    boxes, scans = [], []
    for n in names:
        m = rig.cameras[n].model
        x1 = np.floor(rng.uniform(0, 0.7 * m.width, 8)) + rng.choice([0.0, 0.25, 0.5], 8)  # integer and fractional edges
        y1 = np.floor(rng.uniform(0, 0.7 * m.height, 8)) + rng.choice([0.0, 0.5], 8)
        b = np.stack([x1, y1, x1 + rng.uniform(20, 300, 8), y1 + rng.uniform(20, 200, 8)], axis=1)
        b[0] = [0, 0, m.width, m.height]  # the whole image: its edges are the image borders
        boxes.append(b)
        t = rng.uniform(0, 1, 3000)
        us = np.concatenate([b[:, 0], b[:, 2]])[rng.integers(0, 16, 3000)]
        vs = np.concatenate([b[:, 1], b[:, 3]])[rng.integers(0, 16, 3000)]
        on_u = np.stack([us, t * m.height], axis=1)  # on vertical edges
        on_v = np.stack([t * m.width, vs], axis=1)  # on horizontal edges
        uv = np.concatenate([on_u, on_v]) - 0.5  # continuous frame -> calib pixels
        uv += rng.choice([0.0, 1e-6, -1e-6, 1e-3, -1e-3], (len(uv), 1))
        scans.append(_points_at_pixels(rig, n, uv, rng))
    P = np.concatenate(scans)
    got = finder.measure(P, boxes)
    for c, n in enumerate(names):
        assert got.n_seen[c] == ref_project(rig, n, P, min_range=0.0)[2].sum()
    assert_same(got.per_camera, reference(rig, names, P, boxes, min_range=0.0))
    # The test did exercise the undecided band: many points within the float32 bound of an edge.
    close = sum(int((_edge_distance(rig, n, P, b) < 1e-2).sum()) for n, b in zip(names, boxes))
    assert close > 5000


def test_points_at_the_near_plane_and_the_fold_radius():
    # z_min and max_radius are decided in float32 with margins; points right at them take float64.
    from scipy.spatial.transform import Rotation

    model = PinholeCamera(640, 480, 300.0, 300.0, 320.0, 240.0, [-0.45, 0.0, 0.001, -0.002, 0.0])
    assert math.isfinite(model.max_radius)  # it folds (as test_folded_projection_is_culled's)
    T = np.eye(4)  # a rotated camera 0.6 m from the LiDAR: several float32 roundings per coordinate
    T[:3, :3] = Rotation.from_rotvec([0.3, -0.5, 0.2]).as_matrix()
    T[:3, 3] = [0.4, -0.3, 0.3]
    rig = Rig([Camera("c", model, T)], Lidar("l", np.eye(4), 16, 512, (-15.0, 15.0), 100.0))
    finder = RangeFinder(rig, z_min=0.05)
    assert finder._use_fast[0]  # the path under test
    rng = np.random.default_rng(22)
    n = 20000
    # Near plane: z within +-1e-3 of z_min (relative), anywhere in view.
    z = 0.05 * (1 + rng.choice([-1, 1], n) * 10.0 ** rng.uniform(-9, -3, n))
    near = np.stack([rng.uniform(-0.8, 0.8, n) * z, rng.uniform(-0.6, 0.6, n) * z, z], axis=1)
    # Fold radius: normalized radius within +-1e-3 of max_radius (relative), all directions.
    phi = rng.uniform(0, 2 * np.pi, n)
    rad = model.max_radius * (1 + rng.choice([-1, 1], n) * 10.0 ** rng.uniform(-9, -3, n))
    d = rng.uniform(0.5, 20, n)
    fold = np.stack([rad * np.cos(phi) * d, rad * np.sin(phi) * d, d], axis=1)
    camera = rig.transform("c", "l")
    P = ((np.concatenate([near, fold]) - camera[:3, 3]) @ camera[:3, :3]).astype(np.float32)
    boxes = [np.array([[0, 0, 640, 480], [100.5, 50.25, 400, 300], [-5, -5, 20.5, 480]], float)]
    got = finder.measure(P, boxes)
    Pc, _, seen = ref_project(rig, "c", P, min_range=0.0)
    assert 0 < seen.sum() < len(P)
    assert got.n_seen[0] == seen.sum()
    assert_same(got.per_camera, reference(rig, ["c"], P, boxes, min_range=0.0))


def test_sector_cull_keeps_every_seen_point():
    # Cameras looking up (their frustum holds the LiDAR's z axis), sideways at a large offset from
    # the LiDAR (parallax), and points near the LiDAR's axis (tested against every camera).
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(23)
    cams = []
    up = np.eye(4)  # optical z along LiDAR +z
    up[:3, 3] = [0.1, 0.0, 0.3]
    cams.append(Camera("up", PinholeCamera(800, 600, 400.0, 400.0, 400.0, 300.0, [-0.05, 0.01, 0, 0, 0]), up))
    side = np.eye(4)  # looking along +y from 1.2 m beside the LiDAR
    side[:3, :3] = Rotation.from_euler("xyz", [-90, 0, 0], degrees=True).as_matrix()
    side[:3, 3] = [1.2, 0.0, 0.0]
    cams.append(Camera("side", PinholeCamera(1280, 720, 500.0, 500.0, 640.0, 360.0, [-0.1, 0.02, 0, 0, 0]), side))
    rig = Rig(cams, Lidar("lidar", np.eye(4), 64, 2048, (-30.0, 60.0), 100.0, min_range_m=0.1))
    finder = RangeFinder(rig)
    def sweep(n, r_lo, r_hi):  # in azimuth order, as a spinning LiDAR delivers them
        az = np.sort(rng.uniform(0, 2 * np.pi, n))
        el = rng.uniform(-0.5, 1.5, n)
        r = rng.uniform(r_lo, r_hi, n)
        return np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], axis=1)

    # Near points in a sweep of their own: the far sweep's blocks are flagged by azimuth alone.
    P = np.concatenate([sweep(20000, 0.1, 3.0), sweep(60000, 2.5, 12.0)]).astype(np.float32)
    names = finder.camera_names
    boxes = [random_boxes(rng, rig.cameras[nm].model, k=6) for nm in names]
    report = finder.measure(P, boxes)
    for c, nm in enumerate(names):
        assert report.n_seen[c] == ref_project(rig, nm, P, min_range=0.1)[2].sum() > 100
    assert_same(report.per_camera, reference(rig, names, P, boxes, min_range=0.1))


def test_segment_buffer_grows():
    # Boxes in an unordered scan: every chunk meets every box, more segments than the first buffer.
    rng = np.random.default_rng(24)
    rig = random_rig(rng, n_cams=5)
    P = random_scan(rng, n=131072, bad=False)
    names = list(rig.cameras)
    boxes = [random_boxes(rng, rig.cameras[n].model, k=40) for n in names]
    finder = RangeFinder(rig, estimator="mean")
    got = finder(P, boxes)
    assert finder._seg.shape[0] > 4096  # grown
    assert_same(got, reference(rig, names, P, boxes, "mean"))
    assert_same(finder(P, boxes), got)

def test_membership_buffer_grows():
    rng = np.random.default_rng(13)
    rig = random_rig(rng, n_cams=2)
    P = random_scan(rng, n=3000, bad=False)
    names = list(rig.cameras)
    boxes = [np.tile([[0, 0, rig.cameras[n].model.width, rig.cameras[n].model.height]], (12, 1)).astype(float) for n in names]
    finder = RangeFinder(rig, estimator="mean")
    got = finder(P, boxes)
    assert got[0]["n_in_box"].sum() + got[1]["n_in_box"].sum() > 2 * len(P)  # more than the first buffer
    assert_same(got, reference(rig, names, P, boxes, "mean"))
    assert_same(finder(P, boxes), got)  # and again, on the grown buffers


def test_concurrent_calls_agree():
    rig = load_rig(RIG_PATH)
    rng = np.random.default_rng(14)
    scans = [random_scan(rng, n=20000) for _ in range(3)]
    finder = RangeFinder(rig)
    boxes = {n: random_boxes(rng, rig.cameras[n].model) for n in finder.camera_names}
    serial = [finder(P, boxes) for P in scans]
    out = {}

    def work(k):
        out[k] = [finder(P, boxes) for P in scans]

    threads = [threading.Thread(target=work, args=(k,)) for k in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for k in range(3):
        for a, b in zip(out[k], serial):
            assert_same(a, b)


# ---- estimators on hand-made cases ---------------------------------------------------------------
def test_estimators_by_hand():
    rng = np.random.default_rng(15)
    obj = 5.0 + rng.normal(0, 0.02, 40)
    wall = 9.0 + rng.normal(0, 0.02, 100)
    dust = np.array([1.2, 2.7])
    r = np.concatenate([wall, dust, obj])
    rng.shuffle(r)
    mean, n, sd = estimate_range(r, "mean")
    assert mean == pytest.approx(r.mean()) and n == len(r) and sd == pytest.approx(r.std())
    assert estimate_range(r, "median")[0] == pytest.approx(np.median(r))
    assert estimate_range(r, "percentile", percentile=10)[0] == pytest.approx(np.percentile(r, 10))
    # The mode is the wall (more points); the nearest dense cluster is the object, dust ignored.
    assert estimate_range(r, "mode")[0] == pytest.approx(wall.mean(), abs=0.02)
    val, used, spread = estimate_range(r, "cluster")
    assert val == pytest.approx(obj.mean(), abs=1e-9) and used == 40 and spread == pytest.approx(obj.std())
    # Too few object points for 25 %: the cluster falls back to the densest window (the wall).
    few = np.concatenate([wall, obj[:10]])
    assert estimate_range(few, "cluster")[0] == pytest.approx(wall.mean(), abs=0.02)
    assert estimate_range(few, "cluster", cluster_frac=0.05)[0] == pytest.approx(obj[:10].mean())
    for est in ESTIMATORS:
        val, used, spread = estimate_range([], est)
        assert math.isnan(val) and used == 0 and math.isnan(spread)
        assert estimate_range([7.0], est)[:2] == (7.0, 1)


def test_estimate_range_matches_reference_on_random_sets():
    rng = np.random.default_rng(16)
    for _ in range(50):
        r = np.concatenate([rng.normal(rng.uniform(1, 20), rng.uniform(0.01, 1), int(rng.integers(1, 200)))
                            for _ in range(int(rng.integers(1, 4)))])
        for est in ESTIMATORS:
            got = estimate_range(r, est)
            want = ref_estimate(r, est)
            assert got[1] == want[1]
            assert got[0] == pytest.approx(want[0], rel=1e-12) and got[2] == pytest.approx(want[2], rel=1e-9, abs=1e-12)


# ---- synthetic ground truth: an object in front of a wall ----------------------------------------
SCENES = [  # distance, gap to the wall, box enlargement, artifact
    (3, 1.0, 1.3, "backpack"), (3, 4.0, 1.6, "helmet"), (6, 0.5, 1.3, "survivor"), (6, 3.0, 1.6, "fire_extinguisher"),
    (10, 2.0, 1.3, "backpack"), (10, 6.0, 1.6, "survivor"), (15, 2.0, 1.3, "survivor"), (4, 2.0, 1.1, "drill"),
]


def _scene_errors(rig, estimators):
    from edge.artifacts import artifact

    rng = np.random.default_rng(17)
    errors = {e: [] for e in estimators}
    for d, gap, enlarge, name in SCENES:
        P, box, truth, obj = scene(rig, rng, distance=d, gap=gap, size=artifact(name).size_m, enlarge=enlarge, dust=3)
        assert obj.sum() >= 5 and math.isfinite(truth)
        for e in estimators:
            r = RangeFinder(rig, cameras=["front"], estimator=e)(P, [box[None]])[0][0]
            assert r["n_in_box"] > obj.sum()  # wall and floor points are in the box too
            errors[e].append(abs(r["range"] - truth))
    return {e: np.array(v) for e, v in errors.items()}


def test_robust_default_beats_the_mean_with_background_in_the_box():
    rig = load_rig(RIG_PATH)
    err = _scene_errors(rig, ["mean", "cluster"])
    print("\nabs error (m) per scene:\n  mean    " + " ".join(f"{v:.3f}" for v in err["mean"])
          + "\n  cluster " + " ".join(f"{v:.3f}" for v in err["cluster"]))
    assert np.median(err["cluster"]) < 0.05
    assert np.median(err["mean"]) > 0.3
    assert (err["cluster"] <= err["mean"] + 0.01).all()


# ---- bad input --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def finder():
    return RangeFinder(load_rig(RIG_PATH))


@pytest.mark.parametrize("points", [None, [[1.0, 2.0, 3.0]], np.zeros((10, 2), np.float32), np.zeros(30, np.float32),
                                    np.zeros((10, 3), np.int32), np.zeros((2, 10, 3), np.float32)])
def test_bad_scans(finder, points):
    with pytest.raises(BadScan):
        finder(points, {})


@pytest.mark.parametrize("boxes", [{"nope": np.zeros((1, 4))}, [np.zeros((1, 4))], {"front": np.zeros((3, 5))},
                                   {"front": np.zeros(4)}])
def test_bad_boxes(finder, boxes):
    with pytest.raises(BadScan):
        finder(np.zeros((10, 3), np.float32), boxes)


def test_empty_and_degenerate(finder):
    empty = finder(np.zeros((0, 3), np.float32), {"front": [[0, 0, 1280, 800]]})
    assert len(empty) == 5 and empty[0].shape == (1,) and math.isnan(empty[0]["range"][0]) and empty[0]["n_used"][0] == 0
    assert all(r.shape == (0,) for r in empty[1:])
    rng = np.random.default_rng(18)
    P = random_scan(rng, n=50000)
    boxes = {"front": [[np.nan, 0, 100, 100], [500, 500, 400, 600], [2000, 0, 2100, 50], [-50, -50, -1, -1], [0, 0, 1280, 800]]}
    res = finder.measure(P, boxes)
    front = res.per_camera[0]
    assert np.isnan(front["range"][:4]).all() and (front["n_in_box"][:4] == 0).all()
    assert front["n_in_box"][4] == res.n_seen[0] > 0
    only_bad = np.full((100, 3), np.nan, np.float32)
    rep = finder.measure(only_bad, {"front": [[0, 0, 1280, 800]]})
    assert rep.n_nonfinite == 100 and math.isnan(rep.per_camera[0]["range"][0])


def test_float64_scans_and_extra_columns(finder):
    rng = np.random.default_rng(19)
    P = random_scan(rng, n=20000)
    boxes = {"front": [[100, 100, 900, 700]]}
    base = finder(P, boxes)
    assert_same(finder(P.astype(np.float64), boxes), base)
    with_intensity = np.concatenate([P, rng.uniform(0, 1, (len(P), 1)).astype(np.float32)], axis=1)
    assert_same(finder(with_intensity, boxes), base)


def test_constructor_rejects():
    rig = load_rig(RIG_PATH)
    with pytest.raises(ValueError):
        RangeFinder(rig, estimator="average")
    with pytest.raises(KeyError):
        RangeFinder(rig, cameras=["front", "top"])
    with pytest.raises(ValueError):
        RangeFinder(Rig(list(rig.cameras.values())))  # no LiDAR
    with pytest.raises(ValueError):
        RangeFinder(rig, bin_m=0)
