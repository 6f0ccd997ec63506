"""sim geometry: ray casts against hand-computed distances, and the tile binning is conservative."""

import math

import numpy as np
import pytest

from sim import kernels as G
from sim import shapes as S
from sim.world import simple_world
from sim.worldgen import make_world


def _cast(world, o, d, objects=True):
    t, ids = world.cast(np.asarray(o, float)[None], np.asarray(d, float)[None], objects=objects)
    return float(t[0]), int(ids[0])


# ---- the passage -------------------------------------------------------------------------------


@pytest.mark.parametrize("z0", [0.4, 1.5])
def test_drift_walls_floor_roof(z0):
    w = simple_world("tunnel", half_width=2.0, wall_height=3.0)
    o = (10.0, 0.5, z0)
    assert _cast(w, o, (0, 1, 0))[0] == pytest.approx(1.5, abs=1e-9)  # left wall at y = +2
    assert _cast(w, o, (0, -1, 0))[0] == pytest.approx(2.5, abs=1e-9)
    assert _cast(w, o, (0, 0, -1))[0] == pytest.approx(z0, abs=1e-9)
    assert _cast(w, o, (0, 0, 1))[0] == pytest.approx(3.0 - z0, abs=1e-9)
    # oblique: down-left, floor or wall, whichever comes first
    d = np.array([0.3, 0.8, -0.5])
    d /= np.linalg.norm(d)
    expect = min(1.5 / d[1], z0 / -d[2])
    assert _cast(w, o, d)[0] == pytest.approx(expect, abs=1e-9)
    # the end caps at x = 0 and x = 60
    assert _cast(w, o, (1, 0, 0))[0] == pytest.approx(50.0, abs=1e-9)
    assert _cast(w, o, (-1, 0, 0))[0] == pytest.approx(10.0, abs=1e-9)


def test_drift_arch():
    w = simple_world("tunnel", half_width=2.0, wall_height=2.5, arch_rise=1.0)
    assert _cast(w, (5.0, 0.0, 1.0), (0, 0, 1))[0] == pytest.approx(2.5, abs=1e-9)  # apex at 3.5
    # up-left at 45 deg from (5, 0, 2.5): (y/2)^2 + ((z-2.5)/1)^2 = 1 with y = z - 2.5 = t/sqrt2
    t = math.sqrt(2.0) / math.sqrt(1.0 / 4.0 + 1.0)
    assert _cast(w, (5.0, 0.0, 2.5), (0, 1, 1))[0] == pytest.approx(t, abs=1e-9)
    # below the springline the wall is vertical
    assert _cast(w, (5.0, 0.0, 1.0), (0, 1, 0))[0] == pytest.approx(2.0, abs=1e-9)


def test_cave_tube_and_floor():
    w = simple_world("cave", radius=2.5, centre_height=1.2)
    assert _cast(w, (5.0, 0.3, 1.2), (0, 1, 0))[0] == pytest.approx(2.2, abs=1e-9)
    assert _cast(w, (5.0, 0.0, 1.2), (0, 0, 1))[0] == pytest.approx(2.5, abs=1e-9)
    assert _cast(w, (5.0, 0.0, 1.2), (0, 0, -1))[0] == pytest.approx(1.2, abs=1e-9)  # the floor cuts the tube
    d = np.array([0.0, 1.0, 1.0]) / math.sqrt(2)
    assert _cast(w, (5.0, 0.0, 1.2), d)[0] == pytest.approx(2.5, abs=1e-9)


def test_turn_joint_and_cap():
    # a 30 degree left turn at x = 20: a ray along the first axis crosses the joint into the
    # second segment and meets its left wall where the hand geometry says
    a = math.radians(30)
    pts = [(0.0, 0.0), (20.0, 0.0), (20.0 + 30 * math.cos(a), 30 * math.sin(a))]
    w = simple_world("tunnel", pts, half_width=2.0)
    # second segment: left wall is the line through (20,0)+2*l2, direction f2
    f2 = np.array([math.cos(a), math.sin(a)])
    l2 = np.array([-math.sin(a), math.cos(a)])
    o = np.array([5.0, -1.0])
    # ray along +x hits the right wall of segment 2: dot(p - (20,0), l2) = -2
    t = (-2.0 - (o - [20.0, 0.0]) @ l2) / l2[0]
    assert _cast(w, (o[0], o[1], 1.0), (1, 0, 0))[0] == pytest.approx(t, abs=1e-9)
    # down the second axis: the far cap
    p0 = np.array([20.0, 0.0]) + 5 * f2
    assert _cast(w, (p0[0], p0[1], 1.0), (f2[0], f2[1], 0))[0] == pytest.approx(25.0, abs=1e-9)
    assert w.locate((p0[0], p0[1], 0))[0] == pytest.approx(25.0, abs=1e-9)
    assert w.length == pytest.approx(50.0)


def test_rough_walls_stay_near_the_nominal_section():
    w = make_world(3, "tunnel", length_m=60, n_artifacts=0, n_distractors=0, clutter=0)
    a, amp = w.sec[G.SEC_A], w.sec[G.SEC_WAMP]
    assert amp > 0
    rng = np.random.default_rng(0)
    o = np.array([w.point_at(s, 0.0, 1.0) for s in rng.uniform(5, 50, 200)])
    s, f, l = w.frame_at(20.0)
    t, _ = w.cast(o, np.repeat(l[None], len(o), 0), objects=False)
    assert np.all(np.abs(t - a) < 3.5 * amp + 1e-6)  # displacement is amp * N(0,1), clipped at ~3 sigma
    assert t.std() > 0.2 * amp  # and it is really rough


# ---- primitives ----------------------------------------------------------------------------------


def _prim_t(kind, params, o, d, R=None):
    R = np.eye(3) if R is None else R
    o_l = R.T @ np.asarray(o, float)
    d_l = R.T @ np.asarray(d, float)
    t, nx, ny, nz = G.intersect_prim(G.PRIM_TYPES[kind], *(list(params) + [0.0] * (4 - len(params))), *o_l, *d_l)
    return t, R @ np.array([nx, ny, nz])


def test_primitive_distances():
    o = (-5.0, 0.0, 0.0)
    x = (1.0, 0.0, 0.0)
    assert _prim_t("box", (0.3, 0.2, 0.1), o, x)[0] == pytest.approx(4.7)
    assert _prim_t("ellipsoid", (0.5, 0.2, 0.1), o, x)[0] == pytest.approx(4.5)
    assert _prim_t("cylinder", (0.4, 1.0), o, x)[0] == pytest.approx(4.6)
    assert _prim_t("cylinder", (0.4, 1.0), (0, 0, 5.0), (0, 0, -1))[0] == pytest.approx(4.0)  # cap
    assert _prim_t("capsule", (0.4, 1.0), (0, 0, 5.0), (0, 0, -1))[0] == pytest.approx(3.6)  # sphere end
    assert _prim_t("cone", (0.5, 0.1, 1.0), o, x)[0] == pytest.approx(4.7)  # radius 0.3 at z = 0
    assert _prim_t("cone", (0.5, 0.1, 1.0), (0, 0, 5.0), (0, 0, -1))[0] == pytest.approx(4.0)
    assert _prim_t("dome", (0.3, 0.3, 0.2), (0, 0, 5.0), (0, 0, -1))[0] == pytest.approx(4.8)
    assert _prim_t("dome", (0.3, 0.3, 0.2), (0, 0, -5.0), (0, 0, 1))[0] == pytest.approx(5.2)  # inside of the shell
    assert _prim_t("dome", (0.3, 0.3, 0.2), (-5.0, 0, -0.05), x)[0] == math.inf  # below the rim: nothing
    # a rotated box: 45 degrees about z, half extent 0.5 -> the corner at 0.5*sqrt2
    t, n = _prim_t("box", (0.5, 0.5, 0.5), o, x, R=S.rot_z(math.pi / 4))
    assert t == pytest.approx(5.0 - 0.5 * math.sqrt(2))
    # misses and a ray from inside see nothing
    assert _prim_t("box", (0.3, 0.2, 0.1), o, (0, 1, 0))[0] == math.inf
    assert _prim_t("ellipsoid", (1, 1, 1), (0, 0, 0), x)[0] == math.inf


def test_primitive_normals_face_out():
    for kind, params in [("box", (0.3, 0.2, 0.1)), ("ellipsoid", (0.5, 0.2, 0.1)), ("cylinder", (0.4, 1.0)),
                         ("capsule", (0.4, 1.0)), ("cone", (0.5, 0.1, 1.0)), ("dome", (0.3, 0.3, 0.4))]:
        t, n = _prim_t(kind, params, (-5.0, 0.002, 0.004), (1.0, 0.0, 0.0))
        assert t < math.inf, kind
        assert np.linalg.norm(n) == pytest.approx(1.0)
        assert n[0] < -0.9, (kind, n)


def test_cast_hits_objects_before_walls():
    w = simple_world("tunnel", half_width=2.0)
    sh = S.settle([S.prim("box", (0, 0, 0.25), (0.25, 0.25, 0.25), (0.5, 0.5, 0.5))])
    obj = w.add_object(sh, "artifact", "cube", 4, (12.0, 0.0, 0.0), 0.0)
    t, ids = w.cast([[5.0, 0.0, 0.25]], [[1.0, 0.0, 0.0]])
    assert t[0] == pytest.approx(6.75) and ids[0] == obj.id
    t, ids = w.cast([[5.0, 0.0, 0.25]], [[1.0, 0.0, 0.0]], objects=False)
    assert t[0] == pytest.approx(55.0) and ids[0] == -1


# ---- tiles -------------------------------------------------------------------------------------


def test_binning_is_conservative():
    # every ray that meets a sphere lies in a tile whose list holds that sphere
    from calib.camera import PinholeCamera

    cam = PinholeCamera(160, 96, 90.0, 90.0, 79.5, 47.5, [-0.2, 0.05, 0.001, -0.002, 0.0])
    rays = cam.ray_grid().astype(np.float64)
    fine = G.tile_cones(cam.ray_grid(), 8, 8)
    nty, ntx = 12, 20
    coarse = G.coarse_cones(fine, nty, ntx, 4)
    rng = np.random.default_rng(1)
    c = np.stack([rng.uniform(-3, 3, 60), rng.uniform(-2, 2, 60), rng.uniform(-1, 8, 60)], axis=1)
    r = rng.uniform(0.05, 1.0, 60)
    spheres = np.concatenate([c, r[:, None]], axis=1)
    order = np.argsort(np.linalg.norm(c, axis=1)).astype(np.int64)
    start, items = G.bin_spheres(fine, coarse, nty, ntx, 4, spheres, order)
    # brute force in float64: ray-sphere intersection (forward only)
    d = rays.reshape(-1, 3)
    b = d @ c.T  # (P, S)
    disc = b**2 - (np.sum(c**2, axis=1) - r**2)
    hit = (disc >= 0) & ((b + np.sqrt(np.maximum(disc, 0))) > 0)
    v, u = np.divmod(np.arange(len(d)), 160)
    tiles = (v // 8) * ntx + (u // 8)
    listed = np.zeros((nty * ntx, len(c)), bool)
    for ti in range(nty * ntx):
        listed[ti, items[start[ti] : start[ti + 1]]] = True
    assert hit.any()
    assert not np.any(hit & ~listed[tiles])
    # and not everything everywhere: binning prunes
    assert listed.mean() < 0.5
