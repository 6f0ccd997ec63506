"""Observations between the two computers of a split robot: the detector's and the mapper's.

The paper's robot side runs on two computers: the Jetson runs the drivers, the detector, f1 and
f2; the NUC runs f3 and f4. Here ``edge run --role detector`` does everything up to the
observation (:meth:`edge.pipeline.Pipeline.observe`: f1, f2, the pose, the LiDAR range, g_size)
and sends each one with the crop f4 may attach (:func:`edge.comms.prepare_crop`, cut from the frame
on the detector's computer, where the frame is); ``--role mapper`` decodes them and runs f3, f4,
the outbox and the forwarder (:meth:`~edge.pipeline.Pipeline.reconcile`). The same observations
in the same order give the mapper the same reports as one process.

**Wire format v1** (multipart): ``[b"EARLAP-OBS/1", header JSON, jpeg]`` for an observation (the
jpeg frame is empty when the crop could not be cut), ``[b"EARLAP-OBS/1", b'{"end": true, ...}']``
when the detector stops (the mapper then commits everything it holds and stops too). The header
holds every numeric field of :class:`~edge.observation.Observation` (floats as JSON numbers, which
Python writes with the digits that read back to the same double; NaN as null; matrices as
row-major lists) and the crop's size, box and brightness. A message that does not decode is
counted by the mapper, never fatal.

Each observation's header also has ``n``, the sender's count of the observations it has sent
(1, 2, ...): the mapper counts a gap in it, and a shortfall against the end message's
``observations``, as observations ``lost`` on the way (:class:`edge.mapper.Mapper`).

**Carriers** (``split.transport``), both with these payloads and the same counters:

* ``zmq`` (here): ZeroMQ PUSH (detector, connects) -> PULL (mapper, binds), so observations
  queue on the detector (up to ``hwm`` messages) while the mapper restarts and none is dropped
  silently: when the queue is full the detector counts the observation as dropped
  (``observations_dropped``) instead of stalling the camera pipeline.
* ``ros2`` (:mod:`edge.obsros2`): one ``sensor_msgs/CompressedImage`` per message on
  ``split.topic``, reliable, transient local, keep last ``split.depth``.

:func:`make_sender` and :func:`make_receiver` pick the carrier from the config's ``split`` section.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np

from edge.comms import PreparedCrop, prepare_crop
from edge.observation import Observation

__all__ = ["OBS_MAGIC", "encode_observation", "decode_message", "decode_numbered", "end_message", "ObservationSender",
           "ZmqObservationReceiver", "make_receiver", "make_sender"]

OBS_MAGIC = b"EARLAP-OBS/1"

_FLOATS = ("stamp", "confidence", "g_col", "g_size", "range_m", "range_spread_m", "sharpness", "brightness",
           "size_range_m")


def _f(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _unf(x) -> float:
    return float("nan") if x is None else float(x)


def encode_observation(obs: Observation, n: int | None = None) -> list[bytes]:
    """The message of one observation (with its crop, when it has one); ``n``: the sender's count."""
    h = {"camera": obs.camera, "label": int(obs.label), "range_points": int(obs.range_points), "seq": int(obs.seq),
         **{k: _f(getattr(obs, k)) for k in _FLOATS},
         "box": [float(v) for v in np.asarray(obs.box, np.float32)],
         "ray_camera": [float(v) for v in obs.ray_camera], "ray_base": [float(v) for v in obs.ray_base],
         "ray_world": [float(v) for v in obs.ray_world],
         "T_world_base": [float(v) for v in np.asarray(obs.T_world_base).ravel()],
         "T_base_camera": [float(v) for v in np.asarray(obs.T_base_camera).ravel()]}
    c = obs.crop
    jpeg = b""
    if c is not None:
        h["crop"] = {"width": c.width, "height": c.height, "box": list(c.box), "brightness": _f(c.brightness),
                     "has_jpeg": c.jpeg is not None}
        jpeg = c.jpeg or b""
    if n is not None:
        h["n"] = int(n)
    return [OBS_MAGIC, json.dumps(h, separators=(",", ":")).encode(), jpeg]


def end_message(**info) -> list[bytes]:
    return [OBS_MAGIC, json.dumps({"end": True, **info}).encode()]


def decode_message(frames: list[bytes]) -> Observation | dict:
    """An :class:`Observation` (its ``crop`` set, no image), or the end message's dict; ValueError
    for anything else."""
    return decode_numbered(frames)[0]


def decode_numbered(frames: list[bytes]) -> tuple[Observation | dict, int | None]:
    """:func:`decode_message` and the observation's ``n`` (None for the end message, or a sender
    that does not number)."""
    if len(frames) < 2 or frames[0] != OBS_MAGIC:
        raise ValueError("not an EARLAP-OBS/1 message")
    try:
        h = json.loads(frames[1])
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError
        raise ValueError(f"header is not JSON: {exc}") from None
    if not isinstance(h, dict):
        raise ValueError("header is not a JSON object")
    if h.get("end") is True:
        return h, None
    if len(frames) != 3:
        raise ValueError(f"an observation has 3 frames, got {len(frames)}")
    try:
        n = None if h.get("n") is None else int(h["n"])
        crop = None
        if "crop" in h:
            c = h["crop"]
            crop = PreparedCrop(bytes(frames[2]) if c["has_jpeg"] else None, int(c["width"]), int(c["height"]),
                                tuple(float(v) for v in c["box"]), _unf(c["brightness"]))
        vec = lambda k, shape: np.array(h[k], np.float64).reshape(shape)  # noqa: E731
        return Observation(
            camera=str(h["camera"]), label=int(h["label"]), range_points=int(h["range_points"]), seq=int(h["seq"]),
            **{k: _unf(h[k]) for k in _FLOATS},
            box=np.array(h["box"], np.float32).reshape(4), ray_camera=vec("ray_camera", 3), ray_base=vec("ray_base", 3),
            ray_world=vec("ray_world", 3), T_world_base=vec("T_world_base", (4, 4)),
            T_base_camera=vec("T_base_camera", (4, 4)), crop=crop), n
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"bad observation header: {exc}") from None


class ObservationSender:
    """The detector computer's end over ZeroMQ: a PUSH socket to the mapper (``split.endpoint``).

    :meth:`send` cuts each observation's crop (f4's, :func:`edge.comms.prepare_crop`) and queues the
    message without blocking; when ``hwm`` messages are already queued (the mapper away for long)
    the observation is counted in ``stats["dropped"]`` instead of stalling the pipeline thread.
    :meth:`close` sends the end message and waits up to ``linger_s`` (default ``end_timeout_s``)
    for the queue to drain."""

    transport = "zmq"

    def __init__(self, endpoint: str, comms_config, hwm: int = 10000, end_timeout_s: float = 10.0):
        import zmq

        self._zmq = zmq
        self.endpoint = endpoint
        self.comms_config = comms_config
        self.end_timeout_s = float(end_timeout_s)
        self.stats = {"sent": 0, "dropped": 0}
        self._ctx = zmq.Context()
        self._sock = self._ctx.socket(zmq.PUSH)
        self._sock.setsockopt(zmq.SNDHWM, int(hwm))
        try:
            self._sock.connect(endpoint)
        except zmq.ZMQError as exc:
            self._sock.close(linger=0)
            self._ctx.term()
            from earlap.errors import UserError

            raise UserError(f"split.endpoint {endpoint!r}: {exc}; give e.g. tcp://MAPPER_HOST:5600") from None

    def send(self, observed) -> None:
        """``[(Observation, tag), ...]`` from :meth:`edge.pipeline.Pipeline.observe`: each one's
        crop cut (:func:`edge.comms.prepare_crop`), then :meth:`send_prepared`."""
        for obs, _ in observed:
            self.send_prepared(dataclasses.replace(obs, crop=prepare_crop(self.comms_config, obs), image=None))

    def send_prepared(self, obs: Observation) -> None:
        """One observation whose crop is already cut (``crop`` set or None, no image): numbered and queued."""
        msg = encode_observation(obs, n=self.stats["sent"] + 1)
        try:
            self._sock.send_multipart(msg, flags=self._zmq.NOBLOCK)
            self.stats["sent"] += 1
        except self._zmq.Again:
            self.stats["dropped"] += 1

    def summary(self) -> dict:
        """summary.json's ``split`` on the detector."""
        return {"transport": "zmq", "endpoint": self.endpoint, "observations_sent": self.stats["sent"],
                "observations_dropped": self.stats["dropped"]}

    def close(self, linger_s: float | None = None, **end_info) -> None:
        if self._ctx.closed:
            return
        zmq = self._zmq
        linger_s = self.end_timeout_s if linger_s is None else linger_s
        try:
            self._sock.send_multipart(end_message(**{"observations": self.stats["sent"], **end_info}),
                                      flags=zmq.NOBLOCK)
        except zmq.Again:
            pass
        self._sock.close(linger=int(linger_s * 1000))
        self._ctx.term()


class ZmqObservationReceiver:
    """The mapper computer's end over ZeroMQ: a PULL socket bound to ``endpoint``.
    :meth:`receive` returns the messages (frame lists) that arrived within ``timeout_s``."""

    transport = "zmq"

    def __init__(self, endpoint: str, hwm: int = 10000):
        import zmq

        self._zmq = zmq
        self.endpoint = endpoint
        self._ctx = zmq.Context()
        self._sock = self._ctx.socket(zmq.PULL)
        self._sock.setsockopt(zmq.LINGER, 0)
        self._sock.setsockopt(zmq.RCVHWM, int(hwm))
        try:
            self._sock.bind(endpoint)
        except zmq.ZMQError as exc:
            self.close()
            from earlap.errors import UserError

            raise UserError(f"mapper endpoint {endpoint}: {exc}; give a free endpoint such as tcp://0.0.0.0:5600") from None

    def describe(self) -> dict:
        return {"transport": "zmq", "endpoint": self.endpoint}

    def receive(self, timeout_s: float) -> list[list[bytes]]:
        zmq = self._zmq
        out = []
        if self._sock.poll(int(timeout_s * 1000), zmq.POLLIN):
            while True:
                try:
                    out.append(self._sock.recv_multipart(flags=zmq.NOBLOCK))
                except zmq.Again:
                    break
        return out

    def close(self) -> None:
        if not self._ctx.closed:
            self._sock.close(linger=0)
            self._ctx.term()


def make_sender(split, comms_config):
    """The detector's end of ``split.transport`` (a :class:`~edge.config.SplitSection`)."""
    if split.transport == "ros2":
        from edge.obsros2 import RosObservationSender

        return RosObservationSender(split, comms_config)
    return ObservationSender(split.endpoint, comms_config, split.hwm, split.end_timeout_s)


def make_receiver(split):
    """The mapper's end of ``split.transport``."""
    if split.transport == "ros2":
        from edge.obsros2 import RosObservationReceiver

        return RosObservationReceiver(split)
    return ZmqObservationReceiver(split.endpoint, split.hwm)
