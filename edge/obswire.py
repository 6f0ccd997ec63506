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

**Transport**: ZeroMQ PUSH (detector, connects) -> PULL (mapper, binds), so observations queue on
the detector (up to ``hwm`` messages) while the mapper restarts and none is dropped silently:
when the queue is full the detector counts the observation as dropped (``obs_dropped``) instead of
stalling the camera pipeline.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np

from edge.comms import PreparedCrop, prepare_crop
from edge.observation import Observation

__all__ = ["OBS_MAGIC", "encode_observation", "decode_message", "end_message", "ObservationSender"]

OBS_MAGIC = b"EARLAP-OBS/1"

_FLOATS = ("stamp", "confidence", "g_col", "g_size", "range_m", "range_spread_m", "sharpness", "brightness",
           "size_range_m")


def _f(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _unf(x) -> float:
    return float("nan") if x is None else float(x)


def encode_observation(obs: Observation) -> list[bytes]:
    """The message of one observation (with its crop, when it has one)."""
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
    return [OBS_MAGIC, json.dumps(h, separators=(",", ":")).encode(), jpeg]


def end_message(**info) -> list[bytes]:
    return [OBS_MAGIC, json.dumps({"end": True, **info}).encode()]


def decode_message(frames: list[bytes]) -> Observation | dict:
    """An :class:`Observation` (its ``crop`` set, no image), or the end message's dict; ValueError
    for anything else."""
    if len(frames) < 2 or frames[0] != OBS_MAGIC:
        raise ValueError("not an EARLAP-OBS/1 message")
    h = json.loads(frames[1])
    if not isinstance(h, dict):
        raise ValueError("header is not a JSON object")
    if h.get("end") is True:
        return h
    if len(frames) != 3:
        raise ValueError(f"an observation has 3 frames, got {len(frames)}")
    try:
        crop = None
        if "crop" in h:
            c = h["crop"]
            crop = PreparedCrop(bytes(frames[2]) if c["has_jpeg"] else None, int(c["width"]), int(c["height"]),
                                tuple(float(v) for v in c["box"]), _unf(c["brightness"]))
        vec = lambda k, n: np.array(h[k], np.float64).reshape(n)  # noqa: E731
        return Observation(
            camera=str(h["camera"]), label=int(h["label"]), range_points=int(h["range_points"]), seq=int(h["seq"]),
            **{k: _unf(h[k]) for k in _FLOATS},
            box=np.array(h["box"], np.float32).reshape(4), ray_camera=vec("ray_camera", 3), ray_base=vec("ray_base", 3),
            ray_world=vec("ray_world", 3), T_world_base=vec("T_world_base", (4, 4)),
            T_base_camera=vec("T_base_camera", (4, 4)), crop=crop)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"bad observation header: {exc}") from None


class ObservationSender:
    """The detector computer's end: a PUSH socket to the mapper (``split.endpoint``).

    :meth:`send` cuts each observation's crop (f4's, :func:`edge.comms.prepare_crop`) and queues the
    message without blocking; when ``hwm`` messages are already queued (the mapper away for long)
    the observation is counted in ``stats["dropped"]`` instead of stalling the pipeline thread.
    :meth:`close` sends the end message and waits up to ``linger_s`` for the queue to drain."""

    def __init__(self, endpoint: str, comms_config, hwm: int = 10000):
        import zmq

        self._zmq = zmq
        self.comms_config = comms_config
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
        """``[(Observation, tag), ...]`` from :meth:`edge.pipeline.Pipeline.observe`."""
        for obs, _ in observed:
            msg = encode_observation(dataclasses.replace(obs, crop=prepare_crop(self.comms_config, obs), image=None))
            try:
                self._sock.send_multipart(msg, flags=self._zmq.NOBLOCK)
                self.stats["sent"] += 1
            except self._zmq.Again:
                self.stats["dropped"] += 1

    def close(self, linger_s: float = 10.0, **end_info) -> None:
        if self._ctx.closed:
            return
        zmq = self._zmq
        try:
            self._sock.send_multipart(end_message(**{"observations": self.stats["sent"], **end_info}),
                                      flags=zmq.NOBLOCK)
        except zmq.Again:
            pass
        self._sock.close(linger=int(linger_s * 1000))
        self._ctx.term()
