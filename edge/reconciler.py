"""f3, the robot reconciler: gate, match and localize observations into object candidates (GTSAM).

For each :class:`~edge.observation.Observation` (a detection that passed f1 and f2), in order:

1. **Motion gate** (the paper: "removed if the robot has not moved at least d_min meters or
   rotated alpha_min degrees since the last observation of another object l"). Our reading: per
   label l, the reference is the robot pose of the last *accepted* observation of label l (of any
   object of that class; a dropped one does not move the reference, otherwise a slowly moving robot
   would never pass). The observation passes when the base moved ``>= d_min_m`` or its
   orientation changed by ``>= alpha_min_deg`` (geodesic angle of the relative rotation) since
   that pose, or when no observation of l was accepted yet. Observations from the *same frame*
   (same camera and stamp) as that reference share its decision, so two objects of one class in
   one image are both kept. ``gate_scope: label_camera`` keeps one reference per (label, camera)
   instead (an extension; see docs/pipeline.md for when it helps).
2. **Too far**: an observation whose LiDAR range exceeds ``d_max_m`` is dropped (detection
   performance drops beyond d_max, and its candidate would be filtered by rule 3 anyway, so
   it could only create duplicates).
3. **Candidates**: objects of the same label whose estimate is within ``d_max_m`` of the camera
   and *bearing-compatible*: the angle between the observation's ray and the direction from the
   camera to the object is at most ``bearing_tol_deg + atan(n_sigma * sigma / d)`` (capped at
   ``bearing_max_deg``), where ``sigma`` is the square root of the largest eigenvalue of the
   object's 3x3 position covariance and ``d`` its distance: an uncertain object accepts wider
   bearings. With a LiDAR range, the object's distance along the ray must also agree with it
   within ``range_gate_m + n_sigma * sigma`` (an extension; ``range_gate_m: null`` disables it).
4. **Match**: the compatible candidate with the smallest cost
   ``d / d_max_m + w_bearing * angle / bound`` (close to the robot, close to the ray) is updated;
   with none, a new object is created.
5. **Localization** (per object, one small factor graph): for each kept observation i a Pose3
   variable for the *camera* pose ``T_world_camera_i`` with a ``PriorFactorPose3`` at the odometry
   pose composed with the extrinsics (sigmas ``pose_sigma_rot_rad``, ``pose_sigma_trans_m``), and a
   ``BearingRangeFactor3D`` to the object's Point3 where a LiDAR range exists (bearing sigma
   ``bearing_sigma_rad``, range sigma ``max(range_sigma_m, range_sigma_frac * r)``) or a
   ``BearingFactor3D`` where not; Huber-robust by default. An object without any range
   observation also gets a weak ``PriorFactorPoint3`` (``point_prior_sigma_m``) at its first guess,
   so that a single bearing is well posed. Initial guess of a new object: the camera centre plus
   the ray times the LiDAR range, else the size-based range guess, else ``default_range_m``.
   ``LevenbergMarquardtOptimizer``, then ``Marginals`` for the 3x3 covariance (:func:`solve`, a
   pure function of plain arrays: the daemon runs it in a worker process, :class:`ProcessSolver`,
   because gtsam's Python binding holds the GIL for the whole optimization, up to tens of ms,
   during which the inference thread cannot hand over a result).
   The graph stays small: at most ``max_graph_obs`` observations per object; beyond that the
   one with the largest expected error (``d * bearing_sigma`` plus the range sigma, or plus ``d``
   when it has no range) is dropped, never the newest. The object's statistics for f4 (count,
   sums of c, g_col, g_size, g_D, a 1000-bin confidence histogram for the median) cover every
   observation ever matched.

No threads, no I/O in the class itself: a plain object driven by the daemon; its solver may be a
worker process (``solver=ProcessSolver()``), results identical to the inline one.
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import os
import secrets
import threading
import time
from dataclasses import dataclass, field
from typing import Literal

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from edge.artifacts import ARTIFACTS, artifact
from edge.observation import Observation
from edge.poses import relative_motion

__all__ = ["ReconcilerConfig", "Reconciler", "ObjectCandidate", "ReconcileResult", "CONF_BINS", "solve", "ProcessSolver"]

log = logging.getLogger(__name__)

CONF_BINS = 1000  # confidence histogram resolution: the median is exact to 1/(2*CONF_BINS)


class ReconcilerConfig(BaseModel):
    """f3 parameters (the paper's d_min, alpha_min, d_max and the GTSAM noise models)."""

    model_config = ConfigDict(extra="forbid")
    d_min_m: float = Field(0.5, ge=0, description="d_min: minimum base travel since the last accepted observation of the label")
    alpha_min_deg: float = Field(10.0, ge=0, description="alpha_min: minimum base rotation since then, degrees")
    gate_scope: Literal["label", "label_camera"] = Field("label", description="one motion-gate reference per label (paper) or per (label, camera)")
    d_max_m: float = Field(25.0, gt=0, description="d_max: candidates (and ranged detections) further from the camera are not considered")
    bearing_tol_deg: float = Field(8.0, gt=0, description="bearing compatibility bound for a certain object, degrees")
    bearing_sigma_widen: float = Field(3.0, ge=0, description="n_sigma: the bound widens by atan(n_sigma * sigma / d)")
    bearing_max_deg: float = Field(30.0, gt=0, description="cap on the widened bearing bound, degrees")
    range_gate_m: float | None = Field(3.0, gt=0, description="LiDAR range vs candidate distance along the ray; null: off")
    w_bearing: float = Field(1.0, ge=0, description="cost = d / d_max + w_bearing * angle / bound")
    max_graph_obs: int = Field(24, ge=2, description="observations kept in an object's factor graph")
    max_objects: int = Field(10000, ge=1, description="objects kept; beyond, the least recently updated is retired")
    pose_sigma_rot_rad: float = Field(0.01, gt=0, description="odometry pose prior, rotation sigma (rad)")
    pose_sigma_trans_m: float = Field(0.05, gt=0, description="odometry pose prior, translation sigma (m)")
    bearing_sigma_rad: float = Field(0.015, gt=0, description="bearing measurement sigma (rad), box-centre noise")
    range_sigma_m: float = Field(0.15, gt=0, description="LiDAR range sigma floor (m)")
    range_sigma_frac: float = Field(0.02, ge=0, description="LiDAR range sigma as a fraction of the range")
    robust: Literal["none", "huber"] = Field("huber", description="robust loss on bearing/range factors")
    huber_k: float = Field(1.345, gt=0, description="Huber threshold in sigmas")
    point_prior_sigma_m: float = Field(10.0, gt=0, description="weak prior on objects without any range observation")
    default_range_m: float = Field(5.0, gt=0, description="initial range guess without LiDAR or size guess")
    max_lm_iterations: int = Field(30, ge=1, description="Levenberg-Marquardt iteration limit")
    id_prefix: str | None = Field(
        None,
        pattern=r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,39}$",
        description="object ids are '<id_prefix>-<label>-<n>'; must differ between runs (null: the start time + 4 random hex digits)",
    )


@dataclass
class _GraphObs:
    T_wc: np.ndarray  # (4, 4) T_world_camera
    bearing: np.ndarray  # (3,) unit ray in the camera frame
    range_m: float  # NaN: bearing only
    stamp: float
    err: float = 0.0  # expected position error (eviction order), refreshed at each update


@dataclass
class ObjectCandidate:
    """One reconciled object (a candidate for matching, and the subject of one f4 report)."""

    id: str
    label: int
    position: np.ndarray  # (3,) world frame
    covariance: np.ndarray  # (3,3)
    first_stamp: float
    last_stamp: float
    n_obs: int = 0
    n_range_obs: int = 0
    revision: int = 0  # bumped on every update: f4 emits a new report version when it changed
    sum_c: float = 0.0
    sum_gcol: float = 0.0
    sum_gsize: float = 0.0
    sum_gD: float = 0.0
    max_c: float = 0.0
    conf_hist: np.ndarray = field(default_factory=lambda: np.zeros(CONF_BINS, np.int32))
    graph: list[_GraphObs] = field(default_factory=list)
    prior_center: np.ndarray | None = None
    sigma_m: float = float("inf")  # sqrt of the largest covariance eigenvalue

    @property
    def label_name(self) -> str:
        return artifact(self.label).name

    @property
    def mean_gD(self) -> float:
        return self.sum_gD / self.n_obs if self.n_obs else 0.0

    @property
    def mean_confidence(self) -> float:
        return self.sum_c / self.n_obs if self.n_obs else 0.0

    @property
    def median_confidence(self) -> float:
        """Median of all matched confidences, from the histogram (bin centres, 1e-3 resolution)."""
        if not self.n_obs:
            return 0.0
        cum = np.cumsum(self.conf_hist)
        half = self.n_obs / 2.0
        i = int(np.searchsorted(cum, half))  # first bin with cum >= n/2
        lo = (i + 0.5) / CONF_BINS
        if self.n_obs % 2 == 0 and cum[i] == half:  # even count split between two bins: average
            j = int(np.searchsorted(cum, half + 1))
            return (lo + (j + 0.5) / CONF_BINS) / 2.0
        return lo


@dataclass(frozen=True)
class ReconcileResult:
    accepted: bool
    reason: str  # "created" | "matched" | "gated" | "too_far" | "invalid"
    object_id: str | None = None
    created: bool = False
    distance_m: float = float("nan")  # camera to the (updated) object estimate
    angle_deg: float = float("nan")  # between the ray and the direction to the matched candidate


def _unit(v):
    n = float(np.linalg.norm(v))
    return v / n if n > 0 else v


class Reconciler:
    """f3 (see the module docstring). ``update(obs)`` per observation; ``objects`` holds the map."""

    def __init__(self, config: ReconcilerConfig | None = None, solver=None):
        self.config = cfg = config or ReconcilerConfig()
        self.solver = solver if solver is not None else solve  # problem dict -> (position, covariance) | None
        # Object ids must never repeat across daemon restarts (the outbox keys reports by id).
        self.id_prefix = cfg.id_prefix or time.strftime("%Y%m%dT%H%M%S", time.gmtime()) + "-" + secrets.token_hex(2)
        self.objects: dict[str, ObjectCandidate] = {}
        self._by_label: dict[int, list[str]] = {}
        self._last_accepted: dict = {}  # gate key -> (stamp, camera, T_world_base)
        self._next: dict[int, int] = {}
        self.stats = {k: 0 for k in ("received", "invalid", "gated", "too_far", "matched", "created", "retired", "optimize_failed")}

    def _range_sigma(self, r: float) -> float:
        return max(self.config.range_sigma_m, self.config.range_sigma_frac * r)

    # ----------------------------------------------------------------------------- public
    def update(self, obs: Observation) -> ReconcileResult:
        cfg = self.config
        self.stats["received"] += 1
        ray = np.asarray(obs.ray_world, dtype=np.float64)
        T_wb = np.asarray(obs.T_world_base, dtype=np.float64)
        if not (
            np.all(np.isfinite(ray))
            and abs(np.linalg.norm(ray) - 1) < 1e-3
            and np.all(np.isfinite(T_wb))
            and np.all(np.isfinite(obs.T_base_camera))
            and math.isfinite(obs.confidence)
            and 0 <= int(obs.label) < len(ARTIFACTS)
        ):
            self.stats["invalid"] += 1
            return ReconcileResult(False, "invalid")

        # 1. motion gate
        key = obs.label if cfg.gate_scope == "label" else (obs.label, obs.camera)
        last = self._last_accepted.get(key)
        if last is not None and not (last[0] == obs.stamp and last[1] == obs.camera):
            dist, ang = relative_motion(last[2], T_wb)
            if dist < cfg.d_min_m and math.degrees(ang) < cfg.alpha_min_deg:
                self.stats["gated"] += 1
                return ReconcileResult(False, "gated")

        # 2. too far
        if obs.has_range and obs.range_m > cfg.d_max_m:
            self.stats["too_far"] += 1
            return ReconcileResult(False, "too_far")

        T_wc = T_wb @ np.asarray(obs.T_base_camera, dtype=np.float64)
        origin = T_wc[:3, 3]
        # 3.-4. candidates and match
        best, best_cost, best_angle = None, math.inf, float("nan")
        for oid in self._by_label.get(int(obs.label), ()):
            ob = self.objects[oid]
            v = ob.position - origin
            d = float(np.linalg.norm(v))
            if d > cfg.d_max_m or d <= 1e-6:
                continue
            cosang = float(np.dot(v, ray)) / d
            angle = math.degrees(math.acos(max(-1.0, min(1.0, cosang))))
            sigma = ob.sigma_m if math.isfinite(ob.sigma_m) else cfg.point_prior_sigma_m
            bound = min(cfg.bearing_max_deg, cfg.bearing_tol_deg + math.degrees(math.atan2(cfg.bearing_sigma_widen * sigma, d)))
            if angle > bound:
                continue
            if cfg.range_gate_m is not None and obs.has_range:
                along = float(np.dot(v, ray))
                if abs(obs.range_m - along) > cfg.range_gate_m + cfg.bearing_sigma_widen * sigma:
                    continue
            cost = d / cfg.d_max_m + cfg.w_bearing * angle / bound
            if cost < best_cost:
                best, best_cost, best_angle = ob, cost, angle

        self._last_accepted[key] = (obs.stamp, obs.camera, T_wb)
        gobs = _GraphObs(
            T_wc=T_wc,
            bearing=_unit(np.asarray(obs.ray_camera, dtype=np.float64)),
            range_m=float(obs.range_m) if obs.has_range else float("nan"),
            stamp=float(obs.stamp),
        )
        if best is None:
            ob = self._create(obs, origin, ray, gobs)
            created = True
            self.stats["created"] += 1
        else:
            ob = best
            ob.graph.append(gobs)
            self._accumulate(ob, obs)
            self._evict(ob)
            self._optimize(ob)
            created = False
            self.stats["matched"] += 1
        return ReconcileResult(
            True,
            "created" if created else "matched",
            object_id=ob.id,
            created=created,
            distance_m=float(np.linalg.norm(ob.position - origin)),
            angle_deg=best_angle,
        )

    def objects_of(self, label: int) -> list[ObjectCandidate]:
        return [self.objects[i] for i in self._by_label.get(int(label), ())]

    # ---------------------------------------------------------------------------- internals
    def _create(self, obs: Observation, origin, ray, gobs) -> ObjectCandidate:
        cfg = self.config
        if obs.has_range:
            r0 = float(obs.range_m)
        elif math.isfinite(obs.size_range_m) and 0.2 <= obs.size_range_m <= cfg.d_max_m:
            r0 = float(obs.size_range_m)
        else:
            r0 = cfg.default_range_m
        lab = int(obs.label)
        n = self._next.get(lab, 0)
        self._next[lab] = n + 1
        oid = f"{self.id_prefix}-{artifact(lab).name}-{n:04d}"
        p0 = origin + ray * r0
        ob = ObjectCandidate(
            id=oid,
            label=lab,
            position=p0.copy(),
            covariance=np.eye(3) * cfg.point_prior_sigma_m**2,
            first_stamp=obs.stamp,
            last_stamp=obs.stamp,
            prior_center=p0.copy(),
        )
        ob.graph.append(gobs)
        self._accumulate(ob, obs)
        self._optimize(ob)
        self.objects[oid] = ob
        self._by_label.setdefault(lab, []).append(oid)
        if len(self.objects) > cfg.max_objects:
            self._retire()
        return ob

    def _retire(self):
        oldest = min(self.objects.values(), key=lambda o: o.last_stamp)
        del self.objects[oldest.id]
        self._by_label[oldest.label].remove(oldest.id)
        self.stats["retired"] += 1

    def _accumulate(self, ob: ObjectCandidate, obs: Observation):
        c = float(obs.confidence)
        ob.n_obs += 1
        ob.n_range_obs += int(obs.has_range)
        ob.sum_c += c
        ob.sum_gcol += float(obs.g_col)
        ob.sum_gsize += float(obs.g_size)
        ob.sum_gD += obs.g_D
        ob.max_c = max(ob.max_c, c)
        ob.conf_hist[min(CONF_BINS - 1, max(0, int(c * CONF_BINS)))] += 1
        ob.first_stamp = min(ob.first_stamp, obs.stamp)
        ob.last_stamp = max(ob.last_stamp, obs.stamp)
        ob.revision += 1

    def _evict(self, ob: ObjectCandidate):
        cfg = self.config
        while len(ob.graph) > cfg.max_graph_obs:
            for g in ob.graph:
                d = float(np.linalg.norm(ob.position - g.T_wc[:3, 3]))
                g.err = d * cfg.bearing_sigma_rad + (self._range_sigma(g.range_m) if math.isfinite(g.range_m) else d)
            worst = max(range(len(ob.graph) - 1), key=lambda i: ob.graph[i].err)  # never the newest
            del ob.graph[worst]

    def _optimize(self, ob: ObjectCandidate):
        cfg = self.config
        problem = {
            "T_wc": np.stack([g.T_wc for g in ob.graph]),
            "bearing": np.stack([g.bearing for g in ob.graph]),
            "range_m": np.array([g.range_m for g in ob.graph], np.float64),
            "range_sigma": np.array([self._range_sigma(g.range_m) if math.isfinite(g.range_m) else math.nan for g in ob.graph]),
            "initial": np.asarray(ob.position, np.float64),
            "prior_center": np.asarray(ob.prior_center, np.float64),
            "sigmas": (cfg.pose_sigma_rot_rad, cfg.pose_sigma_trans_m, cfg.bearing_sigma_rad, cfg.point_prior_sigma_m),
            "huber_k": cfg.huber_k if cfg.robust == "huber" else None,
            "max_iterations": cfg.max_lm_iterations,
        }
        out = self.solver(problem)
        if out is None:
            self.stats["optimize_failed"] += 1
            return
        p, cov = out
        ob.position = p
        ob.covariance = (cov + cov.T) / 2.0
        ob.sigma_m = float(math.sqrt(max(float(np.linalg.eigvalsh(ob.covariance)[-1]), 0.0)))


# ----------------------------------------------------------------------------------------------
# the factor graph of one object, and where it is solved


def solve(problem: dict):
    """One object's factor graph (the module doc, step 5) from plain arrays: ``(position (3,),
    covariance (3, 3))``, or None when the optimization fails or gives a non-finite estimate."""
    rot, trans, bsig, psig = problem["sigmas"]
    huber = problem["huber_k"]

    def robust(base):
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber), base) if huber else base

    pose_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([rot] * 3 + [trans] * 3))
    bearing_noise = robust(gtsam.noiseModel.Isotropic.Sigma(2, bsig))
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    L = gtsam.symbol("l", 0)
    has_range = False
    for i, (T, b, r, rs) in enumerate(zip(problem["T_wc"], problem["bearing"], problem["range_m"], problem["range_sigma"])):
        X = gtsam.symbol("x", i)
        pose = gtsam.Pose3(np.asarray(T, np.float64))
        graph.add(gtsam.PriorFactorPose3(X, pose, pose_noise))
        values.insert(X, pose)
        bearing = gtsam.Unit3(np.asarray(b, np.float64))
        if math.isfinite(r):
            has_range = True
            noise = robust(gtsam.noiseModel.Diagonal.Sigmas(np.array([bsig, bsig, rs])))
            graph.add(gtsam.BearingRangeFactor3D(X, L, bearing, float(r), noise))
        else:
            graph.add(gtsam.BearingFactor3D(X, L, bearing, bearing_noise))
    if not has_range:
        graph.add(gtsam.PriorFactorPoint3(L, np.asarray(problem["prior_center"], np.float64),
                                          gtsam.noiseModel.Isotropic.Sigma(3, psig)))
    values.insert(L, np.asarray(problem["initial"], np.float64))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(int(problem["max_iterations"]))
    try:
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        p = np.asarray(result.atPoint3(L), dtype=np.float64)
        cov = np.asarray(gtsam.Marginals(graph, result).marginalCovariance(L), dtype=np.float64)
    except RuntimeError:
        return None
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(cov))):
        return None
    return p, cov


def _serve(conn, nice_increment: int) -> None:
    """The worker process: solve each problem it is sent until it gets None or the pipe closes."""
    if nice_increment > 0:
        try:
            os.nice(nice_increment)
        except OSError:
            pass
    while True:
        try:
            problem = conn.recv()
        except (EOFError, OSError):
            return
        if problem is None:
            return
        try:
            conn.send(solve(problem))
        except Exception as exc:  # never let one bad problem kill the worker
            conn.send(exc)


class ProcessSolver:
    """:func:`solve` in a worker process (``spawn``), called like ``solve`` itself.

    Why: gtsam's Python binding does not release the GIL while it optimizes (measured: another
    Python thread makes ~1 % of its progress during an ``optimize()``), so an f3 update of tens of
    ms in the pipeline thread held up the inference thread's hand-over of every result in that
    window and stretched the gaps of the rate guarantee. In a worker, the pipeline thread waits on
    a pipe (which releases the GIL) and the C++ runs outside this process's GIL; the worker runs
    ``nice_increment`` above the daemon, like the pipeline thread. If the worker dies, the call
    falls back to solving inline (counted in ``fallbacks``, logged once); results are identical.
    """

    def __init__(self, nice_increment: int = 5):
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, int(nice_increment)), name="f3-solver", daemon=True)
        self._proc.start()
        child.close()
        self._lock = threading.Lock()
        self.calls = 0
        self.fallbacks = 0
        self._dead = False

    def __call__(self, problem: dict):
        with self._lock:
            self.calls += 1
            if not self._dead:
                try:
                    self._conn.send(problem)
                    out = self._conn.recv()
                    if isinstance(out, Exception):
                        raise out
                    return out
                except (EOFError, BrokenPipeError, ConnectionResetError, OSError) as exc:
                    self._dead = True
                    log.warning("f3 solver process is gone (%s): solving inline from now on", exc)
            self.fallbacks += 1
        return solve(problem)

    @property
    def alive(self) -> bool:
        return not self._dead and self._proc.is_alive()

    def close(self, timeout: float = 5.0) -> None:
        with self._lock:
            if not self._dead:
                try:
                    self._conn.send(None)
                except (BrokenPipeError, OSError):
                    pass
            self._dead = True
        self._proc.join(timeout)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(1.0)
        self._conn.close()
