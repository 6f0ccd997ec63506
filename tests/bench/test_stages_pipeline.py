"""bench.stages: the stage table is a table of export.pipeline graph specs, and GraphBuilder makes
its graphs through export.pipeline (the same bytes as the pipeline's own model_graph)."""

from __future__ import annotations

import onnx
import torch

from bench.stages import MODEL_CHANNELS, STAGE_FORMS, STAGE_SPECS, STAGES, GraphBuilder
from export import pipeline

IMGSZ = (64, 64)


def test_stage_table_is_the_specs():
    assert list(STAGES) == list(STAGE_SPECS)
    for stage, (_, model, precision, target, image) in STAGES.items():
        spec = STAGE_SPECS[stage]
        assert (spec.model, spec.image_input) == (model, image)
        assert precision == ("int8" if spec.int8 else "fp32") and target == (spec.target if spec.int8 else None)
        assert spec.channels == MODEL_CHANNELS[spec.model]  # one channel order per model: its core graphs are shared
        if spec.target == "cpu":
            assert STAGE_FORMS[stage] == spec.cpu_form


def test_graph_builder_makes_its_graphs_through_the_pipeline(tmp_path, monkeypatch):
    import models

    torch.manual_seed(0)
    base = models.build_model("yolov5n", nc=2, act="silu").eval()
    relu, _ = pipeline.swap(base)
    b = GraphBuilder("yolov5n", tmp_path / "w", nc=2)
    b._models.update(base=base, pruned=base, relu=relu.eval())  # pruning itself is tested in tests/export
    made = []
    real = pipeline.make_graph
    monkeypatch.setattr(pipeline, "make_graph", lambda spec, *a, **k: made.append(spec) or real(spec, *a, **k))

    g = b.graph("int8-cpu-img", IMGSZ)
    assert made == [STAGE_SPECS["int8-cpu-img"]]
    assert g.path.name == f"{b.tag}-64x64-b1-q-cpu-image.onnx" and g.input_format == "uint8_nhwc" and g.channels == "bgr"
    assert (tmp_path / "w" / f"{b.tag}-64x64-b1-q-cpu.onnx").is_file()  # the float-input twin, kept for int8-cpu
    assert {f"{b.tag}-64x64-b1-relu-core.onnx", f"{b.tag}-64x64-ranges.json", g.path.name} <= set(b.build_s)

    # the same spec made from the same model by the pipeline's own chain: the same bytes
    other = pipeline.model_graph(STAGE_SPECS["int8-cpu-img"], b.model("relu"), IMGSZ, tmp_path / "other",
                                 frames=b.calibration_frames(IMGSZ))
    assert g.path.read_bytes() == other.read_bytes()

    made.clear()
    assert b.graph("int8-cpu", IMGSZ).path.name.endswith("-q-cpu.onnx") and made == []  # reused, not made again
    fp = b.graph("relu-img", IMGSZ)
    assert made == [STAGE_SPECS["relu-img"]] and fp.precision == "fp32" and fp.form is None
    assert onnx.load(str(fp.path)).graph.input[0].type.tensor_type.elem_type == onnx.TensorProto.UINT8
    assert b.graph("relu", IMGSZ).path.name == f"{b.tag}-64x64-b1-relu-core.onnx"  # FP32 float input: the core itself
