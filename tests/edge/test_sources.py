"""Sources: the synthetic rig (pattern, cache, route, faults), OpenCV, image folders, ROS bags.

References: OpenCV's own NV12 conversion and encoders, the arrays that were written into the
bags and folders, hand-computed stamps.
"""

from __future__ import annotations

import json
import subprocess
import math
import sys
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib import load_rig
from earlap.errors import UserError
from edge.sharpness import frame_stats
from edge.sources import (
    BagConfig,
    BagSource,
    CameraFrame,
    FolderConfig,
    FolderSource,
    OpenCVConfig,
    OpenCVSource,
    Pacer,
    SyntheticConfig,
    check_frame,
)
from edge.types import FrameError
from edge.sources.folder import read_timestamps, stamp_from_name
from edge.sources.opencv import classify_uri
from sim.rendercache import cache_key
from sim.source import SyntheticRunner, SyntheticSource

sys.path.insert(0, str(Path(__file__).parent))
from _daemon_kit import small_rig  # noqa: E402

CAMS = ["front", "front_left", "rear_left", "rear_right", "front_right"]


# --------------------------------------------------------------------------------------------- base


def test_pacer_due_times():
    p = Pacer(2.0, stamp0=10.0)
    p.start(anchor=100.0)
    assert p.due(10.0) == 100.0
    assert p.due(12.0) == pytest.approx(101.0)
    stop = threading.Event()
    stop.set()
    assert p.wait(0.0, stop) is False  # a stop request wins
    assert Pacer(0.0).wait(1e9, threading.Event()) is True  # speed 0: no pacing
    with pytest.raises(ValueError):
        Pacer(-1)


def test_check_frame_and_conversions():
    rng = np.random.default_rng(0)
    bgr = rng.integers(0, 256, (40, 64, 3), dtype=np.uint8)
    i420 = cv2.cvtColor(bgr, cv2.COLOR_BGR2YUV_I420)
    y, u, v = i420[:40], i420[40:50].reshape(20, 32), i420[50:].reshape(20, 32)
    uv = np.stack([u, v], -1)
    f = CameraFrame("c", 1.0, 1, y, "nv12", uv)
    check_frame(f)
    nv12 = np.concatenate([y, uv.reshape(20, 64)])
    np.testing.assert_array_equal(f.to_bgr(), cv2.cvtColor(nv12, cv2.COLOR_YUV2BGR_NV12))
    assert f.luma_view()[1] == "y" and f.luma_view()[0] is y
    yuyv = cv2.cvtColor(bgr, cv2.COLOR_BGR2YUV_YUYV) if hasattr(cv2, "COLOR_BGR2YUV_YUYV") else None
    if yuyv is not None:
        g = CameraFrame("c", 1.0, 1, yuyv, "yuyv")
        check_frame(g)
        np.testing.assert_array_equal(g.to_bgr(), cv2.cvtColor(yuyv, cv2.COLOR_YUV2BGR_YUYV))
        np.testing.assert_array_equal(g.luma_view()[0], yuyv[:, :, 0])
    rgb = CameraFrame("c", 0.0, 0, bgr[:, :, ::-1].copy(), "rgb")
    np.testing.assert_array_equal(rgb.to_bgr(), bgr)
    for bad, reason in [
        (CameraFrame("c", 0.0, 0, None), "none"),
        (CameraFrame("c", 0.0, 0, bgr.astype(np.float32)), "dtype"),
        (CameraFrame("c", 0.0, 0, bgr[:, :, :2]), "shape"),
        (CameraFrame("c", 0.0, 0, y, "nv12", None), "chroma"),
        (CameraFrame("c", float("nan"), 0, bgr), "stamp"),
        (CameraFrame("c", 0.0, 0, bgr, "rgb565"), "format"),
        (CameraFrame("c", 0.0, 0, bgr[:4, :4]), "size"),
    ]:
        with pytest.raises(FrameError) as e:
            check_frame(bad)
        assert e.value.reason == reason


# --------------------------------------------------------------------------------------------- synthetic


@pytest.fixture(scope="module")
def syn(tmp_path_factory):
    d = tmp_path_factory.mktemp("syn")
    rig = load_rig(small_rig(d))
    cfg = SyntheticConfig(seed=5, route={"length_m": 4.0, "duration_s": 6.0, "turn_deg_s": 180.0},
                          world={"n_artifacts": 4, "n_distractors": 2}, cache_dir=str(d / "cache"), workers=1)
    runner = SyntheticSource(cfg, rig, progress=False)()
    return cfg, rig, runner, d


def test_synthetic_streams_and_timeline(syn):
    cfg, rig, runner, _ = syn
    kinds = [(s.info.name, s.info.kind) for s in runner.streams]
    assert kinds == [(c, "camera") for c in CAMS] + [("lidar", "lidar"), ("odometry", "odometry")]
    assert runner.cycle_s == pytest.approx(6.0)
    assert runner.speed_mps == pytest.approx(2 * 4.0 / 5.0)  # 1 s of the 6 s is the turn
    n = runner.frames_per_cycle
    assert n == 150 and runner.K == math.ceil(150 / 7)
    cam = runner.streams[2]
    for i in (0, 1, 3, 4, 7, 149, 150, 301):
        f = cam.frame_at(i)
        cyc, li = divmod(i, n)
        assert f.meta["delivered"] == pytest.approx(cyc * 6.0 + li / 25.0 + runner.phases[2])  # 25 Hz
        assert f.meta["sharp"] == (li % 7 == 0)
        k, j = divmod(li, 7)
        assert f.meta["key"] == min(k, runner.K - 1)
        # stamped with the capture time of its content: the keyframe's, + 1 ms per place in the group
        assert f.stamp == pytest.approx(cyc * 6.0 + 7 * k / 25.0 + runner.phases[2] + 0.001 * j)
        assert f.fmt == "nv12" and f.image.shape == (200, 320) and f.chroma.shape == (100, 160, 2)
        check_frame(f)
    # a camera's phase offsets its stamps: cameras do not fire in lockstep
    assert len({round(runner.phases[c], 6) for c in range(5)}) == 5


def test_sharp_keyframes_outrank_their_blurred_twins(syn):
    _, _, runner, _ = syn
    for s in runner.streams[:5]:
        for k in range(runner.K):
            sharp = s.frame_at(k * 7)
            twin = s.frame_at(k * 7 + 1)
            assert twin.meta["key"] == k and twin.chroma is not None
            np.testing.assert_array_equal(twin.chroma, sharp.chroma)  # the twin shares the keyframe's colour
            assert frame_stats(sharp.image, "y").sharpness > 1.5 * frame_stats(twin.image, "y").sharpness


def test_nv12_frames_convert_like_opencv(syn):
    _, _, runner, _ = syn
    f = runner.streams[0].frame_at(14)
    nv12 = np.concatenate([f.image, np.ascontiguousarray(f.chroma).reshape(100, 320)])
    np.testing.assert_array_equal(f.to_bgr(), cv2.cvtColor(nv12, cv2.COLOR_YUV2BGR_NV12))


def test_ground_truth_labels_and_route(syn):
    cfg, rig, runner, _ = syn
    gt = runner.ground_truth
    ids = {a["id"] for a in gt.artifacts}
    assert len(gt.artifacts) == 4 and gt.seen_any <= ids and gt.seen_any
    for c in CAMS:
        for labs in runner.cache.labels[c]:
            for lab in labs:
                x1, y1, x2, y2 = lab["box"]
                assert 0 <= x1 < x2 <= 320 and 0 <= y1 < y2 <= 200 and lab["artifact_id"] in ids
    oab = runner.oab
    for t in np.linspace(0.1, oab.out_s - 0.1, 7):  # the way back passes the same places facing the other way
        a, b = oab.pose(t), oab.pose(oab.cycle_s - t)
        np.testing.assert_allclose(a[:3, 3], b[:3, 3], atol=1e-9)
        np.testing.assert_allclose(a[:3, 0], -b[:3, 0], atol=1e-9)
    mid = oab.pose(oab.out_s + oab.turn_s / 2)  # turning in place at the far end
    np.testing.assert_allclose(mid[:3, 3], oab.pose(oab.out_s)[:3, 3], atol=1e-9)
    assert abs(mid[:3, 0] @ oab.pose(oab.out_s)[:3, 0]) < 1e-6  # 90 degrees through the turn


def test_lidar_and_odometry_streams(syn):
    cfg, rig, runner, _ = syn
    lid = runner.streams[5]
    scan = next(iter(lid.read()))
    assert scan.points.shape == (16 * 512, 3) and scan.points.dtype == np.float32
    r = np.linalg.norm(scan.points, axis=1)
    hit = r > 0
    assert hit.mean() > 0.5 and r[hit].min() >= 0.29 and r[hit].max() <= 120.0
    # organized: point (ring, col) lies along that beam's ray
    from sim.lidar import lidar_rays

    rays = lidar_rays(16, 512, *rig.lidar.vfov_deg).reshape(-1, 3)
    np.testing.assert_allclose(scan.points[hit] / r[hit, None], rays[hit], atol=1e-5)
    lid.stop()
    od = runner.streams[6]
    p = next(iter(od.read()))
    np.testing.assert_allclose(p.T_world_base, runner.oab.pose(0.0), atol=1e-12)
    od.stop()


def test_cache_key_and_reuse(syn):
    cfg, rig, runner, d = syn
    key = cache_key(cfg, rig, CAMS)
    assert runner.cache.path.name == key
    assert cache_key(_with(cfg, speed=3.0, faults=[{"target": "front", "kind": "stall"}], workers=2), rig, CAMS) == key
    assert cache_key(_with(cfg, seed=6), rig, CAMS) != key
    assert cache_key(cfg, rig, CAMS[:2]) != key
    man = json.loads((runner.cache.path / "manifest.json").read_text())
    K, S = runner.K, 60
    assert man["total_bytes"] == 5 * K * (320 * 200 * 5 // 2) + S * 16 * 512 * 2
    again = SyntheticSource(cfg, rig, progress=False)()
    assert again.cache.path == runner.cache.path
    assert json.loads((again.cache.path / "manifest.json").read_text())["build_s"] == man["build_s"]  # not rebuilt
    assert not list(Path(cfg.cache_dir).glob(".build-*"))  # no half-built leftovers


def test_cache_key_ignores_the_replay_and_the_replay_kernel_is_ready_before_the_run(syn):
    """The key hashes the modules that build a cache, not the replay (sim/source.py): no module of
    the key imports it, so editing the replay cannot change a cache's content. And the runner
    compiles its scan kernel for the cache's read-only range images when it is made, not in the
    LiDAR thread after the daemon's table started (a fresh checkout's 235 ms gap)."""
    import ast

    from sim.rendercache import REPLAY_ONLY, fingerprint_files

    names = [p.name for p in fingerprint_files()]
    assert "render.py" in names and "rendercache.py" in names and "lidar.py" in names
    assert not set(names) & REPLAY_ONLY and {"source.py", "warmup.py"} <= REPLAY_ONLY
    for p in fingerprint_files():
        for node in ast.walk(ast.parse(p.read_text())):
            mods = ([a.name for a in node.names] if isinstance(node, ast.Import)
                    else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not any(m == "sim.source" or m.endswith(".source") and m.startswith("sim") for m in mods), p.name
    cfg, rig, runner, d = syn
    assert not runner.cache.ranges[0].flags.writeable  # memory-mapped: numba types it apart from a writable array
    # In a process of its own (this one's tests already ran the kernel): making the runner alone
    # leaves the kernel compiled, or loaded from numba's cache, for the read-only range images.
    code = ("import json, sys\n"
            "from calib import load_rig\n"
            "from edge.sources.synthetic import SyntheticConfig\n"
            "import sim.source as src\n"
            "cfg = SyntheticConfig.model_validate(json.loads(sys.argv[1]))\n"
            "assert not src._scan_points.signatures\n"
            "from pathlib import Path\n"
            "r = src.SyntheticRunner(cfg, load_rig(sys.argv[2]), json.loads(sys.argv[3]), Path(sys.argv[4]))\n"
            "print(json.dumps([[a.dtype.name, a.mutable] for a in (s[0] for s in src._scan_points.signatures)]))\n")
    out = subprocess.run([sys.executable, "-c", code, json.dumps(cfg.model_dump()), str(small_rig(d)),
                          json.dumps(CAMS), str(runner.cache.path)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert ["uint16", False] in json.loads(out.stdout.strip().splitlines()[-1])


def _with(cfg, **upd):
    return SyntheticConfig.model_validate({**cfg.model_dump(), **upd})


def test_synthetic_source_bad_input(syn):
    cfg, rig, _, d = syn
    with pytest.raises(UserError, match="not in the rig"):
        SyntheticSource(_with(cfg, cameras=["nose"]), rig)()
    with pytest.raises(UserError, match="fault target"):
        SyntheticSource(_with(cfg, faults=[{"target": "tail", "kind": "stall"}]), rig)()
    with pytest.raises(UserError, match="does not fit"):
        SyntheticSource(_with(cfg, route={"length_m": 50.0}, world={"length_m": 30.0}), rig)()
    with pytest.raises(UserError, match="leaves no time"):
        SyntheticSource(_with(cfg, route={"duration_s": 1.0, "turn_deg_s": 60.0}), rig)()
    blocked = d / "file"
    blocked.write_text("x")
    with pytest.raises(UserError, match="cannot create the cache"):
        SyntheticSource(_with(cfg, cache_dir=str(blocked / "sub"), seed=99), rig)()


def _faulty(syn, faults, speed=10.0):

    cfg, rig, runner, _ = syn
    return SyntheticRunner(_with(cfg, faults=faults, speed=speed), rig, CAMS, runner.cache.path)


def _t(f):
    """Replay time of an item: a frame's delivery time, a scan's stamp."""
    return f.meta["delivered"] if "delivered" in f.meta else f.stamp


def _collect(stream, until):
    out = []
    for f in stream.read():
        out.append(f)
        if _t(f) >= until:
            stream.stop()
    return out


def test_scripted_camera_faults(syn):
    # one runner per stream: the streams of a runner share one real-time clock
    faults = [{"target": "front", "kind": "stall", "start_s": 1.0, "end_s": 2.0},
              {"target": "front_left", "kind": "death", "start_s": 1.5},
              {"target": "rear_left", "kind": "corrupt", "start_s": 1.0, "end_s": 2.0, "fraction": 1.0},
              {"target": "rear_right", "kind": "raise", "start_s": 1.0}]
    front = _collect(_faulty(syn, faults).streams[0], 3.0)
    assert front and not any(1.0 <= _t(f) < 2.0 for f in front) and any(_t(f) >= 2.0 for f in front)
    fl = list(_faulty(syn, faults).streams[1].read())
    assert fl and max(_t(f) for f in fl) < 1.5  # died: the stream ended
    r = _faulty(syn, faults)
    rl = _collect(r.streams[2], 3.0)
    bad = [f for f in rl if f.meta.get("corrupt")]
    assert bad and all(1.0 <= f.seq / 25 + r.phases[2] < 2.0 for f in bad)  # seq: the frame's true time
    for f in bad:
        with pytest.raises(FrameError):
            check_frame(f)
    for f in rl:
        if not f.meta.get("corrupt"):
            check_frame(f)
            assert not 1.0 <= _t(f) < 2.0
    s = _faulty(syn, faults).streams[3]
    got = []
    with pytest.raises(RuntimeError, match="scripted fault"):
        for f in s.read():
            got.append(_t(f))
    assert got and max(got) < 1.0 + 0.05
    after = _collect(s, 2.0)  # restarted: it resumes at the current time
    assert after and min(_t(f) for f in after) >= 1.0


def test_scripted_lidar_faults(syn):
    r = _faulty(syn, [{"target": "lidar", "kind": "dropout", "start_s": 1.0, "end_s": 2.0},
                      {"target": "lidar", "kind": "nan_points", "start_s": 2.5, "end_s": 3.5, "fraction": 0.1}])
    scans = _collect(r.streams[5], 4.0)
    assert scans and not any(1.0 <= s.stamp < 2.0 for s in scans)
    with_nan = [s for s in scans if 2.5 <= s.stamp < 3.5]
    assert with_nan
    for s in with_nan:
        frac = np.isnan(s.points[:, 0]).mean()
        assert 0.05 < frac < 0.15
    assert all(not np.isnan(s.points).any() for s in scans if s.stamp < 2.5)


def test_block_fault_blocks_the_thread_and_ignores_stop(syn):
    r = _faulty(syn, [{"target": "front", "kind": "block", "start_s": 0.5, "end_s": 1.0}], speed=10.0)
    s = r.streams[0]
    got = []

    def reader():
        for f in s.read():
            got.append(_t(f))
            if _t(f) >= 1.5:
                break

    t = threading.Thread(target=reader, daemon=True)
    t.start()
    t.join(timeout=10)
    assert not t.is_alive()
    assert not any(0.5 <= x < 1.0 for x in got) and max(got) >= 1.0


# --------------------------------------------------------------------------------------------- opencv


def _video(path: Path, n=12, size=(320, 200), fps=25.0):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    assert w.isOpened()
    frames = []
    rng = np.random.default_rng(1)
    for i in range(n):
        small = rng.integers(0, 256, (size[1] // 20, size[0] // 20, 3), dtype=np.uint8)
        img = cv2.resize(small, size, interpolation=cv2.INTER_CUBIC)
        frames.append(img)
        w.write(img)
    w.release()
    return frames


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    d = tmp_path_factory.mktemp("small")
    return load_rig(small_rig(d)), d


def test_opencv_video_file(small, tmp_path):
    rig, _ = small
    frames = _video(tmp_path / "v.avi")
    r = OpenCVSource(OpenCVConfig(camera="front", uri=str(tmp_path / "v.avi"), realtime=False), rig)()
    s = r.streams[0]
    got = list(s.read())
    assert len(got) == 12
    np.testing.assert_allclose([f.stamp for f in got], np.arange(12) / 25.0)
    for a, b in zip(got, frames):
        assert a.fmt == "bgr" and a.image.shape == (200, 320, 3)
        assert np.abs(a.image.astype(int) - b).mean() < 8  # MJPG is lossy
    r.close()
    looped = OpenCVSource(OpenCVConfig(camera="front", uri=str(tmp_path / "v.avi"), realtime=False, loop=True), rig)()
    ls = looped.streams[0]
    out = []
    for f in ls.read():
        out.append(f.stamp)
        if len(out) == 30:
            break
    assert len(out) == 30 and np.all(np.diff(out) > 0)
    looped.close()


def test_opencv_bad_input(small, tmp_path):
    rig, _ = small
    with pytest.raises(UserError, match="does not exist"):
        OpenCVSource(OpenCVConfig(camera="front", uri=str(tmp_path / "none.mp4")), rig)()
    with pytest.raises(UserError, match="does not exist"):
        OpenCVSource(OpenCVConfig(camera="front", uri="/dev/video99"), rig)()
    _video(tmp_path / "big.avi", n=3, size=(640, 400))
    with pytest.raises(UserError, match="640x400 but rig camera 'front' is 320x200"):
        OpenCVSource(OpenCVConfig(camera="front", uri=str(tmp_path / "big.avi")), rig)()
    (tmp_path / "junk.avi").write_bytes(b"not a video")
    with pytest.raises(UserError, match="cannot open|gave no frame"):
        OpenCVSource(OpenCVConfig(camera="front", uri=str(tmp_path / "junk.avi")), rig)()
    assert classify_uri(0) == "device" and classify_uri("2") == "device" and classify_uri("/dev/video0") == "device"
    assert classify_uri("rtsp://cam/1") == "url" and classify_uri("http://x/mjpg") == "url"
    assert classify_uri("clip.mp4") == "file"


# --------------------------------------------------------------------------------------------- folder


def _images(d: Path, names, size=(320, 200)):
    d.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(2)
    out = {}
    for n in names:
        img = rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
        cv2.imwrite(str(d / n), img)
        out[n] = img
    return out


def test_folder_with_a_timestamps_file(small, tmp_path):
    rig, _ = small
    imgs = _images(tmp_path / "f", ["a.png", "b.png", "c.png"])
    (tmp_path / "ts.txt").write_text("# name stamp\nc.png 10.2\na.png, 10.0\nb.png 10.1  # comment\n")
    r = FolderSource(FolderConfig(camera="front", path="f", timestamps="ts.txt", realtime=False), rig, base_dir=tmp_path)()
    got = list(r.streams[0].read())
    assert [f.meta["file"] for f in got] == ["a.png", "b.png", "c.png"]
    assert [f.stamp for f in got] == [10.0, 10.1, 10.2]
    for f in got:
        np.testing.assert_array_equal(f.image, imgs[f.meta["file"]])  # PNG is lossless


def test_folder_stamps_from_names_rate_and_bare_file(small, tmp_path):
    rig, _ = small
    _images(tmp_path / "n", ["1690000000123456789.png", "1690000000223456789.png"])
    got = list(FolderSource(FolderConfig(camera="front", path=str(tmp_path / "n"), realtime=False), rig)().streams[0].read())
    assert [f.stamp for f in got] == pytest.approx([1690000000.1234568, 1690000000.2234568])
    _images(tmp_path / "r", ["img0.png", "img1.png", "img2.png"])
    cfg = FolderConfig(camera="front", path=str(tmp_path / "r"), stamp_from="rate", rate_hz=4.0, realtime=False, loop=True)
    s = FolderSource(cfg, rig)().streams[0]
    stamps = []
    for f in s.read():
        stamps.append(f.stamp)
        if len(stamps) == 7:
            break
    assert stamps == pytest.approx([0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5])  # looped, still increasing
    (tmp_path / "bare.txt").write_text("1.0\n2.0\n3.0\n")
    assert read_timestamps(tmp_path / "bare.txt", ["img0.png", "img1.png", "img2.png"]) == {
        "img0.png": 1.0, "img1.png": 2.0, "img2.png": 3.0}
    assert stamp_from_name("frame_000123.png") is None
    assert stamp_from_name("cam_1690000000.5.jpg") == 1690000000.5
    assert stamp_from_name("1690000000123.png") == pytest.approx(1690000000.123)


def test_folder_unreadable_image_is_a_counted_bad_frame(small, tmp_path):
    rig, _ = small
    _images(tmp_path / "u", ["0001.png"])
    (tmp_path / "u" / "0002.png").write_bytes(b"garbage")
    s = FolderSource(FolderConfig(camera="front", path=str(tmp_path / "u"), stamp_from="rate", realtime=False), rig)().streams[0]
    got = list(s.read())
    assert len(got) == 2 and got[1].image is None and s.stats["unreadable"] == 1
    with pytest.raises(FrameError):
        check_frame(got[1])


def test_folder_bad_input(small, tmp_path):
    rig, _ = small
    with pytest.raises(UserError, match="is not a folder"):
        FolderSource(FolderConfig(camera="front", path=str(tmp_path / "nope")), rig)()
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="no images"):
        FolderSource(FolderConfig(camera="front", path=str(tmp_path / "empty")), rig)()
    _images(tmp_path / "g", ["x.png", "y.png"])
    with pytest.raises(UserError, match="carry no times"):
        FolderSource(FolderConfig(camera="front", path=str(tmp_path / "g")), rig)()
    (tmp_path / "bad.txt").write_text("x.png 1.0\ny.png one\n")
    with pytest.raises(UserError, match=r"bad.txt:2: bad timestamp line"):
        FolderSource(FolderConfig(camera="front", path=str(tmp_path / "g"), timestamps=str(tmp_path / "bad.txt")), rig)()
    (tmp_path / "short.txt").write_text("1.0\n")
    with pytest.raises(UserError, match="1 stamps for 2 images"):
        FolderSource(FolderConfig(camera="front", path=str(tmp_path / "g"), timestamps=str(tmp_path / "short.txt")), rig)()
    _images(tmp_path / "big", ["1690000000.0.png"], size=(64, 48))
    with pytest.raises(UserError, match="64x48 but rig camera"):
        FolderSource(FolderConfig(camera="front", path=str(tmp_path / "big")), rig)()


# --------------------------------------------------------------------------------------------- bags


def _msgs(ts, ros1: bool):
    T = ts.types
    Time = T["builtin_interfaces/msg/Time"]

    def header(t):
        sec, ns = int(t), int(round((t - int(t)) * 1e9))
        return T["std_msgs/msg/Header"](seq=0, stamp=Time(sec=sec, nanosec=ns), frame_id="f") if ros1 else \
            T["std_msgs/msg/Header"](stamp=Time(sec=sec, nanosec=ns), frame_id="f")

    rng = np.random.default_rng(3)
    w, h = 320, 200
    bgr = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    Image, Comp = T["sensor_msgs/msg/Image"], T["sensor_msgs/msg/CompressedImage"]

    def image(t, enc, arr, pad=0):
        ch = 1 if arr.ndim == 2 else arr.shape[2]
        step = w * ch + pad
        buf = np.zeros((h, step), np.uint8)
        buf[:, : w * ch] = arr.reshape(h, w * ch)
        return Image(header=header(t), height=h, width=w, encoding=enc, is_bigendian=0, step=step, data=buf.reshape(-1))

    yuyv = np.empty((h, w, 2), np.uint8)
    yuyv[:, :, 0] = rng.integers(0, 256, (h, w))
    yuyv[:, :, 1] = 128
    uyvy = yuyv[:, :, ::-1].copy()
    cams = [
        (100.00, image(100.00, "bgr8", bgr, pad=8), ("bgr", bgr)),
        (100.04, image(100.04, "rgb8", bgr[:, :, ::-1]), ("rgb", bgr[:, :, ::-1])),
        (100.08, image(100.08, "mono8", bgr[:, :, 1]), ("gray", bgr[:, :, 1])),
        (100.12, image(100.12, "yuv422", uyvy), ("uyvy", uyvy)),
        (100.16, image(100.16, "yuv422_yuy2", yuyv), ("yuyv", yuyv)),
        (100.20, image(100.20, "32FC1", np.zeros((h, w * 4), np.uint8).reshape(h, w, 4)), None),
    ]
    jpg = cv2.imencode(".jpg", bgr)[1].reshape(-1)
    png = cv2.imencode(".png", bgr)[1].reshape(-1)
    comp = [
        (100.01, Comp(header=header(100.01), format="jpeg", data=jpg), cv2.imdecode(jpg, cv2.IMREAD_UNCHANGED)),
        (100.05, Comp(header=header(100.05), format="rgb8; png compressed bgr8", data=png), bgr),
    ]
    PF = T["sensor_msgs/msg/PointField"]
    n = 50
    pts = rng.normal(0, 5, (n, 3)).astype(np.float32)
    inten = rng.uniform(0, 100, n).astype(np.float32)
    tt = np.arange(n, dtype=np.uint32) * 1000
    rec = np.zeros(n, dtype=np.dtype({"names": ["x", "y", "z", "intensity", "t"], "formats": ["<f4"] * 4 + ["<u4"],
                                      "offsets": [0, 4, 8, 16, 20], "itemsize": 32}))
    rec["x"], rec["y"], rec["z"], rec["intensity"], rec["t"] = pts[:, 0], pts[:, 1], pts[:, 2], inten, tt
    fields = [PF(name="x", offset=0, datatype=7, count=1), PF(name="y", offset=4, datatype=7, count=1),
              PF(name="z", offset=8, datatype=7, count=1), PF(name="intensity", offset=16, datatype=7, count=1),
              PF(name="t", offset=20, datatype=6, count=1)]
    cloud = T["sensor_msgs/msg/PointCloud2"](header=header(100.03), height=1, width=n, fields=fields, is_bigendian=False,
                                              point_step=32, row_step=32 * n, data=rec.view(np.uint8), is_dense=True)
    O = T["nav_msgs/msg/Odometry"]
    G = T["geometry_msgs/msg/PoseWithCovariance"]
    P = T["geometry_msgs/msg/Pose"]
    q = np.array([0.0, 0.0, math.sin(0.25), math.cos(0.25)])
    pose = P(position=T["geometry_msgs/msg/Point"](x=1.0, y=2.0, z=0.5),
             orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
    tw = T["geometry_msgs/msg/TwistWithCovariance"](twist=T["geometry_msgs/msg/Twist"](
        linear=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0), angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)),
        covariance=np.zeros(36))
    odom = O(header=header(100.02), child_frame_id="base", pose=G(pose=pose, covariance=np.zeros(36)), twist=tw)
    return cams, comp, (cloud, pts, inten, tt), (odom, q)


def _write_bag(path: Path, ros1: bool):
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    cams, comp, cloud, odom = _msgs(ts, ros1)
    if ros1:
        from rosbags.rosbag1 import Writer

        w = Writer(path)
        ser = ts.serialize_ros1
    else:
        from rosbags.rosbag2 import Writer

        w = Writer(path, version=8)
        ser = ts.serialize_cdr
    with w:
        def conn(topic, t):
            return w.add_connection(topic, t, typestore=ts)

        ci = conn("/front/color/image_raw", "sensor_msgs/msg/Image")
        cc = conn("/rear_left/color/image_raw/compressed", "sensor_msgs/msg/CompressedImage")
        cl = conn("/lidar/points", "sensor_msgs/msg/PointCloud2")
        co = conn("/odom", "nav_msgs/msg/Odometry")
        events = [(t, ci, m, "sensor_msgs/msg/Image") for t, m, _ in cams] + \
                 [(t, cc, m, "sensor_msgs/msg/CompressedImage") for t, m, _ in comp] + \
                 [(100.03, cl, cloud[0], "sensor_msgs/msg/PointCloud2"), (100.02, co, odom[0], "nav_msgs/msg/Odometry")]
        for t, c, m, typ in sorted(events, key=lambda e: e[0]):
            w.write(c, int(round(t * 1e9)) + 5_000_000, ser(m, typ))  # bag time 5 ms after the header stamp
    return cams, comp, cloud, odom


@pytest.mark.parametrize("ros1", [False, True], ids=["ros2", "ros1"])
def test_bag_replay_converts_every_message_type(small, tmp_path, ros1):
    rig, _ = small
    path = tmp_path / ("run.bag" if ros1 else "run2")
    cams, comp, (cloud, pts, inten, tt), (odom, q) = _write_bag(path, ros1)
    cfg = BagConfig(path=str(path), cameras={"front": "/front/color/image_raw",
                                             "rear_left": "/rear_left/color/image_raw/compressed"}, speed=0)
    r = BagSource(cfg, rig)()
    names = [(s.info.name, s.info.kind) for s in r.streams]
    assert names == [("front", "camera"), ("rear_left", "camera"), ("lidar", "lidar"), ("odometry", "odometry")]
    front = list(r.streams[0].read())
    assert [f.stamp for f in front] == pytest.approx([t for t, _, _ in cams])  # header stamps, not bag time
    for f, (_, _, want) in zip(front, cams):
        if want is None:  # 32FC1: not an image we take; delivered as a bad frame, counted
            assert f.image is None
            continue
        assert f.fmt == want[0]
        np.testing.assert_array_equal(f.image, want[1])
        check_frame(f)
    assert r.streams[0].stats["bad"] == 1
    rear = list(r.streams[1].read())
    assert len(rear) == 2
    np.testing.assert_array_equal(rear[0].image, comp[0][2])
    np.testing.assert_array_equal(rear[1].image, comp[1][2])
    (scan,) = list(r.streams[2].read())
    np.testing.assert_array_equal(scan.points, pts)
    np.testing.assert_array_equal(scan.intensity, inten)
    np.testing.assert_allclose(scan.time, tt * 1e-9, rtol=1e-6)
    assert scan.stamp == pytest.approx(100.03)
    (p,) = list(r.streams[3].read())
    from edge.poses import matrix_from_quat

    np.testing.assert_allclose(p.T_world_base[:3, :3], matrix_from_quat(q), atol=1e-12)
    np.testing.assert_allclose(p.T_world_base[:3, 3], [1.0, 2.0, 0.5])
    # the rig's topics are the default camera map; bag receive time instead of header stamps
    r2 = BagSource(BagConfig(path=str(path), speed=0, stamps="bag"), rig)()
    assert [s.info.name for s in r2.streams if s.info.kind == "camera"] == ["front"]
    f0 = next(iter(r2.streams[0].read()))
    assert f0.stamp == pytest.approx(100.005)


def test_bag_bad_input(small, tmp_path):
    rig, _ = small
    path = tmp_path / "run2"
    _write_bag(path, ros1=False)
    with pytest.raises(UserError, match="does not exist"):
        BagSource(BagConfig(path=str(tmp_path / "none.bag")), rig)()
    with pytest.raises(UserError, match=r"topic '/nope' \(camera front\) is not in run2; it has: /front/color/image_raw"):
        BagSource(BagConfig(path=str(path), cameras={"front": "/nope"}), rig)()
    with pytest.raises(UserError, match="expected sensor_msgs/msg/Image"):
        BagSource(BagConfig(path=str(path), cameras={"front": "/odom"}), rig)()
    with pytest.raises(UserError, match="not in the rig"):
        BagSource(BagConfig(path=str(path), cameras={"tail": "/front/color/image_raw"}), rig)()
    (tmp_path / "junk.bag").write_bytes(b"#ROSBAG V2.0\ngarbage")
    with pytest.raises(UserError, match="cannot open"):
        BagSource(BagConfig(path=str(tmp_path / "junk.bag")), rig)()
