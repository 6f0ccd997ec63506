"""Fixtures for the daemon, source and config tests: a small rig, a fixture bundle, a config.

* ``small_rig(dir)``: the five D455 cameras of calib/rigs/d455x5.yaml scaled to 320x200 and a
  16 x 512 LiDAR (the same extrinsics), written as a rig file.
* ``fixture_bundle(dir)``: a hand-made ONNX graph (onnx.helper) at 320x192 whose output is a
  constant table with a few confident boxes (so f1..f4 have something to do), plus (unless
  ``conv_channels=0``) a throw-away convolution over the input so a run costs a few milliseconds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import yaml
from onnx import TensorProto, helper, numpy_helper

from calib import load_rig, save_rig
from calib.rig import Camera, Lidar, Rig
from edge.artifacts import NAMES
from edge.bundle import file_entry, write_bundle_json
from edge.graphselect import expected_anchor_count

ROOT = Path(__file__).resolve().parents[2]
STRIDES = [8, 16, 32]
ANCHORS = [[[10, 13], [16, 30], [33, 23]], [[30, 61], [62, 45], [59, 119]], [[116, 90], [156, 198], [373, 326]]]
W, H = 320, 192


def small_rig(dirpath: Path, width: int = 320, height: int = 200) -> Path:
    rig = load_rig(ROOT / "calib" / "rigs" / "d455x5.yaml")
    cams = [Camera(c.name, c.model.scaled(width, height), c.T_base_camera, c.topic) for c in rig.cameras.values()]
    L = rig.lidar
    small = Rig(cams, Lidar(L.name, L.T_base_lidar, 16, 512, L.vfov_deg, L.range_m, L.min_range_m, L.topic), "small")
    path = Path(dirpath) / "small_rig.yaml"
    save_rig(small, path)
    return path


def _const(rows: int, boxes) -> np.ndarray:
    no = 5 + len(NAMES)
    c = np.zeros((rows, no), np.float32)
    c[:, 0:4] = [4, 4, 8, 8]
    for i, (cx, cy, bw, bh, obj, cls) in enumerate(boxes):
        c[i * 97, :5] = [cx, cy, bw, bh, obj]
        c[i * 97, 5 + cls] = 1.0
    return c


def _fixture_graph(path: Path, width: int, height: int, boxes, conv_channels: int, batch: int = 1) -> None:
    rows = expected_anchor_count(width, height, STRIDES, ANCHORS)
    const = _const(rows, boxes)
    rng = np.random.default_rng(0)
    inits = [
        numpy_helper.from_array(const[None], "C"),
        numpy_helper.from_array(np.array(1e-12, np.float32), "eps"),
        numpy_helper.from_array(np.array([-1, 1, 1], np.int64), "per_image"),
    ]
    nodes = []
    feat = "images"
    if conv_channels > 0:
        inits.append(numpy_helper.from_array(rng.normal(0, 0.1, (conv_channels, 3, 5, 5)).astype(np.float32), "Wc"))
        nodes.append(helper.make_node("Conv", ["images", "Wc"], ["feat"], pads=[2, 2, 2, 2]))
        feat = "feat"
    nodes += [  # per image a mean (N, 1, 1), so the output has the input's batch
        helper.make_node("ReduceMean", [feat], ["m4"], axes=[1, 2, 3], keepdims=1),
        helper.make_node("Reshape", ["m4", "per_image"], ["m"]),
        helper.make_node("Mul", ["m", "eps"], ["tiny"]),
        helper.make_node("Add", ["C", "tiny"], ["output"]),
    ]
    inp = helper.make_tensor_value_info("images", TensorProto.FLOAT, [batch, 3, height, width])
    out = helper.make_tensor_value_info("output", TensorProto.FLOAT, [batch, rows, 5 + len(NAMES)])
    model = helper.make_model(helper.make_graph(nodes, "fixture", [inp], [out], inits),
                              opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, path)


def fixture_bundle(dirpath: Path, boxes=None, conv_channels: int = 16, name: str = "bundle",
                   ladder: tuple = (), batches: tuple = ()) -> Path:
    """A bundle whose graph returns ``boxes`` [(cx, cy, w, h, obj, cls)] in input pixels for any image.
    ``ladder``: smaller rungs ``(width, height)``, each a graph ``fp32_WxH`` with the boxes scaled to
    it (val mAP50 recorded: 0.5 at the top, 0.01 less per rung down). ``batches``: static batch
    sizes > 1 of extra graphs at every rung (``fp32_b5``, ``fp32_WxH_b5``)."""
    root = Path(dirpath) / name
    root.mkdir(parents=True, exist_ok=True)
    boxes = boxes if boxes is not None else [(160, 96, 40, 40, 0.9, 3), (60, 120, 30, 50, 0.8, 0)]
    graphs = {}
    for i, (w, h) in enumerate([(W, H), *ladder]):
        scaled = [(cx * w / W, cy * h / H, bw * w / W, bh * h / H, obj, cls) for cx, cy, bw, bh, obj, cls in boxes]
        for b in (1, *batches):
            key = ("fp32" if i == 0 else f"fp32_{w}x{h}") + (f"_b{b}" if b > 1 else "")
            fname = key + ".onnx"
            _fixture_graph(root / fname, w, h, scaled, conv_channels, b)
            entry = {**file_entry(root, fname), "target": "reference", "precision": "fp32", "input_format": "float32_nchw",
                     "channels": "rgb", "batch": b}
            if ladder or batches:
                entry |= {"width": w, "height": h, "accuracy": {"split": "val", "images": 1, "map50": 0.5 - 0.01 * i,
                                                                "map50_95": 0.25}}
            graphs[key] = entry
    write_bundle_json(root, {
        "created_utc": "2024-01-01T00:00:00Z",
        "tool_version": "test",
        "model": {"cfg": "fixture", "nc": len(NAMES), "names": list(NAMES), "strides": STRIDES, "anchors_px": ANCHORS,
                  "act": "relu", "params": 0, "gmacs": 0.0},
        "input": {"width": W, "height": H},
        "graphs": graphs,
        "thresholds": {n: 0.25 for n in NAMES},
    })
    return root


def daemon_config(dirpath: Path, rig: Path, bundle: Path, cache: Path, **over) -> Path:
    """A daemon.yaml for the small rig + fixture bundle + a short synthetic route."""
    cfg = {
        "version": 1,
        "robot_id": "test",
        "rig": str(rig),
        "bundle": str(bundle),
        "mode": "strict",
        # 2 Hz: a plan that stays feasible even when the shared test machine stalls for a moment
        "rate": {"hz": 2.0},
        "detector": {"threads": 1},
        "sources": [{
            "kind": "synthetic", "seed": 3, "route": {"length_m": 4.0, "duration_s": 6.0, "turn_deg_s": 180.0},
            "world": {"n_artifacts": 4, "n_distractors": 2}, "cache_dir": str(cache), "workers": 1,
        }],
        "filters": {"color": {"enabled": False}},
        "metrics": {"port": 0},
        "status": {"enabled": False},
    }
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(cfg.get(k), dict):
            cfg[k] = {**cfg[k], **v}
        else:
            cfg[k] = v
    path = Path(dirpath) / "daemon.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return path
