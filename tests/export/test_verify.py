"""edge-export verify's detection comparison catches broken graphs: the demo bundle's fp32 graph on a
held-out synthetic frame with artifacts, against three broken copies of itself."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
from onnx import helper, numpy_helper

from edge.bundle import load_bundle
from edge.letterbox import letterbox
from export.onnx_export import ort_session
from export.verify import MAX_SCORE_DIFF, compare_detections, detections_of

ROOT = Path(__file__).resolve().parents[2]
BUNDLE = ROOT / "edge" / "bundles" / "demo"
FRAME = ROOT / "tests" / "fixtures" / "demo_frame.jpg"


def _wrapped(proto, make_nodes, inits):
    """``proto`` with its output renamed to ``raw`` and ``make_nodes('raw') -> output`` appended."""
    m = onnx.ModelProto()
    m.CopyFrom(proto)
    out = m.graph.output[0].name
    for n in m.graph.node:
        for k, o in enumerate(n.output):
            if o == out:
                n.output[k] = "raw"
    m.graph.node.extend(make_nodes("raw", out))
    m.graph.initializer.extend(inits)
    return m


@pytest.fixture(scope="module")
def outputs():
    b = load_bundle(BUNDLE)
    g = b.info.graphs["reference"]
    w, h = b.size(g)
    img = cv2.imread(str(FRAME))
    lb, geom = letterbox(img, w, h)
    x = lb[None]
    proto = onnx.load(str(b.path(g)))  # with its external weights, if any
    nc = b.info.model.nc
    perm = np.r_[0:5, 5 + np.roll(np.arange(nc), 3)].astype(np.int64)  # class channels shuffled
    scale = np.ones(5 + nc, np.float32)
    scale[:4] = 1.1  # boxes 10 % off in position and size (a wrong input scale)
    sized = np.ones(5 + nc, np.float32)
    sized[2:4] = 1.1  # boxes 10 % too large, centres right: IoU 1 / 1.21 = 0.83
    broken = {
        "zero": _wrapped(proto, lambda i, o: [helper.make_node("Mul", [i, "zero_k"], [o])],
                         [numpy_helper.from_array(np.zeros(1, np.float32), "zero_k")]),
        "shuffled": _wrapped(proto, lambda i, o: [helper.make_node("Gather", [i, "perm_k"], [o], axis=2)],
                             [numpy_helper.from_array(perm, "perm_k")]),
        "scaled": _wrapped(proto, lambda i, o: [helper.make_node("Mul", [i, "scale_k"], [o])],
                           [numpy_helper.from_array(scale, "scale_k")]),
        "sized": _wrapped(proto, lambda i, o: [helper.make_node("Mul", [i, "size_k"], [o])],
                          [numpy_helper.from_array(sized, "size_k")]),
    }
    outs = {"reference": ort_session(b.path(g), threads=1).run(None, {"images": x})[0][0]}
    for k, m in broken.items():
        outs[k] = ort_session(m.SerializeToString(), threads=1).run(None, {"images": x})[0][0]
    thr = np.array([b.info.thresholds.get(n, 0.25) for n in b.info.model.names], np.float32)
    low = np.clip(thr - MAX_SCORE_DIFF, 0, 1)
    dets = {k: detections_of([o], low, [geom], b.info.nms.iou, b.info.nms.max_det) for k, o in outs.items()}
    return dets, thr


def test_the_reference_matches_itself_and_the_frame_has_confident_detections(outputs):
    dets, thr = outputs
    c = compare_detections(dets["reference"], dets["reference"], thr)
    assert c.ref >= 3 and c.recall == c.precision == 1.0 and c.median_iou == 1.0 and c.score_diff == 0.0
    assert c.failures() == []


@pytest.mark.parametrize("kind,why", [("zero", "recall"), ("shuffled", "recall"), ("scaled", "recall"),
                                      ("sized", "median IoU")])
def test_a_broken_graph_fails_the_gates(outputs, kind, why):
    dets, thr = outputs
    c = compare_detections(dets["reference"], dets[kind], thr)
    bad = c.failures()
    assert any(f.startswith(why) for f in bad), (kind, c, bad)
    if kind == "sized":
        assert c.recall == 1.0 and c.median_iou == pytest.approx(1 / 1.21, abs=0.02)


def test_near_threshold_detections_may_differ_without_failing():
    thr = np.array([0.3, 0.3])
    box = np.array([[10.0, 10.0, 50.0, 50.0]])
    ref = [(box, np.array([0.9]), np.array([0])), (box, np.array([0.32]), np.array([1]))]
    # the graph's second frame lost a detection 0.02 above its threshold, and found one 0.04 above
    test = [(box + 0.5, np.array([0.88]), np.array([0])), (box + 100, np.array([0.34]), np.array([0]))]
    c = compare_detections(ref, test, thr)
    assert (c.ref, c.test, c.ref_matched) == (1, 1, 1) and c.failures() == []
    # a confident detection that is lost is a failure
    c = compare_detections(ref, [(np.zeros((0, 4)), np.zeros(0), np.zeros(0, int)), test[1]], thr)
    assert c.recall == 0.0 and c.failures()[0].startswith("recall")
    with pytest.raises(ValueError):
        compare_detections(ref, test[:1], thr)
