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
