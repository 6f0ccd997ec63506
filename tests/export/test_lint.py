"""edge-export lint: each TensorRT rule flagged on a deliberately broken graph; good graphs pass."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from earlap.errors import UserError
from export.cli import main
from export.lint import lint_file, lint_model

C_IN, C_OUT = 3, 4


def _init(name, arr):
    return numpy_helper.from_array(np.asarray(arr), name)


def qdq_conv_graph(*, act_zp=0, act_type=np.int8, weight_per_channel=True, weight_float=True, contrib=False,
                   dynamic=False, shared_q=False, opset=17, int32_bias=False):
    """input -> Q -> DQ -> Conv(W: float -> Q -> DQ, per channel axis 0) -> Relu -> output: the
    TensorRT 8.5 form, with one knob per rule to break it."""
    rng = np.random.default_rng(0)
    w = rng.standard_normal((C_OUT, C_IN, 3, 3)).astype(np.float32)
    inits = [
        _init("x_scale", np.float32(0.02)), _init("x_zp", np.array(act_zp, dtype=act_type)),
    ]
    nodes = [
        helper.make_node("QuantizeLinear", ["images", "x_scale", "x_zp"], ["x_q"], name="q_in"),
        helper.make_node("DequantizeLinear", ["x_q", "x_scale", "x_zp"], ["x_dq"], name="dq_in"),
    ]
    if weight_per_channel:
        ws = (np.abs(w).reshape(C_OUT, -1).max(1) / 127).astype(np.float32)
        wz = np.zeros(C_OUT, np.int8)
    else:
        ws = np.float32(np.abs(w).max() / 127)
        wz = np.int8(0)
    inits += [_init("w_scale", ws), _init("w_zp", wz)]
    if weight_float:
        inits.append(_init("W", w))
        nodes += [
            helper.make_node("QuantizeLinear", ["W", "w_scale", "w_zp"], ["w_q"], name="q_w", axis=0),
            helper.make_node("DequantizeLinear", ["w_q", "w_scale", "w_zp"], ["w_dq"], name="dq_w", axis=0),
        ]
    else:  # onnxruntime's default: int8 weights stored, straight into DQ
        wq = np.clip(np.round(w / (ws.reshape(-1, 1, 1, 1) if weight_per_channel else ws)), -127, 127).astype(np.int8)
        inits.append(_init("W_int8", wq))
        nodes.append(helper.make_node("DequantizeLinear", ["W_int8", "w_scale", "w_zp"], ["w_dq"], name="dq_w", axis=0))
    conv_in = ["x_dq", "w_dq"]
    if int32_bias:
        inits += [_init("b_int32", np.zeros(C_OUT, np.int32)), _init("b_scale", (ws * 0.02).astype(np.float32)),
                  _init("b_zp", np.zeros(C_OUT, np.int32))]
        nodes.append(helper.make_node("DequantizeLinear", ["b_int32", "b_scale", "b_zp"], ["b_dq"], name="dq_b", axis=0))
        conv_in.append("b_dq")
    nodes.append(helper.make_node("Conv", conv_in, ["y"], name="conv", pads=[1, 1, 1, 1]))
    if shared_q:  # a second DQ reading the same Q
        nodes.append(helper.make_node("DequantizeLinear", ["x_q", "x_scale", "x_zp"], ["x_dq2"], name="dq_in2"))
        nodes.append(helper.make_node("Add", ["y", "y"], ["y2"], name="add"))
        nodes.append(helper.make_node("Relu", ["y2"], ["output"], name="relu"))
        nodes.append(helper.make_node("Identity", ["x_dq2"], ["side"], name="side"))
    else:
        nodes.append(helper.make_node("Relu", ["y"], ["output"], name="relu"))
    outputs = [helper.make_tensor_value_info("output", TensorProto.FLOAT, [1, C_OUT, 8, 8])]
    if shared_q:
        outputs.append(helper.make_tensor_value_info("side", TensorProto.FLOAT, [1, C_IN, 8, 8]))
    if contrib:
        nodes.append(helper.make_node("FusedConv", ["x_dq", "w_dq"], ["fused"], name="fused_conv", domain="com.microsoft"))
        outputs.append(helper.make_tensor_value_info("fused", TensorProto.FLOAT, None))
    shape = ["batch", C_IN, 8, 8] if dynamic else [1, C_IN, 8, 8]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("images", TensorProto.FLOAT, shape)], outputs, inits)
    opsets = [helper.make_opsetid("", opset)] + ([helper.make_opsetid("com.microsoft", 1)] if contrib else [])
    return helper.make_model(graph, opset_imports=opsets, ir_version=8)


def rules(model, **kw):
    return {v.rule for v in lint_model(model, **kw)}


def test_good_graph_passes_both_rule_sets():
    m = qdq_conv_graph()
    onnx.checker.check_model(m, full_check=True)
    assert lint_model(m, trt_version="8.5") == []
    assert lint_model(m, trt_version="10") == []


def test_nonzero_zero_point():
    v = lint_model(qdq_conv_graph(act_zp=3))
    assert {x.rule for x in v} == {"zero-point"}
    assert {x.where.split(" ")[0] for x in v} == {"q_in", "dq_in"}  # each violation names its node
    assert "not 0" in v[0].reason


def test_uint8_activations():
    r = rules(qdq_conv_graph(act_type=np.uint8))
    assert "quant-type" in r and "uint8-tensor" in r


def test_contrib_op():
    v = [x for x in lint_model(qdq_conv_graph(contrib=True)) if x.rule == "contrib-op"]
    assert len(v) == 1 and v[0].where.startswith("fused_conv") and "com.microsoft" in v[0].reason


def test_dynamic_shape():
    v = [x for x in lint_model(qdq_conv_graph(dynamic=True)) if x.rule == "dynamic-shape"]
    assert v and "images" in v[0].where and "batch" in v[0].reason


def test_per_tensor_weights_where_per_channel_was_asked():
    m = qdq_conv_graph(weight_per_channel=False)
    assert "weight-per-tensor" in rules(m, weights="per-channel")
    assert "weight-per-tensor" not in rules(m, weights="any")
    assert "weight-per-channel" in rules(qdq_conv_graph(), weights="per-tensor")


def test_int8_weight_initializer_breaks_85_only():
    m = qdq_conv_graph(weight_float=False)
    assert "weight-dq-initializer" in rules(m, trt_version="8.5")
    assert rules(m, trt_version="10") == set()


def test_int32_bias_dq():
    assert "bias-dq" in rules(qdq_conv_graph(int32_bias=True), trt_version="10")


def test_shared_q_breaks_85_only():
    m = qdq_conv_graph(shared_q=True)
    assert "shared-q" in rules(m, trt_version="8.5")
    assert "shared-q" not in rules(m, trt_version="10")


def test_opset_above_tensorrt_85():
    m = qdq_conv_graph(opset=19)
    assert "opset" in rules(m, trt_version="8.5")
    assert "opset" not in rules(m, trt_version="10")


def test_unsupported_op():
    g = helper.make_graph(
        [helper.make_node("Hardmax", ["x"], ["y"], name="hm")], "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 4])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 4])],
    )
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    assert "unsupported-op" in rules(m, trt_version="8.5")  # not in 8.5's matrix
    assert "unsupported-op" not in rules(m, trt_version="10")  # supported in 10.x


def test_cli_exit_codes(tmp_path, capsys):
    good, bad = tmp_path / "good.onnx", tmp_path / "bad.onnx"
    onnx.save(qdq_conv_graph(), good)
    onnx.save(qdq_conv_graph(act_zp=5), bad)
    assert main(["lint", str(good), "--target", "tensorrt"]) == 0
    assert "ok for TensorRT 8.5" in capsys.readouterr().out
    assert main(["lint", str(bad), "--target", "tensorrt"]) == 1
    out = capsys.readouterr().out
    assert "q_in (QuantizeLinear): [zero-point]" in out and "violation" in out


def test_non_onnx_file_is_a_one_line_error(tmp_path, capsys):
    p = tmp_path / "notes.onnx"
    p.write_text("this is not a protobuf\n" * 10)
    with pytest.raises(UserError, match="not an ONNX model"):
        lint_file(p)
    assert main(["lint", str(p), "--target", "tensorrt"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not an ONNX model" in err[0]
    assert main(["lint", str(tmp_path / "missing.onnx")]) == 2


def test_tool_tensorrt_output_passes(tmp_path, make_tiny_model):
    """The quantizer's tensorrt form of a real (tiny) detector passes both rule sets; its cpu form does not."""
    from export import quantize as qz
    from export.activation import swap_to_relu
    from export.calibration import CalibrationReader
    from export.onnx_export import attach_image_input, export_core, prepare_for_export, save_onnx

    model, _ = swap_to_relu(make_tiny_model())
    core = tmp_path / "core.onnx"
    save_onnx(export_core(prepare_for_export(model.eval()), (64, 64)), core)
    frames = np.random.default_rng(0).integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    cache = tmp_path / "ranges.json"
    qz.calibration_cache(core, CalibrationReader(frames), cache, qz.OP_TYPES)
    for prec in (qz.Precision(), qz.Precision("fp32", "fp32"), qz.Precision("int8", "int8")):
        trt = qz.quantize_core(core, None, "tensorrt", cache, prec)
        assert lint_model(trt, trt_version="8.5") == [], prec
        assert lint_model(attach_image_input(trt), trt_version="8.5") == []
        assert lint_model(trt, trt_version="10") == []
    cpu = qz.quantize_core(core, None, "cpu", cache, qz.Precision())
    r = rules(cpu)
    assert {"quant-type", "bias-dq", "weight-dq-initializer"} <= r


# ------------------------------------------------------------------------------------------- --target cpu


def cpu_conv_graph(w_int, w_type=np.int8, act_type=np.uint8):
    """x (uint8 activations) -> DQ -> Conv(DQ(int weights)) -> y: onnxruntime's QDQ cpu form."""
    w = np.asarray(w_int, dtype=w_type).reshape(len(w_int), 1, 1, -1)
    inits = [_init("x_scale", np.float32(1 / 255)), _init("x_zp", np.array(0, act_type)), _init("w_q", w),
             _init("w_scale", np.full(w.shape[0], 0.01, np.float32)), _init("w_zp", np.zeros(w.shape[0], w_type))]
    nodes = [
        helper.make_node("DequantizeLinear", ["x", "x_scale", "x_zp"], ["x_dq"], name="dq_x"),
        helper.make_node("DequantizeLinear", ["w_q", "w_scale", "w_zp"], ["w_dq"], name="dq_w", axis=0),
        helper.make_node("Conv", ["x_dq", "w_dq"], ["y"], name="conv"),
    ]
    tx = TensorProto.UINT8 if act_type == np.uint8 else TensorProto.INT8
    g = helper.make_graph(nodes, "cpu", [helper.make_tensor_value_info("x", tx, [1, 1, 1, w.shape[3]])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)], inits)
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])


def test_cpu_lint_flags_exactly_the_channels_that_can_saturate():
    from export.lint import lint_cpu

    avx2, vnni = {"x86_64", "avx2"}, {"x86_64", "avx2", "avx512", "avx512_vnni"}
    # channel 0: 127 + 2 = 129 > 128 (255 x 129 = 32,895 > 32,767); channel 1: 64 + 64 = 128 fits (32,640)
    m = cpu_conv_graph([[127, -2, 0, 1], [64, 64, -64, 3]])
    (v,) = lint_cpu(m, avx2)
    assert v.rule == "int16-saturation" and "1 of 2 output channels" in v.reason and "= 129 > 128" in v.reason
    assert lint_cpu(m, vnni) == [] and lint_cpu(m, {"arm64"}) == []  # int32 accumulation
    assert lint_cpu(cpu_conv_graph([[64, 64, 64, 64]]), avx2) == []  # 7-bit weights never saturate
    assert lint_cpu(cpu_conv_graph([[200, 200, 3, 4]], w_type=np.uint8), avx2) == []  # U8U8: widened first


def test_cpu_lint_command(tmp_path, capsys):
    p = tmp_path / "c.onnx"
    onnx.save(cpu_conv_graph([[127, 100, 0, 0]]), p)
    assert main(["lint", str(p), "--target", "cpu", "--isa", "avx2"]) == 1
    out = capsys.readouterr().out
    assert "int16-saturation" in out and "1 of 1 convolutions can saturate" in out
    assert main(["lint", str(p), "--target", "cpu", "--isa", "avx512_vnni"]) == 0
    assert "exact on" in capsys.readouterr().out
    assert main(["lint", str(p), "--target", "cpu", "--isa", "avx9"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--isa" in err[0] and "avx9" in err[0]


def test_cpu_lint_of_the_built_forms(tiny_bundle):
    # the shipped forms, checked as a deployer would on a CPU without VNNI
    assert main(["lint", str(tiny_bundle / "int8_cpu_u8s8_rr.onnx"), "--target", "cpu", "--isa", "avx2"]) == 0
    assert main(["lint", str(tiny_bundle / "int8_cpu_u8s8_rr_160x96.onnx"), "--target", "cpu", "--isa", "avx2,avx512"]) == 0
    assert main(["lint", str(tiny_bundle / "int8_cpu.onnx"), "--target", "cpu", "--isa", "avx2"]) == 1
