"""Measured peak MAC/s of this CPU for fp32 and int8 convolutions, with onnxruntime itself.

A detector's "achieved MAC/s" means little without the machine's ceiling next to it. The ceiling
here is measured, not computed from a data sheet: onnxruntime's CPU provider runs one large 3x3
convolution (the shape that dominates YOLOv5's backbone and neck) built directly as an ONNX graph,

* fp32: ``Conv`` on float32 (MLAS's fp32 GEMM / direct kernels);
* int8: ``QLinearConv`` with uint8 activations and int8 per-channel weights (U8S8: the form the
  ``cpu`` INT8 graphs are fused into; VNNI kernels where the CPU has them),

for each thread count, median of ``runs`` timed runs after a warm-up, and reports GMAC/s =
MACs / median time. Two shapes are timed per precision (a wide 3x3 conv on a mid-size map and a
1x1 conv on a large one) and the faster is the peak. The kernels' weights are random with a fixed
seed; times do not depend on the values.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from bench.stats import summarize

__all__ = ["KERNELS", "Kernel", "conv_graph", "measure_peak", "measure_peaks"]


METHOD = ("Peak = the fastest of two large convolutions built as one-node ONNX graphs and run by onnxruntime's CPU provider "
          "(fp32: Conv; int8: QLinearConv, uint8 activations x int8 per-channel weights, the form the cpu INT8 graphs fuse "
          "into): a 3x3 256->256 conv at 48x80 and a 1x1 256->512 conv at 96x160; GMAC/s = MACs / median time.")


@dataclass(frozen=True)
class Kernel:
    name: str
    cin: int
    cout: int
    k: int
    h: int
    w: int

    @property
    def macs(self) -> int:
        return self.h * self.w * self.cout * self.cin * self.k * self.k


KERNELS = (
    Kernel("conv3x3 256->256 @ 48x80", 256, 256, 3, 48, 80),
    Kernel("conv1x1 256->512 @ 96x160", 256, 512, 1, 96, 160),
)


def conv_graph(kernel: Kernel, precision: str, seed: int = 0, w_max: int = 127) -> bytes:
    """A one-node ONNX graph (serialized) for ``kernel``: fp32 ``Conv`` or U8S8 ``QLinearConv``
    with int8 weights in [-w_max, w_max] (64: the 7-bit weights of the ``u8s8_rr`` form)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(seed)
    kn = kernel
    pad = kn.k // 2
    attrs = dict(kernel_shape=[kn.k, kn.k], pads=[pad] * 4, strides=[1, 1])
    if precision == "fp32":
        w = (rng.standard_normal((kn.cout, kn.cin, kn.k, kn.k)) * (2.0 / (kn.cin * kn.k * kn.k)) ** 0.5).astype(np.float32)
        b = np.zeros(kn.cout, np.float32)
        inits = [numpy_helper.from_array(w, "w"), numpy_helper.from_array(b, "b")]
        node = helper.make_node("Conv", ["x", "w", "b"], ["y"], **attrs)
        x_t, y_t = TensorProto.FLOAT, TensorProto.FLOAT
    elif precision == "int8":
        if not 1 <= w_max <= 127:
            raise ValueError(f"w_max must be within 1..127, got {w_max}")
        w = rng.integers(-w_max, w_max + 1, (kn.cout, kn.cin, kn.k, kn.k), dtype=np.int8)
        inits = [
            numpy_helper.from_array(np.array(1 / 255.0, np.float32), "x_scale"),
            numpy_helper.from_array(np.array(0, np.uint8), "x_zp"),
            numpy_helper.from_array(w, "w"),
            numpy_helper.from_array(np.full(kn.cout, 1e-3, np.float32), "w_scale"),
            numpy_helper.from_array(np.zeros(kn.cout, np.int8), "w_zp"),
            numpy_helper.from_array(np.array(0.05, np.float32), "y_scale"),
            numpy_helper.from_array(np.array(128, np.uint8), "y_zp"),
            numpy_helper.from_array(np.zeros(kn.cout, np.int32), "b"),
        ]
        node = helper.make_node("QLinearConv", ["x", "x_scale", "x_zp", "w", "w_scale", "w_zp", "y_scale", "y_zp", "b"],
                                ["y"], **attrs)
        x_t, y_t = TensorProto.UINT8, TensorProto.UINT8
    else:
        raise ValueError(f"precision must be fp32 or int8, got {precision!r}")
    graph = helper.make_graph(
        [node], f"peak_{precision}",
        [helper.make_tensor_value_info("x", x_t, [1, kn.cin, kn.h, kn.w])],
        [helper.make_tensor_value_info("y", y_t, [1, kn.cout, kn.h, kn.w])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="earlap-edge bench")
    onnx.checker.check_model(model)
    return model.SerializeToString()


def _session(data: bytes, threads: int):
    from export.onnx_export import ort_session  # the robot's session options (edge.backends.ort)

    return ort_session(data, threads=threads)


def measure_peak(kernel: Kernel, precision: str, threads: int, runs: int = 7, seed: int = 0) -> dict:
    """Time one kernel: ``{"kernel", "precision", "threads", "gmacs", "ms": summary, "gmac_s"}``."""
    sess = _session(conv_graph(kernel, precision, seed), threads)
    rng = np.random.default_rng(seed)
    shape = (1, kernel.cin, kernel.h, kernel.w)
    x = rng.integers(0, 256, shape, dtype=np.uint8) if precision == "int8" else rng.random(shape, dtype=np.float32)
    sess.run(None, {"x": x})
    ts = []
    for _ in range(max(1, runs)):
        t0 = time.perf_counter()
        sess.run(None, {"x": x})
        ts.append(1e3 * (time.perf_counter() - t0))
    s = summarize(ts)
    return {"kernel": kernel.name, "precision": precision, "threads": int(threads), "gmacs": kernel.macs / 1e9,
            "ms": s, "gmac_s": kernel.macs / 1e9 / (s["p50"] / 1e3)}


def measure_peaks(threads_list, runs: int = 7, kernels=KERNELS, seed: int = 0, log=None) -> dict:
    """Peaks for each thread count: ``{"fp32": {threads: GMAC/s}, "int8": {...}, "kernels": [...]}``.

    The peak of a precision and thread count is the fastest of ``kernels``.
    """
    out: dict = {"fp32": {}, "int8": {}, "kernels": [], "method": METHOD}
    for t in threads_list:
        for prec in ("fp32", "int8"):
            best = 0.0
            for kn in kernels:
                r = measure_peak(kn, prec, t, runs=runs, seed=seed)
                out["kernels"].append(r)
                best = max(best, r["gmac_s"])
            out[prec][int(t)] = best
            if log:
                log(f"peak {prec} with {t} thread(s): {best:.0f} GMAC/s")
    return out
