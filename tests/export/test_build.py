"""edge-export build / verify end to end on a tiny model; bundle integrity; bad input."""

from __future__ import annotations

import json
import shutil

import numpy as np
import onnx
import pytest
import torch

import models
from earlap.errors import UserError
from edge.bundle import load_bundle, sha256_file
from export.stagetable import StageTable, check_drop
from export.cli import main
from export.onnx_export import ort_session, read_metadata, to_graph_input
from tests.export.conftest import TINY_IMGSZ



def test_tiny_bundle_contents(tiny_bundle, tiny_ckpt):
    b = load_bundle(tiny_bundle, verify=True)
    info = b.info
    one = {"reference", "cpu", "cpu_u8s8_rr", "tensorrt", "reference_160x96", "cpu_160x96", "cpu_u8s8_rr_160x96"}
    assert set(info.graphs) == one | {f"{k}_b2" for k in one}  # --graph-batch 2: each again at batch 2
    assert b.rungs() == [(320, 192), (160, 96)]
    for key, g in info.graphs.items():
        assert g.input_format == "uint8_nhwc" and g.channels == "bgr" and (tiny_bundle / g.file).is_file()
        md = read_metadata(onnx.load(str(tiny_bundle / g.file), load_external_data=False))
        assert json.loads(md["names"]) == info.model.names == ["box", "disc"]
        assert g.accuracy is not None and g.accuracy.split == "val" and set(g.thresholds) <= set(info.model.names)
        assert b.size(g) == ((160, 96) if "_160x96" in key else (320, 192))
        assert g.batch == (2 if key.endswith("_b2") else 1)
    assert info.graphs["cpu"].precision == "int8" and info.graphs["cpu"].quantization["form"] == "U8S8"
    assert (info.graphs["cpu"].form, info.graphs["cpu_u8s8_rr"].form, info.graphs["tensorrt"].form) == ("u8s8", "u8s8_rr", "trt_s8s8")
    assert "avx2" in info.graphs["cpu_u8s8_rr"].isa and "avx2" not in info.graphs["cpu"].isa
    assert info.graphs["cpu_u8s8_rr"].quantization["weights"].startswith("7-bit int8")
    assert info.selection.max_drop_points == 0.5
    # the cpu and reference graphs keep their weights once, in weights.bin (external data); tensorrt is self-contained
    assert info.files["weights"].file == "weights.bin"
    sizes = [(tiny_bundle / g.file).stat().st_size for g in info.graphs.values() if g.target != "tensorrt"]
    assert max(sizes) < 0.05 * (tiny_bundle / "weights.bin").stat().st_size  # structure only: the weights are shared
    assert (tiny_bundle / "int8_tensorrt.onnx").stat().st_size > (tiny_bundle / "weights.bin").stat().st_size / 4
    assert info.graphs["tensorrt"].quantization["activations"].startswith("int8 symmetric")
    assert any("decode" in s for s in info.graphs["tensorrt"].fp32_layers)
    assert info.model.act == "relu" and info.input.width == 320 and info.input.height == 192
    assert info.provenance["source"]["sha256"] == sha256_file(tiny_ckpt)
    assert info.provenance["pruning"]["achieved"] >= 0.2 and info.provenance["pruning"]["round_to"] == 8
    assert set(info.thresholds) <= set(info.model.names)
    stages = [s["stage"] for s in info.stages]
    assert stages == ["original", "pruned", "pruned + fine-tune", "ReLU", "ReLU + fine-tune", "FP32 ONNX", "INT8 cpu",
                      "INT8 cpu u8s8_rr", "INT8 tensorrt", "FP32 ONNX 160x96", "INT8 cpu 160x96", "INT8 cpu u8s8_rr 160x96"]
    assert [s["checked"] for s in info.stages[5:]] == [True] * 4 + [False] * 3  # the smaller rung is not an export loss
    assert all(s["map50"] is not None for s in info.stages)  # every stage evaluated
    report = (tiny_bundle / "report.md").read_text()
    for s in stages:
        assert f"| {s} |" in report
    for f in ("tensorrt/build_engine.sh", "tensorrt/fp32.calib", "tensorrt/ort/calibration.flatbuffers", "report.md"):
        assert any(e.file == f for e in info.files.values()), f
    assert (tiny_bundle / "tensorrt" / "fp32.calib").read_text().startswith("TRT-8501-")
    assert "images_nchw:" in (tiny_bundle / "tensorrt" / "fp32.calib").read_text()  # the image-input graph's float tensor


def test_tiny_bundle_graphs_lint_and_verify(tiny_bundle, capsys):
    assert main(["lint", str(tiny_bundle / "int8_tensorrt.onnx"), "--target", "tensorrt"]) == 0
    assert main(["lint", str(tiny_bundle / "fp32.onnx"), "--target", "tensorrt"]) == 0
    assert main(["lint", str(tiny_bundle / "int8_cpu.onnx"), "--target", "tensorrt"]) == 1  # U8S8 is not TensorRT's
    capsys.readouterr()
    assert main(["verify", str(tiny_bundle)]) == 0
    out = capsys.readouterr().out
    assert "sha256 ok" in out and "verify: ok" in out and out.count(": runs on 4 frame(s)") == 14
    assert out.count("output [2, ") == 7  # the batch-2 graphs, two frames per run
    # each graph against its rung's batch-1 fp32 graph (the 1-epoch tiny model is barely confident: the
    # matching itself is tested on the demo bundle's real detections in tests/export/test_verify.py)
    assert out.count(" vs reference:") == 7 and out.count(" vs reference_160x96:") == 5


def test_fp32_graph_is_the_final_model(tiny_bundle):
    """The saved final checkpoint (pruned, ReLU, fine-tuned) and the FP32 graph compute the same thing."""
    m = models.load_model(tiny_bundle / "model.pt").eval()
    assert m.act == "relu"
    frame = np.random.default_rng(3).integers(0, 256, (1, 192, 320, 3), dtype=np.uint8)  # BGR
    with torch.no_grad():
        ref = m(torch.from_numpy(to_graph_input(frame, "float32_nchw", "rgb")))[0].numpy()
    y = ort_session(tiny_bundle / "fp32.onnx").run(None, {"images": frame})[0]
    assert np.abs(y[..., 4:] - ref[..., 4:]).max() <= 1e-4
    assert (np.abs(y[..., :4] - ref[..., :4]) / np.maximum(1, np.abs(ref[..., :4]))).max() <= 1e-4


def test_tampered_bundle_is_rejected(tiny_bundle, tmp_path, capsys):
    copy = tmp_path / "copy"
    shutil.copytree(tiny_bundle, copy)
    p = copy / "int8_cpu.onnx"
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))
    assert main(["verify", str(copy)]) == 2
    err = capsys.readouterr().err
    assert "sha256 of int8_cpu.onnx" in err and len(err.strip().splitlines()) == 1
    with pytest.raises(UserError):
        load_bundle(copy)
    (copy / "int8_cpu.onnx").unlink()
    assert main(["verify", str(copy)]) == 2


def test_plain_build_is_the_model_as_it_is(tiny_ckpt, tmp_path):
    out = tmp_path / "plain"
    assert main(["build", str(tiny_ckpt), "--out", str(out), "--imgsz", "128", "96", "--latency-runs", "0"]) == 0
    b = load_bundle(out)
    assert set(b.info.graphs) == {"reference"} and b.info.graphs["reference"].input_format == "float32_nchw"
    assert [s["stage"] for s in b.info.stages] == ["original", "FP32 ONNX"]
    assert b.info.model.act == "silu"
    m = models.load_model(tiny_ckpt).eval()
    x = np.random.default_rng(0).random((1, 3, 96, 128), dtype=np.float32)
    with torch.no_grad():
        ref = m(torch.from_numpy(x))[0].numpy()
    y = ort_session(out / "fp32.onnx").run(None, {"images": x})[0]
    assert np.abs(y[..., 4:] - ref[..., 4:]).max() <= 1e-4
    script = (out / "tensorrt" / "build_engine.sh").read_text()
    assert '--onnx="$BUNDLE/fp32.onnx" --fp16 --memPool' in script and "--int8" not in script


@pytest.mark.parametrize("extra, message", [
    (["--int8"], "--int8 needs calibration images"),
    (["--prune-size", "1.0"], "must be in (0, 1)"),
    (["--prune-size", "0"], "must be in (0, 1)"),
    (["--imgsz", "650", "384"], "multiples of the model's largest stride 32"),
    (["--calib", "X"], "only used with --int8"),
    (["--epochs", "2", "--relu"], "give --data"),
    (["--targets", "gpu", "--int8", "--calib", "X"], "--targets"),
    (["--max-drop", "1"], "give --data"),
    (["--graph-batch", "1"], "--graph-batch '1': 1 must be >= 2"),
    (["--graph-batch", "0"], "--graph-batch '0': 0 must be >= 2"),
    (["--graph-batch", "5,x"], "--graph-batch '5,x': 'x' is not a whole number"),
    (["--report-split", "val"], "--report-split val: the val split is used by the build itself"),
    (["--report-split", "train"], "--report-split train: the train split is used by the build itself"),
    (["--report-split", "test"], "--report-split test evaluates every stage on a split of the dataset: give --data"),
    (["--report-images", "0"], "--report-images 0: must be >= 1"),
])
def test_bad_flag_combinations_fail_before_work(tiny_ckpt, tmp_path, capsys, extra, message):
    out = tmp_path / "b"
    assert main(["build", str(tiny_ckpt), "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_library_options_name_the_option_and_the_command_line_its_flag(tiny_ckpt, tmp_path):
    from earlap.errors import OptionError
    from export.build import build
    from export.options import BuildOptions

    with pytest.raises(OptionError) as e:
        BuildOptions(prune_size=1.5)
    assert str(e.value) == "prune_size 1.5: a fraction to remove, must be in (0, 1)"
    assert str(e.value.spelled()) == "--prune-size 1.5: a fraction to remove, must be in (0, 1)"
    with pytest.raises(OptionError, match="^int8 needs calibration images: give calib DIR"):
        BuildOptions(int8=True)
    with pytest.raises(OptionError, match="^ladder: '2560x1536' is larger than imgsz 1280 768"):
        BuildOptions(ladder="2560x1536")
    assert BuildOptions(ladder="960x576, 640x384", targets="tensorrt,cpu,cpu", int8=True, calib="x").ladder == [(960, 576), (640, 384)]
    with pytest.raises(Exception, match="prune_sise"):  # a misspelt option is refused by name (pydantic)
        BuildOptions(prune_sise=0.2)
    # the library API: checkpoint, folder, options; the options are the provenance (no command line)
    out = build(tiny_ckpt, tmp_path / "lib", BuildOptions(imgsz=(128, 96), latency_runs=0))
    prov = load_bundle(out, verify=True).info.provenance
    assert prov["command"] is None and prov["options"]["imgsz"] == [128, 96] and prov["options"]["relu"] is False
    with pytest.raises(OptionError, match="^imgsz 130 96: both must be positive multiples"):
        build(tiny_ckpt, tmp_path / "lib2", BuildOptions(imgsz=(130, 96), latency_runs=0))
    assert not (tmp_path / "lib2").exists()


def test_existing_out_and_bad_calibration_folder(tiny_ckpt, tmp_path, capsys):
    out = tmp_path / "exists"
    out.mkdir()
    assert main(["build", str(tiny_ckpt), "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    out2 = tmp_path / "b2"
    assert main(["build", str(tiny_ckpt), "--out", str(out2), "--int8", "--calib", str(empty)]) == 2
    assert "no images" in capsys.readouterr().err and not out2.exists()
    assert main(["build", str(tmp_path / "missing.pt"), "--out", str(out2)]) == 2
    assert not out2.exists()


def test_failure_midway_leaves_no_bundle(tiny_ckpt, tiny_data, tmp_path, monkeypatch):
    import export.quantize as qz

    def boom(*a, **k):
        raise RuntimeError("simulated failure in quantization")

    monkeypatch.setattr(qz, "quantize_core", boom)
    out = tmp_path / "b"
    with pytest.raises(RuntimeError, match="simulated"):
        main(["build", str(tiny_ckpt), "--out", str(out), "--imgsz", "128", "96", "--int8", "--calib", str(tiny_data),
              "--calib-images", "2", "--latency-runs", "0"])
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []  # no temporary folder left behind either


def test_device_and_amp_reach_the_fine_tunes_and_torch_evaluations(tiny_ckpt, tiny_data, tmp_path, monkeypatch):
    """--device/--amp are resolved once (models.distributed) and what they resolve to is what every
    fine-tune trains with and every torch stage is evaluated on; the graphs are evaluated without
    a device (onnxruntime on the CPU). No real training or evaluation: both are recorded and stubbed,
    and the resolvers answer as on a machine with two GPUs (the model itself stays on the CPU)."""
    import models.evaluate
    import models.train
    from export import build as eb

    asked, trained, evaluated = [], [], []
    monkeypatch.setattr(eb, "resolve_device", lambda d: asked.append(d) or torch.device("cuda", 1))
    monkeypatch.setattr(eb, "resolve_amp", lambda a, dev: asked.append((a, str(dev))) or "fp16")

    def fake_train(model, data, **kw):
        trained.append(kw)
        return type("Res", (), {"model": model, "history": [{"epoch": 1, "val_map50": 0.5}], "best_epoch": 1})()

    def fake_evaluate(model_or_callable, data, **kw):
        evaluated.append((hasattr(model_or_callable, "parameters"), kw.get("device")))
        return None

    monkeypatch.setattr(models.train, "train", fake_train)
    monkeypatch.setattr(models.evaluate, "evaluate", fake_evaluate)
    import export.prune

    for mod in (eb, export.prune):  # the MAC counts (a torch forward per stage) are not what this test is about
        monkeypatch.setattr(mod, "count_macs", lambda model, imgsz: 1e9)
    out = tmp_path / "b"
    assert main(["build", str(tiny_ckpt), "--out", str(out), "--imgsz", "128", "96", "--relu", "--data", str(tiny_data),
                 "--epochs", "1", "--latency-runs", "0", "--device", "cuda:1", "--amp", "fp16"]) == 0
    assert asked == ["cuda:1", ("fp16", "cuda:1")]
    assert [(k["device"], k["amp"]) for k in trained] == [("cuda:1", "fp16")]  # --relu: one recovery fine-tune
    # the recovery recipe: a warm-up of a quarter of the (one) epoch from zero, no accumulation, cosine
    k = trained[0]
    assert k["lr0"] == 0.002 and k["schedule"] == "cosine"
    assert (k["hyp"].warmup_epochs, k["hyp"].warmup_bias_lr, k["hyp"].nbs) == (0.25, 0.0, 8)
    # original, ReLU, ReLU + fine-tune on val; the original and ReLU + fine-tune on the report split
    # too (test: the ReLU model before its fine-tune is not reported); FP32 ONNX on both
    assert evaluated == [(True, "cuda:1")] * 5 + [(False, None)] * 2
    prov = load_bundle(out).info.provenance
    assert prov["finetune"]["device"] == "cuda:1" and prov["finetune"]["amp"] == "fp16"
    assert prov["options"]["device"] == "cuda:1" and prov["options"]["amp"] == "fp16"
    assert "on cuda:1 (amp fp16)" in (out / "report.md").read_text()


@pytest.mark.parametrize("extra, message", [
    (["--device", "cuda"], "--device cuda: torch sees no CUDA device on this machine"),
    (["--device", "cpu", "--amp", "fp16"], "--amp fp16 needs a CUDA device"),
    (["--device", "gpu"], "--device gpu: not a device"),
])
def test_device_or_precision_this_machine_lacks_fails_before_work(tiny_ckpt, tmp_path, capsys, monkeypatch, extra, message):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # the same answer on a machine with a GPU
    out = tmp_path / "b"
    assert main(["build", str(tiny_ckpt), "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not out.exists() and list(tmp_path.iterdir()) == []  # no bundle and no temporary folder beside it

def test_max_drop_fails_loudly():
    st = StageTable((64, 64), 1, 0, None, None, 1, None, progress=False)
    st.rows = [
        {"stage": "original", "map50": 0.80, "checked": False},
        {"stage": "pruned", "map50": 0.10, "checked": False},  # before its fine-tune: not a deliverable
        {"stage": "pruned + fine-tune", "map50": 0.795, "checked": True},
    ]
    check_drop(st, 1.0)  # 0.5 points: fine
    check_drop(st, None)
    st.rows.append({"stage": "INT8 cpu", "map50": 0.78, "checked": True})
    with pytest.raises(UserError, match=r"stage .INT8 cpu. has mAP50 0.7800, 2.00 points below the original.s 0.8000 \(--max-drop 1\)"):
        check_drop(st, 1.0)
    check_drop(st, 2.5)


def test_graph_batch_graphs_compute_what_their_batch_1_graphs_compute(tiny_bundle):
    """--graph-batch 2: each graph again at static batch 2, of the same form and labels, its accuracy
    its batch-1 graph's (said so), per-image detections equal through edge.detector; the TensorRT
    one linted and in the build script; its weights shared in weights.bin."""
    from edge.detector import Detector
    from export.lint import lint_model

    b = load_bundle(tiny_bundle, verify=True)
    for key, g in b.info.graphs.items():
        if g.batch != 2:
            continue
        g1 = b.info.graphs[key[: -len("_b2")]]
        assert (g.target, g.form, g.isa, g.precision, b.size(g)) == (g1.target, g1.form, g1.isa, g1.precision, b.size(g1))
        assert g.accuracy.map50 == g1.accuracy.map50 and g.accuracy.measured_on == key[: -len("_b2")]
        assert 0 <= g.accuracy.per_image_max_rel_diff <= 1e-4 and g1.accuracy.measured_on is None
        proto = onnx.load(str(tiny_bundle / g.file), load_external_data=False)
        assert proto.graph.input[0].type.tensor_type.shape.dim[0].dim_value == 2
        if g.target != "tensorrt":  # sharing weights.bin with the batch-1 graphs: a small file
            assert (tiny_bundle / g.file).stat().st_size < 0.2 * (tiny_bundle / "weights.bin").stat().st_size
    assert lint_model(onnx.load(str(tiny_bundle / "int8_tensorrt_b2.onnx")), trt_version="8.5") == []
    assert "int8_tensorrt_b2.onnx" in (tiny_bundle / "tensorrt" / "build_engine.sh").read_text()
    rng = np.random.default_rng(3)
    frames = [rng.integers(0, 256, (200, 320, 3), dtype=np.uint8) for _ in range(3)]  # 3: the last run padded
    for key in ("cpu_u8s8_rr", "reference_160x96"):
        one = Detector(tiny_bundle, graph=key, threads=1, thresholds=0.001)
        two = Detector(tiny_bundle, graph=f"{key}_b2", threads=1, thresholds=0.001)
        try:
            assert two.batch == 2
            for d1, d2 in zip([one([f])[0] for f in frames], two(frames)):
                assert len(d1) == len(d2)
                np.testing.assert_allclose(d2.boxes, d1.boxes, atol=1e-3)
                np.testing.assert_allclose(d2.scores, d1.scores, atol=1e-5)
        finally:
            one.close()
            two.close()


def test_every_stage_and_graph_is_reported_on_the_test_split_and_nothing_is_fitted_there(tiny_bundle, tiny_data):
    """The tiny data has a test split of its own frames: the build (--report-split auto) evaluates
    every stage and every graph on it too, records it beside the val figures, and still fits the
    thresholds on val: the bundle's thresholds are those of the cpu graph evaluated on val, and the
    test figure of a graph is what evaluating that graph file on test gives."""
    from export import pipeline
    from models.data import load_data_config

    b = load_bundle(tiny_bundle)
    n_test = len(load_data_config(tiny_data).images("test"))
    rows = b.info.stages
    reported = [r for r in rows if r["stage"] not in ("pruned", "ReLU")]  # those two: before their fine-tunes, val only
    assert all("report" not in r for r in rows if r not in reported)
    assert reported and all(r["report"]["split"] == "test" and r["report"]["images"] == n_test for r in reported)
    for key, g in b.info.graphs.items():
        assert g.report is not None and g.report.split == "test" and g.report.images == n_test, key
        assert g.accuracy.split == "val" and g.accuracy.images != n_test
        if g.batch > 1:
            assert g.report.measured_on == g.accuracy.measured_on
    fp32 = b.info.graphs["reference"]
    direct = pipeline.evaluate_graph(tiny_bundle / fp32.file, tiny_data, TINY_IMGSZ, input_format=fp32.input_format,
                                     channels=fp32.channels, names=b.info.model.names, split="test", thresholds=False)
    assert fp32.report.map50 == pytest.approx(direct.map50, abs=1e-9)
    assert fp32.report.map50_95 == pytest.approx(direct.map, abs=1e-9)
    cpu = b.info.graphs["cpu"]
    # evaluated as the build did: where U8S8 may saturate (no VNNI) as its Q/DQ reference
    opt = "disable" if cpu.accuracy.evaluated_as == "qdq-reference" else "all"
    on_val = pipeline.evaluate_graph(tiny_bundle / cpu.file, tiny_data, TINY_IMGSZ, input_format=cpu.input_format,
                                     channels=cpu.channels, names=b.info.model.names, optimization=opt)
    assert b.info.thresholds == pytest.approx(dict(on_val.thresholds))
    report = (tiny_bundle / "report.md").read_text()
    assert "| test mAP50 | test mAP50-95 |" in report and "for reporting only" in report
    # the recovery fine-tunes' epochs are in their rows: how much each epoch recovered, on val
    ft = next(r for r in rows if r["stage"] == "ReLU + fine-tune")["finetune"]
    assert ft["distill"] is True and ft["best_epoch"] == 1 and [e["epoch"] for e in ft["epochs"]] == [1]
    assert 0.0 <= ft["epochs"][0]["val_map50"] <= 1.0 and "train_distill" in ft["epochs"][0]


def test_report_split_none_and_a_split_the_data_lacks(tiny_ckpt, tiny_data, tmp_path, capsys):
    out = tmp_path / "b"
    assert main(["build", str(tiny_ckpt), "--out", str(out), "--imgsz", *map(str, TINY_IMGSZ), "--data", str(tiny_data),
                 "--latency-runs", "0", "--report-split", "none"]) == 0
    b = load_bundle(out)
    assert all("report" not in r for r in b.info.stages) and all(g.report is None for g in b.info.graphs.values())
    assert "test mAP50" not in (out / "report.md").read_text()
    capsys.readouterr()
    assert main(["build", str(tiny_ckpt), "--out", str(tmp_path / "c"), "--data", str(tiny_data), "--report-split", "holdout"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--report-split holdout" in err[0] and "it has train, val, test" in err[0], err
    assert not (tmp_path / "c").exists()


def test_the_ladder_block_shows_the_report_split_beside_val(tiny_bundle):
    from bench.blocks import ladder_block

    text = ladder_block(tiny_bundle, tiny_bundle)
    b = load_bundle(tiny_bundle)
    assert "| val mAP50 | mAP50-95 | test mAP50 | test mAP50-95 |" in text and "for reporting only" in text
    g = b.info.graphs["cpu"]
    assert f"| {g.accuracy.map50:.4f} | {g.accuracy.map50_95:.4f} | {g.report.map50:.4f} | {g.report.map50_95:.4f} |" in text
