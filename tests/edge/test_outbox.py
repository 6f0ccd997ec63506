"""edge.outbox: durable SQLite queue, supersession, JSONL copy, schema checks, kill -9 survival."""

import json
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time

import pytest

from earlap.errors import UserError
from edge.comms import Report, ReportImage
from edge.outbox import OUTBOX_VERSION, Outbox


def make_report(oid="obj-drill-0000", version=1, priority=0.5, n_images=2, robot="r1", seed=0):
    import random

    rnd = random.Random(hash((oid, version, seed)))
    ims = tuple(
        ReportImage(kinds=("brightest",), camera="front", stamp=1.0 + i, seq=i, confidence=0.7, range_m=float("nan"),
                    distance_m=3.0, brightness=90.0, sharpness=120.0, box=(1, 2, 3, 4), width=8, height=8,
                    jpeg=bytes(rnd.randrange(256) for _ in range(64)))
        for i in range(n_images)
    )
    return Report(robot_id=robot, object_id=oid, version=version, label=1, position=(1.0, 2.0, 3.0),
                  covariance=((0.1, 0, 0), (0, 0.1, 0), (0, 0, 0.1)), n_obs=3 + version, n_range_obs=1,
                  g_R=priority, priority=priority, median_confidence=0.6, mean_confidence=0.6, max_confidence=0.8,
                  mean_g_col=1.0, mean_g_size=0.9, mean_g_D=0.5, first_stamp=0.0, last_stamp=9.0,
                  created=1234.5, images=ims)


def test_put_get_pending_by_priority_and_delivery(tmp_path):
    with Outbox(tmp_path / "outbox.db") as ob:
        assert ob.put(make_report("a", 1, 0.2))
        assert ob.put(make_report("b", 1, 0.9))
        assert ob.put(make_report("c", 1, 0.5))
        assert [p.object_id for p in ob.pending()] == ["b", "c", "a"]
        assert [p.object_id for p in ob.pending(limit=2)] == ["b", "c"]
        r = ob.get("b", 1)
        ref = make_report("b", 1, 0.9)
        assert r.header_json() == ref.header_json()
        assert [im.jpeg for im in r.images] == [im.jpeg for im in ref.images]
        assert ob.mark_delivered("b", 1)
        assert [p.object_id for p in ob.pending()] == ["c", "a"]
        assert ob.counts() == {"pending": 2, "delivered": 1, "superseded": 0, "refused": 0}
        assert ob.mark_refused("a", 1, "malformed")
        assert ob.state("a", 1) == "refused" and ob.pending_count() == 1
        assert not ob.mark_delivered("zzz", 1)
        with pytest.raises(KeyError):
            ob.get("zzz", 1)


def test_new_version_supersedes_the_undelivered_old_one(tmp_path):
    with Outbox(tmp_path / "o.db") as ob:
        ob.put(make_report("a", 1, 0.3))
        ob.put(make_report("a", 2, 0.4))
        assert [(p.object_id, p.version) for p in ob.pending()] == [("a", 2)]
        assert ob.state("a", 1) == "superseded"
        ob.mark_delivered("a", 2)
        ob.put(make_report("a", 3, 0.4))
        assert ob.state("a", 2) == "delivered"  # delivered stays delivered
        # an old version acknowledged late (it was in flight) is recorded as delivered
        assert ob.mark_delivered("a", 1)
        assert [(p.object_id, p.version) for p in ob.pending()] == [("a", 3)]
        assert not ob.put(make_report("a", 3, 0.9))  # the same key again: ignored
        assert ob.stats["duplicate_put"] == 1
        assert ob.keys() == [("a", 1), ("a", 2), ("a", 3)]


def test_wal_full_sync_and_integrity(tmp_path):
    p = tmp_path / "o.db"
    with Outbox(p) as ob:
        ob.put(make_report())
        assert ob._db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert ob._db.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
        assert ob.integrity_check() == "ok"
    db = sqlite3.connect(p)
    assert dict(db.execute("SELECT key, value FROM meta").fetchall())["version"] == str(OUTBOX_VERSION)
    db.close()


def test_jsonl_copy_appended_and_regenerated(tmp_path):
    p = tmp_path / "o.db"
    j = tmp_path / "o.db.jsonl"
    with Outbox(p) as ob:
        for i in range(3):
            ob.put(make_report(f"o{i}", 1, 0.1 * i))
    lines = j.read_text().splitlines()
    assert [json.loads(s)["object_id"] for s in lines] == ["o0", "o1", "o2"]
    assert all("committed" in json.loads(s) and "images" in json.loads(s) for s in lines)
    # a torn last line (crash mid-append) and a missing line are repaired at the next open
    j.write_text(lines[0] + "\n" + lines[1][:17])
    with Outbox(p) as ob:
        assert j.read_text().splitlines() == lines
        ob.put(make_report("o3"))
    assert [json.loads(s)["object_id"] for s in j.read_text().splitlines()] == ["o0", "o1", "o2", "o3"]
    j.unlink()
    Outbox(p).close()
    assert len(j.read_text().splitlines()) == 4
    # the forwarder's connection has no JSONL
    ob = Outbox(p, jsonl_path=None)
    assert ob.jsonl_path is None
    ob.close()


def test_refuses_other_files_and_schema_versions(tmp_path):
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"this is not sqlite at all" * 100)
    with pytest.raises(UserError, match="junk.db"):
        Outbox(junk)
    other = tmp_path / "other.db"
    db = sqlite3.connect(other)
    db.execute("CREATE TABLE t(x)")
    db.commit()
    db.close()
    with pytest.raises(UserError, match="not an EaRLaP outbox"):
        Outbox(other)
    p = tmp_path / "o.db"
    Outbox(p).close()
    db = sqlite3.connect(p)
    db.execute("UPDATE meta SET value='99' WHERE key='version'")
    db.commit()
    db.close()
    with pytest.raises(UserError, match="schema version 99"):
        Outbox(p)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(UserError, match="directory"):
        Outbox(blocker / "sub" / "o.db")


WRITER = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, {tests!r})
    from test_outbox import make_report
    from edge.outbox import Outbox
    ob = Outbox(sys.argv[1])
    start = int(sys.argv[2])
    for i in range(start, start + 100000):
        r = make_report(f"obj-{{i:06d}}", 1 + i % 3, priority=(i % 97) / 97.0, n_images=3)
        if ob.put(r):
            print(r.object_id, r.version, flush=True)   # printed only after the commit returned
    """
)


def test_kill_9_mid_run_loses_nothing_committed(tmp_path):
    p = tmp_path / "outbox.db"
    code = WRITER.format(tests=os.path.dirname(__file__))
    committed = []
    for round_ in range(3):
        proc = subprocess.Popen([sys.executable, "-c", code, str(p), str(round_ * 100000)], stdout=subprocess.PIPE,
                                text=True)
        got = []
        deadline = time.monotonic() + 60
        while len(got) < 25 + 10 * round_ and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            got.append(line.split())
        proc.send_signal(signal.SIGKILL)  # mid-run: the writer is inside its loop
        out, _ = proc.communicate()
        got += [ln.split() for ln in out.splitlines() if ln.strip()]
        assert proc.returncode == -signal.SIGKILL
        assert len(got) >= 25
        committed += [(o, int(v)) for o, v in got]
        with Outbox(p) as ob:
            assert ob.integrity_check() == "ok"
            keys = set(ob.keys())
            missing = [k for k in committed if k not in keys]
            assert not missing, missing[:5]
            # every committed report reads back whole
            for o, v in committed[-5:]:
                r = ob.get(o, v)
                assert len(r.images) == 3
            jl = [json.loads(s) for s in ob.jsonl_path.read_text().splitlines()]
            assert len(jl) == len(keys)


def test_put_many_is_one_transaction(tmp_path):
    with Outbox(tmp_path / "o.db") as ob:
        assert ob.put_many([make_report("a", 1), make_report("b", 1, 0.8), make_report("a", 2)]) == [True, True, True]
        assert ob.put_many([make_report("a", 2), make_report("c", 1)]) == [False, True]
        assert [(p.object_id, p.version) for p in ob.pending()] == [("b", 1), ("a", 2), ("c", 1)]
        assert ob.state("a", 1) == "superseded"
        assert ob.put_many([]) == []
        # a failure inside the batch commits none of it
        broken = make_report("d", 1)
        object.__setattr__(broken, "images", (None,))
        with pytest.raises(AttributeError):
            ob.put_many([make_report("e", 1), broken])
        assert not ob.has("e", 1) and not ob.has("d", 1)
        assert len(ob.jsonl_path.read_text().splitlines()) == 4
