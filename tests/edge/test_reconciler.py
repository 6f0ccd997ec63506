"""edge.reconciler (f3): motion gate, candidate filtering, matching, GTSAM localization.

Observations are generated from known object positions and a known trajectory through calib's
pinhole model (projection, pixel noise, LiDAR-like range noise); the reconciler must recover the
positions and keep exactly one object per physical object.
"""

import math

import numpy as np
import pytest
from pydantic import ValidationError

from calib.camera import PinholeCamera
from calib.rig import R_BASE_OPTICAL_FORWARD
from edge.artifacts import BY_NAME
from edge.observation import Observation, make_observation
from edge.poses import make_transform
from edge.reconciler import CONF_BINS, Reconciler, ReconcilerConfig

CAM = PinholeCamera(1280, 800, 640.0, 640.0, 639.5, 399.5)
BACKPACK, DRILL, HELMET, CUBE = (BY_NAME[n].index for n in ("backpack", "drill", "helmet", "cube"))


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def T_base_cam(yaw_deg):
    R = rot_z(math.radians(yaw_deg))
    return make_transform(R @ R_BASE_OPTICAL_FORWARD, R @ np.array([0.2, 0, 0]) + np.array([0, 0, 0.5]))


CAMS = {"front": T_base_cam(0), "left": T_base_cam(90), "rear": T_base_cam(180), "right": T_base_cam(-90)}


def pose_at(t, speed=1.0, yaw_deg=0.0):
    return make_transform(rot_z(math.radians(yaw_deg)), [speed * t, 0.0, 0.0])


def observe(p_world, label, T_wb, cam, stamp, rng=None, px_sigma=1.0, range_sigma=0.05, with_range=True,
            conf=0.8, max_dist=22.0):
    """The observation camera ``cam`` would make of an object at ``p_world`` (None if not seen)."""
    T_wc = T_wb @ CAMS[cam]
    P = np.linalg.inv(T_wc) @ np.r_[p_world, 1.0]
    d = float(np.linalg.norm(P[:3]))
    if P[2] <= 0.3 or d > max_dist:
        return None
    uv = CAM.project(P[None, :3])[0]
    if rng is not None:
        uv = uv + rng.normal(0, px_sigma, 2)
    if not CAM.in_image(uv[None])[0]:
        return None
    half = 640 * 0.3 / d / 2
    c = uv + 0.5  # boxes are continuous pixel coordinates, calib puts pixel centres at integers
    box = (c[0] - half, c[1] - half, c[0] + half, c[1] + half)
    r = d + (rng.normal(0, range_sigma) if rng is not None else 0.0) if with_range else float("nan")
    return make_observation(camera=cam, stamp=stamp, label=label, confidence=conf, box=box, camera_model=CAM,
                            T_base_camera=CAMS[cam], T_world_base=T_wb, range_m=r, range_points=10 if with_range else 0)


def drive(rec, objects, t_end, rng, with_range=True, rate_hz=5.0, cams=("front", "left", "right"), speed=1.0):
    """Round-robin cameras (staggered stamps, like the scheduler) along the x axis."""
    n = int(t_end * rate_hz)
    dt = 1.0 / rate_hz
    results = []
    for i in range(n):
        for k, cam in enumerate(cams):
            t = i * dt + k * dt / len(cams)
            T_wb = pose_at(t, speed)
            for p, label in objects:
                o = observe(np.asarray(p, float), label, T_wb, cam, t, rng, with_range=with_range)
                if o is not None:
                    results.append((label, tuple(p), rec.update(o)))
    return results


def match_truth(rec, objects):
    """For each true object: the reconciled objects of its label nearest to it (one per truth)."""
    out = []
    for p, label in objects:
        cands = rec.objects_of(label)
        d = [float(np.linalg.norm(o.position - np.asarray(p))) for o in cands]
        out.append((cands, d))
    return out


CFG = ReconcilerConfig(id_prefix="test")


def test_objects_with_lidar_range_are_localized_once_each():
    rng = np.random.default_rng(1)
    objects = [((10.0, 2.5, 0.2), BACKPACK), ((14.0, -3.0, 0.1), DRILL), ((20.0, 1.5, 0.0), CUBE)]
    rec = Reconciler(CFG)
    res = drive(rec, objects, 30.0, rng)
    assert sum(r.accepted for _, _, r in res) > 60
    assert rec.stats["gated"] > 0
    for (p, label), (cands, d) in zip(objects, match_truth(rec, objects)):
        assert len(cands) == 1, (label, [c.position for c in cands])
        assert d[0] < 0.15, (label, d[0])
        ob = cands[0]
        assert ob.n_obs >= 10 and ob.n_range_obs == ob.n_obs
        # the covariance is a real, small, symmetric positive definite 3x3
        w = np.linalg.eigvalsh(ob.covariance)
        assert np.all(w > 0) and math.sqrt(w[-1]) < 0.3
        assert len(ob.graph) <= CFG.max_graph_obs


def test_bearing_only_objects_are_triangulated_from_the_motion():
    rng = np.random.default_rng(2)
    objects = [((10.0, 2.5, 0.2), BACKPACK), ((14.0, -3.0, 0.1), DRILL)]
    rec = Reconciler(CFG)
    drive(rec, objects, 30.0, rng, with_range=False)
    for (p, label), (cands, d) in zip(objects, match_truth(rec, objects)):
        assert len(cands) == 1, (label, [c.position for c in cands])
        assert d[0] < 0.5, (label, d[0])
        assert cands[0].n_range_obs == 0


def test_two_pose_bearing_triangulation_without_noise():
    p = np.array([8.0, 3.0, 0.5])
    rec = Reconciler(ReconcilerConfig(id_prefix="t", default_range_m=3.0, pose_sigma_trans_m=0.001, pose_sigma_rot_rad=1e-4))
    o1 = observe(p, BACKPACK, pose_at(0.0), "front", 0.0, with_range=False)
    o2 = observe(p, BACKPACK, pose_at(2.0), "front", 2.0, with_range=False)
    r1 = rec.update(o1)
    assert r1.created
    ob = rec.objects[r1.object_id]
    cov1 = ob.covariance.copy()
    # one bearing: the weak prior fixes the range at the guess (no size guess: the box is not
    # the backpack's size), the position lies on the ray
    ray = o1.ray_world
    v = ob.position - o1.origin_world
    assert np.linalg.norm(np.cross(v, ray)) < 1e-6
    r2 = rec.update(o2)
    assert r2.accepted and not r2.created and r2.object_id == r1.object_id
    assert np.linalg.norm(ob.position - p) < 0.02
    # the second bearing makes the range observable: the largest sigma falls from the prior's 10 m
    # to about d * sigma_bearing / parallax (two bearings of sigma 0.015 rad, 6 deg apart, ~8 m):
    # 8.5 * 0.015 * sqrt(2) / 0.105 ~ 1.7 m
    s_max = math.sqrt(np.linalg.eigvalsh(ob.covariance)[-1])
    assert math.sqrt(np.linalg.eigvalsh(cov1)[-1]) == pytest.approx(10.0, rel=1e-3)
    assert 0.8 < s_max < 2.5


def test_single_ranged_observation_places_the_object_on_the_ray_at_the_range():
    p = np.array([6.0, -1.0, 0.3])
    rec = Reconciler(CFG)
    o = observe(p, DRILL, pose_at(0.0), "front", 0.0)
    r = rec.update(o)
    ob = rec.objects[r.object_id]
    assert np.linalg.norm(ob.position - p) < 1e-3
    assert r.distance_m == pytest.approx(o.range_m, abs=1e-3)


def test_motion_gate_d_min_alpha_min_and_reference_is_the_last_accepted():
    p = np.array([10.0, 0.0, 0.5])
    rec = Reconciler(ReconcilerConfig(id_prefix="t", d_min_m=0.5, alpha_min_deg=10.0))
    assert rec.update(observe(p, BACKPACK, pose_at(0.0), "front", 0.0)).accepted  # first: always
    assert rec.update(observe(p, BACKPACK, pose_at(0.0), "front", 0.1)).reason == "gated"  # stationary
    assert rec.update(observe(p, BACKPACK, pose_at(0.3), "front", 0.2)).reason == "gated"  # 0.3 m
    # 0.6 m from the last ACCEPTED pose (x=0), though only 0.3 m from the last dropped one
    assert rec.update(observe(p, BACKPACK, pose_at(0.6), "front", 0.3)).accepted
    assert rec.update(observe(p, BACKPACK, pose_at(1.05), "front", 0.4)).reason == "gated"  # 0.45 m
    # turning in place by alpha_min passes, just below it does not
    assert rec.update(observe(p, BACKPACK, pose_at(0.6, yaw_deg=9.0), "front", 0.5)).reason == "gated"
    assert rec.update(observe(p, BACKPACK, pose_at(0.6, yaw_deg=10.5), "front", 0.6)).accepted
    # another label has its own reference
    assert rec.update(observe(p + [0, 1, 0], DRILL, pose_at(0.6, yaw_deg=10.5), "front", 0.7)).accepted
    assert rec.stats["gated"] == 4
    assert len(rec.objects_of(BACKPACK)) == 1


def test_same_frame_detections_share_the_gate_and_label_camera_scope():
    a, b = np.array([10.0, 2.0, 0.5]), np.array([10.0, -2.0, 0.5])
    rec = Reconciler(CFG)
    T = pose_at(0.0)
    assert rec.update(observe(a, HELMET, T, "front", 1.0)).accepted
    assert rec.update(observe(b, HELMET, T, "front", 1.0)).accepted  # same frame
    assert len(rec.objects_of(HELMET)) == 2
    # per label (paper): a simultaneous detection in another camera is gated ...
    side = np.array([0.2, 5.0, 0.5])
    assert rec.update(observe(side, HELMET, T, "left", 1.01)).reason == "gated"
    # ... per (label, camera) it is not
    rec2 = Reconciler(ReconcilerConfig(id_prefix="t", gate_scope="label_camera"))
    assert rec2.update(observe(a, HELMET, T, "front", 1.0)).accepted
    assert rec2.update(observe(side, HELMET, T, "left", 1.01)).accepted
    assert rec2.update(observe(side, HELMET, T, "left", 1.21)).reason == "gated"


def test_many_noisy_views_of_one_object_make_one_candidate():
    rng = np.random.default_rng(3)
    objects = [((12.0, 1.0, 0.3), BACKPACK)]
    rec = Reconciler(CFG)
    # mixed: ranged observations with 10 % gross range outliers (background points in the box)
    n = 0
    for i in range(150):
        for k, cam in enumerate(("front", "left")):
            t = i * 0.2 + k * 0.1
            o = observe(np.array(objects[0][0]), BACKPACK, pose_at(t), cam, t, rng, px_sigma=2.0,
                        with_range=rng.random() < 0.7)
            if o is None:
                continue
            if o.has_range and rng.random() < 0.1:
                o = Observation(**{**o.__dict__, "range_m": o.range_m + rng.uniform(1.0, 2.5)})
            n += rec.update(o).accepted
    assert n > 20
    assert len(rec.objects) == 1
    ob = next(iter(rec.objects.values()))
    assert np.linalg.norm(ob.position - np.array(objects[0][0])) < 0.3
    assert ob.n_obs == n


def test_two_nearby_objects_of_different_labels_stay_separate():
    rng = np.random.default_rng(4)
    objects = [((15.0, 1.0, 0.0), BACKPACK), ((15.3, 1.1, 0.0), HELMET)]
    rec = Reconciler(CFG)
    drive(rec, objects, 25.0, rng)
    assert len(rec.objects_of(BACKPACK)) == 1 and len(rec.objects_of(HELMET)) == 1
    for (p, label), (cands, d) in zip(objects, match_truth(rec, objects)):
        assert d[0] < 0.15


def test_two_objects_of_one_label_a_few_metres_apart_stay_separate():
    rng = np.random.default_rng(5)
    objects = [((12.0, 2.0, 0.2), CUBE), ((12.5, -2.0, 0.2), CUBE), ((18.0, 2.5, 0.2), CUBE)]
    rec = Reconciler(CFG)
    drive(rec, objects, 28.0, rng)
    cubes = rec.objects_of(CUBE)
    assert len(cubes) == 3, [c.position for c in cubes]
    for p, _ in objects:
        assert min(np.linalg.norm(c.position - np.asarray(p)) for c in cubes) < 0.15


def test_bearing_compatibility_rejects_an_object_behind_the_camera():
    front_obj, rear_obj = np.array([6.0, 0.0, 0.5]), np.array([-6.0, 0.0, 0.5])
    rec = Reconciler(CFG)
    r1 = rec.update(observe(front_obj, DRILL, pose_at(0.0), "front", 0.0))
    # 1 m later the rear camera sees a drill: the ray points away from the candidate ahead
    r2 = rec.update(observe(rear_obj, DRILL, pose_at(1.0), "rear", 1.0, with_range=False))
    assert r1.created
    assert r2.accepted and r2.created
    assert len(rec.objects_of(DRILL)) == 2


def test_d_max_filters_far_candidates_and_far_ranged_detections():
    rec = Reconciler(ReconcilerConfig(id_prefix="t", d_max_m=10.0, alpha_min_deg=0.0, d_min_m=0.0))
    p = np.array([8.0, 0.5, 0.5])
    assert rec.update(observe(p, BACKPACK, pose_at(0.0), "front", 0.0)).created
    # the robot drove away: 8 m -> 12 m; the candidate is beyond d_max, a new view makes a new object
    far = observe(p, BACKPACK, make_transform(rot_z(math.pi), [20.0, 0, 0]), "front", 1.0, with_range=False)
    r = rec.update(far)
    assert r.created
    # a ranged detection beyond d_max is dropped before matching
    o = observe(np.array([15.0, 0, 0.5]), BACKPACK, pose_at(0.0), "front", 2.0)
    assert rec.update(o).reason == "too_far"
    assert rec.stats["too_far"] == 1 and len(rec.objects) == 2


def test_range_gate_separates_objects_along_one_ray():
    rec = Reconciler(ReconcilerConfig(id_prefix="t", d_min_m=0.0, alpha_min_deg=0.0))
    near, far = np.array([5.0, 0.0, 0.5]), np.array([15.0, 0.0, 0.5])
    assert rec.update(observe(near, CUBE, pose_at(0.0), "front", 0.0)).created
    assert rec.update(observe(far, CUBE, pose_at(0.0), "front", 0.2)).created
    assert len(rec.objects_of(CUBE)) == 2
    assert rec.update(observe(near, CUBE, pose_at(0.0), "front", 0.4)).reason == "matched"


def test_graph_size_is_bounded_but_statistics_cover_every_observation():
    rng = np.random.default_rng(6)
    cfg = ReconcilerConfig(id_prefix="t", max_graph_obs=8, d_min_m=0.1)
    rec = Reconciler(cfg)
    p = np.array([30.0, 3.0, 0.5])
    confs = []
    for i in range(60):
        o = observe(p, BACKPACK, pose_at(i * 0.25), "front", i * 0.25, rng, conf=float(rng.uniform(0.2, 0.95)))
        if o is not None and rec.update(o).accepted:
            confs.append(o.confidence)
    (ob,) = rec.objects.values()
    assert len(ob.graph) == 8
    assert ob.n_obs == len(confs) > 20
    assert ob.mean_confidence == pytest.approx(np.mean(confs))
    assert abs(ob.median_confidence - np.median(confs)) <= 1.0 / CONF_BINS
    assert np.linalg.norm(ob.position - p) < 0.2


def test_median_confidence_histogram_even_and_odd():
    rec = Reconciler(ReconcilerConfig(id_prefix="t", d_min_m=0.0, alpha_min_deg=0.0))
    p = np.array([6.0, 0.0, 0.5])
    confs = [0.31, 0.9, 0.5, 0.72]
    for i, c in enumerate(confs):
        rec.update(observe(p, BACKPACK, pose_at(0.0), "front", float(i), conf=c))
    (ob,) = rec.objects.values()
    assert ob.median_confidence == pytest.approx(np.median(confs), abs=1e-3)
    rec.update(observe(p, BACKPACK, pose_at(0.0), "front", 9.0, conf=0.1))
    assert ob.median_confidence == pytest.approx(0.5, abs=1e-3)


def test_invalid_observations_are_counted():
    rec = Reconciler(CFG)
    o = observe(np.array([6.0, 0, 0.5]), BACKPACK, pose_at(0.0), "front", 0.0)
    bad = Observation(**{**o.__dict__, "ray_world": np.array([np.nan, 0, 0])})
    assert rec.update(Observation(**{**o.__dict__, "label": 7})).reason == "invalid"
    assert rec.update(bad).reason == "invalid"
    T = o.T_world_base.copy()
    T[0, 0] = np.inf
    assert rec.update(Observation(**{**o.__dict__, "T_world_base": T})).reason == "invalid"
    assert rec.stats["invalid"] == 3 and not rec.objects


def test_object_ids_are_unique_per_run_and_config_is_validated():
    a, b = Reconciler(), Reconciler()
    assert a.id_prefix != b.id_prefix
    with pytest.raises(ValidationError):
        ReconcilerConfig(id_prefix="../x")
    with pytest.raises(ValidationError):
        ReconcilerConfig(d_max_m=0)
    with pytest.raises(ValidationError):
        ReconcilerConfig(gate_scope="camera")


def test_max_objects_retires_the_least_recently_updated():
    rec = Reconciler(ReconcilerConfig(id_prefix="t", max_objects=2, d_min_m=0.0, alpha_min_deg=0.0))
    for i, y in enumerate((-3.0, 0.0, 3.0)):
        rec.update(observe(np.array([8.0, y, 0.5]), CUBE, pose_at(0.0), "front", float(i)))
    assert len(rec.objects) == 2 and rec.stats["retired"] == 1
    assert all(o.first_stamp > 0 for o in rec.objects.values())


def test_the_worker_process_solver_gives_the_inline_results():
    """The daemon solves f3's factor graphs in a worker process (gtsam holds the GIL while it
    optimizes); the same observations give the same objects, bit for bit, either way."""
    from edge.reconciler import ProcessSolver, Reconciler, ReconcilerConfig

    rng = np.random.default_rng(5)
    objects = [((6.0, 2.0, 0.3), BACKPACK), ((9.0, -3.0, 0.2), DRILL), ((12.0, 1.5, 0.5), HELMET)]
    stream = []
    for i in range(40):  # every fourth observation without a range: bearing-only factors too
        t = 0.2 * i
        for p, label in objects:
            o = observe(np.asarray(p), label, pose_at(t), "front", t, rng, with_range=i % 4 != 0)
            if o is not None:
                stream.append(o)
    inline = Reconciler(ReconcilerConfig(id_prefix="t"))
    solver = ProcessSolver()
    try:
        worker = Reconciler(ReconcilerConfig(id_prefix="t"), solver=solver)
        for o in stream:
            a, b = inline.update(o), worker.update(o)
            assert (a.accepted, a.reason, a.object_id) == (b.accepted, b.reason, b.object_id)
        assert inline.objects.keys() == worker.objects.keys() and len(inline.objects) >= 2
        for k, ob in inline.objects.items():
            np.testing.assert_array_equal(ob.position, worker.objects[k].position)
            np.testing.assert_array_equal(ob.covariance, worker.objects[k].covariance)
        assert solver.calls > 0 and solver.fallbacks == 0 and solver.alive
        # a worker that dies: the calls go on inline, counted
        solver._proc.kill()
        solver._proc.join(5)
        more = Reconciler(ReconcilerConfig(id_prefix="u"), solver=solver)
        for o in stream[:5]:
            more.update(o)
        assert solver.fallbacks >= 1 and not solver.alive and len(more.objects) >= 1
    finally:
        solver.close()
