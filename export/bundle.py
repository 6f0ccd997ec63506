"""Writing a bundle's ``bundle.json`` (the schema lives in :mod:`edge.bundle`, which the robot reads).

Graph keys and files, per rung of the ladder (the main input size has no suffix, another rung the
suffix ``_WxH``)::

    reference[_WxH]        fp32[_WxH].onnx               FP32 (also TensorRT's implicit-INT8 input)
    cpu[_WxH]              int8_cpu[_WxH].onnx           INT8 U8S8 for onnxruntime on CPUs with VNNI / ARM64
    cpu_FORM[_WxH]         int8_cpu_FORM[_WxH].onnx      another INT8 cpu form (u8s8_rr, u8u8, s8s8)
    tensorrt               int8_tensorrt.onnx            INT8 Q/DQ for TensorRT (main size only)

:func:`share_weights` stores the weights that several graphs have in common (the same model at
several sizes) once, in ``weights.bin``, as ONNX external data.
"""

from __future__ import annotations

import datetime
import hashlib
from pathlib import Path
from typing import Any

from edge.bundle import BundleInfo, file_entry, write_bundle_json

GRAPH_FILES = {"reference": "fp32.onnx", "cpu": "int8_cpu.onnx", "tensorrt": "int8_tensorrt.onnx"}
WEIGHTS_FILE = "weights.bin"


def rung_suffix(size, main) -> str:
    return "" if tuple(size) == tuple(main) else f"_{size[0]}x{size[1]}"


def graph_key(target: str, form: str | None, size, main) -> tuple[str, str]:
    """(bundle key, file name) of a graph."""
    sfx = rung_suffix(size, main)
    if target == "cpu" and form not in (None, "u8s8"):
        return f"cpu_{form}{sfx}", f"int8_cpu_{form}{sfx}.onnx"
    stem = GRAPH_FILES[target][: -len(".onnx")]
    return f"{target}{sfx}", f"{stem}{sfx}.onnx"


def graph_entry(root, key: str, *, input_format: str, channels: str, quantization: dict | None = None,
                fp32_layers: list[str] | None = None, file: str | None = None, target: str | None = None,
                size=None, form: str | None = None, isa: list[str] | None = None, accuracy: dict | None = None,
                thresholds: dict[str, float] | None = None, report: dict | None = None) -> dict[str, Any]:
    target = target or key
    rel = file or GRAPH_FILES[key]
    e = file_entry(root, rel)
    e.update({
        "target": target,
        "precision": "fp32" if target == "reference" else "int8",
        "input_format": input_format,
        "channels": channels,
        "input_name": "images",
        "output_name": "output",
        "batch": 1,
        "quantization": dict(quantization or {}),
        "fp32_layers": list(fp32_layers or []),
    })
    if size is not None:
        e.update(width=int(size[0]), height=int(size[1]))
    if form is not None:
        e["form"] = form
    if isa:
        e["isa"] = list(isa)
    if accuracy is not None:
        e["accuracy"] = dict(accuracy)
    if thresholds:
        e["thresholds"] = {k: float(v) for k, v in thresholds.items()}
    if report is not None:
        e["report"] = dict(report)
    return e


def share_weights(root, files, weights_file: str = WEIGHTS_FILE, min_bytes: int = 4096, align: int = 64) -> dict:
    """Move the initializers of ``files`` (graphs in ``root``) that are at least ``min_bytes`` into
    one external-data file, each distinct tensor stored once (by content), and rewrite the graphs
    to point at it. Returns ``{"tensors", "bytes_before", "bytes_after"}``. The graphs are
    rewritten atomically; onnxruntime (and onnx.checker) read them with the file beside them."""
    import onnx

    from earlap.atomic import atomic_path

    root = Path(root)
    protos = {f: onnx.load(str(root / f), load_external_data=True) for f in files}
    before = sum((root / f).stat().st_size for f in files)
    offsets: dict[str, int] = {}
    blobs: list[bytes] = []
    size = 0
    for proto in protos.values():
        for t in proto.graph.initializer:
            raw = _raw(t)
            if raw is None or len(raw) < min_bytes:
                continue
            key = hashlib.sha256(bytes([t.data_type]) + repr(tuple(t.dims)).encode() + raw).hexdigest()
            if key not in offsets:
                pad = (-size) % align
                if pad:
                    blobs.append(b"\0" * pad)
                    size += pad
                offsets[key] = size
                blobs.append(raw)
                size += len(raw)
            t.ClearField("raw_data")
            for field in ("float_data", "int32_data", "int64_data", "double_data", "uint64_data", "string_data"):
                t.ClearField(field)
            del t.external_data[:]
            for k, v in (("location", weights_file), ("offset", str(offsets[key])), ("length", str(len(raw)))):
                entry = t.external_data.add()
                entry.key, entry.value = k, v
            t.data_location = onnx.TensorProto.EXTERNAL
    with atomic_path(root / weights_file, suffix=".bin") as tmp:
        with open(tmp, "wb") as f:
            for b in blobs:
                f.write(b)
    for name, proto in protos.items():
        with atomic_path(root / name, suffix=".onnx") as tmp:
            with open(tmp, "wb") as f:
                f.write(proto.SerializeToString())
    after = sum((root / f).stat().st_size for f in files) + (root / weights_file).stat().st_size
    return {"tensors": len(offsets), "bytes_before": before, "bytes_after": after}


def _raw(t) -> bytes | None:
    from onnx import numpy_helper

    if t.data_location == 1 or t.data_type == 8:  # EXTERNAL (loaded above: does not happen), STRING
        return None
    if t.HasField("raw_data"):
        return bytes(t.raw_data)
    arr = numpy_helper.to_array(t)
    return arr.tobytes() if arr.size else None


def model_info(model, params: int, gmacs: float) -> dict[str, Any]:
    det = model.model[-1]
    anchors_px = (det.anchors * det.stride.view(-1, 1, 1)).tolist()
    return {
        "cfg": str(model.cfg.get("name", "custom")),
        "nc": int(model.nc),
        "names": [str(n) for n in model.names],
        "strides": [int(s) for s in det.stride.tolist()],
        "anchors_px": [[[float(v) for v in a] for a in lvl] for lvl in anchors_px],
        "act": str(model.act),
        "params": int(params),
        "gmacs": float(gmacs),
    }


def tensorrt_section(dla_core: int | None, gpu_fallback: bool = True) -> dict[str, Any]:
    """bundle.json's ``tensorrt`` object: ``{"dla": null}`` (the GPU) or ``{"dla": {"core": N, "gpu_fallback": bool}}``."""
    return {"dla": None if dla_core is None else {"core": int(dla_core), "gpu_fallback": bool(gpu_fallback)}}


def write(root, *, model: dict, imgsz, graphs: dict, thresholds: dict[str, float], files: dict[str, str],
          provenance: dict, stages: list[dict], tool_version: str, nms: dict | None = None,
          selection: dict | None = None, tensorrt: dict | None = None) -> BundleInfo:
    """Hash ``files`` (key -> path relative to ``root``), validate everything, write ``bundle.json``.
    ``tensorrt``: how the Jetson builds the engines (``{"dla": {"core", "gpu_fallback"} or None}``)."""
    data = {
        "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "tool_version": tool_version,
        "model": model,
        "input": {"width": int(imgsz[0]), "height": int(imgsz[1]), "pad_value": 114, "interpolation": "linear"},
        "graphs": graphs,
        "thresholds": {k: float(v) for k, v in thresholds.items()},
        "files": {k: file_entry(root, rel) for k, rel in files.items()},
        "provenance": provenance,
        "stages": stages,
    }
    if nms:
        data["nms"] = nms
    if selection:
        data["selection"] = selection
    if tensorrt:
        data["tensorrt"] = tensorrt
    return write_bundle_json(root, data)
