"""A ROS 2 publisher process for tests/edge/test_ros2.py: the synthetic rig replayed as ROS 2 topics.

``python tests/edge/_ros2_pub.py SPEC.json``; SPEC has ``domain_id``, ``rig`` (a rig file),
``synthetic`` (a SyntheticConfig dump whose cache is already built: this process never renders),
``stamp_offset`` (s added to the simulator's stamps: ROS time is never 0), ``qos``
(sensor_data / reliable), ``log`` (a JSONL file: one line per message sent, ``kind``, ``name``,
the simulator's ``seq`` and the stamp's ``sec`` / ``ns``), ``cameras`` ({camera: {topic,
encoding, info, step_pad}}: encoding bgr8 / rgb8 / nv12 / yuv422 / mono8 / png / jpeg, info the
CameraInfo topic or null, step_pad bytes of row padding), ``lidar`` / ``odometry`` ({topic, ...}
or null), and ``extra``: fixed topics for the refusal tests (``string``: a std_msgs/String,
``noxyz``: a PointCloud2 without x y z, ``info_wrong``: {topic, camera, scale}: that camera's
CameraInfo with fx, fy scaled, ``odom_best_effort``: an Odometry topic published best effort).

It prints ``ready`` once its publishers exist and then reads commands on stdin, one per line:
``silence NAME`` / ``resume NAME`` (a camera, ``lidar`` or ``odometry`` stops / starts
publishing) and ``quit``. It also quits when stdin closes.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np


def main(spec_path: str) -> int:
    spec = json.loads(Path(spec_path).read_text())
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2, PointField
    from std_msgs.msg import String

    from calib import load_rig
    from calib.rig import matrix_to_quat_xyzw as quat_from_matrix
    from edge.sources.ros2msg import RosNode, qos_profile, stamp_to_msg
    from edge.sources.synthetic import SyntheticConfig
    from sim.source import SyntheticSource

    rig = load_rig(spec["rig"])
    cfg = SyntheticConfig.model_validate(spec["synthetic"])
    runner = SyntheticSource(cfg, rig, progress=False)()
    offset = float(spec.get("stamp_offset", 1000.0))

    ros = RosNode("earlap_test_publisher", "", int(spec["domain_id"]), "tests/edge/_ros2_pub.py")
    node = ros.node
    qos = qos_profile(spec.get("qos", "reliable"), 10)
    log_f = open(spec["log"], "a", buffering=1)
    log_lock = threading.Lock()
    silent: set[str] = set()
    stop = threading.Event()

    def sent(kind, name, seq, stamp):
        with log_lock:
            log_f.write(json.dumps({"kind": kind, "name": name, "seq": int(seq), "sec": stamp.sec, "ns": stamp.nanosec}) + "\n")

    def camera_info(name, stamp_msg, scale=1.0):
        m = rig.cameras[name].model
        ci = CameraInfo()
        if stamp_msg is not None:
            ci.header.stamp = stamp_msg
        ci.header.frame_id = f"{name}_optical"
        ci.width, ci.height = m.width, m.height
        ci.distortion_model = "plumb_bob" if m.kind == "pinhole" else "equidistant"
        ci.d = [float(v) for v in m.dist]
        K = m.K.copy()
        K[0, 0] *= scale
        K[1, 1] *= scale
        ci.k = K.ravel().tolist()
        return ci

    def image_msg(f, enc: str, pad: int):
        """A CameraFrame of the simulator (nv12 planes) as the encoding asked for."""
        h, w = f.height, f.width
        y, uv = f.image, f.chroma
        if enc in ("png", "jpeg"):
            ok, buf = cv2.imencode("." + ("png" if enc == "png" else "jpg"), f.to_bgr())
            msg = CompressedImage()
            msg.format = enc
            msg.data = buf.tobytes()
            return msg
        if enc == "bgr8":
            rows = f.to_bgr().reshape(h, w * 3)
        elif enc == "rgb8":
            rows = f.to_bgr()[:, :, ::-1].reshape(h, w * 3)
        elif enc == "mono8":
            rows = y
        elif enc == "yuv422":  # UYVY: U0 Y0 V0 Y1, the chroma rows of NV12 repeated
            c = np.repeat(uv, 2, axis=0)
            p = np.empty((h, w, 2), np.uint8)
            p[:, 0::2, 0], p[:, 1::2, 0], p[:, :, 1] = c[:, :, 0], c[:, :, 1], y
            rows = p.reshape(h, w * 2)
        elif enc == "nv12":
            rows = np.concatenate([y, uv.reshape(h // 2, w)])
        else:
            raise SystemExit(f"unknown encoding {enc}")
        if pad:
            rows = np.concatenate([rows, np.full((rows.shape[0], pad), 7, np.uint8)], axis=1)
        msg = Image()
        msg.height, msg.width, msg.encoding, msg.step = h, w, enc, rows.shape[1]
        msg.data = np.ascontiguousarray(rows).tobytes()
        return msg

    pubs = {}
    threads = []
    for s in runner.streams:
        name, kind = s.info.name, s.info.kind
        if kind == "camera" and name in spec.get("cameras", {}):
            c = spec["cameras"][name]
            cls = CompressedImage if c["encoding"] in ("png", "jpeg") else Image
            pubs[name] = (node.create_publisher(cls, c["topic"], qos), c,
                          node.create_publisher(CameraInfo, c["info"], qos) if c.get("info") else None)
        elif kind == "lidar" and spec.get("lidar"):
            pubs[name] = (node.create_publisher(PointCloud2, spec["lidar"]["topic"], qos), spec["lidar"], None)
        elif kind == "odometry" and spec.get("odometry"):
            pubs[name] = (node.create_publisher(Odometry, spec["odometry"]["topic"], qos), spec["odometry"], None)

    fields = [("x", 0), ("y", 4), ("z", 8), ("intensity", 16)]
    cloud_dtype = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "t"],
                            "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<u4"],
                            "offsets": [0, 4, 8, 16, 20, 24], "itemsize": 32})

    def cloud_msg(scan, beams, cols):
        a = np.zeros(scan.points.shape[0], cloud_dtype)
        pts = scan.points.copy()
        pts[~np.any(pts != 0, axis=1)] = np.nan  # no return: NaN, as an organized driver sends it
        a["x"], a["y"], a["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
        a["intensity"] = np.arange(a.size) % 255
        a["ring"] = np.repeat(np.arange(beams), cols)
        a["t"] = np.tile(np.arange(cols) * 100, beams)
        m = PointCloud2()
        m.height, m.width, m.point_step, m.row_step = beams, cols, 32, cols * 32
        m.is_bigendian, m.is_dense = False, False
        pf = []
        for n, off in fields:
            f = PointField()
            f.name, f.offset, f.datatype, f.count = n, off, PointField.FLOAT32, 1
            pf.append(f)
        for n, off, dt in (("ring", 20, PointField.UINT16), ("t", 24, PointField.UINT32)):
            f = PointField()
            f.name, f.offset, f.datatype, f.count = n, off, dt, 1
            pf.append(f)
        m.fields = pf
        m.data = a.tobytes()
        return m

    def pump(stream):
        name, kind = stream.info.name, stream.info.kind
        pub, c, info_pub = pubs[name]
        for item in stream.read():
            if stop.is_set():
                break
            if name in silent:
                continue
            if kind == "camera":
                msg = image_msg(item, c["encoding"], int(c.get("step_pad", 0)))
                msg.header.frame_id = f"{name}_optical"
            elif kind == "lidar":
                msg = cloud_msg(item, rig.lidar.beams, rig.lidar.columns)
                msg.header.frame_id = "lidar"
            else:
                msg = Odometry()
                msg.header.frame_id = c.get("frame", "odom")
                msg.child_frame_id = c.get("child", "base_link")
                T = item.T_world_base
                p = msg.pose.pose
                p.position.x, p.position.y, p.position.z = (float(v) for v in T[:3, 3])
                q = quat_from_matrix(T[:3, :3])
                p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = (float(v) for v in q)
            stamp_to_msg(item.stamp + offset, msg.header.stamp)
            if info_pub is not None:
                info_pub.publish(camera_info(name, msg.header.stamp))
            pub.publish(msg)
            sent(kind, name, item.seq, msg.header.stamp)

    extra = spec.get("extra") or {}
    extra_pubs = []
    if extra.get("string"):
        extra_pubs.append(("string", node.create_publisher(String, extra["string"], qos)))
    if extra.get("noxyz"):
        extra_pubs.append(("noxyz", node.create_publisher(PointCloud2, extra["noxyz"], qos)))
    if extra.get("info_wrong"):
        extra_pubs.append(("info_wrong", node.create_publisher(CameraInfo, extra["info_wrong"]["topic"], qos)))
    if extra.get("odom_best_effort"):
        extra_pubs.append(("odom_be", node.create_publisher(Odometry, extra["odom_best_effort"],
                                                              qos_profile("sensor_data", 5))))

    def extras():
        while not stop.wait(0.1):
            for what, pub in extra_pubs:
                if what == "string":
                    m = String()
                    m.data = "not an image"
                elif what == "noxyz":
                    m = PointCloud2()
                    m.height, m.width, m.point_step, m.row_step = 1, 4, 12, 48
                    pf = []
                    for n, off in (("a", 0), ("b", 4), ("c", 8)):
                        f = PointField()
                        f.name, f.offset, f.datatype, f.count = n, off, PointField.FLOAT32, 1
                        pf.append(f)
                    m.fields = pf
                    m.data = bytes(48)
                    stamp_to_msg(offset + time.time() % 1000, m.header.stamp)
                elif what == "odom_be":
                    m = Odometry()
                    m.header.frame_id, m.child_frame_id = "odom", "base_link"
                    m.pose.pose.orientation.w = 1.0
                    stamp_to_msg(offset + time.time() % 1000, m.header.stamp)
                else:
                    w = extra["info_wrong"]
                    m = camera_info(w["camera"], None, float(w["scale"]))
                pub.publish(m)

    runner.start()
    for s in runner.streams:
        if s.info.name in pubs:
            t = threading.Thread(target=pump, args=(s,), daemon=True)
            t.start()
            threads.append((s, t))
    ext = threading.Thread(target=extras, daemon=True)
    ext.start()
    print("ready", flush=True)
    for line in sys.stdin:
        cmd, _, arg = line.strip().partition(" ")
        if cmd == "silence":
            silent.add(arg)
        elif cmd == "resume":
            silent.discard(arg)
        elif cmd == "quit":
            break
        print(f"ok {cmd} {arg}", flush=True)
    stop.set()
    for s, t in threads:
        s.stop()
    for s, t in threads:
        t.join(2.0)
    ext.join(2.0)
    ros.close()
    log_f.close()
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    sys.exit(main(sys.argv[1]))
