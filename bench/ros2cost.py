"""What taking camera frames from ROS 2 costs: ``python -m bench.ros2cost [--seconds S] [--out FILE]``.

Two parts, both on one 1280x800 frame of the synthetic rig (the D455's size; rendered once into
the simulator's persistent cache):

1. Per frame, in this process, no DDS (CPU time, ``time.process_time``, median of ``--repeats``):
   deserializing a serialized ``sensor_msgs/Image`` (bgr8) and making the CameraFrame the ``ros2``
   source delivers (``edge.sources.ros2msg.frame_from_image``); the same for a ``CompressedImage``
   (JPEG, decoded with ``cv2.imdecode``); against the paths without ROS: ``cv2.imdecode`` of the
   same JPEG bytes, and the ``opencv`` source (``edge.sources.OpenCVSource``) reading the frame
   from an MJPG video file.
2. Through DDS (Fast DDS, one machine): a publisher process sends the frame on N camera topics at
   a rate, the ``ros2`` source subscribes in a second process and its streams are read by one
   thread each (as the daemon's intake does); per variant (Fast DDS's default transports or
   :data:`LARGE_SHM_PROFILE`, the shipped ``edge/config/fastdds_shm.xml``; raw / JPEG, best
   effort / reliable, cameras x Hz) the frames received per camera and second, the share lost,
   and the CPU of the subscriber process (per frame and in cores) and of the publisher.

The machine is not reserved (other work may run beside it: the load average is recorded with each
variant); CPU time is less disturbed by that than wall time, delivery rates are not.
Writes ``bench/results/<machine id>/ros2cost.json`` (``--out`` to change); ``--tables FILE`` prints
the markdown tables docs/sources.md quotes.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from edge.config import fastdds_profile_path

ROOT = Path(__file__).resolve().parents[1]
#: (Fast DDS profile, encoding, qos, cameras, hz)
VARIANTS = (
    ("default", "bgr8", "sensor_data", 1, 25.0),
    ("default", "bgr8", "sensor_data", 5, 25.0),
    ("default", "bgr8", "reliable", 5, 25.0),
    ("default", "jpeg", "sensor_data", 5, 25.0),
    ("large_shm", "bgr8", "sensor_data", 1, 25.0),
    ("large_shm", "bgr8", "sensor_data", 5, 25.0),
    ("large_shm", "bgr8", "reliable", 5, 25.0),
    ("large_shm", "bgr8", "sensor_data", 5, 10.0),
    ("large_shm", "bgr8", "reliable", 5, 10.0),
    ("large_shm", "bgr8", "reliable", 5, 5.0),
    ("large_shm", "jpeg", "sensor_data", 5, 25.0),
    ("large_shm", "jpeg", "sensor_data", 5, 10.0),
)

#: The Fast DDS profile of the ``large_shm`` variants: the one the runtime ships
#: (``edge/config/fastdds_shm.xml``: a shared-memory segment that holds whole 3 MB frames and 4 MB
#: UDP buffers), given to the subscriber and publisher processes through
#: FASTDDS_DEFAULT_PROFILES_FILE (docs/sources.md).
LARGE_SHM_PROFILE = fastdds_profile_path()


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def one_frame(width: int = 1280, height: int = 800) -> np.ndarray:
    """A BGR frame of the synthetic rig's front camera (rendered once, then from the cache)."""
    from calib import load_rig
    from edge.sources.synthetic import SyntheticConfig
    from sim.source import SyntheticSource

    rig = load_rig(ROOT / "calib" / "rigs" / "d455x5.yaml")
    m = rig.cameras["front"].model
    assert (m.width, m.height) == (width, height), (m.width, m.height)
    cfg = SyntheticConfig(seed=11, cameras=["front"], lidar=False, key_every=50, workers=1,
                          route={"length_m": 4.0, "duration_s": 4.0, "turn_deg_s": 180.0},
                          world={"n_artifacts": 4, "n_distractors": 2})
    runner = SyntheticSource(cfg, rig, progress=False)()
    return np.ascontiguousarray(runner.streams[0].frame_at(0).to_bgr())


def _median_ms(fn, repeats: int) -> float:
    fn()  # first call: caches, allocations
    ts = []
    for _ in range(repeats):
        c0 = time.process_time()
        fn()
        ts.append(time.process_time() - c0)
    return round(1e3 * float(np.median(ts)), 3)


def per_frame_costs(bgr: np.ndarray, jpeg_quality: int, repeats: int) -> dict:
    import cv2
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import CompressedImage, Image

    from edge.sources import OpenCVConfig, OpenCVSource
    from edge.sources.ros2msg import frame_from_image, stamp_to_msg

    h, w = bgr.shape[:2]
    img = Image()
    img.height, img.width, img.encoding, img.step = h, w, "bgr8", w * 3
    img.data = bgr.tobytes()
    stamp_to_msg(1.0, img.header.stamp)
    raw_img = serialize_message(img)
    jpeg = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])[1].tobytes()
    comp = CompressedImage()
    comp.format = "jpeg"
    comp.data = jpeg
    stamp_to_msg(1.0, comp.header.stamp)
    raw_comp = serialize_message(comp)
    out = {"frame": f"{w}x{h} bgr8 ({bgr.nbytes} bytes)", "jpeg_quality": jpeg_quality, "jpeg_bytes": len(jpeg),
           "repeats": repeats}
    out["image_deserialize_ms"] = _median_ms(lambda: deserialize_message(raw_img, Image), repeats)
    msg = deserialize_message(raw_img, Image)
    out["image_to_frame_ms"] = _median_ms(lambda: frame_from_image(msg, "front", 1), repeats)
    out["image_total_ms"] = _median_ms(lambda: frame_from_image(deserialize_message(raw_img, Image), "front", 1), repeats)
    f = frame_from_image(deserialize_message(raw_img, Image), "front", 1)
    assert np.array_equal(f.image, bgr)
    out["compressed_deserialize_ms"] = _median_ms(lambda: deserialize_message(raw_comp, CompressedImage), repeats)
    out["compressed_total_ms"] = _median_ms(
        lambda: frame_from_image(deserialize_message(raw_comp, CompressedImage), "front", 1, compressed=True), repeats)
    buf = np.frombuffer(jpeg, np.uint8)
    out["imdecode_jpeg_ms"] = _median_ms(lambda: cv2.imdecode(buf, cv2.IMREAD_COLOR), repeats)
    # the opencv source reading an MJPG file of this frame (what a USB camera in MJPG mode costs too)
    with tempfile.TemporaryDirectory() as d:
        path = str(Path(d) / "frame.avi")
        vw = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (w, h))
        for _ in range(repeats + 2):
            vw.write(bgr)
        vw.release()
        runner = OpenCVSource(OpenCVConfig(camera="front", uri=path, realtime=False, check_size=False))()
        it = iter(runner.streams[0].read())
        next(it)
        out["opencv_source_mjpg_ms"] = _median_ms(lambda: next(it), repeats - 1)
        runner.close()
    return out


# ---------------------------------------------------------------------------------------------- publisher


def publish_main(spec_path: str) -> int:
    """The publisher process: ``spec`` = {domain_id, frame (npy), encoding, qos, cameras, hz, seconds}."""
    import cv2
    from sensor_msgs.msg import CompressedImage, Image

    from edge.sources.ros2msg import RosNode, qos_profile, stamp_to_msg

    spec = json.loads(Path(spec_path).read_text())
    bgr = np.load(spec["frame"])
    h, w = bgr.shape[:2]
    ros = RosNode("earlap_bench_publisher", "", int(spec["domain_id"]), "bench.ros2cost")
    node = ros.node
    qos = qos_profile(spec["qos"], 5)
    if spec["encoding"] == "jpeg":
        msg = CompressedImage()
        msg.format = "jpeg"
        msg.data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(spec["jpeg_quality"])])[1].tobytes()
        cls = CompressedImage
    else:
        msg = Image()
        msg.height, msg.width, msg.encoding, msg.step = h, w, "bgr8", w * 3
        msg.data = bgr.tobytes()
        cls = Image
    pubs = [node.create_publisher(cls, f"/cam{i}/image", qos) for i in range(int(spec["cameras"]))]
    # wait for the subscriber to match every publisher (discovery), then go
    t_wait = time.monotonic() + 20
    while time.monotonic() < t_wait and not all(p.get_subscription_count() > 0 for p in pubs):
        time.sleep(0.05)
    print("ready", flush=True)
    sys.stdin.readline()  # "go"
    period = 1.0 / float(spec["hz"])
    n = 0
    c0, t0 = _cpu(), time.monotonic()
    end = t0 + float(spec["seconds"])
    nxt = t0
    while time.monotonic() < end:
        for p in pubs:
            stamp_to_msg(time.time(), msg.header.stamp)
            p.publish(msg)
            n += 1
        nxt += period
        dt = nxt - time.monotonic()
        if dt > 0:
            time.sleep(dt)
    wall = time.monotonic() - t0
    print(json.dumps({"sent": n, "wall_s": round(wall, 3), "cpu_s": round(_cpu() - c0, 3)}), flush=True)
    sys.stdin.readline()  # "quit"
    ros.close()
    return 0


# ---------------------------------------------------------------------------------------------- one variant


def run_variant(frame_path: Path, profile: str, encoding: str, qos: str, cameras: int, hz: float, seconds: float,
                jpeg_quality: int, domain: int) -> dict:
    """One variant: a publisher process, this process the subscriber (both under ``profile``,
    already in the environment)."""
    from edge.sources.ros2 import Ros2Camera, Ros2Config, Ros2Source

    rig_cams = ["front", "front_left", "rear_left", "rear_right", "front_right"][:cameras]
    spec = {"domain_id": domain, "frame": str(frame_path), "encoding": encoding, "qos": qos, "cameras": cameras,
            "hz": hz, "seconds": seconds, "jpeg_quality": jpeg_quality}
    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
        json.dump(spec, f)
    pub = subprocess.Popen([sys.executable, "-m", "bench.ros2cost", "--publish", f.name], stdin=subprocess.PIPE,
                           stdout=subprocess.PIPE, text=True, cwd=str(ROOT))
    from calib import load_rig

    rig = load_rig(ROOT / "calib" / "rigs" / "d455x5.yaml")
    cfg = Ros2Config(domain_id=domain, qos=qos, depth=5, lidar=None, odometry=None, camera_info="ignore",
                     cameras={c: Ros2Camera(topic=f"/cam{i}/image", type="compressed" if encoding == "jpeg" else "image",
                                            camera_info=None) for i, c in enumerate(rig_cams)},
                     start_timeout_s=20.0)
    runner = Ros2Source(cfg, rig)()
    try:
        assert pub.stdout.readline().strip() == "ready"
        counts = {c: 0 for c in rig_cams}
        stop = threading.Event()

        def pump(s):
            for item in s.read():
                if item.image is not None:
                    counts[s.info.name] += 1
                if stop.is_set():
                    break

        runner.start()
        threads = [threading.Thread(target=pump, args=(s,), daemon=True) for s in runner.streams]
        for t in threads:
            t.start()
        load0 = os.getloadavg()[0]
        c0, t0 = _cpu(), time.monotonic()
        pub.stdin.write("go\n")
        pub.stdin.flush()
        pub_stats = json.loads(pub.stdout.readline())
        time.sleep(0.3)  # the last frames on their way
        wall, cpu = time.monotonic() - t0, _cpu() - c0
        stop.set()
        for s in runner.streams:
            s.stop()
        for t in threads:
            t.join(3)
        stats = {s.info.name: dict(s.stats) for s in runner.streams}
    finally:
        runner.close()
        try:
            pub.stdin.write("quit\n")
            pub.stdin.flush()
        except OSError:
            pass
        pub.wait(20)
        os.unlink(f.name)
    got = sum(counts.values())
    sent = pub_stats["sent"]
    per_cam = [counts[c] / pub_stats["wall_s"] for c in rig_cams]
    return {
        "variant": f"{'raw' if encoding == 'bgr8' else encoding} {cameras}x{hz:g} Hz "
                   f"{'best effort' if qos == 'sensor_data' else qos}, {profile} transport",
        "fastdds_profile": profile, "encoding": encoding, "qos": qos, "cameras": cameras, "hz_asked": hz,
        "sent": sent, "sent_hz_per_camera": round(sent / cameras / pub_stats["wall_s"], 2),
        "received": got, "received_hz_per_camera_min": round(min(per_cam), 2),
        "received_hz_per_camera_mean": round(float(np.mean(per_cam)), 2),
        "lost_fraction": round(1 - got / max(sent, 1), 3),
        "dropped_by_reader_queue": sum(s["dropped"] for s in stats.values()),
        "subscriber_cpu_cores": round(cpu / wall, 3),
        "subscriber_cpu_ms_per_frame": round(1e3 * cpu / max(got, 1), 2),
        "publisher_cpu_cores": round(pub_stats["cpu_s"] / pub_stats["wall_s"], 3),
        "loadavg_1min_at_start": round(load0, 2),
    }


def tables(result: dict) -> str:
    """The markdown tables of a result file (docs/sources.md quotes them)."""
    pf = result["per_frame"]
    lines = [f"Per frame, CPU ms (median of {pf['repeats']}; {pf['frame']}, JPEG quality {pf['jpeg_quality']}: "
             f"{pf['jpeg_bytes']} bytes):", "",
             "| path | CPU ms per frame |", "|---|---|"]
    for key, what in (("image_deserialize_ms", "ROS 2 Image: rclpy deserialize_message"),
                      ("image_to_frame_ms", "ROS 2 Image: message -> CameraFrame (a view, no copy)"),
                      ("image_total_ms", "ROS 2 Image: both"),
                      ("compressed_total_ms", "ROS 2 CompressedImage: deserialize + cv2.imdecode"),
                      ("imdecode_jpeg_ms", "no ROS: cv2.imdecode of the same JPEG"),
                      ("opencv_source_mjpg_ms", "no ROS: the opencv source reading an MJPG file of it")):
        lines.append(f"| {what} | {pf[key]:.2f} |")
    lines += ["", "Through Fast DDS on this machine (publisher and subscriber processes side by side):", "",
              "| variant | sent Hz/camera | received Hz/camera (min) | lost | subscriber cores | subscriber CPU ms/frame "
              "| publisher cores | load avg |", "|---|---|---|---|---|---|---|---|"]
    for r in result["transport"]:
        lines.append(f"| {r['variant']} | {r['sent_hz_per_camera']:.1f} | {r['received_hz_per_camera_min']:.1f} | "
                     f"{100 * r['lost_fraction']:.0f} % | {r['subscriber_cpu_cores']:.2f} | "
                     f"{r['subscriber_cpu_ms_per_frame']:.1f} | {r['publisher_cpu_cores']:.2f} | {r['loadavg_1min_at_start']:.1f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.ros2cost", description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=8.0, help="publishing time per variant (default 8)")
    ap.add_argument("--repeats", type=int, default=30, help="per-frame timings: calls measured (default 30)")
    ap.add_argument("--jpeg-quality", type=int, default=90)
    ap.add_argument("--variants", default=None, help="comma-separated variant numbers (default: all), e.g. 1,2")
    ap.add_argument("--out", default=None, help="result file (default bench/results/<machine id>/ros2cost.json)")
    ap.add_argument("--publish", default=None, help=argparse.SUPPRESS)  # the publisher process
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)  # the subscriber side of some variants
    ap.add_argument("--tables", default=None, metavar="RESULT", help="print the markdown tables of a result file and exit")
    args = ap.parse_args(argv)
    if args.tables:
        print(tables(json.loads(Path(args.tables).read_text())))
        return 0
    if args.publish:
        return publish_main(args.publish)
    if args.child:
        os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        for k in (int(i) - 1 for i in args.variants.split(",")):
            row = run_variant(Path(args.child), *VARIANTS[k], seconds=args.seconds, jpeg_quality=args.jpeg_quality,
                              domain=10 + (os.getpid() + k) % 200)
            print("ROW " + json.dumps(row), flush=True)
        return 0

    import cv2

    from bench.machine import describe, machine_info
    from edge.sources.ros2msg import import_rclpy

    import_rclpy("bench.ros2cost")
    cv2.setNumThreads(1)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    info = machine_info()
    print(describe(info))
    bgr = one_frame()
    costs = per_frame_costs(bgr, args.jpeg_quality, args.repeats)
    print(json.dumps(costs, indent=1))
    chosen = list(range(len(VARIANTS))) if not args.variants else [int(i) - 1 for i in args.variants.split(",")]
    rows = []
    with tempfile.TemporaryDirectory() as d:
        fp = Path(d) / "frame.npy"
        np.save(fp, bgr)
        for profile in ("default", "large_shm"):
            ks = [k for k in chosen if VARIANTS[k][0] == profile]
            if not ks:
                continue
            # Fast DDS reads its profile once per process: each profile's variants run in a child
            env = {**os.environ, "PYTHONPATH": str(ROOT)}
            env.pop("FASTDDS_DEFAULT_PROFILES_FILE", None)
            if profile == "large_shm":
                env["FASTDDS_DEFAULT_PROFILES_FILE"] = str(LARGE_SHM_PROFILE)
            cmd = [sys.executable, "-m", "bench.ros2cost", "--child", str(fp), "--variants",
                   ",".join(str(k + 1) for k in ks), "--seconds", str(args.seconds), "--jpeg-quality", str(args.jpeg_quality)]
            r = subprocess.run(cmd, cwd=str(ROOT), env=env, capture_output=True, text=True)
            for line in r.stdout.splitlines():
                if line.startswith("ROW "):
                    rows.append(json.loads(line[4:]))
                    print(line[4:])
            if r.returncode != 0:
                print(r.stderr[-3000:], file=sys.stderr)
                return 1
    out = Path(args.out) if args.out else ROOT / "bench" / "results" / info["machine_id"] / "ros2cost.json"
    result = {
        "schema": "earlap-ros2cost", "version": 1,
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "command": "python -m bench.ros2cost " + " ".join(argv if argv is not None else sys.argv[1:]),
        "machine": info, "machine_shared": "not reserved: other processes ran beside it (loadavg per variant)",
        "loadavg_at_start": [round(x, 2) for x in os.getloadavg()],
        "fastdds_large_shm_profile": LARGE_SHM_PROFILE.read_text(),
        "fastdds_large_shm_profile_file": str(LARGE_SHM_PROFILE.relative_to(ROOT)),
        "per_frame": costs, "transport": rows,
    }
    from earlap.atomic import atomic_write_json

    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, result)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
