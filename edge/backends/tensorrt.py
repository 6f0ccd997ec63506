"""Native TensorRT backend: runs a serialized engine (built on the Jetson by the bundle's build script).

``tensorrt`` and ``cuda-python`` (``cuda.cudart``) are imported only when a loader is called, so
this module imports cleanly where they are absent (here: x86, no GPU) and a use of it fails with
one line that says what to install or what to use instead. Written against TensorRT's named-tensor
API (``num_io_tensors``, ``set_tensor_address``, ``execute_async_v3``), which exists from TensorRT
8.5 (JetPack 5, AGX Xavier) on through 10.x (JetPack 6, Orin).

Not exercised on hardware in this repository's tests (no GPU); the tests cover the clean import
and the error path.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from earlap.errors import UserError
from edge.backends.base import Loader, Runner, TensorSpec


def _import_tensorrt():
    try:
        import tensorrt as trt  # noqa: PLC0415  (lazy on purpose)
    except ImportError as exc:
        raise UserError(
            f"the native TensorRT backend needs the 'tensorrt' Python package, which cannot be imported here ({exc}); "
            "on a Jetson it comes with JetPack, elsewhere use the onnxruntime backend (backend='ort', "
            "providers=['tensorrt'] or ['cpu'])"
        ) from None
    try:
        from cuda import cudart  # noqa: PLC0415
    except ImportError as exc:
        raise UserError(
            f"the native TensorRT backend needs cuda-python ('from cuda import cudart' failed: {exc}); "
            "pip install cuda-python matching the CUDA of your JetPack"
        ) from None
    return trt, cudart


def _check(cudart, result):
    err, *rest = result if isinstance(result, tuple) else (result,)
    if int(err) != 0:
        raise RuntimeError(f"CUDA call failed: {cudart.cudaGetErrorString(err)[1].decode(errors='replace')}")
    return rest[0] if len(rest) == 1 else rest


class TensorRTLoader(Loader):
    """Deserializes ``engine_path`` (a TensorRT ``.engine``/``.plan``) into a :class:`TensorRTRunner`."""

    def __init__(self, engine_path: str | os.PathLike, device_id: int = 0):
        self.path = Path(engine_path)
        self.device_id = int(device_id)

    def __call__(self) -> "TensorRTRunner":
        trt, cudart = _import_tensorrt()
        if not self.path.is_file():
            raise UserError(f"TensorRT engine {self.path} does not exist; build it on the target with the bundle's tensorrt/build_engine.sh")
        _check(cudart, cudart.cudaSetDevice(self.device_id))
        logger = trt.Logger(trt.Logger.WARNING)
        runtime = trt.Runtime(logger)
        engine = runtime.deserialize_cuda_engine(self.path.read_bytes())
        if engine is None:
            raise UserError(
                f"{self.path}: TensorRT could not deserialize this engine (built with another TensorRT version or GPU?); "
                "rebuild it on this machine with the bundle's tensorrt/build_engine.sh"
            )
        return TensorRTRunner(trt, cudart, engine, self.path)


class TensorRTRunner(Runner):
    """One engine, one execution context, one CUDA stream, device buffers allocated once."""

    def __init__(self, trt, cudart, engine, path: Path):
        self._trt, self._cudart, self._engine = trt, cudart, engine
        self._ctx = engine.create_execution_context()
        self._stream = _check(cudart, cudart.cudaStreamCreate())
        self._specs_in: list[TensorSpec] = []
        self._specs_out: list[TensorSpec] = []
        self._dev: dict[str, int] = {}
        self._host_out: dict[str, np.ndarray] = {}
        for i in range(engine.num_io_tensors):
            name = engine.get_tensor_name(i)
            shape = tuple(int(d) for d in engine.get_tensor_shape(name))
            if any(d < 0 for d in shape):
                raise UserError(f"{path}: tensor {name} has a dynamic shape {shape}; build the engine from the bundle's static graph")
            dtype = np.dtype(trt.nptype(engine.get_tensor_dtype(name)))
            spec = TensorSpec(name, shape, dtype)
            nbytes = int(np.prod(shape)) * dtype.itemsize
            ptr = _check(cudart, cudart.cudaMalloc(nbytes))
            self._dev[name] = int(ptr)
            self._ctx.set_tensor_address(name, int(ptr))
            if engine.get_tensor_mode(name) == trt.TensorIOMode.INPUT:
                self._specs_in.append(spec)
            else:
                self._specs_out.append(spec)
                self._host_out[name] = np.empty(shape, dtype)
        if len(self._specs_in) != 1 or not self._specs_out:
            raise UserError(f"{path}: expected one input and at least one output, engine has {len(self._specs_in)} inputs")
        self.name = f"tensorrt {trt.__version__} [{path.name}]"

    @property
    def inputs(self) -> list[TensorSpec]:
        return list(self._specs_in)

    @property
    def outputs(self) -> list[TensorSpec]:
        return list(self._specs_out)

    @property
    def providers(self) -> list[str]:
        return ["TensorRT"]

    def run(self, x: np.ndarray) -> np.ndarray:
        cudart = self._cudart
        spec = self._specs_in[0]
        x = np.ascontiguousarray(x, dtype=spec.dtype)
        if x.shape != spec.shape:
            raise ValueError(f"input {spec.name} must be {spec.shape}, got {x.shape}")
        kind_h2d = cudart.cudaMemcpyKind.cudaMemcpyHostToDevice
        kind_d2h = cudart.cudaMemcpyKind.cudaMemcpyDeviceToHost
        _check(cudart, cudart.cudaMemcpyAsync(self._dev[spec.name], x.ctypes.data, x.nbytes, kind_h2d, self._stream))
        if not self._ctx.execute_async_v3(int(self._stream)):
            raise RuntimeError("TensorRT execute_async_v3 failed")
        out = self._specs_out[0]
        host = self._host_out[out.name]
        _check(cudart, cudart.cudaMemcpyAsync(host.ctypes.data, self._dev[out.name], host.nbytes, kind_d2h, self._stream))
        _check(cudart, cudart.cudaStreamSynchronize(self._stream))
        return host.copy()

    def close(self) -> None:
        if self._engine is None:
            return
        for ptr in self._dev.values():
            self._cudart.cudaFree(ptr)
        self._cudart.cudaStreamDestroy(self._stream)
        self._dev.clear()
        self._ctx = None
        self._engine = None
