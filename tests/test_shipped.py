"""The committed artifacts: the demo model and the demo bundle built from it.

They are what `make demo` and the README's figures run on, so a change that breaks loading them,
their hashes, or their agreement with each other fails here, not on the robot.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
WEIGHTS = ROOT / "models" / "weights" / "demo-yolov5n.pt"
BUNDLE = ROOT / "edge" / "bundles" / "demo"
FRAME = ROOT / "tests" / "fixtures" / "demo_frame.jpg"  # a held-out synthetic val frame (1280x800)
LABELS = ROOT / "tests" / "fixtures" / "demo_frame.txt"  # its YOLO labels


def _gt_boxes(w, h):
    rows = [line.split() for line in LABELS.read_text().splitlines() if line.strip()]
    out = []
    for r in rows:
        c, cx, cy, bw, bh = int(r[0]), *map(float, r[1:])
        out.append((c, np.array([(cx - bw / 2) * w, (cy - bh / 2) * h, (cx + bw / 2) * w, (cy + bh / 2) * h])))
    return out


def _iou(a, b):
    x1, y1, x2, y2 = max(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), min(a[3], b[3])
    inter = max(0.0, x2 - x1) * max(0.0, y2 - y1)
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def test_demo_model_loads_strictly_with_the_catalogue_names():
    torch = pytest.importorskip("torch")
    import models
    from edge.artifacts import NAMES

    m = models.load_model(WEIGHTS)
    assert m.nc == 7 and tuple(m.names) == NAMES and m.act == "silu"
    m.eval()
    with torch.no_grad():
        y = m(torch.zeros(1, 3, 192, 320))
    y = y[0] if isinstance(y, (tuple, list)) else y
    assert y.shape[-1] == 12 and torch.isfinite(y).all()


def test_demo_bundle_verifies_and_comes_from_the_demo_model():
    from edge.artifacts import NAMES
    from edge.bundle import load_bundle, sha256_file

    b = load_bundle(BUNDLE)  # schema and every file's sha256
    info = b.info
    assert {"reference", "cpu", "tensorrt"} <= set(info.graphs)
    assert tuple(info.model.names) == NAMES  # the daemon maps classes through the artifact catalogue
    assert set(info.thresholds) == set(info.model.names)
    assert info.input.width == 1280 and info.input.height == 768
    src = json.dumps(info.provenance)
    assert sha256_file(WEIGHTS) in src, "the bundle was not built from the committed demo model"


def test_demo_bundle_tensorrt_graph_passes_lint():
    onnx = pytest.importorskip("onnx")
    from export.lint import lint_model

    g = onnx.load(str(BUNDLE / "int8_tensorrt.onnx"))
    assert lint_model(g, trt_version="8.5") == []


def test_demo_bundle_detects_the_labelled_artifacts_in_int8_as_in_fp32():
    from edge.detector import Detector

    img = cv2.imread(str(FRAME))
    assert img is not None and img.shape == (800, 1280, 3)
    gt = _gt_boxes(1280, 800)
    found = {}
    for target in ("reference", "cpu"):
        det = Detector(BUNDLE, target=target, threads=1)
        d = det.detect(img)[0]
        det.close()
        hits = set()
        for i, (c, box) in enumerate(gt):
            for k in range(len(d.scores)):
                if int(d.classes[k]) == c and _iou(d.boxes[k], box) >= 0.5:
                    hits.add(i)
        found[target] = hits
    # the frame was chosen because the FP32 graph finds its artifacts; INT8 must find the same
    assert found["reference"] == set(range(len(gt)))
    assert found["cpu"] == found["reference"]
