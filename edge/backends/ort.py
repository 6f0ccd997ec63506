"""onnxruntime backend: one session, CPU / CUDA / TensorRT execution providers.

``OrtSessionLoader`` holds the configuration (graph file, providers, threads, spinning, TensorRT
options) and builds an ``onnxruntime.InferenceSession``; ``OrtRunner`` runs it. Providers are
named by alias (``cpu``, ``cuda``, ``tensorrt``) or by onnxruntime's full name, optionally as
``(name, {option: value})`` pairs. A provider that this onnxruntime build does not have is an
error unless ``allow_fallback`` is set, in which case it is dropped with a logged warning and the
session runs on what remains (the CPU provider is always last).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from earlap.errors import UserError
from edge.backends.base import Loader, Runner, TensorSpec

log = logging.getLogger(__name__)

CPU = "CPUExecutionProvider"
CUDA = "CUDAExecutionProvider"
TENSORRT = "TensorrtExecutionProvider"

PROVIDER_ALIASES = {"cpu": CPU, "cuda": CUDA, "tensorrt": TENSORRT, "trt": TENSORRT}

# onnxruntime type strings -> numpy dtypes (the ones a detection graph can have at its edges)
_ORT_DTYPES = {
    "tensor(float)": np.float32,
    "tensor(float16)": np.float16,
    "tensor(double)": np.float64,
    "tensor(uint8)": np.uint8,
    "tensor(int8)": np.int8,
    "tensor(int32)": np.int32,
    "tensor(int64)": np.int64,
}

ProviderSpec = str | tuple[str, dict[str, Any]]


@dataclass(frozen=True)
class TensorRTOptions:
    """Options of onnxruntime's TensorRT execution provider.

    ``int8`` must be on for a QDQ (explicitly quantized) graph: TensorRT needs the INT8 builder flag
    to honour Q/DQ nodes. ``cache_dir`` enables the engine and timing caches there (the first
    session builds the engine, which takes minutes on a Jetson; later sessions load it).
    """

    fp16: bool = True
    int8: bool = False
    cache_dir: str | None = None
    workspace_gb: float | None = None
    device_id: int = 0

    def provider_options(self) -> dict[str, str]:
        opts = {
            "device_id": str(int(self.device_id)),
            "trt_fp16_enable": _flag(self.fp16),
            "trt_int8_enable": _flag(self.int8),
        }
        if self.cache_dir:
            path = str(Path(self.cache_dir).expanduser())
            opts.update(
                trt_engine_cache_enable="True",
                trt_engine_cache_path=path,
                trt_timing_cache_enable="True",
                trt_timing_cache_path=path,
            )
        if self.workspace_gb:
            opts["trt_max_workspace_size"] = str(int(self.workspace_gb * (1 << 30)))
        return opts


def _flag(v: bool) -> str:
    return "True" if v else "False"


def canonical_provider(name: str) -> str:
    """``cpu``/``cuda``/``tensorrt`` (any case) or a full onnxruntime provider name -> the full name."""
    import onnxruntime as ort

    full = PROVIDER_ALIASES.get(name.lower(), name)
    if full not in ort.get_all_providers():
        known = ", ".join(sorted(PROVIDER_ALIASES))
        raise UserError(
            f"unknown execution provider {name!r}; use one of {known} or a full onnxruntime provider name "
            "(onnxruntime.get_all_providers())"
        )
    return full


def resolve_providers(
    requested: Sequence[ProviderSpec],
    available: Sequence[str],
    *,
    allow_fallback: bool = False,
    tensorrt: TensorRTOptions | None = None,
    device_id: int = 0,
) -> list[tuple[str, dict[str, str]]]:
    """The ``(provider, options)`` list to open a session with.

    A requested provider missing from ``available`` raises :class:`UserError`, or with
    ``allow_fallback`` is dropped with a warning. The CPU provider is appended if absent.
    """
    out: list[tuple[str, dict[str, str]]] = []
    if not requested:
        raise UserError("no execution providers requested; give e.g. providers=['cpu']")
    for spec in requested:
        name, opts = (spec, {}) if isinstance(spec, str) else (spec[0], dict(spec[1]))
        full = canonical_provider(name)
        if full not in available:
            msg = (
                f"execution provider {full} is not available in this onnxruntime build "
                f"(available: {', '.join(available)})"
            )
            if not allow_fallback:
                raise UserError(
                    msg + "; install the onnxruntime package that has it (onnxruntime-gpu, JetPack's wheel) "
                    "or allow the fallback (allow_fallback=True, --allow-fallback)"
                )
            log.warning("%s; falling back to the next provider", msg)
            continue
        if full == TENSORRT:
            base = (tensorrt or TensorRTOptions(device_id=device_id)).provider_options()
            base.update({k: str(v) for k, v in opts.items()})
            opts = base
        elif full == CUDA:
            opts = {"device_id": str(int(device_id)), **{k: str(v) for k, v in opts.items()}}
        else:
            opts = {k: str(v) for k, v in opts.items()}
        if all(full != n for n, _ in out):
            out.append((full, opts))
    if all(n != CPU for n, _ in out):
        out.append((CPU, {}))
    return out


def session_options(threads: int | None = None, spinning: bool = False, optimization: str = "all", log_severity: int = 3):
    """``onnxruntime.SessionOptions`` for a detector: graph optimizations, sequential execution,
    ``threads`` intra-op threads (None: onnxruntime's default, one per physical core), intra-op
    spinning off unless asked (a spinning pool burns a core while the daemon waits for frames)."""
    import onnxruntime as ort

    levels = {
        "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
        "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
        "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
        "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
    }
    if optimization not in levels:
        raise UserError(f"unknown graph optimization level {optimization!r}; use one of {', '.join(levels)}")
    if threads is not None and (not isinstance(threads, (int, np.integer)) or threads < 0):
        raise UserError(f"threads must be a non-negative integer (0: onnxruntime's default), got {threads!r}")
    so = ort.SessionOptions()
    so.graph_optimization_level = levels[optimization]
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.intra_op_num_threads = int(threads or 0)
    so.inter_op_num_threads = 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "1" if spinning else "0")
    so.log_severity_level = int(log_severity)
    return so


class OrtRunner(Runner):
    """Runs one onnxruntime session with one input and one output."""

    def __init__(self, session, path: str | os.PathLike = ""):
        import onnxruntime as ort

        self._sess = session
        self._path = str(path)
        self._inputs = [_spec(a) for a in session.get_inputs()]
        self._outputs = [_spec(a) for a in session.get_outputs()]
        self._in = self._inputs[0].name
        self._out = [self._outputs[0].name]
        self.name = f"onnxruntime {ort.__version__} [{', '.join(session.get_providers())}]"

    @property
    def inputs(self) -> list[TensorSpec]:
        return list(self._inputs)

    @property
    def outputs(self) -> list[TensorSpec]:
        return list(self._outputs)

    @property
    def providers(self) -> list[str]:
        return list(self._sess.get_providers()) if self._sess is not None else []

    @property
    def session(self):
        """The underlying ``onnxruntime.InferenceSession`` (for profiling and experiments)."""
        return self._sess

    def run(self, x: np.ndarray) -> np.ndarray:
        if self._sess is None:
            raise RuntimeError("runner is closed")
        return self._sess.run(self._out, {self._in: x})[0]

    def close(self) -> None:
        self._sess = None


def _spec(arg) -> TensorSpec:
    shape = tuple(d if isinstance(d, int) else (d or None) for d in (arg.shape or ()))
    return TensorSpec(arg.name, shape, np.dtype(_ORT_DTYPES.get(arg.type, np.void)))


class OrtSessionLoader(Loader):
    """Builds an :class:`OrtRunner` for ``path``.

    ``providers``: aliases or full names, optionally ``(name, options)``; default ``["cpu"]``.
    ``allow_fallback``: a missing provider (or one that fails to initialise) becomes a logged
    warning and the session runs on the remaining ones; without it, a one-line :class:`UserError`.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        providers: Sequence[ProviderSpec] | None = None,
        *,
        threads: int | None = None,
        spinning: bool = False,
        optimization: str = "all",
        allow_fallback: bool = False,
        tensorrt: TensorRTOptions | None = None,
        device_id: int = 0,
        log_severity: int = 3,
    ):
        self.path = Path(path)
        self.requested = list(providers or ["cpu"])
        self.threads = threads
        self.spinning = spinning
        self.optimization = optimization
        self.allow_fallback = allow_fallback
        self.tensorrt = tensorrt
        self.device_id = device_id
        self.log_severity = log_severity

    def __call__(self) -> OrtRunner:
        import onnxruntime as ort

        so = session_options(self.threads, self.spinning, self.optimization, self.log_severity)
        resolved = resolve_providers(
            self.requested,
            ort.get_available_providers(),
            allow_fallback=self.allow_fallback,
            tensorrt=self.tensorrt,
            device_id=self.device_id,
        )
        try:
            sess = self._open(so, resolved)
        except UserError:
            raise
        except Exception as exc:  # onnxruntime raises its own pybind exception types
            accel = [n for n, _ in resolved if n != CPU]
            if accel and self.allow_fallback:
                log.warning("onnxruntime could not open %s with %s (%s); falling back to %s", self.path, accel[0], _first_line(exc), CPU)
                resolved = [(CPU, {})]
                sess = self._open(so, resolved)
            else:
                raise UserError(f"{self.path}: onnxruntime cannot open this graph ({_first_line(exc)}); rebuild the bundle with edge-export build") from None
        wanted = resolved[0][0]
        got = sess.get_providers()
        if wanted not in got:
            msg = f"onnxruntime did not enable {wanted} for {self.path} (it runs on {', '.join(got)})"
            if not self.allow_fallback:
                raise UserError(msg + "; check the CUDA/TensorRT libraries, or allow the fallback (allow_fallback=True)")
            log.warning("%s; continuing on the fallback", msg)
        return OrtRunner(sess, self.path)

    def _open(self, so, resolved):
        import onnxruntime as ort

        try:
            return ort.InferenceSession(
                str(self.path),
                sess_options=so,
                providers=[n for n, _ in resolved],
                provider_options=[o for _, o in resolved],
            )
        except Exception as exc:
            if resolved == [(CPU, {})]:
                raise UserError(
                    f"{self.path}: onnxruntime cannot open this graph ({_first_line(exc)}); rebuild the bundle with edge-export build"
                ) from None
            raise


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return (text[0] if text else type(exc).__name__)[:300]
