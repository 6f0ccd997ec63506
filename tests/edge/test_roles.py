"""The robot on two computers: observations from the detector's pipeline half, over the wire,
into a mapper process give the same reports as one process (edge.obswire and edge.obsros2, the
ZeroMQ and the ROS 2 carriers; edge.mapper).

ROS 2: each test process uses its own ROS domain (from its pid) and localhost-only discovery, as
tests/edge/test_ros2.py does."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from calib import load_rig
from edge.artifacts import BY_NAME
from edge.comms import prepare_crop
from edge.config import SplitSection, load_config
from edge.mapper import mapper_pipeline
from edge.obswire import OBS_MAGIC, decode_message, decode_numbered, encode_observation, end_message, make_sender
from edge.outbox import Outbox
from edge.poses import PoseHistory
from edge.sources.base import CameraFrame, Scan
from edge.types import Detections, Frame

from .test_pipeline import RIG_PATH, make_pipeline
from .test_daemon import kit, make  # noqa: F401 (kit is a fixture)
from .test_transport import free_port
from ._range_scene import scene

MAPPER = Path(__file__).with_name("_mapper_proc.py")
DOMAIN = 10 + (os.getpid() + 101) % 200  # not test_ros2's (another topic anyway)
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


def moving(p):
    """The pipeline's odometry: the robot drives sideways at 0.35 m/s (enough for f3's motion gate
    between frames 0.5 s apart, so observations are matched into objects, not only created)."""
    ph = PoseHistory(capacity=4096)
    for t in np.arange(-1.0, 12.0, 0.01):
        T = np.eye(4)
        T[1, 3] = 0.35 * t
        ph.add(float(t), T)
    p.poses = ph
    return p


def frames(rig, n=16, seed=5):
    """A drive past two artifacts seen by the front camera: textured frames (so the JPEG crops are
    real), scores and boxes that vary, a LiDAR scan of the scene for every frame."""
    rng = np.random.default_rng(seed)
    pts, box, _, _ = scene(rig, rng, distance=6.0, gap=2.0, size=BY_NAME["backpack"].size_m)
    m = rig.cameras["front"].model
    out = []
    for i in range(n):
        stamp = 0.1 + 0.5 * i
        img = rng.integers(0, 255, (m.height, m.width, 3), dtype=np.uint8)
        b1 = np.asarray(box, np.float32) + rng.normal(0, 1.5, 4).astype(np.float32)
        b2 = np.array([200, 300, 260, 420], np.float32) + rng.normal(0, 1.5, 4).astype(np.float32)
        cf = CameraFrame("front", stamp, i, img)
        wf = type("W", (), {"image": cf, "sharpness": float(rng.uniform(50, 150)), "brightness": 90.0})()
        dets = Detections("front", stamp, boxes=np.stack([b1, b2]), scores=rng.uniform(0.5, 0.95, 2).astype(np.float32),
                          classes=np.array([BY_NAME["backpack"].index, BY_NAME["drill"].index], np.int32),
                          frame=Frame("front", img, stamp, i))
        out.append((Scan(stamp, i, pts), wf, dets))
    return out


def reports_of(db) -> list:
    with Outbox(db, jsonl_path=None) as ob:
        out = []
        for oid, v in sorted(ob.keys()):
            r = ob.get(oid, v)
            h = r.header()
            h.pop("created", None)  # the wall time of the commit
            h["object_id"] = h["object_id"].split("-", 2)[2]  # the run prefix is each process's own
            out.append((h, [im.jpeg for im in r.images]))
        return out


def test_an_observation_crosses_the_wire_unchanged():
    rig = load_rig(RIG_PATH)
    p, scans, _ = make_pipeline(rig)
    scan, wf, dets = frames(rig, n=1)[0]
    scans.add(scan)
    (obs, _), (obs2, _) = p.observe("front", wf, dets)
    obs = dataclasses.replace(obs, crop=prepare_crop(p.f4.config, obs), image=None)
    back = decode_message(encode_observation(obs))
    for f in dataclasses.fields(obs):
        a, b = getattr(obs, f.name), getattr(back, f.name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and np.array_equal(a, b), f.name
        elif isinstance(a, float) and np.isnan(a):
            assert np.isnan(b), f.name
        else:
            assert a == b, f.name
    assert obs.crop.jpeg[:2] == b"\xff\xd8" and back.crop == obs.crop
    assert decode_message(encode_observation(dataclasses.replace(obs2, crop=None))).crop is None
    assert decode_message(end_message(frames=3)) == {"end": True, "frames": 3}
    # the sender's number rides along (the mapper counts gaps in it)
    assert decode_numbered(encode_observation(obs, n=7))[1] == 7 and decode_numbered(encode_observation(obs))[1] is None
    for bad in ([b"X", b"{}"], [OBS_MAGIC, b"[1]"], [OBS_MAGIC, b"{not json"], [OBS_MAGIC, b'{"camera": "x"}', b""],
                [OBS_MAGIC, b'{"camera": "x"}'], [OBS_MAGIC, b"\xff\xfe", b""]):
        with pytest.raises(ValueError):
            decode_message(bad)
    # ROS 2: one sensor_msgs/CompressedImage per message carries the same frames (no DDS here)
    pytest.importorskip("sensor_msgs")
    from edge.obsros2 import frames_of, to_msg

    wire = encode_observation(obs, n=3)
    msg = to_msg(wire, obs.stamp, obs.camera)
    assert msg.header.frame_id == "front" and msg.format.startswith("EARLAP-OBS/1 {") and bytes(msg.data) == obs.crop.jpeg
    assert abs(msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9 - obs.stamp) < 1e-9
    assert frames_of(msg) == wire and decode_numbered(frames_of(msg))[1] == 3
    assert decode_message(frames_of(to_msg(end_message(observations=2)))) == {"end": True, "observations": 2}
    nocrop = encode_observation(dataclasses.replace(obs2, crop=None), n=4)
    assert frames_of(to_msg(nocrop)) == nocrop
    wrong = to_msg(wire)
    wrong.format = "jpeg"  # somebody else's CompressedImage on the topic: a bad message, counted
    with pytest.raises(ValueError):
        decode_message(frames_of(wrong))


@pytest.fixture(scope="module")
def one_process(tmp_path_factory):
    """The reference: the whole pipeline in one process on :func:`frames`, its reports committed once."""
    d = tmp_path_factory.mktemp("one")
    rig = load_rig(RIG_PATH)
    seq = frames(rig)
    one, scans1, _ = make_pipeline(rig)
    moving(one)
    for scan, wf, dets in seq:
        scans1.add(scan)
        one.process("front", wf, dets)
    assert one.f3.stats["matched"] >= 5 and len(one.f3.objects) >= 2  # f3 did real work
    with Outbox(d / "one.db", jsonl_path=None) as ob:
        assert len(one.commit(ob, force=True)) == len(one.f3.objects)
    return {"rig": rig, "seq": seq, "pipeline": one, "reports": reports_of(d / "one.db")}


@pytest.mark.parametrize("transport", ["zmq", "ros2"])
def test_two_processes_give_the_reports_of_one(one_process, tmp_path, transport):
    """The detector's half here, through the carrier's real sender (edge.obswire.make_sender), the
    mapper in its own process: the same reports as one process, header and JPEG bytes."""
    rig, seq, one = one_process["rig"], one_process["seq"], one_process["pipeline"]
    if transport == "ros2":
        pytest.importorskip("rclpy")
        topic = f"/earlap/test_roles_{os.getpid()}"
        split = SplitSection(transport="ros2", topic=topic, domain_id=DOMAIN, end_timeout_s=30.0)
        address = f"{DOMAIN}:{topic}"
    else:
        address = f"tcp://127.0.0.1:{free_port()}"
        split = SplitSection(transport="zmq", endpoint=address, end_timeout_s=30.0)
    proc = subprocess.Popen([sys.executable, str(MAPPER), transport, address, str(tmp_path / "two.db")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONPATH=str(Path.cwd())))
    try:
        assert proc.stdout.readline().strip() == "ready"
        det, scans2, _ = make_pipeline(rig)
        moving(det)
        sender = make_sender(split, det.f4.config)
        try:
            for scan, wf, dets in seq:
                scans2.add(scan)
                sender.send(det.observe("front", wf, dets))
        finally:
            sender.close()  # the end message, and (ROS 2) waiting for the mapper to acknowledge it
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err[-3000:]
    stats = json.loads(out.strip().splitlines()[-1])
    sent = sender.summary()
    assert sent["transport"] == transport and sent["observations_dropped"] == 0
    assert stats["observations"] == sent["observations_sent"] == one.counts.f2 and stats["bad_messages"] == 0
    assert stats["lost"] == 0 and stats["first_number"] == 1 and stats["transport"] == transport
    assert stats["end"] == {"end": True, "observations": one.counts.f2} and stats["f3"] == one.counts.f3
    if transport == "ros2":
        assert sent["end_delivered"] is True and stats["lost_reported_by_dds"] == 0
    b = reports_of(tmp_path / "two.db")
    assert len(b) == len(one.f3.objects) and one_process["reports"] == b  # headers (all but the creation time) and every JPEG byte


def test_a_bad_ros2_topic_is_one_line():
    pytest.importorskip("rclpy")
    from earlap.errors import UserError
    from edge.comms import CommsConfig
    from edge.obswire import make_receiver

    for make_end in (lambda sp: make_sender(sp, CommsConfig()), make_receiver):
        with pytest.raises(UserError) as e:
            make_end(SplitSection(transport="ros2", topic="/earlap/obs ervations", domain_id=DOMAIN))
        msg = str(e.value)
        assert "\n" not in msg and msg.startswith("split.topic '/earlap/obs ervations': Invalid topic name"), msg


def test_the_mapper_counts_what_never_arrived():
    """Gaps in the sender's numbers and a shortfall against the end message are counted as lost;
    numbers that begin again are a new detector run."""
    from types import SimpleNamespace

    from edge.mapper import Mapper

    rig = load_rig(RIG_PATH)
    p, scans, _ = make_pipeline(rig)
    scan, wf, dets = frames(rig, n=1)[0]
    scans.add(scan)
    obs = [o for o, _ in p.observe("front", wf, dets)][0]
    msgs = [encode_observation(obs, n=k) for k in (1, 2, 5, 6, 1)] + [[b"junk"], end_message(observations=3)]

    class Fake:
        def receive(self, timeout_s):
            out, msgs[:] = list(msgs), []
            return out

        def close(self):
            pass

    fake_outbox = SimpleNamespace()
    p.commit = lambda outbox, force=False: []
    m = Mapper(Fake(), p, fake_outbox)
    assert m.run(duration_s=5) == {"end": True, "observations": 3}
    assert m.stats["observations"] == 5 and m.stats["bad_messages"] == 1
    # 3 and 4 missing; then a restart at 1; the end says 3 were sent, the last received was 1: 2 more
    assert m.stats["lost"] == 2 + 2 and m.stats["restarts"] == 1 and m.stats["first_number"] == 1


EDGE = Path(sys.executable).parent / "edge"


def test_detector_and_mapper_as_two_edge_run_processes(kit, tmp_path):
    """`edge run --role mapper` and `edge run --role detector` on the same config, two processes:
    every observation the detector sent is reconciled by the mapper, whose outbox holds the
    reports; the detector has no outbox; the mapper stops on the detector's end message. (The
    mapper's --duration is only a backstop: on a loaded machine the detector's start-up, which
    builds the synthetic cache, took over 120 s.)"""
    ep = f"tcp://127.0.0.1:{free_port()}"
    cfg = make(kit, tmp_path, rate={"extra": {"enabled": False}}, split={"endpoint": ep, "commit_interval_s": 0.2},
               filters={"color": {"enabled": False}, "comms": {"min_observations": 1}})
    mapper = subprocess.Popen([str(EDGE), "run", "--role", "mapper", "--config", str(cfg), "--out",
                               str(tmp_path / "mapper"), "--duration", "900"], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    try:
        det = subprocess.run([str(EDGE), "run", "--role", "detector", "--config", str(cfg), "--out",
                              str(tmp_path / "detector"), "--duration", "4", "--no-metrics"], capture_output=True,
                             text=True, timeout=300)
        assert det.returncode == 0, det.stderr[-3000:]
        out, err = mapper.communicate(timeout=120)
    finally:
        if mapper.poll() is None:
            mapper.kill()
    assert mapper.returncode == 0, err[-3000:]
    d = json.loads((tmp_path / "detector" / "summary.json").read_text())
    m = json.loads((tmp_path / "mapper" / "summary.json").read_text())
    assert d["role"] == "detector" and d["reports"]["outbox"] is None and not (tmp_path / "detector" / "outbox.db").exists()
    sent = d["split"]["observations_sent"]
    # every detection f2 kept is sent, less those with no odometry at their stamp (counted: a
    # frame still in flight at the stop, or an odometry sample later than poses.wait_s)
    assert sent == d["stages"]["f2_kept"] - d["errors"].get("no_pose", 0) - d["errors"].get("no_pose_at_stop", 0) > 0 and d["split"]["observations_dropped"] == 0
    assert m["role"] == "mapper" and m["stopped_by"] == "detector_end"
    assert m["split"]["observations"] == sent == m["split"]["end"]["observations"] and m["split"]["bad_messages"] == 0
    assert m["stages"]["f3_observations"] > 0 and m["stages"]["f4_reports"] >= m["stages"]["f3_objects"] >= 1
    assert m["reports"]["outbox"]["pending"] == m["stages"]["f4_objects_reported"]
    with Outbox(tmp_path / "mapper" / "outbox.db", jsonl_path=None) as ob:
        r = ob.get(*max(ob.keys()))
        assert r.robot_id == "test" and r.images and r.images[0].jpeg[:2] == b"\xff\xd8"


def test_detector_and_mapper_over_ros2_give_the_reports_of_one_pipeline(kit, tmp_path):
    """`edge run --role detector` and `--role mapper` over ROS 2 (split.transport ros2, both with
    the shipped Fast DDS profile): a third node overhears the observation topic, and the mapper's
    half of the pipeline fed those observations in one process here gives the mapper's reports,
    header and JPEG bytes; nothing lost on the way, the end message acknowledged. (A whole
    `--role all` run is not compared report for report: which frames the scheduler infers depends
    on timing, so two runs of one process already differ; the observations are the seam.)"""
    pytest.importorskip("rclpy")
    from edge.config import fastdds_profile_path
    from edge.obsros2 import RosObservationReceiver

    topic = f"/earlap/test_roles_run_{os.getpid()}"  # another test process on this machine may share the domain
    # the mapper commits once, at the end (as the reference does); f3 solved inline (the same
    # numbers as the worker process, without starting one)
    cfg = make(kit, tmp_path, rate={"extra": {"enabled": False}},
               split={"transport": "ros2", "topic": topic, "domain_id": DOMAIN, "commit_interval_s": 1000.0},
               filters={"color": {"enabled": False}, "comms": {"min_observations": 1}, "reconciler_solver": "inline"})
    env = dict(os.environ, FASTDDS_DEFAULT_PROFILES_FILE=str(fastdds_profile_path()))
    listener = RosObservationReceiver(SplitSection(transport="ros2", topic=topic, domain_id=DOMAIN))
    heard = []
    try:
        mapper = subprocess.Popen([str(EDGE), "run", "--role", "mapper", "--config", str(cfg), "--out",
                                   str(tmp_path / "mapper"), "--duration", "900"], stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True, env=env)
        try:
            det = subprocess.run([str(EDGE), "run", "--role", "detector", "--config", str(cfg), "--out",
                                  str(tmp_path / "detector"), "--duration", "4", "--no-metrics"], capture_output=True,
                                 text=True, timeout=300, env=env)
            assert det.returncode == 0, det.stderr[-3000:]
            out, err = mapper.communicate(timeout=120)
        finally:
            if mapper.poll() is None:
                mapper.kill()
        assert mapper.returncode == 0, err[-3000:]
        t_end = time.monotonic() + 10
        while time.monotonic() < t_end and not (heard and isinstance(decode_message(heard[-1]), dict)):
            heard += listener.receive(0.1)
    finally:
        listener.close()
    d = json.loads((tmp_path / "detector" / "summary.json").read_text())
    m = json.loads((tmp_path / "mapper" / "summary.json").read_text())
    ds, ms = d["split"], m["split"]
    assert ds["transport"] == "ros2" and ds["topic"] == topic and ds["end_delivered"] is True
    sent = ds["observations_sent"]
    assert sent == d["stages"]["f2_kept"] - d["errors"].get("no_pose", 0) - d["errors"].get("no_pose_at_stop", 0) > 0 and ds["observations_dropped"] == 0
    assert m["stopped_by"] == "detector_end" and ms["transport"] == "ros2" and ms["end"]["observations"] == sent
    assert ms["observations"] == sent and ms["lost"] == 0 and ms["bad_messages"] == 0 and ms["first_number"] == 1
    decoded = [decode_numbered(f) for f in heard]
    assert [n for _, n in decoded[:-1]] == list(range(1, sent + 1)) and isinstance(decoded[-1][0], dict)
    # the reference: the mapper's half of the pipeline, in this process, on what was overheard
    ref = mapper_pipeline(load_config(cfg), load_rig(kit[1]), Counter())
    for obs, _ in decoded[:-1]:
        ref.reconcile([(obs, None)])
    with Outbox(tmp_path / "ref.db", jsonl_path=None) as ob:
        ref.commit(ob, force=True)
    a, b = reports_of(tmp_path / "ref.db"), reports_of(tmp_path / "mapper" / "outbox.db")
    assert len(b) == m["stages"]["f4_reports"] >= 1 and a == b
