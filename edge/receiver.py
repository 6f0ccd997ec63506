"""The base station's receiver: a ZeroMQ ROUTER that stores reports and acknowledges them.

The robot side and the wire format are in :mod:`edge.transport`. Every message is answered:
``stored``, ``duplicate`` (that version is already stored), ``stale`` (a newer version is
stored) or ``refused`` (malformed, or a robot id that is not its key's; with a reason). A
malformed message is counted and answered, never fatal. The receiver is idempotent by (robot id,
object id, version) and keeps only the latest version per object, across restarts.

**Storage** (``OUT/<robot_id>/``): ``<object_id>.json`` (the latest version's header plus
``received`` time and each image's ``file``) and ``<object_id>.v<version>.<i>.jpg``. Images are
written first, then the JSON, each atomically (temp file, fsync, ``os.replace``, directory fsync);
then the older version's JPEGs are removed. The acknowledgement is sent after that, so an ack means
the report is durable at the base. ``OUT/received.jsonl`` logs every message (key, status, bytes).
At start the receiver reads the stored JSON files, so it stays idempotent across restarts.

**Who gets in** (:mod:`edge.linkauth`): with ``secret_key`` and ``allow`` the socket is a CURVE
server that accepts only the robots' listed public keys, and a report must carry the robot id of
the key it came with. Connections that fail the handshake (an unknown key, a plain-text client,
replayed bytes) are counted from the socket monitor (``handshake_failed``) and by the
authenticator (``unknown_key``); nothing they send reaches :meth:`Receiver._handle`. Without keys
the receiver runs in plain text (for a lab) and warns at start.
"""

from __future__ import annotations

import json
import logging
import re
import threading
import time
from pathlib import Path

import zmq
from zmq.utils.monitor import recv_monitor_message

from earlap.atomic import atomic_write_bytes
from earlap.errors import UserError
from edge.comms import ID_RE, Report
from edge.outbox import fsync_dir
from edge.transport import ACK_MAGIC, REPORT_MAGIC

__all__ = ["Receiver"]

log = logging.getLogger(__name__)

_HANDSHAKE_FAILED = (zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
                     | zmq.EVENT_HANDSHAKE_FAILED_AUTH)


class Receiver:
    """The base-station side: a ROUTER that stores reports and acknowledges them (module doc).

    ``secret_key``: the base's secret key file; ``allow``: the directory of robot public keys
    (both or neither).
    """

    def __init__(self, bind: str, out_dir, max_message_bytes: int = 16 << 20, *, secret_key=None, allow=None):
        from edge import linkauth

        self.bind = bind
        self.out_dir = Path(out_dir)
        if (secret_key is None) != (allow is None):
            raise UserError("--key and --allow go together: the base's secret key and the robots' public keys")
        curve = None
        if secret_key is not None:
            curve = (linkauth.load_secret(secret_key), linkauth.load_allowed(allow))
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            probe = self.out_dir / ".write-probe"
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as exc:
            raise UserError(f"receiver --out {self.out_dir}: not writable ({exc.strerror}); choose a writable directory") from None
        self.stats = {k: 0 for k in ("messages", "stored", "duplicate", "stale", "malformed", "wrong_robot",
                                     "write_failed", "bytes", "handshake_failed", "unknown_key")}
        self.latest: dict[tuple[str, str], int] = {}
        self._load_existing()
        self._ctx = zmq.Context()
        self._auth = None
        self.secure = curve is not None
        if curve is not None:
            (pub, sec), allowed = curve
            self._auth = linkauth.RobotAuthenticator(self._ctx, allowed)
            self._auth.start()
        self._sock = self._ctx.socket(zmq.ROUTER)
        self._sock.setsockopt(zmq.LINGER, 0)
        self._sock.setsockopt(zmq.MAXMSGSIZE, int(max_message_bytes))
        self._sock.setsockopt(zmq.HEARTBEAT_IVL, 1000)
        self._sock.setsockopt(zmq.HEARTBEAT_TIMEOUT, 4000)
        if curve is not None:
            self._sock.curve_secretkey, self._sock.curve_publickey = sec, pub
            self._sock.curve_server = True
        self._mon = self._sock.get_monitor_socket(_HANDSHAKE_FAILED)
        try:
            self._sock.bind(bind)
        except zmq.ZMQError as exc:
            self._close_sockets()
            raise UserError(f"receiver --bind {bind}: {exc}; give a free endpoint such as tcp://127.0.0.1:5599") from None
        if curve is None:
            log.warning("receiver: plain text on %s: anyone who can reach it can store reports; for a robot give "
                        "--key BASE.key_secret --allow ROBOT_KEYS_DIR (edge keys)", bind)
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
        ready = self._sock.poll(timeout_ms, zmq.POLLIN)
        self._drain_monitor()
        if not ready:
            return 0
        while True:
            try:
                frames = self._sock.recv_multipart(flags=zmq.NOBLOCK, copy=False)
            except zmq.Again:
                return n
            n += 1
            user = None
            if self.secure and len(frames) > 1:
                user = frames[1].get("User-Id")
            self._handle([f.bytes for f in frames], user)

    def _drain_monitor(self) -> None:
        while True:
            try:
                ev = recv_monitor_message(self._mon, flags=zmq.NOBLOCK)
            except zmq.Again:
                break
            if ev["event"] & _HANDSHAKE_FAILED:
                self.stats["handshake_failed"] += 1
                log.warning("receiver: refused a connection at the handshake (%s, code %s)",
                            ev.get("endpoint", b"").decode("utf-8", "replace") if isinstance(ev.get("endpoint"), bytes)
                            else ev.get("endpoint"), ev.get("value"))
        if self._auth is not None:
            self.stats["unknown_key"] = self._auth.refused

    def _reply(self, ident: bytes, body: dict):
        try:
            self._sock.send_multipart([ident, ACK_MAGIC, json.dumps(body).encode()], flags=zmq.NOBLOCK)
        except zmq.ZMQError as exc:  # peer gone or its queue full: it will resend
            log.debug("receiver: could not acknowledge (%s)", exc)

    def _refuse(self, ident: bytes, key: dict, size: int, reason: str, stat: str = "malformed"):
        self.stats[stat] += 1
        log.warning("receiver: refused a message (%d bytes): %s", size, reason)
        self._record(key, "refused", size, reason)
        self._reply(ident, {**key, "status": "refused", "reason": reason})

    def _handle(self, frames: list[bytes], user: str | None = None):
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
            self._refuse(ident, key, size, str(exc)[:300])
            return
        if self.secure and report.robot_id != user:
            self._refuse(ident, key, size, f"robot id {report.robot_id!r} is not the id of its key ({user!r})",
                         "wrong_robot")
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

    def _close_sockets(self):
        self._sock.disable_monitor()
        self._mon.close(linger=0)
        self._sock.close(linger=0)
        if self._auth is not None:
            self._auth.stop()
        self._ctx.term()

    def close(self):
        self._drain_monitor()
        self._close_sockets()
        self._log.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
