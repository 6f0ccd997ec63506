"""ROS1 and ROS2 bag replay through the ``rosbags`` library (no ROS installation needed).

Messages and their header stamps:

* ``sensor_msgs/Image``: ``bgr8``, ``rgb8``, ``mono8``, ``bgra8``, ``rgba8``, ``yuv422`` (ROS's
  name for UYVY), ``uyvy``, ``yuv422_yuy2`` / ``yuyv`` / ``yuy2``; rows may be padded (``step``).
* ``sensor_msgs/CompressedImage``: ``jpeg`` / ``png`` (any format string that names one, e.g.
  image_transport's ``rgb8; jpeg compressed bgr8``), decoded with OpenCV.
* ``sensor_msgs/PointCloud2``: float32 (or float64) ``x y z`` fields at their offsets, plus
  ``intensity`` and per-point time (``t`` in ns as Ouster writes it, ``time`` in seconds as
  Velodyne, ``timestamp`` absolute) when present; either endianness; padded rows.
* ``nav_msgs/Odometry``: ``pose.pose`` as ``T_world_base``.

Topics: ``cameras`` maps rig camera names to topics (default: each rig camera's ``topic`` that
the bag has), ``lidar`` and ``odometry`` name theirs (``auto``: the rig LiDAR's topic / the only
Odometry topic). Every stream opens its own reader on the bag, so five camera topics decode in
five threads. They share one :class:`Pacer` anchored at the bag's start time, so they replay in
step, at ``speed`` (0: as fast as possible). A message that does not convert (an unknown
encoding, a truncated buffer, a cloud without x y z) is delivered as a bad frame / counted, never
the end of the stream.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from earlap.errors import UserError
from edge.sources.base import CameraFrame, Pacer, Pose, Scan, SourceLoader, SourceRunner, Stream, StreamInfo

log = logging.getLogger(__name__)

__all__ = ["BagConfig", "BagSource", "image_from_msg", "compressed_from_msg", "cloud_from_msg", "pose_from_msg"]

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/Image")
COMPRESSED_TYPES = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/CompressedImage")
CLOUD_TYPES = ("sensor_msgs/msg/PointCloud2", "sensor_msgs/PointCloud2")
ODOM_TYPES = ("nav_msgs/msg/Odometry", "nav_msgs/Odometry")


class BagConfig(BaseModel):
    """``sources: [{kind: bag, path: run.bag, ...}]``."""

    model_config = ConfigDict(extra="forbid")
    kind: Literal["bag"] = "bag"
    path: str = Field(description="a ROS1 .bag file or a ROS2 bag directory (sqlite3 or mcap)")
    cameras: dict[str, str] | None = Field(None, description="rig camera -> image topic; null: the rig's topics")
    lidar: str | None = Field("auto", description="PointCloud2 topic; auto: the rig LiDAR's topic if the bag has it; null: none")
    odometry: str | None = Field("auto", description="Odometry topic; auto: the only one in the bag; null: none")
    speed: float = Field(1.0, ge=0, le=100, description="replay speed; 0: as fast as read")
    stamps: Literal["header", "bag"] = Field("header", description="sensor time from the header stamp, or the bag's receive time")
    typestore: Literal["auto", "ros1_noetic", "ros2_humble", "ros2_jazzy"] = Field(
        "auto", description="message definitions for bags that do not carry them"
    )


class BadMessage(ValueError):
    pass


def _stamp(msg, fallback_ns: int, mode: str) -> float:
    if mode == "header":
        h = getattr(msg, "header", None)
        if h is not None:
            s = h.stamp
            sec = getattr(s, "sec", None)
            if sec is None:
                sec = getattr(s, "secs", 0)
            ns = getattr(s, "nanosec", None)
            if ns is None:
                ns = getattr(s, "nsecs", 0)
            t = float(sec) + float(ns) * 1e-9
            if t > 0:
                return t
    return fallback_ns * 1e-9


_ENC = {
    "bgr8": ("bgr", 3),
    "rgb8": ("rgb", 3),
    "mono8": ("gray", 1),
    "8uc1": ("gray", 1),
    "bgra8": ("bgra", 4),
    "rgba8": ("rgba", 4),
    "8uc3": ("bgr", 3),
    "yuv422": ("uyvy", 2),
    "uyvy": ("uyvy", 2),
    "yuv422_yuy2": ("yuyv", 2),
    "yuyv": ("yuyv", 2),
    "yuy2": ("yuyv", 2),
}


def image_from_msg(msg) -> tuple[np.ndarray, str]:
    """(buffer, format) of a sensor_msgs/Image; raises BadMessage."""
    enc = str(msg.encoding).lower()
    if enc not in _ENC:
        raise BadMessage(f"image encoding {msg.encoding!r} is not supported (supported: {', '.join(sorted(_ENC))})")
    fmt, ch = _ENC[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if h <= 0 or w <= 0 or step < w * ch or data.size < step * h:
        raise BadMessage(f"image {w}x{h} step {step}: buffer has {data.size} bytes, needs {step * h}")
    rows = data[: step * h].reshape(h, step)[:, : w * ch]
    img = rows.reshape(h, w) if ch == 1 else rows.reshape(h, w, ch)
    return np.ascontiguousarray(img), fmt


def compressed_from_msg(msg) -> tuple[np.ndarray, str]:
    f = str(msg.format).lower()
    if "jpeg" not in f and "jpg" not in f and "png" not in f:
        raise BadMessage(f"compressed format {msg.format!r} is not jpeg or png")
    buf = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint8:
        raise BadMessage(f"compressed image ({msg.format}) does not decode")
    fmt = "gray" if img.ndim == 2 else ("bgra" if img.shape[2] == 4 else "bgr")
    return img, fmt


_PF = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def cloud_from_msg(msg) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """(points (N,3) float32, intensity (N,) float32 | None, time (N,) float32 s | None)."""
    fields = {f.name: f for f in msg.fields}
    if not all(k in fields for k in "xyz"):
        raise BadMessage(f"PointCloud2 without x y z fields (has {', '.join(fields) or 'none'})")
    endian = ">" if msg.is_bigendian else "<"
    ps = int(msg.point_step)
    names, formats, offsets = [], [], []
    for name in ("x", "y", "z", "intensity", "t", "time", "timestamp"):
        f = fields.get(name)
        if f is None or int(f.datatype) not in _PF:
            continue
        names.append(name)
        formats.append(endian + _PF[int(f.datatype)])
        offsets.append(int(f.offset))
    try:
        dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": ps})
    except (ValueError, TypeError) as exc:
        raise BadMessage(f"PointCloud2 fields do not fit point_step {ps}: {exc}") from None
    h, w, rs = int(msg.height), int(msg.width), int(msg.row_step)
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if h < 0 or w < 0 or rs < w * ps or data.size < rs * h:
        raise BadMessage(f"PointCloud2 {w}x{h} point_step {ps} row_step {rs}: buffer has {data.size} bytes")
    rows = data[: rs * h].reshape(h, rs)[:, : w * ps]
    arr = np.ascontiguousarray(rows).reshape(-1).view(dt)
    for k in "xyz":
        if arr.dtype[k].kind != "f":
            raise BadMessage(f"PointCloud2 field {k} is not a float")
    pts = np.empty((arr.shape[0], 3), np.float32)
    pts[:, 0], pts[:, 1], pts[:, 2] = arr["x"], arr["y"], arr["z"]
    inten = arr["intensity"].astype(np.float32) if "intensity" in names else None
    t = None
    if "t" in names:
        t = (arr["t"].astype(np.float64) * 1e-9).astype(np.float32)  # Ouster: ns from the sweep start
    elif "time" in names:
        t = arr["time"].astype(np.float32)  # Velodyne: s relative to the sweep
    elif "timestamp" in names:
        ts = arr["timestamp"].astype(np.float64)
        t = (ts - ts.min()).astype(np.float32) if ts.size else ts.astype(np.float32)
    return pts, inten, t


def pose_from_msg(msg) -> np.ndarray:
    from edge.poses import matrix_from_quat

    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    T = np.eye(4)
    T[:3, :3] = matrix_from_quat((q.x, q.y, q.z, q.w))
    T[:3, 3] = (p.x, p.y, p.z)
    if not np.all(np.isfinite(T)):
        raise BadMessage("odometry pose is not finite")
    return T


def _open_reader(path: Path, typestore: str):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    store = None
    if typestore != "auto":
        store = get_typestore({"ros1_noetic": Stores.ROS1_NOETIC, "ros2_humble": Stores.ROS2_HUMBLE,
                               "ros2_jazzy": Stores.ROS2_JAZZY}[typestore])
    else:
        store = get_typestore(Stores.ROS2_HUMBLE)
    reader = AnyReader([path], default_typestore=store)
    reader.open()
    return reader


class _BagStream(Stream):
    def __init__(self, cfg: BagConfig, path: Path, topic: str, kind: str, name: str, msgtype: str, pacer: Pacer,
                 count: int, rate: float | None):
        super().__init__(StreamInfo(name, kind, rate, detail=f"bag {path.name} {topic} ({msgtype}, {count} msgs)"))
        self.cfg = cfg
        self.path = path
        self.topic = topic
        self.msgtype = msgtype
        self.pacer = pacer
        self.stats = {"messages": 0, "bad": 0}
        self.bad_reasons: dict[str, int] = {}
        self._warned: set[str] = set()

    def _bad(self, exc: Exception):
        self.stats["bad"] += 1
        key = str(exc).split(";")[0][:80]
        self.bad_reasons[key] = self.bad_reasons.get(key, 0) + 1
        if key not in self._warned:
            self._warned.add(key)
            log.warning("bag %s: %s (counted; further ones are not logged)", self.topic, exc)

    def read(self):
        reader = _open_reader(self.path, self.cfg.typestore)
        try:
            conns = [c for c in reader.connections if c.topic == self.topic]
            seq = 0
            for conn, bag_ns, raw in reader.messages(connections=conns):
                if self.stopped:
                    return
                seq += 1
                self.stats["messages"] += 1
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                    stamp = _stamp(msg, bag_ns, self.cfg.stamps)
                except Exception as exc:  # a message the library cannot read: count it
                    self._bad(BadMessage(f"cannot deserialize: {exc}"))
                    continue
                if not self.pacer.wait(bag_ns * 1e-9, self._stop):
                    return
                kind = self.info.kind
                try:
                    if kind == "camera":
                        if conn.msgtype in COMPRESSED_TYPES:
                            img, fmt = compressed_from_msg(msg)
                        else:
                            img, fmt = image_from_msg(msg)
                        yield CameraFrame(self.info.name, stamp, seq, img, fmt)
                    elif kind == "lidar":
                        pts, inten, t = cloud_from_msg(msg)
                        yield Scan(stamp, seq, pts, inten, t, frame=self.info.name)
                    else:
                        yield Pose(stamp, pose_from_msg(msg), seq)
                except BadMessage as exc:
                    self._bad(exc)
                    if kind == "camera":  # the daemon counts it as a bad frame of that camera
                        yield CameraFrame(self.info.name, stamp, seq, None, "bgr", meta={"bad": str(exc)})
        finally:
            reader.close()


class BagSource(SourceLoader):
    def __init__(self, cfg: BagConfig, rig, where: str = "sources", base_dir: Path | None = None):
        self.cfg = cfg
        self.rig = rig
        self.where = where
        self.base_dir = base_dir or Path.cwd()

    def __call__(self) -> SourceRunner:
        cfg = self.cfg
        where = f"{self.where}: bag"
        path = Path(cfg.path).expanduser()
        if not path.is_absolute():
            path = self.base_dir / path
        if not path.exists():
            raise UserError(f"{where}: {path} does not exist; give a ROS1 .bag file or a ROS2 bag directory")
        if path.is_file() and path.suffix in (".db3", ".mcap"):
            path = path.parent  # a ROS2 storage file: the bag is its directory
        try:
            reader = _open_reader(path, cfg.typestore)
        except Exception as exc:  # rosbags raises its own errors for unreadable bags
            raise UserError(f"{where}: cannot open {path} as a ROS bag ({type(exc).__name__}: {exc})") from None
        try:
            topics = {}
            for c in reader.connections:
                t = topics.setdefault(c.topic, [c.msgtype, 0])
                t[1] += int(getattr(c, "msgcount", 0) or 0)
            start_ns, end_ns = reader.start_time, reader.end_time
        finally:
            reader.close()
        dur = max((end_ns - start_ns) * 1e-9, 1e-9)
        listing = ", ".join(f"{t} ({m})" for t, (m, _) in sorted(topics.items())) or "none"

        def need(topic, types, what):
            if topic not in topics:
                raise UserError(f"{where}: topic {topic!r} ({what}) is not in {path.name}; it has: {listing}")
            if topics[topic][0] not in types:
                raise UserError(f"{where}: topic {topic!r} is {topics[topic][0]}, expected {types[0]} for the {what}")
            return topics[topic]

        pacer = Pacer(cfg.speed, stamp0=start_ns * 1e-9)
        streams = []
        cams = cfg.cameras
        if cams is None:
            cams = {n: c.topic for n, c in self.rig.cameras.items() if c.topic and c.topic in topics}
            if not cams:
                raise UserError(f"{where}: none of the rig's camera topics is in {path.name} (it has: {listing}); "
                                "map them with cameras: {{camera: topic}}")
        for name, topic in cams.items():
            if name not in self.rig.cameras:
                raise UserError(f"{where}: camera {name!r} is not in the rig (it has {', '.join(self.rig.cameras)}); fix cameras")
            mtype, n = need(topic, IMAGE_TYPES + COMPRESSED_TYPES, f"camera {name}")
            streams.append(_BagStream(cfg, path, topic, "camera", name, mtype, pacer, n, n / dur if n else None))
        lidar = cfg.lidar
        if lidar == "auto":
            lt = self.rig.lidar.topic if self.rig.lidar is not None else ""
            lidar = lt if lt and lt in topics else None
        if lidar:
            if self.rig.lidar is None:
                raise UserError(f"{where}: lidar topic {lidar!r} given but the rig has no LiDAR; add one to the rig or set lidar: null")
            mtype, n = need(lidar, CLOUD_TYPES, "LiDAR")
            streams.append(_BagStream(cfg, path, lidar, "lidar", self.rig.lidar.name, mtype, pacer, n, n / dur if n else None))
        odom = cfg.odometry
        if odom == "auto":
            cands = [t for t, (m, _) in topics.items() if m in ODOM_TYPES]
            odom = cands[0] if len(cands) == 1 else None
        if odom:
            mtype, n = need(odom, ODOM_TYPES, "odometry")
            streams.append(_BagStream(cfg, path, odom, "odometry", "odometry", mtype, pacer, n, n / dur if n else None))
        return SourceRunner(streams, f"bag:{path.name}", pacer=pacer)
