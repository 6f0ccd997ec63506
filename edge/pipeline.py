"""The robot-side filters after the detector, for one frame's detections at a time, thread-free.

:meth:`Pipeline.process` takes one camera frame's detections (f1, the detector with its per-class
thresholds t_l) through f2 (colour), the robot's pose at the frame's stamp (odometry), the LiDAR
range of each box (the scan nearest in time, moved to the frame's moment by the robot's motion),
the size score g_size, f3 (the reconciler: an observation per detection, objects in the map) and
offers what f3 accepted to f4 (comms). :meth:`Pipeline.commit` polls f4 and writes its reports
to the outbox. It counts what passed each stage in :class:`StageCounts`; what it cannot use (no
pose, no scan, a bad scan) is counted through ``count``, never raised. A :class:`StageObserver`
(the ground-truth score of a simulated run) is told what entered and left each stage; with none,
nothing but the filters runs. The daemon calls it from its pipeline thread; a test or a mapper on
another computer can call it directly.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np

from edge.metrics import NO_CPU
from edge.observation import make_observation
from edge.size import size_score

__all__ = ["Pipeline", "StageCounts", "StageObserver", "compensate"]


@dataclass
class StageCounts:
    """What passed each stage: frames with detections results, f1 detections, f2 kept, f3
    accepted observations, reports committed by f4."""

    frames: int = 0
    f1: int = 0
    f2: int = 0
    f3: int = 0
    reports: int = 0

    def to_dict(self) -> dict[str, int]:
        return asdict(self)


@dataclass
class WaitStats:
    """Waits for an input of a frame's time: how many, how many ended with it, the longest and
    the total (seconds)."""

    n: int = 0
    came: int = 0
    max_s: float = 0.0
    total_s: float = 0.0

    def add(self, seconds: float, came: bool) -> None:
        self.n += 1
        self.came += int(bool(came))
        self.max_s = max(self.max_s, float(seconds))
        self.total_s += float(seconds)

    def to_dict(self) -> dict:
        return {"n": self.n, "came": self.came, "max_ms": round(1e3 * self.max_s, 1),
                "mean_ms": round(1e3 * self.total_s / self.n, 1) if self.n else None}


class StageObserver(Protocol):
    """Told what each stage saw; returns a tag per f1 detection that later calls get back."""

    def inferred(self, camera: str, frame) -> None: ...

    def f1(self, camera: str, frame, boxes: np.ndarray, classes: np.ndarray) -> list: ...

    def f2(self, tags: list) -> None: ...

    def f3(self, tag) -> None: ...


def compensate(points: np.ndarray, scan_stamp: float, stamp: float, T_wb_frame: np.ndarray, poses, T_base_lidar):
    """The scan's points moved into the LiDAR frame at the camera frame's time (the robot's
    motion between the two stamps, from odometry), so a box gathers the points of what it saw
    even while the robot turns (90 deg/s x 50 ms is 4.5 deg: a metre at 14 m)."""
    if abs(scan_stamp - stamp) < 1e-4 or T_base_lidar is None:
        return points
    T_ws = poses.lookup(scan_stamp)
    if T_ws is None:
        return points
    D = np.linalg.inv(T_wb_frame @ T_base_lidar) @ (T_ws @ T_base_lidar)  # LiDAR at the scan -> LiDAR at the frame
    angle = math.acos(max(-1.0, min(1.0, (np.trace(D[:3, :3]) - 1.0) / 2.0)))
    if angle < math.radians(0.5) and np.linalg.norm(D[:3, 3]) < 0.1:
        return points  # below the box-centre noise: not worth a pass over the scan
    P = np.asarray(points[:, :3], dtype=np.float32)
    return P @ D[:3, :3].T.astype(np.float32) + D[:3, 3].astype(np.float32)


class Pipeline:
    """f2 -> pose -> range -> g_size -> f3 -> f4 (module doc).

    ``filters``: the config's ``filters`` section (``edge.config``); ``cls_map``: detector class ->
    artifact catalogue index; ``thr_cat``: t_l per catalogue class; ``finders``: camera ->
    ``edge.lidar.RangeFinder`` (cameras without one get bearing-only observations); ``f2``, ``f3``,
    ``f4``: the filters; ``count(kind, n=1, detail=None)``: where unusable inputs are counted;
    ``cpu``: ``add(component, seconds)`` per stage (``edge.metrics.CpuMeter``)."""

    def __init__(self, rig, *, filters, cls_map: np.ndarray, thr_cat: np.ndarray, poses, scans, finders: dict,
                 f2, f3, f4, count: Callable[..., None], cpu=NO_CPU, observer: StageObserver | None = None,
                 pose_wait_s: float = 0.0):
        self.rig = rig
        self.pose_wait_s = float(pose_wait_s)
        self.filters = filters
        self.cls_map = cls_map
        self.thr_cat = thr_cat
        self.poses = poses
        self.scans = scans
        self.finders = finders
        self.f2, self.f3, self.f4 = f2, f3, f4
        self.count = count
        self.cpu = cpu
        self.observer = observer
        self.counts = StageCounts()
        # how often (and how long) a detection waited for the pose or the sweep of its time:
        # the odometry's and the LiDAR's lag behind the cameras, as the robot saw it
        self.waits = {"pose": WaitStats(), "scan": WaitStats()}
        self.latest: dict[Any, Any] = {}  # object id -> its latest committed report
        self._unsaved: list = []
        self._T_bl = rig.lidar.T_base_lidar if rig.lidar is not None else None

    def set_classes(self, cls_map: np.ndarray, thr_cat: np.ndarray) -> None:
        """The detector's classes and thresholds (the plan may change the detector before the run)."""
        self.cls_map, self.thr_cat = cls_map, thr_cat

    def process(self, cam: str, wframe, dets) -> None:
        """One frame's detections (``edge.types.Detections``, or None when the detector rejected the
        frame) from the window frame ``wframe`` (its ``image`` is the ``CameraFrame``): all stages,
        :meth:`observe` then :meth:`reconcile`."""
        self.reconcile(self.observe(cam, wframe, dets))

    def observe(self, cam: str, wframe, dets) -> list:
        """f2, pose, range and g_size of one frame's detections: ``[(Observation, tag), ...]`` for
        f3 (the tag is the observer's, None without one). What the detector computer of a split
        robot (``--role detector``) sends to the mapper."""
        cf = wframe.image
        if dets is None:
            self.count("detector_rejected_frame", detail=f"camera {cam} seq {cf.seq}")
            return []
        K = len(dets)
        self.counts.frames += 1
        obs_ = self.observer
        if obs_ is not None:
            obs_.inferred(cam, cf)
        if K == 0:
            return []
        cpu = self.cpu
        t0 = time.thread_time()
        cls_cat = self.cls_map[dets.classes]
        tags = obs_.f1(cam, cf, dets.boxes, cls_cat) if obs_ is not None else None
        self.counts.f1 += K
        image = dets.frame.image
        res2 = self.f2.apply(image, dets.boxes, dets.scores, cls_cat, self.thr_cat)
        keep = np.flatnonzero(res2.keep)
        t1 = time.thread_time()
        cpu.add("f2", t1 - t0)
        self.counts.f2 += len(keep)
        if obs_ is not None:
            obs_.f2([tags[k] for k in keep])
        if len(keep) == 0:
            return []
        T_wb = self.poses.lookup(dets.stamp)
        if T_wb is None and self.pose_wait_s > 0:
            w0 = time.monotonic()
            came = self.poses.wait_for(dets.stamp, self.pose_wait_s)
            self.waits["pose"].add(time.monotonic() - w0, came)
            if came:
                T_wb = self.poses.lookup(dets.stamp)  # the odometry had fallen behind the camera
        if T_wb is None:
            # a frame still in flight when the run stopped: its pose will not come, and that is the
            # stop, not a fault of the odometry (counted apart, so a clean run reads clean)
            key = "no_pose_at_stop" if getattr(self.poses, "closed", False) else "no_pose"
            self.count(key, len(keep), detail=f"no odometry at {dets.stamp:.3f} (camera {cam})")
            return []
        ranges = self._ranges(cam, dets.stamp, dets.boxes[keep], T_wb)
        t2 = time.thread_time()
        cpu.add("range", t2 - t1)
        camera = self.rig.cameras[cam]
        sz = self.filters.size
        min_pts = self.filters.range.min_points
        out = []
        for j, k in enumerate(keep):
            label = int(cls_cat[k])
            r = float(ranges["range"][j]) if ranges is not None else math.nan
            if ranges is not None and int(ranges["n_used"][j]) < min_pts:
                r = math.nan  # one or two points in a box are as likely the background: bearing only
            g_size = size_score(label, dets.boxes[k], r, camera.model, tol=sz.tol, sigma=sz.sigma, no_range=sz.no_range) \
                if sz.enabled else 1.0
            obs = make_observation(
                camera=cam, stamp=dets.stamp, label=label, confidence=float(dets.scores[k]), box=dets.boxes[k],
                camera_model=camera.model, T_base_camera=camera.T_base_camera, T_world_base=T_wb, g_col=float(res2.g_col[k]),
                g_size=g_size, range_m=r,
                range_spread_m=float(ranges["spread"][j]) if math.isfinite(r) else math.nan,
                range_points=int(ranges["n_used"][j]) if math.isfinite(r) else 0,
                image=image, seq=int(cf.seq), sharpness=float(wframe.sharpness), brightness=float(wframe.brightness),
            )
            out.append((obs, tags[k] if tags is not None else None))
        return out

    def reconcile(self, observed) -> None:
        """f3 and the f4 offer of :meth:`observe`'s ``[(Observation, tag), ...]`` (on the mapper
        computer, observations received from the detector's, with their crops, tags None)."""
        cpu, obs_ = self.cpu, self.observer
        for obs, tag in observed:
            t3 = time.thread_time()
            res = self.f3.update(obs)
            t4 = time.thread_time()
            cpu.add("f3", t4 - t3)
            if res.accepted:
                self.counts.f3 += 1
                if obs_ is not None:
                    obs_.f3(tag)
                self.f4.offer(res.object_id, obs, res.distance_m)
                cpu.add("f4", time.thread_time() - t4)

    def _ranges(self, cam: str, stamp: float, boxes: np.ndarray, T_wb: np.ndarray):
        """Per box: range, spread and points used (``edge.lidar.RangeFinder``), or None (no LiDAR
        for this camera, no scan near enough in time, a bad scan: the latter two counted)."""
        finder = self.finders.get(cam)
        if finder is None:
            return None
        rcfg = self.filters.range
        scan = self.scans.nearest(stamp, rcfg.max_scan_age_s)
        if scan is None and rcfg.scan_wait_s > 0 and self.scans.may_still_come(stamp, rcfg.max_scan_age_s):
            w0 = time.monotonic()
            scan = self.scans.nearest(stamp, rcfg.max_scan_age_s, wait_s=rcfg.scan_wait_s)
            self.waits["scan"].add(time.monotonic() - w0, scan is not None)
        if scan is None:
            key = "no_scan_at_stop" if getattr(self.scans, "closed", False) else "no_scan"  # (as no_pose_at_stop)
            self.count(key, detail=f"no LiDAR scan within {rcfg.max_scan_age_s} s of {stamp:.3f}")
            return None
        try:
            pts = compensate(scan.points, scan.stamp, stamp, T_wb, self.poses, self._T_bl)
            rep = finder.measure(pts, {cam: boxes})
        except ValueError as exc:  # BadScan
            self.count("bad_scan", detail=str(exc))
            return None
        if rep.n_nonfinite:
            self.count("nan_points", rep.n_nonfinite, detail=f"{rep.n_nonfinite} non-finite points in scan {scan.seq}")
        return rep.per_camera[0]

    def commit(self, outbox, force: bool = False) -> list:
        """Poll f4 (``force``: everything it holds, at the end of a run) and write its reports to
        ``outbox``; a failed write keeps them for the next call. Returns the reports written."""
        t0 = time.thread_time()
        reports = self._unsaved + self.f4.poll(self.f3.objects, force=force)
        self._unsaved = reports  # until committed: a failed commit is retried at the next poll
        t1 = time.thread_time()
        if reports:
            ok = outbox.put_many(reports)
            self._unsaved = []
            self.counts.reports += sum(1 for x in ok if x)
            for r in reports:
                self.latest[r.object_id] = r
        self.cpu.add("f4", t1 - t0)
        self.cpu.add("outbox", time.thread_time() - t1)
        return reports
