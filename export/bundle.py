"""Writing a bundle's ``bundle.json`` (the schema lives in :mod:`edge.bundle`, which the robot reads).

Graph keys (= targets): ``reference`` (the FP32 graph ``fp32.onnx``, also the TensorRT implicit-INT8 input),
``cpu`` (INT8 for onnxruntime on x86) and ``tensorrt`` (INT8 Q/DQ for TensorRT).
"""

from __future__ import annotations

import datetime
from typing import Any

from edge.bundle import BundleInfo, file_entry, write_bundle_json

GRAPH_FILES = {"reference": "fp32.onnx", "cpu": "int8_cpu.onnx", "tensorrt": "int8_tensorrt.onnx"}


def graph_entry(root, key: str, *, input_format: str, channels: str, quantization: dict | None = None,
                fp32_layers: list[str] | None = None) -> dict[str, Any]:
    rel = GRAPH_FILES[key]
    e = file_entry(root, rel)
    e.update({
        "target": key,
        "precision": "fp32" if key == "reference" else "int8",
        "input_format": input_format,
        "channels": channels,
        "input_name": "images",
        "output_name": "output",
        "batch": 1,
        "quantization": dict(quantization or {}),
        "fp32_layers": list(fp32_layers or []),
    })
    return e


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


def write(root, *, model: dict, imgsz, graphs: dict, thresholds: dict[str, float], files: dict[str, str],
          provenance: dict, stages: list[dict], tool_version: str, nms: dict | None = None) -> BundleInfo:
    """Hash ``files`` (key -> path relative to ``root``), validate everything, write ``bundle.json``."""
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
    return write_bundle_json(root, data)
