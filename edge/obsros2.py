"""Observations between the detector's and the mapper's computer over ROS 2 (``split.transport: ros2``).

The same payload as over ZeroMQ (:mod:`edge.obswire`: the header JSON with every numeric field of
the :class:`~edge.observation.Observation` and the sender's number ``n``, the crop's JPEG bytes, an
end message when the detector stops), one DDS sample per message, as a
``sensor_msgs/CompressedImage`` on ``split.topic`` (default ``/earlap/observations``):

============== ==============================================================================
``header``     ``stamp``: the observation's sensor stamp; ``frame_id``: its camera (the end
               message: zero stamp, empty frame id)
``format``     ``EARLAP-OBS/1`` + one space + the header JSON (the wire format's first two frames)
``data``       the crop's JPEG bytes (empty when the crop could not be cut, and for the end
               message)
============== ==============================================================================

Why this type: one message carries the header and its crop together, so the mapper can never get
one without the other or pair them wrongly (a ``std_msgs/String`` for the header and a
``UInt8MultiArray`` for the JPEG would be two samples on two topics, lost, reordered and queued
separately); it exists as a wheel (``sensor_msgs``, as the ``ros2`` source uses it); its
``header`` gives ``ros2 topic echo`` / ``hz`` / ``delay`` the sensor time and the camera; the
data is a real JPEG. What it is not: a typed message. A robot with a full ROS 2 install and a
colcon workspace would define ``earlap_msgs/msg/Observation`` (``std_msgs/Header header``,
``string camera``, ``int32 label``, ``uint32 seq``, ``uint32 n``, ``float32[4] box``,
``float64`` confidence, g_col, g_size, range_m, range_spread_m, ``int32 range_points``,
sharpness, brightness, size_range_m, ``float64[3]`` ray_camera / ray_base / ray_world,
``float64[16]`` T_world_base / T_base_camera, ``sensor_msgs/CompressedImage crop`` with the crop's
size, box and brightness) and ``earlap_msgs/msg/ObservationEnd``; no JSON to parse, and
``ros2 topic echo`` would show the fields. No such wheel exists here, and the payload is the
ZeroMQ carrier's byte for byte, so the two carriers share one encoder and one decoder.

**QoS**: reliable, keep last ``split.depth`` (1000), **transient local** (both ends; a volatile
subscription would still match, but lose what was sent before it joined). Reliable: no
observation is dropped for a lost fragment. Transient local: what the detector published before
the mapper's subscription matched (DDS discovery takes about a second; or the mapper starts later)
is kept for it, up to ``depth`` observations, the way ZeroMQ's PUSH queue keeps them for a mapper
that is not there yet. What is not delivered is counted, never silent:

* the detector counts ``observations_dropped``: publishes that failed, and observations evicted
  from its history while no mapper was matched (more than ``depth`` published with nobody
  listening: the oldest go);
* the mapper counts ``lost`` (:class:`edge.mapper.Mapper`): gaps in the numbers ``n`` (a sample a
  matched mapper missed, e.g. evicted from a full history while it was behind) and the shortfall
  against the end message's count; and ``lost_reported_by_dds``, the middleware's own
  ``message_lost`` event;
* a burst of more than ``depth`` observations before the mapper acknowledges them loses the
  oldest of them on the way (keep-last evicts unacknowledged samples; measured with
  ``python -m bench.obscarrier``: 3000 back to back lost 0 to 51, each one counted by the mapper,
  docs/pipeline.md); at a steady 200 a second nothing was lost;
* the end message is published like an observation; at its stop the detector waits up to
  ``split.end_timeout_s`` for a mapper to be matched and to acknowledge everything
  (``end_delivered`` in its summary: false when no mapper took it in time).

Sizes: a header is about 1 kB of JSON, a crop 5 to 13 kB (docs/pipeline.md), so ``depth`` 1000 is
at most ~15 MB of history on each side. Between two computers Fast DDS sends these over UDP (one
or a few datagrams each); the shared-memory profile (``edge/config/fastdds_shm.xml``) changes
nothing for them. Each end is one :class:`~edge.sources.ros2msg.RosNode` (its own rclpy context,
node ``earlap_split_detector`` / ``earlap_split_mapper`` in ``split.namespace``, on
``split.domain_id``).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections import deque

from earlap.errors import UserError
from edge.comms import prepare_crop
from edge.obswire import encode_observation, end_message

__all__ = ["OBS_TYPE", "RosObservationReceiver", "RosObservationSender", "frames_of", "obs_qos", "to_msg"]

log = logging.getLogger(__name__)

OBS_TYPE = "sensor_msgs/msg/CompressedImage"


def obs_qos(depth: int):
    """Reliable, keep last ``depth``, transient local (module doc)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(depth), reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def to_msg(frames: list[bytes], stamp: float | None = None, camera: str = ""):
    """A wire message (:func:`edge.obswire.encode_observation` / ``end_message``) as a CompressedImage."""
    from sensor_msgs.msg import CompressedImage

    from edge.sources.ros2msg import stamp_to_msg

    m = CompressedImage()
    m.format = frames[0].decode("ascii") + " " + frames[1].decode("utf-8")
    m.data = bytes(frames[2]) if len(frames) > 2 else b""
    if stamp is not None and stamp == stamp and stamp > 0:
        stamp_to_msg(stamp, m.header.stamp)
    m.header.frame_id = camera
    return m


def frames_of(msg) -> list[bytes]:
    """The wire frames of a received CompressedImage (whatever it holds: the decoder judges it)."""
    magic, _, header = str(msg.format).partition(" ")
    return [magic.encode("utf-8"), header.encode("utf-8"), bytes(msg.data)]


def _start(split, name: str, where: str):
    from edge.sources.ros2msg import RosNode, import_rclpy

    import_rclpy(f"{where}.transport ros2")  # first: a computer without the extra hears what to install
    return RosNode(name, split.namespace, split.domain_id, where)


def _bad_topic(ros, split, where: str, exc: Exception) -> UserError:
    from edge.sources.ros2msg import error_line

    ros.close()
    return UserError(f"{where}.topic {split.topic!r}: {error_line(exc)}; give a ROS 2 topic name such as "
                     "/earlap/observations")


class RosObservationSender:
    """The detector computer's end over ROS 2 (module doc); the interface of
    :class:`edge.obswire.ObservationSender`: ``send(observed)``, ``summary()``, ``close(linger_s, **end_info)``."""

    transport = "ros2"

    def __init__(self, split, comms_config, where: str = "split"):
        self.ros = _start(split, "earlap_split_detector", where)
        from sensor_msgs.msg import CompressedImage

        try:
            self.pub = self.ros.node.create_publisher(CompressedImage, split.topic, obs_qos(split.depth))
        except Exception as exc:  # an invalid topic name
            raise _bad_topic(self.ros, split, where, exc) from None
        self.topic = self.pub.topic_name
        self.depth = int(split.depth)
        self.domain_id = self.ros.context.get_domain_id()
        self.comms_config = comms_config
        self.end_timeout_s = float(split.end_timeout_s)
        self.stats = {"sent": 0, "dropped": 0, "publish_failed": 0, "unmatched_evicted": 0}
        self.end_delivered: bool | None = None
        self._unmatched = 0  # published since the last time a mapper was matched
        log.info("split: observations on ROS 2 topic %s (domain %d, reliable, transient local, depth %d)",
                 self.topic, self.domain_id, self.depth)

    def send(self, observed) -> None:
        """``[(Observation, tag), ...]`` from :meth:`edge.pipeline.Pipeline.observe`: each one's
        crop cut (:func:`edge.comms.prepare_crop`), then :meth:`send_prepared`."""
        for obs, _ in observed:
            self.send_prepared(dataclasses.replace(obs, crop=prepare_crop(self.comms_config, obs), image=None))

    def send_prepared(self, obs) -> None:
        """One observation whose crop is already cut (``crop`` set or None, no image): numbered and published."""
        frames = encode_observation(obs, n=self.stats["sent"] + 1)
        try:
            self.pub.publish(to_msg(frames, obs.stamp, obs.camera))
        except Exception as exc:  # the context went away under us
            self.stats["publish_failed"] += 1
            self.stats["dropped"] += 1
            if self.stats["publish_failed"] == 1:
                log.warning("split: publishing an observation failed (%s: %s); counted as dropped, further ones "
                            "are not logged", type(exc).__name__, exc)
            return
        self.stats["sent"] += 1
        if self.pub.get_subscription_count() == 0:
            self._unmatched += 1
            if self._unmatched > self.depth:  # the history is full and nobody has taken the oldest: it went
                self.stats["unmatched_evicted"] += 1
                self.stats["dropped"] += 1
                if self.stats["unmatched_evicted"] == 1:
                    log.warning("split: no mapper on %s and %d observations queued: the oldest are dropped "
                                "(counted; raise split.depth to keep more)", self.topic, self.depth)
        else:
            self._unmatched = 0

    def summary(self) -> dict:
        """summary.json's ``split`` on the detector."""
        return {"transport": "ros2", "topic": self.topic, "domain_id": self.domain_id, "depth": self.depth,
                "observations_sent": self.stats["sent"], "observations_dropped": self.stats["dropped"],
                "publish_failed": self.stats["publish_failed"], "unmatched_evicted": self.stats["unmatched_evicted"],
                "end_delivered": self.end_delivered}

    def close(self, linger_s: float | None = None, **end_info) -> None:
        """Publish the end message, wait up to ``linger_s`` (default ``split.end_timeout_s``) for a
        mapper to be matched and to acknowledge everything, then release the node."""
        if self.ros.closed:
            return
        linger_s = self.end_timeout_s if linger_s is None else float(linger_s)
        deadline = time.monotonic() + linger_s
        try:
            self.pub.publish(to_msg(end_message(**{"observations": self.stats["sent"], **end_info})))
            while self.pub.get_subscription_count() == 0 and time.monotonic() < deadline:
                time.sleep(0.05)
            matched = self.pub.get_subscription_count() > 0
            acked = False
            if matched and linger_s > 0:
                from rclpy.duration import Duration

                acked = bool(self.pub.wait_for_all_acked(Duration(seconds=max(deadline - time.monotonic(), 0.01))))
            self.end_delivered = matched and acked
        except Exception as exc:
            log.warning("split: the end message: %s: %s", type(exc).__name__, exc)
            self.end_delivered = False
        if linger_s > 0 and not self.end_delivered:
            log.warning("split: no mapper on %s acknowledged the observations and the end message within %.1f s "
                        "(end_delivered false in the summary)", self.topic, linger_s)
        self.ros.close()


class RosObservationReceiver:
    """The mapper computer's end over ROS 2: a subscription whose messages the executor thread
    queues (unbounded: a message DDS has delivered is never dropped here) until :meth:`receive`
    takes them."""

    transport = "ros2"

    def __init__(self, split, where: str = "split"):
        self.ros = _start(split, "earlap_split_mapper", where)
        from rclpy.event_handler import SubscriptionEventCallbacks, UnsupportedEventTypeError
        from sensor_msgs.msg import CompressedImage

        self._q: deque = deque()
        self._cond = threading.Condition()
        self.depth = int(split.depth)
        self.domain_id = self.ros.context.get_domain_id()
        self.stats = {"messages": 0, "lost_reported_by_dds": 0}
        node, qos = self.ros.node, obs_qos(split.depth)
        try:
            try:
                self.sub = node.create_subscription(CompressedImage, split.topic, self._on_msg, qos,
                                                    event_callbacks=SubscriptionEventCallbacks(message_lost=self._on_lost))
            except UnsupportedEventTypeError:  # a middleware without the event: the numbers still count losses
                self.sub = node.create_subscription(CompressedImage, split.topic, self._on_msg, qos)
        except Exception as exc:  # an invalid topic name
            raise _bad_topic(self.ros, split, where, exc) from None
        self.topic = self.sub.topic_name

    # executor thread
    def _on_msg(self, msg) -> None:
        frames = frames_of(msg)
        with self._cond:
            self._q.append(frames)
            self.stats["messages"] += 1
            self._cond.notify()

    def _on_lost(self, info) -> None:
        self.stats["lost_reported_by_dds"] += int(info.total_count_change)

    def describe(self) -> dict:
        return {"transport": "ros2", "topic": self.topic, "domain_id": self.domain_id, "depth": self.depth,
                "lost_reported_by_dds": self.stats["lost_reported_by_dds"]}

    def receive(self, timeout_s: float) -> list[list[bytes]]:
        with self._cond:
            if not self._q:
                self._cond.wait(timeout_s)
            out = list(self._q)
            self._q.clear()
        return out

    def close(self, linger_s: float = 1.0) -> None:
        """Release the node; after messages were received, ``linger_s`` first, so the reliable
        reader acknowledges the last of them (the end message) before its participant goes: the
        detector's wait for acknowledgement otherwise ran into its timeout (end_delivered false)
        when the mapper stopped at once on the end message."""
        if self.stats["messages"] and linger_s > 0 and not self.ros.closed:
            time.sleep(linger_s)
        self.ros.close()
