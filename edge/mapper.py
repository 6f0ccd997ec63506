"""The mapper computer of a split robot: observations in, f3 and f4, reports into the outbox.

:class:`Mapper` takes the observations the detector computer sends from a receiver
(:func:`edge.obswire.make_receiver`: a ZeroMQ PULL socket, or a ROS 2 subscription of
:mod:`edge.obsros2`), decodes each one, runs it through :meth:`edge.pipeline.Pipeline.reconcile`
(f3, the f4 offer with the crop that came with it), commits f4's reports to the outbox every
``commit_interval_s`` (and wakes the forwarder, when there is one), and on the detector's end
message (or :meth:`stop`) commits everything f4 still holds and returns. Thread-free: the caller
owns the loop (``run``) and the process. A message that does not decode is counted
(``bad_messages``) and logged, never fatal. Observations that never arrived are counted too
(``lost``): a gap in the sender's numbers ``n``, and at the end message the shortfall against the
number it says it sent; ``restarts`` counts a sender whose numbers began again (a new detector
run) and ``first_number`` is the first ``n`` received (above 1: the mapper joined late).
"""

from __future__ import annotations

import logging
import threading
import time

from edge.obswire import decode_numbered

__all__ = ["Mapper", "mapper_pipeline", "run_mapper"]

log = logging.getLogger(__name__)


class Mapper:
    """``source``: a receiver (``receive(timeout_s) -> [frames]``, ``describe()``, ``close()``), or
    a ZeroMQ endpoint string (then a :class:`~edge.obswire.ZmqObservationReceiver` bound to it)."""

    def __init__(self, source, pipeline, outbox, *, forwarder=None, commit_interval_s: float = 0.5,
                 hwm: int = 10000):
        if isinstance(source, str):
            from edge.obswire import ZmqObservationReceiver

            source = ZmqObservationReceiver(source, hwm)
        self.receiver = source
        self.pipeline = pipeline
        self.outbox = outbox
        self.forwarder = forwarder
        self.commit_interval_s = float(commit_interval_s)
        self.stats = {"observations": 0, "bad_messages": 0, "reports": 0, "lost": 0, "restarts": 0,
                      "first_number": None}
        self.ended: dict | None = None
        self._last_n: int | None = None
        self._stop = threading.Event()

    def stop(self) -> None:
        self._stop.set()

    def _commit(self, force: bool = False) -> None:
        written = self.pipeline.commit(self.outbox, force=force)
        self.stats["reports"] += len(written)
        if written and self.forwarder is not None:
            self.forwarder.wake()

    def _number(self, n: int | None) -> None:
        """Account for the sender's number ``n`` of an observation that arrived."""
        if n is None:
            return
        st = self.stats
        if st["first_number"] is None:
            st["first_number"] = n
        last = self._last_n
        if last is not None and n > last + 1:
            if not st["lost"]:
                log.warning("mapper: observations %d..%d never arrived (counted as lost; further gaps are counted, "
                            "not logged)", last + 1, n - 1)
            st["lost"] += n - last - 1
        elif last is not None and n <= last:
            st["restarts"] += 1
            log.warning("mapper: the sender's numbers began again at %d after %d (a new detector run)", n, last)
        self._last_n = n

    def _end(self, msg: dict) -> None:
        self.ended = msg
        sent = msg.get("observations")
        if isinstance(sent, int) and self._last_n is not None and sent > self._last_n:
            self.stats["lost"] += sent - self._last_n
            log.warning("mapper: the detector sent %d observations, the last received was number %d (counted as lost)",
                        sent, self._last_n)
        elif isinstance(sent, int) and self._last_n is None and self.stats["observations"] == 0 and sent > 0:
            self.stats["lost"] += sent  # none of them arrived
        self._stop.set()

    def run(self, duration_s: float | None = None) -> dict:
        """Receive until the detector's end message, :meth:`stop` or ``duration_s``; returns the
        end message's dict (None when stopped otherwise). Everything f4 holds is committed at the end."""
        deadline = None if not duration_s else time.monotonic() + duration_s
        next_commit = time.monotonic() + self.commit_interval_s
        try:
            while not self._stop.is_set() and (deadline is None or time.monotonic() < deadline):
                for frames in self.receiver.receive(0.05):
                    try:
                        msg, n = decode_numbered(frames)
                    except ValueError as exc:
                        self.stats["bad_messages"] += 1
                        log.warning("mapper: ignoring a message that does not decode (%s)", exc)
                        continue
                    if isinstance(msg, dict):
                        self._end(msg)
                        break
                    self._number(n)
                    self.stats["observations"] += 1
                    self.pipeline.reconcile([(msg, None)])
                if time.monotonic() >= next_commit:
                    self._commit()
                    next_commit = time.monotonic() + self.commit_interval_s
        finally:
            self._commit(force=True)
        return self.ended

    def close(self) -> None:
        self.receiver.close()


def mapper_pipeline(cfg, rig, count, solver=None):
    """The mapper's half of the pipeline for ``cfg`` (a DaemonConfig): f3 and f4 only (no
    detector, poses, scans or f2: the observations come with all of that done)."""
    import numpy as np

    from edge.comms import CommsFilter
    from edge.pipeline import Pipeline
    from edge.reconciler import Reconciler

    return Pipeline(rig, filters=cfg.filters, cls_map=np.zeros(0, np.int64), thr_cat=np.zeros(0), poses=None,
                    scans=None, finders={}, f2=None, f3=Reconciler(cfg.filters.reconciler, solver=solver),
                    f4=CommsFilter(cfg.filters.comms), count=count)


def run_mapper(cfg, config_dir, out_dir, *, duration_s: float | None = None, install_signals: bool = True) -> dict:
    """``edge run --role mapper``: f3, f4, the outbox and the forwarder of ``cfg`` (a DaemonConfig)
    around a :class:`Mapper` on ``cfg.split`` (its transport's receiver), until the detector's end
    message, a signal or ``duration_s``; writes ``out_dir/summary.json`` and returns it."""
    import signal
    from datetime import datetime, timezone
    from pathlib import Path

    from earlap.atomic import atomic_write_json
    from edge.config import resolve_path
    from edge.logutil import ErrorCounts, setup_logging
    from edge.obswire import make_receiver
    from edge.outbox import Outbox
    from edge.reconciler import ProcessSolver
    from edge.runreport import link_summary
    from edge.transport import Forwarder, ForwarderConfig

    from calib import load_rig

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    setup_logging(cfg.logging.format, cfg.logging.level, out_dir / cfg.logging.file if cfg.logging.file else None)
    rig = load_rig(resolve_path(cfg.rig, Path(config_dir)))
    errors = ErrorCounts(log)
    receiver = make_receiver(cfg.split)  # before anything else starts: a bad endpoint or topic is one line
    solver = fw = None
    try:
        solver = ProcessSolver(cfg.threads.pipeline_nice) if cfg.filters.reconciler_solver == "process" else None
        pipe = mapper_pipeline(cfg, rig, errors.count, solver)
        outbox_path = out_dir / cfg.outbox.path
        if cfg.transport.enabled:
            fwd = ForwarderConfig(**cfg.transport.model_dump(exclude={"enabled", "flush_timeout_s"}))
            fw = Forwarder(outbox_path, fwd, base_dir=config_dir)
    except BaseException:
        receiver.close()
        if solver is not None:
            solver.close()
        raise
    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    t0 = time.monotonic()
    ob = Outbox(outbox_path, jsonl_path="auto" if cfg.outbox.jsonl else None)
    m = None
    old = {}
    try:
        m = Mapper(receiver, pipe, ob, forwarder=fw, commit_interval_s=cfg.split.commit_interval_s)
        if install_signals:
            def _on_signal(signum, frame):
                log.info("signal %d: stopping", signum)
                m.stop()

            old = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        if fw is not None:
            fw.start()
        log.info("mapper: receiving observations over %s", receiver.describe())
        end = m.run(duration_s=duration_s)
        counts = ob.counts()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        receiver.close()
        ob.close()
    flushed = fw.stop(flush_timeout_s=cfg.transport.flush_timeout_s) if fw is not None else None
    if solver is not None:
        solver.close()
    c = pipe.counts
    summary = {
        "schema": "earlap-run-summary", "version": 1, "role": "mapper", "started_utc": started,
        "duration_s": round(time.monotonic() - t0, 3), "stopped_by": "detector_end" if end else "signal_or_duration",
        "split": {**receiver.describe(), **m.stats, "end": end},
        "stages": {"f3_observations": c.f3, "f3_objects": len(pipe.f3.objects), "f4_reports": c.reports,
                   "f4_objects_reported": len(pipe.latest)},
        "reconciler": dict(pipe.f3.stats), "comms": dict(pipe.f4.stats),
        "reports": {"committed_this_run": c.reports, "outbox": counts, "outbox_path": str(outbox_path),
                    "forwarder_flushed": flushed, "forwarder": dict(fw.stats) if fw else None,
                    "link": link_summary(fw)},
        "errors": errors.snapshot(),
    }
    atomic_write_json(out_dir / "summary.json", summary)
    return summary
