"""Assembling the daemon from ``daemon.yaml``: open and validate every part, in order, or nothing.

:class:`Assembly` is the part of :class:`edge.daemon.Daemon` that builds the runtime from its
config before anything runs: the output folder and logging, the rig, the bundle and the detector
of its first rung (with the classes mapped onto the artifact catalogue), the sources and their
streams (each camera from one source, all in the rig), the intake's buffers and the filter
pipeline, the outbox (or, on the detector computer of a split robot, the sender to the mapper),
the forwarder, ``/metrics``, the ROS 2 outputs, and a warm-up of every hot-path kernel. Everything
a user can get wrong fails here with one line; what was opened is released. The daemon itself
(:mod:`edge.daemon`) owns the plan, the threads and the shutdown.
"""

from __future__ import annotations

import logging

import numpy as np

from earlap.errors import UserError
from edge.config import resolve_path
from edge.intake import Intake, ScanBuffer
from edge.logutil import setup_logging
from edge.metrics import MetricsServer
from edge.rateplan import make_detector, rung_order, sample_frames

log = logging.getLogger("edge.daemon")

__all__ = ["Assembly"]


class Assembly:
    """Opening and closing the daemon's parts (module doc); mixed into :class:`edge.daemon.Daemon`,
    whose ``__init__`` sets the attributes these fill."""

    # -- open: everything that can fail for the user's reasons ----------------------------------
    def open(self) -> None:
        """Validate and open everything (see the module doc); on failure release what was opened."""
        try:
            self._open()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Release the detector, sources, solver process and metrics socket (run() does it itself at the end)."""
        for r in self.runners:
            r.close()
        if self.sender is not None:
            self.sender.close(linger_s=0.0)
        for part in (self.metrics, self.detector, self.solver, *self.outputs,
                     *(d for d in getattr(self, "fallbacks", {}).values() if d is not self.detector),
                     *(d for d in getattr(self, "batch_fallbacks", {}).values() if d is not getattr(self, "batch_detector", None)),
                     getattr(self, "batch_detector", None)):
            if part is not None:
                try:
                    part.close()
                except Exception:
                    pass

    def _open(self) -> None:
        cfg = self.cfg
        self._open_out_dir()
        setup_logging(cfg.logging.format, cfg.logging.level, self.out_dir / cfg.logging.file if cfg.logging.file else None)
        self._open_rig()
        self._open_bundle()
        self._open_sources()
        self._open_pipeline()
        if self.role == "detector":  # f3, f4, the outbox and the link are the mapper's
            from edge.obswire import make_sender

            self.sender = make_sender(cfg.split, cfg.filters.comms)  # split.transport: zmq or ros2
        else:
            self._open_outbox()
        if cfg.transport.enabled and self.role == "all":
            from edge.transport import Forwarder, ForwarderConfig

            fwd_cfg = ForwarderConfig(**cfg.transport.model_dump(exclude={"enabled", "flush_timeout_s"}))
            self.forwarder = Forwarder(self.outbox_path, fwd_cfg, base_dir=self.config_dir)
        if cfg.metrics.enabled:
            self.metrics = MetricsServer(self.snapshot, cfg.metrics.host, cfg.metrics.port)
        if cfg.ros2_outputs.enabled:
            from edge.ros2_outputs import Ros2Outputs

            self.outputs.append(Ros2Outputs(cfg.ros2_outputs, self))
        self._warm_up()
        self.opened = True
        log.info("opened: rig %s (%d cameras used: %s), bundle %s, sources %s", resolve_path(cfg.rig, self.config_dir),
                 len(self.cameras), ", ".join(self.cameras), self.bundle.root, ", ".join(r.name for r in self.runners))

    def _open_out_dir(self) -> None:
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            probe = self.out_dir / ".write-test"
            probe.write_text("")
            probe.unlink()
        except OSError as exc:
            raise UserError(f"--out {self.out_dir}: not a writable folder ({exc.strerror}); choose another") from None

    def _open_rig(self) -> None:
        from calib import load_rig

        cfg = self.cfg
        rig_path = resolve_path(cfg.rig, self.config_dir)
        self.rig = load_rig(rig_path)
        if cfg.cameras is not None:
            bad = [c for c in cfg.cameras if c not in self.rig.cameras]
            if bad:
                raise UserError(f"config: cameras {bad} are not in the rig {rig_path} (it has {', '.join(self.rig.cameras)}); fix cameras")

    def _open_bundle(self) -> None:
        """The bundle and the detector of its first rung (plan() may move down the ladder)."""
        from edge.bundle import load_bundle

        cfg = self.cfg
        bundle_path = resolve_path(cfg.bundle, self.config_dir)
        if not bundle_path.exists():
            if cfg.bundle == "pkg:edge/bundles/demo":
                raise UserError(f"the demo bundle {bundle_path} is not there (it is built from the trained demo model: "
                                "edge-export build ... --out edge/bundles/demo); or run edge run --config with bundle: DIR")
            raise UserError(f"bundle {bundle_path} does not exist; build one with edge-export build, or fix bundle in the config")
        self.bundle = load_bundle(bundle_path, verify=True)
        self.rungs = rung_order(self.bundle, cfg.detector.graph)
        self._adopt(self.make_detector(self.rungs[0][0]))

    def _open_sources(self) -> None:
        from edge.sources import make_loader

        cfg, rig = self.cfg, self.rig
        for i, scfg in enumerate(cfg.sources):
            cams_of = getattr(scfg, "camera", None)  # single-camera sources name theirs
            if cams_of is not None and cams_of not in rig.cameras:
                raise UserError(f"config: sources[{i}].camera {cams_of!r} is not in the rig (it has {', '.join(rig.cameras)})")
            runner = make_loader(scfg, rig, f"sources[{i}]", self.config_dir, progress=self.progress)()
            self.runners.append(runner)
            for s in runner.streams:
                if s.info.kind != "camera":
                    self.other_streams.append(s)
                    continue
                if s.info.name in self.camera_streams:
                    raise UserError(f"config: camera {s.info.name!r} comes from two sources (sources[{i}] and an earlier one); "
                                    "give each camera one source")
                if s.info.name not in rig.cameras:
                    raise UserError(f"config: sources[{i}] delivers camera {s.info.name!r}, which the rig does not have")
                if cfg.cameras is None or s.info.name in cfg.cameras:
                    self.camera_streams[s.info.name] = s
        if not self.camera_streams:
            raise UserError("config: no camera to run (the sources deliver none of the selected cameras)")
        self.cameras = [c for c in rig.cameras if c in self.camera_streams]  # scheduling order: the rig's order

    def _open_pipeline(self) -> None:
        """The intake's buffers and the filters."""
        from edge.color import ColorFilter
        from edge.comms import CommsFilter
        from edge.groundtruth import GroundTruthScore
        from edge.lidar import RangeFinder
        from edge.pipeline import Pipeline
        from edge.poses import PoseHistory
        from edge.reconciler import ProcessSolver, Reconciler
        from edge.window import FrameWindow

        cfg, rig = self.cfg, self.rig
        w, fr = cfg.window, cfg.filters.range
        windows = {c: FrameWindow(w.capacity, w.max_age_s) for c in self.cameras}
        poses = PoseHistory(cfg.poses.capacity, cfg.poses.max_gap_s, cfg.poses.max_extrapolation_s,
                            stall_s=cfg.poses.stall_s)
        scans = ScanBuffer(fr.scans_kept, stall_s=fr.lidar_stall_s)
        self.intake = Intake(windows, poses, scans, list(self.camera_streams.values()) + self.other_streams,
                             sharpness=w.sharpness, count=self.count, nice=cfg.threads.intake_nice)
        finders = {}
        if fr.enabled and rig.lidar is not None:
            for c in self.cameras:
                finders[c] = RangeFinder(rig, [c], estimator=fr.estimator, percentile=fr.percentile, bin_m=fr.bin_m,
                                         window_bins=fr.window_bins, cluster_frac=fr.cluster_frac, cluster_min=fr.cluster_min)
        if cfg.filters.reconciler_solver == "process":
            self.solver = ProcessSolver(cfg.threads.pipeline_nice)
        gt = next((r.ground_truth for r in self.runners if r.ground_truth is not None), None)
        self.gt_score = GroundTruthScore(gt) if gt is not None else None
        self.pipeline = Pipeline(rig, filters=cfg.filters, cls_map=self.cls_map, thr_cat=self.thr_cat, poses=poses,
                                 scans=scans, finders=finders, f2=ColorFilter(cfg.filters.color),
                                 f3=Reconciler(cfg.filters.reconciler, solver=self.solver), f4=CommsFilter(cfg.filters.comms),
                                 count=self.count, cpu=self.cpu, observer=self.gt_score, pose_wait_s=cfg.poses.wait_s)

    def _open_outbox(self) -> None:
        """An existing outbox is checked now (schema, integrity); a new one is created when the run
        starts (the pipeline thread opens its own connection), so a refused start leaves no empty
        database behind."""
        from edge.outbox import Outbox

        self.outbox_path = self.out_dir / self.cfg.outbox.path
        if self.outbox_path.exists():
            ob = Outbox(self.outbox_path, jsonl_path=None)
            self.outbox_counts_at_start = ob.counts()
            ob.close()
            return
        try:
            self.outbox_path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UserError(f"outbox {self.outbox_path}: cannot create its folder ({exc.strerror})") from None

    def make_detector(self, size, graph: str | None = None, batch: int | None = None, pin_reason: str | None = None):
        """The detector of one rung of the bundle, with the config's settings (``graph``: that key,
        ``pin_reason`` why; ``batch``: among the rung's graphs of that static batch)."""
        return make_detector(self.cfg, self.bundle.root, size, graph, batch, pin_reason)

    def _adopt(self, det) -> None:
        """Use ``det``: its classes mapped onto the artifact catalogue, its thresholds t_l."""
        from edge.artifacts import BY_NAME

        unknown = [n for n in det.names if n not in BY_NAME]
        if unknown:
            det.close()
            raise UserError(f"bundle {self.bundle.root}: classes {unknown} are not in the artifact catalogue (edge.artifacts: "
                            f"{', '.join(BY_NAME)}); the colour and size filters need catalogue classes")
        if self.detector is not None and self.detector is not det:
            self.detector.close()
        self.detector = det
        self.cls_map = np.array([BY_NAME[n].index for n in det.names], np.int64)
        self.thr_cat = np.ones(len(BY_NAME), np.float64)
        for i, n in enumerate(det.names):
            self.thr_cat[BY_NAME[n].index] = float(det.thresholds[i])
        if self.pipeline is not None:
            self.pipeline.set_classes(self.cls_map, self.thr_cat)

    def _warm_up(self) -> None:
        """Run every hot-path kernel once (numba loads its cache on the first call; that must not
        land in the measured run or stall the camera threads at start)."""
        from edge import warmup
        from edge.observation import make_observation
        from edge.size import size_score

        cam = self.rig.cameras[self.cameras[0]]
        m = cam.model
        warmup.sharpness(m.width, m.height, (self.cfg.window.sharpness,))
        bgr = np.full((m.height, m.width, 3), 90, np.uint8)
        for f in sample_frames(self.rig, self.cameras, 2):  # a writable and a read-only frame through the detector
            self.detector.detect([f])
        box = np.array([[m.width * 0.4, m.height * 0.4, m.width * 0.6, m.height * 0.6]])
        self.pipeline.f2.apply(bgr, box, np.array([0.9]), np.array([0]), self.thr_cat)
        finder = self.pipeline.finders.get(self.cameras[0])
        if finder is not None:
            pts = np.random.default_rng(0).normal(0, 5, (2048, 3)).astype(np.float32)
            finder.measure(pts, {self.cameras[0]: box})
        size_score(0, box[0], 5.0, m)
        make_observation(camera=cam.name, stamp=0.0, label=0, confidence=0.9, box=box[0], camera_model=m,
                         T_base_camera=cam.T_base_camera, T_world_base=np.eye(4))
