"""edge.pipeline without threads: one frame's detections through f2 -> pose -> LiDAR range ->
g_size -> f3 -> f4 -> outbox, with the real filters, against a scene whose geometry is known
(an artifact-sized box in front of the rig's front camera, a wall and a floor ray-cast by the
rig's LiDAR: tests/edge/_range_scene.py)."""

from __future__ import annotations

import math
import pathlib
from types import SimpleNamespace

import numpy as np
import pytest

from calib import load_rig
from edge.artifacts import BY_NAME, artifact
from edge.color import ColorFilter, ColorFilterConfig
from edge.comms import CommsConfig, CommsFilter
from edge.config import FiltersSection
from edge.groundtruth import GroundTruthScore
from edge.intake import ScanBuffer
from edge.lidar import RangeFinder
from edge.outbox import Outbox
from edge.pipeline import Pipeline, compensate
from edge.poses import PoseHistory
from edge.reconciler import Reconciler
from edge.sources.base import CameraFrame, GroundTruth, Scan
from edge.types import Detections, Frame

from ._range_scene import scene

RIG_PATH = pathlib.Path(__file__).resolve().parents[2] / "calib" / "rigs" / "d455x5.yaml"
LABEL = "backpack"


class Counter:
    def __init__(self):
        self.counts: dict[str, int] = {}

    def __call__(self, kind, n=1, detail=None):
        self.counts[kind] = self.counts.get(kind, 0) + n


@pytest.fixture(scope="module")
def world():
    rig = load_rig(RIG_PATH)
    rng = np.random.default_rng(3)
    pts, box, truth, _ = scene(rig, rng, distance=6.0, gap=2.0, size=artifact(LABEL).size_m)
    return rig, pts, np.asarray(box, np.float64), float(truth)


def make_pipeline(rig, *, observer=None, poses=True, lidar=True, color=False, pose_wait_s=0.0):
    filters = FiltersSection(color=ColorFilterConfig(enabled=color), comms=CommsConfig(min_observations=1))
    ph = PoseHistory()
    if poses:
        for t in np.arange(-1.0, 2.0, 0.01):
            ph.add(float(t), np.eye(4))
    scans = ScanBuffer(4)
    finders = {"front": RangeFinder(rig, ["front"])} if lidar else {}
    count = Counter()
    names = list(BY_NAME)
    cls_map = np.arange(len(names), dtype=np.int64)
    thr = np.full(len(names), 0.25)
    p = Pipeline(rig, filters=filters, cls_map=cls_map, thr_cat=thr, poses=ph, scans=scans, finders=finders,
                 f2=ColorFilter(filters.color), f3=Reconciler(filters.reconciler), f4=CommsFilter(filters.comms),
                 count=count, observer=observer, pose_wait_s=pose_wait_s)
    return p, scans, count


def frame_and_dets(rig, box, stamp=0.5, score=0.9, meta=None):
    m = rig.cameras["front"].model
    img = np.full((m.height, m.width, 3), 90, np.uint8)
    cf = CameraFrame("front", stamp, 7, img, meta=meta or {})
    wframe = SimpleNamespace(image=cf, sharpness=100.0, brightness=90.0)
    dets = Detections("front", stamp, boxes=np.asarray([box], np.float32), scores=np.array([score], np.float32),
                      classes=np.array([BY_NAME[LABEL].index], np.int32), frame=Frame("front", img, stamp, 7))
    return wframe, dets


def test_a_ranged_detection_becomes_an_object_where_the_scene_put_it(world, tmp_path):
    rig, pts, box, truth = world
    p, scans, count = make_pipeline(rig)
    scans.add(Scan(0.5, 1, pts))
    wframe, dets = frame_and_dets(rig, box)
    p.process("front", wframe, dets)
    assert (p.counts.frames, p.counts.f1, p.counts.f2, p.counts.f3) == (1, 1, 1, 1) and count.counts == {}
    (obj,) = p.f3.objects.values()
    assert obj.label == BY_NAME[LABEL].index and obj.n_range_obs == 1
    # identity pose: world = base; the object's centre is 6 m ahead of the camera along base +x
    cam = rig.cameras["front"]
    dist = float(np.linalg.norm(obj.position - cam.position))
    assert abs(dist - truth) < 0.35, (dist, truth)  # the range estimator's error on this scene (test_lidar_range)
    with Outbox(tmp_path / "outbox.db", jsonl_path=None) as ob:
        reports = p.commit(ob, force=True)
        assert len(reports) == 1 and p.counts.reports == 1 and ob.counts().get("pending") == 1
    assert list(p.latest) == [obj.id]


def test_what_the_pipeline_cannot_use_is_counted_not_raised(world):
    rig, pts, box, _ = world
    # no odometry at the frame's stamp: f2 passes it, nothing reaches f3
    p, scans, count = make_pipeline(rig, poses=False)
    p.process("front", *frame_and_dets(rig, box))
    assert (p.counts.f2, p.counts.f3) == (1, 0) and count.counts == {"no_pose": 1}
    # no scan near the frame (and no LiDAR stream running): a bearing-only observation
    p, scans, count = make_pipeline(rig)
    p.process("front", *frame_and_dets(rig, box))
    assert p.counts.f3 == 1 and count.counts == {"no_scan": 1}
    (obj,) = p.f3.objects.values()
    assert obj.n_range_obs == 0
    # the same for a frame still in flight when the run stopped: counted apart (the stop, not a fault)
    p, scans, count = make_pipeline(rig, poses=False)
    p.poses.close()
    p.process("front", *frame_and_dets(rig, box))
    assert count.counts == {"no_pose_at_stop": 1}
    p, scans, count = make_pipeline(rig)
    scans.close()
    p.process("front", *frame_and_dets(rig, box))
    assert p.counts.f3 == 1 and count.counts == {"no_scan_at_stop": 1}
    # a frame the detector rejected
    wframe, _ = frame_and_dets(rig, box)
    p.process("front", wframe, None)
    assert count.counts["detector_rejected_frame"] == 1 and p.counts.frames == 1
    # a scan with non-finite points: counted, the finite ones still range the box
    bad = pts.copy()
    bad[:10] = np.nan
    p, scans, count = make_pipeline(rig)
    scans.add(Scan(0.5, 2, bad))
    p.process("front", *frame_and_dets(rig, box))
    assert count.counts == {"nan_points": 10} and next(iter(p.f3.objects.values())).n_range_obs == 1


def test_a_camera_without_lidar_gets_bearing_only_observations(world):
    rig, pts, box, _ = world
    p, scans, count = make_pipeline(rig, lidar=False)
    scans.add(Scan(0.5, 1, pts))
    p.process("front", *frame_and_dets(rig, box))
    assert p.counts.f3 == 1 and count.counts == {} and next(iter(p.f3.objects.values())).n_range_obs == 0


def test_the_ground_truth_observer_sees_each_stage(world):
    rig, pts, box, _ = world
    labels = {0: [{"artifact_id": 11, "cls": BY_NAME[LABEL].index, "box": box.tolist()}]}
    gt = GroundTruth([{"id": 11, "cls": BY_NAME[LABEL].index, "name": LABEL, "position": [0.0, 0.0, 0.0]}],
                     seen={"front": [11]}, labels=lambda cam, meta: labels.get(meta.get("key"), []))
    score = GroundTruthScore(gt)
    p, scans, _ = make_pipeline(rig, observer=score)
    scans.add(Scan(0.5, 1, pts))
    p.process("front", *frame_and_dets(rig, box, meta={"key": 0}))  # matches the labelled box
    far = box + np.array([400, 0, 400, 0])  # the same class where nothing is labelled: a false positive
    p.process("front", *frame_and_dets(rig, far, stamp=0.6, meta={"key": 0}))
    assert score.inferred_ids == {11} and score.detected_ids == {11}
    assert score.fp["f1"] == 1 and score.fp["f2"] == 1  # colour filter off: f2 keeps it
    # the far box's observation went to f3 (accepted or gated by the motion gate: it counts only if accepted)
    assert score.fp["f3"] == p.counts.f3 - 1


def test_motion_compensation_moves_the_scan_to_the_frame_moment(world):
    rig, pts, _, _ = world
    ph = PoseHistory()
    for t in np.arange(0.0, 1.0, 0.01):  # turning at 90 deg/s about base z
        a = math.radians(90.0) * t
        T = np.eye(4)
        T[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
        ph.add(float(t), T)
    T_bl = rig.lidar.T_base_lidar
    T_frame = ph.lookup(0.55)
    moved = compensate(pts, 0.5, 0.55, T_frame, ph, T_bl)
    # float64 reference: world point of the scan, then into the LiDAR frame at the frame's time
    P = np.c_[pts[:, :3].astype(np.float64), np.ones(len(pts))]
    world_pts = (ph.lookup(0.5) @ T_bl @ P.T).T
    ref = (np.linalg.inv(T_frame @ T_bl) @ world_pts.T).T[:, :3]
    assert np.abs(moved - ref).max() < 1e-3 * max(1.0, float(np.abs(ref).max()))
    assert compensate(pts, 0.5, 0.5, T_frame, ph, T_bl) is pts  # same moment: untouched


def test_choose_rung_releases_the_detector_it_was_measuring_when_measuring_fails():
    from edge.feasibility import RateConfig
    from edge.rateplan import choose_rung

    class Det:
        def __init__(self, fail):
            self.fail, self.closed = fail, False
            self.width, self.height = 64, 64
            self.graph = SimpleNamespace(accuracy=None, form=None, precision="fp32")
            self.graph_key, self.selection = "g", {}

        def detect(self, frames):
            if self.fail:
                raise RuntimeError("driver gone")
            return [None] * len(frames)

        def close(self):
            self.closed = True

    first, second = Det(False), Det(True)
    # the first rung is far too slow for any budget: choose_rung moves on to the second, which fails
    first.detect = lambda frames: __import__("time").sleep(0.2) or [None] * len(frames)
    frames = [SimpleNamespace(camera=c) for c in ("a", "b", "c", "d", "e")]
    with pytest.raises(RuntimeError, match="driver gone"):
        choose_rung([((64, 64), None), ((32, 32), None)], first, lambda size: second, frames,
                    RateConfig(warmup_runs=0, measure_runs=5), "strict", echo=lambda line: None)
    assert second.closed and not first.closed  # the caller's own detector stays the caller's


def test_a_frame_ahead_of_the_odometry_waits_for_its_pose(world):
    """The odometry thread fell behind: the frame's pose comes 50 ms after the frame reached the
    pipeline. With poses.wait_s the detection is placed; without, it is lost (no_pose)."""
    import threading

    rig, pts, box, _ = world
    for wait, want in ((30.0, {}), (0.0, {"no_pose": 1})):
        p, scans, count = make_pipeline(rig, poses=False, lidar=False, pose_wait_s=wait)
        p.poses.started()
        p.poses.add(0.3, np.eye(4))  # the newest pose is 0.2 s older than the frame (beyond 0.1 s)
        late = threading.Timer(0.05, lambda ph=p.poses: ph.add(0.6, np.eye(4)))
        late.start()
        p.process("front", *frame_and_dets(rig, box, stamp=0.5))
        late.join()
        assert count.counts == want and p.counts.f3 == (1 if not want else 0)
        w = p.waits["pose"].to_dict()
        assert (w["n"], w["came"]) == ((1, 1) if wait else (0, 0))
        if wait:
            assert 0 < w["max_ms"] == w["mean_ms"] < 30e3  # it waited for the pose, not for the cap
