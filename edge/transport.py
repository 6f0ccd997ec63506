"""Reports from the outbox to the base station over ZeroMQ, with acknowledgements.

**Pattern: DEALER (robot) -> ROUTER (base).** Why not REQ/REP: REQ is a strict send/recv
lock-step; one lost reply wedges the socket until it is closed and reopened, and only one report
can be in flight per round trip, which on a mesh link with 100s of ms of latency caps the rate.
DEALER/ROUTER is asynchronous: up to ``window`` reports are in flight, acknowledgements are
matched by (robot id, object id, version), and we keep the reliability logic ourselves:

* ``ZMQ_IMMEDIATE``: the DEALER queues only to a completed connection, so while the link is down
  a send fails at once (``zmq.Again``) instead of piling stale copies into ZeroMQ's queue; the
  reports simply stay ``pending`` in the outbox (the outbox is the queue, not ZeroMQ).
* ZMTP heartbeats (``heartbeat_ivl_s``/``heartbeat_timeout_s``) detect a dead peer on a link that
  dropped without a TCP reset; ZeroMQ reconnects by itself (``reconnect_ivl_s`` .. ``_max_s``).
* A report not acknowledged within ``ack_timeout_s`` resets the socket (closed with linger 0 and
  reopened, the "lazy pirate" recovery) and everything in flight becomes pending again.
* A report is marked delivered only when its acknowledgement arrives. On reconnect the forwarder
  sends again by priority (highest first, the outbox's order). A resend of a report the base
  already has is acknowledged as a duplicate and not stored twice: the receiver is idempotent by
  (robot id, object id, version) and keeps only the latest version per object.

**Wire format** (multipart, version 1). Robot -> base: ``[b"EARLAP-REPORT/1", header JSON
(comms.Report.header), jpeg_0, ..., jpeg_k]``. Base -> robot: ``[b"EARLAP-ACK/1", JSON {"robot_id",
"object_id", "version", "status", "reason"}]`` with status ``stored`` | ``duplicate`` (that version
is already stored) | ``stale`` (a newer version is stored) | ``refused`` (malformed, with a reason).
A malformed message is counted and answered ``refused``, never fatal.

**Budget** (the paper's S_b, :mod:`edge.linkbudget`): with ``budget_bytes_per_s`` set, every
window of ``budget_window_s`` seconds carries at most ``budget_bytes_per_s x budget_window_s``
bytes (resends included). The outbox's priority decides what waits; a superseded version that has
not left yet is never sent (the outbox lists only each object's latest version); a report larger
than a whole window's allowance stays pending, logged once and counted (``over_budget``).

**Security** (:mod:`edge.linkauth`): with ``curve`` set, the DEALER is a CURVE client with the
robot's key pair and the base's pinned public key; without it the link is plain text (a lab) and
the forwarder warns at start. The base side is :mod:`edge.receiver`.
"""

from __future__ import annotations

import collections
import json
import logging
import threading
import time
from pathlib import Path

import zmq
from pydantic import BaseModel, ConfigDict, Field

from edge.comms import Report
from edge.linkbudget import LinkBudget
from edge.outbox import Outbox

__all__ = ["CurveClientConfig", "ForwarderConfig", "Forwarder", "REPORT_MAGIC", "ACK_MAGIC", "encode_report",
           "decode_ack"]

log = logging.getLogger(__name__)

REPORT_MAGIC = b"EARLAP-REPORT/1"
ACK_MAGIC = b"EARLAP-ACK/1"
ACK_STATUSES = ("stored", "duplicate", "stale", "refused")


def encode_report(report: Report) -> list[bytes]:
    return [REPORT_MAGIC, report.header_json()] + [im.jpeg for im in report.images]


def decode_ack(frames: list[bytes]) -> dict:
    """Parse an acknowledgement; ValueError if it is not one."""
    if len(frames) != 2 or frames[0] != ACK_MAGIC:
        raise ValueError("not an EARLAP-ACK/1 message")
    ack = json.loads(frames[1])
    if not isinstance(ack, dict) or ack.get("status") not in ACK_STATUSES:
        raise ValueError(f"bad acknowledgement {ack!r}")
    return ack


class CurveClientConfig(BaseModel):
    """The robot's CURVE keys (``edge keys``); paths relative to the daemon config's folder."""

    model_config = ConfigDict(extra="forbid")
    secret_key: str = Field(description="this robot's secret key file (NAME.key_secret, mode 0600)")
    server_key: str = Field(description="the base's public key file (BASE.key): the only server this robot talks to")


class ForwarderConfig(BaseModel):
    """Transport parameters (robot side)."""

    model_config = ConfigDict(extra="forbid")
    endpoint: str = Field("tcp://127.0.0.1:5599", description="the base station's receiver (ZeroMQ endpoint)")
    window: int = Field(4, ge=1, le=256, description="reports in flight before waiting for acknowledgements")
    ack_timeout_s: float = Field(5.0, gt=0, description="no ack within this: reset the socket and resend")
    poll_interval_s: float = Field(0.2, gt=0, description="how often the outbox is checked for new reports")
    reconnect_ivl_s: float = Field(0.2, gt=0, description="ZeroMQ reconnect interval")
    reconnect_ivl_max_s: float = Field(5.0, gt=0, description="ZeroMQ reconnect back-off ceiling")
    heartbeat_ivl_s: float = Field(1.0, gt=0, description="ZMTP heartbeat interval")
    heartbeat_timeout_s: float = Field(4.0, gt=0, description="peer declared dead after this without traffic")
    budget_bytes_per_s: float | None = Field(None, gt=0, description="the link budget S_b (null: none)")
    budget_window_s: float = Field(60.0, gt=0, description="every window this long carries at most budget x window "
                                                            "bytes (the burst allowance)")
    curve: CurveClientConfig | None = Field(None, description="CURVE keys (null: plain text, for a lab)")


class Forwarder:
    """One thread, one DEALER socket: delivers the outbox's pending reports (see module doc)."""

    def __init__(self, outbox_path, config: ForwarderConfig | None = None, name: str = "forwarder", *,
                 base_dir=None):
        """``base_dir``: the folder that relative key paths of ``config.curve`` are relative to
        (the daemon config's folder; default the working directory). Key files are read here, so
        a bad one is a one-line error before anything starts."""
        self.outbox_path = Path(outbox_path)
        self.config = cfg = config or ForwarderConfig()
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._name = name
        self.error: BaseException | None = None
        self.link_up = False
        self.stats = {k: 0 for k in ("sent", "bytes_sent", "acked", "duplicates", "stale", "refused", "resets",
                                     "send_blocked", "bad_acks", "budget_waits", "over_budget")}
        self._lock = threading.Lock()
        self._pending_count = -1  # unknown until the thread has looked
        self._flush_gen = 0  # stop() asks for a look that began after it was called ...
        self._seen_gen = 0  # ... and the thread says which request its last look began after
        self._over_budget: set[tuple[str, int]] = set()
        self.sends: collections.deque[tuple[float, int]] = collections.deque(maxlen=100_000)  # (monotonic s, bytes)
        self.budget = LinkBudget(cfg.budget_bytes_per_s, cfg.budget_window_s) if cfg.budget_bytes_per_s else None
        self._keys = None
        if cfg.curve is not None:
            from edge import linkauth

            base = Path(base_dir) if base_dir is not None else Path.cwd()

            def at(p):
                q = Path(p).expanduser()
                return q if q.is_absolute() else base / q

            pub, sec = linkauth.load_secret(at(cfg.curve.secret_key))
            self._keys = (pub, sec, linkauth.load_public(at(cfg.curve.server_key)))
        else:
            log.warning("forwarder: plain text to %s (no transport.curve): fine in a lab, not on a robot "
                        "(edge keys; docs/pipeline.md, Transport)", cfg.endpoint)

    # ------------------------------------------------------------------------- lifecycle
    def start(self) -> "Forwarder":
        if self._thread is not None:
            raise RuntimeError("forwarder already started")
        self._thread = threading.Thread(target=self._run_guarded, name=self._name, daemon=True)
        self._thread.start()
        return self

    def wake(self) -> None:
        """Tell the thread a report was committed (it also polls every ``poll_interval_s``)."""
        self._wake.set()

    def stop(self, flush_timeout_s: float = 0.0) -> bool:
        """Stop the thread; first keep delivering for up to ``flush_timeout_s`` until nothing is
        pending. Returns True when nothing was left pending.

        "Nothing pending" is judged only from a look at the outbox that the thread began after
        this call, so a report committed just before it (the daemon's final forced reports) is
        delivered, not missed by a count taken before its commit."""
        if self._thread is None:
            return True
        if flush_timeout_s > 0:
            with self._lock:
                self._flush_gen += 1
                want = self._flush_gen
            deadline = time.monotonic() + flush_timeout_s
            while time.monotonic() < deadline and self._thread.is_alive():
                with self._lock:
                    done = self._seen_gen >= want and self._pending_count == 0
                if done:
                    break
                self._wake.set()
                time.sleep(0.05)
        self._stop.set()
        self._wake.set()
        self._thread.join()
        self._thread = None
        return self.pending_count == 0

    @property
    def is_alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def pending_count(self) -> int:
        """Reports not yet acknowledged, as of the thread's last look (-1: not looked yet)."""
        with self._lock:
            return self._pending_count

    # ------------------------------------------------------------------------------ thread
    def _run_guarded(self):
        try:
            self._run()
        except BaseException as exc:  # a bug: keep it for the daemon's health check, and log it
            self.error = exc
            log.exception("forwarder stopped by an error")

    def _socket(self, ctx):
        cfg = self.config
        s = ctx.socket(zmq.DEALER)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.IMMEDIATE, 1)
        s.setsockopt(zmq.RECONNECT_IVL, int(cfg.reconnect_ivl_s * 1000))
        s.setsockopt(zmq.RECONNECT_IVL_MAX, int(cfg.reconnect_ivl_max_s * 1000))
        s.setsockopt(zmq.HEARTBEAT_IVL, int(cfg.heartbeat_ivl_s * 1000))
        s.setsockopt(zmq.HEARTBEAT_TIMEOUT, int(cfg.heartbeat_timeout_s * 1000))
        if self._keys is not None:
            s.curve_publickey, s.curve_secretkey, s.curve_serverkey = self._keys
        s.connect(cfg.endpoint)
        return s

    def _run(self):
        cfg = self.config
        ctx = zmq.Context()
        outbox = Outbox(self.outbox_path, jsonl_path=None)
        sock = self._socket(ctx)
        in_flight: dict[tuple[str, int], float] = {}
        waiting = None  # (key, frames, bytes) of the report that waits for the budget: not re-read every poll
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                if self._over_budget:  # forget parked reports that were superseded meanwhile
                    self._over_budget = {k for k in self._over_budget if outbox.state(*k) == "pending"}
                # 1. fill the window, highest priority first (within the budget)
                refs = outbox.pending(limit=cfg.window + len(in_flight) + len(self._over_budget))
                with self._lock:
                    gen = self._flush_gen
                n_pending = outbox.pending_count()
                with self._lock:
                    self._pending_count, self._seen_gen = n_pending, gen
                for ref in refs:
                    if len(in_flight) >= cfg.window:
                        break
                    if ref.key in in_flight or ref.key in self._over_budget:
                        continue
                    if waiting is not None and waiting[0] == ref.key:
                        frames, nbytes = waiting[1], waiting[2]
                    else:
                        try:
                            report = outbox.get(ref.object_id, ref.version)
                        except (KeyError, ValueError) as exc:  # a row we cannot read back: a bug, park it
                            log.error("forwarder: cannot load %s v%d (%s); marked refused", ref.object_id, ref.version,
                                      exc)
                            outbox.mark_refused(ref.object_id, ref.version, f"unreadable in outbox: {exc}")
                            continue
                        frames = encode_report(report)
                        nbytes = sum(len(f) for f in frames)
                    waiting = None
                    if self.budget is not None and not self.budget.allows(nbytes):
                        if not self.budget.fits_ever(nbytes):
                            self._over_budget.add(ref.key)
                            self.stats["over_budget"] += 1
                            log.error("forwarder: %s v%d is %d bytes, more than the link budget allows in %.0f s "
                                      "(%d bytes): it stays pending; raise transport.budget_bytes_per_s or "
                                      "budget_window_s, or send fewer/smaller images (filters.comms)",
                                      ref.object_id, ref.version, nbytes, self.budget.window_s, self.budget.capacity)
                            continue
                        self.stats["budget_waits"] += 1
                        waiting = (ref.key, frames, nbytes)
                        break  # it waits for the budget, and everything of lower priority behind it
                    try:
                        sock.send_multipart(frames, flags=zmq.NOBLOCK, copy=False)
                    except zmq.Again:  # no connection (ZMQ_IMMEDIATE): the link is down, keep it pending
                        self.stats["send_blocked"] += 1
                        self.link_up = False
                        break
                    t_sent = time.monotonic()
                    if self.budget is not None:
                        self.budget.record(nbytes, t_sent)
                    self.sends.append((t_sent, nbytes))
                    in_flight[ref.key] = now
                    outbox.note_attempt(ref.object_id, ref.version)
                    self.stats["sent"] += 1
                    self.stats["bytes_sent"] += nbytes
                # 2. acknowledgements (or, with nothing in flight, wait for a new report)
                if in_flight:
                    if sock.poll(int(cfg.poll_interval_s * 1000), zmq.POLLIN):
                        while True:
                            try:
                                frames = sock.recv_multipart(flags=zmq.NOBLOCK)
                            except zmq.Again:
                                break
                            self._handle_ack(outbox, frames, in_flight)
                else:
                    self._wake.wait(cfg.poll_interval_s)
                    self._wake.clear()
                # 3. timeouts: reset the socket, resend by priority
                now = time.monotonic()
                if in_flight and min(in_flight.values()) < now - cfg.ack_timeout_s:
                    log.warning("forwarder: %d report(s) unacknowledged for %.1f s; resetting the connection",
                                len(in_flight), cfg.ack_timeout_s)
                    sock.close(linger=0)
                    sock = self._socket(ctx)
                    in_flight.clear()
                    self.link_up = False
                    self.stats["resets"] += 1
            with self._lock:
                self._pending_count = outbox.pending_count()
        finally:
            sock.close(linger=0)
            ctx.term()
            outbox.close()

    def _handle_ack(self, outbox: Outbox, frames, in_flight):
        try:
            ack = decode_ack(frames)
            key = (str(ack["object_id"]), int(ack["version"]))
        except (ValueError, KeyError, TypeError) as exc:
            self.stats["bad_acks"] += 1
            log.warning("forwarder: ignoring a bad acknowledgement (%s)", exc)
            return
        self.link_up = True
        in_flight.pop(key, None)
        status = ack["status"]
        if status == "refused":
            self.stats["refused"] += 1
            log.error("forwarder: the base refused %s v%d: %s", key[0], key[1], ack.get("reason"))
            outbox.mark_refused(key[0], key[1], str(ack.get("reason", "")))
            return
        outbox.mark_delivered(key[0], key[1], None if status == "stored" else status)
        self.stats["acked"] += 1
        if status == "duplicate":
            self.stats["duplicates"] += 1
        elif status == "stale":
            self.stats["stale"] += 1
