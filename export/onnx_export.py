"""FP32 ONNX export of a models/ detector, the image-input preamble, metadata and the checks.

The exporter is torch's TorchScript-based one (``torch.onnx.export(..., dynamo=False)``). Both
exporters work on torch 2.13 for this model; the TorchScript one is chosen because it writes opset
17 natively (TensorRT 8.5's ceiling; the dynamo exporter only implements opset >= 18 and converts
down with onnx's version converter), names nodes by module path (``/model.24/m.0/Conv``, which the
quantizer's exclusions and the bundle's ``fp32_layers`` use) and takes under a second instead of
several. If a later torch drops it, ``exporter="dynamo"`` is the fallback (opset 18 -> 17
conversion).

The graph:

* static shape ``(1, 3, H, W)`` float32 NCHW, RGB in [0, 1] (upstream's export), BatchNorm fused,
  output ``(1, N, 5 + nc)`` decoded like upstream's export (xywh in input pixels, obj, classes);
  no NMS inside;
* with ``image_input`` (:func:`attach_image_input`), input ``(1, H, W, 3)`` uint8 (a letterboxed
  frame as it comes from OpenCV): Cast, x/255 and the NHWC->NCHW transpose happen inside the graph;
* with ``channels="bgr"`` the R/B swap is folded into the first convolution's weights, so the
  graph takes BGR frames (OpenCV's order) without a per-frame channel swap.
"""

from __future__ import annotations

import copy
import io
import json
import os
import tempfile
import warnings

import numpy as np

from earlap.errors import OptionError, UserError

INPUT_NAME = "images"
OUTPUT_NAME = "output"
DEFAULT_OPSET = 17


def tool_version() -> str:
    try:
        from importlib.metadata import version

        return version("earlap-edge")
    except Exception:  # running from a source tree that is not installed
        return "0+unknown"


def check_imgsz(model, imgsz) -> tuple[int, int]:
    """``(W, H)`` validated: positive and multiples of the model's largest stride."""
    try:
        w, h = (int(v) for v in imgsz)
    except (TypeError, ValueError):
        raise OptionError("{imgsz} {v!r}: give two integers W H, e.g. {imgsz} 1280 768", "imgsz", v=imgsz) from None
    smax = int(max(float(s) for s in model.stride))
    if w <= 0 or h <= 0 or w % smax or h % smax:
        raise OptionError("{imgsz} {w} {h}: both must be positive multiples of the model's largest stride {smax} (e.g. {ew} {eh})",
                          "imgsz", w=w, h=h, smax=smax, ew=max(smax, w // smax * smax), eh=max(smax, h // smax * smax))
    return w, h


def first_conv(model):
    """The convolution that reads the image (layer 0's conv in every YOLOv5 config)."""
    import torch

    for m in model.modules():
        if isinstance(m, torch.nn.Conv2d) and m.in_channels == 3:
            return m
    raise AssertionError("model has no 3-channel input convolution")


def prepare_for_export(model, channels: str = "rgb"):
    """A fused, eval-mode, export-mode deep copy (the caller's model is untouched)."""
    import torch

    m = copy.deepcopy(model).float().eval()
    m.fuse()
    m.export = True
    if channels == "bgr":
        conv = first_conv(m)
        with torch.no_grad():
            conv.weight.copy_(conv.weight.flip(1))
    elif channels != "rgb":
        raise ValueError(f"channels must be 'rgb' or 'bgr', got {channels!r}")
    for p in m.parameters():
        p.requires_grad_(False)
    return m


def metadata(model, imgsz, input_format: str, channels: str, extra: dict | None = None) -> dict[str, str]:
    """The metadata props every graph of a bundle carries (values are JSON text)."""
    det = model.model[-1]
    anchors_px = (det.anchors * det.stride.view(-1, 1, 1)).tolist()
    md = {
        "names": json.dumps(list(model.names)),
        "nc": json.dumps(int(model.nc)),
        "strides": json.dumps([int(s) for s in det.stride.tolist()]),
        "anchors_px": json.dumps([[[round(v, 4) for v in a] for a in lvl] for lvl in anchors_px]),
        "imgsz": json.dumps([int(imgsz[0]), int(imgsz[1])]),
        "input_format": input_format,
        "channels": channels,
        "act": str(getattr(model, "act", "silu")),
        "cfg": str(model.cfg.get("name", "custom")) if hasattr(model, "cfg") else "custom",
        "output": "decoded (1, N, 5+nc): x y w h (input pixels), obj, class scores; NMS outside",
        "version": tool_version(),
    }
    for k, v in (extra or {}).items():
        md[k] = v if isinstance(v, str) else json.dumps(v)
    return md


def set_metadata(onnx_model, md: dict[str, str]) -> None:
    from onnx import StringStringEntryProto

    keep = [p for p in onnx_model.metadata_props if p.key not in md]
    del onnx_model.metadata_props[:]
    onnx_model.metadata_props.extend(keep)
    for k, v in md.items():
        onnx_model.metadata_props.append(StringStringEntryProto(key=k, value=str(v)))
    onnx_model.producer_name = "earlap-edge export"
    onnx_model.producer_version = tool_version()


def read_metadata(onnx_model) -> dict[str, str]:
    return {p.key: p.value for p in onnx_model.metadata_props}


def export_core(model, imgsz, opset: int = DEFAULT_OPSET, exporter: str = "torchscript", batch: int = 1):
    """Export a prepared model (see :func:`prepare_for_export`) to an in-memory ``onnx.ModelProto``.

    Float32 NCHW input ``images`` (batch, 3, H, W), output ``output`` (batch, N, 5+nc); the batch
    is static (what TensorRT's lint and the CPU kernels want).
    """
    import onnx
    import torch

    if not isinstance(batch, int) or batch < 1:
        raise ValueError(f"batch must be an integer >= 1, got {batch!r}")
    w, h = imgsz
    x = torch.zeros(batch, 3, h, w)
    if exporter == "torchscript":
        buf = io.BytesIO()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                model, (x,), buf, dynamo=False, opset_version=opset, do_constant_folding=True,
                input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
            )
        proto = onnx.load_from_string(buf.getvalue())
    elif exporter == "dynamo":
        with tempfile.TemporaryDirectory() as td, warnings.catch_warnings():
            warnings.simplefilter("ignore")
            f = os.path.join(td, "m.onnx")
            torch.onnx.export(
                model, (x,), f, dynamo=True, opset_version=opset, external_data=False,
                input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
            )
            proto = onnx.load(f)
    else:
        raise ValueError(f"exporter must be 'torchscript' or 'dynamo', got {exporter!r}")
    return simplify(proto)


def simplify(proto):
    """Constant-fold the exported graph (the Detect grids, shape arithmetic, Identity nodes).

    onnxruntime's *basic* level only does semantics-preserving rewrites that stay inside the
    standard ai.onnx operator set (constant folding, redundant-node elimination); nothing
    onnxruntime-specific lands in the file. Unused opset imports it adds are dropped again.
    """
    import onnx
    import onnxruntime as ort

    from edge.backends.ort import session_options

    with tempfile.TemporaryDirectory() as td:
        src, dst = os.path.join(td, "in.onnx"), os.path.join(td, "out.onnx")
        onnx.save(proto, src)
        so = session_options(1, optimization="basic")
        so.optimized_model_filepath = dst
        ort.InferenceSession(src, so, providers=["CPUExecutionProvider"])
        out = onnx.load(dst)
    used = {n.domain or "" for n in out.graph.node}
    keep = [o for o in out.opset_import if (o.domain or "") in used or (o.domain or "") in ("", "ai.onnx")]
    del out.opset_import[:]
    out.opset_import.extend(keep)
    bad = sorted({n.domain for n in out.graph.node if n.domain not in ("", "ai.onnx")})
    if bad:  # pragma: no cover - basic level never does this
        raise AssertionError(f"graph simplification introduced non-standard domains {bad}")
    out.producer_name = proto.producer_name
    return out


def attach_image_input(proto, fold_first_q: bool = False):
    """Make ``proto`` take a uint8 NHWC image (1, H, W, 3) instead of float NCHW in [0, 1].

    Float graphs get ``Cast(float) -> Mul(1/255) -> Transpose(0,3,1,2)`` (the cast comes first:
    TensorRT allows uint8 only at the network input). With ``fold_first_q`` and a quantized graph
    whose input goes straight into ``QuantizeLinear -> DequantizeLinear`` (onnxruntime's U8S8 form),
    the pair is replaced by ``Transpose(uint8) -> DequantizeLinear(scale 1/255, zero point 0)``: a
    uint8 image at scale 1/255 already is its own quantized value, so nothing is computed twice and
    nothing is rounded. Returns a new ModelProto.
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    m = copy.deepcopy(proto)
    g = m.graph
    inp = next(v for v in g.input if v.name == INPUT_NAME)
    dims = [d.dim_value for d in inp.type.tensor_type.shape.dim]
    if len(dims) != 4 or dims[1] != 3:
        raise ValueError(f"graph input {INPUT_NAME} has shape {dims}, expected (1, 3, H, W)")
    n, c, h, w = dims
    consumers = [nd for nd in g.node if INPUT_NAME in nd.input]
    inner = "images_nchw"

    folded = False
    if fold_first_q and len(consumers) == 1 and consumers[0].op_type == "QuantizeLinear":
        q = consumers[0]
        dqs = [nd for nd in g.node if q.output[0] in nd.input]
        zp_type = None
        if len(q.input) > 2:
            zp_init = next((t for t in g.initializer if t.name == q.input[2]), None)
            zp_type = zp_init.data_type if zp_init is not None else None
        if dqs and all(d.op_type == "DequantizeLinear" for d in dqs) and zp_type == TensorProto.UINT8:
            scale_name, zp_name = "preprocess_u8_scale", "preprocess_u8_zero_point"
            g.initializer.extend([
                numpy_helper.from_array(np.array(1.0 / 255.0, dtype=np.float32), scale_name),
                numpy_helper.from_array(np.array(0, dtype=np.uint8), zp_name),
            ])
            nodes = [helper.make_node("Transpose", [INPUT_NAME], ["preprocess_nchw_u8"], perm=[0, 3, 1, 2], name="/preprocess/Transpose")]
            for k, d in enumerate(dqs):
                nodes.append(helper.make_node(
                    "DequantizeLinear", ["preprocess_nchw_u8", scale_name, zp_name], list(d.output),
                    name=f"/preprocess/DequantizeLinear{'' if k == 0 else k}",
                ))
            drop = {id(q)} | {id(d) for d in dqs}
            rest = [nd for nd in g.node if id(nd) not in drop]
            del g.node[:]
            g.node.extend(nodes + rest)
            folded = True
    if not folded:
        for nd in consumers:
            for k, name in enumerate(nd.input):
                if name == INPUT_NAME:
                    nd.input[k] = inner
        g.initializer.append(numpy_helper.from_array(np.array(1.0 / 255.0, dtype=np.float32), "preprocess_scale"))
        pre = [
            helper.make_node("Cast", [INPUT_NAME], ["preprocess_f32"], to=TensorProto.FLOAT, name="/preprocess/Cast"),
            helper.make_node("Mul", ["preprocess_f32", "preprocess_scale"], ["preprocess_scaled"], name="/preprocess/Mul"),
            helper.make_node("Transpose", ["preprocess_scaled"], [inner], perm=[0, 3, 1, 2], name="/preprocess/Transpose"),
        ]
        rest = list(g.node)
        del g.node[:]
        g.node.extend(pre + rest)
    new_inp = helper.make_tensor_value_info(INPUT_NAME, TensorProto.UINT8, [n, h, w, c])
    idx = list(g.input).index(inp)
    g.input.remove(inp)
    g.input.insert(idx, new_inp)
    # Drop stale value_info for the old input name, and initializers nothing reads any more.
    for vi in list(g.value_info):
        if vi.name == INPUT_NAME:
            g.value_info.remove(vi)
    used = {i for nd in g.node for i in nd.input}
    inits = [t for t in g.initializer if t.name in used]
    del g.initializer[:]
    g.initializer.extend(inits)
    onnx.checker.check_model(m)
    return m


def detach_image_input(proto):
    """The float-input core of an FP32 graph made by :func:`attach_image_input` (its
    ``Cast -> Mul(1/255) -> Transpose`` preamble removed, the input float (1, 3, H, W) again); a
    graph that already takes float NCHW is returned as a copy. Returns a new ModelProto."""
    import onnx
    from onnx import TensorProto, helper

    m = copy.deepcopy(proto)
    g = m.graph
    inp = next(v for v in g.input if v.name == INPUT_NAME)
    if inp.type.tensor_type.elem_type == TensorProto.FLOAT:
        return m
    pre = [nd for nd in g.node if nd.name.startswith("/preprocess/")]
    if [nd.op_type for nd in pre] != ["Cast", "Mul", "Transpose"]:
        raise ValueError("the graph's uint8 input is not attach_image_input's Cast -> Mul -> Transpose (an INT8 graph?)")
    inner = pre[-1].output[0]
    n, h, w, c = [d.dim_value for d in inp.type.tensor_type.shape.dim]
    for nd in pre:
        g.node.remove(nd)
    for nd in g.node:
        for k, name in enumerate(nd.input):
            if name == inner:
                nd.input[k] = INPUT_NAME
    idx = list(g.input).index(inp)
    g.input.remove(inp)
    g.input.insert(idx, helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, [n, c, h, w]))
    used = {i for nd in g.node for i in nd.input}
    inits = [t for t in g.initializer if t.name in used]
    del g.initializer[:]
    g.initializer.extend(inits)
    onnx.checker.check_model(m)
    return m


def save_onnx(proto, path: str | os.PathLike) -> None:
    """Write atomically (temp file in the same folder, then rename)."""
    import onnx

    from earlap.atomic import atomic_path

    with atomic_path(path, suffix=".onnx") as tmp:
        onnx.save(proto, str(tmp))


def full_check(path: str | os.PathLike) -> None:
    """``onnx.checker`` full check (with strict shape inference) of a saved graph."""
    import onnx

    onnx.checker.check_model(str(path), full_check=True)


def ort_session(path_or_bytes, threads: int = 2, options: dict | None = None, optimization: str = "all"):
    """A CPU session with the robot's session options (``edge.backends.ort.session_options``);
    ``optimization="disable"`` runs Q/DQ nodes as float arithmetic, unfused: what a QDQ graph means,
    independent of the CPU's integer kernels (the reference for a form that may saturate here)."""
    import onnxruntime as ort

    from edge.backends.ort import session_options

    so = session_options(int(threads), spinning=False, optimization=optimization)
    for k, v in (options or {}).items():
        so.add_session_config_entry(k, str(v))
    src = str(path_or_bytes) if isinstance(path_or_bytes, (str, os.PathLike)) else path_or_bytes
    return ort.InferenceSession(src, so, providers=["CPUExecutionProvider"])


def to_graph_input(images_bgr_u8: np.ndarray, input_format: str, channels: str) -> np.ndarray:
    """Letterboxed uint8 BGR images (B, H, W, 3) -> what a graph with this input format takes."""
    x = images_bgr_u8
    if channels == "rgb":
        x = x[..., ::-1]
    if input_format == "uint8_nhwc":
        return np.ascontiguousarray(x)
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2), dtype=np.float32) / np.float32(255.0)


def compare_with_torch(model, onnx_path, imgsz, input_format: str, channels: str, seed: int = 0, threads: int = 2) -> dict:
    """Run torch (the unfused caller's model, eval) and onnxruntime on the same random letterboxed
    image; return max abs diffs: ``scores`` (obj + classes), ``boxes`` (pixels) and ``boxes_rel``."""
    import torch

    w, h = imgsz
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, size=(1, h, w, 3), dtype=np.uint8)  # BGR
    m = copy.deepcopy(model).float().eval()
    m.export = True
    with torch.no_grad():
        ref = m(torch.from_numpy(to_graph_input(img, "float32_nchw", "rgb"))).numpy()
    sess = ort_session(onnx_path, threads=threads)
    out = sess.run(None, {INPUT_NAME: to_graph_input(img, input_format, channels)})[0]
    if out.shape != ref.shape:
        raise AssertionError(f"onnx output shape {out.shape} != torch {ref.shape}")
    d = np.abs(out.astype(np.float64) - ref.astype(np.float64))
    return {
        "scores": float(d[..., 4:].max()),
        "boxes": float(d[..., :4].max()),
        "boxes_rel": float((d[..., :4] / np.maximum(1.0, np.abs(ref[..., :4]))).max()),
    }


def export_fp32(model, path, imgsz, *, image_input: bool = False, channels: str = "rgb", opset: int = DEFAULT_OPSET,
                exporter: str = "torchscript", extra_metadata: dict | None = None, check: bool = True, tol: float = 1e-4) -> dict:
    """Export ``model`` as the FP32 graph at ``path``; returns ``{"core": ModelProto (float input),
    "diff": {...}, "input_format": ...}``. Raises AssertionError if onnxruntime and torch differ by
    more than ``tol`` (scores absolute, boxes relative to max(1, |value|))."""
    if opset < 17:
        raise UserError(f"opset {opset}: the export needs opset >= 17")
    imgsz = check_imgsz(model, imgsz)
    prepared = prepare_for_export(model, channels)
    core = export_core(prepared, imgsz, opset=opset, exporter=exporter)
    input_format = "uint8_nhwc" if image_input else "float32_nchw"
    graph = attach_image_input(core) if image_input else copy.deepcopy(core)
    set_metadata(core, metadata(model, imgsz, "float32_nchw", channels, extra_metadata))
    set_metadata(graph, metadata(model, imgsz, input_format, channels, extra_metadata))
    save_onnx(graph, path)
    result = {"core": core, "input_format": input_format, "channels": channels, "imgsz": imgsz}
    if check:
        full_check(path)
        diff = compare_with_torch(model, path, imgsz, input_format, channels)
        result["diff"] = diff
        if diff["scores"] > tol or diff["boxes_rel"] > tol:
            raise AssertionError(f"onnxruntime differs from torch: {diff} (tolerance {tol})")
    return result
