"""``edge-export lint``: check an ONNX graph against what its target computes.

``--target tensorrt`` (default): the rules of TensorRT's explicit-quantization (Q/DQ) path and its
operator support matrix (:mod:`export.trt_ops`). Each violation names the node (or tensor) and the
reason; the command exits 1 if there is any. ``--trt-version 8.5`` (JetPack 5, Xavier; the
default) is the strict set, ``--trt-version 10`` (JetPack 6, Orin) the looser one.

``--target cpu``: whether onnxruntime's CPU kernels compute the INT8 graph exactly on the named
instruction sets (``--isa``, default: this CPU's; :mod:`edge.isa`). On x86 without VNNI a
convolution with uint8 (or int8, which onnxruntime shifts to uint8) activations and int8 weights
runs on VPMADDUBSW, which adds two u8 x s8 products into a saturating int16: an output channel
whose two largest |weights| sum above 128 can saturate (255 x 129 > 32,767). Each such
convolution is reported with how many channels can; exit 1 if any can on a named instruction set.

Library use::

    from export.lint import lint_file, lint_model
    problems = lint_model(onnx.load("m.onnx"), trt_version="8.5")   # list[Violation]
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from earlap.errors import OptionError, UserError
from export import trt_ops

WEIGHT_OPS = {"Conv": 0, "ConvTranspose": 1, "Gemm": 0, "MatMul": 1}  # op -> per-channel axis of its weight
TRT_VERSIONS = tuple(trt_ops.RULESETS)


@dataclass(frozen=True)
class Violation:
    rule: str  # short rule id, e.g. "zero-point"
    where: str  # node name (op type) or tensor name
    reason: str

    def __str__(self) -> str:
        return f"{self.where}: [{self.rule}] {self.reason}"


def load_onnx(path: str | os.PathLike):
    """Load an ONNX file or raise a one-line :class:`UserError`."""
    import onnx

    p = Path(path)
    if not p.is_file():
        raise UserError(f"{p}: no such file; give the path of an .onnx graph")
    try:
        model = onnx.load(str(p))
    except Exception as exc:  # protobuf DecodeError, truncated file, ...
        raise UserError(f"{p}: not an ONNX model ({type(exc).__name__}); give an .onnx file written by an ONNX exporter") from None
    if not model.graph.node and not model.graph.input:
        raise UserError(f"{p}: not an ONNX model (no graph inside); give an .onnx file written by an ONNX exporter")
    return model


def lint_file(path: str | os.PathLike, trt_version: str = "8.5", weights: str = "per-channel") -> list[Violation]:
    return lint_model(load_onnx(path), trt_version=trt_version, weights=weights)


# --------------------------------------------------------------------------------------------------
class _Graph:
    """Index of one ONNX graph: producers, consumers, constants, element types and shapes."""

    def __init__(self, model):
        import onnx
        from onnx import numpy_helper

        self.model = model
        g = model.graph
        try:
            inferred = onnx.shape_inference.infer_shapes(model, check_type=False, strict_mode=False)
        except Exception:  # shape inference can fail on broken graphs; the checker reports those
            inferred = model
        self.const: dict[str, np.ndarray] = {}
        for init in g.initializer:
            self.const[init.name] = numpy_helper.to_array(init)
        for node in g.node:
            if node.op_type == "Constant" and node.domain in ("", "ai.onnx"):
                for a in node.attribute:
                    if a.name == "value":
                        self.const[node.output[0]] = numpy_helper.to_array(a.t)
        self.graph_inputs = {v.name for v in g.input} - set(self.const)
        self.graph_outputs = {v.name for v in g.output}
        self.types: dict[str, int] = {}
        self.shapes: dict[str, list] = {}
        for vi in list(inferred.graph.value_info) + list(inferred.graph.input) + list(inferred.graph.output):
            tt = vi.type.tensor_type
            if tt.elem_type:
                self.types[vi.name] = tt.elem_type
            if tt.HasField("shape"):
                self.shapes[vi.name] = [d.dim_value if d.HasField("dim_value") else (d.dim_param or None) for d in tt.shape.dim]
        for init in g.initializer:
            self.types[init.name] = init.data_type
        self.producer: dict[str, object] = {}
        self.consumers: dict[str, list] = {}
        for node in g.node:
            for o in node.output:
                self.producer[o] = node
            for i in node.input:
                if i:
                    self.consumers.setdefault(i, []).append(node)
        self._names = {}
        for k, node in enumerate(g.node):
            self._names[id(node)] = f"{node.name or f'node#{k}'} ({node.op_type})"

    def name(self, node) -> str:
        return self._names[id(node)]

    def is_const(self, tensor: str) -> bool:
        return tensor in self.const

    def type_code(self, tensor: str, int64_as_int32: bool) -> str | None:
        from onnx import TensorProto as T

        code = {
            T.FLOAT: "FP32", T.FLOAT16: "FP16", T.BFLOAT16: "BF16", T.INT32: "INT32", T.INT64: "INT64",
            T.INT8: "INT8", T.UINT8: "UINT8", T.BOOL: "BOOL", T.DOUBLE: "FP32",
        }.get(self.types.get(tensor))
        if code == "INT64" and int64_as_int32:
            code = "INT32"
        return code


def _attr(node, name, default=None):
    from onnx import helper

    for a in node.attribute:
        if a.name == name:
            v = helper.get_attribute_value(a)
            return v.decode() if isinstance(v, bytes) else v
    return default


def _dims_text(dims) -> str:
    return "x".join(str(d) if d is not None else "?" for d in dims)


def lint_model(model, trt_version: str = "8.5", weights: str = "per-channel") -> list[Violation]:
    """Every way ``model`` breaks TensorRT's ONNX rules for ``trt_version`` ("8.5" or "10").

    ``weights``: "per-channel" (conv weights must be quantized per output channel), "per-tensor" or
    "any".
    """
    import onnx
    from onnx import TensorProto as T

    if trt_version not in trt_ops.RULESETS:
        raise OptionError("{trt_version} {v!r} is unknown; use one of {known}", "trt_version", v=trt_version, known=", ".join(TRT_VERSIONS))
    if weights not in ("per-channel", "per-tensor", "any"):
        raise OptionError("{weights} {v!r} is unknown; use per-channel, per-tensor or any", "weights", v=weights)
    rules = trt_ops.RULESETS[trt_version]
    label = rules["label"]
    ops = rules["ops"]
    out: list[Violation] = []
    add = lambda rule, where, reason: out.append(Violation(rule, where, reason))  # noqa: E731

    # --- the model as a whole ----------------------------------------------------------------------
    try:
        onnx.checker.check_model(model, full_check=True)
    except Exception as exc:
        add("checker", "(model)", f"onnx.checker full check fails: {str(exc).splitlines()[0][:200]}")
    opsets = {(o.domain or "ai.onnx"): o.version for o in model.opset_import}
    lo, hi = rules["opset"]
    v = opsets.get("ai.onnx")
    if v is None:
        add("opset", "(model)", "no ai.onnx opset is imported")
    elif not lo <= v <= hi:
        add("opset", "(model)", f"ai.onnx opset {v}; {label} parses opsets {lo}..{hi}: export with opset {hi}")
    if model.graph.sparse_initializer:
        add("sparse-initializer", "(model)", "sparse initializers are not supported by TensorRT's parser")

    g = _Graph(model)

    # --- static shapes -----------------------------------------------------------------------------
    for vi in list(model.graph.input) + list(model.graph.output):
        if vi.name in g.const:
            continue
        kind = "input" if vi.name in g.graph_inputs else "output"
        tt = vi.type.tensor_type
        if not tt.HasField("shape"):
            add("dynamic-shape", f"{kind} '{vi.name}'", "has no shape; export with a static shape (--imgsz)")
            continue
        for k, d in enumerate(tt.shape.dim):
            if not d.HasField("dim_value") or d.dim_value <= 0:
                what = f"symbolic '{d.dim_param}'" if d.dim_param else "unknown"
                add("dynamic-shape", f"{kind} '{vi.name}'", f"dimension {k} is {what}; the graph must have static shapes (export with a fixed --imgsz and batch)")
    for node in model.graph.node:
        for o in node.output:
            dims = g.shapes.get(o)
            if dims and any(isinstance(d, str) for d in dims) and o not in g.graph_outputs:
                add("dynamic-shape", g.name(node), f"output '{o}' has shape {_dims_text(dims)} with symbolic dimensions")

    # --- uint8 tensors -----------------------------------------------------------------------------
    for name in sorted(g.graph_inputs):
        if g.types.get(name) == T.UINT8:
            for c in g.consumers.get(name, []):
                if c.op_type != "Cast" or _attr(c, "to") not in (T.FLOAT, T.FLOAT16):
                    add("uint8-tensor", g.name(c), f"takes the uint8 input '{name}'; TensorRT takes UINT8 only as a network input cast straight to float (Cast to=FLOAT)")
    for node in model.graph.node:
        for o in node.output:
            if g.types.get(o) == T.UINT8 and o not in g.graph_outputs:
                add("uint8-tensor", g.name(node), f"produces the uint8 tensor '{o}'; TensorRT supports UINT8 only for network inputs and outputs (uint8 activations: quantize to int8 with zero point 0)")

    # --- operators ---------------------------------------------------------------------------------
    for node in model.graph.node:
        where = g.name(node)
        domain = node.domain or "ai.onnx"
        if domain != "ai.onnx":
            add("contrib-op", where, f"is in domain '{domain}' (an onnxruntime contrib op or fusion); TensorRT's parser takes only standard ai.onnx ops: export without it")
            continue
        if node.op_type not in ops:
            add("unsupported-op", where, f"{node.op_type} is not in {label}'s ONNX operator support matrix")
            continue
        if node.input and node.input[0] and node.op_type not in ("Cast", "QuantizeLinear", "DequantizeLinear", "Constant"):
            code = g.type_code(node.input[0], rules["int64_as_int32"])
            if code is not None and code != "UINT8" and code not in ops[node.op_type]:
                add("op-type", where, f"input '{node.input[0]}' is {code}; {label} supports {node.op_type} on {', '.join(sorted(ops[node.op_type]))}")
        if node.op_type == "Resize":
            mode = _attr(node, "mode", "nearest")
            ctm = _attr(node, "coordinate_transformation_mode", "half_pixel")
            nm = _attr(node, "nearest_mode", "round_prefer_floor")
            if mode not in trt_ops.RESIZE_MODES:
                add("resize-mode", where, f"mode '{mode}' is not supported (nearest, linear)")
            if ctm not in trt_ops.RESIZE_COORDINATE_MODES:
                add("resize-mode", where, f"coordinate_transformation_mode '{ctm}' is not supported")
            if mode == "nearest" and nm not in trt_ops.RESIZE_NEAREST_MODES:
                add("resize-mode", where, f"nearest_mode '{nm}' is not supported")
        if node.op_type == "MaxPool" and len([o for o in node.output if o]) > 1:
            add("pool-indices", where, "the Indices output of MaxPool is not supported")
        if node.op_type in ("Conv", "ConvTranspose", "MaxPool", "AveragePool"):
            k = _attr(node, "kernel_shape")
            if k is not None and len(k) not in (2, 3):
                add("conv-rank", where, f"{len(k)}-D {node.op_type}; TensorRT supports 2-D and 3-D only")

    # --- explicit quantization (Q/DQ) --------------------------------------------------------------
    _lint_qdq(g, rules, weights, add)
    return out


def _lint_qdq(g: _Graph, rules: dict, weights: str, add) -> None:
    from onnx import TensorProto as T

    nodes = g.model.graph.node
    dq_types = {"INT8"} if rules["dq_input_must_be_q"] else {"INT8", "FP8", "FP4", "INT4"}

    def weight_source(dq) -> str | None:
        """The float weight behind a DQ (``W -> Q -> DQ`` or an int8 initializer), else None."""
        x = dq.input[0]
        if g.is_const(x):
            return x
        p = g.producer.get(x)
        if p is not None and p.op_type == "QuantizeLinear" and g.is_const(p.input[0]):
            return p.input[0]
        return None

    for node in nodes:
        if node.op_type not in ("QuantizeLinear", "DequantizeLinear") or (node.domain or "ai.onnx") != "ai.onnx":
            continue
        where = g.name(node)
        is_q = node.op_type == "QuantizeLinear"
        scale = node.input[1] if len(node.input) > 1 else ""
        zp = node.input[2] if len(node.input) > 2 else ""
        if not scale or not g.is_const(scale):
            add("qdq-scale", where, "scale is not a constant; TensorRT needs build-time constant scales")
            s = None
        else:
            s = np.asarray(g.const[scale], dtype=np.float64)
            if not np.all(np.isfinite(s)) or np.any(s <= 0):
                add("qdq-scale", where, f"scale '{scale}' has values <= 0 or not finite")
        # zero point: present, int8, all zero
        if not zp:
            if is_q:
                add("quant-type", where, "has no zero point, so it quantizes to uint8; TensorRT needs int8 with zero point 0 (symmetric activations)")
            elif g.type_code(node.input[0], False) == "INT32":
                add("bias-dq", where, f"dequantizes int32 '{node.input[0]}' (a quantized bias); TensorRT has no int32 DequantizeLinear: keep biases float")
        elif not g.is_const(zp):
            add("zero-point", where, "zero point is not a constant")
        else:
            z = g.const[zp]
            ztype = g.types.get(zp)
            if ztype == T.INT32:
                add("bias-dq", where, f"dequantizes int32 '{node.input[0]}' (a quantized bias); TensorRT has no int32 DequantizeLinear: keep biases float")
            elif ztype != T.INT8:
                newer = getattr(T, "FLOAT8E4M3FN", -1), getattr(T, "INT4", -1)
                if is_q or ztype not in newer or "FP8" not in dq_types:  # 10.x also dequantizes FP8/INT4
                    tname = T.DataType.Name(ztype).lower() if ztype else "unknown"
                    verb = "quantizes to" if is_q else "dequantizes from"
                    add("quant-type", where, f"{verb} {tname} (zero point '{zp}'); TensorRT takes int8 only (signed, symmetric activations and weights)")
            if np.any(np.asarray(z).astype(np.int64) != 0):
                nz = int(np.count_nonzero(np.asarray(z)))
                add("zero-point", where, f"zero point '{zp}' is not 0 ({nz} of {np.asarray(z).size} values non-zero); TensorRT needs symmetric quantization")
        if not is_q:
            code = g.type_code(node.input[0], False)
            if code is not None and code not in dq_types and code != "INT32" and code != "UINT8":
                add("quant-type", where, f"dequantizes {code}; TensorRT's DequantizeLinear takes {', '.join(sorted(dq_types))}")
        # weight or activation?
        if is_q:
            is_weight = g.is_const(node.input[0])
        else:
            is_weight = weight_source(node) is not None
        numel = int(s.size) if s is not None else 1
        if not is_weight and numel > 1:
            add("activation-per-channel", where, f"activation '{node.input[0]}' is quantized per channel ({numel} scales); TensorRT needs per-tensor activation scales")
        if is_q:
            cons = g.consumers.get(node.output[0], [])
            bad = [c for c in cons if c.op_type != "DequantizeLinear"]
            if bad:
                add("q-without-dq", where, f"feeds {g.name(bad[0])}; every QuantizeLinear must feed DequantizeLinear")
            if rules["one_dq_per_q"] and len(cons) > 1:
                add("shared-q", where, f"feeds {len(cons)} DequantizeLinear nodes; {rules['label']} needs one DQ per Q (DedicatedQDQPair)")
            continue
        # DQ only from here
        x = node.input[0]
        p = g.producer.get(x)
        if rules["dq_input_must_be_q"]:
            if g.is_const(x):
                add("weight-dq-initializer", where, f"dequantizes the int8 initializer '{x}'; {rules['label']} needs weights as float initializers behind a Q/DQ pair (AddQDQPairToWeight)")
            elif p is None or p.op_type != "QuantizeLinear":
                add("dq-input", where, f"input '{x}' does not come from a QuantizeLinear")
        if p is not None and p.op_type == "QuantizeLinear" and s is not None and len(p.input) > 1 and g.is_const(p.input[1]):
            ps = np.asarray(g.const[p.input[1]], dtype=np.float64)
            if ps.shape != s.shape or not np.allclose(ps, s, rtol=0, atol=0):
                add("qdq-mismatch", where, f"scale differs from its QuantizeLinear {g.name(p)}")
        if is_weight:
            for c in g.consumers.get(node.output[0], []):
                if c.op_type not in WEIGHT_OPS or len(c.input) < 2 or c.input[1] != node.output[0]:
                    continue
                wname = weight_source(node)
                wshape = np.shape(g.const[wname]) if wname in g.const else ()
                axis = WEIGHT_OPS[c.op_type]
                if c.op_type == "Gemm" and _attr(c, "transB", 0) == 0:
                    axis = 1
                nout = wshape[axis] if len(wshape) > axis else 1
                if weights == "per-channel" and numel == 1 and nout > 1:
                    add("weight-per-tensor", where, f"weight '{wname}' of {g.name(c)} is quantized per tensor; per-channel (axis {axis}, {nout} scales) was asked")
                if weights == "per-tensor" and numel > 1:
                    add("weight-per-channel", where, f"weight '{wname}' of {g.name(c)} is quantized per channel; per-tensor was asked")
                if numel > 1:
                    ax = _attr(node, "axis", 1)
                    if ax < 0:
                        ax += len(wshape)
                    if ax != axis or numel != nout:
                        add("weight-axis", where, f"weight '{wname}' has {numel} scales on axis {ax}; TensorRT needs the output-channel axis {axis} ({nout} scales)")


# --------------------------------------------------------------------------------------------------
INT16_PAIR_LIMIT = 32767 // 255  # |w1| + |w2| above this can saturate a VPMADDUBSW pair (128)


def lint_cpu(model, isa) -> list[Violation]:
    """The convolutions of a QDQ graph that can saturate on a CPU with ``isa`` (see the module doc)."""
    from onnx import TensorProto

    from edge.isa import INT16_PAIRS, int8_kernel

    if int8_kernel(isa) != INT16_PAIRS:
        return []  # int32 accumulation: nothing saturates
    g = _Graph(model)
    out = []
    for node in model.graph.node:
        if node.op_type != "Conv" or len(node.input) < 2:
            continue
        x_dq, w_dq = g.producer.get(node.input[0]), g.producer.get(node.input[1])
        if x_dq is None or w_dq is None or x_dq.op_type != "DequantizeLinear" or w_dq.op_type != "DequantizeLinear":
            continue  # a float convolution
        w = g.const.get(w_dq.input[0])
        if w is None:
            q = g.producer.get(w_dq.input[0])  # weight as float initializer + Q (the TensorRT form)
            if q is None or q.op_type != "QuantizeLinear" or q.input[0] not in g.const:
                continue
            scale = g.const.get(q.input[1])
            if scale is None:
                continue
            wf = g.const[q.input[0]].astype(np.float64)
            sc = np.asarray(scale, np.float64).reshape((-1,) + (1,) * (wf.ndim - 1)) if np.ndim(scale) else float(scale)
            w = np.clip(np.rint(wf / sc), -128, 127).astype(np.int64)
            wtype = TensorProto.INT8
        else:
            wtype = g.types.get(w_dq.input[0])
        if wtype != TensorProto.INT8:
            continue  # uint8 weights: onnxruntime widens to int16 before multiplying (exact)
        wi = np.abs(np.asarray(w, np.int64)).reshape(w.shape[0], -1)
        top2 = np.sort(wi, axis=1)[:, -2:].sum(axis=1) if wi.shape[1] > 1 else wi[:, 0]
        n = int((top2 > INT16_PAIR_LIMIT).sum())
        if n:
            out.append(Violation("int16-saturation", g.name(node),
                                 f"{n} of {wi.shape[0]} output channels have two int8 weights with |w1| + |w2| = {int(top2.max())} "
                                 f"> {INT16_PAIR_LIMIT}: u8 x s8 pair sums can saturate int16 on {', '.join(sorted(set(isa) & {'avx2', 'avx512'}))} "
                                 "without VNNI; use the u8s8_rr (7-bit weights) or u8u8 form there"))
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", metavar="MODEL.onnx", help="the ONNX graph to check")
    p.add_argument("--target", choices=["tensorrt", "cpu"], default="tensorrt",
                   help="tensorrt: TensorRT's parser rules (default); cpu: int16 saturation on the --isa instruction sets")
    p.add_argument("--isa", metavar="LIST", default=None,
                   help="--target cpu: comma-separated instruction sets to check (edge.isa names, e.g. avx2 or "
                        "x86_64,avx2,avx512,avx512_vnni); default: this CPU's")
    p.add_argument(
        "--trt-version", choices=TRT_VERSIONS, default="8.5",
        help="8.5: JetPack 5 / AGX Xavier, the strict set (default); 10: JetPack 6 / Orin",
    )
    p.add_argument(
        "--weights", choices=["per-channel", "per-tensor", "any"], default="per-channel",
        help="granularity that quantized conv weights must have (default: per-channel)",
    )


def run(args) -> int:
    if args.target == "cpu":
        return _run_cpu(args)
    model = load_onnx(args.model)
    problems = lint_model(model, trt_version=args.trt_version, weights=args.weights)
    label = trt_ops.RULESETS[args.trt_version]["label"]
    for v in problems:
        print(v)
    n_q = sum(1 for n in model.graph.node if n.op_type == "QuantizeLinear")
    if problems:
        print(f"{args.model}: {len(problems)} violation(s) of {label} rules")
        return 1
    print(f"{args.model}: ok for {label} ({len(model.graph.node)} nodes, {n_q} QuantizeLinear)")
    return 0


def _run_cpu(args) -> int:
    from edge.isa import check_names, describe, host_isa

    if args.isa:
        try:
            isa = check_names([t.strip() for t in args.isa.split(",") if t.strip()], "--isa")
        except ValueError as exc:
            raise UserError(str(exc)) from None
        if {"avx2", "avx512", "avx512_vnni", "avx_vnni", "amx_int8"} & isa:
            isa = isa | {"x86_64"}
    else:
        isa = host_isa()
    model = load_onnx(args.model)
    problems = lint_cpu(model, isa)
    for v in problems:
        print(v)
    n_conv = sum(1 for n in model.graph.node if n.op_type == "Conv")
    if problems:
        print(f"{args.model}: {len(problems)} of {n_conv} convolutions can saturate on {describe(isa)}")
        return 1
    print(f"{args.model}: exact on {describe(isa)} ({n_conv} convolutions)")
    return 0
