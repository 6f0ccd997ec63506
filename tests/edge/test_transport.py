"""edge.transport + edge.receiver + `edge receive`: acknowledged delivery, link outages, idempotence, bad messages."""

import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections import Counter

import pytest
import zmq

from edge.outbox import Outbox
from edge.receiver import Receiver
from edge.transport import ACK_MAGIC, REPORT_MAGIC, Forwarder, ForwarderConfig, decode_ack, encode_report

sys.path.insert(0, os.path.dirname(__file__))
from test_outbox import make_report  # noqa: E402


def free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def fast(endpoint, **kw):
    return ForwarderConfig(**{"endpoint": endpoint, "poll_interval_s": 0.05, "reconnect_ivl_s": 0.05,
                              "reconnect_ivl_max_s": 0.2, "heartbeat_ivl_s": 0.2, "heartbeat_timeout_s": 1.0, **kw})


class RunningReceiver:
    """A Receiver serving in a thread."""

    def __init__(self, endpoint, out, **kw):
        self.rx = Receiver(endpoint, out, **kw)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.rx.serve, args=(self.stop,), daemon=True)
        self.thread.start()

    def close(self):
        self.stop.set()
        self.thread.join()
        self.rx.close()


def wait_for(cond, timeout=60.0):  # generous: the test machine is shared and loaded
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return False


def received_log(out):
    p = out / "received.jsonl"
    return [json.loads(s) for s in p.read_text().splitlines()] if p.exists() else []


def test_reports_are_acknowledged_stored_and_marked_delivered(tmp_path):
    ep = f"tcp://127.0.0.1:{free_port()}"
    out = tmp_path / "base"
    db = tmp_path / "robot" / "outbox.db"
    rx = RunningReceiver(ep, out)
    ob = Outbox(db)
    fw = Forwarder(db, fast(ep)).start()
    try:
        for i in range(10):
            ob.put(make_report(f"obj-{i}", 1, priority=i / 10))
            fw.wake()
        assert wait_for(lambda: ob.counts()["delivered"] == 10)
        assert fw.stop(flush_timeout_s=30.0)  # generous: it returns as soon as the thread has looked again
    finally:
        fw.stop()
        rx.close()
    for i in range(10):
        h = json.loads((out / "r1" / f"obj-{i}.json").read_text())
        assert h["version"] == 1 and len(h["images"]) == 2
        ref = make_report(f"obj-{i}", 1, priority=i / 10)
        for k, im in enumerate(h["images"]):
            assert (out / "r1" / im["file"]).read_bytes() == ref.images[k].jpeg
    assert Counter(e["status"] for e in received_log(out)) == {"stored": 10}
    assert fw.stats["acked"] == 10 and fw.error is None
    ob.close()


def test_receiver_down_then_up_every_report_arrives_once_by_priority(tmp_path):
    ep = f"tcp://127.0.0.1:{free_port()}"
    out = tmp_path / "base"
    db = tmp_path / "outbox.db"
    ob = Outbox(db)
    fw = Forwarder(db, fast(ep, window=1)).start()
    try:
        prios = [0.3, 0.9, 0.1, 0.7, 0.5]
        for i, p in enumerate(prios):
            ob.put(make_report(f"o{i}", 1, priority=p))
        fw.wake()
        # the base is down: sends are refused at once (ZMQ_IMMEDIATE), everything stays pending
        assert wait_for(lambda: fw.stats["send_blocked"] >= 3)
        assert ob.counts()["pending"] == 5 and fw.stats["acked"] == 0 and fw.stats["sent"] == 0
        rx = RunningReceiver(ep, out)
        assert wait_for(lambda: ob.counts()["delivered"] == 5)
        rx.close()
        stored = [e["object_id"] for e in received_log(out) if e["status"] == "stored"]
        assert stored == ["o1", "o3", "o4", "o0", "o2"]  # by priority, highest first
        # down again: new versions and new objects queue up; then a fresh receiver process
        ob.put(make_report("o1", 2, priority=0.95))
        ob.put(make_report("o1", 3, priority=0.96))  # supersedes v2 before it was ever sent
        ob.put(make_report("o9", 1, priority=0.2))
        blocked = fw.stats["send_blocked"]
        fw.wake()
        assert wait_for(lambda: fw.stats["send_blocked"] >= blocked + 2)
        assert ob.pending_count() == 2
        rx = RunningReceiver(ep, out)
        assert wait_for(lambda: ob.pending_count() == 0)
        rx.close()
    finally:
        fw.stop()
    log = received_log(out)
    counts = Counter((e["object_id"], e["version"]) for e in log if e["status"] == "stored")
    assert all(n == 1 for n in counts.values())
    assert set(counts) == {("o0", 1), ("o1", 1), ("o2", 1), ("o3", 1), ("o4", 1), ("o1", 3), ("o9", 1)}
    assert ob.state("o1", 2) == "superseded"
    # the base keeps the latest version per object, with only that version's images
    assert json.loads((out / "r1" / "o1.json").read_text())["version"] == 3
    assert sorted(p.name for p in (out / "r1").glob("o1.*.jpg")) == ["o1.v3.0.jpg", "o1.v3.1.jpg"]
    ob.close()


def test_unacknowledged_reports_reset_the_socket_and_are_resent(tmp_path):
    port = free_port()
    ep = f"tcp://127.0.0.1:{port}"
    ctx = zmq.Context()
    hole = ctx.socket(zmq.ROUTER)  # receives, never acknowledges
    hole.setsockopt(zmq.LINGER, 0)
    hole.bind(ep)
    db = tmp_path / "outbox.db"
    ob = Outbox(db)
    fw = Forwarder(db, fast(ep, ack_timeout_s=0.4)).start()
    out = tmp_path / "base"
    try:
        ob.put(make_report("a", 1))
        ob.put(make_report("b", 1))
        fw.wake()
        assert wait_for(lambda: fw.stats["resets"] >= 2)
        assert ob.pending_count() == 2 and fw.stats["sent"] >= 4
        hole.close()
        ctx.term()  # waits until the port is really released
        rx = RunningReceiver(ep, out)
        assert wait_for(lambda: ob.pending_count() == 0)
        rx.close()
    finally:
        fw.stop()
        if not ctx.closed:
            hole.close()
            ctx.term()
    assert Counter(e["status"] for e in received_log(out)) == {"stored": 2}
    ob.close()


def raw_dealer(ctx, ep):
    s = ctx.socket(zmq.DEALER)
    s.setsockopt(zmq.LINGER, 0)
    s.setsockopt(zmq.RCVTIMEO, 60000)
    s.connect(ep)
    return s


def test_duplicates_stale_and_malformed_messages_are_answered_not_fatal(tmp_path):
    ep = f"tcp://127.0.0.1:{free_port()}"
    out = tmp_path / "base"
    rx = RunningReceiver(ep, out)
    ctx = zmq.Context()
    s = raw_dealer(ctx, ep)
    try:
        def send(frames):
            s.send_multipart(frames)
            return decode_ack(s.recv_multipart())

        r2 = make_report("x", 2)
        assert send(encode_report(r2))["status"] == "stored"
        assert send(encode_report(r2))["status"] == "duplicate"
        assert send(encode_report(make_report("x", 1)))["status"] == "stale"
        good = encode_report(make_report("y", 1))
        bad_header = json.loads(good[1])
        bad_header["object_id"] = "../../etc/passwd"
        tampered = list(good)
        tampered[2] = b"\x00" + tampered[2][1:]
        malformed = [
            [b"HELLO", b"{}"],
            [REPORT_MAGIC],
            [REPORT_MAGIC, b"{not json"],
            [REPORT_MAGIC, b"\xff\xfe"],
            [REPORT_MAGIC, b"[1, 2]"],
            [REPORT_MAGIC, json.dumps(bad_header).encode()] + good[2:],
            tampered,
            good[:2],  # images missing
        ]
        for frames in malformed:
            ack = send(frames)
            assert ack["status"] == "refused" and ack["reason"], frames[:2]
        assert send(good)["status"] == "stored"  # still serving
    finally:
        s.close()
        ctx.term()
        rx.close()
    assert rx.rx.stats["malformed"] == len(malformed)
    assert rx.rx.stats["stored"] == 2 and rx.rx.stats["duplicate"] == 1 and rx.rx.stats["stale"] == 1
    assert sorted(p.name for p in (out / "r1").iterdir()) == ["x.json", "x.v2.0.jpg", "x.v2.1.jpg",
                                                              "y.json", "y.v1.0.jpg", "y.v1.1.jpg"]
    assert not any(p.name.endswith(".tmp") for p in out.rglob("*"))


def test_receiver_restart_stays_idempotent(tmp_path):
    ep = f"tcp://127.0.0.1:{free_port()}"
    out = tmp_path / "base"
    ctx = zmq.Context()
    try:
        for expect in ("stored", "duplicate"):
            rx = RunningReceiver(ep, out)
            s = raw_dealer(ctx, ep)
            s.send_multipart(encode_report(make_report("z", 4)))
            assert decode_ack(s.recv_multipart())["status"] == expect
            s.close()
            rx.close()
        assert rx.rx.latest == {("r1", "z"): 4}
    finally:
        ctx.term()


def test_ack_parsing_rejects_junk():
    for frames in ([ACK_MAGIC], [b"X", b"{}"], [ACK_MAGIC, b'{"status": "maybe"}']):
        with pytest.raises(ValueError):
            decode_ack(frames)


EDGE = os.path.join(os.path.dirname(sys.executable), "edge")


def test_edge_receive_command(tmp_path):
    port = free_port()
    ep = f"tcp://127.0.0.1:{port}"
    out = tmp_path / "base"
    proc = subprocess.Popen([EDGE, "receive", "--bind", ep, "--out", str(out), "--duration", "120"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    db = tmp_path / "outbox.db"
    ob = Outbox(db)
    fw = Forwarder(db, fast(ep)).start()
    try:
        ob.put(make_report("cli-1", 1))
        fw.wake()
        assert wait_for(lambda: ob.counts()["delivered"] == 1)
        # a second receiver on the same endpoint: one line, exit 2
        dup = subprocess.run([EDGE, "receive", "--bind", ep, "--out", str(tmp_path / "b2")], capture_output=True,
                             text=True, timeout=60)
        assert dup.returncode == 2 and len(dup.stderr.strip().splitlines()) == 1 and "--bind" in dup.stderr
    finally:
        fw.stop()
        proc.terminate()  # SIGTERM: graceful stop with a summary
        stdout, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 0, stderr
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["stored"] == 1 and summary["objects"] == 1
    assert (out / "r1" / "cli-1.json").exists()
    ob.close()
    for args in (["--bind", "nonsense", "--out", str(tmp_path / "c")],
                 ["--bind", ep, "--out", str(tmp_path / "d"), "--duration", "-1"]):
        r = subprocess.run([EDGE, "receive", *args], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_robot_side_chain_end_to_end_one_report_per_object(tmp_path):
    """f3 -> f4 -> outbox -> forwarder -> receiver on a synthetic drive, the base down for the
    first half: every object arrives as exactly one stored object id, at its latest version."""
    import numpy as np

    from edge.comms import CommsConfig, CommsFilter
    from edge.reconciler import Reconciler, ReconcilerConfig
    from test_reconciler import BACKPACK, CUBE, DRILL, observe, pose_at

    ep = f"tcp://127.0.0.1:{free_port()}"
    out = tmp_path / "base"
    db = tmp_path / "outbox.db"
    truth = {"backpack": (np.array([8.0, 2.5, 0.2]), BACKPACK), "drill": (np.array([12.0, -3.0, 0.1]), DRILL),
             "cube": (np.array([16.0, 1.5, 0.0]), CUBE)}
    rec = Reconciler(ReconcilerConfig(id_prefix="run1"))
    comms = CommsFilter(CommsConfig(robot_id="husky1", min_interval_s=0.5))
    ob = Outbox(db)
    fw = Forwarder(db, fast(ep)).start()
    rng = np.random.default_rng(11)
    frame = np.full((800, 1280, 3), 40, np.uint8)
    rx = None
    produced = 0
    try:
        for i in range(100):  # 20 s at 5 Hz, three cameras round robin
            if i == 50:
                rx = RunningReceiver(ep, out)  # the link comes back half way
            for k, cam in enumerate(("front", "left", "right")):
                t = i * 0.2 + k * 0.2 / 3
                for p, label in truth.values():
                    o = observe(p, label, pose_at(t), cam, t, rng)
                    if o is None:
                        continue
                    o = type(o)(**{**o.__dict__, "image": frame, "sharpness": float(rng.uniform(50, 150))})
                    r = rec.update(o)
                    if r.accepted:
                        comms.offer(r.object_id, o, r.distance_m)
            for rep in comms.poll(rec.objects, now=i * 0.2):
                produced += ob.put(rep)
                fw.wake()
        for rep in comms.poll(rec.objects, now=1e9, force=True):
            produced += ob.put(rep)
        fw.wake()
        assert wait_for(lambda: ob.pending_count() == 0)
    finally:
        fw.stop()
        if rx is not None:
            rx.close()
    assert produced > 3  # several versions per object
    stored = [json.loads(p.read_text()) for p in (out / "husky1").glob("*.json")]
    assert sorted(h["label"] for h in stored) == ["backpack", "cube", "drill"]
    for h in stored:
        p, _ = truth[h["label"]]
        assert np.linalg.norm(np.array(h["position"]) - p) < 0.2
        assert h["version"] == max(v for (o, v) in ob.keys() if o == h["object_id"])
        assert 1 <= len(h["images"]) <= 4
    log = received_log(out)
    assert Counter(e["status"] for e in log)["refused"] == 0
    keys = [(e["object_id"], e["version"]) for e in log if e["status"] == "stored"]
    assert len(keys) == len(set(keys))
    ob.close()
