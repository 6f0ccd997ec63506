"""export.pipeline: graph specs, the one graph maker, and edge-export speed's variants made through it."""

from __future__ import annotations

import dataclasses
import types

import numpy as np
import onnx
import pytest

from earlap.errors import UserError
from export import pipeline
from export import quantize as qz
from export.pipeline import GraphSpec

IMGSZ = (64, 64)


def _frames(n=2, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (n, IMGSZ[1], IMGSZ[0], 3), dtype=np.uint8)


def _input_type(path) -> int:
    return onnx.load(str(path)).graph.input[0].type.tensor_type.elem_type


def test_spec_validates_and_states_its_folding():
    with pytest.raises(ValueError, match="target must be one of fp32, cpu, tensorrt"):
        GraphSpec("relu", "gpu")
    with pytest.raises(ValueError, match="cpu_form"):
        GraphSpec("relu", "cpu", "u4s4")
    with pytest.raises(ValueError, match="channels"):
        GraphSpec("relu", channels="rbg")
    # the first Q/DQ pair is folded into the image input only where the activations are uint8
    assert GraphSpec("relu", "cpu", image_input=True).fold_first_q
    assert GraphSpec("relu", "cpu", "u8s8_rr", image_input=True).fold_first_q
    assert not GraphSpec("relu", "cpu", "s8s8", image_input=True).fold_first_q
    assert not GraphSpec("relu", "tensorrt", image_input=True).fold_first_q
    assert not GraphSpec("relu", image_input=True).fold_first_q and not GraphSpec("relu", "cpu").fold_first_q
    d8 = GraphSpec("pruned", "cpu", precision=qz.Precision("int8", "int8"))
    assert d8 == GraphSpec("pruned", "cpu", precision=qz.Precision("int8", "int8")) and d8 in {d8}  # frozen, hashable
    with pytest.raises(dataclasses.FrozenInstanceError):
        d8.target = "tensorrt"


def test_a_spec_made_by_the_pipeline_is_byte_identical_to_the_chain_by_hand(tmp_path, make_tiny_model):
    """model_graph (core export -> cached ranges -> quantize_core -> attach_image_input) computes
    exactly what export's own functions give when chained by hand."""
    from export.calibration import CalibrationReader
    from export.onnx_export import attach_image_input, export_core, prepare_for_export, save_onnx

    model, _ = pipeline.swap(make_tiny_model())
    model.eval()
    frames = _frames()
    spec = GraphSpec("relu", "cpu", "u8s8_rr", image_input=True, channels="bgr")
    timings: dict = {}
    made = pipeline.model_graph(spec, model, IMGSZ, tmp_path / "work", frames=frames, timings=timings)
    assert sorted(p.name for p in (tmp_path / "work").iterdir()) == [
        "relu-64x64-b1-bgr-core.onnx", "relu-64x64-b1-bgr-cpu-u8s8_rr-img.onnx", "relu-64x64-bgr-ranges.json"]
    assert set(timings) == {p.name for p in (tmp_path / "work").iterdir()} and min(timings.values()) >= 0

    core = tmp_path / "core.onnx"
    save_onnx(export_core(prepare_for_export(model, "bgr"), IMGSZ), core)
    ranges = tmp_path / "ranges.json"
    qz.calibration_cache(core, CalibrationReader(frames, channels="bgr"), ranges, qz.OP_TYPES)
    by_hand = attach_image_input(qz.quantize_core(core, None, "cpu", ranges, qz.Precision(), form="u8s8_rr"), fold_first_q=True)
    save_onnx(by_hand, tmp_path / "by_hand.onnx")
    assert made.read_bytes() == (tmp_path / "by_hand.onnx").read_bytes()

    # a second call reuses every file (nothing is made again)
    again: dict = {}
    assert pipeline.model_graph(spec, model, IMGSZ, tmp_path / "work", frames=frames, timings=again) == made
    assert again == {}
    # an FP32 spec without image input is the core file itself; INT8 needs ranges
    fp32 = GraphSpec("relu", channels="bgr")
    assert pipeline.model_graph(fp32, model, IMGSZ, tmp_path / "work") == tmp_path / "work" / "relu-64x64-b1-bgr-core.onnx"
    with pytest.raises(ValueError, match="needs calibration ranges"):
        pipeline.make_graph(spec, tmp_path / "work" / "relu-64x64-b1-bgr-core.onnx")
    img = pipeline.graph_file(GraphSpec("relu", image_input=True, channels="bgr"), tmp_path / "img.onnx", core)
    assert _input_type(img) == onnx.TensorProto.UINT8 and _input_type(core) == onnx.TensorProto.FLOAT


def test_speed_variants_are_a_table_made_through_the_pipeline(tmp_path, monkeypatch, make_tiny_model):
    """Every variant of edge-export speed is its table's GraphSpec, made by export.pipeline.make_graph
    with the quantize_core settings the spec says (calibration and quantization stubbed: the test
    above checks the real chain)."""
    from pathlib import Path

    from export import speed

    relu_small = pipeline.swap(make_tiny_model(seed=1))[0].eval()  # stands in for the pruned model (pruning is tested elsewhere)
    monkeypatch.setattr(pipeline, "random_model", lambda cfg, nc, seed=0: make_tiny_model().eval())
    monkeypatch.setattr(pipeline, "prune", lambda model, **kw: types.SimpleNamespace(
        model=relu_small, as_dict=lambda: {"target": kw["size"], "achieved": kw["size"], "ratio": 0.1, "round_to": kw["round_to"]}))
    monkeypatch.setattr(qz, "calibration_cache", lambda core, reader, path, ops, **kw: Path(path).write_text("{}"))
    quantized = {}
    monkeypatch.setattr(qz, "quantize_core", lambda core, out, target, ranges, prec, **kw: quantized.update(
        {Path(core).name.split("-")[0] + " " + target + " " + repr(sorted(kw.items())) + " " + repr(prec): 1}) or onnx.load(str(core)))
    made = []
    real = pipeline.make_graph

    def spy(spec, core, ranges=None, **kw):
        made.append(spec)
        return real(spec, core, ranges, **kw)

    monkeypatch.setattr(pipeline, "make_graph", spy)
    names = list(speed.VARIANTS)
    built = speed.build_variants(names, "yolov5n", 2, IMGSZ, tmp_path / "w", 0.2, 8, 1, 0, log=lambda m: None)
    assert made == [speed.VARIANTS[n] for n in names]
    assert list(built["paths"]) == names and built["info"]["pruned"]["round_to"] == 8
    p8, pd8 = repr(qz.Precision()), repr(qz.Precision("int8", "int8"))
    assert set(quantized) == {  # what the variants asked of quantize_core (as the if/elif did)
        f"relu cpu [('form', 'u8s8')] {p8}", f"pruned cpu [('form', 'u8s8')] {p8}",
        f"pruned cpu [('form', 'u8s8'), ('per_channel_cpu', False)] {p8}", f"pruned cpu [('form', 'u8s8')] {pd8}",
        f"pruned tensorrt [] {p8}"}
    for n, p in built["paths"].items():
        assert p == tmp_path / "w" / f"{n}.onnx"
        want = onnx.TensorProto.UINT8 if speed.VARIANTS[n].image_input else onnx.TensorProto.FLOAT
        assert _input_type(p) == want, n
    # graphs already in the work folder are reused, not made again
    made.clear()
    speed.build_variants(names[:3], "yolov5n", 2, IMGSZ, tmp_path / "w", 0.2, 8, 1, 0, log=lambda m: None)
    assert made == []


def test_unknown_variant_is_one_line_before_any_work(tmp_path, capsys, monkeypatch):
    from export import speed
    from export.cli import main

    monkeypatch.setattr(pipeline, "random_model", lambda *a, **k: pytest.fail("built a model for a bad variant list"))
    with pytest.raises(UserError, match=r"^--variants: unknown variant 'cpu-fast'; known: fp32-silu, fp32-relu, "):
        speed.build_variants(["fp32-silu", "cpu-fast"], "yolov5n", 2, IMGSZ, tmp_path, 0.2, 8, 1, 0)
    assert main(["speed", "--variants", "fp32-silu,cpu-fast", "--work", str(tmp_path / "w")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown variant 'cpu-fast'" in err[0] and "trt-pruned" in err[0], err
    assert not (tmp_path / "w").exists() or not any((tmp_path / "w").iterdir())


def test_build_makes_its_int8_graphs_through_the_pipeline(tiny_ckpt, tiny_data, tmp_path, monkeypatch):
    from export.build import build
    from export.options import BuildOptions

    made = []
    real = pipeline.make_graph
    monkeypatch.setattr(pipeline, "make_graph", lambda spec, *a, **k: made.append(spec) or real(spec, *a, **k))
    opts = BuildOptions(imgsz=(64, 64), relu=True, int8=True, calib=str(tiny_data), calib_images=2, image_input=True,
                        channels="bgr", latency_runs=0, cpu_forms="u8s8,s8s8")
    build(tiny_ckpt, tmp_path / "b", opts)
    assert [(s.target, s.cpu_form if s.target == "cpu" else None) for s in made] == [
        ("cpu", "u8s8"), ("cpu", "s8s8"), ("tensorrt", None)]
    assert all(s.image_input and s.channels == "bgr" and s.per_channel for s in made)
    assert [s.fold_first_q for s in made] == [True, False, False]


def test_speed_json_records_what_the_table_prints(tmp_path, monkeypatch, make_tiny_model, capsys):
    """``edge-export speed --json``: every variant's medians and CPU time per run, the speed-ups
    against the first variant (recomputed here from the recorded rounds), the settings, the machine
    and the command; the table and the JSON are of the same run."""
    import json

    from export import speed
    from export.cli import main

    monkeypatch.setattr(pipeline, "random_model", lambda cfg, nc, seed=0: make_tiny_model().eval())
    out_md, out_json = tmp_path / "speed.md", tmp_path / "speed.json"
    argv = ["speed", "--cfg", "yolov5n", "--nc", "2", "--imgsz", "64", "64", "--runs", "3", "--variants", "fp32-silu,fp32-relu",
            "--work", str(tmp_path / "w"), "--out", str(out_md), "--json", str(out_json)]
    monkeypatch.setattr("sys.argv", ["edge-export"] + argv)
    assert main(argv) == 0
    rec = json.loads(out_json.read_text())
    assert rec["command"] == "edge-export " + " ".join(argv)
    assert rec["baseline"] == "fp32-silu" and list(rec["variants"]) == ["fp32-silu", "fp32-relu"]
    assert rec["settings"]["imgsz"] == [64, 64] and rec["settings"]["runs"] == 3
    from edge.isa import host_isa

    assert rec["machine"]["usable_cpus"] >= 1 and rec["machine"]["isa"] == sorted(host_isa()) and rec["machine"]["isa_line"]
    base, relu = rec["variants"]["fp32-silu"], rec["variants"]["fp32-relu"]
    assert base["speedup"] == 1.0 and base["speedup_median_of_rounds"] == 1.0
    for v in (base, relu):
        assert len(v["times_ms"]) == 3 and v["median_ms"] == pytest.approx(float(np.median(v["times_ms"])), abs=2e-3)
        assert v["min_ms"] == pytest.approx(min(v["times_ms"]), abs=2e-3) and v["cpu_ms"] > 0 and v["float_input"] is True
    # The speed-ups are made from the unrounded timings, the file keeps timings to 1 us: on a
    # 64x64 graph of ~0.5 ms that rounding alone moves a ratio by ~0.2 %, so each recorded ratio
    # must lie within what the rounded numerator and denominator allow (+-0.5 us each, and the
    # ratio's own rounding to 1e-4), not within a fixed relative bound of their quotient.
    def within_rounding(ratio, num, den):
        num, den = np.asarray(num, float), np.asarray(den, float)
        lo, hi = np.median((num - 5e-4) / (den + 5e-4)), np.median((num + 5e-4) / (den - 5e-4))
        return lo - 5e-5 <= ratio <= hi + 5e-5

    assert within_rounding(relu["speedup"], base["median_ms"], relu["median_ms"])
    assert within_rounding(relu["speedup_cpu_time"], base["cpu_ms"], relu["cpu_ms"])
    assert within_rounding(relu["speedup_median_of_rounds"], base["times_ms"], relu["times_ms"])
    # and a ratio that the rounded timings cannot give is refused (the check can fail)
    assert not within_rounding(relu["speedup"] * 1.05, base["median_ms"], relu["median_ms"])
    # float-input graphs pay the host conversion in "frame to output"
    assert relu["frame_to_output_ms"] == pytest.approx(relu["median_ms"] + rec["host_preprocess_ms"], abs=2e-3)
    # the table prints the unrounded median to 0.1 ms: one of the two ends of its +-0.5 us
    # rounding interval formats to what the table has (.1f is monotone)
    md = out_md.read_text()
    assert any(f"| fp32-relu | {v:.1f} |" in md for v in (relu["median_ms"] - 5e-4, relu["median_ms"] + 5e-4))
    assert "| fp32-relu |" in capsys.readouterr().out
