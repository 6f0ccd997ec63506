"""Detector backends, each a loader plus a runner behind one small interface (see ``base``).

| backend      | loader                 | runs                                                      |
|--------------|------------------------|-----------------------------------------------------------|
| ``ort``      | ``OrtSessionLoader``   | an ONNX graph with onnxruntime: CPU, CUDA, TensorRT EPs   |
| ``tensorrt`` | ``TensorRTLoader``     | a serialized TensorRT engine (needs ``tensorrt``, lazily) |
"""

from __future__ import annotations

from edge.backends.base import Loader, Runner, TensorSpec
from edge.backends.ort import OrtRunner, OrtSessionLoader, TensorRTOptions, resolve_providers
from edge.backends.tensorrt import TensorRTLoader, TensorRTRunner

BACKENDS = ("ort", "tensorrt")

__all__ = [
    "BACKENDS",
    "Loader",
    "OrtRunner",
    "OrtSessionLoader",
    "Runner",
    "TensorRTLoader",
    "TensorRTOptions",
    "TensorRTRunner",
    "TensorSpec",
    "resolve_providers",
]
