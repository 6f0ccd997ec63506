"""TensorRT's ONNX operator support, as data (read by :mod:`export.lint`).

Transcribed from the ONNX-TensorRT parser's published support matrix (``docs/operators.md`` of
onnx/onnx-tensorrt): the TensorRT 8.5 table (JetPack 5.x, the AGX Xavier's last release) and the
TensorRT 10.x table (JetPack 6.x, Orin). Only operators marked supported are listed; an operator
that is absent is unsupported. The value is the set of element types the operator's data input
may have.

Type codes: ``FP32 FP16 BF16 INT32 INT64 INT8 UINT8 BOOL FP8 FP4 INT4``.

Notes that matter for a quantized YOLOv5 graph:

* 8.5 accepts ONNX opsets up to 17. The 10.0 parser documents the inclusive range 9..20 (later
  10.x releases widen it; 20 is the bound every JetPack 6 TensorRT accepts).
* 8.5 has only "limited" INT32/INT64 support: INT64 is cast down to INT32, so INT64 counts as INT32.
* UINT8 is only a network input/output type (8.5 release notes; 10.x table note); inside the network
  it must be cast to a float type straight away.
* ``QuantizeLinear``/``DequantizeLinear``: zero point must be 0; DQ takes INT8 (8.5) or
  INT8/FP8/FP4/INT4 (10.x). No INT32 (bias) dequantization in either.
"""

from __future__ import annotations

_F = ("FP32", "FP16")
_FI = ("FP32", "FP16", "INT32")
_FI8 = ("FP32", "FP16", "INT8")
_ALL85 = ("FP32", "FP16", "INT32", "INT8", "BOOL")


def _t(*codes: str) -> frozenset[str]:
    return frozenset(codes)


# --- TensorRT 8.5 (opset <= 17) -------------------------------------------------------------------
OPS_8_5: dict[str, frozenset[str]] = {
    "Abs": _t(*_FI), "Acos": _t(*_F), "Acosh": _t(*_F), "Add": _t(*_FI), "And": _t("BOOL"),
    "ArgMax": _t(*_F), "ArgMin": _t(*_F), "Asin": _t(*_F), "Asinh": _t(*_F), "Atan": _t(*_F),
    "Atanh": _t(*_F), "AveragePool": _t("FP32", "FP16", "INT8", "INT32"), "BatchNormalization": _t(*_F),
    "Cast": _t(*_ALL85), "Ceil": _t(*_F), "Celu": _t(*_F), "Clip": _t(*_FI8), "Concat": _t(*_ALL85),
    "Constant": _t(*_ALL85), "ConstantOfShape": _t("FP32"), "Conv": _t(*_FI8), "ConvTranspose": _t(*_FI8),
    "Cos": _t(*_F), "Cosh": _t(*_F), "CumSum": _t(*_F), "DepthToSpace": _t(*_FI),
    "DequantizeLinear": _t("INT8"), "Div": _t(*_FI), "Dropout": _t(*_F), "Einsum": _t(*_F),
    "Elu": _t(*_FI8), "Equal": _t(*_FI), "Erf": _t(*_F), "Exp": _t(*_F),
    "Expand": _t("FP32", "FP16", "INT32", "BOOL"), "EyeLike": _t("FP32", "FP16", "INT32", "BOOL"),
    "Flatten": _t("FP32", "FP16", "INT32", "BOOL"), "Floor": _t(*_F),
    "Gather": _t(*_ALL85), "GatherElements": _t(*_ALL85), "GatherND": _t(*_ALL85), "Gemm": _t(*_FI8),
    "GlobalAveragePool": _t(*_FI8), "GlobalLpPool": _t(*_FI8), "GlobalMaxPool": _t(*_FI8),
    "Greater": _t(*_FI), "GreaterOrEqual": _t(*_FI), "GridSample": _t(*_F), "GRU": _t(*_F),
    "HardSwish": _t(*_FI8), "HardSigmoid": _t(*_FI8), "Identity": _t(*_ALL85),
    "If": _t("FP32", "FP16", "INT32", "BOOL"), "ImageScaler": _t(*_F), "InstanceNormalization": _t(*_F),
    "IsNaN": _t(*_FI), "LeakyRelu": _t(*_FI8), "Less": _t(*_FI), "LessOrEqual": _t(*_FI),
    "Log": _t(*_F), "LogSoftmax": _t(*_F), "Loop": _t("FP32", "FP16", "INT32", "BOOL"), "LRN": _t(*_F),
    "LSTM": _t(*_F), "LpNormalization": _t(*_F), "LpPool": _t(*_FI8), "MatMul": _t(*_F), "Max": _t(*_FI),
    "MaxPool": _t(*_FI8), "Mean": _t(*_FI), "MeanVarianceNormalization": _t(*_F), "Min": _t(*_FI),
    "Mod": _t(*_FI), "Mul": _t(*_FI), "Neg": _t(*_FI), "NonMaxSuppression": _t(*_F), "NonZero": _t(*_F),
    "Not": _t("BOOL"), "OneHot": _t("FP32", "FP16", "INT32", "BOOL"), "Or": _t("BOOL"),
    "Pad": _t("FP32", "FP16", "INT8", "INT32"), "ParametricSoftplus": _t(*_FI8), "Pow": _t(*_F),
    "PRelu": _t(*_FI8), "QuantizeLinear": _t(*_F), "RandomNormal": _t(*_F), "RandomNormalLike": _t(*_F),
    "RandomUniform": _t(*_F), "RandomUniformLike": _t(*_F), "Range": _t(*_FI), "Reciprocal": _t(*_F),
    "ReduceL1": _t(*_F), "ReduceL2": _t(*_F), "ReduceLogSum": _t(*_F), "ReduceLogSumExp": _t(*_F),
    "ReduceMax": _t(*_F), "ReduceMean": _t(*_F), "ReduceMin": _t(*_F), "ReduceProd": _t(*_F),
    "ReduceSum": _t(*_F), "ReduceSumSquare": _t(*_F), "Relu": _t(*_FI8), "Reshape": _t(*_ALL85),
    "Resize": _t(*_F), "ReverseSequence": _t(*_F), "RNN": _t(*_F), "RoiAlign": _t(*_F), "Round": _t(*_FI8),
    "ScaledTanh": _t(*_FI8), "Scan": _t(*_F), "Scatter": _t("FP32", "FP16", "INT8", "INT32"),
    "ScatterElements": _t("FP32", "FP16", "INT8", "INT32"), "ScatterND": _t("FP32", "FP16", "INT8", "INT32"),
    "Selu": _t(*_FI8), "Shape": _t(*_ALL85), "Shrink": _t(*_FI), "Sigmoid": _t(*_FI8),
    "Sign": _t("FP32", "FP16", "INT8", "INT32"), "Sin": _t(*_F), "Sinh": _t(*_F), "Size": _t(*_ALL85),
    "Slice": _t(*_ALL85), "Softmax": _t(*_F), "Softplus": _t(*_FI8), "Softsign": _t(*_FI8),
    "SpaceToDepth": _t(*_FI), "Split": _t("FP32", "FP16", "INT32", "BOOL"), "Sqrt": _t(*_F),
    "Squeeze": _t(*_ALL85), "Sub": _t(*_FI), "Sum": _t(*_FI), "Tan": _t(*_F), "Tanh": _t(*_FI8),
    "ThresholdedRelu": _t(*_FI8), "Tile": _t("FP32", "FP16", "INT32", "BOOL"), "TopK": _t(*_F),
    "Transpose": _t(*_ALL85), "Trilu": _t(*_ALL85), "Unsqueeze": _t(*_ALL85), "Upsample": _t(*_F),
    "Where": _t("FP32", "FP16", "INT32", "BOOL"), "Xor": _t("BOOL"),
}

# --- TensorRT 10.x ---------------------------------------------------------------------------------
_G = ("FP32", "FP16", "BF16")
_GI = ("FP32", "FP16", "BF16", "INT32", "INT64")
_GIB = ("FP32", "FP16", "BF16", "INT32", "INT64", "BOOL")

OPS_10: dict[str, frozenset[str]] = {
    "Abs": _t(*_GI), "Acos": _t(*_G), "Acosh": _t(*_G), "Add": _t(*_GI), "And": _t("BOOL"),
    "ArgMax": _t(*_GI), "ArgMin": _t(*_GI), "Asin": _t(*_G), "Asinh": _t(*_G), "Atan": _t(*_G),
    "Atanh": _t(*_G), "Attention": _t(*_G, "INT8", "FP8"), "AveragePool": _t(*_G),
    "BatchNormalization": _t(*_G), "BlackmanWindow": _t("FP32", "FP16"),
    "Cast": _t(*_GIB, "UINT8"), "CastLike": _t(*_GIB, "UINT8"), "Ceil": _t(*_G), "Celu": _t(*_G),
    "Clip": _t(*_G), "Concat": _t(*_GIB), "Constant": _t(*_GIB, "FP8", "FP4", "INT4"),
    "ConstantOfShape": _t(*_GIB, "FP8", "FP4", "INT4"), "Conv": _t(*_G), "ConvTranspose": _t(*_G),
    "Cos": _t(*_G), "Cosh": _t(*_G), "CumSum": _t(*_G), "DeformConv": _t("FP32", "FP16"),
    "DepthToSpace": _t(*_GI), "DequantizeLinear": _t("INT8", "FP8", "FP4", "INT4"), "Div": _t(*_GI),
    "Dropout": _t(*_G), "Einsum": _t(*_G), "Elu": _t(*_G), "Equal": _t(*_GI), "Erf": _t(*_G),
    "Exp": _t(*_G), "Expand": _t(*_GIB), "EyeLike": _t(*_GIB), "Flatten": _t(*_GIB), "Floor": _t(*_G),
    "Gather": _t(*_GIB), "GatherElements": _t(*_GIB), "GatherND": _t(*_GIB), "Gelu": _t(*_GI, "INT8"),
    "Gemm": _t(*_G), "GlobalAveragePool": _t(*_G), "GlobalLpPool": _t(*_G), "GlobalMaxPool": _t(*_G),
    "Greater": _t(*_GI), "GreaterOrEqual": _t(*_GI), "GridSample": _t("FP32", "FP16"),
    "GroupNormalization": _t(*_G), "GRU": _t(*_G), "HammingWindow": _t("FP32", "FP16"),
    "HannWindow": _t("FP32", "FP16"), "HardSigmoid": _t(*_G), "HardSwish": _t(*_G), "Hardmax": _t(*_G),
    "Identity": _t(*_GIB), "If": _t(*_GIB), "ImageScaler": _t(*_G), "InstanceNormalization": _t(*_G),
    "IsInf": _t(*_G), "IsNaN": _t(*_GI), "LayerNormalization": _t(*_G), "LeakyRelu": _t(*_G),
    "Less": _t(*_GI), "LessOrEqual": _t(*_GI), "Log": _t(*_G), "LogSoftmax": _t(*_G), "Loop": _t(*_GIB),
    "LRN": _t(*_G), "LSTM": _t(*_G), "LpNormalization": _t(*_G), "LpPool": _t(*_G), "MatMul": _t(*_G),
    "Max": _t(*_GI), "MaxPool": _t(*_G), "Mean": _t(*_GI, "FP8"), "MeanVarianceNormalization": _t(*_G),
    "Min": _t(*_GI), "Mish": _t("FP32", "FP16"), "Mod": _t(*_GI), "Mul": _t(*_GI), "Neg": _t(*_GI),
    "NonMaxSuppression": _t("FP32", "FP16"), "NonZero": _t("FP32", "FP16"), "Not": _t("BOOL"),
    "OneHot": _t(*_GIB), "Or": _t("BOOL"), "Pad": _t(*_GI), "ParametricSoftplus": _t(*_G), "Pow": _t(*_GI),
    "PRelu": _t(*_G), "QuantizeLinear": _t(*_G), "RandomNormal": _t(*_G), "RandomNormalLike": _t(*_G),
    "RandomUniform": _t(*_G), "RandomUniformLike": _t(*_G), "Range": _t(*_GI), "Reciprocal": _t(*_G),
    "ReduceL1": _t(*_GI), "ReduceL2": _t(*_GI), "ReduceLogSum": _t(*_GI), "ReduceLogSumExp": _t(*_GI),
    "ReduceMax": _t(*_GI), "ReduceMean": _t(*_GI), "ReduceMin": _t(*_GI), "ReduceProd": _t(*_GI),
    "ReduceSum": _t(*_GI), "ReduceSumSquare": _t(*_GI), "Relu": _t(*_GI), "Reshape": _t(*_GIB),
    "Resize": _t(*_G), "ReverseSequence": _t(*_GIB), "RMSNormalization": _t(*_G), "RNN": _t(*_G),
    "RoiAlign": _t("FP32", "FP16"), "RotaryEmbedding": _t(*_G), "Round": _t(*_G), "STFT": _t("FP32"),
    "ScaledTanh": _t(*_G), "Scan": _t(*_G), "Scatter": _t(*_GI), "ScatterElements": _t(*_GI),
    "ScatterND": _t(*_GI), "Selu": _t(*_G), "Shape": _t(*_GIB), "Shrink": _t(*_GI), "Sigmoid": _t(*_G),
    "Sign": _t(*_GI), "Sin": _t(*_G), "Sinh": _t(*_G), "Size": _t(*_GIB), "Slice": _t(*_GIB),
    "Softmax": _t(*_G), "Softplus": _t(*_G), "Softsign": _t(*_G), "SpaceToDepth": _t(*_GI),
    "Split": _t(*_GIB), "Sqrt": _t(*_G), "Squeeze": _t(*_GIB), "Sub": _t(*_GI), "Sum": _t(*_GI),
    "Tan": _t(*_G), "Tanh": _t(*_G), "TensorScatter": _t("FP32", "FP16", "BF16", "INT32"),
    "ThresholdedRelu": _t(*_G), "Tile": _t(*_GIB), "TopK": _t(*_GI), "Transpose": _t(*_GIB),
    "Trilu": _t(*_GIB), "Unsqueeze": _t(*_GIB), "Upsample": _t(*_G), "Where": _t(*_GIB), "Xor": _t("BOOL"),
}

# Rule sets: opset range, op table, and the Q/DQ rules that differ between versions.
RULESETS: dict[str, dict] = {
    "8.5": {
        "label": "TensorRT 8.5 (JetPack 5.x, AGX Xavier)",
        "opset": (7, 17),
        "ops": OPS_8_5,
        "int64_as_int32": True,
        # 8.5's explicit-quantization path: DequantizeLinear only on activations coming out of a
        # QuantizeLinear; weights stay float initializers behind their own Q/DQ pair; one DQ per Q.
        "dq_input_must_be_q": True,
        "one_dq_per_q": True,
    },
    "10": {
        "label": "TensorRT 10.x (JetPack 6.x, Orin)",
        "opset": (9, 20),
        "ops": OPS_10,
        "int64_as_int32": False,
        "dq_input_must_be_q": False,  # int8 weight initializers straight into DQ are accepted
        "one_dq_per_q": False,
    },
}

# Attribute restrictions the parser documents (Resize) or that the parser rejects (pool indices).
RESIZE_COORDINATE_MODES = frozenset(
    {"half_pixel", "pytorch_half_pixel", "tf_half_pixel_for_nn", "asymmetric", "align_corners"}
)
RESIZE_MODES = frozenset({"nearest", "linear"})
RESIZE_NEAREST_MODES = frozenset({"floor", "ceil", "round_prefer_floor", "round_prefer_ceil"})
