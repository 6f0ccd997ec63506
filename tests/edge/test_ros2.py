"""The daemon on ROS 2 topics: the ``ros2`` source and ``ros2_outputs`` with real rclpy processes.

A publisher process (``_ros2_pub.py``) replays the synthetic rig (the small 320x200 rig, the
simulator's cache built here first) as ROS 2 messages: five cameras in five encodings (bgr8,
nv12, yuv422 = UYVY, mono8 with padded rows, and PNG CompressedImage), their CameraInfo, the
LiDAR as an organized PointCloud2 (NaN for no return, intensity, ring, per-point time) and
Odometry, plus a few wrong topics for the refusals. References: the simulator's own frames, scans
and poses (pixel-exact, stamps exact), hand-built messages, the daemon's summary.

Rates and sizes: the replay runs at 0.4 x real time (10 frames/s per camera of 190 KB at most)
with reliable QoS on the publisher, so every frame arrives on a loaded 2-core machine (FACTS.md:
best effort at 1280x800 x 25 Hz loses most frames; docs/sources.md has the measurements). Each
test process uses its own ROS domain (from its pid) and localhost-only discovery.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib import load_rig
from earlap.errors import UserError
from edge.config import load_config
from edge.daemon import Daemon
from edge.sources.bag import BadMessage
from edge.sources.ros2 import Ros2Config, Ros2Source
from edge.sources.ros2msg import RosNode, camera_info_mismatch, cloud_points, frame_from_image, stamp_of, stamp_to_msg
from edge.sources.synthetic import SyntheticConfig
from edge.types import FrameError
from sim.source import SyntheticSource

sys.path.insert(0, str(Path(__file__).parent))
from _daemon_kit import daemon_config, fixture_bundle, small_rig  # noqa: E402

from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2, PointField  # noqa: E402

HERE = Path(__file__).parent
ROOT = HERE.parents[1]
DOMAIN = 10 + os.getpid() % 200
OFFSET = 1000.0  # s added to the simulator's stamps (ROS time is never 0)
ENC = {"front": "bgr8", "front_left": "nv12", "rear_left": "yuv422", "rear_right": "mono8", "front_right": "png"}


def _topic(cam):
    base = f"/{cam}/color/image_raw"
    return base + "/compressed" if ENC[cam] == "png" else base


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """The rig, the simulator's cache, the fixture bundle and the publisher process (module-wide)."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    d = tmp_path_factory.mktemp("ros2")
    rig_path = small_rig(d)
    rig = load_rig(rig_path)
    # few keyframes (key_every 25): the cache builds in seconds; speed 0.4: 10 frames/s per camera
    syn = SyntheticConfig(seed=5, route={"length_m": 4.0, "duration_s": 4.0, "turn_deg_s": 180.0}, key_every=25,
                          world={"n_artifacts": 4, "n_distractors": 2}, cache_dir=str(d / "cache"), workers=1, speed=0.4)
    SyntheticSource(syn, rig, progress=False)()
    cams = {c: {"topic": _topic(c), "encoding": e, "info": f"/{c}/color/camera_info", "step_pad": 32 if e == "mono8" else 0}
            for c, e in ENC.items()}
    log = d / "sent.jsonl"
    spec = {"domain_id": DOMAIN, "rig": str(rig_path), "synthetic": syn.model_dump(), "qos": "reliable",
            "stamp_offset": OFFSET, "log": str(log), "cameras": cams, "lidar": {"topic": "/lidar/points"},
            "odometry": {"topic": "/odom", "frame": "odom", "child": "base_link"},
            "extra": {"string": "/bad/string", "noxyz": "/bad/points", "odom_best_effort": "/bad/odom_be",
                      "info_wrong": {"topic": "/bad/camera_info", "camera": "front", "scale": 1.1}}}
    (d / "spec.json").write_text(json.dumps(spec))
    pub = subprocess.Popen([sys.executable, str(HERE / "_ros2_pub.py"), str(d / "spec.json")], stdin=subprocess.PIPE,
                           stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    line = pub.stdout.readline().strip()
    assert line == "ready", f"publisher said {line!r}"

    def command(text):
        pub.stdin.write(text + "\n")
        pub.stdin.flush()
        assert pub.stdout.readline().startswith("ok"), text

    w = {"dir": d, "rig_path": rig_path, "rig": rig, "syn": syn, "log": log, "command": command,
         "cameras": {c: v["topic"] for c, v in cams.items()}}
    yield w
    try:
        pub.stdin.write("quit\n")
        pub.stdin.flush()
    except OSError:
        pass
    try:
        assert pub.wait(20) == 0, "the publisher did not exit cleanly"
    finally:
        if pub.poll() is None:
            pub.kill()


def _cfg(world, **over) -> Ros2Config:
    base = {"domain_id": DOMAIN, "cameras": dict(world["cameras"]), "odometry": "/odom", "odom_frame": "odom",
            "base_frame": "base_link",
            "start_timeout_s": 8.0}
    base.update(over)
    return Ros2Config.model_validate(base)


def _read_for(runner, seconds: float) -> dict:
    got = {s.info.name: [] for s in runner.streams}

    def pump(s):
        for item in s.read():
            got[s.info.name].append(item)

    runner.start()
    threads = [threading.Thread(target=pump, args=(s,), daemon=True) for s in runner.streams]
    for t in threads:
        t.start()
    time.sleep(seconds)
    for s in runner.streams:
        s.stop()
    for t in threads:
        t.join(5)
        assert not t.is_alive(), "a stream did not stop"
    return got


def _sent(world) -> dict:
    """(name, stamp ns) -> (seq, sec, nanosec) of every message the publisher logged."""
    out = {}
    for line in world["log"].read_text().splitlines():
        r = json.loads(line)
        out[(r["name"], r["sec"] * 1_000_000_000 + r["ns"])] = (r["seq"], r["sec"], r["ns"])
    return out


def _expected_image(f, enc):
    """What the source must deliver for the simulator's frame ``f`` (NV12) sent as ``enc``."""
    if enc in ("bgr8", "png"):
        return f.to_bgr(), None, "bgr"
    if enc == "nv12":
        return f.image, f.chroma, "nv12"
    if enc == "mono8":
        return f.image, None, "gray"
    assert enc == "yuv422"
    c = np.repeat(f.chroma, 2, axis=0)
    p = np.empty((f.height, f.width, 2), np.uint8)
    p[:, 0::2, 0], p[:, 1::2, 0], p[:, :, 1] = c[:, :, 0], c[:, :, 1], f.image
    return p, None, "uyvy"


# --------------------------------------------------------------------------------------------- units (no DDS)


def _image(h, w, enc, data, step, stamp=1001.5):
    m = Image()
    m.height, m.width, m.encoding, m.step = h, w, enc, step
    m.data = np.ascontiguousarray(data).tobytes()
    stamp_to_msg(stamp, m.header.stamp)
    return m


def test_image_messages_convert_like_opencv():
    rng = np.random.default_rng(1)
    h, w = 40, 64
    bgr = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    pad = np.zeros((h, 16), np.uint8)
    f = frame_from_image(_image(h, w, "bgr8", np.concatenate([bgr.reshape(h, -1), pad], 1), w * 3 + 16), "c", 1)
    assert f.fmt == "bgr" and np.array_equal(f.image, bgr) and f.stamp == 1001.5
    f = frame_from_image(_image(h, w, "rgb8", bgr[:, :, ::-1].reshape(h, -1), w * 3), "c", 1)
    assert f.fmt == "rgb" and np.array_equal(f.to_bgr(), bgr)
    gray = bgr[:, :, 0]
    f = frame_from_image(_image(h, w, "mono8", gray, w), "c", 1)
    assert f.fmt == "gray" and np.array_equal(f.image, gray)
    i420 = cv2.cvtColor(bgr, cv2.COLOR_BGR2YUV_I420)
    y, u, v = i420[:h], i420[h: h + h // 4].reshape(h // 2, w // 2), i420[h + h // 4:].reshape(h // 2, w // 2)
    uv = np.stack([u, v], -1)
    nv12 = np.concatenate([y, uv.reshape(h // 2, w)])
    f = frame_from_image(_image(h, w, "nv12", nv12, w), "c", 1)
    assert f.fmt == "nv12" and np.array_equal(f.image, y) and np.array_equal(f.chroma, uv)
    np.testing.assert_array_equal(f.to_bgr(), cv2.cvtColor(nv12, cv2.COLOR_YUV2BGR_NV12))
    packed = rng.integers(0, 256, (h, w, 2), dtype=np.uint8)
    for enc, fmt, code in (("yuv422", "uyvy", cv2.COLOR_YUV2BGR_UYVY), ("uyvy", "uyvy", cv2.COLOR_YUV2BGR_UYVY),
                           ("yuv422_yuy2", "yuyv", cv2.COLOR_YUV2BGR_YUYV), ("yuyv", "yuyv", cv2.COLOR_YUV2BGR_YUYV)):
        f = frame_from_image(_image(h, w, enc, packed.reshape(h, -1), w * 2), "c", 1)
        assert f.fmt == fmt and np.array_equal(f.image, packed)
        np.testing.assert_array_equal(f.to_bgr(), cv2.cvtColor(packed, code))
    c = CompressedImage()
    c.format = "png"
    c.data = cv2.imencode(".png", bgr)[1].tobytes()
    stamp_to_msg(7.25, c.header.stamp)
    f = frame_from_image(c, "c", 1, compressed=True)
    assert f.fmt == "bgr" and np.array_equal(f.image, bgr) and f.stamp == 7.25
    # what is refused, with its reason
    for msg, reason, comp in ((_image(h, w, "bayer_rggb8", gray, w), "format", False),
                              (_image(h, w, "bgr8", bgr[: h // 2], w * 3), "layout", False),
                              (_image(h, w, "nv12", y, w), "layout", False),
                              (_image(h, w, "bgr8", bgr, w * 3, stamp=0.0), "stamp", False)):
        with pytest.raises(FrameError) as e:
            frame_from_image(msg, "c", 1, comp)
        assert e.value.reason == reason and "\n" not in str(e.value)
    c.data = b"not a png at all"
    with pytest.raises(FrameError) as e:
        frame_from_image(c, "c", 1, compressed=True)
    assert e.value.reason == "layout"
    c.format = "theora"
    with pytest.raises(FrameError) as e:
        frame_from_image(c, "c", 1, compressed=True)
    assert e.value.reason == "format"


def _cloud(rows, fields, point_step, row_pad=0, big=False):
    """A PointCloud2 from (H, W) rows of per-point dicts; fields [(name, offset, datatype, numpy type)]."""
    H, W = len(rows), len(rows[0])
    row_step = W * point_step + row_pad
    buf = bytearray(row_step * H)
    e = ">" if big else "<"
    for i, row in enumerate(rows):
        for j, p in enumerate(row):
            for name, off, _, nt in fields:
                b = np.array([p[name]], np.dtype(nt).newbyteorder(e)).tobytes()
                at = i * row_step + j * point_step + off
                buf[at: at + len(b)] = b
    m = PointCloud2()
    m.height, m.width, m.point_step, m.row_step, m.is_bigendian, m.is_dense = H, W, point_step, row_step, big, False
    pf = []
    for name, off, dt, _ in fields:
        f = PointField()
        f.name, f.offset, f.datatype, f.count = name, off, dt, 1
        pf.append(f)
    m.fields = pf
    m.data = bytes(buf)
    return m


@pytest.mark.parametrize("big", [False, True], ids=["little", "big-endian"])
def test_pointcloud2_with_odd_offsets_and_point_step(big):
    rng = np.random.default_rng(2)
    H, W = 3, 5
    P = rng.normal(0, 10, (H, W, 3)).astype(np.float32)
    P[1, 2] = np.nan  # no return
    P[2, 4, 1] = np.inf
    I = rng.uniform(0, 100, (H, W)).astype(np.float32)
    T = (np.arange(H * W, dtype=np.uint32) * 1000).reshape(H, W)
    F32, U32, U8 = PointField.FLOAT32, PointField.UINT32, PointField.UINT8
    # z first, x at an odd offset, y after a byte of padding, point_step 23, padded rows
    fields = [("z", 0, F32, np.float32), ("ring", 4, U8, np.uint8), ("x", 5, F32, np.float32), ("y", 10, F32, np.float32),
              ("intensity", 14, F32, np.float32), ("t", 18, U32, np.uint32)]
    rows = [[{"x": P[i, j, 0], "y": P[i, j, 1], "z": P[i, j, 2], "ring": i, "intensity": I[i, j], "t": T[i, j]}
             for j in range(W)] for i in range(H)]
    pts, inten, t = cloud_points(_cloud(rows, fields, 23, row_pad=7, big=big))
    keep = np.isfinite(P.reshape(-1, 3)).all(1)
    assert keep.sum() == H * W - 2
    np.testing.assert_array_equal(pts, P.reshape(-1, 3)[keep])
    np.testing.assert_array_equal(inten, I.reshape(-1)[keep])
    np.testing.assert_allclose(t, (T.reshape(-1)[keep] * 1e-9).astype(np.float32))  # Ouster's t: ns
    # unorganized (height 1), no intensity, no time
    flat = _cloud([[{"x": 1.5, "y": -2.0, "z": 0.25}, {"x": 3.0, "y": 0.0, "z": -1.0}]],
                  [("x", 0, F32, np.float32), ("y", 4, F32, np.float32), ("z", 8, F32, np.float32)], 16)
    pts, inten, t = cloud_points(flat)
    np.testing.assert_array_equal(pts, [[1.5, -2.0, 0.25], [3.0, 0.0, -1.0]])
    assert inten is None and t is None
    with pytest.raises(BadMessage, match="without x y z"):
        cloud_points(_cloud([[{"a": 1.0, "b": 2.0, "c": 3.0}]],
                            [("a", 0, F32, np.float32), ("b", 4, F32, np.float32), ("c", 8, F32, np.float32)], 12))
    with pytest.raises(BadMessage, match="not a float"):
        cloud_points(_cloud([[{"x": 1, "y": 2, "z": 3}]],
                            [("x", 0, U32, np.uint32), ("y", 4, U32, np.uint32), ("z", 8, U32, np.uint32)], 12))


def test_camera_info_comparison(world):
    m = world["rig"].cameras["front"].model
    ci = CameraInfo()
    ci.width, ci.height, ci.distortion_model = m.width, m.height, "plumb_bob"
    ci.k = m.K.ravel().tolist()
    ci.d = [float(v) for v in m.dist]
    assert camera_info_mismatch(ci, m, 1.0, 1e-3) == []
    K = m.K.copy()
    K[0, 0] += 0.5  # within the pixel tolerance
    ci.k = K.ravel().tolist()
    assert camera_info_mismatch(ci, m, 1.0, 1e-3) == []
    K[0, 0] += 2.0
    ci.k = K.ravel().tolist()
    diff = camera_info_mismatch(ci, m, 1.0, 1e-3)
    assert len(diff) == 1 and diff[0].startswith(f"fx {m.fx + 2.5:.3f} vs {m.fx:.3f}")
    ci.k = m.K.ravel().tolist()
    ci.width = m.width * 2
    ci.d = [float(v) + 0.01 for v in m.dist]
    diff = camera_info_mismatch(ci, m, 1.0, 1e-3)
    assert any(d.startswith("size 640x200") for d in diff) and any(d.startswith("distortion") for d in diff)
    ci.width, ci.distortion_model, ci.d = m.width, "equidistant", [0.0] * 4
    assert any("distortion model" in d for d in camera_info_mismatch(ci, m, 1.0, 1e-3))
    # the checks of the file imports (calib.camera_files.camera_info_model): count vs model, numbers
    ci.distortion_model, ci.d = "plumb_bob", [float(v) for v in m.dist[:4]]
    assert camera_info_mismatch(ci, m, 1.0, 1e-3) == ["d: plumb_bob has 5 coefficients, got 4; give all 5 (zeros "
                                                      "for an undistorted camera) or fix distortion_model"]
    ci.d = [float("nan")] * 5
    assert "not finite" in camera_info_mismatch(ci, m, 1.0, 1e-3)[0]
    ci.distortion_model, ci.d = "", []  # a driver's undistorted camera
    assert camera_info_mismatch(ci, m, 1.0, 10.0) == []
    ci.k = [0.0] * 9
    assert any("all zeros" in d for d in camera_info_mismatch(ci, m, 1.0, 1e-3))


def test_stamps_round_trip_to_the_nanosecond():
    m = Image()
    for t in (0.0, 1.0, 1001.016, 1.7e9 + 0.123456789, 12.999999999):
        stamp_to_msg(t, m.header.stamp)
        assert 0 <= m.header.stamp.nanosec < 1_000_000_000
        assert abs(stamp_of(m.header.stamp) - t) <= 1e-9 * max(1.0, abs(t)) * 2


def test_without_rclpy_one_line_naming_the_extra(world, tmp_path):
    """No rclpy: every other source and `edge --help` work; a ros2 config exits 2 with one line."""
    bundle = fixture_bundle(tmp_path, conv_channels=0)
    cfg = daemon_config(tmp_path, world["rig_path"], bundle, tmp_path / "cache",
                        sources=[{"kind": "ros2", "domain_id": DOMAIN}], ros2_outputs={"enabled": True})
    block = ("import sys, importlib.abc\n"
             "class B(importlib.abc.MetaPathFinder):\n"
             "    def find_spec(self, name, path, target=None):\n"
             "        if name.split('.')[0] in ('rclpy', 'sensor_msgs', 'nav_msgs', 'std_msgs'):\n"
             "            raise ImportError(f'No module named {name!r}')\n"
             "sys.meta_path.insert(0, B())\n"
             "from edge.cli import main\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-c", block + "sys.exit(main(['--help']))"], capture_output=True, text=True,
                       env=env, timeout=120)
    assert r.returncode == 0 and "run" in r.stdout, r.stderr
    # and the two computers over ROS 2 (split.transport ros2): the mapper says it before it starts
    # anything (in the same interpreter: one start-up fewer)
    (tmp_path / "split").mkdir()
    cfg2 = daemon_config(tmp_path / "split", world["rig_path"], bundle, tmp_path / "cache",
                         split={"transport": "ros2", "domain_id": DOMAIN})
    code = block + (f"import edge.sources, edge.config\nassert 'rclpy' not in sys.modules\n"
                    f"rc = main(['run', '--role', 'mapper', '--config', {str(cfg2)!r}, '--out', {str(tmp_path / 'm')!r}])\n"
                    "print('MAPPER-RC', rc, file=sys.stderr, flush=True)\n"
                    f"sys.exit(main(['run', '--config', {str(cfg)!r}, '--out', {str(tmp_path / 'out')!r}, '--duration', '1']))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=180)
    assert r.returncode == 2 and "MAPPER-RC 2" in r.stderr, (r.stdout, r.stderr)
    mapper_err, _, source_err = r.stderr.partition("MAPPER-RC 2")
    for err, where in ((mapper_err, "split.transport ros2"), (source_err, "sources[0]")):
        lines = [ln for ln in err.splitlines() if "rclpy" in ln]
        assert len(lines) == 1 and "pip install 'earlap-edge[ros2]'" in lines[0] and where in lines[0], r.stderr


def test_the_shipped_fastdds_profile_is_the_measured_one_and_fast_dds_loads_it():
    """edge/config/fastdds_shm.xml is the profile bench/ros2cost.py measured (the committed result
    records the XML it ran with; comments aside, the same elements), and a participant started
    with FASTDDS_DEFAULT_PROFILES_FILE pointing at it maps a shared-memory segment of its size."""
    import xml.etree.ElementTree as ET

    from edge.config import fastdds_profile_path

    path = fastdds_profile_path()
    shipped = ET.canonicalize(path.read_text(), strip_text=True)
    results = sorted((ROOT / "bench" / "results").glob("*/ros2cost.json"))
    assert results
    for r in results:
        measured = json.loads(r.read_text())["fastdds_large_shm_profile"]
        assert ET.canonicalize(measured, strip_text=True) == shipped, r
    seg = int(ET.fromstring(path.read_text()).find(".//{*}segment_size").text)
    code = ("import os, sys, time\n"
            "from edge.sources.ros2msg import RosNode\n"
            "before = set(os.listdir('/dev/shm'))\n"
            "r = RosNode('earlap_profile_probe', '', int(sys.argv[1]), 'test')\n"
            "time.sleep(0.3)\n"
            "new = [os.path.getsize('/dev/shm/' + f) for f in set(os.listdir('/dev/shm')) - before]\n"
            "r.close()\n"
            "print(max(new, default=0))\n")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "FASTDDS_DEFAULT_PROFILES_FILE": str(path)}
    r = subprocess.run([sys.executable, "-c", code, str(DOMAIN)], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert int(r.stdout.split()[-1]) >= seg, (r.stdout, r.stderr[-2000:])  # the default segment is ~0.5 MB


# --------------------------------------------------------------------------------------------- over DDS


def test_replay_delivers_the_synthetic_rig_exactly(world):
    # depth 50 (5 s at 10 frames/s): the reader here is a test thread on a shared, loaded machine;
    # with the default 5 a reader starved for 0.5 s drops a frame, which is the queue working, not a
    # wrong delivery (dropping is tested on its own)
    runner = Ros2Source(_cfg(world, qos="reliable", depth=50), world["rig"])()
    try:
        kinds = {s.info.name: (s.info.kind, s.info.pixel_format) for s in runner.streams}
        assert kinds["front_left"] == ("camera", "nv12") and kinds["rear_left"] == ("camera", "uyvy")
        assert kinds["lidar"][0] == "lidar" and kinds["odometry"][0] == "odometry"
        got = _read_for(runner, 3.0)
        stats = {s.info.name: dict(s.stats) for s in runner.streams}
    finally:
        runner.close()
    sent = _sent(world)
    ref = SyntheticSource(world["syn"].model_copy(update={"speed": 0.0}), world["rig"], progress=False)()
    cams = {s.info.name: s for s in ref.streams if s.info.kind == "camera"}
    for cam, enc in ENC.items():
        frames = got[cam]
        assert len(frames) >= 10, (cam, stats[cam])  # 10 frames/s for 3 s, less start-up
        assert stats[cam]["rejected"] == 0 and stats[cam]["dropped"] == 0, stats[cam]
        for f in frames:
            seq, sec, ns = sent[(cam, round(f.stamp * 1e9))]
            assert f.stamp == sec + ns * 1e-9  # the header stamp, exactly
            simf = cams[cam].frame_at(seq)
            assert abs(f.stamp - (simf.stamp + OFFSET)) < 1e-6
            img, chroma, fmt = _expected_image(simf, enc)
            assert f.fmt == fmt and np.array_equal(f.image, img), (cam, seq)
            if chroma is not None:
                assert np.array_equal(f.chroma, chroma)
    # LiDAR: the simulator's points less the no-returns (NaN on the wire), intensity and time parsed
    scans = got["lidar"]
    assert len(scans) >= 4 and stats["lidar"]["rejected"] == 0
    lid = next(s for s in ref.streams if s.info.kind == "lidar")
    by_seq = {}
    want = max(sent[("lidar", round(s.stamp * 1e9))][0] for s in scans)
    for sc in lid.read():
        by_seq[sc.seq] = sc
        if sc.seq >= want:
            lid.stop()
    for sc in scans:
        seq, sec, ns = sent[("lidar", round(sc.stamp * 1e9))]
        assert sc.stamp == sec + ns * 1e-9
        P = by_seq[seq].points
        hit = np.any(P != 0, axis=1)
        np.testing.assert_array_equal(sc.points, P[hit])
        np.testing.assert_array_equal(sc.intensity, (np.arange(P.shape[0]) % 255)[hit].astype(np.float32))
        assert sc.time is not None and sc.time.shape == (int(hit.sum()),)
    # odometry: the route's poses (through a quaternion: within rounding)
    poses = got["odometry"]
    assert len(poses) >= 20 and stats["odometry"]["rejected"] == 0
    od = next(s for s in ref.streams if s.info.kind == "odometry")
    want = max(sent[("odometry", round(p.stamp * 1e9))][0] for p in poses)
    ref_poses = {}
    for p in od.read():
        ref_poses[p.seq] = p
        if p.seq >= want:
            od.stop()
    for p in poses:
        seq, sec, ns = sent[("odometry", round(p.stamp * 1e9))]
        assert p.stamp == sec + ns * 1e-9 and p.frame == "odom"
        np.testing.assert_allclose(p.T_world_base, ref_poses[seq].T_world_base, atol=1e-9)


def _refusal(world, **over) -> str:
    with pytest.raises(UserError) as e:
        Ros2Source(_cfg(world, **over), world["rig"], "sources[0]")()
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("sources[0]: ros2"), msg
    return msg


def test_start_up_refusals_are_one_line(world, caplog):
    cams = dict(world["cameras"])
    # a topic of the wrong message type
    msg = _refusal(world, cameras={**cams, "front": "/bad/string"})
    assert "/bad/string (camera front) is std_msgs/msg/String, expected sensor_msgs/msg/Image or" in msg
    # CameraInfo that does not match the rig: the numbers; warn: it starts
    wrong = {**cams, "front": {"topic": cams["front"], "camera_info": "/bad/camera_info"}}
    m = world["rig"].cameras["front"].model
    msg = _refusal(world, cameras=wrong)
    assert f"fx {m.fx * 1.1:.3f} vs {m.fx:.3f}" in msg and f"fy {m.fy * 1.1:.3f} vs {m.fy:.3f}" in msg
    assert "camera_info: warn" in msg
    with caplog.at_level("WARNING", logger="edge.sources.ros2"):
        Ros2Source(_cfg(world, cameras=wrong, camera_info="warn", lidar=None, odometry=None), world["rig"])().close()
    assert any("does not match rig camera front" in r.getMessage() for r in caplog.records)
    # a cloud without x y z floats
    msg = _refusal(world, lidar="/bad/points")
    assert "/bad/points: PointCloud2 without x y z fields (has a, b, c)" in msg
    # a cloud in another frame than the rig LiDAR's (the publisher's clouds are in "lidar", its name)
    msg = _refusal(world, lidar_frame="os_sensor")
    assert "/lidar/points: cloud in frame 'lidar', configured lidar_frame is 'os_sensor'" in msg and "null for any" in msg
    # odometry in another frame
    msg = _refusal(world, odom_frame="map")
    assert "odometry in frame 'odom', configured odom_frame is 'map'" in msg
    # a best-effort publisher and a reliable subscription
    msg = _refusal(world, odometry="/bad/odom_be", qos="reliable", lidar=None)
    assert "/bad/odom_be (odometry) is published best effort" in msg and "qos: sensor_data" in msg
    # odometry auto with two Odometry topics published
    assert "2 Odometry topics are published (/bad/odom_be, /odom)" in _refusal(world, odometry="auto")
    # a camera topic nobody publishes (its type cannot be found), the near miss listed
    msg = _refusal(world, cameras={**cams, "front": "/front/color/image"}, start_timeout_s=4.0)  # discovery: < 4 s
    assert "/front/color/image (camera front) has no publisher after 4 s" in msg and "/front/color/image_raw (Image)" in msg
    # a rig camera the rig does not have
    assert "not in the rig" in _refusal(world, cameras={"nose": "/nose/image"})


def test_running_rejections_are_counted_not_fatal(world, tmp_path):
    # the rig's cameras at another size: every frame is refused as "size" (CameraInfo not looked at)
    big = load_rig(small_rig(tmp_path, 352, 220))
    runner = Ros2Source(_cfg(world, camera_info="ignore", cameras={"front": world["cameras"]["front"]}), big)()
    try:
        odo = next(s for s in runner.streams if s.info.kind == "odometry")
        odo.odom_frame = "map"  # as if the odometry changed frames while running
        lid = next(s for s in runner.streams if s.info.kind == "lidar")
        assert lid.frame == "lidar"  # auto: the rig LiDAR's name
        lid.frame = "os_sensor"  # as if the driver's frame changed
        got = _read_for(runner, 2.0)
        stats = {s.info.name: dict(s.stats) for s in runner.streams}
    finally:
        runner.close()
    bad = got["front"]
    assert len(bad) >= 5 and all(f.image is None and f.meta["reason"] == "size" for f in bad)
    assert stats["front"]["rejected_reasons"] == {"size": len(bad)}
    assert got["odometry"] == [] and stats["odometry"]["rejected_reasons"]["frame"] >= 10
    # clouds in another frame: bad scans (the daemon counts them too), one line each, the stream goes on
    scans = got["lidar"]
    assert len(scans) >= 2 and stats["lidar"]["rejected_reasons"] == {"frame": len(scans)}
    assert all(sc.points is None and sc.meta["bad"] == "cloud in frame 'lidar', configured lidar_frame is 'os_sensor'"
               for sc in scans)


def test_outputs_count_what_they_publish_and_what_fails():
    """Ros2Outputs.summary(): per output the messages published and the publishes that failed
    (counted with the daemon too, never raised); summary.json carries it as ros2_outputs."""
    from types import SimpleNamespace

    from edge.ros2_outputs import Ros2Outputs, Ros2OutputsConfig

    counted = []
    daemon = SimpleNamespace(count=lambda kind, n=1, detail=None: counted.append((kind, detail)))
    cfg = Ros2OutputsConfig(enabled=True, domain_id=DOMAIN, node_name="earlap_test_counts", diagnostics=None,
                            markers="/earlap/test_counts/objects", reports="/earlap/test_counts/reports",
                            detections="/earlap/test_counts/detections")
    out = Ros2Outputs(cfg, daemon)

    def report(oid):
        return SimpleNamespace(object_id=oid, label=0, position=(1.0, 2.0, 0.5), last_stamp=1001.0,
                               median_confidence=0.8, n_obs=3, header_json=lambda: b'{"object_id": "%s"}' % oid.encode())

    try:
        out.start()  # the DELETEALL: not counted
        out.reports([report("a"), report("b")])
        assert out.summary()["published"] == {"markers": 1, "reports": 2, "detections": 0}

        def refuse(msg):
            raise RuntimeError("context shut down")

        out._pub["reports"] = SimpleNamespace(publish=refuse)
        out.reports([report("c")])
    finally:
        out.close(linger_s=0.2)
    s = out.summary()
    assert s["published"] == {"markers": 2, "reports": 2, "detections": 0}
    assert s["failed"] == {"markers": 0, "reports": 1, "detections": 0} and s["failed_total"] == 1
    assert s["topics"]["reports"] == "/earlap/test_counts/reports" and s["domain_id"] == DOMAIN
    assert s["acked_at_close"]["markers"] is True and s["acked_at_close"]["reports"] is False  # the stub has no acks
    assert counted == [("ros2_output_failed", "publishing reports: RuntimeError: context shut down")]


def _outputs_listener(domain: int):
    """A separate node that records what the daemon publishes."""
    from diagnostic_msgs.msg import DiagnosticArray
    from std_msgs.msg import String
    from visualization_msgs.msg import MarkerArray

    from edge.sources.ros2msg import qos_profile

    ros = RosNode("earlap_test_listener", "", domain, "test")
    rec = {"markers": [], "reports": [], "diagnostics": [], "detections": []}
    for key, cls, topic in (("markers", MarkerArray, "/earlap/objects"), ("reports", String, "/earlap/reports"),
                            ("diagnostics", DiagnosticArray, "/diagnostics"), ("detections", String, "/earlap/detections")):
        # the map topics are latched (transient local): this listener gets every report even when its
        # discovery of the daemon's publisher completes after the first commit (it did on a fast machine)
        qos = qos_profile("reliable", 50, latched=key in ("markers", "reports"))
        ros.node.create_subscription(cls, topic, lambda m, k=key: rec[k].append((time.monotonic(), m)), qos)
    return ros, rec


@pytest.mark.slow
def test_daemon_runs_on_ros2_topics_and_publishes_its_results(world, tmp_path):
    """The daemon on the replay (sensor-data QoS), one camera silent for 2.5 s; its markers,
    report headers, diagnostics and detections seen by another node."""
    from edge.artifacts import ARTIFACTS

    bundle = fixture_bundle(tmp_path)
    src = {"kind": "ros2", "domain_id": DOMAIN, "cameras": dict(world["cameras"]), "odometry": "/odom", "odom_frame": "odom",
           "start_timeout_s": 8.0}
    out_cfg = {"enabled": True, "domain_id": DOMAIN, "detections": "/earlap/detections", "frame_id": "odom"}
    cfg_path = daemon_config(tmp_path, world["rig_path"], bundle, tmp_path / "unused", sources=[src], ros2_outputs=out_cfg,
                             rate={"hz": 2.0, "stall_after_s": 0.6},
                             filters={"color": {"enabled": False}, "comms": {"min_observations": 1}})
    ros, rec = _outputs_listener(DOMAIN)
    try:
        dm = Daemon(load_config(cfg_path), cfg_path.parent, tmp_path / "out", duration_s=9.0, progress=False,
                    install_signals=False)
        dm.open()
        dm.plan(echo=lambda line: None)
        marks = {}
        # marks in the clock of the diagnostics' header stamps (the node's: system time)
        timers = [threading.Timer(3.0, lambda: (marks.setdefault("silent", time.time()),
                                                world["command"]("silence rear_left"))),
                  threading.Timer(5.5, lambda: (marks.setdefault("resumed", time.time()),
                                                world["command"]("resume rear_left")))]
        for t in timers:
            t.start()
        s = dm.run()
        for t in timers:
            t.join()
        # the last messages on their way: the listener's callbacks run on its own thread, which
        # falls behind on a busy machine; wait (bounded) until it has every report and marker array
        # published (both latched and reliable), not for a fixed time
        pub = s["ros2_outputs"]["published"]
        t_end = time.monotonic() + 60.0
        def arrays_with_objects():
            return sum(1 for _, a in list(rec["markers"]) if any(m.ns == "earlap/objects" for m in a.markers))

        while time.monotonic() < t_end and (len(rec["reports"]) < pub["reports"] or arrays_with_objects() < pub["markers"]):
            time.sleep(0.05)
    finally:
        ros.close()
    cams = s["cameras"]
    for c in ENC:
        assert cams[c]["inferences"] >= 4 and cams[c]["frames_bad"] == 0, (c, cams[c])
    rl = cams["rear_left"]
    assert rl["stalls"] >= 1 and len(rl["rejoin_ms"]) >= 1, rl  # silent topic = stalled camera, and it came back
    st = s["stages"]
    assert st["f1_detections"] == 2 * st["frames_inferred"] == st["f2_kept"]  # the fixture graph: 2 boxes a frame
    assert st["f3_observations"] > 0 and st["f4_reports"] >= 1, st
    assert {k for k in s["errors"] if not k.startswith(("no_scan", "no_pose"))} == set(), s["errors"]
    # markers: a sphere and a label per reported object, in the class's colour
    arrays = [m for _, m in rec["markers"]]
    spheres = [mk for a in arrays for mk in a.markers if mk.ns == "earlap/objects"]
    labels = [mk for a in arrays for mk in a.markers if mk.ns == "earlap/labels"]
    assert spheres and len(spheres) == len(labels) and spheres[0].header.frame_id == "odom"
    headers = [json.loads(m.data) for _, m in rec["reports"]]
    assert len(headers) == st["f4_reports"] == len(spheres)
    for h, sp, lb in zip(headers, spheres, labels):
        cls = ARTIFACTS[h["class"]]
        assert (sp.pose.position.x, sp.pose.position.y, sp.pose.position.z) == pytest.approx(h["position"])
        assert (round(sp.color.b * 255), round(sp.color.g * 255), round(sp.color.r * 255)) == cls.colors_bgr[0]
        assert lb.text == f"{h['label']} {h['median_confidence']:.2f} n={h['n_obs']}"
        assert h["schema"] and h["robot_id"] == "test"
    # summary.json counts what was published: what the listener received
    pub = s["ros2_outputs"]
    assert pub["failed_total"] == 0 and pub["published"]["reports"] == len(headers), pub
    assert pub["published"]["markers"] == sum(1 for a in arrays if any(m.ns == "earlap/objects" for m in a.markers))
    # every inferred frame's detections were published; the listener, in this process and behind
    # keep-last histories (the writer's and its own), receives all of them only when its thread keeps
    # up, which depends on how busy the machine is (a niced training run beside the suite lost 99 of
    # 415): so received <= published, and each one received is an inferred frame's
    assert pub["published"]["detections"] == st["frames_inferred"] and pub["acked_at_close"]["reports"] is True
    assert 0 < len(rec["detections"]) <= pub["published"]["detections"]
    assert pub["published"]["diagnostics"] >= len(rec["diagnostics"]) >= 5  # the first may precede the match
    # diagnostics at 1 Hz: the daemon and every camera; rear_left not active while silent
    diags = rec["diagnostics"]
    assert len(diags) >= 5
    names = {st_.name for _, d in diags for st_ in d.status}
    assert {"earlap: daemon"} | {f"earlap: camera {c}" for c in ENC} <= names
    daemon_vals = {kv.key: kv.value for kv in diags[-1][1].status[0].values}
    assert daemon_vals["guarantee"] == "True" and daemon_vals["rung"] and "outbox_backlog" in daemon_vals
    during = [st_.message for _, d in diags if marks["silent"] + 1.0 < d.header.stamp.sec + 1e-9 * d.header.stamp.nanosec
              < marks["resumed"] for st_ in d.status if st_.name == "earlap: camera rear_left"]
    assert "stalled" in during, during
    # detections: inferred frames (all of them when the listener kept up), 2 boxes each
    dets = [json.loads(m.data) for _, m in rec["detections"]]
    assert 0 < len(dets) <= st["frames_inferred"] and all(d["camera"] in ENC for d in dets)
    assert all(len(d["detections"]) == 2 and len(d["detections"][0]["box"]) == 4 for d in dets)


def test_a_reader_that_falls_behind_loses_the_oldest_and_counts_it():
    """The stream's bounded queue (``depth``): a reader behind by more than ``depth`` messages gets
    the newest ones; what was dropped is counted, before the run apart from during it."""
    from edge.sources.base import StreamInfo
    from edge.sources.ros2 import _TopicStream

    class Echo(_TopicStream):
        def convert(self, msg, seq):
            return msg

    class Owner:
        def release(self, s):
            pass

    s = Echo(StreamInfo("cam", "camera"), "/cam", object, 3, Owner())
    for k in range(2):
        s.push(k)
    s.begin()  # what queued up before the run is stale
    assert s.stats["dropped_before_start"] == 2 and s.peek() is None
    for k in range(10, 15):
        s.push(k)  # 5 messages into a queue of 3, nobody reading
    assert s.stats["dropped"] == 2 and s.stats["messages"] == 7
    got = []
    for item in s.read():
        got.append(item)
        if len(got) == 3:
            s.stop()
    assert got == [12, 13, 14] and s.stats["delivered"] == 3
