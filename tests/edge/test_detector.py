"""edge.detector and its stages against independent references.

Bundles are built here: hand-made ONNX graphs (onnx.helper) whose output is known exactly, and,
once models.build_model exists, a real tiny YOLOv5 exported with torch.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from earlap.errors import UserError
from edge.backends.ort import TensorRTOptions, resolve_providers, session_options
from edge.bundle import file_entry, write_bundle_json
from edge.detector import Detector
from edge.graphselect import SPEED_TIE, expected_anchor_count
from edge.letterbox import letterbox_geometry
from edge.postprocess import candidates, nms, postprocess
from edge.preprocess import Preprocessor, hwc_to_chw_float
from edge.types import Detections, Frame, FrameError

NAMES = ["backpack", "drill", "extinguisher", "helmet", "cube", "rope", "survivor"]
NC = len(NAMES)
NO = 5 + NC
STRIDES = [8, 16, 32]
ANCHORS = [[[10, 13], [16, 30], [33, 23]], [[30, 61], [62, 45], [59, 119]], [[116, 90], [156, 198], [373, 326]]]


# --------------------------------------------------------------------------- fixtures: graphs and bundles


def rows_for(w, h):
    return expected_anchor_count(w, h, STRIDES, ANCHORS)


def make_graph(
    w: int,
    h: int,
    const: np.ndarray,
    *,
    batch: int = 1,
    input_format: str = "float32_nchw",
    channels: str = "rgb",
    weight: np.ndarray | None = None,
    input_name: str = "images",
    output_name: str = "output",
) -> onnx.ModelProto:
    """A graph whose output is ``const + (mean RGB of the image in [0,1]) @ weight`` reshaped to (B, rows, NO).

    The uint8 graph does cast, /255, NHWC->NCHW (and BGR->RGB when it takes BGR) inside, so every
    variant computes the same function of the image.
    """
    rows, no = const.shape
    weight = np.zeros((3, rows * no), np.float32) if weight is None else weight.astype(np.float32)
    inits = [
        numpy_helper.from_array(const.astype(np.float32)[None], "C"),
        numpy_helper.from_array(weight, "W"),
        numpy_helper.from_array(np.array([batch, 3], np.int64), "shape2"),
        numpy_helper.from_array(np.array([batch, rows, no], np.int64), "shape3"),
    ]
    nodes = []
    if input_format == "uint8_nhwc":
        inp = helper.make_tensor_value_info(input_name, TensorProto.UINT8, [batch, h, w, 3])
        inits.append(numpy_helper.from_array(np.array(255.0, np.float32), "k255"))
        nodes += [
            helper.make_node("Cast", [input_name], ["f"], to=TensorProto.FLOAT),
            helper.make_node("Div", ["f", "k255"], ["fs"]),
            helper.make_node("Transpose", ["fs"], ["chw"], perm=[0, 3, 1, 2]),
        ]
        x = "chw"
        if channels == "bgr":
            inits.append(numpy_helper.from_array(np.array([2, 1, 0], np.int64), "rev"))
            nodes.append(helper.make_node("Gather", ["chw", "rev"], ["rgb"], axis=1))
            x = "rgb"
    else:
        inp = helper.make_tensor_value_info(input_name, TensorProto.FLOAT, [batch, 3, h, w])
        x = input_name
    nodes += [
        helper.make_node("GlobalAveragePool", [x], ["pooled"]),
        helper.make_node("Reshape", ["pooled", "shape2"], ["p2"]),
        helper.make_node("MatMul", ["p2", "W"], ["m"]),
        helper.make_node("Reshape", ["m", "shape3"], ["m3"]),
        helper.make_node("Add", ["m3", "C"], [output_name]),
    ]
    out = helper.make_tensor_value_info(output_name, TensorProto.FLOAT, [batch, rows, no])
    g = helper.make_graph(nodes, "fixture", [inp], [out], inits)
    model = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model, full_check=True)
    return model


def write_bundle(root: Path, graphs: dict, w: int, h: int, thresholds=None, nms_cfg=None, **over) -> Path:
    """``graphs``: key -> (model, entry fields). Returns the bundle directory."""
    root.mkdir(parents=True, exist_ok=True)
    entries = {}
    for key, (model, fields) in graphs.items():
        rel = f"{key}.onnx"
        onnx.save(model, root / rel)
        entries[key] = {**file_entry(root, rel), "target": key if key in ("cpu", "tensorrt") else "reference", "precision": "fp32", "input_format": "float32_nchw", **fields}
    data = {
        "created_utc": "2024-01-01T00:00:00Z",
        "tool_version": "test",
        "model": {"cfg": "fixture", "nc": NC, "names": NAMES, "strides": STRIDES, "anchors_px": ANCHORS, "act": "relu", "params": 0, "gmacs": 0.0},
        "input": {"width": w, "height": h},
        "graphs": entries,
        "thresholds": thresholds if thresholds is not None else {n: 0.25 for n in NAMES},
        "nms": nms_cfg or {"iou": 0.45, "max_det": 300},
        **over,
    }
    write_bundle_json(root, data)
    return root


def empty_const(rows, obj=0.0):
    c = np.zeros((rows, NO), np.float32)
    c[:, 0:4] = [4, 4, 8, 8]
    c[:, 4] = obj
    return c


def put_box(c, i, cx, cy, bw, bh, obj, cls, p=1.0):
    c[i, :5] = [cx, cy, bw, bh, obj]
    c[i, 5:] = 0.0
    c[i, 5 + cls] = p


def rand_frame(rng, w, h):
    # smooth content (like a camera), so resize differences matter little and means differ per frame
    small = rng.integers(0, 256, (max(h // 8, 2), max(w // 8, 2), 3), dtype=np.uint8)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


# --------------------------------------------------------------------------- preprocessing


def test_float_route_equals_numpy_reference():
    rng = np.random.default_rng(0)
    img = rand_frame(rng, 160, 100)
    pre = Preprocessor(128, 64, batch=2, input_format="float32_nchw", channels="rgb")
    pre.put(1, img)
    # independent reference: OpenCV resize + pad, then numpy float conversion
    g = letterbox_geometry(160, 100, 128, 64)
    res = cv2.resize(img, (g.new_w, g.new_h), interpolation=cv2.INTER_LINEAR)
    ref = cv2.copyMakeBorder(res, g.top, 64 - g.new_h - g.top, g.left, 128 - g.new_w - g.left, cv2.BORDER_CONSTANT, value=(114, 114, 114))
    ref = ref[:, :, ::-1].transpose(2, 0, 1).astype(np.float32) / np.float32(255)
    assert (g.new_w, g.new_h, g.left, g.top) == (102, 64, 13, 0)
    np.testing.assert_array_equal(pre.buffer[1], ref)
    # slot 0 was never written: it holds valid padding
    np.testing.assert_array_equal(pre.buffer[0], np.full((3, 64, 128), np.float32(114) / np.float32(255)))


@pytest.mark.parametrize("channels", ["rgb", "bgr"])
def test_uint8_route_resizes_into_slot_and_orders_channels(channels):
    rng = np.random.default_rng(1)
    img = rand_frame(rng, 160, 100)
    pre = Preprocessor(128, 64, batch=1, input_format="uint8_nhwc", channels=channels)
    pre.put(0, img)
    g = letterbox_geometry(160, 100, 128, 64)
    res = cv2.resize(img, (g.new_w, g.new_h), interpolation=cv2.INTER_LINEAR)
    if channels == "rgb":
        res = res[:, :, ::-1]
    ref = np.full((64, 128, 3), 114, np.uint8)
    ref[g.top : g.top + g.new_h, g.left : g.left + g.new_w] = res
    np.testing.assert_array_equal(pre.buffer[0], ref)


def test_slot_padding_follows_geometry_changes():
    rng = np.random.default_rng(2)
    pre = Preprocessor(128, 64, batch=1, input_format="uint8_nhwc", channels="bgr")
    pre.put(0, rand_frame(rng, 128, 64))  # fills the whole slot
    portrait = rand_frame(rng, 50, 100)
    pre.put(0, portrait)
    ref = np.full((64, 128, 3), 114, np.uint8)
    g = letterbox_geometry(50, 100, 128, 64)
    ref[g.top : g.top + g.new_h, g.left : g.left + g.new_w] = cv2.resize(portrait, (g.new_w, g.new_h))
    np.testing.assert_array_equal(pre.buffer[0], ref)


def test_fused_kernel_matches_numpy_on_full_size_frame():
    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (768, 1280, 3), dtype=np.uint8)
    for swap in (True, False):
        ref = (img[:, :, ::-1] if swap else img).transpose(2, 0, 1).astype(np.float32) / np.float32(255)
        np.testing.assert_array_equal(hwc_to_chw_float(img, swap_rb=swap), ref)
    with pytest.raises(ValueError):
        hwc_to_chw_float(img, np.empty((3, 10, 10), np.float32))


# --------------------------------------------------------------------------- postprocessing


def iou64(a, b):
    """IoU of xyxy boxes in float64."""
    x1, y1 = max(a[0], b[0]), max(a[1], b[1])
    x2, y2 = min(a[2], b[2]), min(a[3], b[3])
    inter = max(0.0, x2 - x1) * max(0.0, y2 - y1)
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def reference_detect(out, thr, iou, max_det, multi_label=False):
    """float64 numpy reference of thresholds + per-class greedy NMS; returns (xyxy, score, cls) sorted."""
    out = out.astype(np.float64)
    cands = []
    for r in out:
        cx, cy, w, h, obj = r[:5]
        sc = obj * r[5:]
        classes = [j for j in range(len(thr)) if sc[j] > thr[j]] if multi_label else [int(np.argmax(sc))]
        for j in classes:
            if sc[j] > thr[j] and w > 0 and h > 0:
                cands.append((sc[j], j, (cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2)))
    cands.sort(key=lambda t: -t[0])
    kept = []
    for s, j, box in cands:
        if all(kj != j or iou64(box, kb) <= iou for _, kj, kb in kept):
            kept.append((s, j, box))
    kept = kept[:max_det]
    return (
        np.array([k[2] for k in kept], np.float64).reshape(-1, 4),
        np.array([k[0] for k in kept]),
        np.array([k[1] for k in kept], np.int64),
    )


def constructed_nms_case(rng, rows, n_clusters=12, per=8):
    """Clusters of jittered boxes of mixed classes; returns (const output, pairwise margin to the IoU threshold)."""
    c = empty_const(rows, obj=0.01)
    i = 0
    for _ in range(n_clusters):
        cx, cy = rng.uniform(20, 108), rng.uniform(12, 52)
        bw, bh = rng.uniform(8, 30), rng.uniform(8, 20)
        for _ in range(per):
            cls = int(rng.integers(0, 3))
            put_box(c, i, cx + rng.normal(0, 2), cy + rng.normal(0, 2), bw * rng.uniform(0.8, 1.2), bh * rng.uniform(0.8, 1.2), rng.uniform(0.3, 1.0), cls, rng.uniform(0.5, 1.0))
            c[i, 5 + (cls + 1) % NC] = rng.uniform(0.0, 0.4)  # a runner-up class
            i += 1
    return c


def test_nms_matches_float64_reference():
    rng = np.random.default_rng(4)
    rows = rows_for(128, 64)
    thr = np.array([0.3, 0.35, 0.4, 0.25, 0.25, 0.25, 0.25], np.float32)
    trial = 0
    while trial < 5:
        c = constructed_nms_case(rng, rows)
        xy = c[:, :4].astype(np.float64)
        boxes = np.c_[xy[:, :2] - xy[:, 2:] / 2, xy[:, :2] + xy[:, 2:] / 2]
        live = np.flatnonzero(c[:, 4] > 0.1)
        margins = [abs(iou64(boxes[a], boxes[b]) - 0.45) for a in live for b in live if a < b]
        if min(margins) < 1e-5:  # a pair on the threshold: float32 and float64 may rightly disagree
            continue
        trial += 1
        for multi in (False, True):
            b, s, k = postprocess(c, thr, None, iou=0.45, max_det=300, multi_label=multi)
            rb, rs, rk = reference_detect(c, thr, 0.45, 300, multi_label=multi)
            assert len(s) == len(rs) > 5, (trial, multi)
            np.testing.assert_array_equal(k, rk)
            np.testing.assert_allclose(s, rs, rtol=1e-6)
            np.testing.assert_allclose(b, rb, atol=1e-4)


def test_chunked_nms_is_exactly_greedy_nms():
    # many candidates (a pathological frame): chunked NMS == one OpenCV call == the float64 reference
    rng = np.random.default_rng(9)
    n = 800
    out = np.zeros((n, NO), np.float32)
    out[:, 0], out[:, 1] = rng.uniform(0, 400, n), rng.uniform(0, 300, n)
    out[:, 2:4] = rng.uniform(8, 60, (n, 2))
    out[:, 4] = rng.uniform(0.3, 1.0, n)
    out[:, 5:] = rng.uniform(0, 1, (n, NC))
    out[:20, 4] = out[20:40, 4]  # equal scores: ties must break the same way
    thr = np.full(NC, 0.25, np.float32)
    b, s, k = candidates(out, thr)
    whole = cv2.dnn.NMSBoxesBatched(b, s, k, 0.0, 0.45)
    whole = np.asarray(whole).reshape(-1)
    whole = whole[np.argsort(-s[whole], kind="stable")]
    assert len(whole) > 300
    for max_det, chunk in [(1, 1), (50, 1), (50, 7), (10000, 7), (10000, 100), (10000, None), (100, None)]:
        np.testing.assert_array_equal(nms(b, s, k, 0.45, max_det, chunk=chunk), whole[:max_det])
    sub = out[:300]  # the pure-Python float64 reference is O(n * kept): a subset, chunked through 3 rounds
    rb, rs, rk = reference_detect(sub, thr, 0.45, 10000)
    bb, ss, kk = candidates(sub, thr)
    keep = nms(bb, ss, kk, 0.45, 10000, chunk=100)
    np.testing.assert_array_equal(kk[keep], rk)
    np.testing.assert_allclose(ss[keep], rs, rtol=1e-6)


def test_max_det_and_candidate_cap_keep_the_best():
    rng = np.random.default_rng(5)
    rows = rows_for(128, 64)
    c = empty_const(rows)
    for i in range(200):  # far-apart boxes (no suppression): a 20x10 grid of 4x4 boxes
        put_box(c, i, 3 + 6 * (i % 20), 3 + 6 * (i // 20), 4, 4, rng.uniform(0.3, 1.0), i % NC)
    thr = np.full(NC, 0.25, np.float32)
    _, s_all, _ = postprocess(c, thr, None, max_det=1000)
    assert len(s_all) == 200
    _, s, _ = postprocess(c, thr, None, max_det=17)
    np.testing.assert_array_equal(s, np.sort(s_all)[::-1][:17])
    _, s, _ = postprocess(c, thr, None, max_det=1000, max_candidates=50)
    np.testing.assert_array_equal(s, np.sort(s_all)[::-1][:50])


def test_per_class_thresholds_single_and_multi_label():
    rows = rows_for(128, 64)
    thr = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7], np.float32)
    c = empty_const(rows)
    i = 0
    expect = []
    for j in range(NC):  # per class: one box just above its threshold, one just below (far apart)
        for above in (True, False):
            s = thr[j] + (0.02 if above else -0.02)
            put_box(c, i, 6 + 12 * j, 10 + 30 * above, 6, 6, 1.0, j, s)
            if above:
                expect.append((j, s))
            i += 1
    _, s, k = postprocess(c, thr, None)
    got = sorted(zip(k.tolist(), s.tolist()))
    assert [g[0] for g in got] == [e[0] for e in expect]
    np.testing.assert_allclose([g[1] for g in got], [e[1] for e in expect], rtol=1e-6)
    # the best class fails its threshold, a weaker class passes its own: only multi-label keeps it
    c2 = empty_const(rows)
    c2[0, :5] = [50, 30, 10, 10, 1.0]
    c2[0, 5 + 6] = 0.65  # survivor, threshold 0.7: fails
    c2[0, 5 + 0] = 0.15  # backpack, threshold 0.1: passes
    assert len(postprocess(c2, thr, None)[1]) == 0
    _, s, k = postprocess(c2, thr, None, multi_label=True)
    assert k.tolist() == [0] and s[0] == pytest.approx(0.15)


def test_bad_rows_are_skipped_not_fatal():
    rows = rows_for(128, 64)
    c = empty_const(rows)
    put_box(c, 0, 20, 20, 10, 10, 0.9, 1)
    put_box(c, 1, 60, 20, 10, 10, np.nan, 1)
    put_box(c, 2, np.inf, 20, 10, 10, 0.9, 1)
    put_box(c, 3, 80, 20, -5, 10, 0.9, 1)
    put_box(c, 4, 100, 40, 10, 10, 0.9, 2, np.nan)
    b, s, k = postprocess(c, np.full(NC, 0.25, np.float32), None)
    assert k.tolist() == [1]
    np.testing.assert_allclose(b, [[15, 15, 25, 25]])


def test_candidates_shape_check():
    with pytest.raises(ValueError):
        candidates(np.zeros((10, 9), np.float32), np.full(NC, 0.25, np.float32))
    assert nms(np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int32), 0.45, 10).shape == (0,)


# --------------------------------------------------------------------------- the detector


@pytest.fixture
def full_size_bundle(tmp_path):
    """1280x768 input, constant output with hand-placed boxes (P5 strides: 60480 rows)."""
    rows = rows_for(1280, 768)
    assert rows == 60480
    c = empty_const(rows)
    put_box(c, 0, 665, 400, 96, 48, 0.9, 3)  # well inside the image
    put_box(c, 1, 10, 300, 16, 16, 0.9, 1)  # entirely in the left padding (x < 25): dropped
    put_box(c, 2, 1250, 700, 40, 200, 0.8, 0)  # crosses the right edge and the bottom: clipped
    return write_bundle(tmp_path / "full", {"cpu": (make_graph(1280, 768, c), {})}, 1280, 768)


def test_boxes_mapped_back_to_source_pixels_by_hand(full_size_bundle):
    det = Detector(full_size_bundle, threads=1)
    frame = Frame("front", np.zeros((800, 1280, 3), np.uint8), stamp=12.5, seq=7)
    (d,) = det([frame])
    assert isinstance(d, Detections) and d.camera == "front" and d.stamp == 12.5 and d.frame is frame
    # 1280x800 -> scale 0.96: 1229x768 (round(1228.8)), left pad (1280 - 1229) // 2 = 25, top 0
    sx, sy, left = 1229 / 1280, 768 / 800, 25
    hand = np.array(
        [
            [(617 - left) / sx, 376 / sy, (713 - left) / sx, 424 / sy],
            [(1230 - left) / sx, 600 / sy, 1280.0, 800.0],  # x2 = (1270-25)/sx = 1296.7 -> clipped to 1280; y2 = 833.3 -> 800
        ]
    )
    assert d.classes.tolist() == [3, 0]
    assert d.labels == ["helmet", "backpack"]
    np.testing.assert_allclose(d.scores, [0.9, 0.8], rtol=1e-6)
    assert d.boxes.dtype == np.float32 and d.boxes.shape == (2, 4)
    np.testing.assert_allclose(d.boxes, hand, atol=1e-3)
    assert len(d.select(d.scores > 0.85)) == 1 and d.select(d.scores > 0.85).labels == ["helmet"]
    assert det.stats.frames == 1 and set(det.last_timing) == {"frames", "pre_ms", "infer_ms", "post_ms", "pre_cpu_ms", "post_cpu_ms"}


def content_weight(rng, rows):
    wgt = np.zeros((3, rows, NO), np.float32)
    wgt[:, :, :4] = rng.normal(0, 20, (3, rows, 4))  # boxes move with the image's colour
    wgt[:, :, 4:] = rng.normal(0, 0.3, (3, rows, NO - 4))  # and scores
    return wgt.reshape(3, -1)


def content_const(rng, rows):
    c = empty_const(rows)
    c[:, 0] = rng.uniform(10, 118, rows)
    c[:, 1] = rng.uniform(10, 54, rows)
    c[:, 2:4] = rng.uniform(20, 60, (rows, 2))
    c[:, 4] = rng.uniform(0, 1, rows)
    c[:, 5:] = rng.uniform(0, 1, (rows, NC))
    return c


@pytest.fixture
def content_bundles(tmp_path):
    """Bundles computing the same content-dependent function: float rgb, uint8 bgr, uint8 rgb, batch 1 and 2."""
    rng = np.random.default_rng(6)
    rows = rows_for(128, 64)
    c, wgt = content_const(rng, rows), content_weight(rng, rows)
    out = {}
    for name, fmt, ch, b in [("f32", "float32_nchw", "rgb", 1), ("u8bgr", "uint8_nhwc", "bgr", 1), ("u8rgb", "uint8_nhwc", "rgb", 1), ("f32b2", "float32_nchw", "rgb", 2), ("u8b3", "uint8_nhwc", "bgr", 3)]:
        model = make_graph(128, 64, c, batch=b, input_format=fmt, channels=ch, weight=wgt)
        out[name] = write_bundle(tmp_path / name, {"cpu": (model, {"input_format": fmt, "channels": ch, "batch": b})}, 128, 64, thresholds={n: 0.3 for n in NAMES})
    return out


def mixed_frames(seed=7):
    rng = np.random.default_rng(seed)
    sizes = [(160, 100), (128, 64), (50, 100), (160, 100), (300, 120)]
    return [Frame(f"cam{i % 2}", rand_frame(rng, w, h), stamp=float(i), seq=i) for i, (w, h) in enumerate(sizes)]


def assert_same_detections(a: list[Detections], b: list[Detections], atol=1e-3):
    assert len(a) == len(b)
    for da, db in zip(a, b):
        assert len(da) == len(db) > 0
        np.testing.assert_array_equal(da.classes, db.classes)
        np.testing.assert_allclose(da.scores, db.scores, atol=1e-5)
        np.testing.assert_allclose(da.boxes, db.boxes, atol=atol)


def test_float_and_uint8_paths_give_the_same_detections(content_bundles):
    frames = mixed_frames()
    ref = Detector(content_bundles["f32"], threads=1)(frames)
    for key in ("u8bgr", "u8rgb"):
        assert_same_detections(ref, Detector(content_bundles[key], threads=1)(frames))
    # and the frames really produce different detections (the graph depends on the image)
    assert not np.array_equal(ref[0].scores, ref[1].scores)


def test_batch_n_equals_n_times_batch_1(content_bundles):
    frames = mixed_frames()
    one = Detector(content_bundles["f32"], threads=1)
    singles = [one([f])[0] for f in frames]
    assert_same_detections(singles, one(frames))  # batch-1 graph, 5 frames in one call
    two = Detector(content_bundles["f32b2"], threads=1)
    assert two.batch == 2
    assert_same_detections(singles, two(frames))  # 3 runs, the last one padded
    three = Detector(content_bundles["u8b3"], threads=1)
    assert_same_detections(singles, three(frames))
    # raw(): any N, split and padded; equal to per-image runs
    x, geoms = two.preprocess([f.image for f in frames])
    assert x.shape == (5, 3, 64, 128) and len(geoms) == 5
    raw = two.raw(x)
    assert raw.shape == (5, rows_for(128, 64), NO)
    for i in range(5):
        # a 3-term dot product and an add in float32: a few units in the last place of values up to
        # ~180 px, whichever kernel another batch size or CPU selects
        np.testing.assert_allclose(raw[i], one.raw(x[i : i + 1])[0], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(one.raw(x[0]), one.raw(x[:1]), atol=0)  # a single unbatched image


def test_bad_frames_raise_one_line_or_are_counted(content_bundles):
    det = Detector(content_bundles["u8bgr"], threads=1)
    good = mixed_frames()[0]
    bad = [
        None,
        Frame("left", None),
        np.zeros((64, 128, 3), np.float32),
        np.zeros((64, 128), np.uint8),
        np.zeros((64, 128, 4), np.uint8),
        np.zeros((0, 128, 3), np.uint8),
        [[1, 2, 3]],
    ]
    for b in bad:
        with pytest.raises(FrameError) as ei:
            det([good, b])
        assert "\n" not in str(ei.value) and "frame 1" in str(ei.value)
    out = det([good, *bad, good], skip_bad=True)
    assert out[1:-1] == [None] * len(bad) and isinstance(out[0], Detections) and isinstance(out[-1], Detections)
    assert det.stats.rejected == len(bad) and det.stats.frames == 2
    # a non-contiguous view is fine (copied), a BGR frame flipped with negative strides too
    view = good.image[:, ::-1]
    assert_same_detections(det([view]), det([np.ascontiguousarray(view)]), atol=0)
    with pytest.raises(FrameError):
        det.raw(np.zeros((1, 64, 128, 3), np.float32))
    with pytest.raises(FrameError):
        det.raw(np.zeros((1, 32, 128, 3), np.uint8))


def test_threshold_overrides(content_bundles):
    frames = mixed_frames()[:1]
    low = Detector(content_bundles["f32"], threads=1, thresholds=0.05)(frames)[0]
    high = Detector(content_bundles["f32"], threads=1, thresholds={"backpack": 0.9, "drill": 0.9})(frames)[0]
    base = Detector(content_bundles["f32"], threads=1)(frames)[0]
    assert len(low) > len(base) and np.all(low.scores > 0.05)
    assert np.all(base.scores > 0.3)  # the bundle's thresholds
    hi01 = np.isin(high.classes, [0, 1])
    assert np.all(high.scores[hi01] > 0.9) and np.all(high.scores[~hi01] > 0.3)
    assert hi01.sum() < np.isin(base.classes, [0, 1]).sum()
    with pytest.raises(UserError):
        Detector(content_bundles["f32"], thresholds={"robot": 0.5})
    with pytest.raises(UserError):
        Detector(content_bundles["f32"], thresholds=[0.5, 0.5])


# --------------------------------------------------------------------------- bundle / graph errors at load time


@pytest.fixture
def small_bundle(tmp_path):
    rows = rows_for(128, 64)
    return write_bundle(tmp_path / "small", {"cpu": (make_graph(128, 64, empty_const(rows)), {})}, 128, 64)


def one_line_user_error(fn, *words):
    with pytest.raises(UserError) as ei:
        fn()
    msg = str(ei.value)
    assert "\n" not in msg, msg
    for w in words:
        assert w in msg, msg
    return msg


def rewrite_json(root: Path, edit):
    p = root / "bundle.json"
    data = json.loads(p.read_text())
    edit(data)
    p.write_text(json.dumps(data))


def test_tampered_graph_is_refused(small_bundle):
    with open(small_bundle / "cpu.onnx", "ab") as f:
        f.write(b"\0")
    one_line_user_error(lambda: Detector(small_bundle), "sha256", "cpu.onnx")


def test_unknown_schema_version_is_refused(small_bundle):
    rewrite_json(small_bundle, lambda d: d.update(schema_version=99))
    one_line_user_error(lambda: Detector(small_bundle), "schema_version")


def test_missing_graph_for_target(small_bundle):
    one_line_user_error(lambda: Detector(small_bundle, target="tensorrt"), "no graph for target 'tensorrt'")
    one_line_user_error(lambda: Detector(small_bundle, target="gpu"), "unknown detector target")


def _rebuild_graph(root: Path, model, **fields):
    onnx.save(model, root / "cpu.onnx")

    def edit(d):
        d["graphs"]["cpu"].update(file_entry(root, "cpu.onnx"), **fields)

    rewrite_json(root, edit)


def test_graph_input_shape_must_match_bundle(small_bundle):
    # a graph made for 128x96 in a bundle that says 128x64
    _rebuild_graph(small_bundle, make_graph(128, 96, empty_const(rows_for(128, 96))))
    one_line_user_error(lambda: Detector(small_bundle), "input", "float32[1x3x96x128]", "1x3x64x128")


def test_graph_input_format_name_and_output_must_match_bundle(small_bundle, tmp_path):
    rows = rows_for(128, 64)
    _rebuild_graph(small_bundle, make_graph(128, 64, empty_const(rows)), input_format="uint8_nhwc")
    one_line_user_error(lambda: Detector(small_bundle), "input", "uint8_nhwc")
    _rebuild_graph(small_bundle, make_graph(128, 64, empty_const(rows)), input_format="float32_nchw", input_name="image")
    one_line_user_error(lambda: Detector(small_bundle), "input", "image")
    _rebuild_graph(small_bundle, make_graph(128, 64, empty_const(rows)), input_name="images", output_name="detections")
    one_line_user_error(lambda: Detector(small_bundle), "no output 'detections'")
    wrong_nc = np.zeros((rows, NO + 1), np.float32)
    _rebuild_graph(small_bundle, make_graph(128, 64, wrong_nc), output_name="output")
    one_line_user_error(lambda: Detector(small_bundle), "output", "1x504x12")
    _rebuild_graph(small_bundle, make_graph(128, 64, empty_const(rows), batch=2))
    one_line_user_error(lambda: Detector(small_bundle), "input", "2x3x64x128")


def test_garbage_graph_file_is_a_user_error(small_bundle):
    (small_bundle / "cpu.onnx").write_bytes(b"this is not a protobuf")
    rewrite_json(small_bundle, lambda d: d["graphs"]["cpu"].update(file_entry(small_bundle, "cpu.onnx")))
    one_line_user_error(lambda: Detector(small_bundle), "cannot open")


# --------------------------------------------------------------------------- providers and backends


def test_tensorrt_target_needs_the_provider_unless_fallback_allowed(tmp_path, caplog):
    rows = rows_for(128, 64)
    c = empty_const(rows)
    put_box(c, 0, 64, 32, 20, 20, 0.9, 2)
    root = write_bundle(tmp_path / "trt", {"tensorrt": (make_graph(128, 64, c), {"precision": "int8"})}, 128, 64)
    import onnxruntime as ort

    if "TensorrtExecutionProvider" in ort.get_available_providers():
        pytest.skip("this onnxruntime has TensorRT")
    one_line_user_error(lambda: Detector(root, target="tensorrt"), "TensorrtExecutionProvider", "allow_fallback")
    with caplog.at_level(logging.WARNING, logger="edge.backends.ort"):
        det = Detector(root, target="tensorrt", allow_fallback=True, trt_cache_dir=tmp_path / "cache")
    assert det.providers == ["CPUExecutionProvider"]
    assert any("TensorrtExecutionProvider" in r.getMessage() for r in caplog.records)
    (d,) = det([np.zeros((64, 128, 3), np.uint8)])
    assert d.classes.tolist() == [2]
    one_line_user_error(lambda: Detector(root, target="cpu", providers=["cuda"]), "no graph for target 'cpu'")
    one_line_user_error(lambda: Detector(root, target="tensorrt", providers=["npu"]), "unknown execution provider")


def test_cuda_provider_request_without_cuda(small_bundle):
    import onnxruntime as ort

    if "CUDAExecutionProvider" in ort.get_available_providers():
        pytest.skip("this onnxruntime has CUDA")
    one_line_user_error(lambda: Detector(small_bundle, target="cuda"), "CUDAExecutionProvider")
    assert Detector(small_bundle, target="cuda", allow_fallback=True).providers == ["CPUExecutionProvider"]


def test_provider_resolution_and_tensorrt_options():
    avail = ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"]
    trt = TensorRTOptions(fp16=True, int8=True, cache_dir="/tmp/engines", workspace_gb=2, device_id=1)
    got = resolve_providers(["tensorrt", "cuda"], avail, tensorrt=trt, device_id=1)
    assert [n for n, _ in got] == avail
    assert got[0][1] == {
        "device_id": "1",
        "trt_fp16_enable": "True",
        "trt_int8_enable": "True",
        "trt_engine_cache_enable": "True",
        "trt_engine_cache_path": "/tmp/engines",
        "trt_timing_cache_enable": "True",
        "trt_timing_cache_path": "/tmp/engines",
        "trt_max_workspace_size": str(2 << 30),
    }
    assert got[1][1] == {"device_id": "1"}
    assert TensorRTOptions().provider_options() == {"device_id": "0", "trt_fp16_enable": "True", "trt_int8_enable": "False"}
    # explicit per-provider options win; duplicates collapse; CPU is always last
    got = resolve_providers([("TensorrtExecutionProvider", {"trt_fp16_enable": False}), "trt", "cpu"], avail)
    assert [n for n, _ in got] == ["TensorrtExecutionProvider", "CPUExecutionProvider"]
    assert got[0][1]["trt_fp16_enable"] == "False"
    with pytest.raises(UserError):
        resolve_providers(["cuda"], ["CPUExecutionProvider"])
    assert resolve_providers(["cuda"], ["CPUExecutionProvider"], allow_fallback=True) == [("CPUExecutionProvider", {})]
    with pytest.raises(UserError):
        resolve_providers([], avail)


def test_session_options_spinning_off_by_default():
    so = session_options(threads=2)
    assert so.intra_op_num_threads == 2
    assert so.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    assert session_options(spinning=True).get_session_config_entry("session.intra_op.allow_spinning") == "1"
    with pytest.raises(UserError):
        session_options(threads=-1)
    with pytest.raises(UserError):
        session_options(optimization="max")


def test_native_tensorrt_backend_imports_cleanly_and_fails_in_one_line(small_bundle, tmp_path):
    import importlib.util

    import edge.backends.tensorrt as trt_backend

    if importlib.util.find_spec("tensorrt") is not None:
        pytest.skip("tensorrt is installed here")
    one_line_user_error(lambda: trt_backend.TensorRTLoader(tmp_path / "x.engine")(), "'tensorrt'", "onnxruntime backend")
    one_line_user_error(lambda: Detector(small_bundle, backend="tensorrt"), "'tensorrt'")
    one_line_user_error(lambda: Detector(small_bundle, backend="openvino"), "unknown detector backend")


def test_loader_for_builds_each_backends_loader_from_the_bundle(small_bundle):
    """The detector's backend comes from a loader built from the bundle entry and the settings."""
    from edge.backends import OrtSessionLoader, TensorRTLoader, loader_for
    from edge.bundle import load_bundle

    b = load_bundle(small_bundle)
    entry = b.info.graphs["cpu"]
    ld = loader_for(b, entry, "ort", providers=["CPUExecutionProvider"], threads=1)
    assert isinstance(ld, OrtSessionLoader)
    runner = ld()
    try:
        assert [i.name for i in runner.inputs] == [entry.input_name] and runner.providers == ["CPUExecutionProvider"]
    finally:
        runner.close()
    trt = loader_for(b, entry, "tensorrt", providers=None)
    assert isinstance(trt, TensorRTLoader) and trt.path == b.root / "tensorrt" / (Path(entry.file).stem + ".engine")
    assert loader_for(b, entry, "tensorrt", providers=None, engine="/x/y.plan").path == Path("/x/y.plan")
    one_line_user_error(lambda: loader_for(b, entry, "openvino", providers=None), "unknown detector backend")


# --------------------------------------------------------------------------- end to end with a real tiny YOLOv5


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_end_to_end_real_tiny_yolov5(tmp_path):
    import torch  # make test installs everything: a broken models or torch fails here, never skips

    import models
    torch.manual_seed(0)
    m = models.build_model("yolov5n", nc=NC, act="relu")
    m.eval()
    m.export = True
    w, h = 256, 160
    x = torch.rand(1, 3, h, w)
    with torch.no_grad():
        ref = m(x)
        ref = ref[0] if isinstance(ref, (list, tuple)) else ref
    path = tmp_path / "model.onnx"
    torch.onnx.export(m, (x,), str(path), input_names=["images"], output_names=["output"], opset_version=17, dynamo=False)
    det_module = m.model[-1]
    strides = [int(s) for s in np.asarray(m.stride).reshape(-1)]
    anchors_px = (det_module.anchors.detach().cpu().numpy() * np.asarray(strides)[:, None, None]).tolist()
    root = tmp_path / "bundle"
    root.mkdir()
    shutil.copy(path, root / "cpu.onnx")
    write_bundle_json(
        root,
        {
            "created_utc": "2024-01-01T00:00:00Z",
            "tool_version": "test",
            "model": {"cfg": "yolov5n", "nc": NC, "names": NAMES, "strides": strides, "anchors_px": anchors_px, "act": "relu", "params": 0, "gmacs": 0.0},
            "input": {"width": w, "height": h},
            "graphs": {"cpu": {**file_entry(root, "cpu.onnx"), "target": "cpu", "precision": "fp32", "input_format": "float32_nchw"}},
            "thresholds": {n: 0.001 for n in NAMES},
        },
    )
    det = Detector(root, threads=1)
    out = det.raw(x.numpy())
    np.testing.assert_allclose(out, ref.numpy(), atol=1e-4, rtol=1e-4)
    rng = np.random.default_rng(8)
    frames = [Frame("front", rand_frame(rng, 320, 200)) for _ in range(2)]
    dets = det(frames)
    # the pipeline equals thresholds + NMS applied by the float64 reference to the graph's own output
    xin, geoms = det.preprocess([f.image for f in frames])
    raw = det.raw(xin)
    for d, r, g in zip(dets, raw, geoms):
        rb, rs, rk = reference_detect(r, det.thresholds, det.iou, det.max_det)
        rb = g.to_source(rb)
        ok = (rb[:, 2] > rb[:, 0]) & (rb[:, 3] > rb[:, 1])
        assert len(d) == int(ok.sum())
        np.testing.assert_allclose(d.scores, rs[ok], rtol=1e-5)
        np.testing.assert_allclose(d.boxes, rb[ok], atol=1e-2)


# --------------------------------------------------------------------------- choosing a graph for the host

VNNI = {"x86_64", "avx2", "avx512", "avx512_vnni"}
AVX2 = {"x86_64", "avx2"}
U8S8_ISA = ["avx512_vnni", "avx_vnni", "amx_int8", "arm64"]
EXACT_ISA = ["avx2", "avx512", "avx512_vnni", "avx_vnni", "amx_int8", "arm64"]


def acc(m):
    return {"split": "val", "images": 10, "map50": m, "map50_95": m / 2}


@pytest.fixture
def forms_bundle(tmp_path):
    """One rung with a reference and two 'INT8' cpu forms (the graphs are float stand-ins that all
    compute the same thing; only their labels differ), plus a smaller rung."""
    rows, rows_s = rows_for(128, 64), rows_for(64, 32)
    c, cs = empty_const(rows), empty_const(rows_s)
    put_box(c, 0, 64, 32, 20, 20, 0.9, 1)
    put_box(cs, 0, 32, 16, 10, 10, 0.9, 0)
    g, gs = make_graph(128, 64, c), make_graph(64, 32, cs)
    return write_bundle(tmp_path / "forms", {
        "reference": (g, {"form": "fp32", "accuracy": acc(0.50)}),
        "cpu": (g, {"form": "u8s8", "precision": "int8", "isa": U8S8_ISA, "accuracy": acc(0.499)}),
        "cpu_u8u8": (g, {"target": "cpu", "form": "u8u8", "precision": "int8", "isa": EXACT_ISA, "accuracy": acc(0.498)}),
        "reference_64x32": (gs, {"form": "fp32", "width": 64, "height": 32, "accuracy": acc(0.30),
                                 "thresholds": {"backpack": 0.6}}),
    }, 128, 64)


def test_cpu_target_skips_a_form_that_may_saturate_on_this_cpu(forms_bundle):
    det = Detector(forms_bundle, threads=1, isa=AVX2)
    sel = det.selection
    status = {r["key"]: r["status"] for r in sel["candidates"]}
    assert status["cpu"].startswith("skipped: not right for this CPU")
    assert det.graph_key in ("reference", "cpu_u8u8") and status[det.graph_key] == "chosen"
    assert sum(s == "chosen" for s in status.values()) == 1
    assert all("median_ms" in r for r in sel["candidates"] if r["key"] != "cpu")
    assert det.describe()["selection"]["chosen"] == det.graph_key
    assert "cpu (u8s8)" in det.selection_line() and "no VNNI" in det.selection_line()


def test_cpu_target_times_every_form_right_for_a_vnni_cpu(forms_bundle):
    det = Detector(forms_bundle, threads=1, isa=VNNI)
    timed = [r for r in det.selection["candidates"] if "median_ms" in r]
    assert {r["key"] for r in timed} == {"reference", "cpu", "cpu_u8u8"}
    # the fastest, or one within 5 % of it that is more accurate (timing noise must not pick the
    # less accurate of two equally fast graphs): among those within 5 % of the fastest median, the
    # most accurate, then fp32 (exact everywhere), then the faster -- the rule of pick_fastest, so
    # two equally accurate INT8 forms within 5 % of each other go to the faster, whichever it is
    # the medians are recorded rounded to 1 us and this graph runs in tens of us, so which graphs are
    # within 5 % is read from the recorded statuses (made from the unrounded medians); the rounded
    # medians must agree with them wherever rounding cannot decide (the rule itself, on exact
    # timings, is tests/edge/test_graphselect.py)
    fastest = min(r["median_ms"] for r in timed)
    tied = [r for r in timed if r["status"] in ("chosen", "as fast, less accurate")]
    for r in timed:
        assert r["status"] in ("chosen", "as fast, less accurate", "slower"), r
        if r["median_ms"] <= SPEED_TIE * (fastest - 5e-4) - 5e-4:
            assert r in tied, timed
        if r["median_ms"] > SPEED_TIE * (fastest + 5e-4) + 5e-4:
            assert r not in tied, timed
    best = max(tied, key=lambda r: (r["map50"], r["precision"] == "fp32", -r["median_ms"]))
    assert det.graph_key == best["key"], timed
    assert sum(r["status"] == "chosen" for r in timed) == 1


def test_an_int8_form_the_bundle_does_not_vouch_for_is_skipped(forms_bundle):
    rewrite_json(forms_bundle, lambda d: d["graphs"]["cpu_u8u8"].update(accuracy=acc(0.49)))  # 1.0 point below
    det = Detector(forms_bundle, threads=1, isa=AVX2)
    status = {r["key"]: r["status"] for r in det.selection["candidates"]}
    assert "1.00 points below" in status["cpu_u8u8"] and det.graph_key == "reference"
    assert det.selection["reason"].startswith("the only graph")
    rewrite_json(forms_bundle, lambda d: d.update(selection={"max_drop_points": 2.0}))
    assert Detector(forms_bundle, threads=1, isa=AVX2).selection["candidates"][-1]["status"] != "skipped"


def test_pinned_graph_and_rungs(forms_bundle):
    det = Detector(forms_bundle, threads=1, graph="cpu", isa=AVX2)  # pinned: used even where it is not labelled
    assert det.graph_key == "cpu" and det.selection["reason"] == "pinned by the configuration"
    # a caller that pins for its own reason says so (the daemon's step-down rungs: the form of the rung above)
    why = Detector(forms_bundle, threads=1, graph="cpu", isa=AVX2, pin_reason="the form of the rung above (u8s8)")
    assert why.selection["reason"] == "the form of the rung above (u8s8)"
    small = Detector(forms_bundle, threads=1, size=(64, 32), isa=AVX2)
    assert (small.graph_key, small.width, small.height) == ("reference_64x32", 64, 32)
    assert small.thresholds[0] == pytest.approx(0.6) and small.thresholds[1] == pytest.approx(0.25)
    frame = np.full((100, 160, 3), 100, np.uint8)
    assert len(small([frame])[0]) >= 1
    from edge.bundle import load_bundle

    assert load_bundle(forms_bundle).rungs() == [(128, 64), (64, 32)]
    one_line_user_error(lambda: Detector(forms_bundle, graph="cpu_s8s8"), "no graph 'cpu_s8s8'", "forms")
    one_line_user_error(lambda: Detector(forms_bundle, size=(96, 64)), "no graphs at 96x64", "128x64, 64x32")


def test_bundle_naming_an_unknown_instruction_set_is_refused(forms_bundle):
    rewrite_json(forms_bundle, lambda d: d["graphs"]["cpu"].update(isa=["avx2", "avx1024"]))
    msg = one_line_user_error(lambda: Detector(forms_bundle), "bundle.json", "graphs.cpu.isa")
    assert "avx1024" in msg or "Input should be" in msg
    rewrite_json(forms_bundle, lambda d: d["graphs"]["cpu"].update(isa=U8S8_ISA, width=100, height=64))
    one_line_user_error(lambda: Detector(forms_bundle), "graphs.cpu", "stride")


def test_a_schema_1_cpu_graph_is_labelled_from_its_recorded_form(small_bundle):
    def to_v1(d):
        d["schema_version"] = 1
        d["graphs"]["cpu"].update(precision="int8", quantization={"form": "U8S8"})
    rewrite_json(small_bundle, to_v1)
    from edge.bundle import load_bundle

    g = load_bundle(small_bundle).info.graphs["cpu"]
    assert (g.form, g.isa) == ("u8s8", U8S8_ISA)
