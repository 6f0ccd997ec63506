"""sim worlds, artifact shapes and routes."""

import math

import numpy as np
import pytest

from calib import load_rig
from edge.artifacts import ARTIFACTS, NAMES
from sim import Renderer, RenderSettings, make_route, make_world, simple_world
from sim import shapes as S
from sim.worldgen import place_object

RIG = load_rig("calib/rigs/d455x5.yaml")


@pytest.mark.parametrize("kind", ["tunnel", "cave"])
def test_make_world_is_a_function_of_its_seed(kind):
    a = make_world(11, kind, length_m=80, n_artifacts=7, n_distractors=4)
    b = make_world(11, kind, length_m=80, n_artifacts=7, n_distractors=4)
    c = make_world(12, kind, length_m=80, n_artifacts=7, n_distractors=4)
    for x, y in zip(a.packed(), b.packed()):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a.seg, b.seg)
    np.testing.assert_array_equal(a.sec, b.sec)
    assert a.packed()[2].shape != c.packed()[2].shape or np.any(a.packed()[2] != c.packed()[2])


@pytest.mark.parametrize("kind", ["tunnel", "cave"])
def test_artifacts_lie_inside_the_passage_beside_the_route(kind):
    w = make_world(3, kind, length_m=120, n_artifacts=14, n_distractors=6)
    arts = w.artifacts
    assert len(arts) == 14
    assert {a.name for a in arts} == set(NAMES)  # two shuffled rounds of the seven classes
    assert len(w.distractors) >= 6
    for a in arts:
        assert a.cls == NAMES.index(a.name) and a.role == "artifact"
        s, lat, _ = w.locate(a.position)
        assert 1.0 < s < w.length - 1.0
        # inside: the passage is not hit before the object's centre from the centreline
        p = w.point_at(s, 0.0, a.position[2])
        d = a.position - p
        if np.linalg.norm(d) > 1e-6:
            t, _ = w.cast(p[None], d[None], objects=False)
            assert t[0] >= np.linalg.norm(d)
        assert a.base[2] >= 0.0 and a.placement in ("floor", "wall", "ledge")
    assert {a.placement for a in arts} >= {"floor", "wall"}


@pytest.mark.parametrize("name", NAMES)
def test_artifact_shapes_have_the_catalogue_size(name):
    cat = np.sort(np.array(ARTIFACTS[NAMES.index(name)].size_m))[::-1]
    for seed in range(6):
        ext = np.sort(S.ARTIFACT_BUILDERS[name](np.random.default_rng(seed)).extents)[::-1]
        np.testing.assert_allclose(ext, cat, rtol=0.3, err_msg=f"{name} seed {seed}")


def test_shapes_stand_on_the_floor():
    rng = np.random.default_rng(0)
    for name, build in {**S.ARTIFACT_BUILDERS, **S.DISTRACTOR_BUILDERS}.items():
        sh = build(rng)
        assert sh.lo[2] == pytest.approx(0.0, abs=1e-9), name
        assert sh.extents.min() > 0.005, name


def test_place_object_on_floor_wall_and_ledge():
    w = simple_world("tunnel", half_width=2.0, wall_height=3.0)
    rng = np.random.default_rng(0)
    sh = S.ARTIFACT_BUILDERS["cube"](rng)
    floor = place_object(w, rng, sh, "artifact", "cube", 4, 10.0, "floor", lateral=0.5)
    assert floor.base == pytest.approx([10.0, 0.5, 0.0])
    wall = place_object(w, rng, sh, "artifact", "cube", 4, 20.0, "wall", side=1)
    assert 1.3 < wall.position[1] < 2.0 - 0.15  # against the left wall, not in it
    ledge = place_object(w, rng, sh, "artifact", "cube", 4, 30.0, "ledge", side=-1)
    shelf = w.objects[ledge.id - 1]
    assert shelf.name == "ledge" and ledge.base[2] == pytest.approx(shelf.extents[2])
    assert ledge.position[1] < 0
    # occupied footprints are refused, outside the passage is refused
    assert place_object(w, rng, sh, "artifact", "cube", 4, 10.0, "floor", lateral=0.5) is None
    assert place_object(w, rng, sh, "artifact", "cube", 4, 0.2, "floor") is None


def test_remove_objects_and_copy():
    w = make_world(2, "tunnel", length_m=60, n_artifacts=4)
    n, M = len(w.objects), len(w.packed()[0])
    c = w.copy()
    victim = c.artifacts[0]
    c.remove_objects([victim.id])
    assert len(c.objects) == n - 1 and len(c.packed()[0]) == M - (victim.prim_stop - victim.prim_start)
    assert [o.id for o in c.objects] == list(range(n - 1))
    assert len(w.objects) == n and len(w.packed()[0]) == M  # the original is untouched
    ptype, pobj, pf = c.packed()
    for o in c.objects:
        assert np.all(pobj[o.prim_start : o.prim_stop] == o.id)


def test_bad_world_arguments():
    with pytest.raises(ValueError, match="kind"):
        make_world(0, "mine")
    with pytest.raises(ValueError, match="length_m"):
        make_world(0, "tunnel", length_m=5)
    with pytest.raises(ValueError):
        make_world(0, "tunnel", n_artifacts=-1)


# ---- routes ---------------------------------------------------------------------------------


def test_route_follows_the_centreline_at_speed():
    w = make_world(4, "tunnel", length_m=120)
    r = make_route(w, 0.8, start_m=2.0)
    assert r.duration == pytest.approx((w.length - 4.0) / 0.8, rel=0.01)
    t = r.times(10.0)
    T = r.poses(t)
    R = T[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    speed = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1) * 10.0
    assert np.all(np.abs(speed - 0.8) < 0.005)
    # heading along the direction of travel
    step = np.diff(T[:, :2, 3], axis=0)
    fwd = T[:-1, :2, 0]
    cos = np.sum(step * fwd, axis=1) / np.linalg.norm(step, axis=1)
    assert cos.min() > 0.99
    # stays near the centreline (corners are rounded)
    lat = np.array([w.locate(p)[1] for p in T[::20, :3, 3]])
    assert np.abs(lat).max() < 0.4
    assert np.allclose(r.pose(t[5]), T[5])


def test_odometry_drifts_from_the_truth():
    w = make_world(4, "tunnel", length_m=120)
    r = make_route(w, 1.0)
    t = r.times(5.0)
    truth = r.poses(t)
    odo = r.odometry(t, np.random.default_rng(0))
    err = np.linalg.norm(odo[:, :3, 3] - truth[:, :3, 3], axis=1)
    assert err[0] == 0.0 and err[-1] > err[len(err) // 10] and 0.05 < err[-1] < 10.0
    np.testing.assert_array_equal(odo, r.odometry(t, np.random.default_rng(0)))


def test_route_cameras_see_the_artifacts():
    # driving the route, the front camera labels artifacts at realistic distances
    w = make_world(8, "tunnel", length_m=80, n_artifacts=4, n_distractors=0, clutter=0.3)
    r = make_route(w, 1.0)
    cam = RIG.cameras["front"]
    model = cam.model.scaled(320, 200)
    ren = Renderer(model)
    seen = set()
    for t in np.arange(0.0, r.duration, 4.0):
        out = ren.render(w, r.pose(t) @ cam.T_base_camera, RenderSettings(min_box_px=3), np.random.default_rng(0))
        for lab in out.labels:
            assert 0.5 < lab.distance_m < 60
            seen.add(lab.artifact_id)
    assert len(seen) >= 2


def test_bad_route_arguments():
    w = make_world(4, "tunnel", length_m=60)
    with pytest.raises(ValueError, match="speed"):
        make_route(w, 0.0)
    with pytest.raises(ValueError, match="start_m"):
        make_route(w, 1.0, start_m=50.0, end_m=10.0)
    with pytest.raises(ValueError, match="lateral"):
        make_route(w, 1.0, lateral_m=10.0)
    with pytest.raises(ValueError, match="rate"):
        make_route(w, 1.0).times(0.0)
