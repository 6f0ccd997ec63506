"""Per-layer INT8 sensitivity and ``--fp32-layers``: layers kept in float really lose their Q/DQ,
the screen's errors and ranking against independent recomputation, the greedy auto search on a
hand-made case, the TensorRT flags, and the errors for bad input."""

from __future__ import annotations

import json
import subprocess

import cv2
import numpy as np
import onnx
import pytest
import torch

from earlap.errors import OptionError
from export import pipeline
from export import quantize as qz
from export import sensitivity as sens
from export import tensorrt as trt
from export.onnx_export import export_core, ort_session, prepare_for_export, save_onnx, to_graph_input
from export.options import BuildOptions

IMGSZ = (96, 64)


@pytest.fixture(scope="module")
def tiny(make_tiny_model, tmp_path_factory):
    """A tiny ReLU core whose Detect objectness is ~0.5 (biases zeroed: a random model's upstream
    prior keeps every confidence near 0, so there would be nothing to compare) and its MinMax ranges."""
    from export.activation import swap_to_relu

    d = tmp_path_factory.mktemp("sens")
    model, _ = swap_to_relu(make_tiny_model())
    with torch.no_grad():
        for m in model.model[-1].m:
            m.bias.zero_()
    core = d / "core.onnx"
    save_onnx(export_core(prepare_for_export(model.eval()), IMGSZ), core)
    rng = np.random.default_rng(0)
    frames = np.stack([cv2.GaussianBlur(rng.integers(0, 256, (IMGSZ[1], IMGSZ[0], 3), dtype=np.uint8), (0, 0), 2)
                       for _ in range(4)])
    ranges = pipeline.calibrate(core, frames, d / "ranges.json")
    return core, ranges, frames


_MADE: dict = {}


def _quantized(core, ranges, target, *layers):
    """The cpu (u8s8_rr) or tensorrt graph with ``layers`` in float, made once per module (tests share them)."""
    key = (str(core), target, layers)
    if key not in _MADE:
        _MADE[key] = qz.quantize_core(core, None, target, ranges, qz.Precision(fp32_layers=layers), form="u8s8_rr")
    return _MADE[key]


def _dq_inputs(q, node_name):
    """Which inputs of the node come out of a DequantizeLinear (0: activation, 1: weight)."""
    producer = {o: n for n in q.graph.node for o in n.output}
    node = next(n for n in q.graph.node if n.name == node_name)
    return [k for k, i in enumerate(node.input[:2]) if producer.get(i) is not None and producer[i].op_type == "DequantizeLinear"]


def _n(q, op):
    return sum(n.op_type == op for n in q.graph.node)


@pytest.mark.parametrize("target", qz.TARGETS)
def test_a_layer_left_in_float_loses_its_qdq(tiny, target):
    core, ranges, _ = tiny
    layers = qz.quantizable_convs(onnx.load(str(core)))
    name = layers[5]
    q8, qf = _quantized(core, ranges, target), _quantized(core, ranges, target, name)
    assert _dq_inputs(q8, name) == [0, 1]  # all-INT8: activation and weight dequantized
    assert _dq_inputs(qf, name) == []  # float: reads the float activation and the float weight
    assert _n(qf, "QuantizeLinear") < _n(q8, "QuantizeLinear") and _n(qf, "DequantizeLinear") < _n(q8, "DequantizeLinear")
    # the float weight is the core's own, bit for bit
    core_w = {t.name: onnx.numpy_helper.to_array(t) for t in onnx.load(str(core)).graph.initializer}
    wname = next(n for n in qf.graph.node if n.name == name).input[1]
    qf_w = {t.name: onnx.numpy_helper.to_array(t) for t in qf.graph.initializer}
    np.testing.assert_array_equal(qf_w[wname], core_w[wname])
    for other in (layers[4], layers[6]):  # the neighbours stay quantized
        assert _dq_inputs(qf, other) == [0, 1]
    # the record says it, and the float list is in graph order with the Detect/first-conv knobs
    d = qz.describe(target, qz.Precision(fp32_layers=(name,)), 4, fp32_convs=qz.float_convs(onnx.load(str(core)), qz.Precision(fp32_layers=(name,))))
    assert d["fp32_layers"] == [name] and d["fp32_convs"] == [name]
    both = qz.float_convs(onnx.load(str(core)), qz.Precision(first_conv="fp32", fp32_layers=(name,)))
    assert both == [layers[0], name]


def test_a_float_layer_reads_what_the_core_computes(tiny):
    """The cpu form folds each ReLU into the next Q's range (the tensor behind the Q is the conv's
    output before its ReLU): a layer kept in float gets that ReLU back, so its input, and hence
    its own output, equal the FP32 core's wherever its producer's input is exact (the first layers)."""
    core, ranges, frames = tiny
    layers = qz.quantizable_convs(onnx.load(str(core)))
    name = layers[1]  # /model.1/conv/Conv reads model.0's ReLU output
    q = _quantized(core, ranges, "cpu", layers[0], name)  # model.0 float too: model.1's input is then exact
    producer = {o: n for n in q.graph.node for o in n.output}
    node = next(n for n in q.graph.node if n.name == name)
    assert producer[node.input[0]].op_type == "Relu"
    probe = onnx.helper.make_tensor_value_info(node.output[0], onnx.TensorProto.FLOAT, None)
    x = to_graph_input(frames[:1], "float32_nchw", "rgb")

    def tensor(m):
        m = onnx.ModelProto.FromString(m.SerializeToString())
        m.graph.output.append(probe)
        return ort_session(m.SerializeToString(), optimization="disable").run([node.output[0]], {"images": x})[0]

    want = tensor(onnx.load(str(core)))
    np.testing.assert_allclose(tensor(q), want, rtol=1e-5, atol=1e-5 * float(np.abs(want).max()))


def test_alone_quantized_quantizes_only_that_layer(tiny):
    core, ranges, _ = tiny
    layers = qz.quantizable_convs(onnx.load(str(core)))
    q = pipeline.quantize(pipeline.GraphSpec("t", "cpu"), core, ranges, nodes_to_quantize=[layers[3]])
    assert _dq_inputs(q, layers[3]) == [0, 1]
    # every other node reads float (a sibling of a C3 shares the input tensor: it reads the float one too)
    producer = {o: n for n in q.graph.node for o in n.output}
    for n in q.graph.node:
        if n.name != layers[3] and n.op_type not in ("QuantizeLinear", "DequantizeLinear"):
            assert not any(producer.get(i) is not None and producer[i].op_type == "DequantizeLinear" for i in n.input), n.name
    assert _n(q, "QuantizeLinear") == 1  # the activation (the weight is stored int8 behind its DQ)


def test_an_unknown_layer_is_refused(tiny):
    core, ranges, _ = tiny
    with pytest.raises(ValueError, match="not a Conv node"):
        qz.quantize_core(core, None, "cpu", ranges, qz.Precision(fp32_layers=("/model.99/conv/Conv",)))
    with pytest.raises(ValueError):
        qz.Precision(fp32_layers="/model.2/cv1/conv/Conv")  # a string is not a list of names


def test_output_error():
    rng = np.random.default_rng(1)
    ref = rng.random((2, 50, 7)).astype(np.float32)
    assert sens.output_error(ref, ref) == 0.0
    y = ref.copy()
    y[..., 5:] += 0.1  # every class score +0.1: confidence + 0.1 x objectness
    want = float(np.mean(0.1 * ref[..., 4:5].astype(np.float64) * np.ones_like(ref[..., 5:])))
    assert sens.output_error(y, ref, floor=0.0) == pytest.approx(want, rel=1e-5)
    quiet = np.zeros_like(ref)
    assert sens.output_error(quiet, quiet) == 0.0  # nothing above the floor


def test_screen_errors_and_ranking_match_a_recomputation(tiny):
    core, ranges, frames = tiny
    layers = qz.quantizable_convs(onnx.load(str(core)))
    pick = [layers[5], layers[-1]]  # a backbone conv, a Detect conv
    spec = pipeline.GraphSpec("t", "cpu", "u8s8_rr")
    sc = sens.screen(core, ranges, spec, frames[:2], layers=pick, progress=False)
    xs = [to_graph_input(f[None], "float32_nchw", "rgb") for f in frames[:2]]

    def run(src):
        s = ort_session(src.SerializeToString() if hasattr(src, "SerializeToString") else str(src), optimization="all")
        return np.concatenate([s.run(None, {"images": x})[0] for x in xs])

    ref = run(core)
    all8 = run(_quantized(core, ranges, "cpu"))
    assert sc["all_int8_error"] == pytest.approx(sens.output_error(all8, ref), rel=1e-6) and sc["all_int8_error"] > 0
    rows = {r["layer"]: r for r in sc["rows"]}
    # the error recomputed straight from quantize_core and onnxruntime
    yf = run(_quantized(core, ranges, "cpu", pick[0]))
    assert rows[pick[0]]["float_error"] == pytest.approx(sens.output_error(yf, ref), rel=1e-6)
    for name in pick:
        assert rows[name]["gain"] == pytest.approx(sc["all_int8_error"] - rows[name]["float_error"], abs=1e-12)
        assert rows[name]["alone_error"] >= 0
    gains = [rows[n]["gain"] for n in sc["ranking"]]
    assert sorted(sc["ranking"]) == sorted(pick) and gains == sorted(gains, reverse=True)


def test_choose_fp32_layers_is_minimal_in_a_hand_made_case():
    # ranking a, b, c, d; the target is met by b alone, or a+c; a alone helps least
    score = {frozenset(): 0.40, frozenset("a"): 0.41, frozenset("b"): 0.495, frozenset("ab"): 0.496,
             frozenset("c"): 0.45, frozenset("ac"): 0.497, frozenset("abc"): 0.50}
    calls = []

    def map50_of(layers):
        calls.append(tuple(layers))
        return score.get(frozenset(layers), 0.3)

    res = sens.choose_fp32_layers(list("abcd"), map50_of, ref_map50=0.50, points=0.5)
    assert res["met"] and res["layers"] == ["b"] and res["map50"] == 0.495
    # greedy: (), a, a+b (met), then the drop pass finds b alone; nothing evaluated twice
    assert calls == [(), ("a",), ("a", "b"), ("b",)] and len(res["trials"]) == len(calls)
    # already within: nothing kept float, one evaluation
    assert sens.choose_fp32_layers(list("abcd"), lambda ls: 0.499, 0.50, 0.5)["layers"] == []
    # never met within max_layers: the most accurate set tried, flagged
    res = sens.choose_fp32_layers(list("abcd"), lambda ls: 0.40 + 0.01 * len(ls), 0.50, 0.5, max_layers=2)
    assert not res["met"] and res["layers"] == ["a", "b"]


def test_auto_keeps_the_layer_the_screen_ranks_first(tiny):
    core, ranges, frames = tiny
    layers = qz.quantizable_convs(onnx.load(str(core)))
    pick = [layers[1], layers[-2]]
    spec = pipeline.GraphSpec("t", "cpu", "u8s8_rr")
    seen = []

    def map50_of(ls):  # any layer in float meets the target: the search must take the screen's first
        seen.append(tuple(ls))
        return 0.6 if ls else 0.5

    res = sens.auto_fp32_layers(core, ranges, spec, frames[:2], points=0.5, ref_map50=0.6, layers=pick, progress=False,
                                map50_of=map50_of)
    rows = res["screen"]["rows"]
    top = max(rows, key=lambda r: r["gain"])["layer"]
    assert {r["layer"] for r in rows} == set(pick) and all("alone_error" not in r for r in rows)  # float mode only
    assert res["met"] and res["layers"] == [top] and seen == [(), (top,)]
    # already within: no screen at all
    res = sens.auto_fp32_layers(core, ranges, spec, frames[:2], points=0.5, ref_map50=0.6, map50_of=lambda ls: 0.6)
    assert res["layers"] == [] and res["screen"] is None


def test_build_script_layer_precisions(tmp_path):
    p = tmp_path / "build_engine.sh"
    names = ["/model.2/cv1/conv/Conv", "/model.24/m.0/Conv"]
    trt.write_build_script(p, [{"name": "tensorrt", "onnx": "int8_tensorrt.onnx", "explicit": True, "fp32_layers": names},
                               {"name": "reference", "onnx": "fp32.onnx", "explicit": False, "calib": "tensorrt/fp32.calib"}])
    text = p.read_text()
    assert subprocess.run(["bash", "-n", str(p)]).returncode == 0
    line = next(ln for ln in text.splitlines() if '--onnx="$BUNDLE/int8_tensorrt.onnx"' in ln)
    assert "--layerPrecisions=/model.2/cv1/conv/Conv:fp32,/model.24/m.0/Conv:fp32 --precisionConstraints=obey" in line
    ref_line = next(ln for ln in text.splitlines() if '--onnx="$BUNDLE/fp32.onnx"' in ln)
    assert "layerPrecisions" not in ref_line  # none given for that engine
    assert trt.layer_precision_flags([]) == []
    with pytest.raises(ValueError):
        trt.layer_precision_flags(["a,b"])


@pytest.mark.parametrize("bad", ["auto:0", "auto:-1", "auto:x", "auto:", "auto", "auto:nan", ","])
def test_bad_fp32_layers_values(bad):
    with pytest.raises(OptionError, match="fp32_layers"):
        BuildOptions(int8=True, calib="x", data="d.yaml", fp32_layers=bad)


def test_fp32_layers_combinations():
    assert BuildOptions(int8=True, calib="x", data="d.yaml", fp32_layers="auto:0.5").fp32_auto == 0.5
    assert BuildOptions(int8=True, calib="x", fp32_layers=" /a/Conv, /b/Conv,/a/Conv").fp32_names == ("/a/Conv", "/b/Conv")
    with pytest.raises(OptionError, match="add int8"):
        BuildOptions(fp32_layers="/a/Conv")
    with pytest.raises(OptionError, match="give data"):
        BuildOptions(int8=True, calib="x", fp32_layers="auto:0.5")


def test_cli_unknown_layer_is_one_line_exit_2_nothing_written(tiny_ckpt, tiny_data, tmp_path, capsys):
    from export.cli import main

    out = tmp_path / "b"
    rc = main(["build", str(tiny_ckpt), "--out", str(out), "--imgsz", *map(str, IMGSZ), "--int8", "--calib", str(tiny_data),
               "--calib-images", "2", "--fp32-layers", "/model.2/cv1/conv/Conv,/model.77/nope/Conv"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--fp32-layers" in err[0] and "/model.77/nope/Conv" in err[0]
    assert not out.exists() and list(tmp_path.iterdir()) == []
    rc = main(["build", str(tiny_ckpt), "--out", str(out), "--int8", "--calib", str(tiny_data), "--data", str(tiny_data),
               "--fp32-layers", "auto:0"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--fp32-layers" in err[0] and not out.exists()


def test_build_auto_keeps_the_fewest_layers(tiny_ckpt, tiny_data, tmp_path, monkeypatch):
    """``--fp32-layers auto`` in the build, with a stand-in evaluation whose mAP50 says exactly what
    the graph keeps in float (0.60 for FP32 or any Conv float, 0.50 all-INT8), on a screen of two
    layers: the build keeps the one the screen ranks first, and nothing else; the list is in both
    INT8 graphs (their quantization records, their Conv reads float) and in both TensorRT engines'
    commands. (The named form, ``--fp32-layers NAME,...``, is the same Precision list.)"""
    from types import SimpleNamespace

    from export.cli import main

    orig = qz.quantizable_convs
    screened = {}

    def two(proto, precision=None):
        got = orig(proto, precision)
        screened["layers"] = [got[3], got[7]]
        return screened["layers"]

    def float_convs_in(path):
        m = onnx.load(str(path))
        producer = {o: n.op_type for n in m.graph.node for o in n.output}
        return [n.name for n in m.graph.node if n.op_type == "Conv" and producer.get(n.input[1]) != "DequantizeLinear"]

    def fake_graph_eval(path, *a, **k):
        m = onnx.load(str(path))
        fp32 = not any(n.op_type == "QuantizeLinear" for n in m.graph.node)
        return SimpleNamespace(map50=0.60 if fp32 or float_convs_in(path) else 0.50, map=0.3, n_images=1, thresholds={})

    monkeypatch.setattr(qz, "quantizable_convs", two)
    monkeypatch.setattr(pipeline, "evaluate_graph", fake_graph_eval)
    monkeypatch.setattr(pipeline, "evaluate_model", lambda *a, **k: SimpleNamespace(map50=0.6, map=0.3, n_images=1, thresholds={}))
    out = tmp_path / "b"
    rc = main(["build", str(tiny_ckpt), "--out", str(out), "--imgsz", *map(str, IMGSZ), "--int8", "--calib", str(tiny_data),
               "--calib-images", "2", "--data", str(tiny_data), "--cpu-forms", "u8s8",
               "--int8-first-conv", "int8", "--int8-detect", "int8-float-out", "--fp32-layers", "auto:0.5", "--latency-runs", "0"])
    assert rc == 0
    info = json.loads((out / "bundle.json").read_text())
    rec = info["provenance"]["int8_precision"]["fp32_layers_auto"][0]
    chosen = rec["layers"]
    assert rec["met"] and len(chosen) == 1 and chosen[0] in screened["layers"] and rec["ranking"][0] == chosen[0]
    assert [t["map50"] for t in rec["trials"]] == [0.5, 0.6]  # all-INT8, then the first of the ranking
    for key in ("cpu", "tensorrt"):
        g = info["graphs"][key]
        assert g["quantization"]["fp32_layers"] == g["quantization"]["fp32_convs"] == chosen
        assert f"{chosen[0]} (--fp32-layers)" in g["fp32_layers"]
        assert float_convs_in(out / g["file"]) == chosen
    script = (out / "tensorrt" / "build_engine.sh").read_text()
    assert subprocess.run(["bash", "-n", str(out / "tensorrt" / "build_engine.sh")]).returncode == 0
    assert script.count(f"--layerPrecisions={chosen[0]}:fp32 --precisionConstraints=obey") == 2  # explicit and implicit INT8
