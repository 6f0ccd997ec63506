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


def loader_for(bundle, entry, backend: str = "ort", *, providers, threads=None, spinning: bool = False,
               optimization: str = "all", allow_fallback: bool = True, device_id: int = 0, engine=None,
               trt_fp16: bool = True, trt_int8: bool | None = None, trt_cache_dir=None, trt_workspace_gb=None) -> Loader:
    """The loader of one graph of a bundle (Polygraphy's shape: configuration now, ``loader()`` opens
    it and returns the runner). ``ort``: the graph's file with onnxruntime and ``providers`` (the
    TensorRT provider gets INT8 when the graph is INT8, unless ``trt_int8`` says otherwise);
    ``tensorrt``: a serialized engine, by default ``tensorrt/<graph file stem>.engine`` in the bundle."""
    import os

    if backend == "ort":
        trt = TensorRTOptions(fp16=trt_fp16, int8=(entry.precision == "int8") if trt_int8 is None else bool(trt_int8),
                              cache_dir=None if trt_cache_dir is None else str(trt_cache_dir),
                              workspace_gb=trt_workspace_gb, device_id=device_id)
        return OrtSessionLoader(bundle.path(entry), providers, threads=threads, spinning=spinning, optimization=optimization,
                                allow_fallback=allow_fallback, tensorrt=trt, device_id=device_id)
    if backend == "tensorrt":
        eng = engine if engine is not None else \
            bundle.root / "tensorrt" / (os.path.splitext(os.path.basename(entry.file))[0] + ".engine")
        return TensorRTLoader(eng, device_id=device_id)
    from earlap.errors import UserError

    raise UserError(f"unknown detector backend {backend!r}; use 'ort' (onnxruntime) or 'tensorrt' (native engine)")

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
    "loader_for",
    "resolve_providers",
]
