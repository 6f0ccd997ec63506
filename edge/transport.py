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

**Receiver storage** (``OUT/<robot_id>/``): ``<object_id>.json`` (the latest version's header plus
``received`` time and each image's ``file``) and ``<object_id>.v<version>.<i>.jpg``. Images are
written first, then the JSON, each atomically (temp file, fsync, ``os.replace``, directory fsync);
then the older version's JPEGs are removed. The acknowledgement is sent after that, so an ack means
the report is durable at the base. ``OUT/received.jsonl`` logs every message (key, status, bytes).
At start the receiver reads the stored JSON files, so it stays idempotent across restarts.
"""

from __future__ import annotations

import json
import logging
import re
import threading
import time
from pathlib import Path

import zmq
from pydantic import BaseModel, ConfigDict, Field

from earlap.atomic import atomic_write_bytes
from earlap.errors import UserError
from edge.comms import ID_RE, Report
from edge.outbox import Outbox, fsync_dir

__all__ = ["ForwarderConfig", "Forwarder", "Receiver", "REPORT_MAGIC", "ACK_MAGIC", "encode_report", "decode_ack"]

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


class Forwarder:
    """One thread, one DEALER socket: delivers the outbox's pending reports (see module doc)."""

    def __init__(self, outbox_path, config: ForwarderConfig | None = None, name: str = "forwarder"):
        self.outbox_path = Path(outbox_path)
        self.config = config or ForwarderConfig()
        self._stop = threading.Event()
        self._flush = False
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._name = name
        self.error: BaseException | None = None
        self.link_up = False
        self.stats = {k: 0 for k in ("sent", "acked", "duplicates", "stale", "refused", "resets", "send_blocked", "bad_acks")}
        self._lock = threading.Lock()
        self._pending_count = -1  # unknown until the thread has looked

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
        pending. Returns True when nothing was left pending."""
        if self._thread is None:
            return True
        if flush_timeout_s > 0:
            deadline = time.monotonic() + flush_timeout_s
            while time.monotonic() < deadline and self._thread.is_alive():
                if self.pending_count == 0:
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
        s.connect(cfg.endpoint)
        return s

    def _run(self):
        cfg = self.config
        ctx = zmq.Context()
        outbox = Outbox(self.outbox_path, jsonl_path=None)
        sock = self._socket(ctx)
        in_flight: dict[tuple[str, int], float] = {}
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                # 1. fill the window, highest priority first
                refs = outbox.pending(limit=cfg.window + len(in_flight))
                with self._lock:
                    self._pending_count = outbox.pending_count()
                for ref in refs:
                    if len(in_flight) >= cfg.window:
                        break
                    if ref.key in in_flight:
                        continue
                    try:
                        report = outbox.get(ref.object_id, ref.version)
                    except (KeyError, ValueError) as exc:  # a row we cannot read back: a bug, park it
                        log.error("forwarder: cannot load %s v%d (%s); marked refused", ref.object_id, ref.version, exc)
                        outbox.mark_refused(ref.object_id, ref.version, f"unreadable in outbox: {exc}")
                        continue
                    try:
                        sock.send_multipart(encode_report(report), flags=zmq.NOBLOCK, copy=False)
                    except zmq.Again:  # no connection (ZMQ_IMMEDIATE): the link is down, keep it pending
                        self.stats["send_blocked"] += 1
                        self.link_up = False
                        break
                    in_flight[ref.key] = now
                    outbox.note_attempt(ref.object_id, ref.version)
                    self.stats["sent"] += 1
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


# ------------------------------------------------------------------------------- receiver
class Receiver:
    """The base-station side: a ROUTER that stores reports and acknowledges them (module doc)."""

    def __init__(self, bind: str, out_dir, max_message_bytes: int = 16 << 20):
        self.bind = bind
        self.out_dir = Path(out_dir)
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            probe = self.out_dir / ".write-probe"
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as exc:
            raise UserError(f"receiver --out {self.out_dir}: not writable ({exc.strerror}); choose a writable directory") from None
        self.stats = {k: 0 for k in ("messages", "stored", "duplicate", "stale", "malformed", "write_failed", "bytes")}
        self.latest: dict[tuple[str, str], int] = {}
        self._load_existing()
        self._ctx = zmq.Context()
        self._sock = self._ctx.socket(zmq.ROUTER)
        self._sock.setsockopt(zmq.LINGER, 0)
        self._sock.setsockopt(zmq.MAXMSGSIZE, int(max_message_bytes))
        self._sock.setsockopt(zmq.HEARTBEAT_IVL, 1000)
        self._sock.setsockopt(zmq.HEARTBEAT_TIMEOUT, 4000)
        try:
            self._sock.bind(bind)
        except zmq.ZMQError as exc:
            self._sock.close(linger=0)
            self._ctx.term()
            raise UserError(f"receiver --bind {bind}: {exc}; give a free endpoint such as tcp://127.0.0.1:5599") from None
        self._log = open(self.out_dir / "received.jsonl", "a", encoding="utf-8")

    def _load_existing(self):
        for robot_dir in self.out_dir.iterdir():
            if not robot_dir.is_dir() or not ID_RE.match(robot_dir.name):
                continue
            for p in robot_dir.glob(".*.tmp"):  # a crash mid-write leaves only temp files
                p.unlink(missing_ok=True)
            for p in robot_dir.glob("*.json"):
                try:
                    h = json.loads(p.read_text())
                    self.latest[(h["robot_id"], h["object_id"])] = int(h["version"])
                except (OSError, ValueError, KeyError, TypeError):
                    log.warning("receiver: ignoring unreadable %s", p)

    # --------------------------------------------------------------------------- serving
    def serve(self, stop: threading.Event | None = None, duration_s: float | None = None) -> None:
        """Handle messages until ``stop`` is set or ``duration_s`` passes."""
        stop = stop or threading.Event()
        deadline = None if not duration_s else time.monotonic() + duration_s
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            self.poll_once(100)

    def poll_once(self, timeout_ms: int = 100) -> int:
        """Handle the messages available within ``timeout_ms``; returns how many."""
        n = 0
        if not self._sock.poll(timeout_ms, zmq.POLLIN):
            return 0
        while True:
            try:
                frames = self._sock.recv_multipart(flags=zmq.NOBLOCK)
            except zmq.Again:
                return n
            n += 1
            self._handle(frames)

    def _reply(self, ident: bytes, body: dict):
        try:
            self._sock.send_multipart([ident, ACK_MAGIC, json.dumps(body).encode()], flags=zmq.NOBLOCK)
        except zmq.ZMQError as exc:  # peer gone or its queue full: it will resend
            log.debug("receiver: could not acknowledge (%s)", exc)

    def _handle(self, frames: list[bytes]):
        self.stats["messages"] += 1
        ident, body = frames[0], frames[1:]
        size = sum(len(f) for f in body)
        key = {"robot_id": None, "object_id": None, "version": None}
        try:
            if len(body) < 2 or body[0] != REPORT_MAGIC:
                raise ValueError("not an EARLAP-REPORT/1 message")
            header = json.loads(body[1])
            if isinstance(header, dict):  # echo the key back when it is plain (for the sender's bookkeeping)
                key = {k: (v if isinstance(v, (str, int)) and len(str(v)) <= 100 else None)
                       for k, v in ((k, header.get(k)) for k in key)}
            report = Report.from_parts(header, list(body[2:]))
        except Exception as exc:  # anything a sender can put in a message: refuse it, never die
            self.stats["malformed"] += 1
            reason = str(exc)[:300]
            log.warning("receiver: refused a malformed message (%d bytes): %s", size, reason)
            self._record(key, "refused", size, reason)
            self._reply(ident, {**key, "status": "refused", "reason": reason})
            return
        k = (report.robot_id, report.object_id)
        have = self.latest.get(k, 0)
        if report.version == have:
            status = "duplicate"
        elif report.version < have:
            status = "stale"
        else:
            try:
                self._store(report)
            except OSError as exc:  # disk full, permissions: no ack, the robot will resend
                self.stats["write_failed"] += 1
                log.error("receiver: could not store %s v%d: %s", report.object_id, report.version, exc)
                return
            self.latest[k] = report.version
            status = "stored"
            self.stats["bytes"] += size
            log.info("receiver: stored %s/%s v%d (%s, %d obs, g_R %.3f, %d images, %d bytes)",
                     report.robot_id, report.object_id, report.version, report.label_name, report.n_obs,
                     report.g_R, len(report.images), size)
        self.stats[status] += 1
        self._record({"robot_id": report.robot_id, "object_id": report.object_id, "version": report.version}, status, size)
        self._reply(ident, {"robot_id": report.robot_id, "object_id": report.object_id, "version": report.version,
                            "status": status, "reason": ""})

    def _store(self, report: Report):
        d = self.out_dir / report.robot_id
        if not d.is_dir():
            d.mkdir()
            fsync_dir(self.out_dir)
        header = report.header()
        header["received"] = time.time()
        for i, (im, meta) in enumerate(zip(report.images, header["images"])):
            name = f"{report.object_id}.v{report.version}.{i}.jpg"
            atomic_write_bytes(d / name, im.jpeg)
            meta["file"] = name
        atomic_write_bytes(d / f"{report.object_id}.json", json.dumps(header, indent=1, sort_keys=True).encode())
        fsync_dir(d)
        old = re.compile(re.escape(report.object_id) + r"\.v(\d+)\.\d+\.jpg")
        for p in d.glob(f"{report.object_id}.v*.jpg"):  # the previous versions' images
            m = old.fullmatch(p.name)
            if m and int(m.group(1)) != report.version:
                p.unlink(missing_ok=True)

    def _record(self, key: dict, status: str, size: int, reason: str = ""):
        self._log.write(json.dumps({"time": time.time(), **key, "status": status, "bytes": size, "reason": reason}) + "\n")
        self._log.flush()

    def close(self):
        self._sock.close(linger=0)
        self._ctx.term()
        self._log.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
