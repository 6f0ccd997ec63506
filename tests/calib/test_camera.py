"""Camera models against OpenCV (projectPoints, fisheye.projectPoints, undistortPoints) and round trips."""

import math
import pickle

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib.camera import FisheyeCamera, PinholeCamera, make_camera_model

RNG_SEEDS = range(20)


def random_pinhole(rng, strong=False):
    w, h = int(rng.integers(320, 2000)), int(rng.integers(240, 1500))
    f = rng.uniform(0.5, 1.5) * w
    s = 3.0 if strong else 1.0
    dist = [rng.uniform(-0.3, 0.2) * s, rng.uniform(-0.1, 0.1) * s, rng.uniform(-0.005, 0.005),
            rng.uniform(-0.005, 0.005), rng.uniform(-0.05, 0.05) * s]
    return PinholeCamera(w, h, f, f * rng.uniform(0.95, 1.05), w / 2 + rng.uniform(-20, 20),
                         h / 2 + rng.uniform(-20, 20), dist)


def random_fisheye(rng):
    w, h = int(rng.integers(320, 2000)), int(rng.integers(240, 1500))
    f = rng.uniform(0.25, 0.5) * w
    dist = [rng.uniform(-0.05, 0.05), rng.uniform(-0.02, 0.02), rng.uniform(-0.01, 0.01), rng.uniform(-0.005, 0.005)]
    return FisheyeCamera(w, h, f, f * rng.uniform(0.95, 1.05), w / 2 + rng.uniform(-20, 20),
                         h / 2 + rng.uniform(-20, 20), dist)


def random_extrinsics(rng):
    rvec = rng.normal(size=3)
    rvec *= rng.uniform(0, math.pi) / np.linalg.norm(rvec)
    tvec = rng.normal(size=3)
    R, _ = cv2.Rodrigues(rvec)
    return rvec, tvec, R


def points_in_front(rng, R, t, n=2000, half_angle_deg=60.0):
    """World points whose camera-frame direction is within half_angle of the optical axis."""
    th = np.radians(rng.uniform(0, half_angle_deg, n))
    ph = rng.uniform(0, 2 * np.pi, n)
    d = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], 1)
    P_cam = d * rng.uniform(0.2, 50, n)[:, None]
    return (P_cam - t) @ R  # R^T (P_cam - t)


@pytest.mark.parametrize("seed", RNG_SEEDS)
def test_pinhole_project_equals_cv2_projectPoints(seed):
    rng = np.random.default_rng(seed)
    cam = random_pinhole(rng)
    rvec, tvec, R = random_extrinsics(rng)
    P_world = points_in_front(rng, R, tvec)
    ref, _ = cv2.projectPoints(P_world, rvec, tvec, cam.K, cam.dist)
    ours = cam.project(P_world @ R.T + tvec)
    assert np.abs(ours - ref.reshape(-1, 2)).max() < 1e-3


@pytest.mark.parametrize("seed", RNG_SEEDS)
def test_fisheye_project_equals_cv2_fisheye_projectPoints(seed):
    rng = np.random.default_rng(seed)
    cam = random_fisheye(rng)
    rvec, tvec, R = random_extrinsics(rng)
    P_world = points_in_front(rng, R, tvec, half_angle_deg=85.0)
    ref, _ = cv2.fisheye.projectPoints(P_world.reshape(-1, 1, 3), rvec, tvec, cam.K, cam.dist)
    ours = cam.project(P_world @ R.T + tvec)
    assert np.abs(ours - ref.reshape(-1, 2)).max() < 1e-3


def test_project_hand_computed():
    cam = PinholeCamera(640, 480, 500.0, 400.0, 320.0, 240.0, [0.1, 0.0, 0.0, 0.0, 0.0])
    # x = 0.2, y = -0.1 -> r^2 = 0.05, radial = 1.005 -> u = 500*0.201 + 320, v = 400*(-0.1005) + 240
    uv = cam.project([[0.4, -0.2, 2.0]])
    assert np.allclose(uv, [[320 + 100.5, 240 - 40.2]], atol=1e-12)
    fe = FisheyeCamera(640, 480, 300.0, 300.0, 320.0, 240.0, [0, 0, 0, 0])
    # equidistant without distortion: radius = f * theta; a ray at 45 deg -> 300 * pi/4 px
    uv = fe.project([[1.0, 0.0, 1.0]])
    assert np.allclose(uv, [[320 + 300 * math.pi / 4, 240]], atol=1e-12)


@pytest.mark.parametrize("cam", [PinholeCamera(640, 480, 500, 500, 320, 240, [-0.2, 0.05, 0, 0, 0]),
                                 FisheyeCamera(640, 480, 200, 200, 320, 240, [0.01, 0, 0, 0])])
def test_behind_camera_and_non_finite_give_nan(cam):
    P = np.array([[0.1, 0.1, -1.0], [0.0, 0.0, 0.0], [np.nan, 0, 1], [0.0, 0.0, np.inf], [0.1, 0.1, 1.0]])
    uv = cam.project(P)
    assert np.isnan(uv[:4]).all() and np.isfinite(uv[4]).all()
    assert cam.in_front(P).tolist() == [False, False, False, False, True]
    _, vis = cam.visible(P)
    assert vis.tolist() == [False, False, False, False, True]


def test_project_keeps_leading_shape_and_accepts_float32():
    cam = PinholeCamera(640, 480, 500, 500, 320, 240, [0.1, 0.01, 0.001, 0.002, 0.0])
    P = np.random.default_rng(0).uniform(0.1, 1, (4, 5, 3)).astype(np.float32)
    uv = cam.project(P)
    assert uv.shape == (4, 5, 2) and uv.dtype == np.float64
    assert np.allclose(uv.reshape(-1, 2), cam.project(P.reshape(-1, 3).astype(np.float64)))
    with pytest.raises(ValueError):
        cam.project(np.zeros((3, 2)))


@pytest.mark.parametrize("seed", range(8))
def test_unproject_matches_cv2_undistortPoints_iterated_to_convergence(seed):
    rng = np.random.default_rng(100 + seed)
    cam = random_pinhole(rng, strong=True)
    uv = np.stack([rng.uniform(-0.5, cam.width - 0.5, 3000), rng.uniform(-0.5, cam.height - 0.5, 3000)], 1)
    rays = cam.unproject(uv)
    good = np.isfinite(rays[:, 0])
    ref = cv2.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.dist,
                              criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 500, 1e-12)).reshape(-1, 2)
    # Compare where OpenCV's fixed-point iteration itself converged (its re-projection is exact).
    ref_back = cam.project(np.column_stack([ref, np.ones(len(ref))]))
    ref_ok = np.hypot(*(ref_back - uv).T) < 1e-6
    both = good & ref_ok
    assert both.sum() > 200
    # we find a ray wherever OpenCV's iteration does, inside the model's monotonic disc
    inside = np.hypot(ref[:, 0], ref[:, 1]) < cam.max_radius
    assert not np.any(ref_ok & inside & ~good)
    ours = rays[both, :2] / rays[both, 2:]
    assert np.abs(ours - ref[both]).max() < 1e-9
    # And every accepted ray re-projects onto its pixel.
    back = cam.project(rays[good])
    assert np.abs(back - uv[good]).max() < 1e-6


def test_unproject_beats_opencv_default_iterations_with_strong_distortion():
    cam = PinholeCamera(1280, 800, 600, 600, 640, 400, [-0.25, 0.05, 0.0, 0.0, 0.0])
    uv = np.array([[5.0, 5.0], [1270.0, 790.0], [3.0, 400.0]])
    default = cv2.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.dist).reshape(-1, 2)
    err_default = np.hypot(*(cam.project(np.column_stack([default, np.ones(3)])) - uv).T)
    rays = cam.unproject(uv)
    err_ours = np.hypot(*(cam.project(rays) - uv).T)
    assert err_default.max() > 1.0  # the 5-iteration default is pixels off in the corners
    assert err_ours.max() < 1e-6


def test_fisheye_unproject_matches_cv2_fisheye_undistortPoints():
    rng = np.random.default_rng(7)
    cam = random_fisheye(rng)
    uv = np.stack([rng.uniform(0, cam.width - 1, 2000), rng.uniform(0, cam.height - 1, 2000)], 1)
    rays = cam.unproject(uv)
    good = np.isfinite(rays[:, 0])
    assert good.mean() > 0.5
    ref = cv2.fisheye.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.dist,
                                      criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-14)).reshape(-1, 2)
    ours = rays[good, :2] / rays[good, 2:]
    assert np.abs(ours - ref[good]).max() < 1e-6


pinhole_params = st.tuples(
    st.floats(-0.4, 0.2), st.floats(-0.1, 0.1), st.floats(-0.01, 0.01), st.floats(-0.01, 0.01), st.floats(-0.05, 0.05),
    st.floats(300, 1500), st.floats(0.9, 1.1),
)


@settings(max_examples=60, deadline=None)
@given(p=pinhole_params, seed=st.integers(0, 2**31))
def test_pinhole_round_trips(p, seed):
    k1, k2, p1, p2, k3, f, aspect = p
    cam = PinholeCamera(1280, 800, f, f * aspect, 639.5, 399.5, [k1, k2, p1, p2, k3])
    rng = np.random.default_rng(seed)
    uv = np.stack([rng.uniform(-0.5, 1279.5, 500), rng.uniform(-0.5, 799.5, 500)], 1)
    rays = cam.unproject(uv)
    good = np.isfinite(rays[:, 0])
    assert np.all(rays[good, 2] > 0)
    assert np.allclose(np.linalg.norm(rays[good], axis=1), 1.0, atol=1e-12)
    assert np.abs(cam.project(rays[good]) - uv[good]).max(initial=0) < 1e-6
    # ray -> pixel -> ray, for rays that are really seen
    P = rng.normal(size=(500, 3))
    P[:, 2] = np.abs(P[:, 2]) + 0.3
    uv2, vis = cam.visible(P)
    back = cam.unproject(uv2[vis])
    d = P[vis] / np.linalg.norm(P[vis], axis=1, keepdims=True)
    assert np.abs(back - d).max(initial=0) < 1e-8


@settings(max_examples=60, deadline=None)
@given(k=st.tuples(st.floats(-0.05, 0.05), st.floats(-0.02, 0.02), st.floats(-0.01, 0.01), st.floats(-0.005, 0.005)),
       f=st.floats(200, 600), seed=st.integers(0, 2**31))
def test_fisheye_round_trips(k, f, seed):
    cam = FisheyeCamera(1280, 800, f, f, 639.5, 399.5, list(k))
    rng = np.random.default_rng(seed)
    P = rng.normal(size=(500, 3))
    P[:, 2] = np.abs(P[:, 2]) + 0.05
    uv, vis = cam.visible(P)
    back = cam.unproject(uv[vis])
    d = P[vis] / np.linalg.norm(P[vis], axis=1, keepdims=True)
    assert np.abs(back - d).max(initial=0) < 1e-8
    uv = np.stack([rng.uniform(-0.5, 1279.5, 500), rng.uniform(-0.5, 799.5, 500)], 1)
    rays = cam.unproject(uv)
    good = np.isfinite(rays[:, 0])
    assert np.all(rays[good, 2] > 0)
    assert np.abs(cam.project(rays[good]) - uv[good]).max(initial=0) < 1e-6


def test_fold_culled_by_visible_and_never_returned_by_unproject():
    # Strong barrel distortion: r (1 + k1 r^2) peaks at r = 1/sqrt(3 |k1|) = 1.0 and then folds back.
    cam = PinholeCamera(1280, 800, 400, 400, 640, 400, [-1 / 3, 0, 0, 0, 0])
    assert cam.max_radius == pytest.approx(1.0, abs=1e-9)
    far = np.array([[1.6, 0.0, 1.0]])  # r = 1.6: beyond the fold, projects back inside the image
    uv = cam.project(far)
    assert cam.in_image(uv)[0]
    assert not cam.visible(far)[1][0]
    # pixels beyond the fold's image radius (400 * 2/3 = 267 px) have no ray
    rays = cam.unproject([[640 + 300, 400], [640 + 200, 400]])
    assert np.isnan(rays[0]).all() and np.isfinite(rays[1]).all()


def test_ray_grid_pixel_centres_cached_read_only():
    cam = PinholeCamera(64, 48, 50, 52, 31.7, 23.2, [-0.1, 0.02, 0.001, -0.001, 0.0])
    g = cam.ray_grid()
    assert g.shape == (48, 64, 3) and g.dtype == np.float32
    assert cam.ray_grid() is g
    assert not g.flags.writeable
    assert np.allclose(np.linalg.norm(g, axis=2), 1, atol=1e-6)
    # row i, column j is the ray of pixel u = j, v = i
    assert np.allclose(g[10, 20], cam.unproject([[20.0, 10.0]])[0], atol=1e-7)
    assert np.abs(cam.project(g.reshape(-1, 3).astype(np.float64)).reshape(48, 64, 2)
                  - np.stack(np.meshgrid(np.arange(64), np.arange(48)), 2)).max() < 1e-3
    # a new instance has its own grid (no module-level cache)
    other = PinholeCamera(64, 48, 50, 52, 31.7, 23.2, [0, 0, 0, 0, 0])
    assert not np.allclose(other.ray_grid(), g)


def test_params_array_layout():
    cam = PinholeCamera(640, 480, 500, 501, 320, 240, [1, 2, 3, 4, 5])
    kid, p = cam.params_array()
    assert kid == 0 and p.dtype == np.float64 and p.tolist() == [500, 501, 320, 240, 1, 2, 3, 4, 5]
    fe = FisheyeCamera(640, 480, 300, 301, 320, 240, [1, 2, 3, 4])
    kid, p = fe.params_array()
    assert kid == 1 and p.tolist() == [300, 301, 320, 240, 1, 2, 3, 4, 0]


@pytest.mark.parametrize("kind", ["pinhole", "fisheye"])
def test_scaled_matches_resized_pixels(kind):
    dist = [-0.1, 0.02, 0.001, 0.002, 0.0] if kind == "pinhole" else [0.01, -0.002, 0.0, 0.0]
    cam = make_camera_model(kind, 1280, 800, (640, 641, 639.2, 401.3), dist)
    half = cam.scaled(640, 400)
    P = np.random.default_rng(1).uniform([-1, -1, 1], [1, 1, 3], (100, 3))
    uv, uv2 = cam.project(P), half.project(P)
    # A resize by s maps pixel u (centre convention) to s * (u + 0.5) - 0.5
    assert np.allclose(uv2, 0.5 * (uv + 0.5) - 0.5, atol=1e-9)
    assert half.width == 640 and half.height == 400 and np.array_equal(half.dist, cam.dist)


def test_fov_of_an_ideal_pinhole():
    cam = PinholeCamera(1280, 800, 640, 640, 639.5, 399.5, [0, 0, 0, 0, 0])
    hf, vf, df = cam.fov_deg()
    assert hf == pytest.approx(90.0, abs=1e-9)
    assert vf == pytest.approx(2 * math.degrees(math.atan(400 / 640)), abs=1e-9)
    assert df == pytest.approx(2 * math.degrees(math.atan(math.hypot(640, 400) / 640)), abs=1e-9)


@pytest.mark.parametrize("args, msg", [
    ((0, 480, 500, 500, 320, 240), "image size"),
    ((640, 480, -5, 500, 320, 240), "focal"),
    ((640, 480, 500, 500, 700, 240), "principal point"),
    ((640, 480, 500, 500, 320, float("nan")), "finite"),
])
def test_constructor_rejects_bad_values(args, msg):
    with pytest.raises(ValueError, match=msg):
        PinholeCamera(*args)
    with pytest.raises(ValueError, match="coefficients"):
        PinholeCamera(640, 480, 500, 500, 320, 240, [0.1, 0.2])
    with pytest.raises(ValueError, match="unknown camera model"):
        make_camera_model("omni", 640, 480, (500, 500, 320, 240), [])


def test_models_are_immutable_equal_and_picklable():
    cam = PinholeCamera(640, 480, 500, 500, 320, 240, [0.1, 0, 0, 0, 0])
    with pytest.raises(ValueError):
        cam.K[0, 0] = 1.0
    with pytest.raises(ValueError):
        cam.dist[0] = 1.0
    again = pickle.loads(pickle.dumps(cam))
    assert again == cam and hash(again) == hash(cam)
    assert cam != PinholeCamera(640, 480, 500, 500, 320, 240, [0.2, 0, 0, 0, 0])
