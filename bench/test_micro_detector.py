"""Microbenchmarks of the detector runtime: preprocessing routes, postprocessing, the full call.

Run with::

    .venv/bin/pytest bench/test_micro_detector.py --benchmark-enable -q

The full-detector benchmarks export a random-weight YOLOv5n (models.build_model, ReLU, 7 classes)
at 1280x768 to ONNX and quantize it with onnxruntime's ``quantize_static`` (U8S8 QDQ, MinMax),
once per run (about a minute). Each full-call benchmark records in ``extra_info`` the detector's own
per-stage medians (pre, inference, post) and pre+post as a percentage of the inference time, so
the budget (pre + post <= 10 % of the INT8 inference) is read from one run, side by side.
Frames are 1280x800 BGR (the D455 colour stream).
"""

from __future__ import annotations

import statistics
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge.bundle import file_entry, write_bundle_json
from edge.detector import Detector
from edge.letterbox import letterbox, letterbox_geometry, new_canvas
from edge.postprocess import candidates, postprocess
from edge.preprocess import Preprocessor, hwc_to_chw_float

W, H = 1280, 768
SRC_W, SRC_H = 1280, 800
NAMES = ["backpack", "drill", "extinguisher", "helmet", "cube", "rope", "survivor"]
NC = len(NAMES)


def camera_frame(seed=0, w=SRC_W, h=SRC_H):
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (h // 16, w // 16, 3), dtype=np.uint8)
    img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    noise = rng.integers(-8, 9, img.shape, dtype=np.int16)
    return np.clip(img.astype(np.int16) + noise, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def frame():
    return camera_frame()


@pytest.fixture
def one_cv2_thread():
    """OpenCV's own pool costs more than it gains for one 1280x800 resize on 2 shared cores."""
    old = cv2.getNumThreads()
    cv2.setNumThreads(1)
    yield
    cv2.setNumThreads(old)


# --------------------------------------------------------------------------- preprocessing, per frame


@pytest.mark.benchmark(group="pre")
def test_pre_naive_numpy(benchmark, frame, one_cv2_thread):
    """The naive route: letterbox (allocating), then numpy flip/transpose/float/scale."""

    def run():
        img, _ = letterbox(frame, W, H)
        return np.ascontiguousarray(img[:, :, ::-1].transpose(2, 0, 1)[None], dtype=np.float32) / np.float32(255)

    benchmark(run)


@pytest.mark.benchmark(group="pre")
def test_pre_blob_from_image(benchmark, frame, one_cv2_thread):
    canvas = new_canvas(W, H)
    g = letterbox_geometry(SRC_W, SRC_H, W, H)

    def run():
        letterbox(frame, W, H, g, out=canvas)
        return cv2.dnn.blobFromImage(canvas, 1 / 255.0, swapRB=True)

    benchmark(run)


@pytest.mark.parametrize(
    "fmt,channels",
    [("float32_nchw", "rgb"), ("uint8_nhwc", "rgb"), ("uint8_nhwc", "bgr")],
    ids=["float32-rgb-fused", "uint8-rgb", "uint8-bgr"],
)
@pytest.mark.benchmark(group="pre")
def test_pre_preprocessor(benchmark, frame, one_cv2_thread, fmt, channels):
    """The detector's routes: resize straight into the batch slot (+ fused numba kernel for floats)."""
    pre = Preprocessor(W, H, 1, fmt, channels)
    pre.put(0, frame)
    benchmark(pre.put, 0, frame)


@pytest.mark.benchmark(group="pre")
def test_pre_preprocessor_uint8_default_cv2_threads(benchmark, frame):
    """As uint8-bgr, with OpenCV's default thread count (2 here)."""
    pre = Preprocessor(W, H, 1, "uint8_nhwc", "bgr")
    pre.put(0, frame)
    benchmark(pre.put, 0, frame)


@pytest.mark.benchmark(group="pre-parts")
def test_pre_part_resize_into_canvas(benchmark, frame, one_cv2_thread):
    """The letterbox resize alone (1280x800 -> 1229x768 into a padded 1280x768 canvas)."""
    canvas = new_canvas(W, H)
    g = letterbox_geometry(SRC_W, SRC_H, W, H)
    benchmark(letterbox, frame, W, H, g, canvas)


@pytest.mark.benchmark(group="pre-parts")
def test_pre_part_crop_instead(benchmark, frame):
    """The alternative: crop 16 rows top and bottom (loses 4 % of the vertical field of view)."""
    canvas = new_canvas(W, H)
    benchmark(np.copyto, canvas, frame[16 : 16 + H])


@pytest.mark.benchmark(group="pre-parts")
def test_pre_part_fused_float_kernel(benchmark):
    canvas = camera_frame(1, W, H)
    dst = np.empty((3, H, W), np.float32)
    hwc_to_chw_float(canvas, dst)
    benchmark(hwc_to_chw_float, canvas, dst)


# --------------------------------------------------------------------------- postprocessing, per frame


def realistic_output(seed=0, rows=60480, n_objects=12, per_object=25):
    """A trained detector's output shape: almost every row near-zero objectness, a few clusters.

    rows=60480 is YOLOv5n (P5) at 1280x768; objectness of background rows ~ sigmoid(N(-7, 1.5)).
    """
    rng = np.random.default_rng(seed)
    out = np.empty((rows, 5 + NC), np.float32)
    out[:, 0] = rng.uniform(0, W, rows)
    out[:, 1] = rng.uniform(0, H, rows)
    out[:, 2:4] = rng.uniform(8, 120, (rows, 2))
    out[:, 4] = 1 / (1 + np.exp(-rng.normal(-7, 1.5, rows)))
    out[:, 5:] = rng.uniform(0, 0.2, (rows, NC))
    idx = rng.choice(rows, n_objects * per_object, replace=False)
    for k in range(n_objects):
        cx, cy, bw, bh = rng.uniform(50, W - 50), rng.uniform(50, H - 50), rng.uniform(15, 150), rng.uniform(15, 150)
        rows_k = idx[k * per_object : (k + 1) * per_object]
        out[rows_k, 0] = cx + rng.normal(0, 3, per_object)
        out[rows_k, 1] = cy + rng.normal(0, 3, per_object)
        out[rows_k, 2] = bw * rng.uniform(0.85, 1.15, per_object)
        out[rows_k, 3] = bh * rng.uniform(0.85, 1.15, per_object)
        out[rows_k, 4] = rng.uniform(0.2, 0.95, per_object)
        out[rows_k, 5 + k % NC] = rng.uniform(0.6, 1.0, per_object)
    return out


@pytest.mark.benchmark(group="post")
def test_post_full(benchmark):
    out = realistic_output()
    thr = np.full(NC, 0.25, np.float32)
    g = letterbox_geometry(SRC_W, SRC_H, W, H)
    b, s, k = postprocess(out, thr, g)
    benchmark.extra_info["detections"] = int(len(s))
    benchmark(postprocess, out, thr, g)


@pytest.mark.benchmark(group="post-pathological")
def test_post_pathological_frame(benchmark):
    """Every row a confident, mostly non-overlapping box (noise, a flash): the time stays bounded."""
    rng = np.random.default_rng(1)
    rows = 60480
    out = np.empty((rows, 5 + NC), np.float32)
    out[:, 0], out[:, 1] = rng.uniform(0, W, rows), rng.uniform(0, H, rows)
    out[:, 2:4] = rng.uniform(8, 120, (rows, 2))
    out[:, 4] = rng.uniform(0.3, 1.0, rows)
    out[:, 5:] = rng.uniform(0, 1, (rows, NC))
    thr = np.full(NC, 0.25, np.float32)
    g = letterbox_geometry(SRC_W, SRC_H, W, H)
    benchmark(postprocess, out, thr, g)


@pytest.mark.benchmark(group="post")
def test_post_prefilter_and_scores_only(benchmark):
    out = realistic_output()
    thr = np.full(NC, 0.25, np.float32)
    candidates(out, thr)
    benchmark(candidates, out, thr)


@pytest.mark.benchmark(group="post")
def test_post_numpy_route(benchmark):
    """For comparison: the usual numpy route (mask, multiply, argmax, mask) + the same OpenCV NMS."""
    out = realistic_output()
    thr = np.full(NC, 0.25, np.float32)

    from bench.hotpath import numpy_post

    benchmark(numpy_post, out, thr)


# --------------------------------------------------------------------------- the full detector (YOLOv5n)


def _bundle(root: Path, onnx_path: Path, precision: str, input_format: str, channels: str, strides, anchors_px):
    root.mkdir(parents=True, exist_ok=True)
    target = root / "cpu.onnx"
    target.write_bytes(onnx_path.read_bytes())
    write_bundle_json(
        root,
        {
            "created_utc": "2024-01-01T00:00:00Z",
            "tool_version": "bench",
            "model": {"cfg": "yolov5n", "nc": NC, "names": NAMES, "strides": strides, "anchors_px": anchors_px, "act": "relu", "params": 0, "gmacs": 0.0},
            "input": {"width": W, "height": H},
            "graphs": {"cpu": {**file_entry(root, "cpu.onnx"), "target": "cpu", "precision": precision, "input_format": input_format, "channels": channels}},
            "thresholds": {n: 0.25 for n in NAMES},
        },
    )
    return root


def _uint8_preamble(model, channels_bgr: bool):
    """Our own image-input preamble: uint8 NHWC -> Cast -> Mul(1/255) -> Transpose [-> BGR->RGB Gather]."""
    from onnx import TensorProto, helper, numpy_helper

    g = model.graph
    inp = g.input[0]
    n, c, h, w = (d.dim_value for d in inp.type.tensor_type.shape.dim)
    name = inp.name
    inner = name + "_nchw"
    for node in g.node:
        for i, x in enumerate(node.input):
            if x == name:
                node.input[i] = inner
    g.initializer.extend([numpy_helper.from_array(np.array(1 / 255.0, np.float32), "pre_scale")])
    pre = [
        helper.make_node("Cast", [name], ["pre_f"], to=TensorProto.FLOAT),
        helper.make_node("Mul", ["pre_f", "pre_scale"], ["pre_s"]),
        helper.make_node("Transpose", ["pre_s"], [inner if not channels_bgr else "pre_t"], perm=[0, 3, 1, 2]),
    ]
    if channels_bgr:
        g.initializer.extend([numpy_helper.from_array(np.array([2, 1, 0], np.int64), "pre_rev")])
        pre.append(helper.make_node("Gather", ["pre_t", "pre_rev"], [inner], axis=1))
    nodes = list(g.node)
    del g.node[:]
    g.node.extend(pre + nodes)
    g.input.remove(inp)
    g.input.insert(0, helper.make_tensor_value_info(name, TensorProto.UINT8, [n, h, w, c]))
    return model


@pytest.fixture(scope="module")
def yolov5n(tmp_path_factory):
    """Bundles of a random-weight YOLOv5n (ReLU) at 1280x768: fp32, int8 float-input, int8 uint8-input."""
    import onnx
    import torch

    import models
    from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static

    tmp = tmp_path_factory.mktemp("yolov5n")
    torch.manual_seed(0)
    m = models.build_model("yolov5n", nc=NC, act="relu").eval()
    m.fuse()
    m.export = True
    fp32 = tmp / "fp32.onnx"
    x = torch.rand(1, 3, H, W)
    torch.onnx.export(m, (x,), str(fp32), input_names=["images"], output_names=["output"], opset_version=17, dynamo=False)
    strides = [int(s) for s in np.asarray(m.stride).reshape(-1)]
    anchors_px = (m.model[-1].anchors.detach().cpu().numpy() * np.asarray(strides)[:, None, None]).tolist()

    pre = Preprocessor(W, H, 1, "float32_nchw", "rgb")
    calib = []
    for i in range(4):
        pre.put(0, camera_frame(100 + i))
        calib.append(pre.buffer.copy())

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter(calib)

        def get_next(self):
            x = next(self.it, None)
            return None if x is None else {"images": x}

    int8 = tmp / "int8.onnx"
    quantize_static(
        str(fp32),
        str(int8),
        Reader(),
        quant_format=QuantFormat.QDQ,
        activation_type=QuantType.QUInt8,
        weight_type=QuantType.QInt8,
        per_channel=True,
        calibrate_method=CalibrationMethod.MinMax,
    )
    int8_u8 = tmp / "int8_u8.onnx"
    onnx.save(_uint8_preamble(onnx.load(str(int8)), channels_bgr=True), str(int8_u8))
    return {
        "fp32": _bundle(tmp / "b_fp32", fp32, "fp32", "float32_nchw", "rgb", strides, anchors_px),
        "int8": _bundle(tmp / "b_int8", int8, "int8", "float32_nchw", "rgb", strides, anchors_px),
        "int8_u8": _bundle(tmp / "b_int8_u8", int8_u8, "int8", "uint8_nhwc", "bgr", strides, anchors_px),
    }


def _record_stages(benchmark, det, run, n=15):
    """Per-stage medians from the detector's own clock, side by side in this benchmark's run."""
    keys = ("pre_ms", "infer_ms", "post_ms", "pre_cpu_ms", "post_cpu_ms")
    samples = {k: [] for k in keys}
    for _ in range(n):
        run()
        for k in keys:
            samples[k].append(det.last_timing[k])
    med = {k: statistics.median(v) for k, v in samples.items()}
    benchmark.extra_info.update({k: round(v, 3) for k, v in med.items()})
    benchmark.extra_info["pre_post_pct_of_infer"] = round(100 * (med["pre_ms"] + med["post_ms"]) / med["infer_ms"], 1)
    benchmark.extra_info["pre_post_cpu_pct_of_infer"] = round(100 * (med["pre_cpu_ms"] + med["post_cpu_ms"]) / med["infer_ms"], 1)


@pytest.mark.parametrize("variant", ["int8_u8", "int8", "fp32"])
@pytest.mark.benchmark(group="detector", min_rounds=10, warmup=True)
def test_detector_call(benchmark, yolov5n, frame, one_cv2_thread, variant):
    """Detector([frame]) end to end: letterbox, inference (2 threads, no spinning), decode, NMS, map back."""
    det = Detector(yolov5n[variant], threads=2)
    frames = [frame]
    det(frames)
    _record_stages(benchmark, det, lambda: det(frames))
    benchmark.extra_info["providers"] = det.providers
    benchmark(det, frames)


@pytest.mark.parametrize("spinning", [False, True], ids=["spin-off", "spin-on"])
@pytest.mark.benchmark(group="inference", min_rounds=10, warmup=True)
def test_inference_spinning(benchmark, yolov5n, spinning):
    """detector.raw() on the INT8 uint8-input graph, 2 intra-op threads, spinning off (default) vs on."""
    import time

    det = Detector(yolov5n["int8_u8"], threads=2, spinning=spinning)
    x = det.pre.buffer.copy()
    det.raw(x)
    # The daemon's pattern: a run, then a wait for the next frame. CPU time per call includes what
    # the pool burns while it waits (a spinning pool keeps polling for a while after each run).
    n, gap = 10, 0.04
    c0, w0 = time.process_time(), time.perf_counter()
    for _ in range(n):
        det.raw(x)
        time.sleep(gap)
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    benchmark.extra_info.update(cpu_ms_per_call_with_40ms_gaps=round(1e3 * cpu / n, 2), busy_wall_ms=round(1e3 * (wall / n - gap), 2))
    benchmark(det.raw, x)


@pytest.mark.parametrize("variant", ["int8_u8", "int8"])
@pytest.mark.benchmark(group="inference", min_rounds=10, warmup=True)
def test_inference_raw(benchmark, yolov5n, variant):
    """detector.raw() alone (the denominator of the budget)."""
    det = Detector(yolov5n[variant], threads=2)
    x = det.pre.buffer.copy()
    det.raw(x)
    benchmark(det.raw, x)


@pytest.mark.benchmark(group="budget", min_rounds=5, warmup=True)
def test_budget_cpu_times(benchmark, yolov5n, frame, one_cv2_thread):
    """The budget table: every stage's CPU time, interleaved so all see the same machine load.

    CPU time of the thread doing the work is what stays stable on a shared machine; onnxruntime
    with one intra-op thread runs the whole graph on the calling thread, so its thread time is the
    inference's uncontended latency, and with two threads the process time is the work to split.
    The benchmark itself times the 1-thread INT8 (uint8 BGR input) inference.
    """
    import time

    one = {k: Detector(yolov5n[k], threads=1) for k in ("int8_u8", "int8", "fp32")}
    two = Detector(yolov5n["int8_u8"], threads=2)
    pres = {f: Preprocessor(W, H, 1, f, c) for f, c in [("uint8_nhwc", "bgr"), ("float32_nchw", "rgb")]}
    rgb = Preprocessor(W, H, 1, "uint8_nhwc", "rgb")
    thr = np.full(NC, 0.25, np.float32)
    g = letterbox_geometry(SRC_W, SRC_H, W, H)
    x = {k: d.pre.buffer.copy() for k, d in one.items()}
    samples: dict[str, list[float]] = {}

    def timed(name, fn, clock=time.thread_time):
        c0 = clock()
        r = fn()
        samples.setdefault(name, []).append(1e3 * (clock() - c0))
        return r

    # 16 interleaved rounds when it measures; 3 when benchmarks are off (make test: the code runs, nothing is timed)
    for _ in range(3 if benchmark.disabled else 16):
        timed("pre_uint8_bgr", lambda: pres["uint8_nhwc"].put(0, frame))
        timed("pre_uint8_rgb", lambda: rgb.put(0, frame))
        timed("pre_float32", lambda: pres["float32_nchw"].put(0, frame))
        out = timed("infer_int8_u8_1thread", lambda: one["int8_u8"].raw(x["int8_u8"]))
        timed("post_after_inference", lambda: postprocess(out[0], thr, g))
        timed("infer_int8_1thread", lambda: one["int8"].raw(x["int8"]))
        timed("infer_fp32_1thread", lambda: one["fp32"].raw(x["fp32"]))
        timed("infer_int8_u8_2threads_cpu_total", lambda: two.raw(x["int8_u8"]), clock=time.process_time)
        timed("infer_int8_u8_2threads_wall", lambda: two.raw(x["int8_u8"]), clock=time.perf_counter)
    med = {k: round(statistics.median(v[1:]), 3) for k, v in samples.items()}  # the first rep warms caches
    med["infer_int8_u8_2threads_wall_min"] = round(min(samples["infer_int8_u8_2threads_wall"]), 3)
    inf1, inf2 = med["infer_int8_u8_1thread"], med["infer_int8_u8_2threads_cpu_total"] / 2
    for route in ("pre_uint8_bgr", "pre_uint8_rgb", "pre_float32"):
        pp = med[route] + med["post_after_inference"]
        med[f"{route}+post_pct_of_int8_1thread"] = round(100 * pp / inf1, 1)
        med[f"{route}+post_pct_of_int8_2threads_ideal"] = round(100 * pp / inf2, 1)
        med[f"{route}+post_pct_of_facts_30ms"] = round(100 * pp / 30.0, 1)
    benchmark.extra_info.update(med)
    benchmark(one["int8_u8"].raw, x["int8_u8"])
