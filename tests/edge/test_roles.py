"""The robot on two computers: observations from the detector's pipeline half, over the wire,
into a mapper process give the same reports as one process (edge.obswire, edge.mapper)."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zmq

from calib import load_rig
from edge.artifacts import BY_NAME
from edge.comms import prepare_crop
from edge.obswire import OBS_MAGIC, decode_message, encode_observation, end_message
from edge.outbox import Outbox
from edge.poses import PoseHistory
from edge.sources.base import CameraFrame, Scan
from edge.types import Detections, Frame

from .test_pipeline import RIG_PATH, make_pipeline
from .test_daemon import kit, make  # noqa: F401 (kit is a fixture)
from .test_transport import free_port
from ._range_scene import scene

MAPPER = Path(__file__).with_name("_mapper_proc.py")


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
    for bad in ([b"X", b"{}"], [OBS_MAGIC, b"[1]"], [OBS_MAGIC, b"{not json"], [OBS_MAGIC, b'{"camera": "x"}', b""],
                [OBS_MAGIC, b'{"camera": "x"}']):
        with pytest.raises(ValueError):
            decode_message(bad)


def test_two_processes_give_the_reports_of_one(tmp_path):
    rig = load_rig(RIG_PATH)
    seq = frames(rig)
    # one process: the whole pipeline
    one, scans1, _ = make_pipeline(rig)
    moving(one)
    for scan, wf, dets in seq:
        scans1.add(scan)
        one.process("front", wf, dets)
    assert one.f3.stats["matched"] >= 5 and len(one.f3.objects) >= 2  # f3 did real work
    with Outbox(tmp_path / "one.db", jsonl_path=None) as ob:
        assert len(one.commit(ob, force=True)) == len(one.f3.objects)
    # two: the detector's half here, the mapper in its own process, over ZeroMQ
    ep = f"tcp://127.0.0.1:{free_port()}"
    proc = subprocess.Popen([sys.executable, str(MAPPER), ep, str(tmp_path / "two.db")], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONPATH=str(Path.cwd())))
    try:
        assert proc.stdout.readline().strip() == "ready"
        det, scans2, _ = make_pipeline(rig)
        moving(det)
        ctx = zmq.Context()
        push = ctx.socket(zmq.PUSH)
        push.setsockopt(zmq.LINGER, 5000)
        push.connect(ep)
        sent = 0
        for scan, wf, dets in seq:
            scans2.add(scan)
            for obs, _ in det.observe("front", wf, dets):
                push.send_multipart(encode_observation(
                    dataclasses.replace(obs, crop=prepare_crop(det.f4.config, obs), image=None)))
                sent += 1
        push.send_multipart(end_message(observations=sent))
        push.close()
        ctx.term()
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err[-3000:]
    stats = json.loads(out.strip().splitlines()[-1])
    assert stats["observations"] == sent == one.counts.f2 and stats["bad_messages"] == 0
    assert stats["end"] == {"end": True, "observations": sent} and stats["f3"] == one.counts.f3
    a, b = reports_of(tmp_path / "one.db"), reports_of(tmp_path / "two.db")
    assert len(a) == len(one.f3.objects) and a == b  # headers (all but the creation time) and every JPEG byte


EDGE = Path(sys.executable).parent / "edge"


def test_detector_and_mapper_as_two_edge_run_processes(kit, tmp_path):
    """`edge run --role mapper` and `edge run --role detector` on the same config, two processes:
    every observation the detector sent is reconciled by the mapper, whose outbox holds the
    reports; the detector has no outbox; the mapper stops on the detector's end message."""
    ep = f"tcp://127.0.0.1:{free_port()}"
    cfg = make(kit, tmp_path, rate={"extra": {"enabled": False}}, split={"endpoint": ep, "commit_interval_s": 0.2},
               filters={"color": {"enabled": False}, "comms": {"min_observations": 1}})
    mapper = subprocess.Popen([str(EDGE), "run", "--role", "mapper", "--config", str(cfg), "--out",
                               str(tmp_path / "mapper"), "--duration", "120"], stdout=subprocess.PIPE,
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
    assert sent == d["stages"]["f2_kept"] > 0 and d["split"]["observations_dropped"] == 0
    assert m["role"] == "mapper" and m["stopped_by"] == "detector_end"
    assert m["split"]["observations"] == sent == m["split"]["end"]["observations"] and m["split"]["bad_messages"] == 0
    assert m["stages"]["f3_observations"] > 0 and m["stages"]["f4_reports"] >= m["stages"]["f3_objects"] >= 1
    assert m["reports"]["outbox"]["pending"] == m["stages"]["f4_objects_reported"]
    with Outbox(tmp_path / "mapper" / "outbox.db", jsonl_path=None) as ob:
        r = ob.get(*max(ob.keys()))
        assert r.robot_id == "test" and r.images and r.images[0].jpeg[:2] == b"\xff\xd8"
