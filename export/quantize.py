"""INT8 post-training quantization with onnxruntime (MinMax calibration by default), for two targets.

Both graphs come from the same FP32 "core" graph (float NCHW input) and the same calibration
ranges (collected once over every calibration image, kept in a JSON cache; MinMax, the paper's, or
one of onnxruntime's histogram calibrators: :data:`CALIBRATORS`, :func:`calibration_cache`):

``tensorrt`` -- what TensorRT's explicit-quantization path accepts, TensorRT 8.5 included:
    QDQ; int8 activations *and* weights, symmetric (every zero point 0); weights per output
    channel (axis 0), activations per tensor; weights stay float initializers behind their own
    Q/DQ pair (``AddQDQPairToWeight``), biases stay float (``QuantizeBias=False``: no int32 DQ),
    one DQ per Q (``DedicatedQDQPair``), ReLU kept explicit (``QDQKeepRemovableActivations``);
    only standard ai.onnx ops. :mod:`export.lint` checks every one of these rules.

``cpu`` -- QDQ for onnxruntime's CPU provider (it fuses DQ -> Conv -> Q into QLinearConv), in one
    of the forms of :data:`edge.isa.INT8_FORMS` (uint8 asymmetric activations throughout):

    * ``u8s8``: int8 symmetric weights; the fastest form on CPUs with VNNI (int32 accumulation),
      but on x86 without VNNI onnxruntime runs it on VPMADDUBSW, whose int16 pair sums can
      saturate (edge.isa);
    * ``u8s8_rr``: the same with 7-bit weights (``reduce_range``: |w| <= 64), exact on every CPU;
    * ``u8u8``: uint8 asymmetric weights, exact on every CPU (onnxruntime widens to int16 first);
    * ``s8s8``: int8 activations too (onnxruntime converts it to U8S8 on x86).

    Measured on an AVX2 CPU without VNNI (docs/export.md): u8s8_rr is the fastest exact form there.

In both the Detect decode (sigmoid, grid, anchors: box coordinates in pixels) stays float. The
first convolution and the Detect output convolutions can be kept in higher precision
(:class:`Precision`); what was kept is recorded in the bundle.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from earlap.errors import UserError

log = logging.getLogger(__name__)

TARGETS = ("cpu", "tensorrt")
# Operators quantized. Conv (+ its ReLU), the residual Add, Concat, MaxPool (SPPF) and Resize
# (the upsample): with these the whole ReLU backbone and neck run in int8. SiLU graphs also get
# Sigmoid and Mul.
OP_TYPES = ["Conv", "Relu", "Add", "Concat", "MaxPool", "Resize"]
OP_TYPES_SILU = OP_TYPES + ["Sigmoid", "Mul"]


@dataclass
class Precision:
    """Which layers stay in higher precision.

    ``first_conv``: "int8" or "fp32" (the image-reading convolution, layer 0).
    ``detect``: "int8" (inputs, weights and outputs quantized), "int8-float-out" (int8 inputs and
    weights, float outputs: no Q/DQ on the raw logits) or "fp32" (not quantized at all).
    """

    first_conv: str = "int8"
    detect: str = "int8-float-out"
    #: more Conv nodes kept in float, by ONNX node name (``/model.3/conv/Conv``; ``--fp32-layers``):
    #: each is left out of quantization and reads the float tensor of its input, as the two above
    fp32_layers: tuple[str, ...] = ()

    def __post_init__(self):
        if self.first_conv not in ("int8", "fp32"):
            raise ValueError(f"first_conv must be int8 or fp32, got {self.first_conv!r}")
        if self.detect not in ("int8", "int8-float-out", "fp32"):
            raise ValueError(f"detect must be int8, int8-float-out or fp32, got {self.detect!r}")
        if isinstance(self.fp32_layers, str):
            raise ValueError("fp32_layers is a sequence of Conv node names, not one string")
        self.fp32_layers = tuple(dict.fromkeys(self.fp32_layers))

    def tag(self) -> str:
        """A short file-name tag of this precision (``int8-int8-float-out``, plus ``-f<N>-<hash>`` with fp32 layers)."""
        t = f"{self.first_conv}-{self.detect}"
        if self.fp32_layers:
            import hashlib

            t += f"-f{len(self.fp32_layers)}-" + hashlib.sha1("\n".join(sorted(self.fp32_layers)).encode()).hexdigest()[:8]
        return t


def _drop_unused_initializers(g) -> None:
    """Remove the initializers no node of ``g`` reads any more."""
    used = {i for n in g.node for i in n.input}
    inits = [t for t in g.initializer if t.name in used]
    del g.initializer[:]
    g.initializer.extend(inits)


def target_settings(target: str, per_channel_cpu: bool = True, form: str = "u8s8") -> dict:
    """quantize_static keyword arguments for a target (and, for ``cpu``, an INT8 form)."""
    from onnxruntime.quantization import QuantFormat, QuantType

    if target == "tensorrt":
        return dict(
            quant_format=QuantFormat.QDQ, activation_type=QuantType.QInt8, weight_type=QuantType.QInt8,
            per_channel=True, reduce_range=False,
            extra_options={
                "ActivationSymmetric": True, "WeightSymmetric": True, "AddQDQPairToWeight": True,
                "QuantizeBias": False, "DedicatedQDQPair": True, "QDQKeepRemovableActivations": True,
                "QDQOpTypePerChannelSupportToAxis": {"Conv": 0},
            },
        )
    if target == "cpu":
        if form not in CPU_FORMS:
            raise ValueError(f"unknown cpu INT8 form {form!r}; known: {', '.join(CPU_FORMS)}")
        act, wt, sym = CPU_FORMS[form]
        return dict(
            quant_format=QuantFormat.QDQ, activation_type=getattr(QuantType, act), weight_type=getattr(QuantType, wt),
            per_channel=per_channel_cpu, reduce_range=form == "u8s8_rr",
            extra_options={"ActivationSymmetric": False, "WeightSymmetric": sym},
        )
    raise ValueError(f"unknown target {target!r}; known: {', '.join(TARGETS)}")


#: cpu form -> (activation QuantType, weight QuantType, symmetric weights)
CPU_FORMS = {
    "u8s8": ("QUInt8", "QInt8", True),
    "u8s8_rr": ("QUInt8", "QInt8", True),
    "u8u8": ("QUInt8", "QUInt8", False),
    "s8s8": ("QInt8", "QInt8", True),
}
FORM_TEXT = {"u8s8": "U8S8", "u8s8_rr": "U8S8 7-bit weights (reduce_range)", "u8u8": "U8U8", "s8s8": "S8S8"}


def describe(target: str, precision: Precision, n_calib: int, per_channel_cpu: bool = True, form: str = "u8s8",
             calibrator: str = "minmax", fp32_convs=None) -> dict:
    """The ``quantization`` record of a bundle graph entry (``calibration``: :func:`calibrator_label`).
    With ``--fp32-layers`` it has ``fp32_layers`` (that list); ``fp32_convs`` (:func:`float_convs`:
    every Conv node kept in float, the first conv's and Detect's included) is recorded when not
    empty: the list TensorRT's ``--layerPrecisions`` gets."""
    if target == "tensorrt":
        d = {
            "format": "QDQ", "calibration": calibrator_label(calibrator), "activations": "int8 symmetric per-tensor",
            "weights": "int8 symmetric per-channel (axis 0), float initializer + Q/DQ pair",
            "bias": "float", "dedicated_qdq_pairs": True, "tensorrt": ">= 8.5 explicit quantization",
        }
    else:
        act, wt, sym = CPU_FORMS[form]
        bits = "7-bit " if form == "u8s8_rr" else ""
        d = {
            "format": "QDQ", "calibration": calibrator_label(calibrator),
            "activations": ("uint8" if act == "QUInt8" else "int8") + " asymmetric per-tensor",
            "weights": f"{bits}{'uint8' if wt == 'QUInt8' else 'int8'} {'symmetric' if sym else 'asymmetric'} "
                       + ("per-channel (axis 0)" if per_channel_cpu else "per-tensor"),
            "bias": "int32", "form": FORM_TEXT[form],
        }
    d.update({"calibration_images": int(n_calib), "first_conv": precision.first_conv, "detect": precision.detect})
    if precision.fp32_layers:  # absent when empty: the records of builds without --fp32-layers stay as they were
        d["fp32_layers"] = list(precision.fp32_layers)
    if fp32_convs:
        d["fp32_convs"] = list(fp32_convs)
    return d


# --------------------------------------------------------------------------------------------------
class _QuietRoot(logging.Filter):
    """onnxruntime's quantizer logs straight to the root logger (every tensor, every scale it
    adjusts); while it runs, drop those records below ERROR. Records of named loggers are kept."""

    def filter(self, record: logging.LogRecord) -> bool:
        return record.name != "root" or record.levelno >= logging.ERROR


class quiet_ort:
    """Context manager: silence onnxruntime.quantization's root-logger chatter."""

    def __enter__(self):
        self.f = _QuietRoot()
        logging.getLogger().addFilter(self.f)
        return self

    def __exit__(self, *exc):
        logging.getLogger().removeFilter(self.f)
        return False


def _detect_prefix(proto) -> str:
    """The node-name prefix of the Detect head, e.g. ``/model.24/``."""
    idx = []
    for n in proto.graph.node:
        parts = n.name.split("/")
        if len(parts) > 2 and parts[1].startswith("model."):
            try:
                idx.append(int(parts[1].split(".")[1]))
            except ValueError:
                pass
    if not idx:
        raise AssertionError("graph node names carry no /model.N/ scopes (export with the TorchScript exporter)")
    return f"/model.{max(idx)}/"


def layer_nodes(proto) -> dict[str, list[str]]:
    """Node names by role: ``first_conv``, ``detect_convs``, ``decode`` (the rest of Detect)."""
    pre = _detect_prefix(proto)
    convs = [n for n in proto.graph.node if n.op_type == "Conv"]
    inp = proto.graph.input[0].name
    first = [n.name for n in convs if inp in n.input or any(i.startswith("images") for i in n.input[:1])][:1]
    if not first:
        first = [convs[0].name]
    detect_convs = [n.name for n in convs if n.name.startswith(pre)]
    decode = [n.name for n in proto.graph.node if n.name.startswith(pre) and n.name not in detect_convs]
    return {"first_conv": first, "detect_convs": detect_convs, "decode": decode, "prefix": [pre]}


def fp32_layers(proto, precision: Precision) -> list[str]:
    """Human-readable names of what stayed float (bundle ``fp32_layers``)."""
    roles = layer_nodes(proto)
    det = roles["prefix"][0].strip("/")
    out = [f"{det} decode (sigmoid, grid, anchors)"]
    if precision.first_conv == "fp32":
        out.append("model.0 (first conv)")
    if precision.detect == "fp32":
        out += [f"{det}.m.{k} (Detect output conv)" for k in range(len(roles["detect_convs"]))]
    elif precision.detect == "int8-float-out":
        out += [f"{det}.m.{k} output (raw logits, float)" for k in range(len(roles["detect_convs"]))]
    named = set(float_convs(proto, Precision(precision.first_conv, precision.detect)))
    out += [f"{n} (--fp32-layers)" for n in precision.fp32_layers if n not in named]
    return out


def quantizable_convs(proto, precision: Precision | None = None) -> list[str]:
    """The Conv nodes the quantizer quantizes under ``precision``'s first-conv and Detect choices
    (its ``fp32_layers`` list aside), in graph order: what ``--fp32-layers`` may name."""
    precision = precision or Precision()
    skip = set(float_convs(proto, Precision(precision.first_conv, precision.detect)))
    return [n.name for n in proto.graph.node if n.op_type == "Conv" and n.name not in skip]


def float_convs(proto, precision: Precision) -> list[str]:
    """The Conv nodes ``precision`` keeps in float, in graph order: the first conv (``fp32``), the
    Detect output convs (``fp32``) and the ``fp32_layers`` list. The one list the cpu graph excludes
    from quantization and TensorRT's ``--layerPrecisions`` names. ValueError for a name that is
    not a Conv node of ``proto``."""
    roles = layer_nodes(proto)
    want = set(precision.fp32_layers)
    if precision.first_conv == "fp32":
        want |= set(roles["first_conv"])
    if precision.detect == "fp32":
        want |= set(roles["detect_convs"])
    convs = [n.name for n in proto.graph.node if n.op_type == "Conv"]
    missing = sorted(set(precision.fp32_layers) - set(convs))
    if missing:
        raise ValueError(f"not a Conv node of the graph: {', '.join(missing)} (names look like {convs[min(1, len(convs) - 1)]})")
    return [c for c in convs if c in want]


def _remove_output_qdq(proto, conv_names) -> int:
    """Drop ``Q -> DQ`` on the outputs of the named nodes (their consumers read the float output)."""
    g = proto.graph
    by_name = {n.name: n for n in g.node}
    consumers: dict[str, list] = {}
    for n in g.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)
    drop = set()
    for name in conv_names:
        node = by_name.get(name)
        if node is None:
            continue
        out = node.output[0]
        for q in consumers.get(out, []):
            if q.op_type != "QuantizeLinear":
                continue
            for dq in consumers.get(q.output[0], []):
                if dq.op_type != "DequantizeLinear":
                    continue
                for c in consumers.get(dq.output[0], []):
                    for k, i in enumerate(c.input):
                        if i == dq.output[0]:
                            c.input[k] = out
                drop.add(id(dq))
            drop.add(id(q))
    keep = [n for n in g.node if id(n) not in drop]
    del g.node[:]
    g.node.extend(keep)
    _drop_unused_initializers(g)
    return len(drop)


def _float_inputs(proto, node_names, core=None) -> int:
    """Feed the named (excluded) nodes the float tensor behind their ``Q -> DQ`` input, so a layer
    kept in float really reads float (onnxruntime leaves excluded nodes on the dequantized,
    int8-rounded tensor when a neighbour shares it). Orphaned Q/DQ nodes are removed.

    With the FP32 ``core`` the graph came from: where the quantizer removed a ReLU (the cpu form
    folds it into the Q's range: the Q clips at 0), the float tensor behind the Q is the
    convolution's output *before* the ReLU, under the ReLU output's name; such a reader gets the
    ReLU back (one ``Relu`` node per tensor, after its producer), so it reads what the core computes."""
    from onnx import helper

    g = proto.graph
    producer = {o: n for n in g.node for o in n.output}
    core_op = {o: n.op_type for n in core.graph.node for o in n.output} if core is not None else {}
    relu: dict[str, object] = {}
    changed = 0
    for n in g.node:
        if n.name not in node_names:
            continue
        for k, i in enumerate(n.input):
            dq = producer.get(i)
            if dq is None or dq.op_type != "DequantizeLinear":
                continue
            q = producer.get(dq.input[0])
            if q is None or q.op_type != "QuantizeLinear":
                continue
            src = q.input[0]
            p = producer.get(src)
            if core_op.get(src) == "Relu" and p is not None and p.op_type != "Relu":
                if src not in relu:
                    relu[src] = helper.make_node("Relu", [src], [src + "_float_relu"], name=p.name + "_float_relu")
                src = relu[src].output[0]
            n.input[k] = src
            changed += 1
    if relu:  # each new ReLU right after the node whose output it reads (the graph stays sorted)
        after = {id(producer[t]): r for t, r in relu.items()}
        nodes = []
        for nd in g.node:
            nodes.append(nd)
            if id(nd) in after:
                nodes.append(after[id(nd)])
        del g.node[:]
        g.node.extend(nodes)
    _drop_dead(proto)
    return changed


def _float_params(q, core, node_names) -> int:
    """Give the named nodes of the quantized graph ``q`` their float initializers from ``core``
    again where onnxruntime left them a dequantized one (with ``nodes_to_quantize`` it still
    quantizes some biases of nodes outside the list)."""
    g = q.graph
    producer = {o: n for n in g.node for o in n.output}
    inits = {t.name for t in g.initializer}
    core_nodes = {n.name: n for n in core.graph.node}
    core_inits = {t.name: t for t in core.graph.initializer}
    changed, drop = 0, set()
    for n in g.node:
        src = core_nodes.get(n.name)
        if n.name not in node_names or src is None:
            continue
        for k, i in enumerate(n.input):
            dq = producer.get(i)
            if dq is None or dq.op_type != "DequantizeLinear" or dq.input[0] not in inits or k >= len(src.input):
                continue
            orig = src.input[k]
            if orig in core_inits:
                if dq.output[0] == orig:  # the DQ took the initializer's own name: it goes
                    drop.add(id(dq))
                if orig not in inits:
                    g.initializer.append(core_inits[orig])
                    inits.add(orig)
                n.input[k] = orig
                changed += 1
    if drop:
        keep = [n for n in g.node if id(n) not in drop]
        del g.node[:]
        g.node.extend(keep)
    _drop_dead(q)
    return changed


def _drop_dead(proto) -> None:
    """Remove Q/DQ nodes whose outputs nobody reads, and unused initializers."""
    g = proto.graph
    outputs = {o.name for o in g.output}
    while True:
        used = {i for n in g.node for i in n.input} | outputs
        dead = [n for n in g.node if n.op_type in ("QuantizeLinear", "DequantizeLinear") and not any(o in used for o in n.output)]
        if not dead:
            break
        ids = {id(n) for n in dead}
        keep = [n for n in g.node if id(n) not in ids]
        del g.node[:]
        g.node.extend(keep)
    _drop_unused_initializers(g)


#: the calibrators of ``--calibrate`` (onnxruntime.quantization.CalibrationMethod), MinMax the default
CALIBRATORS = ("minmax", "entropy", "percentile", "distribution")
DEFAULT_CALIBRATOR = "minmax"
#: onnxruntime's default percentile (create_calibrator's ``percentile`` extra option)
DEFAULT_PERCENTILE = 99.999
#: images per histogram pass: onnxruntime's histogram calibrators keep every calibrated tensor of
#: every image they are given in memory before binning it; fed in chunks, memory is bounded by one chunk
HISTOGRAM_CHUNK = 8
#: histogram bins of the entropy calibrator (TensorRT bins 2048; onnxruntime's threshold search is pure Python,
#: ~0.4 s per tensor at 512). Its default, 128, equals its 128 quantized bins: one candidate threshold, MinMax
ENTROPY_BINS = 512


def parse_calibrator(text: str) -> str:
    """The canonical spelling of a calibrator (``minmax``, ``entropy``, ``percentile:P``,
    ``distribution``; ``percentile`` alone is ``percentile:99.999``). ValueError if it is none."""
    name, _, arg = str(text).strip().lower().partition(":")
    if name not in CALIBRATORS:
        raise ValueError(f"unknown method {name!r}; give one of minmax, entropy, percentile[:P], distribution")
    if name != "percentile":
        if arg:
            raise ValueError(f"{name} takes no parameter (only percentile:P does)")
        return name
    try:
        p = float(arg) if arg else DEFAULT_PERCENTILE
    except ValueError:
        raise ValueError(f"percentile {arg!r} is not a number") from None
    if not 0.0 < p <= 100.0:
        raise ValueError(f"percentile {p:g} must be in (0, 100]")
    return f"percentile:{p:g}"


def calibrator_label(method: str) -> str:
    """How a calibrator is written in bundle.json and report.md: MinMax, Entropy, Percentile 99.999, Distribution."""
    name, _, arg = parse_calibrator(method).partition(":")
    return {"minmax": "MinMax", "entropy": "Entropy", "distribution": "Distribution"}.get(name) or f"Percentile {arg}"


def _ort_method(method: str):
    from onnxruntime.quantization import CalibrationMethod

    name = parse_calibrator(method).partition(":")[0]
    return {"minmax": CalibrationMethod.MinMax, "entropy": CalibrationMethod.Entropy,
            "percentile": CalibrationMethod.Percentile, "distribution": CalibrationMethod.Distribution}[name]


class _Chunk:
    """At most ``n`` items of ``reader``, then None (one ``collect_data`` pass)."""

    def __init__(self, reader, n: int):
        self.reader, self.left = reader, n

    def get_next(self):
        if self.left <= 0:
            return None
        self.left -= 1
        return self.reader.get_next()


def calibration_cache(core_path, reader, cache_path, op_types, method: str = DEFAULT_CALIBRATOR) -> None:
    """Run calibration once and write onnxruntime's JSON range cache (its ``calibration_method``
    is the calibrator's; every entry is a (lowest, highest) range).

    ``minmax`` (the default, the paper's): min and max over every image. The histogram methods
    (``entropy``, ``percentile:P``, ``distribution``) bin every calibrated tensor of every image
    (``HISTOGRAM_CHUNK`` images at a time) and choose a range from the histogram: entropy the
    KL-divergence optimal threshold (over ``ENTROPY_BINS`` bins), percentile the range that holds P % of the values (symmetric,
    onnxruntime's default), distribution the histogram's span (onnxruntime's Distribution
    calibrator is for FLOAT8, which takes its scale from the standard deviation; for INT8 only its
    range is used, so it is MinMax at the cost of a histogram). Each range is then clipped to the
    values seen (a range wider than the data only wastes int8 steps: the symmetric thresholds of
    entropy and percentile would give a ReLU output half its steps below zero).
    """
    from onnxruntime.quantization import CalibrationMethod
    from onnxruntime.quantization.calibrate import TensorData, TensorsData, create_calibrator, save_tensors_data

    method = parse_calibrator(method)
    if method == "minmax":
        with tempfile.TemporaryDirectory(prefix="calib-") as td:
            cal = create_calibrator(
                Path(core_path), op_types, augmented_model_path=os.path.join(td, "augmented.onnx"),
                calibrate_method=CalibrationMethod.MinMax,
                # No CalibMaxIntermediateOutputs: in onnxruntime 1.32 it discards every full chunk
                # without merging its ranges. Not needed either: the augmented graph returns only a
                # ReduceMin/ReduceMax pair per tensor, a few KB per image.
            )
            reader.rewind()
            with quiet_ort():
                cal.collect_data(reader)
                ranges = cal.compute_data()
            del cal
        save_tensors_data(ranges, cache_path)
        return
    name, _, arg = method.partition(":")
    extra = {"percentile": float(arg)} if name == "percentile" else {}
    if name == "entropy":  # onnxruntime's default 128 bins for 128 quantized bins leave one threshold: MinMax's
        extra = {"num_bins": ENTROPY_BINS}
    n = len(reader)
    with tempfile.TemporaryDirectory(prefix="calib-") as td:
        cal = create_calibrator(Path(core_path), op_types, augmented_model_path=os.path.join(td, "augmented.onnx"),
                                calibrate_method=_ort_method(method), extra_options=extra)
        reader.rewind()
        with quiet_ort(), contextlib.redirect_stdout(io.StringIO()):  # the collector prints its progress
            try:
                for _ in range(0, n, HISTOGRAM_CHUNK):
                    cal.collect_data(_Chunk(reader, HISTOGRAM_CHUNK))
                result = cal.compute_data()
            except ValueError as exc:  # numpy cannot bin a tensor whose values span almost nothing
                raise UserError(f"calibration ({calibrator_label(method)}): onnxruntime's histogram failed ({exc}); "
                                "a near-constant tensor (an untrained model?): use --calibrate minmax") from None
        seen = {k: (h[2], h[3]) for k, h in cal.collector.histogram_dict.items()}
        del cal
    data = {}
    for k, td_ in result.data.items():
        lo, hi = np.asarray(td_.range_value[0]), np.asarray(td_.range_value[1])
        vmin, vmax = seen[k]
        lo = np.asarray(np.maximum(lo, vmin), dtype=np.float32)
        hi = np.asarray(np.minimum(hi, vmax), dtype=np.float32)
        data[k] = TensorData(lowest=lo, highest=hi)
    save_tensors_data(TensorsData(_ort_method(method), data), cache_path)


def cache_method(cache_path):
    """The onnxruntime CalibrationMethod a range cache was made with."""
    from onnxruntime.quantization.calibrate import load_tensors_data

    return load_tensors_data(cache_path).calibration_method


def trt_cache_ranges(ranges: dict, core_proto, precision: Precision) -> dict:
    """The calibration ranges TensorRT's implicit INT8 may use: not the Detect decode's tensors
    (pixel coordinates: one int8 step would be ~10 px) nor the graph output, and not the raw logits
    unless the Detect convs are fully int8. A tensor without a scale stays FP16/FP32 in TensorRT."""
    roles = layer_nodes(core_proto)
    producer = {o: n.name for n in core_proto.graph.node for o in n.output}
    skip_nodes = set(roles["decode"])
    if precision.detect != "int8":
        skip_nodes |= set(roles["detect_convs"])
    outputs = {o.name for o in core_proto.graph.output}
    return {k: v for k, v in ranges.items() if k not in outputs and producer.get(k) not in skip_nodes}


def load_ranges(cache_path) -> dict[str, tuple[float, float]]:
    from onnxruntime.quantization.calibrate import load_tensors_data

    td = load_tensors_data(cache_path)
    return {k: (float(np.asarray(v.range_value[0]).min()), float(np.asarray(v.range_value[1]).max())) for k, v in td.items()}


def quantize_core(core_path, out_path, target: str, cache_path, precision: Precision | None = None,
                  op_types=None, per_channel_cpu: bool = True, form: str = "u8s8", nodes_to_quantize=None):
    """Quantize the FP32 core graph for ``target`` with the cached ranges; returns the ModelProto.
    The layers ``precision`` keeps in float (:func:`float_convs`) are onnxruntime's
    ``nodes_to_exclude`` and read float inputs; ``nodes_to_quantize`` (onnxruntime's option):
    quantize only these nodes, and every other node reads float (so only their inputs and weights
    are int8; None: every node of ``op_types``)."""
    import onnx
    from onnxruntime.quantization import quantize_static

    precision = precision or Precision()
    proto = onnx.load(str(core_path))
    roles = layer_nodes(proto)
    kept_float = float_convs(proto, precision)  # ValueError for an fp32_layers name the graph lacks
    exclude = list(roles["decode"]) + kept_float
    kw = target_settings(target, per_channel_cpu, form)
    extra = {}
    if nodes_to_quantize is not None:  # the sensitivity screen's "this layer alone quantized"
        extra["nodes_to_quantize"] = list(nodes_to_quantize)
    with tempfile.TemporaryDirectory(prefix="quant-") as td:
        tmp = os.path.join(td, "q.onnx")
        with quiet_ort():
            quantize_static(
                str(core_path), tmp, calibration_data_reader=None, calibrate_method=cache_method(cache_path),
                op_types_to_quantize=list(op_types or OP_TYPES), nodes_to_exclude=exclude,
                calibration_cache_path=str(cache_path), **kw, **extra,
            )
        q = onnx.load(tmp)
    if precision.detect == "int8-float-out":
        _remove_output_qdq(q, roles["detect_convs"])
    if kept_float:
        _float_inputs(q, set(kept_float), proto)
    if nodes_to_quantize is not None:  # every other node reads float: only these nodes' inputs and weights are int8
        others = {n.name for n in q.graph.node if n.name not in set(nodes_to_quantize)
                  and n.op_type not in ("QuantizeLinear", "DequantizeLinear")}
        _float_params(q, proto, others)
        _float_inputs(q, others, proto)
    # quantize_static leaves the model's metadata as it was; keep it and say what happened.
    return q
