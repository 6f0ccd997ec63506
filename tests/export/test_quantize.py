"""INT8: calibration images, the two quantized forms, layers kept in float, TensorRT caches and script."""

from __future__ import annotations

import struct
import subprocess
import sys

import cv2
import numpy as np
import onnx
import pytest
from onnx import TensorProto, numpy_helper

from earlap.errors import UserError
from edge.letterbox import letterbox
from export import quantize as qz
from export import tensorrt as trt
from export.calibration import CalibrationReader, list_calibration_images, load_letterboxed
from export.onnx_export import export_core, ort_session, prepare_for_export, save_onnx, to_graph_input

IMGSZ = (96, 64)


@pytest.fixture(scope="module")
def core(make_tiny_model, tmp_path_factory):
    from export.activation import swap_to_relu

    d = tmp_path_factory.mktemp("quant")
    model, _ = swap_to_relu(make_tiny_model())
    p = d / "core.onnx"
    save_onnx(export_core(prepare_for_export(model.eval()), IMGSZ), p)
    rng = np.random.default_rng(0)
    frames = np.stack([cv2.GaussianBlur(rng.integers(0, 256, (IMGSZ[1], IMGSZ[0], 3), dtype=np.uint8), (0, 0), 2)
                       for _ in range(4)])
    cache = d / "ranges.json"
    qz.calibration_cache(p, CalibrationReader(frames), cache, qz.OP_TYPES)
    return p, cache, frames


def _inits(m):
    return {t.name: numpy_helper.to_array(t) for t in m.graph.initializer}


def test_calibration_ranges_are_minmax_over_all_images(core):
    """The input's range is the min/max over every calibration image (onnxruntime 1.32 drops chunks
    with CalibMaxIntermediateOutputs; we do not use it)."""
    _, cache, frames = core
    r = qz.load_ranges(cache)
    x = np.stack([to_graph_input(f[None], "float32_nchw", "rgb")[0] for f in frames])
    assert r["images"][0] == pytest.approx(float(x.min()), abs=1e-7)
    assert r["images"][1] == pytest.approx(float(x.max()), abs=1e-7)


def test_cpu_form_is_u8s8(core):
    p, cache, _ = core
    q = qz.quantize_core(p, None, "cpu", cache, qz.Precision())
    init = _inits(q)
    qnodes = [n for n in q.graph.node if n.op_type == "QuantizeLinear"]
    assert qnodes and all(init[n.input[2]].dtype == np.uint8 for n in qnodes)  # asymmetric uint8 activations
    conv_w_dq = [n for n in q.graph.node if n.op_type == "DequantizeLinear" and n.input[0].endswith("weight_quantized")]
    assert conv_w_dq and all(init[n.input[0]].dtype == np.int8 and np.all(init[n.input[2]] == 0) for n in conv_w_dq)
    assert all(init[n.input[1]].size > 1 for n in conv_w_dq)  # per channel
    assert {o.domain for o in q.opset_import} <= {"", "ai.onnx", "com.microsoft"}


def test_decode_stays_float_and_detect_outputs_float(core):
    p, cache, _ = core
    src = onnx.load(str(p))
    roles = qz.layer_nodes(src)
    assert roles["prefix"] == ["/model.24/"] and len(roles["detect_convs"]) == 3
    for target in qz.TARGETS:
        q = qz.quantize_core(p, None, target, cache, qz.Precision(detect="int8-float-out"))
        consumers = {}
        for n in q.graph.node:
            for i in n.input:
                consumers.setdefault(i, []).append(n)
        for n in q.graph.node:
            if n.name in roles["detect_convs"]:
                # input and weight quantized, output float
                assert {c.op_type for c in consumers[n.output[0]]} & {"QuantizeLinear"} == set()
                assert any(q.graph.node[k].op_type == "DequantizeLinear" for k in range(len(q.graph.node))
                           if n.input[0] in q.graph.node[k].output)
            if n.name in roles["decode"]:
                assert n.op_type not in ("QuantizeLinear", "DequantizeLinear")
        decode_in = [i for n in q.graph.node if n.name in roles["decode"] for i in n.input]
        producers = {o: n for n in q.graph.node for o in n.output}
        assert not any(producers.get(i) is not None and producers[i].op_type == "DequantizeLinear" for i in decode_in)


def test_fp32_layers_are_not_quantized(core):
    p, cache, _ = core
    roles = qz.layer_nodes(onnx.load(str(p)))
    q = qz.quantize_core(p, None, "tensorrt", cache, qz.Precision(first_conv="fp32", detect="fp32"))
    producers = {o: n for n in q.graph.node for o in n.output}
    for n in q.graph.node:
        if n.name in roles["first_conv"] + roles["detect_convs"]:
            assert all(producers.get(i) is None or producers[i].op_type != "DequantizeLinear" for i in n.input), n.name
    names = qz.fp32_layers(onnx.load(str(p)), qz.Precision(first_conv="fp32", detect="fp32"))
    assert "model.0 (first conv)" in names and sum("Detect output conv" in s for s in names) == 3


def _logit(p):
    p = np.clip(p.astype(np.float64), 1e-7, 1 - 1e-7)
    return np.log(p / (1 - p))


def _tracks(y, ref):
    """Correlation of the objectness logits over every row, and the boxes' relative error on the
    100 most confident rows: what an INT8 graph must keep of its FP32 graph. An all-zero output
    has no correlation at all (constant), a shuffled one a low one, a wrong scale a large box error."""
    a, b = _logit(y[0, :, 4]), _logit(ref[0, :, 4])
    corr = float(np.corrcoef(a, b)[0, 1]) if a.std() > 0 else 0.0
    top = np.argsort(-ref[0, :, 4])[:100]
    box = float(np.median(np.abs(y[0, top, :4] - ref[0, top, :4]) / np.maximum(np.abs(ref[0, top, :4]), 1.0)))
    return corr, box


def test_int8_outputs_track_fp32(core):
    p, cache, frames = core
    x = to_graph_input(frames[:1], "float32_nchw", "rgb")
    ref = ort_session(p).run(None, {"images": x})[0]
    for target, form in [("tensorrt", "u8s8"), ("cpu", "u8s8_rr"), ("cpu", "u8u8"), ("cpu", "u8s8")]:
        q = qz.quantize_core(p, None, target, cache, qz.Precision(), form=form)
        # run as the Q/DQ reference (float arithmetic): what a CPU on which the form is exact computes
        y = ort_session(q.SerializeToString(), optimization="disable").run(None, {"images": x})[0]
        assert y.shape == ref.shape
        corr, box = _tracks(y, ref)
        assert corr > 0.9 and box < 0.05, (target, form, corr, box)
    # the same measures reject broken outputs
    assert _tracks(np.zeros_like(ref), ref)[0] == 0.0
    assert _tracks(ref[:, ::-1].copy(), ref)[0] < 0.5
    scaled = ref.copy()
    scaled[..., :4] *= 1.1
    assert _tracks(scaled, ref)[1] > 0.05


def test_cpu_forms_quantize_the_weights_they_say(core):
    p, cache, _ = core
    for form, dtype, lim in [("u8s8", np.int8, 127), ("u8s8_rr", np.int8, 64), ("u8u8", np.uint8, 255), ("s8s8", np.int8, 127)]:
        q = qz.quantize_core(p, None, "cpu", cache, qz.Precision(), form=form)
        init = _inits(q)
        producer = {o: n for n in q.graph.node for o in n.output}
        weights = [init[producer[n.input[1]].input[0]] for n in q.graph.node
                   if n.op_type == "Conv" and n.input[1] in producer and producer[n.input[1]].input[0] in init]
        assert weights and all(w.dtype == dtype for w in weights), form
        top = max(int(np.abs(w.astype(np.int64) - (0 if dtype == np.int8 else 0)).max()) for w in weights)
        assert top <= lim and (form != "u8s8_rr" or top == 64), (form, top)
        acts = [init[n.input[2]].dtype for n in q.graph.node if n.op_type == "QuantizeLinear"]
        assert set(acts) == ({np.dtype(np.int8)} if form == "s8s8" else {np.dtype(np.uint8)}), form
    with pytest.raises(ValueError, match="u7s7"):
        qz.target_settings("cpu", True, "u7s7")


# ---- calibration images ----------------------------------------------------------------------------
def test_calibration_images_are_letterboxed_like_inference(tmp_path):
    img = np.random.default_rng(0).integers(0, 256, (50, 120, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    frames, bad = load_letterboxed(list_calibration_images(tmp_path), (96, 64))
    ref, _ = letterbox(img, 96, 64)
    assert bad == [] and np.array_equal(frames[0], ref)
    assert frames[0][0, 0].tolist() == [114, 114, 114]  # padding rows


def test_calibration_image_selection_and_errors(tmp_path):
    for i in range(10):
        cv2.imwrite(str(tmp_path / f"{i:02d}.png"), np.full((8, 8, 3), i, np.uint8))
    (tmp_path / "readme.txt").write_text("not an image")
    files = list_calibration_images(tmp_path, 4)
    assert [f.name for f in files] == ["00.png", "03.png", "06.png", "09.png"]  # spread over the list
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(UserError, match="no images"):
        list_calibration_images(empty)
    with pytest.raises(UserError, match="does not exist"):
        list_calibration_images(tmp_path / "nope")
    (tmp_path / "broken.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    frames, bad = load_letterboxed([tmp_path / "broken.jpg", tmp_path / "01.png"], (32, 32))
    assert len(frames) == 1 and len(bad) == 1  # counted and skipped
    with pytest.raises(UserError, match="could be decoded"):
        load_letterboxed([tmp_path / "broken.jpg"], (32, 32))


# ---- TensorRT side -----------------------------------------------------------------------------------
def test_trt_calibration_cache_format(tmp_path):
    ranges = {"images": (0.0, 1.0), "/model.0/act/Relu_output_0": (-0.5, 3.25), "neg": (-7.0, 2.0)}
    p = tmp_path / "fp32.calib"
    assert trt.write_trt_cache(ranges, p, "8.5", rename={"images": "images_nchw"}) == 3
    lines = p.read_text().splitlines()
    assert lines[0] == "TRT-8501-EntropyCalibration2"
    vals = {}
    for ln in lines[1:]:
        name, hx = ln.rsplit(": ", 1)
        vals[name] = struct.unpack("!f", bytes.fromhex(hx))[0]  # independent decode
    assert set(vals) == {"images_nchw", "/model.0/act/Relu_output_0", "neg"}
    assert vals["images_nchw"] == pytest.approx(1.0 / 127, rel=1e-6)
    assert vals["/model.0/act/Relu_output_0"] == pytest.approx(3.25 / 127, rel=1e-6)
    assert vals["neg"] == pytest.approx(7.0 / 127, rel=1e-6)
    header, parsed = trt.parse_cache(p.read_text())
    assert parsed == vals


def test_ort_tables(core, tmp_path):
    _, cache, _ = core
    names = trt.write_ort_tables(cache, tmp_path / "ort")
    assert {"calibration.json", "calibration.flatbuffers", "calibration.cache"} <= set(names)


def test_build_script_is_valid_bash(tmp_path):
    p = tmp_path / "build_engine.sh"
    trt.write_build_script(p, [
        {"name": "tensorrt", "onnx": "int8_tensorrt.onnx", "explicit": True},
        {"name": "fp32", "onnx": "fp32.onnx", "explicit": False, "calib": "tensorrt/fp32.calib"},
        {"name": "fp32b", "onnx": "fp32b.onnx", "explicit": False, "int8": False},
    ], workspace_mib=1024)
    text = p.read_text()
    assert subprocess.run(["bash", "-n", str(p)]).returncode == 0
    assert '--onnx="$BUNDLE/int8_tensorrt.onnx" --int8 --fp16' in text
    assert '--calib="$BUNDLE/tensorrt/fp32.calib"' in text
    assert '--onnx="$BUNDLE/fp32b.onnx" --fp16 --memPool' in text
    assert '--saveEngine="$HERE/int8_tensorrt.engine"' in text and '--saveEngine="$HERE/fp32.engine"' in text and "--timingCacheFile=" in text and "WORKSPACE_MIB:-1024" in text
    assert p.stat().st_mode & 0o100
    # Without trtexec the script stops with a message, not a trace.
    r = subprocess.run(["bash", str(p)], env={"PATH": "/usr/bin:/bin", "TRTEXEC": "/nonexistent/trtexec"},
                       capture_output=True, text=True)
    assert r.returncode == 2 and "trtexec not found" in r.stderr


def test_engine_builder_without_tensorrt(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "tensorrt", None)  # import fails even where it is installed
    with pytest.raises(UserError, match="tensorrt Python package is not installed"):
        trt.build_engine(tmp_path / "m.onnx", tmp_path / "m.engine")


def test_trt_cache_ranges_leave_the_decode_float(core):
    p, cache, _ = core
    src = onnx.load(str(p))
    roles = qz.layer_nodes(src)
    producer = {o: n.name for n in src.graph.node for o in n.output}
    all_r = qz.load_ranges(cache)
    r = qz.trt_cache_ranges(all_r, src, qz.Precision())
    assert "output" in all_r and "output" not in r and "images" in r
    assert not any(producer.get(k) in roles["decode"] or producer.get(k) in roles["detect_convs"] for k in r)
    r8 = qz.trt_cache_ranges(all_r, src, qz.Precision(detect="int8"))
    assert any(producer.get(k) in roles["detect_convs"] for k in r8)
