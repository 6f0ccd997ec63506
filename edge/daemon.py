"""The on-robot daemon: builds the runtime's parts from ``daemon.yaml`` and runs their threads.

::

    d = Daemon(load_config("daemon.yaml"), config_dir, out_dir, duration_s=60)
    d.open()              # everything a user can get wrong fails here, one line, nothing started
    analysis = d.plan()   # measures the ladder's rungs, prints the rate analysis; strict + infeasible -> UserError
    summary = d.run()     # threads up, status line, until duration / SIGINT / SIGTERM / sources end

The parts, each in its own module: the sensor intake (``edge.intake``: windows, poses, scans, one
thread per stream), the start-up rung and rate-plan choice (``edge.rateplan``), the scheduler
(``edge.scheduler``) and the detector (``edge.detector``) on the inference thread, the
thread-free filter pipeline f2 -> range -> size -> f3 -> f4 (``edge.pipeline``) on the pipeline
thread, the ground-truth score of a simulated run as the pipeline's observer
(``edge.groundtruth``), the live snapshot and ``summary.json`` (``edge.runreport``), the
forwarder (``edge.transport``) and ``/metrics`` (``edge.metrics``). Opening them in order from
the config (releasing what was opened when one fails) is ``edge.assembly``; this module owns the
plan, the threads' lifecycle, signals and the shutdown.

Threads: one per source stream, one inference thread (the scheduler and the detector;
onnxruntime's own intra-op threads, with spinning off), one pipeline thread (the scheduler never
waits for it; a bounded queue between them drops and counts if it ever falls behind), the
forwarder, the metrics server, and the main thread (status line, signals). Nothing in the hot
loops raises on one bad input: it is counted in ``errors`` and logged once per kind.
"""

from __future__ import annotations

import logging
import math
import queue
import signal
import sys
import threading
import time
from collections import deque
from datetime import datetime, timezone
from pathlib import Path

from earlap.atomic import atomic_write_json
from earlap.errors import UserError
from edge.assembly import Assembly
from edge.config import DaemonConfig
from edge.intake import Intake, lower_priority
from edge.logutil import ErrorCounts
from edge.metrics import CpuMeter, MetricsServer
from edge.rateplan import InfeasiblePlan, batch_maker, choose_rung, intake_load_for, nv12_conversion_ms, sample_frames
from edge.runreport import run_summary, snapshot, status_line
from edge.feasibility import PlanAnalysis
from edge.scheduler import MonotonicClock, Scheduler

log = logging.getLogger("edge.daemon")

__all__ = ["Daemon", "InfeasiblePlan"]


class Daemon(Assembly):
    """See the module doc; opening the parts from the config is :class:`edge.assembly.Assembly`. ``duration_s`` None: until a signal or the sources end."""

    def __init__(self, cfg: DaemonConfig, config_dir: Path, out_dir: Path, *, duration_s: float | None = None,
                 mode: str | None = None, status: bool | None = None, config_path: str | None = None,
                 progress: bool = True, install_signals: bool = True, role: str = "all"):
        if duration_s is not None and not (duration_s > 0 and math.isfinite(duration_s)):
            raise UserError(f"--duration must be a positive number of seconds, got {duration_s}")
        if role not in ("all", "detector"):
            raise UserError(f"--role {role!r}: the daemon runs 'all' or 'detector' (a mapper is edge.mapper)")
        self.role = role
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
        self.errors = ErrorCounts(log)
        self.opened = False
        self.stop_reason = "duration"
        # opened by open()
        self.rig = self.bundle = self.detector = None
        self.rungs: list = []
        self.runners: list = []
        self.camera_streams: dict[str, object] = {}
        self.other_streams: list = []
        self.cameras: list[str] = []
        self.intake: Intake | None = None
        self.pipeline = None
        self.gt_score = None
        self.solver = None
        self.forwarder = None
        self.sender = None  # role detector: edge.obswire.ObservationSender to the mapper
        self.metrics: MetricsServer | None = None
        self.outputs: list = []  # result publishers (edge.ros2_outputs): reports(), detections(), start(), close()
        self.outbox_path: Path | None = None
        self.outbox_counts_at_start: dict = {}
        # decided by plan()
        self.analysis: PlanAnalysis | None = None
        self.rate_cfg = cfg.rate
        self.ladder: dict | None = None
        self.governor = None  # edge.governor.RungGovernor when lower rungs are open to step down to
        self.batch_detector = None  # the rung's batch-N graph, when the batch plan runs on one
        self.fallbacks: dict[str, object] = {}  # rung name -> its detector (the chosen one included)
        self.batch_fallbacks: dict[str, object] = {}  # rung name -> its batch-N detector (a batch plan's)
        self._governor_warned = False
        # the run's own state
        self.scheduler: Scheduler | None = None
        self.cpu = CpuMeter()
        self.t_run0: float | None = None
        self.started_utc: str | None = None
        self.last_latency_ms: float | None = None
        self.f2d_latency: deque[float] = deque(maxlen=200000)
        self.det_latency: deque[float] = deque(maxlen=200000)
        self.pipe_q: queue.Queue = queue.Queue(maxsize=256)
        self._inference_done = threading.Event()

    def count(self, kind: str, n: int = 1, detail: str | None = None) -> None:
        """Count an error of ``kind`` (the first of a kind is logged with ``detail``)."""
        self.errors.count(kind, n, detail)

    # -- plan -----------------------------------------------------------------------------------
    def plan(self, echo=print) -> PlanAnalysis:
        """Choose the rung and the rate plan (``edge.rateplan.choose_rung``), printed with ``echo``.
        Strict mode refuses (:class:`InfeasiblePlan`) when no rung fits."""
        rc = self.cfg.rate
        conv_ms = self._conversion_ms()  # what the daemon adds per inference (NV12 -> BGR for the synthetic rig)
        self.rate_cfg = rc.model_copy(update={"overhead_ms": rc.overhead_ms + conv_ms})
        echo(f"rate plan: conversion {conv_ms:.2f} ms + allowance {rc.overhead_ms:.2f} ms per inference; "
             f"{len(self.rungs)} rung(s) in {self.bundle.root}")
        streams = self.camera_streams
        load = intake_load_for(self.rig, self.cameras, self.cfg,
                               rates={c: s.info.rate_hz for c, s in streams.items() if s.info.rate_hz},
                               formats={c: s.info.pixel_format for c, s in streams.items()})
        try:
            choice = choose_rung(self.rungs, self.detector, self.make_detector,
                                 sample_frames(self.rig, self.cameras, len(self.cameras)), self.rate_cfg, self.mode,
                                 pinned=self.cfg.detector.graph is not None, echo=echo, load=load,
                                 make_batch_detector=batch_maker(self.cfg, self.bundle))
        except InfeasiblePlan as exc:  # the closest rung is kept (and released by close())
            self._adopt(exc.choice.detector)
            self.batch_detector = exc.choice.batch_detector
            self.analysis, self.ladder = exc.choice.analysis, exc.choice.ladder
            raise
        self._adopt(choice.detector)
        self.batch_detector = choice.batch_detector
        self.analysis, self.ladder = choice.analysis, choice.ladder
        self._open_fallbacks(choice.size, echo)
        return self.analysis

    def _open_fallbacks(self, size, echo) -> None:
        """The rungs below the chosen one, opened now (not in the run, where opening and timing a
        graph would take the inference's cores), for :class:`edge.governor.RungGovernor`."""
        rc, a = self.cfg.rate, self.analysis
        lower = [s for s, _ in self.rungs if s[0] * s[1] < size[0] * size[1]]
        if not (rc.step_down and a.feasible and lower) or self.cfg.detector.graph is not None:
            return
        from edge.governor import RungGovernor

        names = [f"{size[0]}x{size[1]}"]
        self.fallbacks = {names[0]: self.detector}
        top, btop = self.detector.graph, None if self.batch_detector is None else self.batch_detector.graph
        if btop is not None:
            self.batch_fallbacks = {names[0]: self.batch_detector}

        def same_form(s, like):  # the form that was fastest here is the one to run below (no timing run for it)
            return [k for k, g in self.bundle.graphs_at(s).items() if g.target == like.target and g.batch == like.batch
                    and (g.form or g.precision) == (like.form or like.precision)]

        for s in lower:
            why = f"the form of the rung above ({top.form or top.precision}), for stepping down"
            same = same_form(s, top)
            det = self.make_detector(s, same[0], pin_reason=why) if same else self.make_detector(s)
            bdet = None
            if btop is not None:
                # a batch plan steps to the lower rung's batch-N graph; a rung without one cannot run
                # the plan the governor's allowed time is for, so the ladder ends above it
                from edge.graphselect import batches_at

                if btop.batch not in batches_at(self.bundle, s):
                    det.close()
                    break
                bsame = same_form(s, btop)
                # no graph of the same form: the host's own choice among the rung's batch-N graphs, as at start-up
                bdet = self.make_detector(s, bsame[0], pin_reason=f"the batch-{btop.batch} form of the rung above, "
                                          "for stepping down") if bsame else self.make_detector(s, batch=btop.batch)
            if list(det.names) != list(self.detector.names) or (bdet is not None and list(bdet.names) != list(det.names)):
                det.close()  # one bundle, one model: cannot differ, but a swap must not remap
                if bdet is not None:
                    bdet.close()
                break
            name = f"{s[0]}x{s[1]}"
            self.fallbacks[name] = det
            if bdet is not None:
                self.batch_fallbacks[name] = bdet
            names.append(name)
        opt = a.plan
        allowed = opt.budget_s / opt.runs_per_period - opt.overhead_s
        self.governor = RungGovernor(names, allowed, window=rc.step_down_window, strikes=rc.step_down_strikes,
                                     probation=rc.step_down_probation)
        what = "batches" if btop is not None else "runs"
        if len(names) < 2:
            echo(f"step-down: no rung below {names[0]} can run this plan (its batch-{btop.batch} graphs are missing); "
                 "the run is watched, not stepped" if btop is not None else
                 f"step-down: no rung below {names[0]} opened; the run is watched, not stepped")
            return

        def graphs(n):
            return self.fallbacks[n].graph_key + (f" + {self.batch_fallbacks[n].graph_key}" if btop is not None else "")

        echo(f"step-down: if a block of {rc.step_down_window} {what} has its p95 above {1e3 * allowed:.1f} ms "
             f"{rc.step_down_strikes} times in a row (once, in a rung's first {rc.step_down_probation} blocks), the detector steps to "
             + ", then ".join(f"{n} ({graphs(n)})" for n in names[1:]))

    def _conversion_ms(self) -> float:
        if not any(s.info.pixel_format == "nv12" for s in self.camera_streams.values()):
            return 0.0
        m = self.rig.cameras[self.cameras[0]].model
        return nv12_conversion_ms(m.width, m.height)

    # -- the inference thread -------------------------------------------------------------------
    def detect(self, cams: list[str], wframes: list) -> list:
        """The scheduler's detector call: window frames -> BGR -> Detector -> Detections."""
        from edge.types import Frame

        cpu = self.cpu
        t0 = time.thread_time()
        frames = []
        for c, wf in zip(cams, wframes):
            cf = wf.image
            try:
                bgr = cf.to_bgr()
            except Exception as exc:  # cv2.error on a frame that passed the checks: count it
                self.count("convert_failed", detail=str(exc))
                bgr = None
            frames.append(Frame(c, bgr, float(cf.stamp), int(cf.seq), float(wf.sharpness), float(wf.brightness)))
        t1 = time.thread_time()
        bd = self.batch_detector
        # the batch plan's runs on the batch graph (fewer frames when a camera stalls: padded, the
        # cost the plan measured); an extra slot's single frame on the batch-1 graph
        det = bd if bd is not None and len(frames) > 1 else self.detector
        res = det.detect(frames, skip_bad=True)
        t2 = time.thread_time()
        tm = det.last_timing
        pre, post = tm.get("pre_cpu_ms", 0.0) / 1e3, tm.get("post_cpu_ms", 0.0) / 1e3
        cpu.add("convert", t1 - t0)
        cpu.add("detector.pre", pre)
        cpu.add("detector.post", post)
        cpu.add("detector.onnx_caller", max(0.0, (t2 - t1) - pre - post))
        self.last_latency_ms = tm.get("pre_ms", 0) + tm.get("infer_ms", 0) + tm.get("post_ms", 0)
        self.det_latency.append(self.last_latency_ms)
        gov = self.governor
        if gov is not None and len(frames) == self.analysis.plan.frames_per_run:
            nxt = gov.observe(self.last_latency_ms / 1e3, time.monotonic() - (self.t_run0 or 0.0))
            if nxt is not None:
                step = gov.steps[-1]
                self.detector = self.fallbacks[nxt]  # same model and classes: the pipeline's class map holds
                if self.batch_detector is not None:
                    self.batch_detector = self.batch_fallbacks[nxt]
                log.warning("detector: run p95 %.1f ms above the allowed %.1f ms for %d block(s) of %d runs: stepped down "
                            "from rung %s to %s (%s)", step.p95_ms, step.allowed_ms, 1 if step.probation else gov.strikes, gov.window,
                            step.from_rung, step.to_rung, self.detector.graph_key)
            elif gov.exhausted and not self._governor_warned:
                self._governor_warned = True
                log.warning("detector: run p95 above the allowed %.1f ms on the lowest rung %s: nothing left to step "
                            "down to (the deadline misses in the summary say what it cost)", 1e3 * gov.allowed_s, gov.current)
        return res

    def on_result(self, cam, wframe, dets, t_start, t_done, kind) -> None:
        """The scheduler's hand-over of one camera's detections to the pipeline thread."""
        if dets is not None and len(dets) > 0:
            self.scheduler.mark_interest(cam, t_done)
        try:
            self.pipe_q.put_nowait((cam, wframe, dets, t_done))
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
            self.stop_reason = "error"
        finally:
            self.cpu.finish()

    # -- the pipeline thread --------------------------------------------------------------------
    def _pipeline_thread(self) -> None:
        from edge.outbox import Outbox

        self.cpu.register("pipeline")
        # the pipeline yields the CPU to the inference thread when both want it (Linux: nice is per thread)
        lower_priority(self.cfg.threads.pipeline_nice)
        ob = None
        if self.sender is None:
            try:
                ob = Outbox(self.outbox_path, jsonl_path="auto" if self.cfg.outbox.jsonl else None)
            except Exception as exc:  # the outbox is where reports become real: without it, stop
                log.error("pipeline: cannot open the outbox %s (%s); stopping", self.outbox_path, exc)
                self.count("outbox_failed", detail=str(exc))
                self.stop_reason = "error"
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
                    cam, wframe, dets, t_done = item
                    self.f2d_latency.append(1e3 * (t_done - wframe.image.arrival))
                    try:
                        if self.sender is not None:  # role detector: the observations go to the mapper
                            self.sender.send(self.pipeline.observe(cam, wframe, dets))
                        else:
                            self.pipeline.process(cam, wframe, dets)
                    except Exception:  # a bug on one detection must not stop the pipeline
                        log.exception("pipeline: processing a detection failed")
                        self.count("pipeline_error")
                    for o in self.outputs:
                        o.detections(cam, wframe, dets)
                if ob is not None and time.monotonic() >= next_poll:
                    self._commit(ob, force=False)
                    next_poll = time.monotonic() + 0.5
            if ob is not None:
                self._commit(ob, force=True)
        finally:
            if ob is not None:
                ob.close()
            self.cpu.finish()

    def _commit(self, ob, force: bool) -> None:
        try:
            reports = self.pipeline.commit(ob, force=force)
            if reports and self.forwarder is not None:
                self.forwarder.wake()
        except Exception:  # the reports stay unsaved and are committed at the next poll
            log.exception("pipeline: committing reports failed")
            self.count("outbox_commit_failed")
            return
        for o in self.outputs:
            o.reports(reports)

    # -- live state -----------------------------------------------------------------------------
    def snapshot(self) -> dict:
        """Live state for the status line, /metrics and /health (``edge.runreport.snapshot``)."""
        return snapshot(self)

    def status_line(self) -> str:
        return status_line(self.snapshot())

    # -- run ------------------------------------------------------------------------------------
    def run(self) -> dict:
        if not self.opened:
            self.open()
        if self.analysis is None:
            self.plan(echo=lambda line: log.info("%s", line))
        self.cpu.reset()
        self.t_run0 = time.monotonic()
        self.started_utc = datetime.now(timezone.utc).isoformat(timespec="seconds")
        intake = self.intake
        self.scheduler = Scheduler(self.cameras, intake.windows, self.detect, self.analysis, self.rate_cfg,
                                   last_arrival=intake.last_arrival.get, clock=MonotonicClock(self.stop_event),
                                   on_result=self.on_result)
        old_handlers = {}
        if self.install_signals and threading.current_thread() is threading.main_thread():
            def on_signal(signum, frame):
                self.stop_reason = signal.Signals(signum).name
                self.stop_event.set()

            for sig in (signal.SIGINT, signal.SIGTERM):
                old_handlers[sig] = signal.signal(sig, on_signal)
        self.cpu.register("main")
        threads: list = []
        inf = pipe = None
        try:
            if self.metrics is not None:
                self.metrics.start(self.cpu)
                log.info("metrics on %s/metrics and %s/health", self.metrics.url, self.metrics.url)
            if self.forwarder is not None:
                self.forwarder.start()
            for o in self.outputs:
                o.start()
            for r in self.runners:
                r.start()
            threads = intake.start(list(self.camera_streams.values()) + self.other_streams, self.stop_event, self.cpu)
            pipe = threading.Thread(target=self._pipeline_thread, name="pipeline", daemon=True)
            pipe.start()
            # the cameras' first frames before the first slot (the table starts when one arrived)
            t_wait = time.monotonic() + 5.0
            while not self.stop_event.is_set() and time.monotonic() < t_wait and not intake.first_arrival():
                time.sleep(0.01)
            self.scheduler.start()
            inf = threading.Thread(target=self._inference_thread, name="inference", daemon=True)
            inf.start()
            self._main_loop()
        finally:
            self.stop_event.set()
            summary = self._shutdown(threads, inf, pipe)
            for sig, h in old_handlers.items():
                signal.signal(sig, h)
        return summary

    def _main_loop(self) -> None:
        interval = self.cfg.status.interval_s
        next_status = time.monotonic() + interval
        next_log = time.monotonic() + 10.0
        tty = sys.stderr.isatty()
        end = self.t_run0 + self.duration_s if self.duration_s else math.inf
        while not self.stop_event.is_set():
            now = time.monotonic()
            if now >= end:
                self.stop_reason = "duration"
                break
            if self.intake.cameras_ended(self.camera_streams):
                self.stop_reason = "sources ended"
                log.info("every camera stream ended: stopping")
                break
            if self.status_enabled and now >= next_status:
                line = self.status_line()
                sys.stderr.write("\r\x1b[2K" + line if tty else line + "\n")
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
        log.info("stopping (%s)", self.stop_reason)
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
        self.intake.scans.close()  # a pipeline waiting for a scan that no stream will deliver now
        self.intake.poses.close()  # ... or for a pose
        if pipe is not None:
            pipe.join(timeout=60)
        flushed = None
        if self.forwarder is not None:
            flushed = self.forwarder.stop(flush_timeout_s=self.cfg.transport.flush_timeout_s)
        if self.sender is not None:  # the end message: the mapper commits what f4 holds and stops
            self.sender.close(frames=self.pipeline.counts.frames)
        for o in self.outputs:  # before the summary: it records what they published, all of it
            o.close()
        summary = run_summary(self, self.cpu.snapshot(), flushed, stuck)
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
        for det in [*self.fallbacks.values(), self.batch_detector]:
            if det is not None and det is not self.detector:
                det.close()
        if self.solver is not None:
            self.solver.close()
        atomic_write_json(self.out_dir / "summary.json", summary)
        log.info("summary written to %s", self.out_dir / "summary.json")
        return summary
