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
# six frames of the demo data set's test split (edge-models synth --seed 1; never trained or
# calibrated on, thresholds not fitted on them), the ones with the most labelled artifacts
HELDOUT = sorted((ROOT / "tests" / "fixtures" / "heldout").glob("test_*.jpg"))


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
    import torch
    import models
    from edge.artifacts import NAMES

    m = models.load_model(WEIGHTS)
    assert m.nc == 7 and tuple(m.names) == NAMES and m.act == "silu"
    m.eval()
    with torch.no_grad():
        y = m(torch.zeros(1, 3, 192, 320))
    y = y[0] if isinstance(y, (tuple, list)) else y
    assert y.shape[-1] == 12 and torch.isfinite(y).all()


def test_demo_model_test_split_figures_are_of_the_committed_model():
    """The README's demo-model table is generated from this file: it must be the evaluation of the
    committed checkpoint, on the test split, at the size the model runs."""
    from edge.bundle import sha256_file

    d = json.loads((ROOT / "models" / "weights" / "demo-yolov5n.test.json").read_text())
    assert d["provenance"]["weights"]["sha256"] == sha256_file(WEIGHTS), "re-run edge-models eval --split test on the new model"
    assert d["settings"]["split"] == "test" and d["settings"]["imgsz"] == [1280, 768] and d["n_images"] >= 400
    per = d["per_class"]
    from edge.artifacts import NAMES

    assert tuple(per) == NAMES
    assert sum(c["n_labels"] for c in per.values()) > 0 and 0.0 < d["map50"] <= 1.0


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
    import onnx
    from export.lint import lint_model

    g = onnx.load(str(BUNDLE / "int8_tensorrt.onnx"))
    assert lint_model(g, trt_version="8.5") == []


def test_demo_bundle_is_a_ladder_of_labelled_graphs():
    """The ladder a slower CPU falls back on: four input sizes, each with its fp32 graph and the
    cpu forms for CPUs with and without VNNI, every graph's val accuracy recorded at export; and
    every graph again at batch 5 (the daemon's batch plan: five cameras in one run)."""
    from edge.bundle import load_bundle

    b = load_bundle(BUNDLE)
    rungs = b.rungs()
    assert rungs == [(1280, 768), (960, 576), (640, 384), (512, 320)]
    for key, g in b.info.graphs.items():
        if g.batch == 1:
            five = b.info.graphs.get(f"{key}_b5")
            assert five is not None and five.batch == 5 and five.form == g.form, key
            assert five.accuracy.measured_on == key and five.accuracy.per_image_max_rel_diff is not None
    for size in rungs:
        forms = {g.form: g for g in b.graphs_at(size).values() if g.target in ("cpu", "reference")}
        assert {"fp32", "u8s8", "u8s8_rr"} <= set(forms), size
        assert "avx2" in forms["u8s8_rr"].isa and "avx2" not in forms["u8s8"].isa
        for g in b.graphs_at(size).values():
            assert g.accuracy is not None and g.accuracy.split == "val" and set(g.thresholds) == set(b.names)
    # the smallest rung needs about a quarter of the main rung's compute: the one a CPU 3-4x slower
    # than the build machine can run 5 cameras x 5 Hz on
    assert rungs[-1][0] * rungs[-1][1] * 4 <= rungs[0][0] * rungs[0][1]
    assert b.info.files["weights"].file == "weights.bin"


def test_demo_bundle_int8_graphs_detect_what_fp32_detects():
    """Every INT8 cpu graph against its rung's fp32 graph on seven held-out frames with artifacts
    (~35 objects; one frame's handful of detections is too few for a 0.9 recall gate: one of two
    overlapping boxes decides it), with edge-export verify's gates. A form that is not exact on
    this CPU (U8S8 without VNNI) is run as its Q/DQ reference: what a CPU it is right for computes."""
    from edge.bundle import load_bundle
    from edge.isa import exact_forms, host_isa
    from edge.letterbox import letterbox
    from export.onnx_export import ort_session
    from export.verify import MAX_SCORE_DIFF, compare_detections, detections_of

    b = load_bundle(BUNDLE)
    imgs = [cv2.imread(str(p)) for p in [FRAME, *HELDOUT]]
    assert all(im is not None for im in imgs) and len(imgs) == 7
    exact = set(exact_forms(host_isa()))
    checked = 0
    for size in b.rungs():
        graphs = {k: g for k, g in b.graphs_at(size).items() if g.batch == 1}  # batch-5 twins: below
        ref_key = next(k for k, g in graphs.items() if g.target == "reference")
        lbs = [letterbox(im, *size) for im in imgs]
        thr = np.array([graphs[ref_key].thresholds.get(n, 0.25) for n in b.names], np.float32)
        low = np.clip(thr - MAX_SCORE_DIFF, 0, 1)

        def dets(key):
            g = graphs[key]
            opt = "all" if g.precision == "fp32" or g.form in exact else "disable"
            sess = ort_session(b.path(g), threads=1, optimization=opt)
            ys = [sess.run(None, {"images": lb[None]})[0][0] for lb, _ in lbs]
            return detections_of(ys, low, [geom for _, geom in lbs], b.info.nms.iou, b.info.nms.max_det)

        ref = dets(ref_key)
        for key, g in graphs.items():
            if g.target != "cpu":
                continue
            c = compare_detections(ref, dets(key), thr)
            assert c.ref >= 10, (size, c)  # enough confident detections for the gates to mean something (512x320: 11)
            assert c.failures() == [], (key, c)
            checked += 1
    assert checked == 2 * len(b.rungs())


def test_demo_bundle_batch5_graphs_compute_their_batch1_graphs_per_image():
    """Each shipped batch-5 graph on five different held-out frames at once gives, image by image,
    what its batch-1 graph gives on that frame alone (up to float32 reassociation in the batched
    kernels: 1e-4 of the output's magnitude; a graph that mixed images up or broadcast one image's
    result would be off by the difference between frames, O(1) of the magnitude)."""
    from edge.bundle import load_bundle
    from edge.isa import exact_forms, host_isa
    from edge.letterbox import letterbox
    from export.onnx_export import ort_session

    b = load_bundle(BUNDLE)
    imgs = [cv2.imread(str(p)) for p in HELDOUT[:5]]
    exact = set(exact_forms(host_isa()))
    checked = 0
    for key, g5 in b.info.graphs.items():
        if g5.batch != 5 or g5.target == "tensorrt":  # tensorrt: Q/DQ as float, 10x slower here; same export path
            continue
        g1 = b.info.graphs[g5.accuracy.measured_on]
        if g1.form not in exact and g1.precision != "fp32":
            continue  # U8S8 without VNNI: not exact on this CPU (test_..._detect_what_fp32_detects runs its reference)
        x = np.stack([letterbox(im, g5.width, g5.height)[0] for im in imgs])
        y5 = ort_session(b.path(g5), threads=1).run(None, {"images": x})[0]
        s1 = ort_session(b.path(g1), threads=1)
        y1 = np.concatenate([s1.run(None, {"images": x[i:i + 1]})[0] for i in range(5)])
        assert y5.shape == y1.shape and y5.shape[0] == 5
        scale = np.abs(y1).max(axis=(1, 2), keepdims=True)
        assert np.abs(y5 - y1).max() <= 1e-4 * scale.max(), key
        assert np.abs(y1[0] - y1[1]).max() > 1e-2 * scale.max()  # the frames differ: a mix-up would show
        checked += 1
    assert checked >= len(b.rungs())


def test_demo_bundle_detects_the_labelled_artifacts_in_int8_as_in_fp32():
    """The graph the Detector's cpu target picks for this CPU finds, with the FP32 graph's per-class
    thresholds, exactly the labelled artifacts the FP32 graph finds (the arithmetic: INT8 keeps
    what FP32 sees); with its own t_l (fitted per graph on val, so they differ by a few hundredths:
    backpack 0.17 for fp32, 0.25 for the rebuilt bundle's u8s8 graph) it may lose one borderline
    detection, never more."""
    from edge.detector import Detector

    img = cv2.imread(str(FRAME))
    assert img is not None and img.shape == (800, 1280, 3)
    gt = _gt_boxes(1280, 800)

    def hits(target, thresholds=None):
        det = Detector(BUNDLE, target=target, threads=1, thresholds=thresholds)
        d = det.detect(img)[0]
        used = dict(zip(det.names, det.thresholds.tolist()))
        det.close()
        found = set()
        for i, (c, box) in enumerate(gt):
            for k in range(len(d.scores)):
                if int(d.classes[k]) == c and _iou(d.boxes[k], box) >= 0.5:
                    found.add(i)
        return found, used

    ref, ref_thr = hits("reference")
    # the frame was chosen because the FP32 graph finds its artifacts
    assert ref == set(range(len(gt)))
    same_thr, _ = hits("cpu", ref_thr)
    assert same_thr == ref
    own, _ = hits("cpu")
    assert len(own) >= len(gt) - 1 and own <= ref


def test_evaluation_scores_what_the_robots_detector_keeps():
    """models.evaluate (the mAP of every accuracy table) and the robot's Detector, on the same
    held-out frames through the same fp32 graph, give the same detections and the same mAP: the
    evaluation runs the robot's decode, candidate cap and NMS (edge.postprocess), only with its
    thresholds at the mAP floor instead of t_l."""
    from edge.bundle import load_bundle
    from edge.detector import Detector
    from export.onnx_export import ort_session
    from models.data import YoloDataset
    from models.evaluate import predict_dataset, score

    b = load_bundle(BUNDLE)
    graphs = b.graphs_at((1280, 768))
    key = next(k for k, g in graphs.items() if g.target == "reference")
    floor, iou, max_det = 0.001, b.info.nms.iou, b.info.nms.max_det
    files = [str(p) for p in [FRAME, *HELDOUT[:3]]]  # ~20 labelled objects: enough, and a quarter of the time
    ds = YoloDataset(files, len(b.names), (1280, 768), source="heldout")
    sess = ort_session(b.path(graphs[key]), threads=2)
    gts_e, dets_e, _ = predict_dataset(lambda x: np.concatenate([sess.run(None, {"images": im[None]})[0] for im in x]),
                                       ds, batch=1, workers=1, conf=floor, iou=iou, max_det=max_det,
                                       input_format="uint8_nhwc_bgr", progress=False)
    ev = score(gts_e, dets_e, list(b.names), thresholds=False)
    det = Detector(BUNDLE, target="reference", threads=2, thresholds=np.full(len(b.names), floor, np.float32),
                   iou=iou, max_det=max_det, multi_label=True, warmup=False)
    try:
        gts, dets = [], []
        for i, f in enumerate(files):
            img = cv2.imread(f)
            h, w = img.shape[:2]
            lb = ds.labels[i]
            gts.append(np.column_stack([lb[:, 0], (lb[:, 1] - lb[:, 3] / 2) * w, (lb[:, 2] - lb[:, 4] / 2) * h,
                                        (lb[:, 1] + lb[:, 3] / 2) * w, (lb[:, 2] + lb[:, 4] / 2) * h]))
            d = det.detect(img)[0]
            dets.append(np.column_stack([d.boxes, d.scores, d.classes]).astype(np.float32))
    finally:
        det.close()
    robot = score(gts, dets, list(b.names), thresholds=False)
    assert sum(len(g) for g in gts) >= 15 and sum(len(d) for d in dets) >= 30
    for ge, de, g, d in zip(gts_e, dets_e, gts, dets):  # the same detections, to float rounding of the
        np.testing.assert_allclose(ge, g, atol=1e-3)      # letterbox's inverse (source pixels) ...
        de, d = de[de[:, 4] >= 0.005], d[d[:, 4] >= 0.005]  # ... and of a score at the 0.001 floor
        assert len(de) == len(d)
        np.testing.assert_array_equal(de[:, 5], d[:, 5])
        np.testing.assert_allclose(de[:, 4], d[:, 4], atol=1e-6)
        np.testing.assert_allclose(de[:, :4], d[:, :4], atol=1e-2)
    assert ev.map50 > 0.3  # the frames have artifacts the model finds: the comparison means something
    # boxes agree to 0.01 px: mAP50 exactly, mAP50-95 (IoU steps of 0.05) to 1e-5
    assert robot.map50 == pytest.approx(ev.map50, abs=1e-9) and robot.map == pytest.approx(ev.map, abs=1e-5)
