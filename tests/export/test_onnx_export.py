"""FP32 ONNX export: round trip against torch, image input, BGR fold, metadata, static shapes."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
import torch

from earlap.errors import UserError
from export.lint import lint_model
from export.onnx_export import (
    attach_image_input, check_imgsz, export_core, export_fp32, ort_session, prepare_for_export, read_metadata,
    to_graph_input,
)

IMGSZ = (128, 96)


@pytest.fixture(scope="module")
def exported(make_tiny_model, tmp_path_factory):
    m = make_tiny_model().eval()
    d = tmp_path_factory.mktemp("onnx")
    out = {}
    for image_input in (False, True):
        for ch in ("rgb", "bgr"):
            p = d / f"m_{image_input}_{ch}.onnx"
            out[(image_input, ch)] = (p, export_fp32(m, p, IMGSZ, image_input=image_input, channels=ch))
    return m, out


def _frame(seed=1):
    return np.random.default_rng(seed).integers(0, 256, (1, IMGSZ[1], IMGSZ[0], 3), dtype=np.uint8)


def test_fp32_round_trip_matches_torch(exported):
    m, out = exported
    p, res = out[(False, "rgb")]
    frame = _frame()
    # Independent reference: float64 conversion in numpy, the unfused torch model.
    x = (frame[..., ::-1].astype(np.float64) / 255.0).transpose(0, 3, 1, 2).astype(np.float32)
    with torch.no_grad():
        ref = m.eval()(torch.from_numpy(x))[0].numpy()
    y = ort_session(p).run(None, {"images": x})[0]
    assert y.shape == ref.shape == (1, 3 * (12 * 16 + 6 * 8 + 3 * 4), 5 + m.nc)
    assert np.abs(y[..., 4:] - ref[..., 4:]).max() <= 1e-4
    assert (np.abs(y[..., :4] - ref[..., :4]) / np.maximum(1, np.abs(ref[..., :4]))).max() <= 1e-4
    assert res["diff"]["scores"] <= 1e-4


def test_graph_form(exported):
    m, out = exported
    g = onnx.load(str(out[(False, "rgb")][0]))
    onnx.checker.check_model(g, full_check=True)
    assert {o.version for o in g.opset_import if o.domain in ("", "ai.onnx")} == {17}
    ops = {n.op_type for n in g.graph.node}
    assert "BatchNormalization" not in ops and "NonMaxSuppression" not in ops
    dims = [d.dim_value for d in g.graph.input[0].type.tensor_type.shape.dim]
    assert dims == [1, 3, IMGSZ[1], IMGSZ[0]]
    md = read_metadata(g)
    assert json.loads(md["names"]) == list(m.names)
    assert json.loads(md["strides"]) == [8, 16, 32]
    assert json.loads(md["imgsz"]) == list(IMGSZ)
    assert md["input_format"] == "float32_nchw" and md["version"]
    assert lint_model(g, trt_version="8.5") == []  # the FP32 graph is TensorRT-clean too


def test_image_input_and_bgr_fold_equal_the_float_graph(exported):
    _, out = exported
    frame = _frame(2)  # BGR, as OpenCV gives it
    ref = ort_session(out[(False, "rgb")][0]).run(None, {"images": to_graph_input(frame, "float32_nchw", "rgb")})[0]
    for key in ((True, "rgb"), (True, "bgr"), (False, "bgr")):
        p, res = out[key]
        fmt = "uint8_nhwc" if key[0] else "float32_nchw"
        g = onnx.load(str(p))
        t = g.graph.input[0].type.tensor_type
        if key[0]:
            assert t.elem_type == onnx.TensorProto.UINT8
            assert [d.dim_value for d in t.shape.dim] == [1, IMGSZ[1], IMGSZ[0], 3]
            assert read_metadata(g)["input_format"] == "uint8_nhwc"
        x = to_graph_input(frame, fmt, key[1])
        if key == (True, "bgr"):
            assert np.array_equal(x, frame)  # the graph takes the frame as it is: no channel swap on the host
        y = ort_session(p).run(None, {"images": x})[0]
        assert np.abs(y[..., 4:] - ref[..., 4:]).max() <= 1e-4, key
        assert (np.abs(y[..., :4] - ref[..., :4]) / np.maximum(1, np.abs(ref[..., :4]))).max() <= 1e-4, key


def test_image_input_cast_comes_first_for_tensorrt(exported):
    _, out = exported
    g = onnx.load(str(out[(True, "rgb")][0]))
    consumers = [n for n in g.graph.node if "images" in n.input]
    assert [n.op_type for n in consumers] == ["Cast"]
    assert lint_model(g, trt_version="8.5") == []


def test_fold_first_quantize_is_exact():
    """A uint8 image at scale 1/255, zero point 0 is its own quantized value: folding changes nothing."""
    from onnx import TensorProto, helper, numpy_helper

    inits = [numpy_helper.from_array(np.float32(1 / 255), "s"), numpy_helper.from_array(np.uint8(0), "z"),
             numpy_helper.from_array(np.ones((2, 3, 1, 1), np.float32), "W")]
    nodes = [helper.make_node("QuantizeLinear", ["images", "s", "z"], ["q"]),
             helper.make_node("DequantizeLinear", ["q", "s", "z"], ["dq"]),
             helper.make_node("Conv", ["dq", "W"], ["output"])]
    g = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 4, 6])],
                          [helper.make_tensor_value_info("output", TensorProto.FLOAT, [1, 2, 4, 6])], inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    folded = attach_image_input(m, fold_first_q=True)
    assert [n.op_type for n in folded.graph.node] == ["Transpose", "DequantizeLinear", "Conv"]
    img = np.random.default_rng(0).integers(0, 256, (1, 4, 6, 3), dtype=np.uint8)
    a = ort_session(folded.SerializeToString()).run(None, {"images": img})[0]
    b = ort_session(m.SerializeToString()).run(None, {"images": to_graph_input(img[..., ::-1], "float32_nchw", "rgb")})[0]
    assert np.array_equal(a, b)
    expected = img.astype(np.float64).sum(-1) / 255.0  # all-ones 1x1 conv: channel sum
    assert np.allclose(a[0, 0], expected[0], atol=1e-6)


def test_imgsz_must_be_a_multiple_of_the_stride(make_tiny_model, tmp_path):
    m = make_tiny_model()
    assert check_imgsz(m, (640, 384)) == (640, 384)
    for bad in ((650, 384), (640, 380), (0, 384)):
        with pytest.raises(UserError, match="multiples of the model's largest stride 32"):
            check_imgsz(m, bad)
    with pytest.raises(UserError):
        export_fp32(m, tmp_path / "x.onnx", (100, 100))
    assert not (tmp_path / "x.onnx").exists()


def test_dynamo_exporter_also_works(make_tiny_model):
    m = make_tiny_model().eval()
    g = export_core(prepare_for_export(m), (64, 64), exporter="dynamo")
    x = np.random.default_rng(0).random((1, 3, 64, 64), dtype=np.float32)
    y = ort_session(g.SerializeToString()).run(None, {"images": x})[0]
    with torch.no_grad():
        ref = m(torch.from_numpy(x))[0].numpy()
    assert np.abs(y[..., 4:] - ref[..., 4:]).max() <= 1e-4


def test_a_static_batch_graph_computes_each_frame_as_the_batch_one_graph(make_tiny_model):
    m = make_tiny_model().eval()
    prepared = prepare_for_export(m)
    g1 = export_core(prepared, (64, 64))
    g3 = export_core(prepared, (64, 64), batch=3)
    assert [d.dim_value for d in g3.graph.input[0].type.tensor_type.shape.dim] == [3, 3, 64, 64]
    x = np.random.default_rng(1).random((3, 3, 64, 64), dtype=np.float32)
    y3 = ort_session(g3.SerializeToString()).run(None, {"images": x})[0]
    s1 = ort_session(g1.SerializeToString())
    y1 = np.concatenate([s1.run(None, {"images": x[i:i + 1]})[0] for i in range(3)])
    # the same float32 graph per frame: equal up to the kernels' summation order, which may differ
    # with the batch (other blockings on other CPUs): 1e-4 of each column's magnitude; a graph that
    # mixed frames up would be off by O(1) of it
    scale = np.abs(y1).max(axis=(0, 1), keepdims=True) + 1.0
    assert np.all(np.abs(y3 - y1) <= 1e-4 * scale)
    with pytest.raises(ValueError, match="batch"):
        export_core(prepared, (64, 64), batch=0)
