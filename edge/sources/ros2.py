"""Live ROS 2 topics through rclpy (the optional ``[ros2]`` extra: ``pip install 'earlap-edge[ros2]'``).

``sources: [{kind: ros2, ...}]``: per rig camera a ``sensor_msgs/Image`` or
``sensor_msgs/CompressedImage`` topic, the LiDAR's ``sensor_msgs/PointCloud2`` and the robot's
``nav_msgs/Odometry``, each delivered as the same :class:`CameraFrame` / :class:`Scan` /
:class:`Pose` values as every other source, stamped with the message's header stamp (sensor
time, never the arrival time).

Conversions are the bag source's (:mod:`edge.sources.bag`: one implementation of each): Image
encodings bgr8, rgb8, mono8, bgra8, rgba8, yuv422 (ROS's name for UYVY), uyvy, yuv422_yuy2 /
yuyv / yuy2 (padded rows allowed), plus nv12 (a Y plane of ``step x height`` then the
interleaved UV plane: CameraFrame's ``nv12`` without a copy); CompressedImage jpeg / png decoded
with ``cv2.imdecode`` in that camera's own thread; PointCloud2 float x y z at any offsets, any
``point_step``, organized or not, with intensity and per-point time when present, non-finite
points dropped; Odometry's ``pose.pose`` as ``T_world_base``.

The rclpy plumbing and the message conversions are :mod:`edge.sources.ros2msg`.

Threads: one rclpy context, one node and one executor thread per source (:class:`RosNode`). The
executor takes each message (rclpy's deserialization into the Python message; a ``raw=True``
subscription deserialized later in the stream's thread cost more CPU per frame) and hands it to its stream's bounded queue (``depth`` messages: when a reader
falls behind, the oldest is dropped and counted); the conversion, the checks and the JPEG / PNG
decoding happen in the stream's thread (the daemon's camera / LiDAR / odometry threads), so five
cameras decode in five threads, as with the other sources.

At start (the loader, before anything runs; every refusal is one :class:`UserError` line):

* every topic whose message type must be found (``type: auto`` cameras, the LiDAR, odometry) is
  looked up in the ROS graph for up to ``start_timeout_s``; a publisher of another message type
  refuses; a publisher whose QoS cannot reach the configured subscription (best effort vs
  ``qos: reliable``) refuses;
* each camera's ``CameraInfo`` (``camera_info: check``, the default) is compared with the rig
  camera: size, the camera matrix (``info_tol_px``) and distortion (``info_tol_dist``); a
  mismatch refuses with the numbers (``warn``: logged; ``ignore``: not subscribed);
* the first odometry message is checked against ``odom_frame`` / ``base_frame``, and the first
  cloud against ``lidar_frame`` (``auto``: the rig LiDAR's name, whose ``T_base_lidar`` the range
  estimate uses) and for float x y z fields, when they arrive within ``start_timeout_s``.

While running nothing is fatal: a frame of the wrong size, encoding or layout, a zero stamp, a
cloud that does not parse or is in another frame than ``lidar_frame``, odometry in another frame
are counted in ``stream.stats`` (``rejected_reasons``, the :class:`~edge.types.FrameError` reason
keys; ``frame`` for a frame id) and, for cameras and the
LiDAR, delivered as a bad item the daemon counts too. A topic that goes silent simply delivers
nothing: the scheduler sees a stalled camera, the scan buffer a LiDAR dropout, exactly as with
any other source, and the camera rejoins when messages come back.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections import deque
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from earlap.errors import UserError
from edge.sources.base import CameraFrame, Pose, Scan, SourceLoader, SourceRunner, Stream, StreamInfo
from edge.sources.bag import _ENC as BAG_ENCODINGS
from edge.sources.bag import BadMessage, cloud_from_msg, pose_from_msg
from edge.sources.ros2msg import (RosNode, camera_info_mismatch, cloud_points, frame_from_image, import_rclpy,
                                  qos_profile, stamp_of)
from edge.types import FrameError

log = logging.getLogger(__name__)

__all__ = ["Ros2Camera", "Ros2Config", "Ros2Source", "Ros2Runner"]

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
ODOM_TYPE = "nav_msgs/msg/Odometry"
INFO_TYPE = "sensor_msgs/msg/CameraInfo"
_NAME_RE = r"^[A-Za-z][A-Za-z0-9_]*$"


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Ros2Camera(_Model):
    """One camera's topics (``cameras: {front: {topic: ..., type: ..., camera_info: ...}}``)."""

    topic: str = Field(min_length=1, description="the image topic")
    type: Literal["auto", "image", "compressed"] = Field(
        "auto", description="auto: the type its publisher has (found at start); image / compressed: subscribe "
                            "even before a publisher exists")
    camera_info: str | None = Field("auto", description="CameraInfo topic; auto: camera_info beside the image topic "
                                                        "(image_transport's layout); null: none (no check)")

    @model_validator(mode="before")
    @classmethod
    def _topic_alone(cls, v):
        """``front: /front/image_raw`` is ``front: {topic: /front/image_raw}``."""
        if isinstance(v, str):
            return {"topic": v}
        if v is not None and not isinstance(v, (dict, BaseModel)):
            raise ValueError(f"give a topic or {{topic, type, camera_info}}, not {v!r}")
        return v


class Ros2Config(_Model):
    """``sources: [{kind: ros2, ...}]`` in daemon.yaml."""

    kind: Literal["ros2"] = "ros2"
    cameras: dict[str, Ros2Camera] | None = Field(
        None, description="rig camera -> image topic (or {topic, type, camera_info}); null: every rig camera's topic")
    lidar: str | None = Field("auto", description="PointCloud2 topic; auto: the rig LiDAR's topic; null: none")
    lidar_frame: str | None = Field("auto", description="the header.frame_id clouds must have; auto: the rig LiDAR's "
                                                        "name; null: any")
    odometry: str | None = Field("auto", description="Odometry topic; auto: the only one published at start; null: none")
    odom_frame: str | None = Field(None, description="the header.frame_id odometry must have (e.g. odom); null: any")
    base_frame: str | None = Field(None, description="the child_frame_id odometry must have (e.g. base_link); null: any")
    camera_info: Literal["check", "warn", "ignore"] = Field(
        "check", description="CameraInfo against the rig camera at start: refuse a mismatch, warn, or do not look")
    info_tol_px: float = Field(1.0, ge=0, description="largest difference of fx, fy, cx, cy, in pixels")
    info_tol_dist: float = Field(1e-3, ge=0, description="largest difference of a distortion coefficient")
    check_size: bool = Field(True, description="frames whose size differs from the rig camera's are counted bad")
    qos: Literal["sensor_data", "reliable"] = Field(
        "sensor_data", description="subscription QoS: sensor_data (best effort, keep last depth: takes any publisher) "
                                   "or reliable (a best-effort publisher is refused at start)")
    depth: int = Field(5, ge=1, le=1000, description="messages kept per topic (DDS history and the stream's queue)")
    domain_id: int | None = Field(None, ge=0, le=232, description="ROS domain; null: ROS_DOMAIN_ID (or 0)")
    node_name: str = Field("earlap_edge", pattern=_NAME_RE, description="this source's node")
    namespace: str = Field("", description="the node's namespace (relative topics resolve in it)")
    start_timeout_s: float = Field(5.0, gt=0, le=120, description="at start: how long to wait for publishers, "
                                   "CameraInfo and the first odometry / cloud")


# ---------------------------------------------------------------------------------------------- streams


class _TopicStream(Stream):
    """One topic's messages: the executor thread queues them (:meth:`push`), ``read()`` converts
    them in the reading thread."""

    restartable = True  # a restart resumes reading the same queue

    def __init__(self, info: StreamInfo, topic: str, msg_cls, depth: int, owner: "_Shared"):
        super().__init__(info)
        self.topic = topic
        self.msg_cls = msg_cls
        self._q: deque = deque(maxlen=depth)
        self._cond = threading.Condition()
        self._owner = owner
        self._seq = 0
        self._warned: set[str] = set()
        self._last_stamp: float | None = None
        self.running = False
        self.stats = {"messages": 0, "delivered": 0, "dropped": 0, "dropped_before_start": 0, "rejected": 0,
                      "rejected_reasons": {}, "largest_stamp_gap_s": 0.0}

    # executor thread
    def push(self, msg) -> None:
        with self._cond:
            if len(self._q) == self._q.maxlen:  # the oldest goes: the reader is behind, or not reading yet
                self.stats["dropped" if self.running else "dropped_before_start"] += 1
            self._q.append(msg)
            self.stats["messages"] += 1
            self._cond.notify()

    def peek(self):
        """The oldest queued message (start-up checks), or None; it stays queued."""
        with self._cond:
            return self._q[0] if self._q else None

    def begin(self) -> None:
        """The run starts: what queued up before it (during the rung measurements) is stale."""
        with self._cond:
            self.stats["dropped_before_start"] += len(self._q)
            self._q.clear()
            self.running = True

    def stop(self) -> None:
        super().stop()
        with self._cond:
            self._cond.notify_all()

    def _reject(self, reason: str, message: str) -> None:
        self.stats["rejected"] += 1
        rr = self.stats["rejected_reasons"]
        rr[reason] = rr.get(reason, 0) + 1
        if reason not in self._warned:
            self._warned.add(reason)
            log.warning("ros2 %s %s: %s (counted; further ones are not logged)", self.info.kind, self.topic, message)

    def read(self):
        while not self.stopped:
            with self._cond:
                if not self._q:
                    self._cond.wait(0.1)
                    continue
                msg = self._q.popleft()
            self._seq += 1
            item = self.convert(msg, self._seq)
            if item is None:
                continue
            self.stats["delivered"] += 1
            st = getattr(item, "stamp", math.nan)
            if self._last_stamp is not None and st > self._last_stamp:
                self.stats["largest_stamp_gap_s"] = max(self.stats["largest_stamp_gap_s"], round(st - self._last_stamp, 6))
            if math.isfinite(st):
                self._last_stamp = st if self._last_stamp is None else max(self._last_stamp, st)
            yield item

    def convert(self, msg, seq: int):  # pragma: no cover - overridden
        raise NotImplementedError

    def close(self) -> None:
        self._owner.release(self)


class _CameraStream(_TopicStream):
    def __init__(self, info, topic, msg_cls, depth, owner, model, compressed: bool, check_size: bool):
        super().__init__(info, topic, msg_cls, depth, owner)
        self.model = model
        self.compressed = compressed
        self.check_size = check_size

    def convert(self, msg, seq):
        name = self.info.name
        try:
            f = frame_from_image(msg, name, seq, self.compressed)
            if self.check_size and (f.width, f.height) != (self.model.width, self.model.height):
                raise FrameError(f"camera {name}: frame {f.width}x{f.height}, the rig camera is "
                                 f"{self.model.width}x{self.model.height}", "size")
            return f
        except FrameError as exc:
            self._reject(exc.reason, str(exc))
            stamp = stamp_of(msg.header.stamp)
            # delivered as a bad frame: the daemon counts it for this camera too
            return CameraFrame(name, stamp, seq, None, "bgr", meta={"bad": str(exc), "reason": exc.reason})


class _LidarStream(_TopicStream):
    def __init__(self, info, topic, msg_cls, depth, owner, frame: str | None):
        super().__init__(info, topic, msg_cls, depth, owner)
        self.frame = frame

    def convert(self, msg, seq):
        stamp = stamp_of(msg.header.stamp)
        why = _cloud_frame_problem(msg, self.frame)
        if why:
            self._reject("frame", why)
            return Scan(stamp, seq, None, meta={"bad": why})  # counted by the daemon as a bad scan
        try:
            if not stamp > 0:
                raise BadMessage("header stamp is zero")
            pts, inten, t = cloud_points(msg)
        except BadMessage as exc:
            self._reject("cloud" if "stamp" not in str(exc) else "stamp", str(exc))
            return Scan(stamp, seq, None, meta={"bad": str(exc)})  # counted by the daemon as a bad scan
        return Scan(stamp, seq, pts, inten, t, frame=self.info.name, meta={"frame_id": msg.header.frame_id})


class _OdometryStream(_TopicStream):
    def __init__(self, info, topic, msg_cls, depth, owner, odom_frame, base_frame):
        super().__init__(info, topic, msg_cls, depth, owner)
        self.odom_frame, self.base_frame = odom_frame, base_frame

    def convert(self, msg, seq):
        why = _odom_frame_problem(msg, self.odom_frame, self.base_frame)
        if why:
            self._reject("frame", why)
            return None
        stamp = stamp_of(msg.header.stamp)
        if not stamp > 0:
            self._reject("stamp", "header stamp is zero")
            return None
        try:
            T = pose_from_msg(msg)
        except BadMessage as exc:
            self._reject("pose", str(exc))
            return None
        return Pose(stamp, T, seq, frame=msg.header.frame_id or "odom")


def _cloud_frame_problem(msg, frame: str | None) -> str | None:
    if frame is not None and msg.header.frame_id.lstrip("/") != frame.lstrip("/"):
        return f"cloud in frame {msg.header.frame_id!r}, configured lidar_frame is {frame!r}"
    return None


def _odom_frame_problem(msg, odom_frame, base_frame) -> str | None:
    if odom_frame is not None and msg.header.frame_id.lstrip("/") != odom_frame.lstrip("/"):
        return f"odometry in frame {msg.header.frame_id!r}, configured odom_frame is {odom_frame!r}"
    if base_frame is not None and msg.child_frame_id.lstrip("/") != base_frame.lstrip("/"):
        return f"odometry of child frame {msg.child_frame_id!r}, configured base_frame is {base_frame!r}"
    return None


class _Shared:
    """The node the streams share: closed when the last stream is closed (the daemon closes the
    streams one by one) or when the runner is."""

    def __init__(self, node: RosNode):
        self.node = node
        self.open_streams: set[int] = set()
        self.subscriptions: list = []
        self._lock = threading.Lock()

    def release(self, stream) -> None:
        with self._lock:
            self.open_streams.discard(id(stream))
            last = not self.open_streams
        if last:
            self.node.close()


class Ros2Runner(SourceRunner):
    def __init__(self, streams, name, shared: _Shared, detail: dict):
        super().__init__(streams, name)
        self.shared = shared
        self.detail = detail

    def start(self) -> None:
        """The run starts: what queued up during the start-up (rung measurements) is stale."""
        for s in self.streams:
            s.begin()

    def describe(self) -> dict:
        d = super().describe()
        d.update(self.detail)
        return d

    def close(self) -> None:
        for s in self.streams:
            s.stop()
        self.shared.node.close()


# ---------------------------------------------------------------------------------------------- the loader


def _sibling_info_topic(topic: str) -> str:
    base = topic[: -len("/compressed")] if topic.endswith("/compressed") else topic
    head, _, _ = base.rpartition("/")
    return f"{head}/camera_info"


def _reliability_name(p) -> str:
    return getattr(p.qos_profile.reliability, "name", str(p.qos_profile.reliability)).lower()


class Ros2Source(SourceLoader):
    """Subscribes, checks what it can at start (module doc) and returns the runner."""

    def __init__(self, cfg: Ros2Config, rig, where: str = "sources"):
        self.cfg = cfg
        self.rig = rig
        self.where = f"{where}: ros2"

    def _cameras(self) -> dict[str, Ros2Camera]:
        cfg, rig, where = self.cfg, self.rig, self.where
        if cfg.cameras is None:
            cams = {n: Ros2Camera(topic=c.topic) for n, c in rig.cameras.items() if c.topic}
            if not cams:
                raise UserError(f"{where}: the rig's cameras have no topics; map them with cameras: {{camera: topic}}")
            return cams
        out = {}
        for name, c in cfg.cameras.items():
            if name not in rig.cameras:
                raise UserError(f"{where}: camera {name!r} is not in the rig (it has {', '.join(rig.cameras)}); fix cameras")
            out[name] = c
        if not out:
            raise UserError(f"{where}: cameras is empty; give at least one {{camera: topic}}")
        return out

    def __call__(self) -> Ros2Runner:
        cfg, where = self.cfg, self.where
        import_rclpy(where)  # first: a robot without the extra hears what to install, nothing else
        cams = self._cameras()
        node = RosNode(cfg.node_name, cfg.namespace, cfg.domain_id, where)
        try:
            return self._open(node, cams)
        except BaseException:
            node.close()
            raise

    def _open(self, node: RosNode, cams: dict[str, Ros2Camera]) -> Ros2Runner:
        from nav_msgs.msg import Odometry
        from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2

        cfg, rig, where = self.cfg, self.rig, self.where
        t0 = time.monotonic()
        deadline = t0 + cfg.start_timeout_s
        qos = qos_profile(cfg.qos, cfg.depth)
        lidar = cfg.lidar
        if lidar == "auto":
            lidar = rig.lidar.topic if rig.lidar is not None and rig.lidar.topic else None
        if lidar and rig.lidar is None:
            raise UserError(f"{where}: lidar topic {lidar!r} given but the rig has no LiDAR; add one to the rig or set lidar: null")
        lidar_frame = cfg.lidar_frame
        if lidar_frame == "auto":
            lidar_frame = rig.lidar.name if rig.lidar is not None else None

        # 1. the graph: the publishers of every topic whose type matters
        wanted = {node.resolve(c.topic): ("camera", n) for n, c in cams.items()}
        if len(wanted) < len(cams):
            raise UserError(f"{where}: two cameras have the same topic; give each camera its own")
        if lidar:
            wanted[node.resolve(lidar)] = ("lidar", rig.lidar.name)
        odom = node.resolve(cfg.odometry) if cfg.odometry not in (None, "auto") else cfg.odometry
        if odom and odom != "auto":
            wanted[odom] = ("odometry", "odometry")
        # the publishers of every topic are waited for (their types checked, their first messages
        # seen); only a camera whose type is to be found refuses to start without one
        must_find = {t for t, (k, n) in wanted.items() if k == "camera" and cams[n].type == "auto"}
        pubs: dict[str, list] = {}
        while True:
            for t in wanted:
                pubs[t] = node.publishers(t)
            odom_cands = sorted(t for t, types in node.graph().items() if ODOM_TYPE in types and node.publishers(t))
            missing = [t for t in wanted if not pubs[t]]
            if (not missing and (odom != "auto" or odom_cands)) or time.monotonic() >= deadline:
                break
            time.sleep(0.05)
        t_found = time.monotonic() - t0
        if odom == "auto":
            if len(odom_cands) > 1:
                raise UserError(f"{where}: odometry auto, but {len(odom_cands)} Odometry topics are published "
                                f"({', '.join(odom_cands)}); name one with odometry: TOPIC")
            odom = odom_cands[0] if odom_cands else None
            if odom is None:
                log.warning("%s: no nav_msgs/Odometry topic published within %.1f s: running without odometry "
                            "(name one with odometry: TOPIC to wait for it)", where, cfg.start_timeout_s)
            else:
                wanted[odom] = ("odometry", "odometry")
                pubs[odom] = node.publishers(odom)

        def listing(types) -> str:
            """The published topics of these types (what the user may have meant)."""
            g = node.graph()
            hits = [f"{t} ({'/'.join(x.rsplit('/', 1)[-1] for x in v)})" for t, v in sorted(g.items())
                    if any(x in types for x in v) and node.publishers(t)]
            return ", ".join(hits[:10]) + (f" and {len(hits) - 10} more" if len(hits) > 10 else "") if hits else "none"

        expect = {"lidar": (CLOUD_TYPE,), "odometry": (ODOM_TYPE,)}
        types: dict[str, str] = {}
        for topic, (kind, name) in wanted.items():
            what = f"camera {name}" if kind == "camera" else ("the LiDAR" if kind == "lidar" else "odometry")
            if kind == "camera":
                ok = {"auto": (IMAGE_TYPE, COMPRESSED_TYPE), "image": (IMAGE_TYPE,),
                      "compressed": (COMPRESSED_TYPE,)}[cams[name].type]
            else:
                ok = expect[kind]
            seen = sorted({p.topic_type for p in pubs[topic]})
            bad = [t for t in seen if t not in ok]
            if bad:
                raise UserError(f"{where}: topic {topic} ({what}) is {', '.join(bad)}, expected {' or '.join(ok)}; "
                                "fix the topic name" + ("" if kind != "camera" else " or its type"))
            if not seen:
                if topic in must_find:
                    raise UserError(f"{where}: topic {topic} ({what}) has no publisher after {cfg.start_timeout_s:g} s "
                                    f"(topics of that kind published now: {listing(ok)}); start its driver first, "
                                    "fix the topic name, or give the camera's type (image / compressed) to subscribe "
                                    "and wait for it")
                log.warning("%s: topic %s (%s) has no publisher yet: subscribed, it joins when one starts", where, topic, what)
                types[topic] = ok[0]
            else:
                types[topic] = seen[0]
            if cfg.qos != "sensor_data" and pubs[topic] and all(_reliability_name(p) == "best_effort" for p in pubs[topic]):
                raise UserError(f"{where}: topic {topic} ({what}) is published best effort; a {cfg.qos} subscription "
                                "never receives it; use qos: sensor_data (or make the publisher reliable)")

        # 2. the subscriptions: each message into its stream's queue
        shared = _Shared(node)
        streams: list[_TopicStream] = []
        for name, c in cams.items():
            topic = node.resolve(c.topic)
            compressed = types[topic] == COMPRESSED_TYPE
            m = rig.cameras[name].model
            info = StreamInfo(name, "camera", None, m.width, m.height, f"ros2 {topic} ({types[topic]})")
            s = _CameraStream(info, topic, CompressedImage if compressed else Image, cfg.depth, shared, m, compressed,
                              cfg.check_size)
            streams.append(s)
        if lidar:
            topic = node.resolve(lidar)
            streams.append(_LidarStream(StreamInfo(rig.lidar.name, "lidar", None, detail=f"ros2 {topic} ({CLOUD_TYPE})"),
                                        topic, PointCloud2, cfg.depth, shared, lidar_frame))
        if odom:
            streams.append(_OdometryStream(StreamInfo("odometry", "odometry", None, detail=f"ros2 {odom} ({ODOM_TYPE})"),
                                           odom, Odometry, cfg.depth, shared, cfg.odom_frame, cfg.base_frame))
        for s in streams:
            shared.open_streams.add(id(s))
            shared.subscriptions.append(node.node.create_subscription(s.msg_cls, s.topic, s.push, qos))
        infos: dict[str, Any] = {}
        info_subs = []
        if cfg.camera_info != "ignore":
            info_qos = qos_profile("sensor_data", 1)  # best effort reaches reliable publishers too
            for name, c in cams.items():
                if c.camera_info is None:
                    continue
                it = _sibling_info_topic(node.resolve(c.topic)) if c.camera_info == "auto" else node.resolve(c.camera_info)
                info_subs.append((name, it, node.node.create_subscription(
                    CameraInfo, it, lambda msg, n=name: infos.setdefault(n, msg), info_qos)))

        # 3. what must be seen before the run: CameraInfo, the first odometry message and cloud
        by_kind = {s.info.kind: s for s in streams if s.info.kind != "camera"}
        while time.monotonic() < deadline:
            need_info = any(n not in infos for n, _, _ in info_subs)
            need_odom = odom and pubs.get(odom) and (cfg.odom_frame or cfg.base_frame) and not by_kind["odometry"]._q
            need_cloud = lidar and pubs.get(node.resolve(lidar)) and not by_kind["lidar"]._q
            if not (need_info or need_odom or need_cloud):
                break
            time.sleep(0.02)
        t_first = time.monotonic() - t0
        for name, it, sub in info_subs:
            msg = infos.get(name)
            model = rig.cameras[name].model
            if msg is None:
                text = f"{where}: no CameraInfo on {it} (camera {name}) within {cfg.start_timeout_s:g} s"
                if cfg.camera_info == "check":
                    raise UserError(f"{text}; publish it, name its topic (cameras.{name}.camera_info), or set "
                                    "camera_info: warn / ignore")
                log.warning("%s; the rig's calibration is used unchecked", text)
            else:
                diff = camera_info_mismatch(msg, model, cfg.info_tol_px, cfg.info_tol_dist)
                if diff:
                    text = (f"{where}: CameraInfo on {it} does not match rig camera {name}: {'; '.join(diff)} "
                            f"(tolerance {cfg.info_tol_px:g} px, distortion {cfg.info_tol_dist:g})")
                    if cfg.camera_info == "check":
                        raise UserError(f"{text}; recalibrate the rig at this setting (edge-calib), or set camera_info: warn")
                    log.warning("%s; the rig's calibration is used", text)
            node.node.destroy_subscription(sub)
        if odom and "odometry" in by_kind:
            first = by_kind["odometry"].peek()
            if first is not None:
                why = _odom_frame_problem(first, cfg.odom_frame, cfg.base_frame)
                if why:
                    raise UserError(f"{where}: {odom}: {why}; set odom_frame / base_frame to the robot's, or republish "
                                    "the odometry in that frame")
            elif cfg.odom_frame or cfg.base_frame:
                log.warning("%s: no odometry on %s within %.1f s: its frame is checked per message (counted rejections)",
                            where, odom, cfg.start_timeout_s)
        if lidar:
            first = by_kind["lidar"].peek()
            if first is not None:
                try:
                    cloud_from_msg(first)
                except BadMessage as exc:
                    raise UserError(f"{where}: {node.resolve(lidar)}: {exc}; the LiDAR needs float32 x, y, z fields "
                                    "(check the driver's point type)") from None
                why = _cloud_frame_problem(first, lidar_frame)
                if why:
                    auto = " (auto: the rig LiDAR's name)" if cfg.lidar_frame == "auto" else ""
                    raise UserError(f"{where}: {node.resolve(lidar)}: {why}{auto}; set lidar_frame to the driver's frame "
                                    "(the rig's T_base_lidar must be that frame's), null for any, or republish the cloud")
            elif lidar_frame is not None:
                log.warning("%s: no cloud on %s within %.1f s: its frame is checked per message (counted rejections)",
                            where, node.resolve(lidar), cfg.start_timeout_s)
        for s in streams:  # what the first frame says about the pixel format (the rate plan's conversion cost)
            if isinstance(s, _CameraStream) and not s.compressed:
                first = s.peek()
                if first is not None:
                    enc = str(first.encoding).lower()
                    fmt = "nv12" if enc == "nv12" else BAG_ENCODINGS.get(enc, ("bgr", 3))[0]
                    s.info = dataclasses.replace(s.info, pixel_format=fmt)
        log.info("%s: %d topics on domain %d, publishers found in %.2f s, CameraInfo and first messages in %.2f s",
                 where, len(streams), node.context.get_domain_id(), t_found, t_first)
        detail = {"domain_id": node.context.get_domain_id(), "node": node.node.get_fully_qualified_name(),
                  "qos": cfg.qos, "depth": cfg.depth}
        return Ros2Runner(streams, f"ros2:{node.node.get_fully_qualified_name()}", shared, detail)
