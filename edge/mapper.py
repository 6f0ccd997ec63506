"""The mapper computer of a split robot: observations in, f3 and f4, reports into the outbox.

:class:`Mapper` binds a ZeroMQ PULL socket (:mod:`edge.obswire`), decodes each observation the
detector computer sends, runs it through :meth:`edge.pipeline.Pipeline.reconcile` (f3, the f4
offer with the crop that came with it), commits f4's reports to the outbox every
``commit_interval_s`` (and wakes the forwarder, when there is one), and on the detector's end
message (or :meth:`stop`) commits everything f4 still holds and returns. Thread-free: the caller
owns the loop (``run``) and the process. A message that does not decode is counted
(``bad_messages``) and logged, never fatal.
"""

from __future__ import annotations

import logging
import threading
import time

import zmq

from edge.obswire import decode_message

__all__ = ["Mapper"]

log = logging.getLogger(__name__)


class Mapper:
    def __init__(self, endpoint: str, pipeline, outbox, *, forwarder=None, commit_interval_s: float = 0.5,
                 hwm: int = 10000):
        self.endpoint = endpoint
        self.pipeline = pipeline
        self.outbox = outbox
        self.forwarder = forwarder
        self.commit_interval_s = float(commit_interval_s)
        self.stats = {"observations": 0, "bad_messages": 0, "reports": 0}
        self.ended: dict | None = None
        self._stop = threading.Event()
        self._ctx = zmq.Context()
        self._sock = self._ctx.socket(zmq.PULL)
        self._sock.setsockopt(zmq.LINGER, 0)
        self._sock.setsockopt(zmq.RCVHWM, int(hwm))
        try:
            self._sock.bind(endpoint)
        except zmq.ZMQError as exc:
            self.close()
            from earlap.errors import UserError

            raise UserError(f"mapper endpoint {endpoint}: {exc}; give a free endpoint such as tcp://0.0.0.0:5600") from None

    def stop(self) -> None:
        self._stop.set()

    def _commit(self, force: bool = False) -> None:
        written = self.pipeline.commit(self.outbox, force=force)
        self.stats["reports"] += len(written)
        if written and self.forwarder is not None:
            self.forwarder.wake()

    def run(self, duration_s: float | None = None) -> dict:
        """Receive until the detector's end message, :meth:`stop` or ``duration_s``; returns the
        end message's dict (None when stopped otherwise). Everything f4 holds is committed at the end."""
        deadline = None if not duration_s else time.monotonic() + duration_s
        next_commit = time.monotonic() + self.commit_interval_s
        try:
            while not self._stop.is_set() and (deadline is None or time.monotonic() < deadline):
                if self._sock.poll(50, zmq.POLLIN):
                    while True:
                        try:
                            frames = self._sock.recv_multipart(flags=zmq.NOBLOCK)
                        except zmq.Again:
                            break
                        try:
                            msg = decode_message(frames)
                        except ValueError as exc:
                            self.stats["bad_messages"] += 1
                            log.warning("mapper: ignoring a message that does not decode (%s)", exc)
                            continue
                        if isinstance(msg, dict):
                            self.ended = msg
                            self._stop.set()
                            break
                        self.stats["observations"] += 1
                        self.pipeline.reconcile([(msg, None)])
                if time.monotonic() >= next_commit:
                    self._commit()
                    next_commit = time.monotonic() + self.commit_interval_s
        finally:
            self._commit(force=True)
        return self.ended

    def close(self) -> None:
        self._sock.close(linger=0)
        self._ctx.term()


def run_mapper(cfg, config_dir, out_dir, *, duration_s: float | None = None, install_signals: bool = True) -> dict:
    """``edge run --role mapper``: f3, f4, the outbox and the forwarder of ``cfg`` (a DaemonConfig)
    around a :class:`Mapper` on ``cfg.split.endpoint``, until the detector's end message, a
    signal or ``duration_s``; writes ``out_dir/summary.json`` and returns it."""
    import signal
    from datetime import datetime, timezone
    from pathlib import Path

    import numpy as np

    from earlap.atomic import atomic_write_json
    from edge.comms import CommsFilter
    from edge.config import resolve_path
    from edge.logutil import ErrorCounts, setup_logging
    from edge.outbox import Outbox
    from edge.pipeline import Pipeline
    from edge.reconciler import ProcessSolver, Reconciler
    from edge.runreport import link_summary
    from edge.transport import Forwarder, ForwarderConfig

    from calib import load_rig

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    setup_logging(cfg.logging.format, cfg.logging.level, out_dir / cfg.logging.file if cfg.logging.file else None)
    rig = load_rig(resolve_path(cfg.rig, Path(config_dir)))
    errors = ErrorCounts(log)
    solver = ProcessSolver(cfg.threads.pipeline_nice) if cfg.filters.reconciler_solver == "process" else None
    pipe = Pipeline(rig, filters=cfg.filters, cls_map=np.zeros(0, np.int64), thr_cat=np.zeros(0), poses=None,
                    scans=None, finders={}, f2=None, f3=Reconciler(cfg.filters.reconciler, solver=solver),
                    f4=CommsFilter(cfg.filters.comms), count=errors.count)
    outbox_path = out_dir / cfg.outbox.path
    fw = None
    if cfg.transport.enabled:
        fwd = ForwarderConfig(**cfg.transport.model_dump(exclude={"enabled", "flush_timeout_s"}))
        fw = Forwarder(outbox_path, fwd, base_dir=config_dir)
    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    t0 = time.monotonic()
    ob = Outbox(outbox_path, jsonl_path="auto" if cfg.outbox.jsonl else None)
    m = None
    old = {}
    try:
        m = Mapper(cfg.split.endpoint, pipe, ob, forwarder=fw, commit_interval_s=cfg.split.commit_interval_s,
                   hwm=cfg.split.hwm)
        if install_signals:
            def _on_signal(signum, frame):
                log.info("signal %d: stopping", signum)
                m.stop()

            old = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        if fw is not None:
            fw.start()
        log.info("mapper: receiving observations on %s", cfg.split.endpoint)
        end = m.run(duration_s=duration_s)
        counts = ob.counts()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if m is not None:
            m.close()
        ob.close()
    flushed = fw.stop(flush_timeout_s=cfg.transport.flush_timeout_s) if fw is not None else None
    if solver is not None:
        solver.close()
    c = pipe.counts
    summary = {
        "schema": "earlap-run-summary", "version": 1, "role": "mapper", "started_utc": started,
        "duration_s": round(time.monotonic() - t0, 3), "stopped_by": "detector_end" if end else "signal_or_duration",
        "split": {"endpoint": cfg.split.endpoint, **m.stats, "end": end},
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
