"""The durable outbox: a report counts as produced only once it is committed to SQLite.

**Durability.** The database runs in WAL mode with ``synchronous=FULL``: a commit appends the
transaction's pages to the write-ahead log and ``fsync``\\ s the log before :meth:`Outbox.put`
returns. After that the report survives ``kill -9`` (the log is on disk, not in the process) and
power loss (the log is on stable storage, not only in the page cache); the next open replays the
log. A crash *during* a commit leaves a torn tail in the log that SQLite ignores (its frames'
checksums do not match): the last, uncommitted report is absent, and nothing else is damaged.
(``synchronous=NORMAL`` would survive ``kill -9`` but not power loss; we pay one ``fsync`` per
report, a few per second at most.) The database directory is ``fsync``\\ ed after the files are
created, so their directory entries are durable too. SQLite's own integrity check runs at open
(``PRAGMA quick_check``) and a failure is one line, never a silent start.

**Schema** (versioned: ``meta(schema='earlap-outbox', version=1)``; a file with another version is
refused at open with one line): ``reports`` holds one row per (object id, version) with the
report's JSON header, its priority and its delivery state (``pending``, ``delivered``,
``superseded``: a newer version of the same object was committed before this one was delivered,
``refused``: the base refused it as malformed, a bug); ``images`` holds the JPEGs.

**Queue.** :meth:`pending` lists undelivered (object id, latest version) pairs by priority (the
report's f4 priority: g_R, favouring a high median confidence), highest first; committing version
n+1 of an object marks its undelivered older versions superseded in the same transaction.

**JSONL copy for humans.** ``<db>.jsonl`` beside the database: one JSON header per committed
report. The database is the truth; the JSONL is *regenerated* atomically from it at every open
(so a crash between a commit and its JSONL line, or a torn last line, is repaired) and a line is
appended and ``fsync``\\ ed after each commit.

Threads: one :class:`Outbox` per thread (SQLite connections are not shared); the forwarder opens
its own with ``jsonl_path=None``. Writers wait for each other up to ``busy_timeout_s``.
"""

from __future__ import annotations

import json
import logging
import os
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path

from earlap.atomic import atomic_open, fsync_dir
from earlap.errors import UserError
from edge.comms import Report

__all__ = ["Outbox", "PendingRef", "OUTBOX_SCHEMA", "OUTBOX_VERSION", "fsync_dir"]

log = logging.getLogger(__name__)

OUTBOX_SCHEMA = "earlap-outbox"
OUTBOX_VERSION = 1

_DDL = """
CREATE TABLE meta(key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE reports(
    object_id TEXT NOT NULL,
    version INTEGER NOT NULL,
    robot_id TEXT NOT NULL,
    label TEXT NOT NULL,
    g_r REAL NOT NULL,
    priority REAL NOT NULL,
    created REAL NOT NULL,
    committed REAL NOT NULL,
    nbytes INTEGER NOT NULL,
    header TEXT NOT NULL,
    state TEXT NOT NULL DEFAULT 'pending' CHECK (state IN ('pending', 'delivered', 'superseded', 'refused')),
    attempts INTEGER NOT NULL DEFAULT 0,
    delivered_at REAL,
    note TEXT,
    PRIMARY KEY (object_id, version)
);
CREATE INDEX reports_queue ON reports(state, priority DESC, committed);
CREATE TABLE images(
    object_id TEXT NOT NULL,
    version INTEGER NOT NULL,
    idx INTEGER NOT NULL,
    jpeg BLOB NOT NULL,
    PRIMARY KEY (object_id, version, idx)
);
"""


@dataclass(frozen=True)
class PendingRef:
    object_id: str
    version: int
    priority: float
    attempts: int

    @property
    def key(self) -> tuple[str, int]:
        return (self.object_id, self.version)


class Outbox:
    """The SQLite outbox (see the module docstring)."""

    def __init__(self, path, jsonl_path="auto", busy_timeout_s: float = 10.0, check: bool = True):
        self.path = Path(path)
        if jsonl_path == "auto":
            jsonl_path = self.path.with_suffix(self.path.suffix + ".jsonl") if self.path.suffix else self.path.with_name(self.path.name + ".jsonl")
        self.jsonl_path = Path(jsonl_path) if jsonl_path else None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UserError(f"outbox {self.path}: cannot create its directory ({exc.strerror}); choose a writable --out") from None
        existed = self.path.exists()
        self._db = None
        try:
            self._db = sqlite3.connect(str(self.path), timeout=busy_timeout_s, isolation_level=None)
            self._db.execute(f"PRAGMA busy_timeout={int(busy_timeout_s * 1000)}")
            mode = self._db.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if mode.lower() != "wal":
                raise UserError(f"outbox {self.path}: SQLite refused WAL mode (got {mode!r}); put the outbox on a local disk")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.execute("PRAGMA foreign_keys=ON")
            if check:
                res = self._db.execute("PRAGMA quick_check").fetchone()[0]
                if res != "ok":
                    raise UserError(f"outbox {self.path}: SQLite integrity check failed ({res}); move the file aside and start a new outbox")
            self._init_schema()
        except sqlite3.DatabaseError as exc:
            self._close_db()
            raise UserError(f"outbox {self.path}: not a usable SQLite database ({exc}); move it aside or choose another path") from None
        except BaseException:
            self._close_db()
            raise
        if not existed:
            fsync_dir(self.path.parent)
        self._jsonl = None
        if self.jsonl_path is not None:
            self._regenerate_jsonl()
            self._jsonl = open(self.jsonl_path, "a", encoding="utf-8")
        self.stats = {"put": 0, "duplicate_put": 0, "delivered": 0, "refused": 0}

    # ------------------------------------------------------------------------------ schema
    def _init_schema(self):
        db = self._db
        db.execute("BEGIN IMMEDIATE")  # serializes two processes/threads opening a new file at once
        try:
            has_meta = db.execute("SELECT 1 FROM sqlite_master WHERE type='table' AND name='meta'").fetchone()
            if not has_meta:
                tables = db.execute("SELECT name FROM sqlite_master WHERE type='table'").fetchall()
                if tables:
                    raise UserError(
                        f"outbox {self.path}: an SQLite file but not an EaRLaP outbox (tables {[t[0] for t in tables]});"
                        " choose another path"
                    )
                for stmt in _DDL.strip().split(";"):
                    if stmt.strip():
                        db.execute(stmt)
                db.execute("INSERT INTO meta VALUES ('schema', ?), ('version', ?), ('created', ?)",
                           (OUTBOX_SCHEMA, str(OUTBOX_VERSION), repr(time.time())))
                meta = {"schema": OUTBOX_SCHEMA, "version": str(OUTBOX_VERSION)}
            else:
                meta = dict(db.execute("SELECT key, value FROM meta").fetchall())
            db.execute("COMMIT")
        except BaseException:
            db.execute("ROLLBACK")
            raise
        if meta.get("schema") != OUTBOX_SCHEMA:
            raise UserError(f"outbox {self.path}: meta.schema is {meta.get('schema')!r}, not {OUTBOX_SCHEMA!r}; choose another path")
        if meta.get("version") != str(OUTBOX_VERSION):
            raise UserError(
                f"outbox {self.path}: schema version {meta.get('version')} but this build reads {OUTBOX_VERSION}; "
                "deliver it with the matching build or move it aside"
            )

    # ------------------------------------------------------------------------------- JSONL
    def _header_line(self, header_json: str, committed: float) -> str:
        h = json.loads(header_json)
        h["committed"] = committed
        return json.dumps(h, sort_keys=True, separators=(",", ":")) + "\n"

    def _regenerate_jsonl(self):
        with atomic_open(self.jsonl_path, "w") as f:
            for header, committed in self._db.execute("SELECT header, committed FROM reports ORDER BY committed, rowid"):
                f.write(self._header_line(header, committed))

    # ------------------------------------------------------------------------------ writes
    def put(self, report: Report) -> bool:
        """Commit one report durably (the caller may count it produced when this returns True).

        False: this (object id, version) is already in the outbox (nothing changed; logged).
        """
        return self.put_many([report])[0]

    def put_many(self, reports) -> list[bool]:
        """Commit several reports in ONE transaction (one fsync for all: use it for each poll's
        batch). All or none are committed; per report True, or False for a key already present."""
        reports = list(reports)
        if not reports:
            return []
        rows = [(r, r.header_json().decode()) for r in reports]
        now = time.time()
        db = self._db
        done = []
        db.execute("BEGIN IMMEDIATE")
        try:
            for report, header in rows:
                cur = db.execute(
                    "INSERT OR IGNORE INTO reports(object_id, version, robot_id, label, g_r, priority, created, committed,"
                    " nbytes, header) VALUES (?,?,?,?,?,?,?,?,?,?)",
                    (report.object_id, report.version, report.robot_id, report.label_name, report.g_R, report.priority,
                     report.created, now, report.nbytes, header),
                )
                if cur.rowcount == 0:
                    done.append(False)
                    continue
                db.executemany(
                    "INSERT INTO images(object_id, version, idx, jpeg) VALUES (?,?,?,?)",
                    [(report.object_id, report.version, i, im.jpeg) for i, im in enumerate(report.images)],
                )
                db.execute(
                    "UPDATE reports SET state='superseded' WHERE object_id=? AND version<? AND state='pending'",
                    (report.object_id, report.version),
                )
                done.append(True)
            db.execute("COMMIT")
        except BaseException:
            if db.in_transaction:
                db.execute("ROLLBACK")
            raise
        for (report, header), ok in zip(rows, done):
            if not ok:
                self.stats["duplicate_put"] += 1
                log.warning("outbox: %s v%d is already committed; ignored", report.object_id, report.version)
        self.stats["put"] += sum(done)
        if self._jsonl is not None and any(done):
            self._jsonl.write("".join(self._header_line(h, now) for (_, h), ok in zip(rows, done) if ok))
            self._jsonl.flush()
            os.fsync(self._jsonl.fileno())
        return done

    def _set_state(self, object_id: str, version: int, state: str, note: str | None = None) -> bool:
        cur = self._db.execute(
            "UPDATE reports SET state=?, delivered_at=?, note=? WHERE object_id=? AND version=?",
            (state, time.time() if state == "delivered" else None, note, object_id, int(version)),
        )
        return cur.rowcount > 0

    def mark_delivered(self, object_id: str, version: int, note: str | None = None) -> bool:
        """Record the base's acknowledgement (also for a superseded version: it arrived)."""
        ok = self._set_state(object_id, version, "delivered", note)
        self.stats["delivered"] += int(ok)
        return ok

    def mark_refused(self, object_id: str, version: int, reason: str) -> bool:
        ok = self._set_state(object_id, version, "refused", reason[:500])
        self.stats["refused"] += int(ok)
        return ok

    def note_attempt(self, object_id: str, version: int) -> None:
        self._db.execute("UPDATE reports SET attempts=attempts+1 WHERE object_id=? AND version=?", (object_id, int(version)))

    # ------------------------------------------------------------------------------- reads
    def pending(self, limit: int | None = None) -> list[PendingRef]:
        """Undelivered reports (latest version per object), highest priority first."""
        q = "SELECT object_id, version, priority, attempts FROM reports WHERE state='pending' ORDER BY priority DESC, committed, rowid"
        if limit is not None:
            q += f" LIMIT {int(limit)}"
        return [PendingRef(o, int(v), float(p), int(a)) for o, v, p, a in self._db.execute(q)]

    def pending_count(self) -> int:
        return int(self._db.execute("SELECT COUNT(*) FROM reports WHERE state='pending'").fetchone()[0])

    def get(self, object_id: str, version: int) -> Report:
        row = self._db.execute("SELECT header FROM reports WHERE object_id=? AND version=?", (object_id, int(version))).fetchone()
        if row is None:
            raise KeyError(f"{object_id} v{version} is not in the outbox")
        blobs = [b for (b,) in self._db.execute(
            "SELECT jpeg FROM images WHERE object_id=? AND version=? ORDER BY idx", (object_id, int(version)))]
        return Report.from_parts(json.loads(row[0]), blobs)

    def has(self, object_id: str, version: int) -> bool:
        return self._db.execute("SELECT 1 FROM reports WHERE object_id=? AND version=?", (object_id, int(version))).fetchone() is not None

    def state(self, object_id: str, version: int) -> str | None:
        row = self._db.execute("SELECT state FROM reports WHERE object_id=? AND version=?", (object_id, int(version))).fetchone()
        return row[0] if row else None

    def keys(self) -> list[tuple[str, int]]:
        return [(o, int(v)) for o, v in self._db.execute("SELECT object_id, version FROM reports ORDER BY committed, rowid")]

    def counts(self) -> dict[str, int]:
        out = {s: 0 for s in ("pending", "delivered", "superseded", "refused")}
        out.update({s: int(n) for s, n in self._db.execute("SELECT state, COUNT(*) FROM reports GROUP BY state")})
        return out

    def integrity_check(self) -> str:
        """SQLite's full ``PRAGMA integrity_check`` ("ok" when sound)."""
        return "; ".join(r[0] for r in self._db.execute("PRAGMA integrity_check"))

    # ---------------------------------------------------------------------------- lifetime
    def _close_db(self):
        if self._db is not None:
            self._db.close()
            self._db = None

    def close(self) -> None:
        if self._jsonl is not None:
            self._jsonl.close()
            self._jsonl = None
        if self._db is not None:
            self._db.close()
            self._db = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
