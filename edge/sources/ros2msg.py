"""ROS 2 plumbing and message conversions for the ``ros2`` source and the ROS 2 outputs.

What touches rclpy itself (:func:`import_rclpy`, :func:`qos_profile`, :class:`RosNode`: one
context, node and executor thread) and the pure conversions of messages into the runtime's values
(stamps, Image / CompressedImage into a :class:`~edge.sources.base.CameraFrame` with the bag
source's encodings plus nv12, PointCloud2 points, CameraInfo against a rig camera with the file
imports' checks). :mod:`edge.sources.ros2` builds the streams and the loader on these;
:mod:`edge.ros2_outputs` publishes through :class:`RosNode`. Nothing here imports rclpy at module
level.
"""

from __future__ import annotations

import logging
import threading

import numpy as np

from earlap.errors import UserError
from edge.sources.bag import _ENC as BAG_ENCODINGS
from edge.sources.bag import BadMessage, cloud_from_msg, compressed_from_msg, image_from_msg
from edge.sources.base import CameraFrame
from edge.types import FrameError

log = logging.getLogger(__name__)

INSTALL_HINT = "pip install 'earlap-edge[ros2]' (in the repository: pip install -e '.[ros2]')"
QOS_KINDS = ("sensor_data", "reliable")
#: Image encodings the source takes: the bag source's, plus nv12
ENCODINGS = tuple(sorted(set(BAG_ENCODINGS) | {"nv12"}))

__all__ = ["INSTALL_HINT", "QOS_KINDS", "ENCODINGS", "RosNode", "camera_info_mismatch", "cloud_points", "error_line",
           "frame_from_image", "import_rclpy", "qos_profile", "stamp_of", "stamp_to_msg"]


# ---------------------------------------------------------------------------------------------- rclpy


def import_rclpy(where: str):
    """rclpy and the message packages, imported now; one line naming what to install when absent."""
    try:
        import rclpy
        import nav_msgs.msg  # noqa: F401
        import sensor_msgs.msg  # noqa: F401
    except (ImportError, OSError) as exc:
        raise UserError(f"{where}: ROS 2 needs rclpy and the ROS 2 message packages, which are not installed here "
                        f"({exc}); install them with {INSTALL_HINT}") from None
    return rclpy


def qos_profile(kind: str, depth: int, latched: bool = False):
    """The rclpy QoSProfile of a ``qos`` name (keep-last ``depth``; volatile, or with ``latched`` and
    reliable transient local: a subscriber that joins later, or whose discovery completes after the
    first messages, gets the last ``depth`` of them)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    rel = {"sensor_data": ReliabilityPolicy.BEST_EFFORT, "reliable": ReliabilityPolicy.RELIABLE}[kind]
    durable = latched and kind == "reliable"
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(depth), reliability=rel,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if durable else DurabilityPolicy.VOLATILE)


class RosNode:
    """One rclpy context, one node in it, one executor thread spinning it (``close()``: all gone,
    without waiting on anything that can hang)."""

    def __init__(self, name: str, namespace: str, domain_id: int | None, where: str):
        rclpy = import_rclpy(where)
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        self.where = where
        self.context = Context()
        try:
            # no signal handlers: the daemon owns SIGINT / SIGTERM
            rclpy.init(context=self.context, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
            self.node = rclpy.create_node(name, namespace=namespace or None, context=self.context,
                                          start_parameter_services=False, enable_rosout=False)
        except Exception as exc:  # rcl errors: a bad name, a domain the DDS layer refuses
            self.context.try_shutdown()
            raise UserError(f"{where}: cannot start a ROS 2 node {name!r} (domain {domain_id}): {exc}") from None
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._closed = False
        self._lock = threading.Lock()
        self.thread = threading.Thread(target=self._spin, name=f"ros2:{name}", daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:  # the context was shut down under it: that is how it stops
            pass

    def publishers(self, topic: str) -> list:
        """The publishers of ``topic`` now: rclpy TopicEndpointInfo (topic_type, qos_profile, node_name)."""
        return list(self.node.get_publishers_info_by_topic(topic))

    def resolve(self, topic: str) -> str:
        """The fully qualified name of ``topic``; UserError (one line) for a name ROS 2 refuses."""
        try:
            return self.node.resolve_topic_name(topic)
        except Exception as exc:  # rcl's RCLError / InvalidTopicNameException
            raise UserError(f"{self.where}: topic {topic!r} is not a valid ROS 2 topic name ({error_line(exc)}); "
                            "use letters, digits, _ and / (e.g. /front/color/image_raw)") from None

    def graph(self) -> dict[str, list[str]]:
        return {n: list(t) for n, t in self.node.get_topic_names_and_types()}

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        # the order matters: the spinning thread must have left the executor before the node and
        # the context go (otherwise the process aborts at exit: "terminate called without an
        # active exception")
        try:
            self.executor.shutdown(timeout_sec=2.0)
        except Exception:
            pass
        self.thread.join(timeout=2.0)
        try:
            self.node.destroy_node()
        except Exception:
            pass
        self.context.try_shutdown()


def error_line(exc: Exception) -> str:
    """rclpy's exception text on one line: its first line, without rcl's source location (an
    invalid name comes with the name and a caret under the bad character on the lines below)."""
    line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return line.split(", at /")[0].rstrip(":").removeprefix("failed to resolve name: ")


# ---------------------------------------------------------------------------------------------- conversions


def stamp_of(stamp) -> float:
    """A ``builtin_interfaces/Time`` in seconds (``sec + nanosec * 1e-9``: every stream the same way)."""
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def stamp_to_msg(t: float, msg_stamp) -> None:
    """Write ``t`` seconds into a ``builtin_interfaces/Time`` (nanoseconds rounded)."""
    ns = int(round(float(t) * 1e9))
    msg_stamp.sec, msg_stamp.nanosec = divmod(ns, 1_000_000_000)


def _nv12(msg) -> tuple[np.ndarray, np.ndarray]:
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if h <= 0 or w <= 0 or h % 2 or w % 2 or step < w or data.size < step * h * 3 // 2:
        raise FrameError(f"nv12 image {w}x{h} step {step}: buffer has {data.size} bytes, needs {step * h * 3 // 2}",
                         "layout")
    y = data[: step * h].reshape(h, step)[:, :w]
    uv = data[step * h: step * h + step * (h // 2)].reshape(h // 2, step)[:, :w].reshape(h // 2, w // 2, 2)
    return np.ascontiguousarray(y), np.ascontiguousarray(uv)


def frame_from_image(msg, camera: str, seq: int, compressed: bool = False) -> CameraFrame:
    """A sensor_msgs Image / CompressedImage as a :class:`CameraFrame`; :class:`FrameError` with a
    reason (``format``: an encoding it does not take, ``layout``: a buffer that does not fit or does
    not decode, ``stamp``: a zero header stamp)."""
    stamp = stamp_of(msg.header.stamp)
    if not stamp > 0:
        raise FrameError(f"camera {camera}: header stamp is zero (the driver does not stamp its frames)", "stamp")
    if compressed:
        try:
            img, fmt = compressed_from_msg(msg)
        except BadMessage as exc:
            raise FrameError(f"camera {camera}: {exc}", "format" if "not jpeg" in str(exc) else "layout") from None
        return CameraFrame(camera, stamp, seq, img, fmt)
    enc = str(msg.encoding).lower()
    if enc == "nv12":
        y, uv = _nv12(msg)
        return CameraFrame(camera, stamp, seq, y, "nv12", uv)
    if enc not in BAG_ENCODINGS:
        raise FrameError(f"camera {camera}: image encoding {msg.encoding!r} is not supported "
                         f"(supported: {', '.join(ENCODINGS)})", "format")
    try:
        img, fmt = image_from_msg(msg)
    except BadMessage as exc:
        raise FrameError(f"camera {camera}: {exc}", "layout") from None
    return CameraFrame(camera, stamp, seq, img, fmt)


def cloud_points(msg) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """A PointCloud2's finite points (+ intensity, per-point time), through the bag source's parser;
    BadMessage for a cloud without float x y z."""
    pts, inten, t = cloud_from_msg(msg)
    ok = np.isfinite(pts).all(axis=1)
    if not ok.all():
        pts = pts[ok]
        inten = inten[ok] if inten is not None else None
        t = t[ok] if t is not None else None
    return pts, inten, t


def camera_info_mismatch(info, model, tol_px: float, tol_dist: float) -> list[str]:
    """What differs between a sensor_msgs/CameraInfo and a rig camera model (empty: they agree).

    The message is first read as a calibration with the checks of the file imports
    (:func:`calib.camera_files.camera_info_model`: the coefficient count must match
    ``distortion_model``, finite numbers, zero skew); one it fails is a mismatch with that reason.
    An empty ``distortion_model`` with no coefficients is an undistorted camera."""
    from calib.camera_files import camera_info_model

    K = np.asarray(info.k, dtype=np.float64).reshape(-1)
    if K.size != 9 or not np.any(K):
        return ["K is all zeros (an uncalibrated driver)"]
    dm = str(info.distortion_model).lower()
    d = np.asarray(info.d, dtype=np.float64).reshape(-1)
    if dm == "" and not np.any(d):
        dm, d = ("equidistant", np.zeros(4)) if model.kind == "fisheye" else ("plumb_bob", np.zeros(5))
    elif dm == "fisheye":
        dm = "equidistant"
    names = {"camera_matrix": "k", "distortion_coefficients": "d", "distortion_model": "distortion_model"}
    try:
        got = camera_info_model(int(info.width), int(info.height), dm, d, K, "CameraInfo",
                                key=lambda n: names.get(n, n))
    except UserError as exc:
        return [str(exc).removeprefix("CameraInfo: ")]
    out = []
    if (got.width, got.height) != (model.width, model.height):
        out.append(f"size {got.width}x{got.height} vs {model.width}x{model.height}")
    for name in ("fx", "fy", "cx", "cy"):
        a, b = getattr(got, name), getattr(model, name)
        if not abs(a - b) <= tol_px:
            out.append(f"{name} {a:.3f} vs {b:.3f}")
    if got.kind != model.kind:
        out.append(f"distortion model {info.distortion_model!r} vs the rig's {model.kind}")
    elif np.any(np.abs(got.dist - model.dist) > tol_dist):
        out.append(f"distortion {np.round(got.dist, 5).tolist()} vs {np.round(model.dist, 5).tolist()}")
    return out
