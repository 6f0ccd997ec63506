"""The link between robot and base: the flush at shutdown, the byte budget S_b, CURVE keys and
the allow list, and the base-down / base-killed faults repeated."""

import json
import os
import random
import socket
import stat
import subprocess
import sys
import threading
import time
from collections import Counter

import pytest
import zmq

from earlap.errors import UserError
from edge import linkauth
from edge.linkbudget import LinkBudget
from edge.outbox import Outbox
from edge.receiver import Receiver
from edge.transport import CurveClientConfig, Forwarder, ForwarderConfig, encode_report

sys.path.insert(0, os.path.dirname(__file__))
from test_outbox import make_report  # noqa: E402
from test_transport import EDGE, RunningReceiver, fast, free_port, received_log, wait_for  # noqa: E402


# ---------------------------------------------------------------------------------------------
# the flush at shutdown


def test_a_report_committed_just_before_stop_is_flushed(tmp_path):
    """The daemon's last forced reports are committed just before it stops the forwarder; the
    forwarder's own pending count is then older than the commit. stop() must judge "nothing
    pending" from a look it asked for, not from that older count (the v45-stored, v46-pending
    fault)."""
    ep = f"tcp://127.0.0.1:{free_port()}"
    rx = RunningReceiver(ep, tmp_path / "base")
    db = tmp_path / "outbox.db"
    ob = Outbox(db)
    # a long poll interval: between two looks the thread sleeps 3 s, so its count is stale
    fw = Forwarder(db, fast(ep, poll_interval_s=3.0)).start()
    try:
        ob.put(make_report("o", 1))
        fw.wake()
        assert wait_for(lambda: ob.counts()["delivered"] == 1 and fw.pending_count == 0)
        time.sleep(0.2)  # the thread now waits for a wake-up with a count of 0
        ob.put(make_report("o", 2))  # committed without a wake-up, then at once:
        assert fw.stop(flush_timeout_s=20.0)
    finally:
        fw.stop()
        rx.close()
    assert ob.state("o", 2) == "delivered" and ob.pending_count() == 0
    assert json.loads((tmp_path / "base" / "r1" / "o.json").read_text())["version"] == 2
    ob.close()


# ---------------------------------------------------------------------------------------------
# the budget


class FakeClock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


def windows_max(sends, window_s):
    """The most bytes in any interval [t, t + window) of a list of (t, bytes), by brute force."""
    best = 0
    for t0, _ in sends:
        best = max(best, sum(n for t, n in sends if t0 <= t < t0 + window_s))
    return best


def test_link_budget_never_lets_a_window_exceed_it_and_says_when_a_message_fits():
    clk = FakeClock()
    b = LinkBudget(1000.0, window_s=2.0, clock=clk)  # 2000 bytes per 2 s window
    assert b.capacity == 2000 and b.fits_ever(2000) and not b.fits_ever(2001)
    assert b.allows(1500) and b.wait_s(1500) == 0.0
    b.record(1500)
    assert not b.allows(600) and b.allows(500)
    assert b.wait_s(600) == pytest.approx(2.0)  # the 1500 leave the window 2 s after they were sent
    assert b.wait_s(5000) == float("inf")
    clk.t += 1.0
    b.record(400)
    assert b.in_window() == 1900 and b.wait_s(200) == pytest.approx(1.0)
    clk.t += 1.0  # the 1500 bytes are out of the window now
    assert b.in_window() == 400 and b.allows(1600) and not b.allows(1601)
    # random traffic that always asks first: no window of 2 s ever holds more than 2000 bytes
    rng = random.Random(4)
    b = LinkBudget(1000.0, window_s=2.0, clock=clk)
    sends = []
    for _ in range(3000):
        clk.t += rng.uniform(0, 0.05)
        n = rng.randint(50, 900)
        if b.allows(n):
            b.record(n)
            sends.append((clk.t, n))
    assert len(sends) > 100 and windows_max(sends, 2.0) <= 2000
    assert b.total_bytes == sum(n for _, n in sends)
    for bad in (0, -5):
        with pytest.raises(ValueError):
            LinkBudget(bad)


def test_forwarder_keeps_to_the_budget_by_priority_and_parks_what_can_never_fit(tmp_path):
    ep = f"tcp://127.0.0.1:{free_port()}"
    out = tmp_path / "base"
    db = tmp_path / "outbox.db"
    ob = Outbox(db)
    size = sum(len(f) for f in encode_report(make_report("p0", 1, n_images=2)))
    window_s = 1.0
    budget = 2.5 * size / window_s  # two reports per 1 s window, not three
    prios = [0.1, 0.9, 0.5, 0.7, 0.3, 0.8]
    for i, p in enumerate(prios):
        ob.put(make_report(f"p{i}", 1, priority=p))
    huge = make_report("huge", 1, priority=0.95, n_images=4)
    huge = type(huge)(**{**huge.__dict__, "images": tuple(
        type(im)(**{**im.__dict__, "jpeg": bytes(3 * size)}) for im in huge.images)})
    ob.put(huge)  # larger than a whole window: can never go within the budget
    rx = RunningReceiver(ep, out)
    fw = Forwarder(db, fast(ep, budget_bytes_per_s=budget, budget_window_s=window_s)).start()
    try:
        fw.wake()
        assert wait_for(lambda: ob.counts()["delivered"] == len(prios))
        time.sleep(0.3)
        assert fw.stop(flush_timeout_s=0.5) is False  # the huge one is still pending
    finally:
        fw.stop()
        rx.close()
    assert ob.state("huge", 1) == "pending" and fw.stats["over_budget"] == 1
    assert fw.stats["budget_waits"] >= 2
    sends = list(fw.sends)
    assert len(sends) == len(prios) and windows_max(sends, window_s) <= budget * window_s
    assert fw.stats["bytes_sent"] == sum(n for _, n in sends)
    stored = [e["object_id"] for e in received_log(out) if e["status"] == "stored"]
    assert stored == ["p1", "p5", "p3", "p2", "p4", "p0"]  # highest priority first, huge skipped
    ob.close()


def test_budget_and_curve_settings_are_validated_in_the_daemon_config():
    from pydantic import ValidationError

    from edge.config import TransportSection

    for bad in ({"budget_bytes_per_s": 0}, {"budget_bytes_per_s": -1}, {"budget_window_s": 0},
                {"curve": {"secret_key": "a.key_secret"}}, {"curve": {"secret_key": "a", "server_key": "b", "x": 1}}):
        with pytest.raises(ValidationError):
            TransportSection(**bad)
    assert TransportSection(budget_bytes_per_s=2000).budget_window_s == 60.0


# ---------------------------------------------------------------------------------------------
# keys and the allow list


@pytest.fixture()
def keys(tmp_path):
    d = tmp_path / "keys"
    base = linkauth.write_keypair(d / "base", "base")
    r1 = linkauth.write_keypair(d / "robots-secret", "r1")
    stranger = linkauth.write_keypair(d / "stranger", "r1")  # same name, another key
    allow = d / "allow"
    allow.mkdir()
    (allow / "r1.key").write_bytes(r1[0].read_bytes())
    return {"base": base, "r1": r1, "stranger": stranger, "allow": allow}


def test_edge_keys_writes_a_pair_with_a_private_secret_and_never_overwrites(tmp_path):
    out = tmp_path / "k"
    r = subprocess.run([EDGE, "keys", "--out", str(out), "--name", "husky1"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    pub, sec = out / "husky1.key", out / "husky1.key_secret"
    assert stat.S_IMODE(sec.stat().st_mode) == 0o600
    p1, s1 = zmq.auth.load_certificate(sec)
    assert zmq.auth.load_certificate(pub) == (p1, None) and len(s1) == 40
    assert zmq.curve_public(s1) == p1  # the pair belongs together
    assert "husky1.key" in r.stdout
    again = subprocess.run([EDGE, "keys", "--out", str(out), "--name", "husky1"], capture_output=True, text=True,
                           timeout=60)
    assert again.returncode == 2 and "never overwritten" in again.stderr
    assert len(again.stderr.strip().splitlines()) == 1 and zmq.auth.load_certificate(sec) == (p1, s1)
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temp files left
    bad = subprocess.run([EDGE, "keys", "--out", str(out), "--name", "../x"], capture_output=True, text=True,
                         timeout=60)
    assert bad.returncode == 2 and "--name" in bad.stderr


def test_bad_key_files_are_one_line_errors(tmp_path, keys):
    sec = keys["r1"][1]
    loose = tmp_path / "loose.key_secret"
    loose.write_bytes(sec.read_bytes())
    loose.chmod(0o644)
    with pytest.raises(UserError, match="mode 0644.*chmod 600"):
        linkauth.load_secret(loose)
    with pytest.raises(UserError, match="no secret-key"):
        linkauth.load_secret(keys["r1"][0].parent / "r1.key")  # the public file given as the secret
    junk = tmp_path / "junk.key"
    junk.write_text("hello\n")
    with pytest.raises(UserError, match="not a ZeroMQ CURVE certificate"):
        linkauth.load_public(junk)
    with pytest.raises(UserError, match="no such"):
        linkauth.load_public(tmp_path / "missing.key")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(UserError, match="no robot key"):
        linkauth.load_allowed(empty)
    with pytest.raises(UserError, match="go together"):
        Receiver("tcp://127.0.0.1:1", tmp_path / "o", secret_key=keys["base"][1])
    with pytest.raises(UserError, match="mode 0644"):
        Forwarder(tmp_path / "ob.db", ForwarderConfig(curve=CurveClientConfig(secret_key=str(loose),
                                                                             server_key=str(keys["base"][0]))))


def curve(ep, keypair, server_pub, **kw):
    return fast(ep, curve=CurveClientConfig(secret_key=str(keypair[1]), server_key=str(server_pub)), **kw)


def test_only_listed_robot_keys_get_in_and_a_robot_cannot_report_as_another(tmp_path, keys):
    ep = f"tcp://127.0.0.1:{free_port()}"
    out = tmp_path / "base"
    rx = RunningReceiver(ep, out, secret_key=keys["base"][1], allow=keys["allow"])
    dbs = {n: tmp_path / f"{n}.db" for n in ("r1", "stranger", "plain", "liar")}
    obs = {n: Outbox(p) for n, p in dbs.items()}
    obs["r1"].put(make_report("good", 1, robot="r1"))
    obs["stranger"].put(make_report("evil", 1, robot="r1"))  # unknown key, claims to be r1
    obs["plain"].put(make_report("plain", 1, robot="r1"))  # no CURVE at all
    obs["liar"].put(make_report("liar", 1, robot="r2"))  # r1's key, another robot's id
    fws = [Forwarder(dbs["r1"], curve(ep, keys["r1"], keys["base"][0])),
           Forwarder(dbs["stranger"], curve(ep, keys["stranger"], keys["base"][0])),
           Forwarder(dbs["plain"], fast(ep)),
           Forwarder(dbs["liar"], curve(ep, keys["r1"], keys["base"][0]))]
    try:
        for fw in fws:
            fw.start().wake()
        assert wait_for(lambda: obs["r1"].counts()["delivered"] == 1 and obs["liar"].counts()["refused"] == 1)
        assert wait_for(lambda: rx.rx.stats["unknown_key"] >= 1 and rx.rx.stats["handshake_failed"] >= 2)
        time.sleep(0.5)
    finally:
        for fw in fws:
            fw.stop()
        rx.close()
    assert obs["stranger"].pending_count() == 1 and obs["plain"].pending_count() == 1  # kept, never lost
    assert sorted(p.name for p in (out / "r1").iterdir()) == ["good.json", "good.v1.0.jpg", "good.v1.1.jpg"]
    assert not (out / "r2").exists()
    st = rx.rx.stats
    assert st["stored"] == 1 and st["wrong_robot"] == 1 and st["messages"] == 2  # nothing else reached the handler
    assert fws[1].stats["sent"] == 0 and fws[2].stats["sent"] == 0  # the handshake never completed
    for ob in obs.values():
        ob.close()


class Relay:
    """A TCP relay between a client and a server that records what the client sent."""

    def __init__(self, target_port):
        self.lsock = socket.socket()
        self.lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.lsock.bind(("127.0.0.1", 0))
        self.lsock.listen(1)
        self.port = self.lsock.getsockname()[1]
        self.target = target_port
        self.captured = bytearray()
        self.conns = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self):
        try:
            c, _ = self.lsock.accept()
        except OSError:
            return
        s = socket.create_connection(("127.0.0.1", self.target))
        self.conns += [c, s]
        threading.Thread(target=self._pipe, args=(c, s, True), daemon=True).start()
        threading.Thread(target=self._pipe, args=(s, c, False), daemon=True).start()

    def _pipe(self, a, b, record):
        try:
            while data := a.recv(65536):
                if record:
                    self.captured += data
                b.sendall(data)
        except OSError:
            pass
        finally:
            for s in (a, b):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def close(self):
        self.lsock.close()
        for s in self.conns:
            s.close()


def test_captured_bytes_cannot_be_replayed_into_the_base(tmp_path, keys):
    port = free_port()
    ep = f"tcp://127.0.0.1:{port}"
    out = tmp_path / "base"
    rx = RunningReceiver(ep, out, secret_key=keys["base"][1], allow=keys["allow"])
    relay = Relay(port)
    db = tmp_path / "r1.db"
    ob = Outbox(db)
    ob.put(make_report("once", 1, robot="r1"))
    fw = Forwarder(db, curve(f"tcp://127.0.0.1:{relay.port}", keys["r1"], keys["base"][0])).start()
    try:
        fw.wake()
        assert wait_for(lambda: ob.counts()["delivered"] == 1)
        fw.stop()
        relay.close()
        (out / "r1" / "once.json").unlink()  # so that a replay that got through would be stored again
        rx.rx.latest.clear()
        captured = bytes(relay.captured)
        assert len(captured) > 200 and b"EARLAP-REPORT" not in captured  # encrypted on the wire
        failed = rx.rx.stats["handshake_failed"]
        for _ in range(3):  # replay the whole client stream on fresh connections
            s = socket.create_connection(("127.0.0.1", port))
            s.sendall(captured)
            time.sleep(0.3)
            s.close()
        assert wait_for(lambda: rx.rx.stats["handshake_failed"] >= failed + 3, timeout=20)
    finally:
        fw.stop()
        rx.close()
    assert rx.rx.stats["messages"] == 1 and rx.rx.stats["stored"] == 1  # the original only
    assert not (out / "r1" / "once.json").exists()
    ob.close()


# ---------------------------------------------------------------------------------------------
# the faults, repeated


def test_base_down_then_killed_mid_flight_ten_times_every_latest_version_arrives(tmp_path):
    """The same faults as the real-process run, injected deterministically: the base is down for
    the first part, then up, then dies with reports in flight (a socket that takes them and never
    answers, as a killed process leaves them), then a new receiver on the same folder; new
    versions keep being committed throughout, the last ones just before the stop. Ten times:
    every object's latest version is stored at the base, nothing stays pending."""
    for rep in range(10):
        port = free_port()
        ep = f"tcp://127.0.0.1:{port}"
        out = tmp_path / f"base{rep}"
        db = tmp_path / f"outbox{rep}.db"
        ob = Outbox(db)
        fw = Forwarder(db, fast(ep, ack_timeout_s=0.5, window=3)).start()
        versions = Counter()
        rng = random.Random(rep)

        def commit(n):
            for _ in range(n):
                o = f"obj{rng.randrange(6)}"
                versions[o] += 1
                ob.put(make_report(o, versions[o], priority=rng.random()))
                fw.wake()

        rx = None
        ctx = zmq.Context()
        try:
            commit(8)  # base down
            time.sleep(0.3)
            rx = RunningReceiver(ep, out)
            commit(6)
            assert wait_for(lambda: ob.pending_count() == 0)
            rx.close()  # "killed": the port now takes messages and never acknowledges
            hole = ctx.socket(zmq.ROUTER)
            hole.setsockopt(zmq.LINGER, 0)
            hole.bind(ep)
            commit(6)
            assert wait_for(lambda: fw.stats["resets"] >= 1)
            hole.close()
            ctx.term()
            rx = RunningReceiver(ep, out)  # restarted on the same folder
            commit(4)
            ob.put(make_report("last", 1, priority=0.01))  # the daemon's final forced report ...
            assert fw.stop(flush_timeout_s=30.0), f"repetition {rep}: left pending"  # ... and at once the stop
            versions["last"] = 1
        finally:
            fw.stop()
            if rx is not None:
                rx.close()
            if not ctx.closed:
                ctx.destroy(linger=0)
        for o, v in versions.items():
            assert json.loads((out / "r1" / f"{o}.json").read_text())["version"] == v, (rep, o)
        assert ob.pending_count() == 0
        ob.close()


def test_edge_receive_killed_and_restarted_every_latest_version_arrives(tmp_path):
    """The real-process form: `edge receive` started late, killed with SIGKILL while reports are
    in flight, restarted on the same folder; three times."""
    for rep in range(3):
        port = free_port()
        ep = f"tcp://127.0.0.1:{port}"
        out = tmp_path / f"base{rep}"
        db = tmp_path / f"outbox{rep}.db"
        ob = Outbox(db)
        fw = Forwarder(db, fast(ep, ack_timeout_s=1.0)).start()
        versions = Counter()

        def commit(n):
            for i in range(n):
                o = f"obj{i % 4}"
                versions[o] += 1
                ob.put(make_report(o, versions[o], priority=0.1 * (i % 7)))
                fw.wake()

        def receiver():
            return subprocess.Popen([EDGE, "receive", "--bind", ep, "--out", str(out)], stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True)

        proc = None
        try:
            commit(5)  # base down
            proc = receiver()
            assert wait_for(lambda: ob.pending_count() == 0)
            proc.kill()
            proc.wait(timeout=30)
            commit(6)
            time.sleep(0.5)
            proc = receiver()
            commit(3)
            assert fw.stop(flush_timeout_s=60.0), f"repetition {rep}: left pending"
        finally:
            fw.stop()
            if proc is not None:
                proc.terminate()
                proc.communicate(timeout=30)
        for o, v in versions.items():
            assert json.loads((out / "r1" / f"{o}.json").read_text())["version"] == v, (rep, o)
        ob.close()
