"""sim.simulate_scan: ranges to known walls and objects against hand geometry; noise, limits, format."""

from types import SimpleNamespace

import numpy as np
import pytest

from calib import load_rig
from sim import lidar_rays, make_route, make_world, simple_world, simulate_scan
from sim import shapes as S

RIG = load_rig("calib/rigs/d455x5.yaml")


def _lidar(beams=16, columns=360, vfov=(-15.0, 15.0), range_m=100.0, min_range=0.1):
    return SimpleNamespace(beams=beams, columns=columns, vfov_deg=vfov, range_m=range_m, min_range_m=min_range)


def _pose(x, y, z, yaw=0.0):
    T = np.eye(4)
    T[:3, :3] = S.rot_z(yaw)
    T[:3, 3] = (x, y, z)
    return T


def _box_ranges(rays, o, a, hw, x0, x1):
    """Exact distances from o along unit rays (world = LiDAR axes) to the box |y| <= a,
    0 <= z <= hw, x0 <= x <= x1 (from the inside)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.full(rays.shape[:-1], np.inf)
        for axis, lo, hi in ((0, x0, x1), (1, -a, a), (2, 0.0, hw)):
            d = rays[..., axis]
            tt = np.where(d > 0, (hi - o[axis]) / d, np.where(d < 0, (lo - o[axis]) / d, np.inf))
            t = np.minimum(t, tt)
    return t


def test_ranges_to_a_known_drift():
    w = simple_world("tunnel", half_width=2.0, wall_height=3.0)
    lid = _lidar()
    o = np.array([20.0, 0.4, 1.1])
    pts, ring, col = simulate_scan(w, _pose(*o), lid, noise_m=0.0, with_index=True, noise_seed=1)
    rays = lidar_rays(16, 360, -15.0, 15.0).astype(np.float64)
    expect = _box_ranges(rays, o, 2.0, 3.0, 0.0, 60.0)
    got = np.linalg.norm(pts, axis=1)
    assert len(pts) == 16 * 360  # every ray returns inside a closed drift
    np.testing.assert_allclose(got, expect[ring, col], rtol=1e-5, atol=1e-4)
    # the horizontal ray to the left wall, by hand: 2.0 - 0.4 at column 90 (azimuth +90 deg)
    lid1 = _lidar(beams=3, vfov=(-10.0, 10.0))
    p1, r1, c1 = simulate_scan(w, _pose(*o), lid1, noise_m=0.0, with_index=True, noise_seed=1)
    k = np.nonzero((r1 == 1) & (c1 == 90))[0][0]
    np.testing.assert_allclose(p1[k], [0.0, 1.6, 0.0], atol=1e-4)


def test_points_are_in_the_lidar_frame():
    w = simple_world("tunnel", half_width=2.0, wall_height=3.0)
    yaw = np.radians(90.0)  # the LiDAR's +x looks along the world's +y
    o = np.array([20.0, 0.0, 1.0])
    pts, ring, col = simulate_scan(w, _pose(*o, yaw), _lidar(), noise_m=0.0, with_index=True, noise_seed=1)
    k = np.nonzero((ring == 7) | (ring == 8))[0]
    front = k[col[k] == 0]  # azimuth 0: the LiDAR's +x = world +y: the left wall at 2 m
    assert np.all(np.abs(pts[front, 1]) < 1e-4)
    np.testing.assert_allclose(np.hypot(pts[front, 0], pts[front, 1]), 2.0, atol=1e-4)
    # directions equal the rays
    rays = lidar_rays(16, 360, -15.0, 15.0)
    u = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    np.testing.assert_allclose(u, rays[ring, col], atol=1e-5)


def test_range_to_a_known_object():
    w = simple_world("tunnel", half_width=2.0, wall_height=3.0)
    sh = S.settle([S.prim("box", (0, 0, 0.5), (0.3, 0.4, 0.5), (0.5, 0.5, 0.5))])
    w.add_object(sh, "artifact", "cube", 4, (26.0, 0.0, 0.0), 0.0)
    o = (20.0, 0.0, 0.5)
    lid = _lidar(beams=3, vfov=(-10.0, 10.0))
    pts, ring, col = simulate_scan(w, _pose(*o), lid, noise_m=0.0, with_index=True, noise_seed=1)
    k = np.nonzero((ring == 1) & (col == 0))[0][0]
    np.testing.assert_allclose(pts[k], [5.7, 0.0, 0.0], atol=1e-5)  # front face at x = 26 - 0.3
    # a ray 2 degrees to the left still hits the face at x = 5.7: range 5.7 / cos(2 deg)
    k2 = np.nonzero((ring == 1) & (col == 2))[0][0]
    assert np.linalg.norm(pts[k2]) == pytest.approx(5.7 / np.cos(np.radians(2.0)), abs=1e-5)


def test_cave_ranges():
    w = simple_world("cave", radius=2.5, centre_height=1.2)
    lid = _lidar(beams=3, vfov=(-10.0, 10.0), columns=8)
    pts, ring, col = simulate_scan(w, _pose(20.0, 0.5, 1.2), lid, noise_m=0.0, with_index=True, noise_seed=1)
    for c, expect in ((2, 2.0), (6, 3.0)):  # azimuth 90 / 270 deg: the tube wall at y = +-2.5
        k = np.nonzero((ring == 1) & (col == c))[0][0]
        assert np.linalg.norm(pts[k]) == pytest.approx(expect, abs=1e-6)


def test_noise_dropout_and_range_limits():
    w = simple_world("tunnel", half_width=2.0, wall_height=3.0)
    lid = _lidar(columns=720)
    T = _pose(20.0, 0.0, 1.0)
    clean, r0, c0 = simulate_scan(w, T, lid, noise_m=0.0, with_index=True, noise_seed=3)
    noisy, r1, c1 = simulate_scan(w, T, lid, noise_m=0.03, with_index=True, noise_seed=3)
    assert len(clean) == len(noisy)
    err = np.linalg.norm(noisy, axis=1) - np.linalg.norm(clean, axis=1)
    assert err.std() == pytest.approx(0.03, rel=0.1) and abs(err.mean()) < 0.003
    kept = simulate_scan(w, T, lid, noise_m=0.0, dropout=0.3, noise_seed=3)
    assert len(kept) / len(clean) == pytest.approx(0.7, abs=0.03)
    near = simulate_scan(w, T, lid, noise_m=0.0, max_range=5.0, noise_seed=3)
    assert 0 < len(near) < len(clean) and np.linalg.norm(near, axis=1).max() <= 5.0
    far = simulate_scan(w, T, lid, noise_m=0.0, min_range=2.0, noise_seed=3)
    assert np.linalg.norm(far, axis=1).min() >= 2.0
    assert len(simulate_scan(w, T, lid, dropout=1.0, noise_seed=3)) == 0


def test_rig_lidar_on_a_route_is_deterministic():
    w = make_world(5, "cave", length_m=60, n_artifacts=3)
    route = make_route(w, 1.0)
    T = route.pose(10.0) @ RIG.lidar.T_base_lidar
    a = simulate_scan(w, T, RIG.lidar, np.random.default_rng(7))
    b = simulate_scan(w, T, RIG.lidar, np.random.default_rng(7))
    assert a.dtype == np.float32 and a.shape[1] == 3 and len(a) > 0.9 * 64 * 2048
    np.testing.assert_array_equal(a, b)
    r = np.linalg.norm(a, axis=1)
    assert r.min() >= RIG.lidar.min_range_m and r.max() <= RIG.lidar.range_m


@pytest.mark.parametrize("kw", [dict(noise_m=-1.0), dict(dropout=1.5), dict(min_range=5.0, max_range=4.0)])
def test_bad_arguments(kw):
    w = simple_world()
    with pytest.raises(ValueError):
        simulate_scan(w, _pose(5, 0, 1), _lidar(), **kw)


def test_bad_pose():
    w = simple_world()
    T = _pose(5, 0, 1)
    T[0, 0] = 2.0
    with pytest.raises(ValueError, match="orthonormal"):
        simulate_scan(w, T, _lidar())
    with pytest.raises(ValueError, match="4x4"):
        simulate_scan(w, np.eye(3), _lidar())
