"""The on-robot daemon: sources -> windows -> scheduler -> detector (f1) -> f2 colour -> LiDAR
range + g_size -> f3 reconciler -> f4 comms -> outbox -> forwarder.

::

    d = Daemon(load_config("daemon.yaml"), config_dir, out_dir, duration_s=60)
    d.open()          # everything a user can get wrong fails here, one line, nothing started
    analysis = d.plan()   # measures the detector, prints the rate analysis; strict + infeasible -> UserError
    summary = d.run() # threads up, status line, until duration / SIGINT / SIGTERM / sources end

Threads: one per source stream (the camera threads score every frame's sharpness on arrival,
nogil, and push it into the camera's FrameWindow), one inference thread (the scheduler and the
detector; onnxruntime's own intra-op threads, with spinning off), one pipeline thread (f2 to the
outbox: the scheduler never waits for it; a bounded queue between them drops and counts if it
ever falls behind), the forwarder, the metrics server, and the main thread (status line, signals).

Nothing in the hot loops raises on one bad input: bad frames (wrong shape, dtype, None, NaN
stamps), bad scans, NaN points, a stream that raises (restarted after a back-off) or blocks (its
camera stalls and leaves the cycle) are counted in ``errors`` and logged once per kind.

At the end ``OUT/summary.json`` (written atomically) holds per-camera achieved rate and largest
gap, frame-to-detection latency, deadline misses, detections per stage f1..f4, reports,
localization error against ground truth (synthetic source), CPU time by component measured from
the kernel's per-thread accounting, and memory.
"""

from __future__ import annotations

import json
import logging
import math
import os
import queue
import signal
import sys
import threading
import time
from collections import deque
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from calib.atomic import atomic_write_json
from calib.errors import UserError
from calib._cli import StderrHandler
from edge.config import DaemonConfig, resolve_path
from edge.isa import host_info
from edge.metrics import CpuMeter, MetricsServer, rss_bytes
from edge.scheduler import MonotonicClock, PlanAnalysis, Scheduler, analyze, measure_latency
from edge.sources.base import BadCameraFrame, CameraFrame, Pose, Scan, check_frame

log = logging.getLogger("edge.daemon")

__all__ = ["Daemon", "ScanBuffer", "JsonFormatter", "setup_logging", "SUMMARY_VERSION"]

SUMMARY_VERSION = 1


# ----------------------------------------------------------------------------------------------
# logging


class JsonFormatter(logging.Formatter):
    """One JSON object per line: ts (UTC ISO), level, logger, msg, and any ``extra`` fields."""

    _skip = set(logging.LogRecord("", 0, "", 0, "", None, None).__dict__) | {"message", "asctime"}

    def format(self, record: logging.LogRecord) -> str:
        d = {
            "ts": datetime.fromtimestamp(record.created, timezone.utc).isoformat(timespec="milliseconds"),
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        for k, v in record.__dict__.items():
            if k not in self._skip and not k.startswith("_"):
                d[k] = v
        if record.exc_info:
            d["exc"] = self.formatException(record.exc_info)
        return json.dumps(d, default=str)


def setup_logging(fmt: str = "text", level: str = "info", file: Path | None = None) -> list[logging.Handler]:
    """Replace the root handlers: stderr (text or JSON lines) and optionally a file (same format)."""
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    formatter = JsonFormatter() if fmt == "json" else logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s")
    handlers: list[logging.Handler] = [StderrHandler()]
    if file is not None:
        handlers.append(logging.FileHandler(file, encoding="utf-8"))
    for h in handlers:
        h.setFormatter(formatter)
        root.addHandler(h)
    root.setLevel(getattr(logging, level.upper()))
    return handlers


class InfeasiblePlan(UserError):
    """Strict mode refused to start: the measured rate plan does not fit (the message has the options)."""


# ----------------------------------------------------------------------------------------------
# scans by time


class ScanBuffer:
    """The last ``n`` LiDAR scans; ``nearest(stamp, max_age)`` is the one closest in time.

    ``nearest(..., wait_s=...)`` waits when no scan is near enough yet but one still may come: a
    sweep is published after it ends, so a frame can reach the pipeline before the scan of its own
    moment does (at start-up, behind a late driver, on a slow machine). Whether one may still come
    is decided by what the LiDAR stream did, not by a fixed delay: no more waiting once a scan
    newer than ``stamp + max_age`` has arrived (none can match any more), once the stream ended,
    or once it went silent for ``stall_s`` (a LiDAR dropout: since its last scan, or since it
    started when none came yet). ``wait_s`` is only the cap that keeps a wedged driver from holding
    the pipeline. Without a LiDAR stream (``started()`` never called) it waits for nothing.
    """

    def __init__(self, n: int = 8, stall_s: float = 1.0, clock=time.monotonic):
        self._scans: deque[Scan] = deque(maxlen=n)
        self._cond = threading.Condition()
        self._closed = False
        self.stall_s = float(stall_s)
        self._clock = clock
        self._live_since: float | None = None  # the stream started (or its last scan came) at this time
        self._ended = False

    def started(self) -> None:
        """The LiDAR stream is running (its thread started)."""
        with self._cond:
            self._live_since = self._clock()
            self._ended = False

    def ended(self) -> None:
        """The LiDAR stream ended: no scan will come."""
        with self._cond:
            self._ended = True
            self._cond.notify_all()

    def add(self, scan: Scan) -> None:
        with self._cond:
            self._scans.append(scan)
            self._live_since = self._clock()
            self._cond.notify_all()

    def close(self) -> None:
        """Wake every waiter for good (shutdown)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def _nearest(self, stamp: float, max_age_s: float) -> Scan | None:
        best = None
        for s in self._scans:
            d = abs(s.stamp - stamp)
            if d <= max_age_s and (best is None or d < abs(best.stamp - stamp)):
                best = s
        return best

    def may_still_come(self, stamp: float, max_age_s: float) -> bool:
        """Whether a scan within ``max_age_s`` of ``stamp`` can still arrive (see the class doc)."""
        with self._cond:
            return self._may_come(stamp, max_age_s, self._clock())

    def _may_come(self, stamp: float, max_age_s: float, now: float) -> bool:
        newest = max((s.stamp for s in self._scans), default=-math.inf)
        live = self._live_since is not None and not self._ended and now - self._live_since < self.stall_s
        return not self._closed and live and newest <= stamp + max_age_s

    def nearest(self, stamp: float, max_age_s: float, wait_s: float = 0.0) -> Scan | None:
        deadline = time.monotonic() + wait_s
        with self._cond:
            while True:
                best = self._nearest(stamp, max_age_s)
                left = deadline - time.monotonic()
                if best is not None or left <= 0 or not self._may_come(stamp, max_age_s, self._clock()):
                    return best
                self._cond.wait(min(left, max(self.stall_s / 4, 0.01)))  # re-check the stall now and then

    def __len__(self) -> int:
        return len(self._scans)


def lower_priority(increment: int) -> None:
    """Add ``increment`` to the calling thread's nice value (Linux: per thread; elsewhere a no-op)."""
    if increment <= 0:
        return
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), min(19, os.getpriority(os.PRIO_PROCESS, 0) + increment))
    except (OSError, AttributeError):
        pass


def rung_order(bundle, pinned: str | None = None) -> list[tuple[tuple[int, int], float | None]]:
    """The rungs to try, most accurate first: ``[(size, val mAP50 of its fp32 graph or None)]``.
    A pinned graph leaves only its own rung."""
    if pinned is not None:
        if pinned not in bundle.info.graphs:
            raise UserError(f"bundle {bundle.root}: no graph {pinned!r} (it has: {', '.join(bundle.info.graphs)}); "
                            "fix detector.graph in the config")
        g = bundle.info.graphs[pinned]
        return [(bundle.size(g), None if g.accuracy is None else g.accuracy.map50)]
    out = []
    for size in bundle.rungs():  # largest first
        ref = next((g for g in bundle.graphs_at(size).values() if g.target == "reference" and g.accuracy), None)
        out.append((size, None if ref is None else ref.accuracy.map50))
    if all(m is not None for _, m in out):
        out.sort(key=lambda r: -r[1])
    return out


def _pct(values, q) -> float | None:
    return round(float(np.percentile(values, q)), 3) if len(values) else None


def _iou(a, b) -> float:
    x1, y1 = max(a[0], b[0]), max(a[1], b[1])
    x2, y2 = min(a[2], b[2]), min(a[3], b[3])
    inter = max(0.0, x2 - x1) * max(0.0, y2 - y1)
    ua = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / ua if ua > 0 else 0.0


def _finite(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


# ----------------------------------------------------------------------------------------------
# the daemon


class Daemon:
    """See the module doc. ``duration_s`` None: until a signal or the sources end."""

    def __init__(self, cfg: DaemonConfig, config_dir: Path, out_dir: Path, *, duration_s: float | None = None,
                 mode: str | None = None, status: bool | None = None, config_path: str | None = None,
                 progress: bool = True, install_signals: bool = True):
        if duration_s is not None and not (duration_s > 0 and math.isfinite(duration_s)):
            raise UserError(f"--duration must be a positive number of seconds, got {duration_s}")
        self.cfg = cfg
        self.config_dir = Path(config_dir)
        self.out_dir = Path(out_dir)
        self.duration_s = duration_s
        self.mode = mode or cfg.mode
        self.status_enabled = status if status is not None else (
            cfg.status.enabled if cfg.status.enabled is not None else sys.stderr.isatty())
        self.config_path = config_path
        self.progress = progress
        self.install_signals = install_signals
        self.stop_event = threading.Event()
        self.cpu: CpuMeter | None = None
        self.errors: dict[str, int] = {}
        self._errors_logged: set[str] = set()
        self._lock = threading.Lock()
        self.opened = False
        self.analysis: PlanAnalysis | None = None
        self._stop_reason = "duration"

    # -- counting ------------------------------------------------------------------------------
    def count(self, kind: str, n: int = 1, detail: str | None = None) -> None:
        with self._lock:
            self.errors[kind] = self.errors.get(kind, 0) + n
            first = kind not in self._errors_logged
            if first:
                self._errors_logged.add(kind)
        if first:
            log.warning("%s%s (counted; further ones are not logged)", kind, f": {detail}" if detail else "")

    # -- open: everything that can fail for the user's reasons ----------------------------------
    def open(self) -> None:
        """Validate and open everything (see the module doc); on failure release what was opened."""
        try:
            self._open()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Release the detector, sources and metrics socket (run() does it itself at the end)."""
        for r in getattr(self, "runners", []):
            try:
                r.close()
            except Exception:
                pass
        if getattr(self, "metrics", None) is not None:
            try:
                self.metrics.httpd.server_close()
            except Exception:
                pass
        if getattr(self, "detector", None) is not None:
            try:
                self.detector.close()
            except Exception:
                pass
        if getattr(self, "solver", None) is not None:
            self.solver.close()

    def _open(self) -> None:
        cfg = self.cfg
        # the output folder
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            probe = self.out_dir / ".write-test"
            probe.write_text("")
            probe.unlink()
        except OSError as exc:
            raise UserError(f"--out {self.out_dir}: not a writable folder ({exc.strerror}); choose another") from None
        log_file = self.out_dir / cfg.logging.file if cfg.logging.file else None
        setup_logging(cfg.logging.format, cfg.logging.level, log_file)

        # the rig
        from calib import load_rig

        rig_path = resolve_path(cfg.rig, self.config_dir)
        self.rig = load_rig(rig_path)
        if cfg.cameras is not None:
            bad = [c for c in cfg.cameras if c not in self.rig.cameras]
            if bad:
                raise UserError(f"config: cameras {bad} are not in the rig {rig_path} (it has {', '.join(self.rig.cameras)}); fix cameras")

        # the bundle and the detector of its first rung (plan() may move down the ladder)
        from edge.bundle import load_bundle

        bundle_path = resolve_path(cfg.bundle, self.config_dir)
        if not bundle_path.exists():
            if cfg.bundle == "pkg:edge/bundles/demo":
                raise UserError(f"the demo bundle {bundle_path} is not there (it is built from the trained demo model: "
                                "edge-export build ... --out edge/bundles/demo); or run edge run --config with bundle: DIR")
            raise UserError(f"bundle {bundle_path} does not exist; build one with edge-export build, or fix bundle in the config")
        self.bundle = load_bundle(bundle_path, verify=True)
        self.rungs = rung_order(self.bundle, cfg.detector.graph)
        self._adopt(self.make_detector(self.rungs[0][0]))
        # the sources
        from edge.sources import make_loader

        self.runners = []
        self.camera_streams: dict[str, object] = {}
        self.other_streams = []
        for i, scfg in enumerate(cfg.sources):
            cams_of = getattr(scfg, "camera", None)
            if cams_of is not None and cams_of not in self.rig.cameras:
                raise UserError(f"config: sources[{i}].camera {cams_of!r} is not in the rig (it has {', '.join(self.rig.cameras)})")
            loader = make_loader(scfg, self.rig, f"sources[{i}]", self.config_dir, progress=self.progress)
            runner = loader()
            self.runners.append(runner)
            for s in runner.streams:
                if s.info.kind == "camera":
                    if s.info.name in self.camera_streams:
                        raise UserError(f"config: camera {s.info.name!r} comes from two sources (sources[{i}] and an earlier one); "
                                        "give each camera one source")
                    if s.info.name not in self.rig.cameras:
                        raise UserError(f"config: sources[{i}] delivers camera {s.info.name!r}, which the rig does not have")
                    if cfg.cameras is None or s.info.name in cfg.cameras:
                        self.camera_streams[s.info.name] = s
                else:
                    self.other_streams.append(s)
        if not self.camera_streams:
            raise UserError("config: no camera to run (the sources deliver none of the selected cameras)")
        # scheduling order: the rig's order
        self.cameras = [c for c in self.rig.cameras if c in self.camera_streams]
        self.ground_truth = next((r.ground_truth for r in self.runners if r.ground_truth is not None), None)
        self.gt_runner = next((r for r in self.runners if r.ground_truth is not None), None)

        # windows, poses, scans, filters
        from edge.color import ColorFilter
        from edge.comms import CommsFilter
        from edge.lidar import RangeFinder
        from edge.poses import PoseHistory
        from edge.reconciler import Reconciler
        from edge.window import FrameWindow

        w = cfg.window
        self.windows = {c: FrameWindow(w.capacity, w.max_age_s) for c in self.cameras}
        self.poses = PoseHistory(cfg.poses.capacity, cfg.poses.max_gap_s, cfg.poses.max_extrapolation_s)
        self.scans = ScanBuffer(cfg.filters.range.scans_kept, stall_s=cfg.filters.range.lidar_stall_s)
        fr = cfg.filters.range
        self.finders = {}
        if fr.enabled and self.rig.lidar is not None:
            for c in self.cameras:
                self.finders[c] = RangeFinder(self.rig, [c], estimator=fr.estimator, percentile=fr.percentile, bin_m=fr.bin_m,
                                              window_bins=fr.window_bins, cluster_frac=fr.cluster_frac, cluster_min=fr.cluster_min)
        self.f2 = ColorFilter(cfg.filters.color)
        self.solver = None
        if cfg.filters.reconciler_solver == "process":
            from edge.reconciler import ProcessSolver

            self.solver = ProcessSolver(cfg.threads.pipeline_nice)
        self.f3 = Reconciler(cfg.filters.reconciler, solver=self.solver)
        self.f4 = CommsFilter(cfg.filters.comms)

        # the outbox: an existing one is checked now (schema, integrity); a new one is created when
        # the run starts (the pipeline thread opens its own connection), so a refused start
        # leaves no empty database behind
        from edge.outbox import Outbox

        self.outbox_path = self.out_dir / cfg.outbox.path
        if self.outbox_path.exists():
            ob = Outbox(self.outbox_path, jsonl_path=None)
            self.outbox_counts_at_start = ob.counts()
            ob.close()
        else:
            try:
                self.outbox_path.parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise UserError(f"outbox {self.outbox_path}: cannot create its folder ({exc.strerror})") from None
            self.outbox_counts_at_start = {}
        self.forwarder = None
        if cfg.transport.enabled:
            from edge.transport import Forwarder, ForwarderConfig

            fwd_cfg = ForwarderConfig(**cfg.transport.model_dump(exclude={"enabled", "flush_timeout_s"}))
            self.forwarder = Forwarder(self.outbox_path, fwd_cfg)
        self.metrics = None
        if cfg.metrics.enabled:
            self.metrics = MetricsServer(self.snapshot, cfg.metrics.host, cfg.metrics.port)
        self._warm_up()
        self.opened = True
        log.info("opened: rig %s (%d cameras used: %s), bundle %s, sources %s", rig_path, len(self.cameras),
                 ", ".join(self.cameras), bundle_path, ", ".join(r.name for r in self.runners))

    def make_detector(self, size):
        """The detector of one rung of the bundle, with the config's settings."""
        from edge.detector import Detector

        d = self.cfg.detector
        return Detector(self.bundle.root, target=d.target, providers=d.providers, threads=d.threads, spinning=False,
                        allow_fallback=d.allow_fallback, backend=d.backend, thresholds=self.cfg.thresholds or None,
                        iou=d.iou, max_det=d.max_det, graph=d.graph, size=size, verify=False)

    def _adopt(self, det) -> None:
        """Use ``det``: its classes mapped onto the artifact catalogue, its thresholds t_l."""
        from edge.artifacts import BY_NAME

        unknown = [n for n in det.names if n not in BY_NAME]
        if unknown:
            det.close()
            raise UserError(f"bundle {self.bundle.root}: classes {unknown} are not in the artifact catalogue (edge.artifacts: "
                            f"{', '.join(BY_NAME)}); the colour and size filters need catalogue classes")
        self.detector = det
        self.cls_map = np.array([BY_NAME[n].index for n in det.names], np.int64)
        self.thr_cat = np.ones(len(BY_NAME), np.float64)
        for i, n in enumerate(det.names):
            self.thr_cat[BY_NAME[n].index] = float(det.thresholds[i])

    def _warm_up(self) -> None:
        """Run every hot-path kernel once (numba loads its cache on the first call; that must not
        land in the measured run or stall the camera threads at start)."""
        from edge.observation import make_observation
        from edge.sharpness import frame_stats
        from edge.size import size_score

        cam = self.rig.cameras[self.cameras[0]]
        m = cam.model
        mode = self.cfg.window.sharpness
        bgr = np.full((m.height, m.width, 3), 90, np.uint8)
        for img, layout in ((bgr, "bgr"), (bgr[:, :, 0].copy(), "y"), (bgr[:, :, 0].copy(), "gray")):
            frame_stats(img, layout, mode)
            ro = img.copy()
            ro.flags.writeable = False  # read-only buffers (memory-mapped replays) are another numba type
            frame_stats(ro, layout, mode)
        for f in self.sample_frames(2):  # a writable and a read-only frame through the detector
            self.detector.detect([f])
        box = np.array([[m.width * 0.4, m.height * 0.4, m.width * 0.6, m.height * 0.6]])
        self.f2.apply(bgr, box, np.array([0.9]), np.array([0]), self.thr_cat)
        finder = self.finders.get(self.cameras[0])
        if finder is not None:
            pts = np.random.default_rng(0).normal(0, 5, (2048, 3)).astype(np.float32)
            finder.measure(pts, {self.cameras[0]: box})
        size_score(0, box[0], 5.0, m)
        make_observation(camera=cam.name, stamp=0.0, label=0, confidence=0.9, box=box[0], camera_model=m,
                         T_base_camera=cam.T_base_camera, T_world_base=np.eye(4))

    # -- plan -----------------------------------------------------------------------------------
    def sample_frames(self, n: int) -> list:
        """Smooth random BGR frames of the cameras' sizes (what the plan measurement runs on)."""
        import cv2

        from edge.types import Frame

        rng = np.random.default_rng(0)
        out = []
        for i in range(n):
            m = self.rig.cameras[self.cameras[i % len(self.cameras)]].model
            small = rng.integers(0, 256, (max(m.height // 16, 2), max(m.width // 16, 2), 3), dtype=np.uint8)
            img = cv2.resize(small, (m.width, m.height))
            img.flags.writeable = i % 2 == 0  # both kinds of buffer the sources hand out
            out.append(Frame(self.cameras[i % len(self.cameras)], img))
        return out

    def plan(self, echo=print) -> PlanAnalysis:
        """Measure the detector for each plan and analyse feasibility (printed with ``echo``), rung
        by rung down the bundle's ladder: the most accurate rung whose plan is feasible is kept
        (docs/daemon.md, "Choosing a rung"). Strict mode refuses when no rung fits; best-effort runs
        the rung with the least deficit."""
        cfg = self.cfg
        n = len(self.cameras)
        frames = self.sample_frames(n)
        rc = cfg.rate
        # the frame conversion the daemon adds per inference (NV12 -> BGR for the synthetic rig)
        conv_ms = self._conversion_ms()
        eff = rc.model_copy(update={"overhead_ms": rc.overhead_ms + conv_ms})
        self.rate_cfg = eff
        echo(f"rate plan: conversion {conv_ms:.2f} ms + allowance {rc.overhead_ms:.2f} ms per inference; "
             f"{len(self.rungs)} rung(s) in {self.bundle.root}")
        tried = []
        chosen = None
        for i, (size, _) in enumerate(self.rungs):
            det = self.detector if i == 0 else self.make_detector(size)
            opt = self._measure(det, frames, n, eff)
            tried.append((size, det, opt))
            acc = det.graph.accuracy
            echo(f"rung {size[0]}x{size[1]}: graph {det.graph_key} ({det.graph.form or det.graph.precision}"
                 + (f", val mAP50 {acc.map50:.4f}" if acc else "") + f"); {det.selection.get('reason', '')}")
            for line in opt.lines():
                echo("  " + line)
            if opt.feasible:
                chosen = tried[-1]
                break
        if chosen is None:  # best effort: the rung closest to fitting
            chosen = max(tried, key=lambda t: t[2].plan.slack_s)
        for size, det, _ in tried:
            if det is not chosen[1]:
                det.close()
        size, det, self.analysis = chosen
        self._adopt(det)
        top = self.rungs[0][1]
        acc = det.graph.accuracy
        cost = None if top is None or acc is None else 100.0 * (top - acc.map50)
        self.ladder = {
            "rungs": [{"size": f"{s[0]}x{s[1]}", "graph": d.graph_key, "form": d.graph.form or d.graph.precision,
                       "map50": None if d.graph.accuracy is None else round(d.graph.accuracy.map50, 4),
                       "feasible": o.feasible, "busy_ms": round(1e3 * o.plan.busy_s, 2), "budget_ms": round(1e3 * o.plan.budget_s, 2)}
                      for s, d, o in tried],
            "untried": [f"{s[0]}x{s[1]}" for s, _ in self.rungs[len(tried):]],
            "chosen": f"{size[0]}x{size[1]}", "graph": det.graph_key, "map50": None if acc is None else round(acc.map50, 4),
            "map50_cost_points": None if cost is None else round(cost, 2),
            "pinned": cfg.detector.graph is not None,
        }
        what = f"rung {size[0]}x{size[1]} ({det.graph_key}" + (f", val mAP50 {acc.map50:.4f}" if acc else "") + ")"
        if cost is not None and len(self.rungs) > 1:
            what += f", {cost:.2f} mAP50 points below the top rung" if cost > 0 else ", the top rung"
        echo(("chosen: " if self.analysis.feasible else "no rung fits; closest: ") + what)
        if not self.analysis.feasible and self.mode == "strict":
            opts = "; ".join(self.analysis.advice)
            raise InfeasiblePlan(f"strict mode: the rate plan is infeasible on every rung of the bundle ({len(tried)} tried; "
                                 f"closest {size[0]}x{size[1]}, {self.analysis.chosen}: "
                                 f"{1e3 * self.analysis.plan.busy_s:.1f} ms per period > budget {1e3 * self.analysis.plan.budget_s:.1f} ms); "
                                 f"options: {opts}")
        return self.analysis

    SCREEN_RUNS = 5

    def _measure(self, det, frames, n: int, cfg) -> PlanAnalysis:
        """The rung's plan analysis. A screen of a few runs first: a rung whose *median* latency
        already needs 25 % more than the budget cannot fit, and is not measured further."""
        rc = self.cfg.rate
        sizes = sorted({1, n})
        detect = lambda fs: det.detect(fs)  # noqa: E731
        quick = analyze(measure_latency(detect, frames, sizes, warmup=rc.warmup_runs, runs=min(self.SCREEN_RUNS, rc.measure_runs)),
                        n, cfg, self.mode, (det.width, det.height))
        need = min(o.busy_s - o.runs_per_period * (o.latency.bound - o.latency.median) for o in quick.options.values())
        if rc.measure_runs <= self.SCREEN_RUNS or need > 1.25 * quick.plan.budget_s:
            return quick
        return analyze(measure_latency(detect, frames, sizes, warmup=0, runs=rc.measure_runs), n, cfg, self.mode,
                       (det.width, det.height))

    def _conversion_ms(self) -> float:
        fmts = set()
        for runner in self.runners:
            for s in runner.streams:
                if s.info.kind == "camera" and s.info.name in self.cameras:
                    fmts.add(getattr(getattr(runner, "cfg", None), "format", "bgr"))
        if "nv12" not in fmts:
            return 0.0
        return self._nv12_conversion_ms(self.rig.cameras[self.cameras[0]].model)

    @staticmethod
    def _nv12_conversion_ms(model) -> float:
        """Measured cost of one NV12 -> BGR conversion at the camera's size."""
        import cv2

        y = np.full((model.height, model.width), 100, np.uint8)
        uv = np.full((model.height // 2, model.width // 2, 2), 128, np.uint8)
        cv2.cvtColorTwoPlane(y, uv, cv2.COLOR_YUV2BGR_NV12)
        samples = []
        for _ in range(7):
            t0 = time.perf_counter()
            cv2.cvtColorTwoPlane(y, uv, cv2.COLOR_YUV2BGR_NV12)
            samples.append(time.perf_counter() - t0)
        return 1e3 * float(np.median(samples))

    # -- threads --------------------------------------------------------------------------------
    def _pump(self, stream) -> None:
        from edge.sharpness import BadFrame, frame_stats

        info = stream.info
        cpu = self.cpu
        cpu.register(f"source:{info.name}")
        lower_priority(self.cfg.threads.intake_nice)
        if info.kind == "lidar":
            self.scans.started()
        mode = self.cfg.window.sharpness
        backoff = 0.5
        st = self.stream_stats[info.name]
        try:
            while not self.stop_event.is_set():
                try:
                    for item in stream.read():
                        if self.stop_event.is_set():
                            break
                        now = time.monotonic()
                        st["items"] += 1
                        if info.kind == "camera":
                            t0 = time.thread_time()
                            try:
                                if not isinstance(item, CameraFrame):
                                    raise BadCameraFrame(f"stream yielded a {type(item).__name__}", "type")
                                check_frame(item)
                                view, layout = item.luma_view()
                                s = frame_stats(view, layout, mode)
                            except (BadCameraFrame, BadFrame) as exc:
                                st["bad"] += 1
                                reason = getattr(exc, "reason", "bad")
                                st["bad_reasons"][reason] = st["bad_reasons"].get(reason, 0) + 1
                                self.count(f"bad_frame:{info.name}", detail=str(exc))
                                cpu.add("intake", time.thread_time() - t0)
                                continue
                            item.arrival = now
                            if self.windows[info.name].push(item, s.sharpness, s.brightness, item.stamp, item.seq):
                                self.last_arrival[info.name] = now
                            else:
                                st["rejected_by_window"] += 1
                            cpu.add("intake", time.thread_time() - t0)
                        elif info.kind == "lidar":
                            if not isinstance(item, Scan) or not isinstance(item.points, np.ndarray) or item.points.ndim != 2 \
                                    or item.points.shape[1] < 3 or not math.isfinite(float(item.stamp)):
                                st["bad"] += 1
                                self.count("bad_scan", detail=f"{type(item).__name__} {getattr(getattr(item, 'points', None), 'shape', None)}")
                                continue
                            item.arrival = now
                            self.scans.add(item)
                        else:
                            t0 = time.thread_time()
                            ok = isinstance(item, Pose) and self.poses.add(item.stamp, item.T_world_base)
                            cpu.add("poses", time.thread_time() - t0)
                            if not ok:
                                st["bad"] += 1
                                self.count("bad_pose", detail=f"stamp {getattr(item, 'stamp', None)}")
                    else:
                        if not self.stop_event.is_set():
                            log.warning("stream %s ended", info.name)
                            st["ended"] = True
                        return
                except Exception as exc:  # a driver error: count, back off, restart if we can
                    st["errors"] += 1
                    self.count(f"stream_error:{info.name}", detail=f"{type(exc).__name__}: {exc}")
                    if not stream.restartable:
                        st["ended"] = True
                        return
                    if self.stop_event.wait(backoff):
                        return
                    backoff = min(backoff * 2, 5.0)
                    st["restarts"] += 1
                    log.info("stream %s restarted", info.name)
        finally:
            if info.kind == "lidar":
                self.scans.ended()
            cpu.finish()

    def _detect(self, cams: list[str], wframes: list) -> list:
        """The scheduler's detector call: window frames -> BGR -> Detector -> Detections."""
        from edge.types import Frame

        cpu = self.cpu
        t0 = time.thread_time()
        frames = []
        for c, wf in zip(cams, wframes):
            cf: CameraFrame = wf.image
            try:
                bgr = cf.to_bgr()
            except Exception as exc:  # cv2.error on a frame that passed the checks: count it
                self.count("convert_failed", detail=str(exc))
                bgr = None
            frames.append(Frame(c, bgr, float(cf.stamp), int(cf.seq), float(wf.sharpness), float(wf.brightness)))
        t1 = time.thread_time()
        res = self.detector.detect(frames, skip_bad=True)
        t2 = time.thread_time()
        tm = self.detector.last_timing
        pre, post = tm.get("pre_cpu_ms", 0.0) / 1e3, tm.get("post_cpu_ms", 0.0) / 1e3
        cpu.add("convert", t1 - t0)
        cpu.add("detector.pre", pre)
        cpu.add("detector.post", post)
        cpu.add("detector.onnx_caller", max(0.0, (t2 - t1) - pre - post))
        self.last_latency_ms = tm.get("pre_ms", 0) + tm.get("infer_ms", 0) + tm.get("post_ms", 0)
        self.det_latency.append(self.last_latency_ms)
        return res

    def _on_result(self, cam, wframe, dets, t_start, t_done, kind) -> None:
        if dets is not None and len(dets) > 0:
            self.scheduler.mark_interest(cam, t_done)
        try:
            self.pipe_q.put_nowait((cam, wframe, dets, t_start, t_done, kind))
        except queue.Full:
            self.count("pipeline_queue_full", detail="the pipeline thread is behind: a detection result was dropped")

    def _inference_thread(self) -> None:
        self.cpu.register("inference")
        try:
            self.scheduler.run(self.stop_event, until=None)
        except Exception:
            log.exception("inference thread failed")
            self.count("inference_thread_failed")
            self.stop_event.set()
            self._stop_reason = "error"
        finally:
            self.cpu.finish()

    def _pipeline_thread(self) -> None:
        from edge.outbox import Outbox

        self.cpu.register("pipeline")
        # the pipeline yields the CPU to the inference thread when both want it (Linux: nice is per thread)
        lower_priority(self.cfg.threads.pipeline_nice)
        try:
            ob = Outbox(self.outbox_path, jsonl_path="auto" if self.cfg.outbox.jsonl else None)
        except Exception as exc:  # the outbox is where reports become real: without it, stop
            log.error("pipeline: cannot open the outbox %s (%s); stopping", self.outbox_path, exc)
            self.count("outbox_failed", detail=str(exc))
            self._stop_reason = "error"
            self.stop_event.set()
            self.cpu.finish()
            return
        next_poll = time.monotonic() + 0.5
        try:
            while True:
                try:
                    item = self.pipe_q.get(timeout=0.05)
                except queue.Empty:
                    item = None
                if item is None:
                    if self.stop_event.is_set() and self._inference_done.is_set():
                        break
                else:
                    try:
                        self._process(*item)
                    except Exception:  # a bug on one detection must not stop the pipeline
                        log.exception("pipeline: processing a detection failed")
                        self.count("pipeline_error")
                if time.monotonic() >= next_poll:
                    try:
                        self._poll_reports(ob, force=False)
                    except Exception:  # the reports stay in _unsaved and are committed at the next poll
                        log.exception("pipeline: committing reports failed")
                        self.count("outbox_commit_failed")
                    next_poll = time.monotonic() + 0.5
            self._poll_reports(ob, force=True)
        finally:
            ob.close()
            self.cpu.finish()

    def _poll_reports(self, ob, force: bool) -> None:
        t0 = time.thread_time()
        reports = self._unsaved + self.f4.poll(self.f3.objects, force=force)
        self._unsaved = reports  # until committed: a failed commit is retried at the next poll
        t1 = time.thread_time()
        if reports:
            ok = ob.put_many(reports)
            self._unsaved = []
            self.n_reports += sum(1 for x in ok if x)
            for r in reports:
                self.report_latest[r.object_id] = r
            if self.forwarder is not None:
                self.forwarder.wake()
        self.cpu.add("f4", t1 - t0)
        self.cpu.add("outbox", time.thread_time() - t1)

    def _compensate(self, scan: Scan, stamp: float, T_wb_frame: np.ndarray):
        """The scan's points moved into the LiDAR frame at the camera frame's time (the robot's
        motion between the two stamps, from odometry), so a box gathers the points of what it saw
        even while the robot turns (90 deg/s x 50 ms is 4.5 deg: a metre at 14 m)."""
        pts = scan.points
        if abs(scan.stamp - stamp) < 1e-4 or self.rig.lidar is None:
            return pts
        T_ws = self.poses.lookup(scan.stamp)
        if T_ws is None:
            return pts
        T_bl = self.rig.lidar.T_base_lidar
        D = np.linalg.inv(T_wb_frame @ T_bl) @ (T_ws @ T_bl)  # LiDAR at the scan -> LiDAR at the frame
        angle = math.acos(max(-1.0, min(1.0, (np.trace(D[:3, :3]) - 1.0) / 2.0)))
        if angle < math.radians(0.5) and np.linalg.norm(D[:3, 3]) < 0.1:
            return pts  # below the box-centre noise: not worth a pass over the scan
        P = np.asarray(pts[:, :3], dtype=np.float32)
        return P @ D[:3, :3].T.astype(np.float32) + D[:3, 3].astype(np.float32)

    def _gt_match(self, cam: str, cf: CameraFrame, box, cls_cat: int):
        """(artifact id or None) of the ground-truth label a detection box matches (IoU >= 0.3)."""
        labels = self.gt_runner.labels_of(cam, cf.meta) if self.gt_runner is not None else []
        best, best_iou = None, 0.3
        for lab in labels:
            if lab["cls"] != cls_cat:
                continue
            v = _iou(box, lab["box"])
            if v >= best_iou:
                best, best_iou = lab["artifact_id"], v
        return best

    def _process(self, cam, wframe, dets, t_start, t_done, kind) -> None:
        from edge.observation import make_observation
        from edge.size import size_score

        cf: CameraFrame = wframe.image
        self.f2d_latency.append(1e3 * (t_done - cf.arrival))
        st = self.stage
        if dets is None:
            self.count("detector_rejected_frame", detail=f"camera {cam} seq {cf.seq}")
            return
        K = len(dets)
        st["frames"] += 1
        if self.gt_runner is not None:
            for lab in self.gt_runner.labels_of(cam, cf.meta):
                self.gt_inferred.add(lab["artifact_id"])
        if K == 0:
            return
        cpu = self.cpu
        t0 = time.thread_time()
        cls_cat = self.cls_map[dets.classes]
        gt_ids = [self._gt_match(cam, cf, dets.boxes[k], int(cls_cat[k])) for k in range(K)] if self.gt_runner else [None] * K
        st["f1"] += K
        if self.gt_runner is not None:
            st["f1_fp"] += sum(1 for g in gt_ids if g is None)
            self.gt_detected.update(g for g in gt_ids if g is not None)
        image = dets.frame.image
        res2 = self.f2.apply(image, dets.boxes, dets.scores, cls_cat, self.thr_cat)
        keep = np.flatnonzero(res2.keep)
        t1 = time.thread_time()
        cpu.add("f2", t1 - t0)
        st["f2"] += len(keep)
        if self.gt_runner is not None:
            st["f2_fp"] += sum(1 for k in keep if gt_ids[k] is None)
        if len(keep) == 0:
            return
        T_wb = self.poses.lookup(dets.stamp)
        if T_wb is None:
            self.count("no_pose", len(keep), detail=f"no odometry at {dets.stamp:.3f} (camera {cam})")
            return
        ranges = None
        finder = self.finders.get(cam)
        if finder is not None:
            rcfg = self.cfg.filters.range
            scan = self.scans.nearest(dets.stamp, rcfg.max_scan_age_s, wait_s=rcfg.scan_wait_s)
            if scan is None:
                self.count("no_scan", detail=f"no LiDAR scan within {self.cfg.filters.range.max_scan_age_s} s of {dets.stamp:.3f}")
            else:
                try:
                    pts = self._compensate(scan, dets.stamp, T_wb)
                    rep = finder.measure(pts, {cam: dets.boxes[keep]})
                    ranges = rep.per_camera[0]
                    if rep.n_nonfinite:
                        self.count("nan_points", rep.n_nonfinite, detail=f"{rep.n_nonfinite} non-finite points in scan {scan.seq}")
                except ValueError as exc:  # BadScan
                    self.count("bad_scan", detail=str(exc))
        t2 = time.thread_time()
        cpu.add("range", t2 - t1)
        camera = self.rig.cameras[cam]
        sz = self.cfg.filters.size
        min_pts = self.cfg.filters.range.min_points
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
                extra={"gt": gt_ids[k]} if gt_ids[k] is not None else {},
            )
            t3 = time.thread_time()
            res = self.f3.update(obs)
            t4 = time.thread_time()
            cpu.add("f3", t4 - t3)
            if res.accepted:
                st["f3"] += 1
                if self.gt_runner is not None:
                    if gt_ids[k] is None:
                        st["f3_fp"] += 1
                self.f4.offer(res.object_id, obs, res.distance_m)
                cpu.add("f4", time.thread_time() - t4)

    # -- live state -----------------------------------------------------------------------------
    def snapshot(self) -> dict:
        """Live state for the status line, /metrics and /health."""
        sched = getattr(self, "scheduler", None)
        now = time.monotonic()
        cams = {}
        if sched is not None:
            states = sched.camera_states()
            for c, m in sched.monitors.items():
                st = self.stream_stats.get(c, {})
                cams[c] = {
                    "state": states[c],
                    "active": 1 if states[c] == "active" else 0,
                    "rate_hz": _finite(m.live_rate_hz(now)),
                    "max_gap_ms": _finite(1e3 * m.max_gap_s) if m.count > 1 else None,
                    "inferences": m.count,
                    "misses": m.misses,
                    "frames": st.get("items", 0),
                    "bad_frames": st.get("bad", 0),
                }
        fw = self.forwarder
        with self._lock:
            errors = dict(self.errors)
        status = "ok"
        if cams:
            if not any(v["active"] for v in cams.values()):
                status = "failed"
            elif not all(v["active"] for v in cams.values()) or any(v["misses"] for v in cams.values()):
                status = "degraded"
        if fw is not None and fw.error is not None and status == "ok":
            status = "degraded"
        return {
            "status": status,
            "uptime_s": round(now - self.t_run0, 2) if hasattr(self, "t_run0") else 0.0,
            "guarantee": self.analysis.guarantee if self.analysis else None,
            "cameras": cams,
            "detector": {"latency_ms": getattr(self, "last_latency_ms", None)},
            "stages": {k: v for k, v in getattr(self, "stage", {}).items() if not k.endswith("_fp")},
            "reports": getattr(self, "n_reports", 0),
            "outbox_pending": fw.pending_count if fw is not None else None,
            "forwarder": {"alive": fw.is_alive if fw else False, "link_up": fw.link_up if fw else False,
                          "enabled": fw is not None},
            "errors": errors,
        }

    def status_line(self) -> str:
        s = self.snapshot()
        parts = [f"t={s['uptime_s']:5.1f}s"]
        for c, m in s["cameras"].items():
            hz = m["rate_hz"]
            gap = m["max_gap_ms"]
            flag = "" if m["state"] == "active" else f"[{m['state']}]"
            parts.append(f"{c} {hz:4.1f}Hz/{gap or 0:3.0f}ms{flag}" if hz is not None else f"{c} --{flag}")
        lat = s["detector"]["latency_ms"]
        parts.append(f"det {lat:.1f}ms" if lat else "det --")
        st = s["stages"]
        parts.append(f"f1 {st.get('f1', 0)} f2 {st.get('f2', 0)} f3 {st.get('f3', 0)}")
        parts.append(f"reports {s['reports']}" + (f" (pending {s['outbox_pending']})" if s["outbox_pending"] is not None else ""))
        nerr = sum(s["errors"].values())
        if nerr:
            parts.append(f"errors {nerr}")
        return " | ".join(parts)

    # -- run ------------------------------------------------------------------------------------
    def run(self) -> dict:
        if not self.opened:
            self.open()
        if self.analysis is None:
            self.plan(echo=lambda line: log.info("%s", line))
        self.cpu = CpuMeter()
        self.t_run0 = time.monotonic()
        self.started_utc = datetime.now(timezone.utc).isoformat(timespec="seconds")
        self.last_arrival: dict[str, float | None] = {c: None for c in self.cameras}
        self.stream_stats = {}
        for s in list(self.camera_streams.values()) + self.other_streams:
            self.stream_stats[s.info.name] = {"kind": s.info.kind, "items": 0, "bad": 0, "bad_reasons": {}, "errors": 0,
                                              "restarts": 0, "rejected_by_window": 0, "ended": False}
        self.stage = {"frames": 0, "f1": 0, "f2": 0, "f3": 0, "f1_fp": 0, "f2_fp": 0, "f3_fp": 0}
        self.f2d_latency: deque[float] = deque(maxlen=200000)
        self.det_latency: deque[float] = deque(maxlen=200000)
        self.gt_inferred: set[int] = set()
        self.gt_detected: set[int] = set()
        self.n_reports = 0
        self.report_latest = {}
        self._unsaved: list = []
        self.pipe_q: queue.Queue = queue.Queue(maxsize=256)
        self._inference_done = threading.Event()
        clock = MonotonicClock(self.stop_event)
        self.scheduler = Scheduler(self.cameras, self.windows, self._detect, self.analysis, self.rate_cfg,
                                   last_arrival=lambda c: self.last_arrival.get(c), clock=clock, on_result=self._on_result)
        old_handlers = {}
        if self.install_signals and threading.current_thread() is threading.main_thread():
            def on_signal(signum, frame):
                self._stop_reason = signal.Signals(signum).name
                self.stop_event.set()

            for sig in (signal.SIGINT, signal.SIGTERM):
                old_handlers[sig] = signal.signal(sig, on_signal)
        self.cpu.register("main")
        threads = []
        try:
            if self.metrics is not None:
                self.metrics.start(self.cpu)
                log.info("metrics on %s/metrics and %s/health", self.metrics.url, self.metrics.url)
            if self.forwarder is not None:
                self.forwarder.start()
            for r in self.runners:
                p = getattr(r, "pacer", None)
                if p is not None:
                    p.start()
            for s in list(self.camera_streams.values()) + self.other_streams:
                t = threading.Thread(target=self._pump, args=(s,), name=f"source:{s.info.name}", daemon=True)
                t.start()
                threads.append((s, t))
            pipe = threading.Thread(target=self._pipeline_thread, name="pipeline", daemon=True)
            pipe.start()
            # the cameras' first frames before the first slot (the table starts when one arrived)
            t_wait = time.monotonic() + 5.0
            while not self.stop_event.is_set() and time.monotonic() < t_wait and not any(self.last_arrival.values()):
                time.sleep(0.01)
            self.scheduler.start()
            inf = threading.Thread(target=self._inference_thread, name="inference", daemon=True)
            inf.start()
            self._main_loop(threads)
        finally:
            self.stop_event.set()
            summary = self._shutdown(threads, locals().get("inf"), locals().get("pipe"))
            for sig, h in old_handlers.items():
                signal.signal(sig, h)
        return summary

    def _main_loop(self, threads) -> None:
        interval = self.cfg.status.interval_s
        next_status = time.monotonic() + interval
        next_log = time.monotonic() + 10.0
        tty = sys.stderr.isatty()
        end = self.t_run0 + self.duration_s if self.duration_s else math.inf
        while not self.stop_event.is_set():
            now = time.monotonic()
            if now >= end:
                self._stop_reason = "duration"
                break
            if all(self.stream_stats[s.info.name]["ended"] for s in self.camera_streams.values()):
                self._stop_reason = "sources ended"
                log.info("every camera stream ended: stopping")
                break
            if self.status_enabled and now >= next_status:
                line = self.status_line()
                if tty:
                    sys.stderr.write("\r\x1b[2K" + line)
                else:
                    sys.stderr.write(line + "\n")
                sys.stderr.flush()
                next_status = now + interval
            elif not self.status_enabled and now >= next_log:
                log.info("status: %s", self.status_line())
                next_log = now + 10.0
            self.stop_event.wait(min(0.1, max(end - now, 0.0)))
        if self.status_enabled and tty:
            sys.stderr.write("\n")
        self.stop_event.set()

    def _shutdown(self, threads, inf, pipe) -> dict:
        log.info("stopping (%s)", self._stop_reason)
        t_stop = time.monotonic()
        for s, _ in threads:
            s.stop()
        if inf is not None:
            inf.join(timeout=10)
        self._inference_done.set()
        stuck = []
        for s, t in threads:
            t.join(timeout=max(0.1, 2.0 - (time.monotonic() - t_stop)))
            if t.is_alive():
                stuck.append(s.info.name)
        if stuck:
            self.count("stuck_streams", len(stuck), detail=f"stream(s) {', '.join(stuck)} did not stop (blocked driver); left behind")
        self.scans.close()  # a pipeline waiting for a scan that no stream will deliver now
        if pipe is not None:
            pipe.join(timeout=60)
        flushed = None
        if self.forwarder is not None:
            flushed = self.forwarder.stop(flush_timeout_s=self.cfg.transport.flush_timeout_s)
        cpu = self.cpu.snapshot()
        summary = self._summary(cpu, flushed, stuck)
        if self.metrics is not None:
            self.metrics.stop()
        for r in self.runners:
            for s in r.streams:
                if s.info.name not in stuck:
                    try:
                        s.close()
                    except Exception:
                        pass
        self.detector.close()
        if self.solver is not None:
            self.solver.close()
        atomic_write_json(self.out_dir / "summary.json", summary)
        log.info("summary written to %s", self.out_dir / "summary.json")
        return summary

    # -- summary --------------------------------------------------------------------------------
    def _cpu_summary(self, cpu: dict) -> dict:
        wall = max(cpu["wall_s"], 1e-9)
        th = dict(cpu["threads"])
        sp = cpu["spans"]
        native = th.get("native", 0.0)  # onnxruntime's pool threads (and any other unregistered thread)
        onnx = native + sp.get("detector.onnx_caller", 0.0)
        total = cpu["process_s"]
        sources = {k: v for k, v in th.items() if k.startswith("source:")}
        src_total = sum(sources.values())
        sharp = sp.get("intake", 0.0)
        replay = max(0.0, src_total - sharp - sp.get("poses", 0.0))  # the drivers' (here: the simulator's) own work
        runtime = max(0.0, total - onnx)

        def pct(x):
            return round(100.0 * x / wall, 2)

        by = {
            "onnx_inference": pct(onnx),
            "frame_intake": pct(sharp),
            "pose_history": pct(sp.get("poses", 0.0)),
            "source_replay": pct(replay),
            "frame_conversion": pct(sp.get("convert", 0.0)),
            "detector_pre": pct(sp.get("detector.pre", 0.0)),
            "detector_post": pct(sp.get("detector.post", 0.0)),
            "scheduler": pct(max(0.0, th.get("inference", 0.0) - sum(sp.get(k, 0.0) for k in (
                "convert", "detector.pre", "detector.post", "detector.onnx_caller")))),
            "f2_color": pct(sp.get("f2", 0.0)),
            "range": pct(sp.get("range", 0.0)),
            "f3_reconciler": pct(sp.get("f3", 0.0)),
            "f4_comms": pct(sp.get("f4", 0.0)),
            "outbox": pct(sp.get("outbox", 0.0)),
            "pipeline_other": pct(max(0.0, th.get("pipeline", 0.0) - sum(sp.get(k, 0.0) for k in ("f2", "range", "f3", "f4", "outbox")))),
            "main_status": pct(th.get("main", 0.0)),
            "metrics_http": pct(th.get("metrics", 0.0)),
        }
        return {
            "method": "per-thread user+system CPU from /proc/self/task (kernel accounting) grouped by the component "
                      "each thread runs, thread_time spans inside threads, os.times for the process",
            "wall_s": round(wall, 3),
            "process_cpu_s": round(total, 3),
            "cores_used": round(total / wall, 3),
            "percent_of_one_core": by,
            "onnx_inference_pct": pct(onnx),
            "runtime_pct": pct(runtime),
            "runtime_excl_source_replay_pct": pct(max(0.0, runtime - replay)),
            "threads_s": {k: round(v, 3) for k, v in th.items()},
            "spans_s": {k: round(v, 3) for k, v in sp.items()},
        }

    def _ground_truth_summary(self) -> dict | None:
        gt = self.ground_truth
        if gt is None:
            return None
        arts = {a["id"]: a for a in gt.artifacts}
        # reports: the latest version of every reported object, matched to the nearest artifact of its class
        radius = 2.0
        per_art: dict[int, list] = {}
        false_reports = []
        errors = []
        for oid, rep in self.report_latest.items():
            pos = np.asarray(rep.position, float)
            best, bd = None, radius
            for a in gt.artifacts:
                if a["cls"] != rep.label:
                    continue
                d = float(np.linalg.norm(pos - np.asarray(a["position"])))
                if d <= bd:
                    best, bd = a["id"], d
            if best is None:
                false_reports.append(oid)
            else:
                per_art.setdefault(best, []).append((oid, bd))
        rows = []
        for aid, reps in sorted(per_art.items()):
            reps.sort(key=lambda x: x[1])
            errors.append(reps[0][1])
            rows.append({"artifact": aid, "class": arts[aid]["name"], "reports": len(reps),
                         "error_m": round(reps[0][1], 3), "objects": [r[0] for r in reps]})
        seen = gt.seen_any
        st = self.stage
        f4_fp = len(false_reports) + sum(len(r) - 1 for r in per_art.values())
        return {
            "artifacts": len(arts),
            "seen_by_a_camera": sorted(seen),
            "in_inferred_frames": sorted(self.gt_inferred),
            "detected": sorted(self.gt_detected),
            "reported": sorted(per_art),
            "exactly_one_report": sorted(a for a, r in per_art.items() if len(r) == 1),
            "duplicates": {str(a): len(r) for a, r in per_art.items() if len(r) > 1},
            "missed_seen": sorted(set(seen) - set(per_art)),
            "false_reports": false_reports,
            "match_radius_m": radius,
            "median_error_m": round(float(np.median(errors)), 3) if errors else None,
            "p90_error_m": round(float(np.percentile(errors, 90)), 3) if errors else None,
            "per_artifact": rows,
            "false_positives_by_stage": {"f1": st["f1_fp"], "f2": st["f2_fp"], "f3": st["f3_fp"], "f4": f4_fp},
        }

    def _summary(self, cpu: dict, flushed, stuck) -> dict:
        sched = self.scheduler.summary()
        cams = {}
        for c in self.cameras:
            m = dict(sched["cameras"][c])
            ss = self.stream_stats.get(c, {})
            m["frames_received"] = ss.get("items", 0)
            m["frames_bad"] = ss.get("bad", 0)
            m["bad_reasons"] = ss.get("bad_reasons", {})
            m["stream_errors"] = ss.get("errors", 0)
            m["window"] = self.windows[c].stats()
            cams[c] = m
        rc = self.rate_cfg
        bar_gap = 1e3 * (rc.period_s + rc.tolerance_s)
        held = all(
            (m["achieved_hz"] or 0) >= rc.hz and (m["max_gap_ms"] or math.inf) <= bar_gap for m in cams.values() if m["inferences"] > 1
        )
        f2d = np.asarray(self.f2d_latency)
        dl = np.asarray(self.det_latency)
        objects = self.f3.objects
        outbox_counts = None
        try:
            from edge.outbox import Outbox

            with Outbox(self.outbox_path, jsonl_path=None) as ob:
                outbox_counts = ob.counts()
        except Exception as exc:  # the summary must still be written
            outbox_counts = {"error": str(exc)}
        streams = {}
        for r in self.runners:
            for s in r.streams:
                d = dict(self.stream_stats.get(s.info.name, {}))
                d.update({k: v for k, v in getattr(s, "stats", {}).items()})
                streams[s.info.name] = d
        src = [r.describe() for r in self.runners]
        mem = rss_bytes()
        cache_bytes = sum(int(d.get("cache_bytes", 0)) for d in src)
        st = self.stage
        summary = {
            "schema": "earlap-run-summary",
            "version": SUMMARY_VERSION,
            "started_utc": self.started_utc,
            "duration_s": round(time.monotonic() - self.t_run0, 3),
            "stopped_by": self._stop_reason,
            "config": self.config_path,
            "host": host_info(),
            "mode": self.mode,
            "rate_hz": rc.hz,
            "bar": {"min_rate_hz": rc.hz, "max_gap_ms": round(bar_gap, 3)},
            "guarantee": self.analysis.guarantee,
            "guarantee_held": bool(self.analysis.guarantee and sched["deadline_misses"] == 0),
            "bar_met_by_every_camera": bool(held),
            "deadline_misses": sched["deadline_misses"],
            "cameras": cams,
            "latency_ms": {
                "frame_to_detection": {"p50": _pct(f2d, 50), "p99": _pct(f2d, 99), "max": _pct(f2d, 100), "n": int(f2d.size)},
                "detector_run": {"p50": _pct(dl, 50), "p99": _pct(dl, 99), "max": _pct(dl, 100), "n": int(dl.size)},
            },
            "stages": {
                "frames_inferred": st["frames"],
                "f1_detections": st["f1"],
                "f2_kept": st["f2"],
                "f3_observations": st["f3"],
                "f3_objects": len(objects),
                "f4_reports": self.n_reports,
                "f4_objects_reported": len(self.report_latest),
            },
            "reconciler": {**self.f3.stats, "solver": "process" if self.solver is not None else "inline",
                           **({"solver_calls": self.solver.calls, "solver_fallbacks": self.solver.fallbacks} if self.solver else {})},
            "comms": {k: v for k, v in self.f4.stats.items()},
            "reports": {"committed_this_run": self.n_reports, "outbox": outbox_counts,
                        "outbox_path": str(self.outbox_path), "forwarder_flushed": flushed,
                        "forwarder": dict(self.forwarder.stats) if self.forwarder else None},
            "ground_truth": self._ground_truth_summary(),
            "cpu": self._cpu_summary(cpu),
            "memory": {"rss_bytes": mem.get("VmRSS"), "rss_anon_bytes": mem.get("RssAnon"), "rss_file_bytes": mem.get("RssFile"),
                       "peak_rss_bytes": mem.get("VmHWM"), "synthetic_cache_bytes": cache_bytes or None},
            "plan": self.analysis.to_dict(),
            "scheduler": {k: v for k, v in sched.items() if k != "cameras"},
            "detector": self.detector.describe(),
            "ladder": getattr(self, "ladder", None),
            "sources": src,
            "streams": streams,
            "errors": dict(self.errors),
            "stuck_streams": stuck,
        }
        return summary


def format_summary(s: dict) -> str:
    """A human-readable digest of summary.json."""
    lines = [f"run {s['duration_s']:.1f} s ({s['stopped_by']}), mode {s['mode']}, plan {s['plan']['plan']}, "
             f"guarantee {str(s['guarantee']).lower()}, held {str(s['guarantee_held']).lower()}, "
             f"deadline misses {s['deadline_misses']}"]
    lad, det = s.get("ladder"), s.get("detector") or {}
    if lad:
        cost = lad.get("map50_cost_points")
        lines.append(f"rung {lad['chosen']}: graph {lad['graph']}" + (f", val mAP50 {lad['map50']:.4f}" if lad.get("map50") is not None else "")
                     + (f" ({cost:.2f} points below the top rung)" if cost else "")
                     + f"; {len(lad['rungs'])} rung(s) tried" + (" (pinned)" if lad.get("pinned") else ""))
    if det.get("selection"):
        lines.append(f"detector: {det['selection'].get('chosen')} ({det.get('form')}): {det['selection'].get('reason')}; "
                     f"CPU {det['selection'].get('host')}")
    lines.append(f"{'camera':14s} {'Hz':>6s} {'max gap ms':>10s} {'inferences':>10s} {'extra':>5s} {'stalls':>6s} {'bad frames':>10s}")
    for c, m in s["cameras"].items():
        hz = m["achieved_hz"]
        gap = m["max_gap_ms"]
        lines.append(f"{c:14s} {hz if hz is not None else float('nan'):6.2f} {gap if gap is not None else float('nan'):10.1f} "
                     f"{m['inferences']:10d} {m['extra_inferences']:5d} {m['stalls']:6d} {m['frames_bad']:10d}")
    lat = s["latency_ms"]["frame_to_detection"]
    lines.append(f"frame-to-detection latency p50 {lat['p50']} ms, p99 {lat['p99']} ms; detector run p50 "
                 f"{s['latency_ms']['detector_run']['p50']} ms")
    st = s["stages"]
    lines.append(f"stages: f1 {st['f1_detections']} -> f2 {st['f2_kept']} -> f3 {st['f3_observations']} observations / "
                 f"{st['f3_objects']} objects -> f4 {st['f4_reports']} reports ({st['f4_objects_reported']} objects)")
    gt = s.get("ground_truth")
    if gt:
        lines.append(f"ground truth: {gt['artifacts']} artifacts, {len(gt['seen_by_a_camera'])} seen, {len(gt['reported'])} reported "
                     f"({len(gt['exactly_one_report'])} exactly once, {len(gt['duplicates'])} duplicated, "
                     f"{len(gt['false_reports'])} false), median error {gt['median_error_m']} m; FP by stage {gt['false_positives_by_stage']}")
    c = s["cpu"]
    lines.append(f"cpu: {c['cores_used']:.2f} cores; onnx inference {c['onnx_inference_pct']} % of one core, runtime "
                 f"{c['runtime_pct']} % (without source replay {c['runtime_excl_source_replay_pct']} %)")
    if s["errors"]:
        lines.append(f"counted errors: {s['errors']}")
    return "\n".join(lines)
